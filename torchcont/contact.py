"""Cylinder contact: the augmented-Lagrangian interference loop of Table 2, batched (Sect. 2.4).

Table 2 solves the free problem, collects the "interference nodes" Ω (nodes inside an obstacle),
then alternates LM solves of Eq. 48 with multiplier updates until Ω is empty. torchcont keeps that
loop and its parameters (ρ = 2, λ⁽⁰⁾ = 0, K = 10 outer iterations, :class:`ContactConfig`) and
corrects it where the text is not a working method (seed notes 4–6):

* Ω holds nodes **and segments** (seed note 6): the interior point of each backbone segment
  closest to the obstacle is a candidate too, so a chord cannot cut a corner of the cylinder. A
  contact at the point r_e + t·d_e of segment e shares its force with nodes e and e+1 as
  (1 − t, t), which is where ``Solution.contact_forces`` puts it.
* Each candidate in Ω (those within ``band`` of an obstacle, or carrying force) is a force
  f ≥ 0 along the outward normal n, an unknown of the inner LM solve next to the tip multiplier,
  with the row

      (f − max(0, λ − ρc))/ρ = 0,   c = n·r_c − h          (Eq. 48's ρc − λ⁽ᵏ⁾ = 0, completed)

  where n·r = h is the obstacle's tangent plane at the contact point: f = λ − ρc where the
  contact pushes (the augmented-Lagrangian force), f = 0 where it does not — complementarity
  inside the solve, no pulling, no force across a gap. The multiplier update is λ ← max(0, λ − ρc),
  the standard one (seed note 4; Eq. 47's |ρc − λ| is not). The plane is a supporting half-space
  of the convex cylinder, so the row's Jacobian is exact and a point on its outer side is never
  inside; the plane follows the contact point from one outer iteration to the next.
* ρ grows by ``rho_growth`` for the samples whose constraint violation fell by less than 4× in an
  outer iteration (the usual safeguard; with Table 2's fixed ρ = 2 the loop needs far more than K
  iterations to reach 0.001 mm for the soft paper robot).
* The inner solves use Marquardt's scaling; one that stalls on a kink of the max is re-solved with
  the branches frozen, and one that stalls below ``stall_tol`` counts as converged.
* A previous contact solution (its multipliers) can start the loop in contact (``multipliers``).

A sample is done when its inner solve converged, nothing penetrates by more than
``penetration_tol``, every contact that carries force is within ``gap_tol`` of the surface, and no
force unknown pulls or pushes where the contact is free (``force_tol``). The forces reported are
those of the last inner solve on its planes: the returned shape balances them exactly.
Each sample leaves the loop when it is done; the others go on.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from . import kernels, rod
from .obstacles import Cylinders, closest_on_segments, signed_distance
from .residuals import RodProblem, State

if TYPE_CHECKING:
    from . import lm

FORCE_TOL_FLOAT32 = 1e-3  # F_ref: in float32 the rows pin the forces only to ρ × 2e-5
INEXACT_ABOVE = 10.0  # inner solves may be inexact while the violation exceeds this × penetration_tol
_BOOL_FIELDS = ("marquardt", "cold_restart", "damping_retry", "resume")
_INT_FIELDS = ("max_outer", "inner_max_iterations", "stall_iterations", "frozen_stall_iterations")
SEGMENT_END = 1e-3  # a segment's closest point within this of an end is that node's contact


@dataclasses.dataclass(frozen=True)
class ContactConfig:
    """Parameters of the contact loop (Table 2).

    Attributes:
        rho: initial penalty ρ (Table 2: 2), in units of F_ref/L (F_ref = EI/L² + wL).
        multiplier: initial multiplier λ⁽⁰⁾ (Table 2: 0), units of F_ref.
        max_outer: outer iterations K (Table 2: 10).
        rho_growth: factor on ρ when a sample's violation fell by less than 1/``rho_progress`` in an
            outer iteration (1: Table 2's fixed ρ).
        rho_progress: the violation must fall to this share of its previous value in an outer
            iteration, or ρ grows (0.25: by 4×).
        rho_max: upper bound of ρ.
        penetration_tol: largest accepted penetration of any node or segment, mm.
        gap_tol: largest accepted gap under a contact that carries force, mm. (Both 0.01 mm, issue
            #3's acceptance level, since the ``force_tol`` test of 2026-12-15: at 0.001 mm that
            test leaves 94–96 % of the benchmark's targets converged, docs/model.md.)
        band: candidates closer to an obstacle than this (mm) get a contact slot in the next
            solve, so that the backbone can slide into contact within one solve (measured: 5 mm
            converges as well as 25 mm with fewer slots, i.e. a smaller border in every LM step).
        stall_tol: an inner solve that stalls below this scaled residual (float64; the LM
            tolerance in float32) counts as converged (see :func:`solve_contact`).
        warm_rho: initial ρ when a solve is warm-started from a previous contact solution (its
            multipliers are close already, so the soft start of Table 2 is not needed).
            ``init="learned"`` (a network's guess, not a solution) starts at ``rho`` instead.
        inner_tol_factor: while the violation is above 10 × ``penetration_tol``, inner solves
            stop at factor × the current violation (inexact augmented Lagrangian); a sample is
            done only after a solve to the full tolerance, and the samples that fail are solved
            again exactly. 0 (default): always to full tolerance. Measured (B = 1024 workspace
            targets, 2026-12-15): 1e-3 and 1e-2 take 1–12 % fewer LM iterations than 0 with
            the same convergence, not enough to be the default.
        inner_max_iterations: LM iterations per inner solve (the next outer iteration goes on
            from where it stopped, with new planes).
        marquardt: scale the LM damping of the inner solves by diag(JᵀJ). The contact forces and
            the rotations have very different scales; with Table 1's μI damping the inner solves
            of the paper robot stall near 1e-6 (measured: 8 of 8 stalled solves converge in 6–27
            iterations with the scaling).
        stall_iterations: stall test of the inner solves (at least ``LMConfig.stall_iterations``).
        frozen_stall_iterations: stall test of the re-solve with frozen branches after an inner
            solve stalled (at most ``stall_iterations``). The re-solve starts where the stall
            left off and either converges within a few iterations or not at all; measured
            (2026-12-15, B = 1024, one and three cylinders, seeds 0 and 7): 3 instead of 8 takes
            7–11 % fewer LM iterations, 7 failed targets instead of 9 of 4,096.
        cold_restart: a sample whose warm contact start (``init=`` a contact Solution) does not
            converge is solved again cold (free solve, then the loop). False: it keeps its failed
            status instead, e.g. where the caller needs the backbone to stay on its side of an
            obstacle (a cold solve may converge on the other side).
        force_tol: largest accepted force, in units of F_ref, where the answer has none: a pulling
            (negative) force unknown of the inner solve, or a force unknown of a contact that the
            augmented Lagrangian leaves free (max(0, λ − ρc) = 0). The contact rows are scaled by
            1/ρ and pin those unknowns only to ρ × the residual; without this test large ρ let
            them hold 1e-3…1e-2 F_ref across gaps of millimetres (measured 2026-12-15, docs/model.md).
            In float32 at least ``FORCE_TOL_FLOAT32`` (1e-3; see :func:`effective_force_tol`).
        resume: a sample that fails is first solved once more from where its loop stopped (its
            shape and multipliers, as a warm start at ``warm_rho``, without a cold restart): another
            ``max_outer`` outer iterations for the samples whose contact points are still sliding
            into place. False skips it.
        damping_retry: a sample that still fails is solved once more with Table 1's μI damping in
            the inner solves (``marquardt`` off; see docs/model.md, Retry). False skips it, e.g.
            under a small iteration budget where it does not pay (the RL envs' step budget:
            0 of 50 such retries converged in 3 steady steps of 1024 envs, 2026-12-15).
    """

    rho: float = 2.0
    multiplier: float = 0.0
    max_outer: int = 10
    rho_growth: float = 100.0
    rho_progress: float = 0.25
    rho_max: float = 1e9
    penetration_tol: float = 1e-2
    gap_tol: float = 1e-2
    band: float = 5.0
    stall_tol: float = 1e-7
    warm_rho: float = 200.0
    inner_tol_factor: float = 0.0
    inner_max_iterations: int = 100
    marquardt: bool = True
    stall_iterations: int = 8
    frozen_stall_iterations: int = 3
    cold_restart: bool = True
    damping_retry: bool = True
    force_tol: float = 1e-6
    resume: bool = True

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            name, value = f.name, getattr(self, f.name)
            is_bool = isinstance(value, (bool, np.bool_))
            if name in _BOOL_FIELDS:
                if not is_bool:
                    raise TypeError(f"ContactConfig: {name} must be a bool, got {value!r}")
                object.__setattr__(self, name, bool(value))
            elif name in _INT_FIELDS:
                if is_bool or not isinstance(value, numbers.Integral):
                    raise TypeError(f"ContactConfig: {name} must be an integer, got {value!r}")
                object.__setattr__(self, name, int(value))
            else:
                if is_bool or not isinstance(value, numbers.Real):
                    raise TypeError(f"ContactConfig: {name} must be a real number, got {value!r}")
                if not math.isfinite(value):
                    raise ValueError(f"ContactConfig: {name} must be finite, got {value!r}")
                object.__setattr__(self, name, float(value))
        c = self
        checks = (
            (c.rho > 0, f"rho must be > 0, got {c.rho!r}"),
            (c.multiplier >= 0, f"multiplier must be ≥ 0, got {c.multiplier!r}"),
            (c.max_outer >= 1, f"max_outer must be ≥ 1, got {c.max_outer!r}"),
            (c.rho_growth >= 1, f"rho_growth must be ≥ 1, got {c.rho_growth!r}"),
            (0 < c.rho_progress <= 1, f"rho_progress must be in (0, 1], got {c.rho_progress!r}"),
            (c.rho_max >= c.rho, f"rho_max must be ≥ rho, got rho_max={c.rho_max!r}, rho={c.rho!r}"),
            (0 < c.warm_rho <= c.rho_max, f"warm_rho must be in (0, rho_max], got {c.warm_rho!r}"),
            (c.penetration_tol > 0, f"penetration_tol must be > 0, got {c.penetration_tol!r}"),
            (c.gap_tol > 0, f"gap_tol must be > 0, got {c.gap_tol!r}"),
            (c.force_tol > 0, f"force_tol must be > 0, got {c.force_tol!r}"),
            (c.band >= 0, f"band must be ≥ 0, got {c.band!r}"),
            (0 <= c.stall_tol < 1, f"stall_tol must be in [0, 1), got {c.stall_tol!r}"),
            (0 <= c.inner_tol_factor < 1, f"inner_tol_factor must be in [0, 1), got {c.inner_tol_factor!r}"),
            (c.inner_max_iterations >= 1, f"inner_max_iterations must be ≥ 1, got {c.inner_max_iterations!r}"),
            (c.stall_iterations >= 1, f"stall_iterations must be ≥ 1, got {c.stall_iterations!r}"),
            (c.frozen_stall_iterations >= 1, f"frozen_stall_iterations must be ≥ 1, got {c.frozen_stall_iterations!r}"),
        )
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"ContactConfig: {msg}")


@dataclasses.dataclass
class ContactResult:
    """Outcome of :func:`solve_contact` (non-dimensional, like :class:`LMResult`).

    Attributes:
        result: the final LM state, status (B,), total LM iterations (B,), residual (B,).
        node_forces: (B, n+1, 3) contact force per node, units of F_ref.
        node_contacts: (B, n+1, K) bool: node j carries force from obstacle k.
        penetration: (B,) largest penetration of any node or segment, units of L (≥ 0).
        outer: (B,) outer iterations used.
        multipliers: (B, K, 2n) final λ per candidate (nodes 1..n, then segments), units of F_ref.
    """

    result: lm.LMResult
    node_forces: Tensor
    node_contacts: Tensor
    penetration: Tensor
    outer: Tensor
    multipliers: Tensor


def effective_force_tol(contact: ContactConfig, dtype: torch.dtype) -> float:
    """``contact.force_tol``, at least ``FORCE_TOL_FLOAT32`` below float64 (measured 2026-12-15, B = 512
    benchmark targets in float32: 1e-6 converges 94.9 % and 97.1 % (one and three cylinders), 1e-3
    97.7 % and 100 %)."""
    return contact.force_tol if dtype == torch.float64 else max(contact.force_tol, FORCE_TOL_FLOAT32)


def _candidates(cyl: Cylinders, pos: Tensor, cutoff: float | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Every contact candidate: nodes 1..n and the interior closest point of each segment.

    Args:
        cyl: obstacles (non-dimensional, relative to the base, inflated).
        pos: (B, n+1, 3) node positions relative to the base.
        cutoff: segments provably farther than this from a cylinder get an approximate closest
            point (φ there is > cutoff as well; see :func:`closest_on_segments`).

    Returns:
        phi (B, K, 2n) signed distance (+inf for segments whose closest point is an end node),
        normal (B, K, 2n, 3), element e (2n,) long, t (B, K, 2n): candidate c < n is node c+1
        (e = c, t = 1); c ≥ n is segment e = c − n at parameter t.
    """
    B, n1, _ = pos.shape
    n = n1 - 1
    phi_n, nrm_n = signed_distance(cyl, pos[:, 1:])
    a, b = pos[:, :-1], pos[:, 1:]
    t = closest_on_segments(cyl, a, b, cutoff=cutoff)  # (B, K, n)
    x = a[:, None] + t[..., None] * (b - a)[:, None]  # (B, K, n, 3)
    # φ of each cylinder at its own segment points: the (B·K) cylinders as a batch of one each
    K = cyl.count
    own = Cylinders._derived(
        cyl.point.reshape(B * K, 1, 3),
        cyl.direction.reshape(B * K, 1, 3),
        cyl.radius.reshape(B * K, 1),
        cyl.half_length.reshape(B * K, 1),
        cyl.mask.reshape(B * K, 1),
    )
    phi_s, nrm_s = signed_distance(own, x.reshape(B * K, n, 3))
    phi_s, nrm_s = phi_s.reshape(B, K, n), nrm_s.reshape(B, K, n, 3)
    interior = (t > SEGMENT_END) & (t < 1 - SEGMENT_END)
    phi_s = torch.where(interior, phi_s, torch.full_like(phi_s, float("inf")))
    phi = torch.cat((phi_n, phi_s), dim=2)
    normal = torch.cat((nrm_n, nrm_s), dim=2)
    e = torch.cat((torch.arange(n, device=pos.device), torch.arange(n, device=pos.device)))
    tt = torch.cat((torch.ones_like(t), t), dim=2)
    return phi, normal, e, tt


def _running_candidates(
    cyl: Cylinders, pos: Tensor, running: Tensor, cutoff: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`_candidates` of the ``running`` (B,) samples only; the other rows hold φ = +inf,
    zero normals and t = 1 (the loop masks them out)."""
    B, n1, _ = pos.shape
    if bool(running.all()):
        return _candidates(cyl, pos, cutoff)
    rows = running.nonzero().squeeze(1)
    K, n = cyl.count, n1 - 1
    phi = pos.new_full((B, K, 2 * n), float("inf"))
    normal = pos.new_zeros(B, K, 2 * n, 3)
    t = pos.new_ones(B, K, 2 * n)
    e = torch.cat((torch.arange(n, device=pos.device), torch.arange(n, device=pos.device)))
    if rows.numel():
        phi[rows], normal[rows], e, t[rows] = _candidates(cyl.index(rows), pos[rows], cutoff)
    return phi, normal, e, t


def _weights(e: Tensor, t: Tensor, n: int) -> Tensor:
    """W (…, n): 1 for elements before e, t on e, 0 after: r_c − r_0 = Σ W·d."""
    el = torch.arange(n, device=t.device)
    before = (el < e[..., None]).to(t.dtype)
    return torch.where(el == e[..., None], t[..., None], before)


def _inner_tolerance(viol: Tensor, factor: float, tol: float, floor: float) -> Tensor:
    """Per-sample tolerance of an inner solve (B,): factor × violation while the violation is
    above ``floor`` (and that is looser than ``tol``), else ``tol``.

    The violation is +inf where a carrying candidate's closest point has left its segment's
    interior (φ = inf there); such a sample, and every sample when ``factor`` is 0, gets the
    full tolerance (0 × inf would be NaN, a tolerance no residual meets).
    """
    loose = torch.nan_to_num(factor * viol, nan=0.0, posinf=0.0) if factor > 0 else torch.zeros_like(viol)
    return torch.where((loose > tol) & (viol > floor), loose, torch.full_like(viol, tol))


def solve_contact(
    problem: RodProblem,
    start: lm.LMResult,
    cyl: Cylinders,
    config: lm.LMConfig,
    contact: ContactConfig,
    active: Tensor,
    length: float,
    multipliers: Tensor | None = None,
) -> ContactResult:
    """The contact loop of Table 2 for every ``active`` sample, from the free solution ``start``.

    Args:
        problem: the free problem (``kkt`` or ``forward``), B samples, non-dimensional.
        start: its LM result (Table 2, line 1); updated in place and returned.
        cyl: obstacles relative to the base, in units of L, inflated by the robot's radius.
        config: LM parameters of the inner solves.
        contact: loop parameters.
        active: (B,) bool, samples to solve (the others are left as they are).
        length: robot length L, mm (converts the tolerances).
        multipliers: (B, K, 2n) λ of a previous contact solve (units of F_ref), or None. Given,
            the loop is a warm start: ``start`` is that solve's state (not a free solution), the
            contacts that carried force keep it, and ρ starts at ``contact.warm_rho``.
    """
    from . import lm  # lm's LMConfig holds a ContactConfig: import at call time

    q, y = start.state.q.clone(), start.state.y.clone()
    B, n1, _ = q.shape
    n = n1 - 1
    K = cyl.count
    h0 = problem.n_tip
    dev, dt = q.device, q.dtype
    status, iters, residual = start.status.clone(), start.iterations.clone(), start.residual.clone()
    lam = torch.zeros(B, K, 2 * n, dtype=dt, device=dev)
    rho = torch.full((B,), contact.rho, dtype=dt, device=dev)
    if multipliers is not None:
        lam = multipliers.clamp_min(0).to(dt).clone()
        rho = torch.full((B,), contact.warm_rho, dtype=dt, device=dev)
    on = lam > 0
    viol_prev = torch.full((B,), float("inf"), dtype=dt, device=dev)
    outer = torch.zeros(B, dtype=torch.long, device=dev)
    inner_ok = status == int(lm.Status.CONVERGED)
    running = active.clone()
    finished = torch.zeros(B, dtype=torch.bool, device=dev)
    tol_pen, tol_gap = contact.penetration_tol / length, contact.gap_tol / length
    tol = config.tolerance(dt)
    final_tol = max(tol, contact.stall_tol) if dt == torch.float64 else tol
    force_tol = effective_force_tol(contact, dt)
    zero3 = torch.zeros(3, dtype=dt, device=dev)
    inner_config = dataclasses.replace(
        config,
        max_iterations=min(config.max_iterations, contact.inner_max_iterations),
        marquardt=config.marquardt or contact.marquardt,
        stall_iterations=max(config.stall_iterations, contact.stall_iterations),
    )
    # An inner solve without contact slots is a free solve: the free solve's damping (there are no
    # force unknowns to scale), and from a previous contact solution the warm start's μ⁽⁰⁾.
    config_free = dataclasses.replace(inner_config, marquardt=config.marquardt)
    if multipliers is not None:
        config_free = config_free.for_warm_start()
    frozen_config = dataclasses.replace(
        inner_config, stall_iterations=min(inner_config.stall_iterations, contact.frozen_stall_iterations)
    )

    if kernels.contact_applies(problem, start.state, cyl, config):  # on the CPU: the compiled loop
        res, nf, pen, outer, lam = kernels.solve_contact(
            problem, start, cyl, config, inner_config, config_free, frozen_config, contact, active, length, multipliers
        )
        return ContactResult(res, nf.sum(1), (nf.norm(dim=-1) > 0).permute(0, 2, 1), pen, outer, lam)

    band = contact.band / length
    # The forces of the last inner solve, per candidate: the force unknown f where the contact
    # pushes (0 elsewhere), the normal of its plane and its point t on the segment. The returned
    # shape is in equilibrium with exactly these.
    f_eq = torch.zeros_like(lam)
    n_eq = q.new_zeros(B, K, 2 * n, 3)
    t_eq = torch.ones_like(lam)
    solved = torch.zeros(B, dtype=torch.bool, device=dev)
    consistent = torch.ones(B, dtype=torch.bool, device=dev)
    for k in range(contact.max_outer + 1):
        pos = rod.positions(q, 1.0 / n, zero3)
        phi, normal, e_idx, t = _running_candidates(cyl, pos, running, band)
        pen = (-phi).clamp_min(0).flatten(1).amax(1)
        carrying = on & (lam > 0)
        gap = torch.where(carrying, phi, torch.full_like(phi, -float("inf"))).flatten(1).amax(1)
        done = running & inner_ok & consistent & (pen <= tol_pen) & (gap <= tol_gap)
        finished |= done
        running &= ~done
        if k == contact.max_outer or not bool(running.any()):
            break
        # Ω (Table 2, "update Ω"): every candidate near an obstacle or still carrying force gets a
        # slot; inside the solve the semismooth row decides whether it pushes.
        slots = torch.isfinite(phi) & ((phi < band) | carrying)
        on = torch.where(running[:, None, None], slots, on)
        viol = torch.where(carrying, phi.abs(), (-phi).clamp_min(0)).flatten(1).amax(1)
        grow = running & (viol > contact.rho_progress * viol_prev)
        rho = torch.where(grow, (rho * contact.rho_growth).clamp(max=contact.rho_max), rho)
        viol_prev = torch.where(running, viol, viol_prev)
        lam = torch.where(on, lam, torch.zeros_like(lam))
        if k == 0 and multipliers is None:
            lam = torch.where(on & running[:, None, None], torch.full_like(lam, contact.multiplier), lam)

        idx = running.nonzero().squeeze(1)
        on_r = on[idx].flatten(1)  # (Bi, K·2n)
        m = int(on_r.sum(1).max())
        sub = problem.index(idx)
        if m:
            order = torch.argsort((~on_r).to(torch.int8), dim=1, stable=True)[:, :m]  # slots first
            sel = on_r.gather(1, order)
            flat = lambda x, i=idx: x[i].flatten(1, 2)  # noqa: E731  (Bi, K·2n, …)
            ph = flat(phi).gather(1, order)
            nr = flat(normal).gather(1, order[..., None].expand(-1, -1, 3))
            tc = flat(t).gather(1, order)
            ec = e_idx.repeat(K)[order]
            lc = flat(lam).gather(1, order)
            W = _weights(ec, tc, n)
            xc = torch.einsum("bce,bek->bck", W, pos[idx, 1:] - pos[idx, :-1])
            offset = (nr * xc).sum(-1) - ph  # tangent plane n·r = h through the surface point
            zero = torch.zeros_like(ph)
            sub = dataclasses.replace(
                sub,
                contact_weights=torch.where(sel[..., None], W, torch.zeros_like(W)),
                contact_normals=torch.where(sel[..., None], nr, torch.zeros_like(nr)),
                contact_offsets=torch.where(sel, offset, zero),
                contact_multipliers=torch.where(sel, lc, zero),
                contact_rho=rho[idx],
            )
            y0 = torch.cat((y[idx, :h0], torch.where(sel, lc, zero)), dim=1)
        else:
            y0 = y[idx, :h0]
        # Optionally inexact inner solves while the contact set is far from settled.
        tol_k = _inner_tolerance(viol, contact.inner_tol_factor, tol, INEXACT_ABOVE * tol_pen)[idx]
        res = lm.levenberg_marquardt(sub, State(q[idx], y0), inner_config if m else config_free, tol=tol_k)
        if m:
            # A stall on the kink of max(0, λ − ρc): re-solve with each contact's branch frozen
            # where it stalled (a smooth problem); the next outer iteration checks the branches.
            stuck = (res.status != int(lm.Status.CONVERGED)) & (res.status != int(lm.Status.DIVERGED)) & sel.any(1)
            if bool(stuck.any()):
                si = stuck.nonzero().squeeze(1)
                s2 = sub.index(si)
                d = rod.element_displacements(res.state.q[si], 1.0 / n)
                s2 = dataclasses.replace(s2, contact_frozen=s2.contact_engaged(d))
                r2 = lm.levenberg_marquardt(s2, res.state.index(si), frozen_config, tol=tol_k[si])
                _, true_res = lm._cost(sub.index(si), r2.state)  # the residual with free branches
                r2.residual = true_res
                better = true_res < res.residual[si]
                bi = si[better]
                res.state.q[bi], res.state.y[bi] = r2.state.q[better], r2.state.y[better]
                res.status[bi], res.residual[bi] = r2.status[better], r2.residual[better]
                res.iterations[si] += r2.iterations
        q[idx] = res.state.q
        y[idx, :h0] = res.state.y[:, :h0]
        iters[idx] += res.iterations
        residual[idx] = res.residual
        # The contact rows are semismooth: a contact that grazes its plane with no force sits on
        # the kink of max(0, λ − ρc), where LM can stall a little above the tolerance. Such a
        # solve counts as converged below ``contact.stall_tol``.
        ok = (res.status == int(lm.Status.CONVERGED)) | (res.residual <= final_tol)
        status[idx] = torch.where(ok, torch.full_like(res.status, int(lm.Status.CONVERGED)), res.status)
        # A sample is only done after an inner solve to the full tolerance (an inexact one is
        # followed by one more, short, outer iteration): the answer's accuracy does not depend on
        # inner_tol_factor.
        inner_ok[idx] = (res.residual <= final_tol) & (tol_k <= tol)
        outer[idx] += 1
        f_dense = torch.zeros(idx.numel(), K * 2 * n, dtype=dt, device=dev)
        if m:
            # λ ← max(0, λ − ρc) (seed note 4), from the geometry of the inner solution: exact zeros
            # where a gap opened (the force unknown itself is only known to ρ·tol there)
            d = rod.element_displacements(res.state.q, 1.0 / n)
            c = sub.contact_gap(d)
            f_new = torch.clamp(sub.contact_multipliers - c * sub.contact_rho[:, None], min=0.0)
            f_dense.scatter_(1, order, torch.where(sel, f_new, torch.zeros_like(lc)))
        lam[idx] = f_dense.reshape(-1, K, 2 * n)
        solved[idx] = True
        consistent[idx] = True
        f_eq[idx], n_eq[idx], t_eq[idx] = 0.0, 0.0, 1.0
        if m:
            # The equilibrium of the inner solve holds the force unknowns f, which its rows tie to
            # max(0, λ − ρc) only to ρ × the residual. A pulling f, or an f where the contact is
            # free, is not an answer (force_tol): λ ← f⁺ and ρ back to at most warm_rho, where the
            # rows pin f again, and no ρ growth on the way (also after a stalled solve: at large ρ
            # those stall with such forces; measured 2026-12-15, docs/model.md).
            fy = torch.where(sel, res.state.y[:, h0:], torch.zeros_like(lc))
            pushes = f_new > 0
            stray = torch.where(pushes, (-fy).clamp_min(0.0), fy.abs()).amax(1)
            cons = stray <= force_tol
            consistent[idx] = cons
            fix = ~cons
            if bool(fix.any()):
                fi = idx[fix]
                f_fix = torch.zeros(fi.numel(), K * 2 * n, dtype=dt, device=dev)
                f_fix.scatter_(1, order[fix], torch.where(sel[fix], fy[fix].clamp_min(0.0), torch.zeros_like(fy[fix])))
                lam[fi] = f_fix.reshape(-1, K, 2 * n)
                rho[fi] = rho[fi].clamp(max=contact.warm_rho)
                viol_prev[fi] = float("inf")
            fe = torch.zeros(idx.numel(), K * 2 * n, dtype=dt, device=dev)
            fe.scatter_(1, order, torch.where(pushes, fy.clamp_min(0.0), torch.zeros_like(fy)))
            ne = q.new_zeros(idx.numel(), K * 2 * n, 3)
            ne.scatter_(1, order[..., None].expand(-1, -1, 3), torch.where(sel[..., None], nr, torch.zeros_like(nr)))
            te = torch.ones(idx.numel(), K * 2 * n, dtype=dt, device=dev)
            te.scatter_(1, order, torch.where(sel, tc, torch.ones_like(tc)))
            f_eq[idx] = fe.reshape(-1, K, 2 * n)
            n_eq[idx], t_eq[idx] = ne.reshape(-1, K, 2 * n, 3), te.reshape(-1, K, 2 * n)

    status = torch.where(finished, torch.full_like(status, int(lm.Status.CONVERGED)), status)
    unfinished = active & ~finished & (status == int(lm.Status.CONVERGED))
    status[unfinished] = int(lm.Status.MAX_ITERATIONS)
    # forces on nodes: a segment contact at t shares (1 − t, t) between its end nodes
    pos = rod.positions(q, 1.0 / n, zero3)
    phi, normal, e_idx, t = _candidates(cyl, pos, cutoff=band)
    # The forces of the last inner solve on its planes, which the returned shape balances exactly
    # (their normals are those of the contact points one outer iteration earlier). A sample that
    # no inner solve touched (a warm start that was done already) keeps its multipliers on the
    # current normals.
    force = torch.where(solved[:, None, None, None], f_eq[..., None] * n_eq, lam[..., None] * normal)
    t = torch.where(solved[:, None, None], t_eq, t)
    share_lo = torch.where(torch.arange(2 * n, device=dev) < n, torch.zeros_like(t), 1.0 - t)
    node_forces = q.new_zeros(B, K, n1, 3)
    e_lo = e_idx.expand(B, K, 2 * n)
    node_forces.scatter_add_(2, e_lo[..., None].expand(-1, -1, -1, 3), share_lo[..., None] * force)
    node_forces.scatter_add_(2, (e_lo + 1)[..., None].expand(-1, -1, -1, 3), (1.0 - share_lo)[..., None] * force)
    node_contacts = (node_forces.norm(dim=-1) > 0).permute(0, 2, 1)
    penetration = (-phi).clamp_min(0).flatten(1).amax(1)
    result = lm.LMResult(State(q, y), status, iters, residual)
    return ContactResult(result, node_forces.sum(1), node_contacts, penetration, outer, lam)
