"""Residuals of the quasi-static model and their structured Jacobians (Sects. 2.1–2.3).

Everything here is non-dimensional: lengths in units of the robot length L, forces in units of
F_ref = EI/L² + w·L (+ the applied loads for the forward model), energies in F_ref·L. The public
API in :mod:`torchcont.solver.api` converts to and from mm and N.

Three formulations share the element derivatives of :mod:`torchcont.model.rod`:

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

from ..model import quaternion as quat
from ..model.obstacles import Cylinders, closest_on_segments, signed_distance
from ..model.rod import ElementDerivatives, TangentTerms, element_displacements
from .banded import BandedJacobian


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
        contact_weights: (B, m, n) or None: contact c sits at r_0 + Σ_e W[c, e]·d_e (1 for the
            elements before its segment, t on its segment e, 0 after: the point r_e + t·d_e).
        contact_normals: (B, m, 3): the normal of its supporting plane (zero for an empty slot).
        contact_offsets: (B, m): the plane n·(r − r_0) = h, units of L.
        contact_multipliers: (B, m): λ of the augmented Lagrangian, units of F_ref.
        contact_rho: (B,): penalty ρ, units of F_ref/L.
        contact_frozen: (B, m) bool or None: if given, the engaged branch of each contact row is
            fixed to it (a smooth problem), instead of following the sign of λ − ρc.
        contact_geometry: (B, m, 11) or None: if given, every slot is put on the exact geometry of
            the shape at each evaluation (:meth:`on_shape`; the active-set finish): per slot the
            axis point (3), axis (3), radius and half length of its inflated cylinder, its
            candidate (node c < n, segment n + e, as contact._candidates; −1, −2 and −4 a
            stiffness slot, −3 an unused slot), the slot a stiffness slot belongs to and the
            rounding of the cylinder's rim.

    With contacts the global unknowns y gain the contact force magnitudes f (B, m) (after μ for
    ``kkt``), and the global rows gain one per contact, (f − max(0, λ − ρc))/ρ = 0 with
    c = n·(r_c − r_0) − h: the augmented-Lagrangian form of Eq. 48 (see :mod:`torchcont.solver.contact`),
    semismooth in c. Empty slots reduce to f = 0.
    """

    formulation: str
    n: int
    stiffness: Tensor
    gravity_forces: Tensor
    target: Tensor | None = None
    tip_force: Tensor | None = None
    tip_moment: Tensor | None = None
    rest_curvature: Tensor | None = None
    contact_weights: Tensor | None = None
    contact_normals: Tensor | None = None
    contact_offsets: Tensor | None = None
    contact_multipliers: Tensor | None = None
    contact_rho: Tensor | None = None
    contact_frozen: Tensor | None = None
    contact_geometry: Tensor | None = None

    @property
    def element_length(self) -> float:
        return 1.0 / self.n

    @property
    def n_contacts(self) -> int:
        return 0 if self.contact_weights is None else self.contact_weights.shape[1]

    @property
    def n_tip(self) -> int:
        """Global unknowns before the contact forces: the tip multiplier μ (kkt) or none."""
        return 3 if self.formulation == "kkt" else 0

    @property
    def n_globals(self) -> int:
        return self.n_tip + self.n_contacts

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
            forces = self.gravity_forces + state.y[:, None, :3]  # μ acts like a tip load of −μ
        elif self.formulation == "forward":
            forces = self.gravity_forces - self.tip_force[:, None, :]
        else:
            return self.gravity_forces  # paper: Eq. 31 carries no tip force
        if self.n_contacts:
            # Eqs. 34–36: a contact force f·n at r_c does virtual work f n·Σ_e W[c, e] δd_e.
            f = state.y[:, self.n_tip :]
            forces = forces - torch.einsum("bce,bc,bck->bek", self.contact_weights, f, self.contact_normals)
        return forces

    @property
    def symmetric_jacobian(self) -> bool:
        """True for kkt without contacts: J is the Hessian of the Lagrangian bordered by the tip
        constraint, symmetric (the LM step then uses :func:`banded.symmetric_lm_step`)."""
        return self.formulation == "kkt" and not self.n_contacts

    @property
    def conservative(self) -> bool:
        """True for the forward model without a tip moment: its residual is the gradient of an
        energy, which the solver then minimises directly (selecting stable equilibria)."""
        return (
            self.formulation == "forward"
            and (self.tip_moment is None or not bool(self.tip_moment.any()))
            and not self.n_contacts
        )

    def energy(self, state: State) -> Tensor:
        """Total potential E_t = E_e + Σ Φ_i·d_i (B,) (non-dimensional), forward model."""
        return self.residual_and_energy(state)[2]

    def residual_and_energy(self, state: State) -> tuple[Tensor, Tensor, Tensor]:
        """(Fn, Ft, E_t) from one evaluation of the element terms (the merit of the energy mode)."""
        self, _ = self.on_shape(state.q)
        forces = self.element_forces(state)
        tt = TangentTerms(state.q, self.element_length, self.stiffness, forces, self.rest_curvature, False)
        rel = tt.omega if self.rest_curvature is None else tt.omega - self.rest_curvature
        energy = 0.5 * self.element_length * (rel * tt.moment).sum((1, 2)) + (tt.d * forces).sum((1, 2))
        Fn, Ft = self._residual(state, tt)
        return Fn, Ft, energy

    def tip_position(self, q: Tensor) -> Tensor:
        """r_n − r_0 (B, 3), units of L."""
        return element_displacements(q, self.element_length).sum(1)

    def evaluate(self, state: State, jacobian: bool = True):
        """Residual (Fn (B, n, m), Ft (B, g)) and, if asked, the BandedJacobian."""
        if self.formulation == "paper":
            return self._evaluate_paper(state, jacobian)
        q = state.q
        self, geometry = self.on_shape(q)
        B, n = q.shape[0], self.n
        tt = TangentTerms(
            q, self.element_length, self.stiffness, self.element_forces(state), self.rest_curvature, jacobian
        )
        Fn, Ft = self._residual(state, tt)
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
            Jy, Jty = Jt.mT, q.new_zeros(B, 3, 3)
        else:
            Jt, Jy, Jty = q.new_zeros(B, n, 0, 3), q.new_zeros(B, n, 3, 0), q.new_zeros(B, 0, 0)
        if self.n_contacts:
            Jc = self._contact_jacobian(tt)  # (B, n, m, 3)
            m, h0 = self.n_contacts, self.n_tip
            _, slope = self._contact_force_and_slope(tt.d)
            if geometry is not None:
                Jc, slope = self._stiffness_slots(state, tt, geometry, Jc, slope)
            Jt = torch.cat((Jt, slope[:, None, :, None] * Jc), dim=2)
            Jy = torch.cat((Jy, -Jc.mT), dim=3)  # ∂Fn/∂f = −(∂(n·r_c)/∂δ)ᵀ: the force's generalized force
            Jty = torch.cat(
                (
                    torch.cat((Jty, q.new_zeros(B, h0, m)), dim=2),
                    torch.cat((q.new_zeros(B, m, h0), torch.diag_embed(self._inv_rho().expand(B, m))), dim=2),
                ),
                dim=1,
            )
        return Fn, Ft, BandedJacobian(Jl, Jd, Ju, Jy, Jt, Jty)

    def on_shape(self, q: Tensor) -> tuple[RodProblem, tuple | None]:
        """With ``contact_geometry``: the problem with every slot on the exact geometry of the shape
        q (the candidate's point — a node, or the point of its segment closest to the cylinder, t
        recomputed — the outward normal there and the tangent plane through its surface point, so
        that the row's c is the signed distance φ and its Jacobian n·∂r_c/∂δ at fixed t, the
        envelope theorem), and per slot the terms of its stiffness slots (V (B, m, 3), cu, num,
        den (B, m), as assembly.exact_planes: κ = f·num/den, z = ∂(cu·V·r_c + own·n·d_e)/∂δ, for
        the slot's own kind taken from its reference) and its element e. Without: (self, None).
        The compiled finish's assembly.exact_planes."""
        G = self.contact_geometry
        if G is None:
            return self, None
        B, m, _ = G.shape
        n = self.n
        d = element_displacements(q, self.element_length)
        pos = torch.cat((torch.zeros_like(d[:, :1]), d.cumsum(1)), dim=1)
        cand = G[..., 8].round().long()
        real = cand >= 0
        c = cand.clamp_min(0)
        seg = c >= n
        e = torch.where(seg, c - n, c)
        a = pos.gather(1, e[..., None].expand(-1, -1, 3))
        b = pos.gather(1, (e + 1)[..., None].expand(-1, -1, 3))
        one = lambda x: x.reshape(B * m, 1, *x.shape[2:])  # noqa: E731  (each slot its own cylinder)
        cyl = Cylinders._derived(one(G[..., 0:3]), one(G[..., 3:6]), one(G[..., 6]), one(G[..., 7]),
                                 torch.ones(B * m, 1, dtype=torch.bool, device=q.device), one(G[..., 10]))  # fmt: skip
        t = closest_on_segments(cyl, one(a), one(b)).reshape(B, m)
        t = torch.where(seg, t, torch.ones_like(t))
        de = b - a
        x = a + t[..., None] * de
        phi, nrm = signed_distance(cyl, one(x))
        phi, nrm = phi.reshape(B, m), nrm.reshape(B, m, 3)
        el = torch.arange(n, device=q.device)
        W = torch.where(el == e[..., None], t[..., None], (el < e[..., None]).to(t.dtype))
        h = (nrm * x).sum(-1) - phi
        A, R, H, Q = G[..., 3:6], G[..., 6], G[..., 7], G[..., 10]
        v = torch.linalg.cross(A, nrm)
        rel = x - G[..., 0:3]
        ax = (rel * A).sum(-1)
        radial = rel - ax[..., None] * A
        rx = radial.norm(dim=-1)
        qr, qa = rx - (R - Q), ax.abs() - (H - Q)
        rim = (Q > 0) & (qr > 0) & (qa > 0) & (rx > 0)
        lateral = ~rim & (ax.abs() < H) & ((nrm * A).sum(-1).abs() < 1e-9)
        interior = seg & (t > 0) & (t < 1)
        # the mantle: ∇²φ = v vᵀ/ρ; the rim: n_r/ρ e_φ e_φᵀ + w wᵀ/o (exact_planes); a cap: none
        rho = phi + R
        vd = (v * de).sum(-1)
        o = torch.where(rim, torch.sqrt(qr * qr + qa * qa), torch.ones_like(qr))
        nr, na = qr / o, qa / o
        er = radial / torch.where(rim, rx, torch.ones_like(rx))[..., None]
        ea = torch.where(ax >= 0, 1.0, -1.0).to(ax.dtype)[..., None] * A
        fe = torch.linalg.cross(A, er)
        w = na[..., None] * er - nr[..., None] * ea
        k1 = nr / torch.where(rim, rx, torch.ones_like(rx))
        p = (k1 * (fe * de).sum(-1))[..., None] * fe + ((w * de).sum(-1) / o)[..., None] * w
        pd = (p * de).sum(-1)
        zero, one_ = torch.zeros_like(rho), torch.ones_like(rho)
        slide_m = lateral & interior & (vd != 0)
        slide_r = rim & interior & (pd != 0)
        terms = {  # kind: (V, cu, num, den)
            -1: (torch.where(rim[..., None], fe, v), one_, torch.where(rim, -nr, torch.where(lateral, -one_, zero)),
                 torch.where(rim, rx, torch.where(lateral, rho, one_))),
            -2: (torch.where(rim[..., None], p, v), torch.where(slide_m, vd / rho, one_),
                 torch.where(slide_m, rho, torch.where(slide_r, one_, zero)),
                 torch.where(slide_m, vd * vd, torch.where(slide_r, pd, one_))),
            -4: (w, one_, torch.where(rim, -one_, zero), o),
        }  # fmt: skip
        sub = dataclasses.replace(
            self,
            contact_weights=torch.where(real[..., None], W, torch.zeros_like(W)),
            contact_normals=torch.where(real[..., None], nrm, torch.zeros_like(nrm)),
            contact_offsets=torch.where(real, h, torch.zeros_like(h)),
        )
        return sub, (terms, e)

    def _stiffness_slots(self, state: State, tt: TangentTerms, geometry: tuple, Jc: Tensor, slope: Tensor):
        """Jc and slopes of the stiffness slots (compiled: assembly.stiffness_rows). A force f·n(r_c)
        turns with its point, ∂n/∂r = ∇²φ (on the mantle v vᵀ/ρ; on a rounded rim also the turn
        in the meridian plane, kind −4; on a cap none): the node rows gain −f·κ_i u_i u_iᵀ; a
        segment's closest point also slides (t with n·d_e = 0), which adds f/(p·d_e)·z zᵀ with
        p = ∇²φ d_e, z = ∂(n·d_e)/∂δ + ∂(p·r_c)/∂δ. Each rank-one κ·z zᵀ is a slot with no force
        and a zero row, Jacobian row (κ/ρ_p)·z and column −zᵀ: the step's elimination of its
        unknown puts κ·z zᵀ into the node block, which the banded block cannot hold."""
        terms, e = geometry
        G = self.contact_geometry
        B, m, _ = G.shape
        n = self.n
        cand = G[..., 8].round().long()
        ref = G[..., 9].round().long().clamp(0, m - 1)
        aux = (cand < 0) & (cand != -3)
        take = lambda x: x.gather(1, ref)  # noqa: E731
        take3 = lambda x: x.gather(1, ref[..., None].expand(-1, -1, x.shape[-1]))  # noqa: E731
        f = take(state.y[:, self.n_tip :])
        V, cu, num, den = (torch.zeros_like(x) for x in terms[-1])
        for kind, parts in terms.items():
            here = cand == kind
            V = torch.where(here[..., None], take3(parts[0]), V)
            cu, num, den = (torch.where(here, take(x), y) for x, y in zip(parts[1:], (cu, num, den), strict=True))
        den = torch.where(num != 0, den, torch.ones_like(den))
        kappa = torch.where(aux & (num != 0), f * num / den, torch.zeros_like(f))
        e_r = take(e)
        own = ((cand == -2)[..., None] & (torch.arange(n, device=f.device) == e_r[..., None])).to(f.dtype)
        V = (cu[..., None] * take3(self.contact_weights))[..., None] * V[:, :, None, :]
        V = V + own[..., None] * take3(self.contact_normals)[:, :, None, :]  # (B, m, n, 3) per element
        nDb = torch.einsum("bcek,bekj->becj", V, tt.Db)
        nDa = torch.einsum("bcek,bekj->becj", V, tt.Da)
        Jz = nDb + torch.cat((nDa[:, 1:], torch.zeros_like(nDa[:, :1])), dim=1)
        keep = aux & (kappa != 0)
        Jc = torch.where(aux[:, None, :, None], torch.where(keep[:, None, :, None], Jz, torch.zeros_like(Jz)), Jc)
        return Jc, torch.where(aux, kappa * self._inv_rho(), slope)

    def _inv_rho(self) -> Tensor:
        return (1.0 / self.contact_rho)[:, None]

    def _contact_jacobian(self, tt: TangentTerms) -> Tensor:
        """∂(n_c·r_c)/∂δ_j (B, n, m, 3): node j (free node index) moves elements j (as b) and j+1 (as a)."""
        W, N = self.contact_weights, self.contact_normals
        nDb = torch.einsum("bck,bekj->becj", N, tt.Db)  # (B, n, m, 3)
        nDa = torch.einsum("bck,bekj->becj", N, tt.Da)
        Wt = W.transpose(1, 2)[..., None]  # (B, n, m, 1)
        nxt = torch.cat((Wt[:, 1:] * nDa[:, 1:], torch.zeros_like(nDa[:, :1])), dim=1)
        return Wt * nDb + nxt

    def contact_gap(self, d: Tensor) -> Tensor:
        """c = n·(r_c − r_0) − h (B, m): the contact point's distance from its plane, units of L."""
        r = torch.einsum("bce,bek->bck", self.contact_weights, d)
        return (self.contact_normals * r).sum(-1) - self.contact_offsets

    def contact_engaged(self, d: Tensor) -> Tensor:
        """(B, m) bool: λ − ρc > 0, the branch of the augmented Lagrangian where the contact pushes."""
        if self.contact_frozen is not None:
            return self.contact_frozen
        return self.contact_multipliers - self.contact_gap(d) / self._inv_rho() > 0

    def _contact_force_and_slope(self, d: Tensor) -> tuple[Tensor, Tensor]:
        """The augmented-Lagrangian force max(0, λ − ρc) and its slope (0 or 1) with respect to
        λ − ρc, both (B, m); with ``contact_frozen`` the branch is the given one."""
        lam, rho = self.contact_multipliers, 1.0 / self._inv_rho()
        s = lam - self.contact_gap(d) * rho
        if self.contact_frozen is not None:
            return torch.where(self.contact_frozen, s, torch.zeros_like(s)), self.contact_frozen.to(s.dtype)
        return s.clamp_min(0.0), (s > 0).to(s.dtype)

    def _contact_rows(self, state: State, d: Tensor) -> Tensor:
        """(f − max(0, λ − ρc))/ρ (B, m), units of L: c + (f − λ)/ρ where engaged, f/ρ elsewhere."""
        f = state.y[:, self.n_tip :]
        force, _ = self._contact_force_and_slope(d)
        return (f - force) * self._inv_rho()

    def _moment_term(self, q: Tensor) -> Tensor | None:
        """v = R(q_n)ᵀτ (B, 3): the tip moment in the tip's body frame (forward model), or None."""
        if self.formulation != "forward" or self.tip_moment is None:
            return None
        return (quat.rotation_matrix(q[:, -1]).mT @ self.tip_moment[..., None])[..., 0]

    def _residual(self, state: State, tt: TangentTerms) -> tuple[Tensor, Tensor]:
        """Node residuals ½Q(q_j)ᵀ∂Π/∂q_j (minus the tip moment's generalized force), r_n − P
        (kkt) and the contact rows."""
        q = state.q
        Fn = tt.gb + torch.cat((tt.ga[:, 1:], torch.zeros_like(tt.ga[:, :1])), dim=1)  # free nodes 1..n
        v = self._moment_term(q)
        if v is not None:
            Fn = torch.cat((Fn[:, :-1], Fn[:, -1:] - v[:, None]), dim=1)
        Ft = tt.d.sum(1) - self.target if self.formulation == "kkt" else q.new_zeros(q.shape[0], 0)
        if self.n_contacts:
            rows = self._contact_rows(state, tt.d)
            if self.contact_geometry is not None:  # the stiffness slots' rows are zero (_stiffness_slots)
                cand = self.contact_geometry[..., 8]
                rows = torch.where((cand < 0) & (cand != -3), torch.zeros_like(rows), rows)
            Ft = torch.cat((Ft, rows), dim=1)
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
