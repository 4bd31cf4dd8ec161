"""Energy descent in contact: the forward model with conservative loads (issue #23), and the
inverse model with the tip held at its target (issue #24, :func:`inverse_descent`).

The contact loop (:mod:`.contact`, :mod:`.active_set`) solves the equilibrium equations in
contact by least squares, so nothing in it goes downhill: from a start near a saddle it may
converge to the saddle. This module minimises the total potential with the obstacles as a
penalty,

    Π(δ) = E_t(q) + Σ_c ½ κ max(0, −φ_c)²,

E_t = elastic + weight − f·r_tip (the forward problem's own energy, :meth:`RodProblem.energy`),
φ_c the signed distance to the (inflated) cylinders of each segment's point of least φ, its end
nodes included (so that Π is continuous, see :func:`_penalty`), for a growing κ
(:data:`KAPPAS`). Each step is a Newton step on a positive-definite modification of the Hessian
(the energy's exact banded Hessian plus the penalty's Gauss–Newton term κ·GᵀG, dense, its
eigenvalues replaced by their absolute values above a floor) plus, where the Hessian has a
negative eigenvalue, a step along that eigenvector downhill; a backtracking line search on Π
accepts only steps that decrease it. Every step goes down, so the answer is a local minimum of
Π (a saddle is left along its negative curvature). Its shape and penalty forces κ·max(0, −φ),
put on the contact loop's candidates, are the start of the exact contact solve (the caller's
entry point, warm in contact).

The inverse descent minimises the same Π (elastic + weight, no tip load) with the tip held by an
augmented Lagrangian, μ·(r_tip − target) + ½k‖r_tip − target‖², μ updated between stages: the
contact loop solves the KKT equations, so from near a saddle it returns to it, and a backbone
whose free shape lies deep in a cylinder is pulled apart by the exact normals rather than rolled
round; the penalty with a growing κ rolls it round.

Dense (3n × 3n per sample): meant for the few samples whose contact answer is a saddle or fails.
This module is the torch backend's (any device, one CPU thread); on the CPU the compiled backend
runs the same steps per sample in :mod:`torchcont.compiled.descent`.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import torch
from torch import Tensor

from ..model.obstacles import Cylinders, closest_on_segments
from ..model.rod import TangentTerms, element_displacements
from . import banded
from .contact import SEGMENT_END, _weights, segment_points
from .residuals import RodProblem, State

Closest = Callable[..., Tensor]  # (cyl, a, b, cutoff=) → t (B, K, N), as obstacles.closest_on_segments

KAPPAS = (1e2, 1e3, 1e4, 1e5)  # penalty stiffness per stage, F_ref/L (penetration ≈ force/κ)
STAGE_ITERATIONS = 200  # Newton steps per stage at most (rolling round a cylinder takes ~80 at κ = 10²)
STALL_WINDOW = 10  # a stage also ends where Π fell by less than STALL_FALL × max(|Π|, 1) over this many steps
STALL_FALL = 1e-6
MAX_ROTATION = 0.3  # rad: the largest element rotation of one step (a trust region)
CURVATURE_FLOOR = 1e-6  # × the energy Hessian's largest diagonal entry: eigenvalues are raised to it
NEGATIVE_STEP = 0.1  # rad: largest element rotation of the step along a negative eigenvector
ARMIJO = 1e-4
LENGTHS = 8  # step lengths 2⁻ᵏ tried per batched evaluation of the line search (3 rounds)
PROGRESS = 1e-13  # a step that lowers Π by less than this × max(|Π|, 1) ends the stage
SHORTEST = 2.0**-10  # and so does an accepted step length below this
GRADIENT_TOL = 1e-10  # ‖∇Π‖∞ (units of F_ref·L) where the last stage stops, if no negative curvature
STAGE_TOL = 1e-6  # the same for the stages before it
SADDLE_GRADIENT = 1e-4  # below this ‖∇Π‖∞ a negative curvature is followed by a step of its own
TIE_TOL = 1e-8  # |∇Π·v₀| ≤ this × ‖∇Π‖: no downhill side along v₀ (a symmetric start), v₀ by its own sign
# The shifted step (``shifted=True``): where H is indefinite and ‖∇Π‖∞ > SADDLE_GRADIENT, the Newton
# step on H + τI, τ = SHIFT_START × max|H_ii| × 4ᵏ for the first k (< 40) with a Cholesky factor,
# instead of the step on |H| (an eigendecomposition, ~30× a Cholesky factor at 3n = 60)
SHIFT_START = 1e-4


@dataclasses.dataclass
class Descent:
    """Outcome of :func:`penalty_descent` and :func:`inverse_descent`: quaternions (B, n+1, 4),
    penalty forces (B, K, 2n) of the contact candidates (units of F_ref), penetration (B,) the
    largest, units of L, the total potential Π of the last stage (B,); inverse only: the tip
    multiplier μ (B, 3) (tip force −μ, units of F_ref) and the tip's miss (B,), L."""

    quaternions: Tensor
    forces: Tensor
    penetration: Tensor
    energy: Tensor
    tip_multiplier: Tensor | None = None
    tip_miss: Tensor | None = None


def _penalty(
    cyl: Cylinders, q: Tensor, n: int, kappa: float, closest: Closest
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """(penalty energy (B,), forces p = κ·max(0, −φ) (B, K, n), and per segment s (C = K·n)
    the weights W (B, C, n) of r_s = Σ_e W[s, e]·d_e and the outward normals (B, C, 3), and the
    points' t (B, K, n)).

    Each segment is penalised at its own point of least φ, its end nodes included: that depth is
    continuous in the shape. The contact loop's candidates (a node, or a segment's closest point
    only where it is interior) are not: where a segment's closest point leaves its end node the
    segment's candidate turns on at the node's depth, and Π jumped by ½κ·φ² (the line search
    then found no decrease at κ = 10³ beyond a step of 10⁻⁵ rad). A node that is the deepest point
    of both its segments counts twice (continuous, and its mapped force is the sum: consistent);
    the resulting ripple of a sliding contact's penalty vanishes as κ grows."""
    d = element_displacements(q, 1.0 / n)
    pos = torch.cat((torch.zeros_like(d[:, :1]), torch.cumsum(d, 1)), 1)
    t, phi, normal = segment_points(cyl, pos, cutoff=0.0, closest=closest)  # a segment clear of a cylinder adds nothing
    on = cyl.mask.expand(phi.shape[:2])[..., None]  # an absent slot may hold NaN: nothing of it enters
    t, normal = torch.where(on, t, torch.ones_like(t)), torch.where(on[..., None], normal, torch.zeros_like(normal))
    depth = torch.where(on & torch.isfinite(phi), (-phi).clamp_min(0.0), torch.zeros_like(phi))
    e = torch.arange(n, device=q.device)
    W = _weights(e.repeat(phi.shape[1]), t.flatten(1), n)
    return 0.5 * kappa * (depth * depth).sum((1, 2)), kappa * depth, W, normal.flatten(1, 2), t


def _candidate_forces(p: Tensor, t: Tensor) -> Tensor:
    """The segments' forces p (B, K, n) on the contact loop's candidates (B, K, 2n): a point within
    SEGMENT_END of an end is that node's (node e is candidate e − 1; none for the base), else
    the segment's own (n + e)."""
    B, K, n = p.shape
    e = torch.arange(n, device=p.device).expand_as(p)
    c = torch.where(t >= 1.0 - SEGMENT_END, e, torch.where(t <= SEGMENT_END, e - 1, n + e))
    on = c >= 0
    out = p.new_zeros(B, K, 2 * n + 1)  # the last column takes the base's share
    return out.scatter_add_(2, torch.where(on, c, 2 * n), torch.where(on, p, torch.zeros_like(p)))[..., : 2 * n]


def _along(v: Tensor, W: Tensor, tt: TangentTerms) -> Tensor:
    """∂(v_c·r_c)/∂δ_j (B, C, n, 3) for fixed directions v (B, C, 3): free node j moves element j
    (as its second node) and element j + 1 (as its first)."""
    vDb = torch.einsum("bck,bekj->bcej", v, tt.Db)
    vDa = torch.einsum("bck,bekj->bcej", v, tt.Da)
    Wt = W[..., None]
    return Wt * vDb + torch.cat((Wt[:, :, 1:] * vDa[:, :, 1:], torch.zeros_like(vDa[:, :, :1])), dim=2)


def _hessian_terms(cyl: Cylinders, p: Tensor, W: Tensor, N: Tensor, tt: TangentTerms) -> tuple[Tensor, Tensor]:
    """The penalty's Hessian beyond the rod's own, (GᵀG, (p/ρ)·TᵀT) (B, 3n, 3n) each: G = ∂φ/∂δ of
    the penetrating candidates (to be scaled by κ) and the cylinder's curvature, T = ∂(t·r_c)/∂δ
    with t the circumferential direction and ρ ≈ the radius (the point is within its penetration
    of the surface); the rod's own curvature under the forces p is in its element forces."""
    B, K, C2 = p.shape
    pf = p.flatten(1)
    on = (pf > 0).to(pf.dtype)[..., None]
    G = _along(N, W, tt).flatten(2) * on  # (B, C, 3n)
    direction = torch.where(cyl.mask[..., None], cyl.direction, torch.zeros_like(cyl.direction))
    axis = direction[:, :, None, :].expand(B, K, C2, 3).flatten(1, 2)
    T = _along(torch.linalg.cross(axis, N), W, tt).flatten(2) * on
    radius = torch.where(cyl.mask, cyl.radius, torch.ones_like(cyl.radius))[:, :, None].expand(B, K, C2)
    radius = radius.flatten(1).clamp_min(1e-300)
    return G.mT @ G, T.mT @ ((pf / radius)[..., None] * T)


def _tip_terms(problem: RodProblem, q: Tensor, k_tip: float) -> tuple[Tensor, Tensor]:
    """(½k‖r_tip − target‖² (B,), r_tip − target (B, 3)) of the augmented-Lagrangian tip term; zeros
    for the forward problem (``problem.target`` None or ``k_tip`` 0)."""
    if problem.target is None or not k_tip:
        z = q.new_zeros(q.shape[0], 3)
        return z[:, 0], z
    miss = problem.tip_position(q) - problem.target
    return 0.5 * k_tip * (miss * miss).sum(1), miss


def _merit(problem: RodProblem, cyl: Cylinders, q: Tensor, kappa: float, k_tip: float, closest: Closest) -> Tensor:
    B = q.shape[0]
    e = problem.energy(State(q, q.new_zeros(B, 0)))
    return e + _penalty(cyl, q, problem.n, kappa, closest)[0] + _tip_terms(problem, q, k_tip)[0]


def _model(
    problem: RodProblem, q: Tensor, cyl: Cylinders, kappa: float, k_tip: float, closest: Closest
) -> tuple[Tensor, Tensor, Tensor]:
    """The Newton model of one step at q (B, n+1, 4): (∇Π (B, 3n), the Hessian (B, 3n, 3n), the
    eigenvalue floor (B, 1)). The Hessian is the energy's under the penalty forces and the tip
    term's k·(r_tip − target) as dead loads (its own curvature under them), symmetrised, plus the
    penalty's κ·GᵀG − (p/ρ)·TᵀT and the tip term's k·JᵀJ; the floor is CURVATURE_FLOOR × the
    energy Hessian's largest diagonal entry (κ would swamp a floor relative to the largest eigenvalue)."""
    n, B = problem.n, q.shape[0]
    st = State(q, q.new_zeros(B, 0))
    _, p, W, N, _ = _penalty(cyl, q, n, kappa, closest)
    _, miss = _tip_terms(problem, q, k_tip)
    # the penalty forces (and the tip term's k·(r_tip − target)) as dead loads on the rod: its
    # gradient and Hessian then hold them
    loaded = dataclasses.replace(
        problem,
        gravity_forces=problem.gravity_forces - torch.einsum("bce,bc,bck->bek", W, p.flatten(1), N),
        tip_force=problem.tip_force - k_tip * miss,
    )
    Fn, _, J = loaded.evaluate(st)
    H = banded.to_dense(J)
    H = 0.5 * (H + H.mT)
    floor = CURVATURE_FLOOR * H.diagonal(dim1=1, dim2=2).abs().amax(1, keepdim=True).clamp_min(1e-300)
    tt = TangentTerms(q, problem.element_length, problem.stiffness, loaded.element_forces(st), problem.rest_curvature)
    GG, TT = _hessian_terms(cyl, p, W, N, tt)
    H = H + kappa * GG - TT
    if k_tip:  # the tip term's Gauss–Newton part k·JᵀJ, J = ∂r_tip/∂δ (its curvature is in the loads)
        eye = torch.eye(3, dtype=q.dtype, device=q.device).expand(B, 3, 3)
        Jt = _along(eye, torch.ones_like(W[:, :3]), tt).flatten(2)  # (b, 3, 3n)
        H = H + k_tip * Jt.mT @ Jt
    return Fn.flatten(1), H, floor


def _minimise(
    problem: RodProblem,
    q: Tensor,
    cyl: Cylinders,
    kappa: float,
    k_tip: float,
    tol: float,
    closest: Closest,
    shifted: bool = False,
) -> Tensor:
    """One stage: minimise Π (+ the tip term ½k_tip‖r_tip − target‖², the tip force −μ of the
    augmented Lagrangian in ``problem.tip_force``) from ``q`` (B, n+1, 4), in place; (B,) its Π.
    ``shifted``: the step on H + τI (:data:`SHIFT_START`) where H is indefinite away from a
    stationary point."""
    n, B = problem.n, q.shape[0]
    zero_y = q.new_zeros(B, 0)
    ladder = 0.5 ** torch.arange(3 * LENGTHS, dtype=q.dtype, device=q.device)
    rounds = ladder.split(LENGTHS)
    pi = _merit(problem, cyl, q, kappa, k_tip, closest)
    active = torch.ones(B, dtype=torch.bool, device=q.device)
    history = pi.new_full((B, STALL_WINDOW), float("inf"))  # Π of the last steps, a ring
    for it in range(STAGE_ITERATIONS):
        rows = active.nonzero().squeeze(1)
        if not rows.numel():
            break
        sub, qs, cyl_r = problem.index(rows), q[rows], cyl.index(rows)
        st = State(qs, zero_y[rows])
        g, H, floor = _model(sub, qs, cyl_r, kappa, k_tip, closest)
        evals, V = torch.linalg.eigh(H)
        negative = evals[:, 0] < -floor[:, 0]
        gmax = g.abs().amax(1)
        done = (gmax <= tol) & ~negative
        d = -(V @ ((V.mT @ g[..., None]) / evals.abs().clamp_min(floor)[..., None]))[..., 0]
        # at a ~stationary point with negative curvature (a saddle): a step along it, downhill
        v0 = V[:, :, 0]
        # downhill along v0; where the slope along it is at rounding level (a symmetric start),
        # the sign of v0's largest component decides, so that a sample's answer does not depend on
        # its batch (the eigensolver's sign and the slope's rounding do)
        gv = (g * v0).sum(1)
        big = v0.gather(1, v0.abs().argmax(1, keepdim=True))[:, 0]
        tie = gv.abs() <= TIE_TOL * g.norm(dim=1)
        sign = torch.where(tie, torch.where(big >= 0, 1.0, -1.0), torch.where(gv > 0, -1.0, 1.0)).to(q.dtype)
        vmax = v0.reshape(-1, n, 3).norm(dim=-1).amax(1).clamp_min(1e-300)
        escape = negative & (gmax <= SADDLE_GRADIENT)
        d = d + torch.where(escape, NEGATIVE_STEP / vmax * sign, torch.zeros_like(sign))[:, None] * v0
        if shifted:  # as the kernel: where H − floor·I has no Cholesky factor (an eigenvalue ≤ floor)
            far = (evals[:, 0] <= floor[:, 0]) & (gmax > SADDLE_GRADIENT)
            if bool(far.any()):
                step, found = _shifted_step(H, g)
                d = torch.where((far & found)[:, None], step, d)  # no factor: the step on |H|, as the kernel
        dmax = d.reshape(-1, n, 3).norm(dim=-1).amax(1)
        d = d * (MAX_ROTATION / dmax.clamp_min(MAX_ROTATION))[:, None]
        slope = (g * d).sum(1)
        curv = torch.minimum((d * (H @ d[..., None])[..., 0]).sum(1), torch.zeros_like(slope))
        p0 = pi[rows]
        accepted = torch.zeros_like(done)
        new_q, new_pi, length = qs.clone(), p0.clone(), torch.zeros_like(p0)
        for lengths in rounds:  # backtracking: LENGTHS step lengths per batched evaluation
            ti = (~done & ~accepted).nonzero().squeeze(1)
            if not ti.numel():
                break
            M = lengths.numel()
            rep = ti.repeat_interleave(M)
            s = lengths.repeat(ti.numel())
            trial = sub.index(rep).retract(st.index(rep), d[rep].reshape(-1, n, 3), zero_y[rows][rep], s).q
            pt = _merit(sub.index(rep), cyl_r.index(rep), trial, kappa, k_tip, closest)
            model = ARMIJO * (s * slope[rep] + 0.5 * s * s * curv[rep])
            good = (torch.isfinite(pt) & (pt <= p0[rep] + model) & (pt < p0[rep])).reshape(-1, M)
            hit = good.any(1)
            pick = (torch.arange(ti.numel(), device=q.device) * M + good.to(torch.int8).argmax(1))[hit]
            accepted[ti[hit]] = True
            new_q[ti[hit]], new_pi[ti[hit]], length[ti[hit]] = trial[pick], pt[pick], s[pick]
        # Π no longer falling, or only by tiny steps (a kink where a candidate turns on or off)
        scale = new_pi.abs().clamp_min(1.0)
        stuck = accepted & ((p0 - new_pi <= PROGRESS * scale) | (length < SHORTEST))
        # or falling only by crumbs (a negative curvature that the penalty's kinks block)
        stuck |= history[rows, it % STALL_WINDOW] - new_pi <= STALL_FALL * scale
        history[rows, it % STALL_WINDOW] = new_pi
        q[rows], pi[rows] = new_q, new_pi
        # a stage ends where the gradient vanishes without negative curvature, or Π stops falling
        active[rows[done | ~accepted | stuck]] = False
    return pi


def _shifted_step(H: Tensor, g: Tensor) -> tuple[Tensor, Tensor]:
    """−(H + τI)⁻¹g (B, 3n), τ the first of SHIFT_START × max|H_ii| × 4ᵏ (k < 40) for which H + τI has a
    Cholesky factor, and where one has (B,) bool (the step is zero elsewhere)."""
    eye = torch.eye(H.shape[-1], dtype=H.dtype, device=H.device)
    top = H.diagonal(dim1=1, dim2=2).abs().amax(1).clamp_min(1e-300)
    L = torch.zeros_like(H)
    found = torch.zeros(H.shape[0], dtype=torch.bool, device=H.device)
    for k in range(40):
        Lk, info = torch.linalg.cholesky_ex(H + (SHIFT_START * 4.0**k * top)[:, None, None] * eye)
        ok = (info == 0) & ~found
        L = torch.where(ok[:, None, None], Lk, L)
        found |= ok
        if bool(found.all()):
            break
    d = -torch.cholesky_solve(g[..., None], torch.where(found[:, None, None], L, eye))[..., 0]
    return torch.where(found[:, None], d, torch.zeros_like(d)), found


def _one_thread(fn):
    """Run ``fn`` on one CPU thread: its tensors are a few samples of 3n numbers, where torch's
    intra-op threads only wait on each other (6× the CPU time of one thread; docs/model.md)."""

    @functools.wraps(fn)
    def run(*args, **kwargs):
        threads = torch.get_num_threads()
        if threads == 1:
            return fn(*args, **kwargs)
        torch.set_num_threads(1)
        try:
            return fn(*args, **kwargs)
        finally:
            torch.set_num_threads(threads)

    return run


def check_forward(problem: RodProblem) -> None:
    """Raises ValueError unless ``problem`` is what :func:`penalty_descent` (either backend) takes."""
    if not problem.conservative:
        raise ValueError("penalty_descent needs a conservative forward problem without contact slots")


def check_inverse(problem: RodProblem) -> None:
    """Raises ValueError unless ``problem`` is what :func:`inverse_descent` (either backend) takes."""
    if problem.formulation != "kkt" or problem.n_contacts:
        raise ValueError("inverse_descent needs an inverse (kkt) problem without contact slots")


@_one_thread
def penalty_descent(
    problem: RodProblem, q: Tensor, cyl: Cylinders, closest: Closest = closest_on_segments, shifted: bool = False
) -> Descent:
    """Minimise Π from the shapes ``q`` (B, n+1, 4) for each κ of :data:`KAPPAS` in turn.

    Args:
        problem: B conservative forward problems without contact slots (non-dimensional).
        q: the starts; q_0 is the base and stays.
        cyl: the obstacles of each sample, relative to the base, in L, inflated.
        closest: the backend's :func:`~torchcont.model.obstacles.closest_on_segments`.
        shifted: away from a stationary point, an indefinite Hessian takes the step on H + τI
            (:data:`SHIFT_START`) instead of the step on |H| (its eigendecomposition).
    """
    check_forward(problem)
    q = q.clone()
    for k, kappa in enumerate(KAPPAS):
        tol = GRADIENT_TOL if k == len(KAPPAS) - 1 else STAGE_TOL
        pi = _minimise(problem, q, cyl, kappa, 0.0, tol, closest, shifted)
    return _descent_of(q, cyl, problem.n, pi, None, None, closest)


def _descent_of(
    q: Tensor, cyl: Cylinders, n: int, pi: Tensor, y: Tensor | None, miss: Tensor | None, closest: Closest
) -> Descent:
    _, p, _, _, t = _penalty(cyl, q, n, KAPPAS[-1], closest)
    return Descent(q, _candidate_forces(p, t), p.amax((1, 2)) / KAPPAS[-1], pi, y, miss)


# The inverse descent's stages: (contact κ, tip stiffness k), F_ref/L; after each stage the tip
# multiplier takes the augmented-Lagrangian update μ ← μ + k·(r_tip − target), and the last stage is
# repeated up to TIP_ROUNDS times until the tip is within TIP_TOL of the target.
INVERSE_STAGES = ((1e2, 1e2), (1e3, 1e3), (1e4, 1e3), (1e5, 1e3))
TIP_ROUNDS = 4
TIP_TOL = 1e-5  # L: the tip's miss where the augmented Lagrangian stops (the exact solve finishes it)


@_one_thread
def inverse_descent(
    problem: RodProblem,
    q: Tensor,
    cyl: Cylinders,
    multiplier: Tensor,
    closest: Closest = closest_on_segments,
    shifted: bool = False,
) -> Descent:
    """Minimise the energy with the tip held at the target and the obstacles as a penalty.

    The inverse problem's energy (elastic + weight) with the tip constraint r_tip = target as an
    augmented Lagrangian, Π + μ·(r_tip − target) + ½k‖r_tip − target‖², minimised by the forward
    descent's steps (:func:`penalty_descent`: every step downhill, a saddle left along its negative
    curvature) for the (κ, k) of :data:`INVERSE_STAGES`, μ updated after each stage. Its answer (shape,
    penalty forces, μ) starts the exact contact solve warm; the stability test then decides.

    Args:
        problem: B inverse (kkt) problems without contact slots (non-dimensional).
        q: (B, n+1, 4) the starts; q_0 is the base and stays.
        cyl: the obstacles of each sample, relative to the base, in L, inflated.
        multiplier: (B, 3) the start's tip multiplier μ (the tip force is −μ), units of F_ref.
        closest: the backend's :func:`~torchcont.model.obstacles.closest_on_segments`.
        shifted: as :func:`penalty_descent`.

    Returns:
        :class:`Descent` with ``tip_multiplier`` (B, 3) μ and ``tip_miss`` (B,) ‖r_tip − target‖, L.
    """
    check_inverse(problem)
    fwd = dataclasses.replace(problem, formulation="forward", tip_force=-multiplier.clone(), tip_moment=None)
    q = q.clone()
    B = q.shape[0]
    pi, miss = q.new_zeros(B), q.new_zeros(B)
    live = torch.ones(B, dtype=torch.bool, device=q.device)
    stages = list(INVERSE_STAGES) + [INVERSE_STAGES[-1]] * (TIP_ROUNDS - 1)
    for k, (kappa, k_tip) in enumerate(stages):
        last = k >= len(INVERSE_STAGES) - 1
        rows = live.nonzero().squeeze(1)
        if not rows.numel():
            break
        sub, qr = fwd.index(rows), q[rows]
        tol = GRADIENT_TOL if last else STAGE_TOL
        pi[rows] = _minimise(sub, qr, cyl.index(rows), kappa, k_tip, tol, closest, shifted)
        off = sub.tip_position(qr) - sub.target
        q[rows], miss[rows] = qr, off.norm(dim=1)
        fwd.tip_force[rows] = sub.tip_force - k_tip * off  # μ ← μ + k·(r_tip − target)
        if last:  # the last stage is repeated for each row until its own tip is within TIP_TOL
            live[rows] = miss[rows] > TIP_TOL
    return _descent_of(q, cyl, problem.n, pi, -fwd.tip_force, miss, closest)
