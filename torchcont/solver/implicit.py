"""Gradients of converged equilibria by implicit differentiation.

A solve returns z* = (δ, y) with R(z*, θ) = 0: the node rotations δ (the chart q_j ⊗ Exp(δ_j)
at the returned shape, so δ* = 0), the tip multiplier μ (kkt) and the forces of the active
contacts, for inputs θ (targets, loads, rest curvature, robot tensors, cylinders). By the
implicit function theorem dz*/dθ = −J⁻¹ ∂R/∂θ with J = ∂R/∂z at z*, so the vector–Jacobian
product of any output o(z, θ) is

    ḡ_θ = ∂o/∂θᵀ v − ∂R/∂θᵀ λ,    Jᵀλ = ∂o/∂zᵀ v        (one adjoint solve per backward pass)

:func:`attach` builds z = z*.detach() + A(J, R(z*, θ)), where A's forward is zero and its backward
maps g ↦ −J⁻ᵀg: the outputs keep the solver's values and autograd does the rest (R is the torch
residual of :mod:`torchcont.residuals`, evaluated with the inputs' own tensors).

Contacts (Sect. 2.4): the contact set the solver ended with (multipliers > 0) is held fixed. Each
active contact is an equality row φ_k(r_c) = 0 on the exact cylinder (not its tangent plane) and
its force f·∇φ_k(r_c) acts at r_c, the node or the closest point of the segment (closed form for
the side of a cylinder), so that a cylinder's point, direction and radius are inputs like any other.

Robot parameters are Python floats in :class:`~torchcont.Robot`; :func:`parametrize` returns a
Robot that also carries tensors for some of them (their values are the floats, so validation and
the solver are unchanged) and gradients flow to those tensors.

Example:
    >>> import torch, torchcont as tc
    >>> target = torch.tensor([[300.0, 0.0, -800.0]], dtype=torch.float64, requires_grad=True)
    >>> sol = tc.solve(tc.Robot.paper(), target)
    >>> sol.tip_force.sum().backward()
    >>> target.grad.shape
    torch.Size([1, 3])
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from ..model import quaternion as quat
from ..model import rod
from ..model.obstacles import Cylinders, as_cylinders, closest_on_segments
from ..model.robot import Robot
from . import backends, banded
from .residuals import RodProblem, State
from .status import Status

__all__ = ["TensorRobot", "parametrize", "PARAMETERS"]

# Robot fields that may carry a tensor, and their shapes.
PARAMETERS = {
    "bending_stiffness": (),
    "torsional_stiffness": (),
    "weight_per_length": (),
    "base_position": (3,),
    "base_quaternion": (4,),
}
ACTIVE_FORCE = 1e-9  # a contact whose multiplier is above this × F_ref is in the active set
JVP_CHUNK = 16  # columns of the Jacobian per vectorised forward-mode pass (bounds memory)


@dataclasses.dataclass(frozen=True)
class TensorRobot(Robot):
    """A :class:`~torchcont.Robot` whose ``tensors`` give some parameters as (differentiable) tensors.

    Build it with :func:`parametrize`. The float fields hold the tensors' values, so everything
    that takes a Robot takes it; :func:`torchcont.solve` and :func:`torchcont.equilibrium` give
    gradients with respect to the tensors.
    """

    tensors: Mapping[str, Tensor] = dataclasses.field(default_factory=dict, compare=False, repr=False)

    def to_dict(self) -> dict:
        out = super().to_dict()
        out.pop("tensors", None)
        return out


def parametrize(robot: Robot, **tensors: Tensor) -> TensorRobot:
    """``robot`` with some parameters given as tensors, for gradients through solves.

    Args:
        robot: the robot.
        **tensors: any of ``bending_stiffness`` (N·mm², 0-d), ``torsional_stiffness`` (N·mm², 0-d),
            ``weight_per_length`` (N/mm, 0-d), ``base_position`` (3,) mm, ``base_quaternion`` (4,)
            (normalised inside). Floating-point tensors, usually with ``requires_grad=True``.

    Returns:
        A :class:`TensorRobot` whose float fields are the tensors' values.

    Raises:
        ValueError: an unknown name or a wrong shape. TypeError: not a floating-point tensor.

    Example:
        >>> import torch, torchcont as tc
        >>> EI = torch.tensor(2e4, dtype=torch.float64, requires_grad=True)
        >>> robot = tc.solver.implicit.parametrize(tc.Robot.paper(), bending_stiffness=EI)
        >>> robot.EI
        20000.0
    """
    values: dict[str, Any] = {}
    for name, t in tensors.items():
        if name not in PARAMETERS:
            raise ValueError(f"parametrize takes {sorted(PARAMETERS)}, got {name!r}")
        if not isinstance(t, Tensor) or not t.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got {type(t).__name__}")
        if tuple(t.shape) != PARAMETERS[name]:
            raise ValueError(f"{name} must have shape {PARAMETERS[name]}, got {tuple(t.shape)}")
        v = t.detach().cpu().tolist()
        values[name] = tuple(v) if isinstance(v, list) else v
    base = {f.name: getattr(robot, f.name) for f in dataclasses.fields(Robot)}
    base.update(values)
    return TensorRobot(**base, tensors=dict(tensors))


# ------------------------------------------------------------------------------------------------
# Which inputs need a gradient
# ------------------------------------------------------------------------------------------------


def _grad_tensors(x: Any) -> list[Tensor]:
    if isinstance(x, Tensor):
        return [x] if x.requires_grad else []
    if isinstance(x, Cylinders):
        return [t for t in (x.point, x.direction, x.radius, x.half_length) if t.requires_grad]
    if isinstance(x, TensorRobot):
        return [t for t in x.tensors.values() if t.requires_grad]
    return []


def needs_grad(arguments: Mapping[str, Any]) -> bool:
    """True when grad mode is on and an input of a solve requires a gradient."""
    if not torch.is_grad_enabled():
        return False
    names = ("robot", "targets", "tip_force", "tip_moment", "rest_curvature", "obstacles")
    return any(_grad_tensors(arguments.get(k)) for k in names)


def _detached(x: Any) -> Any:
    if isinstance(x, TensorRobot):  # the solver takes the floats
        return Robot(**{f.name: getattr(x, f.name) for f in dataclasses.fields(Robot)})
    if isinstance(x, Tensor):
        return x.detach()
    if isinstance(x, Cylinders):
        return Cylinders._derived(
            x.point.detach(),
            x.direction.detach(),
            x.radius.detach(),
            x.half_length.detach(),
            x.mask,
            x.rounding.detach(),
        )
    return x


def differentiate(name: str, fn, arguments: dict) -> Any:
    """Run the solver entry point ``fn`` on detached inputs and attach implicit gradients."""
    if arguments.get("formulation", "kkt") != "kkt":
        raise ValueError(f"gradients need formulation='kkt', got {arguments['formulation']!r}")
    sol = fn(**{k: _detached(v) for k, v in arguments.items()})
    return attach(name, sol, arguments)


# ------------------------------------------------------------------------------------------------
# The residual as a function of the unknowns and the inputs
# ------------------------------------------------------------------------------------------------


class _Adjoint(torch.autograd.Function):
    """Zero forward; backward g ↦ −J⁻ᵀg with ``solve(g) = (J⁻ᵀg, ok)`` (J constant). Samples that are
    not ``good`` (or whose J is singular) get zero gradients."""

    @staticmethod
    def forward(ctx, solve, good: Tensor, r: Tensor) -> Tensor:
        ctx.solve = solve
        ctx.save_for_backward(good)
        return torch.zeros_like(r)

    @staticmethod
    def backward(ctx, g: Tensor):
        (good,) = ctx.saved_tensors
        lam, ok = ctx.solve(torch.where(good[:, None], g, torch.zeros_like(g)))
        lam = torch.where((good & ok.to(good.device))[:, None], lam.to(g.dtype), torch.zeros_like(g))
        return None, None, -lam


@dataclasses.dataclass
class _Inputs:
    """Non-dimensional problem data as tensors (possibly requiring grad), batch B."""

    formulation: str
    n: int
    L: float
    F_ref: Tensor  # (B,) detached: the solver's scale
    stiffness: Tensor  # (B, 3)
    gravity_forces: Tensor  # (B, n, 3)
    q0: Tensor  # (B, 4)
    base: Tensor  # (B, 3) mm
    target: Tensor | None = None  # (B, 3) units of L relative to the base
    tip_force: Tensor | None = None  # (B, 3) / F_ref
    tip_moment: Tensor | None = None
    rest: Tensor | None = None  # (B, n, 3) ω0·L
    cyl: Cylinders | None = None  # non-dimensional, relative to the base, inflated

    def problem(self) -> RodProblem:
        """The free problem (no contact slots) of these inputs."""
        return RodProblem(
            formulation=self.formulation,
            n=self.n,
            stiffness=self.stiffness,
            gravity_forces=self.gravity_forces,
            target=self.target,
            tip_force=self.tip_force,
            tip_moment=self.tip_moment,
            rest_curvature=self.rest,
        )


def _robot_inputs(robot: Robot, B: int, dtype, device):
    tensors = robot.tensors if isinstance(robot, TensorRobot) else {}

    def get(name: str, value) -> Tensor:
        t = tensors.get(name)
        if t is None:
            return torch.as_tensor(value, dtype=dtype, device=device)
        return t.to(dtype=dtype, device=device)

    # each tensor is one value, or one per sample (leading B: calibration's per-sample Jacobians)
    EI = get("bending_stiffness", robot.EI).expand(B)
    GJ = get("torsional_stiffness", robot.GJ).expand(B)
    w = get("weight_per_length", robot.weight_per_length).expand(B)
    base = get("base_position", robot.base_position).expand(B, 3)
    qb = get("base_quaternion", robot.base_quaternion)
    qb = (qb / qb.norm(dim=-1, keepdim=True)).expand(B, 4)
    return EI, GJ, w, base, qb


def _gravity_forces(n: int, w: Tensor, L: float, g: Tensor) -> Tensor:
    """Φ of the weight alone (B, n, 3), N, for w (B,): the lumped weights of :func:`rod.node_weights`."""
    lump = torch.full((n,), L / n, dtype=g.dtype, device=g.device)
    lump[-1] *= 0.5
    below = torch.flip(torch.cumsum(torch.flip(lump, [0]), 0), [0])
    return -(w[:, None] * below)[:, :, None] * g


def _inputs(name: str, sol, args: Mapping[str, Any]) -> _Inputs:
    robot: Robot = args["robot"]
    n = int(args["n_elements"])
    q = sol.quaternions
    B, dtype, device = q.shape[0], q.dtype, q.device
    L = robot.length
    EI, GJ, w, base, qb = _robot_inputs(robot, B, dtype, device)
    g = torch.tensor(robot.gravity, dtype=dtype, device=device)

    def batch(x, trailing) -> Tensor | None:
        if x is None:
            return None
        t = x if isinstance(x, Tensor) else torch.as_tensor(x, dtype=dtype, device=device)
        t = t.to(dtype)
        if tuple(t.shape) == trailing:
            t = t[None]
        return t.expand(B, *trailing)

    rest = batch(args.get("rest_curvature"), (n, 3))
    f = tau = None
    if name == "solve":
        F_ref = torch.full((B,), robot.EI / L**2 + robot.weight_per_length * L, dtype=dtype, device=device)
    else:
        f = batch(args.get("tip_force"), (3,))
        tau = batch(args.get("tip_moment"), (3,))
        f = f if f is not None else q.new_zeros(B, 3)
        tau = tau if tau is not None else q.new_zeros(B, 3)
        F_ref = robot.EI / L**2 + robot.weight_per_length * L + f.detach().norm(dim=-1) + tau.detach().norm(dim=-1) / L
        if rest is not None:
            F_ref = F_ref + robot.EI * rest.detach().norm(dim=-1).amax(-1) / L
    scale = F_ref[:, None] * L * L
    inp = _Inputs(
        formulation="kkt" if name == "solve" else "forward",
        n=n,
        L=L,
        F_ref=F_ref,
        stiffness=torch.stack((EI, EI, GJ), -1) / scale,
        gravity_forces=_gravity_forces(n, w, L, g) / F_ref[:, None, None],
        q0=qb,
        base=base,
        rest=None if rest is None else rest * L,
    )
    if name == "solve":
        inp.target = (batch(args["targets"], (3,)) - base) / L
    else:
        inp.tip_force = f / F_ref[:, None]
        inp.tip_moment = tau / (F_ref[:, None] * L)
    obstacles = args.get("obstacles")
    if obstacles is not None and not (isinstance(obstacles, (tuple, list)) and len(obstacles) == 0):
        c = as_cylinders(obstacles, B, dtype, device)
        if c is not None:
            direction = c.direction / c.direction.norm(dim=-1, keepdim=True)
            inp.cyl = Cylinders._derived(
                (c.point - base[:, None]) / L,
                direction,
                (c.radius + 0.5 * robot.diameter) / L,
                (c.half_length + 0.5 * robot.diameter) / L,  # the Minkowski inflation, as Cylinders.scaled
                c.mask,
                (c.rounding + 0.5 * robot.diameter) / L,
            )
    return inp


@dataclasses.dataclass
class _Contacts:
    """The active contact set, M slots per sample: obstacle k, candidate c (as in contact.py)."""

    k: Tensor  # (B, M) long
    c: Tensor  # (B, M) long: c < n is node c+1, c ≥ n the interior of segment c − n
    on: Tensor  # (B, M) bool
    f: Tensor  # (B, M) force magnitude at the solution, units of F_ref
    # finite cylinders: a segment slot's closest point t* at the solution and the curvature of φ
    # along its segment there (1 where t* is not an interior minimum: no Newton step), see _finite_t
    t: Tensor | None = None
    g2: Tensor | None = None


def _active_contacts(sol, F_ref: Tensor, n: int) -> _Contacts | None:
    lam = sol.contact_multipliers  # (B, K, 2n), N
    if lam.numel() == 0:
        return None
    B, K, C = lam.shape
    flat = (lam / F_ref[:, None, None]).reshape(B, K * C)
    on = flat > ACTIVE_FORCE
    M = int(on.sum(1).max())
    if M == 0:
        return None
    order = torch.argsort((~on).to(torch.int8), dim=1, stable=True)[:, :M]
    sel = on.gather(1, order)
    return _Contacts(
        order // C, order % C, sel, torch.where(sel, flat.gather(1, order), torch.zeros_like(sel, dtype=flat.dtype))
    )


def _gather_cyl(cyl: Cylinders, k: Tensor):
    """Cylinder k (B, M) of each slot: point, direction (B, M, 3), radius, half_length, rounding (B, M)."""
    idx3 = k[..., None].expand(*k.shape, 3)
    return (
        cyl.point.gather(1, idx3),
        cyl.direction.gather(1, idx3),
        cyl.radius.gather(1, k),
        cyl.half_length.gather(1, k),
        cyl.rounding.gather(1, k),
    )


def _phi_normal(x: Tensor, p: Tensor, a: Tensor, R: Tensor, H: Tensor, Q: Tensor) -> tuple[Tensor, Tensor]:
    """Signed distance (…) and outward normal (…, 3) of cylinders (p, a, R, H, rounding Q) at points
    x (the formulas of :func:`torchcont.obstacles.signed_distance`, differentiable)."""
    v = x - p
    s = (v * a).sum(-1)
    radial = v - s[..., None] * a
    tiny = torch.finfo(x.dtype).tiny  # 1e-300 underflows to 0 in float32
    rho = radial.norm(dim=-1).clamp_min(tiny)
    e_r = radial / rho[..., None]
    dr, da = rho - R, s.abs() - H
    e_a = torch.where(s[..., None] >= 0, a, -a)
    corner = (dr + Q > 0) & (da + Q > 0)
    dr_p, da_p = (dr + Q).clamp_min(0), (da + Q).clamp_min(0)
    outside = torch.sqrt(dr_p * dr_p + da_p * da_p).clamp_min(tiny)
    phi = torch.where(corner, outside - Q, torch.maximum(dr, da))
    nc = (dr_p[..., None] * e_r + da_p[..., None] * e_a) / outside[..., None]
    normal = torch.where(corner[..., None], nc, torch.where((dr >= da)[..., None], e_r, e_a))
    return phi, normal


def _slot_ends(inp: _Inputs, con: _Contacts, d: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(element e (B, M), its start node r_e and displacement d_e (B, M, 3)) of each contact slot."""
    r = torch.cat((torch.zeros_like(d[:, :1]), torch.cumsum(d, 1)), 1)  # nodes rel. base (B, n+1, 3)
    e = torch.where(con.c >= inp.n, con.c - inp.n, con.c)
    idx3 = e[..., None].expand(*e.shape, 3)
    return e, r.gather(1, idx3), d.gather(1, idx3)


def _slot_geometry(inp: _Inputs, con: _Contacts, ra: Tensor, de: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(t (B, M), φ (B, M), normal (B, M, 3)) of slots on the segments r_e + t·d_e: nodes at t = 1,
    segment candidates at the point of the segment closest to the cylinder: in closed form on an
    infinite one (the closest point of the line to the axis, clamped inside), on a finite one one
    Newton step on the slope ∇φ·d_e from the solver's point t* (exact in value and first derivative)."""
    p, a, R, H, Q = _gather_cyl(inp.cyl, con.k)
    va = ra - p
    rva = va - (va * a).sum(-1, keepdim=True) * a
    rab = de - (de * a).sum(-1, keepdim=True) * a
    t_seg = (-(rva * rab).sum(-1) / (rab * rab).sum(-1).clamp_min(1e-300)).clamp(0.0, 1.0)
    if con.t is not None:
        _, nrm = _phi_normal(ra + con.t[..., None] * de, p, a, R, H, Q)
        t_seg = torch.where(torch.isfinite(H), con.t - (nrm * de).sum(-1) / con.g2, t_seg)
    t = torch.where(con.c >= inp.n, t_seg, torch.ones_like(t_seg))
    phi, normal = _phi_normal(ra + t[..., None] * de, p, a, R, H, Q)
    return t, phi, normal


def _finite_t(inp: _Inputs, con: _Contacts, d: Tensor) -> _Contacts:
    """``con`` with the closest points t* of its segment slots on finite cylinders at the shape of
    displacements ``d`` (the solver's golden section and Newton steps, detached) and the curvature
    g2 = d²φ/dt² there (central differences of the slope). _slot_geometry's Newton step from t*
    then carries ∂t/∂(shape, cylinder) = −∂(∇φ·d_e)/∂(·) / g2 (the slope is 0 at t*)."""
    p, a, R, H, Q = _gather_cyl(inp.cyl, con.k)
    finite = torch.isfinite(H) & (con.c >= inp.n)
    if not bool(finite.any()):
        return con
    _, ra, de = _slot_ends(inp, con, d)
    B, M = con.k.shape
    flat = Cylinders._derived(
        p.reshape(B * M, 1, 3), a.reshape(B * M, 1, 3), R.reshape(B * M, 1), H.reshape(B * M, 1),
        torch.ones(B * M, 1, dtype=torch.bool, device=d.device), Q.reshape(B * M, 1),
    )  # fmt: skip
    t = closest_on_segments(flat, ra.reshape(B * M, 1, 3), (ra + de).reshape(B * M, 1, 3)).reshape(B, M)

    def slope(tt: Tensor) -> Tensor:
        return (_phi_normal(ra + tt[..., None] * de, p, a, R, H, Q)[1] * de).sum(-1)

    h = 1e-6
    g2 = (slope(t + h) - slope(t - h)) / (2 * h)
    newton = finite & (t > h) & (t < 1 - h) & (g2 > 1e-8 * (de * de).sum(-1))
    return dataclasses.replace(con, t=torch.where(finite, t, 0.0), g2=torch.where(newton, g2, math.inf))


def _contact_geometry(inp: _Inputs, con: _Contacts, d: Tensor):
    """Weights W (B, M, n), segment parameter t (B, M), element e, gap φ (B, M), normal (B, M, 3) of each slot."""
    e, ra, de = _slot_ends(inp, con, d)
    t, phi, normal = _slot_geometry(inp, con, ra, de)
    el = torch.arange(inp.n, device=d.device)
    W = torch.where(el == e[..., None], t[..., None], (el < e[..., None]).to(d.dtype))
    return W, t, e, phi, normal


class _Residual:
    """R(z; θ) (B, N) with z = (δ (B, 3n), y (B, h), f (B, M)) at the solver's shape q*."""

    def __init__(self, inp: _Inputs, q_star: Tensor, y_star: Tensor, con: _Contacts | None) -> None:
        self.inp, self.q_star, self.con = inp, q_star[:, 1:].detach(), con
        self.n = inp.n
        self.h = 3 if inp.formulation == "kkt" else 0
        self.M = 0 if con is None else con.k.shape[1]
        if self.M and inp.cyl is not None:
            with torch.no_grad():
                self.con = _finite_t(_detach_inputs(inp), con, _displacements(q_star.detach(), 1.0 / inp.n))
        self.z_star = torch.cat(
            (q_star.new_zeros(q_star.shape[0], 3 * self.n), y_star[:, : self.h].detach())
            + (() if con is None else (con.f,)),
            dim=1,
        )

    def split(self, z: Tensor):
        n3, h = 3 * self.n, self.h
        return z[:, :n3].unflatten(1, (self.n, 3)), z[:, n3 : n3 + h], z[:, n3 + h :]

    def quaternions(self, z: Tensor) -> Tensor:
        delta = self.split(z)[0]
        qf = quat.multiply(self.q_star, quat.exp_map(delta))
        qf = qf / qf.norm(dim=-1, keepdim=True)
        return torch.cat((self.inp.q0[:, None], qf), dim=1)

    def __call__(self, z: Tensor, inp: _Inputs | None = None):
        """(R (B, N), extras) at z; extras hold the contact geometry for the outputs."""
        inp = inp or self.inp
        _, y, f = self.split(z)
        q = self.quaternions(z) if inp is self.inp else self._with_q0(z, inp)
        problem = inp.problem()
        state = State(q, y)
        forces = problem.element_forces(state)
        extras = None
        if self.M:
            d = _displacements(q, 1.0 / inp.n)  # torch, not the compiled kernel: dual numbers pass
            W, t, e, phi, normal = _contact_geometry(inp, self.con, d)
            fm = torch.where(self.con.on, f, torch.zeros_like(f))
            forces = forces - torch.einsum("bce,bc,bck->bek", W, fm, normal)  # Eqs. 34–36
            rows = torch.where(self.con.on, phi, f)  # φ = 0 where active; f = 0 in empty slots
            extras = (t, e, fm, normal)
        tt = rod.TangentTerms(q, 1.0 / inp.n, inp.stiffness, forces, inp.rest, False)
        Fn, Ft = problem._residual(state, tt)
        parts = [Fn.flatten(1), Ft]
        if self.M:
            parts.append(rows)
        return torch.cat(parts, dim=1), extras

    def _with_q0(self, z: Tensor, inp: _Inputs) -> Tensor:
        q = self.quaternions(z)
        return torch.cat((inp.q0[:, None], q[:, 1:]), dim=1)

    def adjoint(self, backend: backends.Backend):
        """g ↦ (J⁻ᵀg, ok (B,)) at z*: without contacts the backend's banded Jacobian and its adjoint
        solve (O(n) per sample where compiled); with contacts the dense :meth:`jacobian`."""
        if self.M:
            J = self.jacobian()
            return lambda g: backends.dense_adjoint(J, g)
        inp = _detach_inputs(self.inp)
        z0 = self.z_star.detach()
        Jb = backend.jacobian(inp.problem(), State(self.quaternions(z0), self.split(z0)[1]))
        return lambda g: backend.adjoint(Jb, g)

    def theta_residual(self, inp: _Inputs) -> Tensor:
        """A tensor with R's derivatives with respect to the inputs at z* (its value is unused: the
        adjoint's forward is zero). Where only the target needs a gradient it is the tip rows' −P
        alone, else the whole torch residual."""
        c = inp.cyl
        cyl = () if c is None else (c.point, c.direction, c.radius, c.half_length, c.rounding)
        rows = (inp.stiffness, inp.gravity_forces, inp.q0, inp.rest, inp.tip_force, inp.tip_moment, *cyl)
        if any(t is not None and t.requires_grad for t in rows):
            return self(self.z_star, inp)[0]
        B = self.z_star.shape[0]
        parts = [self.z_star.new_zeros(B, 3 * self.n)]
        if self.h:
            parts.append(-inp.target)  # R_t = r_n − P
        parts.append(self.z_star.new_zeros(B, self.M))
        return torch.cat(parts, 1)

    def jacobian(self) -> Tensor:
        """∂R/∂z at z* (B, N, N) of a problem with contacts: the solver's analytic Jacobian
        (:meth:`RodProblem.evaluate`) with the contacts at their points and normals, plus the terms
        of the points and normals that move with the shape (forward-mode autograd of the contact
        geometry over the 3n element displacements only)."""
        inp = _detach_inputs(self.inp)
        z0 = self.z_star.detach()
        n, h, M = self.n, self.h, self.M
        delta, y, f = self.split(z0)
        q = self.quaternions(z0)
        B = q.shape[0]
        problem = inp.problem()
        if not M:
            return banded.to_dense(problem.evaluate(State(q, y))[2])
        on = self.con.on
        d = _displacements(q, 1.0 / n)
        W, t, e, phi, normal = _contact_geometry(inp, self.con, d)
        fm = torch.where(on, f, torch.zeros_like(f))
        zeros = torch.zeros_like(fm)
        problem = dataclasses.replace(
            problem,
            contact_weights=torch.where(on[..., None], W, torch.zeros_like(W)),
            contact_normals=torch.where(on[..., None], normal, torch.zeros_like(normal)),
            contact_offsets=zeros,
            contact_multipliers=zeros,
            contact_rho=torch.ones_like(fm[:, 0]),
            contact_frozen=on,
        )
        state = State(q, torch.cat((y, fm), 1))
        J = banded.to_dense(problem.evaluate(state)[2])
        tt = rod.TangentTerms(q, 1.0 / n, problem.stiffness, problem.element_forces(state), inp.rest, True)
        # E[e, :, j, :] = ∂d_e/∂δ_j (B, n, 3, 3n): element e moves with nodes e (a) and e + 1 (b)
        E = q.new_zeros(B, n, 3, n, 3)
        el = torch.arange(n, device=q.device)
        E[:, el, :, el] = tt.Db.permute(1, 0, 2, 3)
        E[:, el[1:], :, el[1:] - 1] = tt.Da[:, 1:].permute(1, 0, 2, 3)
        E = E.reshape(B, n, 3, 3 * n)

        # the slot geometry depends on the shape through (r_e, d_e) only: 6 forward-mode columns
        _, ra, de = _slot_ends(inp, self.con, d)

        def geometry(u: Tensor) -> Tensor:
            t_, ph, nr = _slot_geometry(inp, self.con, u[..., :3], u[..., 3:])
            return torch.cat((t_[..., None], ph[..., None], nr), -1)  # (B, M, 5)

        u0 = torch.cat((ra, de), -1)
        basis = torch.eye(6, dtype=q.dtype, device=q.device)[:, None, None, :].expand(6, B, M, 6)
        G = torch.func.vmap(lambda v: torch.func.jvp(geometry, (u0,), (v,))[1])(basis)  # (6, B, M, 5)
        idx = e[..., None, None].expand(B, M, 3, 3 * n)
        Ebefore = torch.cat((torch.zeros_like(E[:, :1]), torch.cumsum(E, 1)[:, :-1]), 1)  # ∂r_e/∂δ
        G = torch.einsum("cbmk,bmcj->bmkj", G[:3], Ebefore.gather(1, idx)) + torch.einsum(
            "cbmk,bmcj->bmkj", G[3:], E.gather(1, idx)
        )  # ∂(t, φ, normal)/∂δ (B, M, 5, 3n)
        Tdelta, Pdelta, Ndelta = G[:, :, 0], G[:, :, 1], G[:, :, 2:]
        X = torch.einsum("bme,bekj->bmkj", W, E)  # ∂r_c/∂δ at fixed t (B, M, 3, 3n)
        seg = (self.con.c >= n).to(q.dtype)
        Y = E.gather(1, e[..., None, None].expand(B, M, 3, 3 * n)) * seg[..., None, None]  # ∂²r_c/∂t∂δ
        nY = torch.einsum("bmk,bmkj->bmj", normal, Y)
        corr = torch.einsum("bm,bmki,bmkj->bij", fm, X, Ndelta) + torch.einsum("bm,bmi,bmj->bij", fm, nY, Tdelta)
        n3 = 3 * n
        J[:, :n3, :n3] -= corr
        rows = slice(n3 + h, n3 + h + M)
        J[:, rows, :] = 0.0
        J[:, rows, :n3] = torch.where(on[..., None], Pdelta, torch.zeros_like(Pdelta))
        J[:, rows, n3 + h :] = torch.diag_embed((~on).to(q.dtype))
        return J

    def jacobian_autograd(self) -> Tensor:
        """∂R/∂z at z* (B, N, N) by forward-mode autograd of the whole residual (slow; tests)."""
        inp = _detach_inputs(self.inp)
        z0 = self.z_star.detach()
        N = z0.shape[1]
        B = z0.shape[0]

        def column(v: Tensor) -> Tensor:
            return torch.func.jvp(lambda z: self(z, inp)[0], (z0,), (v,))[1]

        basis = torch.eye(N, dtype=z0.dtype, device=z0.device)[:, None, :].expand(N, B, N)
        cols = torch.func.vmap(column, chunk_size=JVP_CHUNK)(basis)  # (N, B, N_out)
        return cols.permute(1, 2, 0)


def _displacements(q: Tensor, lr: float) -> Tensor:
    _, S = rod.bases(q.dtype, q.device)
    a, b = q[:, :-1], q[:, 1:]
    Sa = torch.einsum("kij,bnj->bnki", S, a)
    Sb = torch.einsum("kij,bnj->bnki", S, b)
    quad = (a[:, :, None, :] * (Sa + Sb)).sum(-1) + (b[:, :, None, :] * Sb).sum(-1)
    return quad * (lr / 3.0)


def _detach_inputs(inp: _Inputs) -> _Inputs:
    kw = {}
    for f in dataclasses.fields(inp):
        v = getattr(inp, f.name)
        kw[f.name] = _detached(v)
    return _Inputs(**kw)


# ------------------------------------------------------------------------------------------------
# Attaching the gradients to a Solution
# ------------------------------------------------------------------------------------------------


def attach(name: str, sol, args: Mapping[str, Any]):
    """``sol`` with positions, quaternions, tip_force, contact_forces, curvature and tip_error
    replaced by tensors of the same values that carry implicit gradients to the inputs in ``args``
    (the bound arguments of :func:`torchcont.solve` (``name="solve"``) or :func:`torchcont.equilibrium`).

    Samples that did not converge (or are INFEASIBLE) get zero gradients.
    """
    inp = _inputs(name, sol, args)
    # the solver's y at the end: μ = −tip_force/F_ref (kkt)
    y_star = -sol.tip_force.detach() / inp.F_ref[:, None] if name == "solve" else sol.tip_force.new_zeros(len(sol), 0)
    con = None
    if inp.cyl is not None:
        con = _active_contacts(sol, inp.F_ref, inp.n)
    res = _Residual(inp, sol.quaternions, y_star, con)
    good = sol.status == int(Status.CONVERGED)
    with torch.enable_grad():
        R = res.theta_residual(inp)
        if R.requires_grad:  # else no input moves the answer: nothing to solve
            backend = backends.select(
                args.get("backend", "auto"),
                sol.quaternions.device,
                sol.quaternions.dtype,
                inp.formulation,
                inp.n,
                inp.tip_moment,
            )  # the backend of the solve (solver/backends.py)
            z = res.z_star + _Adjoint.apply(res.adjoint(backend), good, R)
        else:
            z = res.z_star
        # outputs as functions of z and the inputs (their values are the solver's)
        extras = res(z, inp)[1] if res.M else None  # contact points, normals and forces at z
        q = res.quaternions(z)
        n, L = inp.n, inp.L
        d = _displacements(q, L / n)
        pos = torch.cat((inp.base[:, None], inp.base[:, None] + torch.cumsum(d, 1)), 1)
        out = {"positions": pos, "quaternions": q, "curvature": rod.curvature(q, L / n)}
        if name == "solve":
            out["tip_force"] = -res.split(z)[1] * inp.F_ref[:, None]
            target = args["targets"]
            target = target if isinstance(target, Tensor) else torch.as_tensor(target, dtype=q.dtype)
            out["tip_error"] = (pos[:, -1] - target.to(q.dtype).reshape(-1, 3)).norm(dim=-1)
        else:
            out["tip_force"] = inp.tip_force * inp.F_ref[:, None]
        if extras is not None:
            t, e, fm, normal = extras
            force = (fm * inp.F_ref[:, None])[..., None] * normal  # (B, M, 3), N
            seg = res.con.c >= n
            lo = torch.where(seg, 1.0 - t, torch.zeros_like(t))[..., None] * force
            nodes = q.new_zeros(len(sol), n + 1, 3)
            nodes = nodes.scatter_add(1, e[..., None].expand(-1, -1, 3), lo)
            nodes = nodes.scatter_add(1, (e + 1)[..., None].expand(-1, -1, 3), force - lo)
            out["contact_forces"] = nodes
    # the solver's values, with the model's derivatives (they agree to the solver's tolerance; the
    # contact forces it reports sit on planes one outer iteration old)
    out = {k: getattr(sol, k) + (v - v.detach()) for k, v in out.items()}
    return dataclasses.replace(sol, **out)
