"""Residuals of the quasi-static model and their structured Jacobians (Sects. 2.1–2.3).

Everything here is non-dimensional: lengths in units of the robot length L, forces in units of
F_ref = EI/L² + w·L (+ the applied loads for the forward model), energies in F_ref·L. The public
API in :mod:`torchcont.solve` converts to and from mm and N.

Three formulations share the element derivatives of :mod:`torchcont.rod`:

``kkt`` (default inverse model, seed note 3)
    The constrained minimum of E_t subject to |q_i| = 1 and r_n = P_des. Unknowns: a body-frame
    rotation increment δ_i per free node (q_i ← q_i ⊗ Exp(δ_i), which keeps |q_i| = 1 exactly, so
    the unit-norm equations and their multipliers ν_i = −q_iᵀ∂L/∂q_i drop out) and the tip
    multiplier μ (3). Residual: the stationarity ½·Q(q_i)ᵀ∂L/∂q_i (3 per node, the paper's
    q_aᵀK + f_gᵀU of Eq. 31 projected on the unit sphere) and r_n − P_des (Eq. 32): 3n + 3
    equations for 3n + 3 unknowns, square and consistent. The tip force is −μ.
``paper`` (Eq. 33 as printed)
    Unknowns q_i ∈ R⁴ updated additively; residual: the Euclidean stationarity ∂E_t/∂q_i (4 per
    node, no tip force), r_n − P_des, and — the smallest addition that makes the least-squares
    problem well posed — |q_i|² − 1 per node (without it a quaternion can shrink or grow freely).
    4n + n + 3 equations for 4n unknowns: over-determined; its residual does not vanish.
``forward`` (equilibrium under given loads)
    Unknowns δ_i; residual: stationarity with the given tip force and tip moment.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from . import quaternion as quat
from .banded import BandedJacobian
from .rod import ElementDerivatives, TangentTerms, element_displacements

FORMULATIONS = ("kkt", "paper", "forward")


@dataclasses.dataclass
class State:
    """Solver state per sample: node quaternions q (B, n+1, 4) (q_0 = base) and globals y (B, h)."""

    q: Tensor
    y: Tensor

    def index(self, idx: Tensor) -> State:
        return State(self.q[idx], self.y[idx])


@dataclasses.dataclass
class RodProblem:
    """A batch of non-dimensional problems of one formulation.

    Attributes (B = batch, n = elements):
        formulation: "kkt", "paper" or "forward".
        n: number of elements.
        stiffness: (B, 3) = (EI, EI, GJ)/(F_ref·L²).
        gravity_forces: (B, n, 3): the weight part of Φ_i, −g·Σ_{j≥i} m_j / F_ref.
        target: (B, 3): (P_des − r_0)/L (kkt, paper).
        tip_force: (B, 3): f/F_ref (forward).
        tip_moment: (B, 3): τ/(F_ref·L), world frame (forward).
        rest_curvature: (B, n, 3): ω0·L, or None.
    """

    formulation: str
    n: int
    stiffness: Tensor
    gravity_forces: Tensor
    target: Tensor | None = None
    tip_force: Tensor | None = None
    tip_moment: Tensor | None = None
    rest_curvature: Tensor | None = None

    @property
    def element_length(self) -> float:
        return 1.0 / self.n

    @property
    def n_globals(self) -> int:
        return 3 if self.formulation == "kkt" else 0

    def index(self, idx: Tensor) -> RodProblem:
        kw = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            kw[f.name] = v[idx] if isinstance(v, Tensor) else v
        return RodProblem(**kw)

    # ------------------------------------------------------------------------------------------
    def element_forces(self, state: State) -> Tensor:
        """Φ_i (B, n, 3) for the current state."""
        if self.formulation == "kkt":
            return self.gravity_forces + state.y[:, None, :]  # μ acts like a tip load of −μ
        if self.formulation == "forward":
            return self.gravity_forces - self.tip_force[:, None, :]
        return self.gravity_forces  # paper: Eq. 31 carries no tip force

    @property
    def conservative(self) -> bool:
        """True for the forward model without a tip moment: its residual is the gradient of an
        energy, which the solver then minimises directly (selecting stable equilibria)."""
        return self.formulation == "forward" and (self.tip_moment is None or not bool(self.tip_moment.any()))

    def energy(self, state: State) -> Tensor:
        """Total potential E_t = E_e + Σ Φ_i·d_i (B,) (non-dimensional), forward model."""
        return self.residual_and_energy(state)[2]

    def residual_and_energy(self, state: State) -> tuple[Tensor, Tensor, Tensor]:
        """(Fn, Ft, E_t) from one evaluation of the element terms (the merit of the energy mode)."""
        forces = self.element_forces(state)
        tt = TangentTerms(state.q, self.element_length, self.stiffness, forces, self.rest_curvature, False)
        rel = tt.omega if self.rest_curvature is None else tt.omega - self.rest_curvature
        energy = 0.5 * self.element_length * (rel * tt.moment).sum((1, 2)) + (tt.d * forces).sum((1, 2))
        Fn, Ft = self._residual(state.q, tt)
        return Fn, Ft, energy

    def tip_position(self, q: Tensor) -> Tensor:
        """r_n − r_0 (B, 3), units of L."""
        return element_displacements(q, self.element_length).sum(1)

    def evaluate(self, state: State, jacobian: bool = True):
        """Residual (Fn (B, n, m), Ft (B, g)) and, if asked, the BandedJacobian."""
        if self.formulation == "paper":
            return self._evaluate_paper(state, jacobian)
        q = state.q
        B, n = q.shape[0], self.n
        tt = TangentTerms(
            q, self.element_length, self.stiffness, self.element_forces(state), self.rest_curvature, jacobian
        )
        Fn, Ft = self._residual(q, tt)
        if not jacobian:
            return Fn, Ft, None
        moment_term = self._moment_term(q)
        z33 = torch.zeros_like(tt.Taa[:, :1])
        qg = tt.qgb + torch.cat((tt.qga[:, 1:], torch.zeros_like(tt.qga[:, :1])), dim=1)  # q_jᵀ∂Π/∂q_j = −ν_j
        eye3 = torch.eye(3, dtype=q.dtype, device=q.device)
        Jd = tt.Tbb + torch.cat((tt.Taa[:, 1:], z33), dim=1) - 0.25 * qg[..., None, None] * eye3
        Ju = torch.cat((tt.Tab[:, 1:], z33), dim=1)
        Jl = torch.cat((z33, tt.Tab[:, 1:].mT), dim=1)
        if moment_term is not None:
            # A fixed-direction moment is not conservative in 3D. In the chart at the current q its
            # generalized force is J_r(δ)ᵀExp(δ)ᵀRᵀτ ≈ v + ½ v×δ, so the Jacobian is −½[v]×.
            Jd = torch.cat((Jd[:, :-1], (Jd[:, -1] - 0.5 * _skew(moment_term))[:, None]), dim=1)
        if self.formulation == "kkt":
            Jt = tt.Db + torch.cat((tt.Da[:, 1:], z33), dim=1)  # ∂r_n/∂δ_j (B, n, 3, 3)
            J = BandedJacobian(Jl, Jd, Ju, Jt.mT, Jt, q.new_zeros(B, 3, 3))
        else:
            J = BandedJacobian(Jl, Jd, Ju, q.new_zeros(B, n, 3, 0), q.new_zeros(B, n, 0, 3), q.new_zeros(B, 0, 0))
        return Fn, Ft, J

    def _moment_term(self, q: Tensor) -> Tensor | None:
        """v = R(q_n)ᵀτ (B, 3): the tip moment in the tip's body frame (forward model), or None."""
        if self.formulation != "forward" or self.tip_moment is None:
            return None
        return (quat.rotation_matrix(q[:, -1]).mT @ self.tip_moment[..., None])[..., 0]

    def _residual(self, q: Tensor, tt: TangentTerms) -> tuple[Tensor, Tensor]:
        """Node residuals ½Q(q_j)ᵀ∂Π/∂q_j (minus the tip moment's generalized force) and r_n − P."""
        Fn = tt.gb + torch.cat((tt.ga[:, 1:], torch.zeros_like(tt.ga[:, :1])), dim=1)  # free nodes 1..n
        v = self._moment_term(q)
        if v is not None:
            Fn = torch.cat((Fn[:, :-1], Fn[:, -1:] - v[:, None]), dim=1)
        Ft = tt.d.sum(1) - self.target if self.formulation == "kkt" else q.new_zeros(q.shape[0], 0)
        return Fn, Ft

    def _evaluate_paper(self, state: State, jacobian: bool):
        q = state.q
        B, n = q.shape[0], self.n
        lr = q.new_tensor(self.element_length).expand(B)
        ed = ElementDerivatives(q, lr, self.stiffness, self.element_forces(state), self.rest_curvature, jacobian)
        grad = ed.grad_b + torch.cat((ed.grad_a[:, 1:], torch.zeros_like(ed.grad_a[:, :1])), dim=1)
        dtip = ed.dd_b + torch.cat((ed.dd_a[:, 1:], torch.zeros_like(ed.dd_a[:, :1])), dim=1)  # ∂r_n/∂q_j
        qf = q[:, 1:]
        Fn = torch.cat((grad, (qf * qf).sum(-1, keepdim=True) - 1.0), dim=-1)
        Ft = self.tip_position(q) - self.target
        if not jacobian:
            return Fn, Ft, None
        Hd, Hu, Hl = _node_hessians(ed)
        zrow = torch.zeros_like(Hd[..., :1, :])
        Jd = torch.cat((Hd, 2.0 * qf[..., None, :]), dim=-2)
        Ju = torch.cat((Hu, zrow), dim=-2)
        Jl = torch.cat((Hl, zrow), dim=-2)
        J = BandedJacobian(Jl, Jd, Ju, q.new_zeros(B, n, 5, 0), dtip, q.new_zeros(B, 3, 0))
        return Fn, Ft, J

    def retract(self, state: State, dx: Tensor, dy: Tensor, t: Tensor) -> State:
        """State after the step t·d (t (B,)): q_j ⊗ Exp(t·δ_j), or q_j + t·d_j for ``paper``."""
        q0, qf = state.q[:, :1], state.q[:, 1:]
        tx = t[:, None, None] * dx
        if self.formulation == "paper":
            qn = qf + tx
        else:
            qn = quat.multiply(qf, quat.exp_map(tx))
            qn = qn / qn.norm(dim=-1, keepdim=True)
        return State(torch.cat((q0, qn), dim=1), state.y + t[:, None] * dy)


def _node_hessians(ed: ElementDerivatives) -> tuple[Tensor, Tensor, Tensor]:
    """Node blocks of ∂²Π/∂q²: diagonal (j, j), upper (j, j+1), lower (j, j−1). Each (B, n, 4, 4)."""
    z = torch.zeros_like(ed.H_aa[:, :1])
    Hd = ed.H_bb + torch.cat((ed.H_aa[:, 1:], z), dim=1)
    Hu = torch.cat((ed.H_ab[:, 1:], z), dim=1)
    Hl = torch.cat((z, ed.H_ab[:, 1:].mT), dim=1)
    return Hd, Hu, Hl


def _skew(v: Tensor) -> Tensor:
    """[v]× (B, 3, 3)."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v.unbind(-1)
    return torch.stack((torch.stack((z, -w, y), -1), torch.stack((w, z, -x), -1), torch.stack((-y, x, z), -1)), -2)
