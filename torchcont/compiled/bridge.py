"""The one door between the solver and the compiled kernels: tensors in, numpy arrays across, tensors out.

The entry points (:mod:`torchcont.solver.backends`) pick this backend; it then runs
:func:`levenberg_marquardt`, :func:`solve_contact` and :func:`positive_definite` in place of the
torch versions, with the same arguments and results. Settings are packed by name
(:mod:`.layout`); the status codes are those of :class:`torchcont.solver.status.Status`.

The energy descents in contact (:func:`penalty_descent`, :func:`inverse_descent`) run in one kernel too.

Covered (:func:`covers`): CPU, float64 and float32 (computed in float64, returned in the input's
dtype), n ≥ 2, the ``kkt`` formulation (free and the whole contact loop) and the forward model
without a tip moment (its energy mode and its contact loop).
"""

from __future__ import annotations

import logging
import os

import numba
import numpy as np
import scipy.linalg.cython_lapack  # noqa: F401  (the LAPACK numba's eigh calls: loaded before the BLAS limit)
import torch
from threadpoolctl import threadpool_limits
from torch import Tensor

from ..model.obstacles import Cylinders
from ..solver import banded
from ..solver import descent as _descent
from ..solver.active_set import FINISH_FAILURES, FINISH_JOIN, finish_configs
from ..solver.config import ContactConfig, LMConfig
from ..solver.contact import SEGMENT_END, ContactResult, effective_force_tol, inner_configs
from ..solver.lm import ENERGY_PROGRESS, ENERGY_SLACK, LMResult
from ..solver.residuals import RodProblem, State
from . import layout
from .active_set import finish_batch
from .adjoint import symmetric_solve_batch
from .assembly import evaluate_batch, positions_batch
from .contact import contact_batch
from .descent import descent_batch, model_batch
from .geometry import closest_batch
from .lm import solve_batch
from .stability import stability_batch
from .steps import positive_definite_batch, restricted_pd_batch

logger = logging.getLogger("torchcont")

GOLDEN_STEPS = 30  # golden-section steps of the closest points on segments (obstacles.closest_on_segments)


def covers(device: torch.device, dtype: torch.dtype, formulation: str, n: int, tip_moment: Tensor | None) -> bool:
    """True where this backend runs every loop of a solve: what ``backend="auto"`` picks it for."""
    no_moment = tip_moment is None or not bool(tip_moment.any())
    return (
        device.type == "cpu"
        and dtype in (torch.float64, torch.float32)
        and n >= 2
        and (formulation == "kkt" or (formulation == "forward" and no_moment))
    )


def _pack(names: tuple[str, ...], dtype, *sources, **values) -> np.ndarray:
    """The settings ``names`` in order: from ``values``, else the first source that has the attribute."""

    def get(name):
        if name in values:
            return values[name]
        for src in sources:
            if hasattr(src, name):
                return getattr(src, name)
        raise KeyError(f"no value for the kernel setting {name!r}")

    return np.array([get(name) for name in names], dtype=dtype)


def _lm_settings(config: LMConfig) -> tuple[np.ndarray, np.ndarray]:
    prm = _pack(layout.LM_REALS, np.float64, config, energy_slack=ENERGY_SLACK, energy_progress=ENERGY_PROGRESS)
    return prm, _pack(layout.LM_INTS, np.int64, config)


def _array(x: Tensor, *shape: int) -> np.ndarray:
    """A contiguous float64 numpy copy of x, broadcast to ``shape``."""
    return np.array(x.detach().to(torch.float64).expand(*shape).numpy(), dtype=np.float64, order="C")


def _view(x: Tensor) -> np.ndarray:
    """x as a contiguous float64 numpy array, without a copy where it already is one (read-only inputs)."""
    return np.ascontiguousarray(x.detach().to(torch.float64).numpy())


def _inputs(problem: RodProblem, state: State):
    """The problem's arrays as float64 numpy copies (the kernels write q and y in place), the
    contact slots (B, M, ...) (M = 0 without contacts) and the frozen-branch flag."""
    B, n = state.q.shape[0], problem.n
    M = problem.n_contacts
    w0 = problem.rest_curvature
    if problem.formulation == "kkt":  # y = (μ, f)
        y, forces, target = _array(state.y[:, : 3 + M], B, 3 + M), problem.gravity_forces, _array(problem.target, B, 3)
    else:  # forward: the tip force is a dead load, Φ = weight − f (RodProblem.element_forces); y = f
        y = _array(state.y[:, :M], B, M) if M else np.zeros((B, 3))  # (the energy mode ignores y)
        target = np.zeros((B, 3))
        forces = problem.gravity_forces - problem.tip_force[:, None, :]
    base = (
        _array(state.q, B, n + 1, 4),
        y,
        _array(problem.stiffness, B, 3),
        _array(forces, B, n, 3),
        target,
        np.zeros((B, n, 3)) if w0 is None else _array(w0, B, n, 3),
    )
    if M:
        frozen = problem.contact_frozen
        contacts = (
            _array(problem.contact_weights, B, M, n),
            _array(problem.contact_normals, B, M, 3),
            _array(problem.contact_offsets, B, M),
            _array(problem.contact_multipliers, B, M),
            _array(1.0 / problem.contact_rho, B),
            frozen is not None,
            np.zeros((B, M), dtype=np.bool_) if frozen is None else frozen.numpy().copy(),
        )
    else:
        contacts = (
            np.zeros((B, 0, n)),
            np.zeros((B, 0, 3)),
            np.zeros((B, 0)),
            np.zeros((B, 0)),
            np.ones(B),
            False,
            np.zeros((B, 0), dtype=np.bool_),
        )
    return base + (contacts,)


def run(kernel, *args) -> None:
    """Run a parallel kernel on torch's number of threads. Numba's OpenMP layer shares the
    OpenMP runtime with torch, and starting it resets the runtime's thread count (torch at 1
    thread ran on 2 afterwards), so torch's setting is put back."""
    threads = torch.get_num_threads()
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    try:
        kernel(*args)
    finally:
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)


def _on_disk(kernel) -> bool | None:
    """Whether numba's disk cache holds ``kernel`` (None where this numba version hides it)."""
    try:
        return os.path.exists(kernel._cache._cache_file._index_path)
    except AttributeError:
        return None


def cached() -> bool | None:
    """True when the disk cache holds the compiled LM and contact loops, False when the first solve
    of this process compiles them, None where numba does not tell."""
    found = [_on_disk(k) for k in (solve_batch, contact_batch)]
    return None if None in found else all(found)


def _announce_compilation(kernel, what: str, seconds: int) -> None:
    """Say so when the first call of ``kernel`` in this process has to compile it (no disk cache)."""
    if not kernel.signatures and _on_disk(kernel) is False:
        logger.warning(f"torchcont: compiling the CPU {what} (numba; once, about {seconds} s, then cached)")


def levenberg_marquardt(
    problem: RodProblem,
    state: State,
    config: LMConfig,
    active: Tensor | None = None,
    tol: float | Tensor | None = None,
    stability: bool = False,
) -> LMResult:
    """:func:`torchcont.solver.lm.levenberg_marquardt` in the compiled per-sample loop. With
    ``stability`` (free problems) each converged answer is tested on the loop's last Jacobian
    (:func:`torchcont.compiled.lm._stable`, issue #23): :attr:`LMResult.stable`."""
    B, dt = state.q.shape[0], state.q.dtype
    arrays = _inputs(problem, state)
    q, y = arrays[:2]
    tol = config.tolerance(dt) if tol is None else tol
    tol_b = tol.detach().double().numpy().copy() if isinstance(tol, Tensor) else np.full(B, float(tol))
    act = np.ones(B, dtype=np.bool_) if active is None else active.numpy().copy()
    prm, iprm = _lm_settings(config)
    test = stability and not problem.n_contacts
    out = np.empty((B, 4 if test else 3))
    _announce_compilation(solve_batch, "solver kernels", 80)
    energy = problem.formulation != "kkt" and not problem.n_contacts  # conservative: covers() checked
    run(solve_batch, *arrays, tol_b, act, bool(config.marquardt), energy, prm, iprm, out)
    yq = state.y.clone()
    if not energy:
        yq[:, : y.shape[1]] = torch.from_numpy(y).to(dt)
    status, iterations = torch.from_numpy(out[:, 0]).long(), torch.from_numpy(out[:, 1]).long()
    stable = torch.from_numpy(out[:, 3] > 0.5) if test else None
    return LMResult(
        State(torch.from_numpy(q).to(dt), yq), status, iterations, torch.from_numpy(out[:, 2]).to(dt), stable
    )


def _cylinder_arrays(cyl: Cylinders, B: int) -> tuple:
    """The kernels' cylinders per sample: (point, direction, radius, half_length, rounding, mask)."""
    K = cyl.count
    return (
        _array(cyl.point, B, K, 3),
        _array(cyl.direction, B, K, 3),
        _array(cyl.radius, B, K),
        _array(cyl.half_length, B, K),
        _array(cyl.rounding, B, K),
        np.ascontiguousarray(cyl.mask.expand(B, K).numpy()),
    )


def _contact_arrays(problem: RodProblem, state: State, cyl: Cylinders) -> tuple:
    """The kernels' inputs of a contact solve: (q, D, gravity forces, target, w0), the tip unknowns
    ytip (B, h0) and the cylinders' (point, direction, radius, half_length, rounding, mask) per sample."""
    B, h0 = state.q.shape[0], problem.n_tip
    q, _, D, gforces, target, w0 = _inputs(problem, state)[:6]
    geometry = _cylinder_arrays(cyl, B)
    return (q, D, gforces, target, w0), _array(state.y[:, :h0], B, h0), geometry


def _contact_settings(config: LMConfig, contact: ContactConfig, length: float, dt: torch.dtype) -> tuple:
    """(layout.CONTACT_REALS, layout.CONTACT_INTS) of a contact solve, lengths in units of L."""
    tol = config.tolerance(dt)
    fprm = _pack(
        layout.CONTACT_REALS,
        np.float64,
        contact,
        penetration_tol=contact.penetration_tol / length,
        gap_tol=contact.gap_tol / length,
        band=contact.band / length,
        tol=tol,
        final_tol=max(tol, contact.stall_tol) if dt == torch.float64 else tol,
        segment_end=SEGMENT_END,
        force_tol=effective_force_tol(contact, dt),
        finish_join=FINISH_JOIN * contact.penetration_tol / length,
    )
    ints = _pack(layout.CONTACT_INTS, np.int64, contact, golden_steps=GOLDEN_STEPS, finish_failures=FINISH_FAILURES)
    return fprm, ints


def _contact_result(start: LMResult, q, ytip, out, node_forces, lam) -> ContactResult:
    """The ContactResult of a contact kernel's outputs: q (B, n+1, 4), ytip (B, h0), out (B, 5) =
    (status, iterations, residual, outer, penetration), node_forces (B, K, n+1, 3), lam (B, K, 2n)."""
    dt, h0 = start.state.q.dtype, ytip.shape[1]
    y = start.state.y.clone()
    y[:, :h0] = torch.from_numpy(ytip).to(dt)
    status, iterations = torch.from_numpy(out[:, 0]).long(), torch.from_numpy(out[:, 1]).long()
    result = LMResult(State(torch.from_numpy(q).to(dt), y), status, iterations, torch.from_numpy(out[:, 2]).to(dt))
    nf = torch.from_numpy(node_forces).to(dt)
    contacts = (nf.norm(dim=-1) > 0).permute(0, 2, 1)
    penetration, outer = torch.from_numpy(out[:, 4]).to(dt), torch.from_numpy(out[:, 3]).long()
    return ContactResult(result, nf.sum(1), contacts, penetration, outer, torch.from_numpy(lam).to(dt))


def closest_on_segments(
    cyl: Cylinders, a: Tensor, b: Tensor, iterations: int = GOLDEN_STEPS, cutoff: float | None = None
) -> Tensor:
    """:func:`torchcont.model.obstacles.closest_on_segments` (CPU, float64) by one kernel: t (B, K, N)."""
    B, N, K = a.shape[0], a.shape[1], cyl.count
    out = np.zeros((B, K, N))
    run(closest_batch, _array(cyl.point, B, K, 3), _array(cyl.direction, B, K, 3), _array(cyl.radius, B, K),
        _array(cyl.half_length, B, K), _array(cyl.rounding, B, K), _array(a, B, N, 3), _array(b, B, N, 3),
        int(iterations), 0.0 if cutoff is None else float(cutoff), cutoff is not None, out)  # fmt: skip
    return torch.from_numpy(out).to(a.dtype)


def solve_contact(
    problem: RodProblem,
    start: LMResult,
    cyl: Cylinders,
    config: LMConfig,
    contact: ContactConfig,
    active: Tensor,
    length: float,
    multipliers: Tensor | None = None,
) -> ContactResult:
    """:func:`torchcont.solver.contact.solve_contact` compiled: each sample's outer iterations,
    candidates, inner solves and multiplier updates in one call, one sample per thread."""
    q0 = start.state.q
    B, n, dt = q0.shape[0], problem.n, q0.dtype
    K = cyl.count
    (q, D, forces, target, w0), ytip, geometry = _contact_arrays(problem, start.state, cyl)
    warm = multipliers is not None
    lam = _array(multipliers.clamp_min(0), B, K, 2 * n) if warm else np.zeros((B, K, 2 * n))
    rho = np.full(B, contact.warm_rho if warm else contact.rho)
    fprm, iprm_c = _contact_settings(config, contact, length, dt)
    inner, free, frozen = inner_configs(config, contact, warm)
    prm, iprm = _lm_settings(inner)
    prm_free, _ = _lm_settings(free)
    _, iprm_frozen = _lm_settings(frozen)
    out = np.empty((B, 5))
    out[:, 0] = start.status.numpy()
    out[:, 1] = start.iterations.numpy()
    out[:, 2] = start.residual.detach().double().numpy()
    node_forces = np.empty((B, K, n + 1, 3))
    _announce_compilation(contact_batch, "contact loop", 70)
    run(
        contact_batch, q, ytip, D, forces, target, w0, *geometry, lam, rho, warm,
        active.numpy().copy(), fprm, iprm_c, prm, iprm, iprm_frozen, bool(inner.marquardt), bool(free.marquardt),
        prm_free, out, node_forces,
    )  # fmt: skip
    return _contact_result(start, q, ytip, out, node_forces, lam)


def blocks(problem: RodProblem, state: State, jacobian: bool = True) -> tuple[Tensor, ...]:
    """Residual and Jacobian blocks of the kernels' assembly: (Fn, Ft, Jd, Ju, Jt, Jc, slope) in
    float64 (the padded contact slots included), as :meth:`RodProblem.evaluate` gives them."""
    arrays = _inputs(problem, state)
    B, n, M = state.q.shape[0], problem.n, problem.n_contacts
    Fn, Ft = np.empty((B, n, 3)), np.empty((B, (3 if problem.formulation == "kkt" else 0) + M))
    Jd, Ju, Jt = (np.zeros((B, n, 3, 3)) for _ in range(3))
    Jc, slope = np.zeros((B, n, M, 3)), np.zeros((B, M))
    run(evaluate_batch, *arrays, jacobian, Fn, Ft, Jd, Ju, Jt, Jc, slope)
    return tuple(torch.from_numpy(x) for x in (Fn, Ft, Jd, Ju, Jt, Jc, slope))


def jacobian(problem: RodProblem, state: State) -> banded.BandedJacobian:
    """The banded Jacobian of a problem without contacts from the kernels' assembly (float64): the
    symmetric bordered blocks of kkt, or the Hessian blocks of the forward model without a tip moment."""
    _, _, Jd, Ju, Jt, _, _ = blocks(problem, state)
    q = state.q
    B, n = q.shape[0], problem.n
    Jl = torch.cat((torch.zeros_like(Ju[:, :1]), Ju[:, :-1].mT), 1)
    if problem.formulation == "kkt":
        return banded.BandedJacobian(Jl, Jd, Ju, Jt.mT, Jt, Jd.new_zeros(B, 3, 3))
    return banded.BandedJacobian(Jl, Jd, Ju, Jd.new_zeros(B, n, 3, 0), Jd.new_zeros(B, n, 0, 3), Jd.new_zeros(B, 0, 0))


def symmetric_adjoint(J: banded.BandedJacobian, g: Tensor) -> tuple[Tensor, Tensor]:
    """(λ (B, N), ok (B,) bool) with Jᵀλ = g for the symmetric J of :func:`jacobian` (Jd, Ju, Jt
    used; N = 3n + 3 for kkt, 3n for forward); O(n) per sample (:mod:`.adjoint`). Samples whose
    pivot-free elimination fails (ok False) get zeros."""
    B, n = J.Jd.shape[:2]
    border = J.Jt.shape[-2] == 3
    gx = _view(g[:, : 3 * n].reshape(B, n, 3))
    gy = _view(g[:, 3 * n :]) if border else np.zeros((B, 3))
    Jt = _view(J.Jt) if border else np.zeros((B, n, 3, 3))
    x, y, ok = np.zeros((B, n, 3)), np.zeros((B, 3)), np.zeros(B, dtype=np.bool_)
    run(symmetric_solve_batch, _view(J.Jd), _view(J.Ju), Jt, gx, gy, border, x, y, ok)
    lam = torch.from_numpy(x).reshape(B, 3 * n)
    if border:
        lam = torch.cat((lam, torch.from_numpy(y)), 1)
    return lam.to(g.dtype), torch.from_numpy(ok)


def positions(q: Tensor, element_length: float, base_position: Tensor) -> Tensor:
    """:func:`torchcont.model.rod.positions` compiled (CPU): node positions (B, n+1, 3), mm."""
    qn = _view(q)
    out = np.empty((q.shape[0], q.shape[1], 3))
    run(positions_batch, qn, float(element_length), out)
    return torch.from_numpy(out).to(q.dtype) + base_position.to(q.dtype).expand(q.shape[0], 3)[:, None, :]


def positive_definite(problem: RodProblem, state: State) -> Tensor:
    """(B,) bool: the Hessian of the energy (the symmetric Jacobian of a conservative forward
    problem) is positive definite (a block Cholesky whose pivots stay > 0)."""
    Jd, Ju = blocks(problem, state)[2:4]
    out = np.empty(Jd.shape[0], dtype=np.bool_)
    run(positive_definite_batch, _view(Jd), _view(Ju), out)
    return torch.from_numpy(out).to(state.q.device)


def restricted_positive_definite(Jd: Tensor, Ju: Tensor, C: Tensor, E: Tensor) -> Tensor:
    """(B,) bool: :func:`torchcont.solver.stability.inertia_test` compiled (blocks Jd, Ju (B, n, 3, 3),
    border C (B, n, 3, m), its diagonal E (B, m))."""
    out = np.empty(Jd.shape[0], dtype=np.bool_)
    run(restricted_pd_batch, *(_view(x) for x in (Jd, Ju, C, E)), out)
    return torch.from_numpy(out).to(Jd.device)


def stability(
    problem: RodProblem, state: State, cyl: Cylinders | None, forces: Tensor | None, force_tol: float, blocks: bool
) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor, Tensor] | None]:
    """:func:`torchcont.solver.stability.test` compiled: (stable (B,) bool, and with ``blocks`` the
    test's Jd, Ju (B, n, 3, 3), border C (B, n, 3, mb) and its diagonal E (B, mb), float64).

    ``problem``: the free kkt or forward problem; ``state``: the answers (y = the tip multiplier,
    or empty); ``cyl``: inflated obstacles (or None); ``forces`` (B, K, 2n): the answers' forces per
    candidate in units of F_ref (active where > ``force_tol``)."""
    B, n, h0 = state.q.shape[0], problem.n, problem.n_tip
    if cyl is None or forces is None:
        q, _, D, gforces, target, w0 = _inputs(problem, state)[:6]
        ytip = _array(state.y[:, :h0], B, h0)
        geometry = (np.zeros((B, 0, 3)), np.zeros((B, 0, 3)), np.zeros((B, 0)), np.zeros((B, 0)), np.zeros((B, 0)),
                    np.zeros((B, 0), dtype=np.bool_))  # fmt: skip
        lam = np.zeros((B, 0, 2 * n))
        mb = h0
    else:
        K = cyl.count
        (q, D, gforces, target, w0), ytip, geometry = _contact_arrays(problem, state, cyl)
        lam = _array(forces, B, K, 2 * n)
        on = (forces.double() > force_tol) & cyl.mask.expand(B, K)[..., None]
        extra = 2 + (torch.arange(2 * n) >= n).to(torch.long) + (torch.isfinite(cyl.half_length) & (cyl.rounding > 0)
                                                                  ).expand(B, K)[..., None].to(torch.long)  # fmt: skip
        mb = h0 + int((on * extra).sum((1, 2)).max()) if B else h0
    Jd, Ju = (np.zeros((B if blocks else 0, n, 3, 3)) for _ in range(2))
    Cb, Eb = np.zeros((B if blocks else 0, n, 3, mb)), np.zeros((B if blocks else 0, mb))
    out = np.zeros(B, dtype=np.bool_)
    run(stability_batch, q, ytip, D, gforces, target, w0, *geometry, lam, float(force_tol), GOLDEN_STEPS, blocks,
        Jd, Ju, Cb, Eb, out)  # fmt: skip
    ok = torch.from_numpy(out).to(state.q.device)
    if not blocks:
        return ok, None
    return ok, tuple(torch.from_numpy(x) for x in (Jd, Ju, Cb, Eb))


def finish_contact(
    problem: RodProblem,
    start: LMResult,
    cyl: Cylinders,
    config: LMConfig,
    contact: ContactConfig,
    active: Tensor,
    length: float,
    forces: Tensor,
) -> ContactResult:
    """:func:`torchcont.solver.active_set.finish` compiled: each sample's active-set iterations in
    one call, one sample per thread."""
    B, n, dt = start.state.q.shape[0], problem.n, start.state.q.dtype
    K = cyl.count
    (q, D, gforces, target, w0), ytip, geometry = _contact_arrays(problem, start.state, cyl)
    lam = _array(forces.clamp_min(0), B, K, 2 * n)
    fprm, iprm_c = _contact_settings(config, contact, length, dt)
    inner, free = finish_configs(config, contact)
    prm, iprm = _lm_settings(inner)
    prm_free, _ = _lm_settings(free)
    out = np.zeros((B, 5))
    out[:, 1] = start.iterations.numpy()
    out[:, 2] = start.residual.detach().double().numpy()
    node_forces = np.zeros((B, K, n + 1, 3))
    _announce_compilation(finish_batch, "active-set contact finish", 50)
    run(
        finish_batch, q, ytip, D, gforces, target, w0, *geometry, lam, active.numpy().copy(), fprm, iprm_c, prm,
        iprm, bool(inner.marquardt), bool(free.marquardt), prm_free, out, node_forces,
    )  # fmt: skip
    res = _contact_result(start, q, ytip, out, node_forces, lam)
    res.result.status = torch.where(active, res.result.status, start.status)
    return res


def _descent_settings() -> tuple[np.ndarray, np.ndarray]:
    """(layout.DESCENT_REALS, layout.DESCENT_INTS) from the constants of :mod:`torchcont.solver.descent`."""
    derived = dict(final_kappa=_descent.KAPPAS[-1], segment_end=SEGMENT_END, lengths=3 * _descent.LENGTHS,
                   golden_steps=GOLDEN_STEPS)  # fmt: skip
    values = {name: derived.get(name, getattr(_descent, name.upper(), None)) for name in layout.DESCENT_REALS}
    values.update({name: derived.get(name, getattr(_descent, name.upper(), None)) for name in layout.DESCENT_INTS})
    return _pack(layout.DESCENT_REALS, np.float64, **values), _pack(layout.DESCENT_INTS, np.int64, **values)


def _descent_arrays(problem: RodProblem, q: Tensor, cyl: Cylinders, tip_force: Tensor) -> tuple:
    """The descent kernel's per-sample inputs: q, D, weight loads, tip force (a dead load), w0, target
    and the cylinders' (point, direction, radius, half_length, rounding, mask)."""
    B, n = q.shape[0], problem.n
    w0 = problem.rest_curvature
    target = np.zeros((B, 3)) if problem.target is None else _array(problem.target, B, 3)
    geometry = _cylinder_arrays(cyl, B)
    return (
        _array(q, B, n + 1, 4),
        _array(problem.stiffness, B, 3),
        _array(problem.gravity_forces, B, n, 3),
        _array(tip_force, B, 3),
        np.zeros((B, n, 3)) if w0 is None else _array(w0, B, n, 3),
        target,
    ) + geometry


def _run_descent(problem, q, cyl, tip_force, stages, main, inverse, shifted) -> tuple:
    arrays = _descent_arrays(problem, q, cyl, tip_force)
    B, n, K = q.shape[0], problem.n, cyl.count
    kappas = np.array([k for k, _ in stages], dtype=np.float64)
    ktips = np.array([k for _, k in stages], dtype=np.float64)
    prm, iprm = _descent_settings()
    forces, out = np.zeros((B, K, 2 * n)), np.zeros((B, 4))
    _announce_compilation(descent_batch, "energy descent", 45)
    # the kernel's eigh calls scipy's LAPACK inside numba's parallel loop: its BLAS must not start
    # threads of its own there (OpenBLAS warns that it may hang, and it would oversubscribe the cores)
    with threadpool_limits(limits=1, user_api="blas"):
        run(descent_batch, *arrays, kappas, ktips, int(main), bool(inverse), prm, iprm, bool(shifted), forces, out)
    dt = q.dtype
    return arrays[0], arrays[3], forces, out, dt


def penalty_descent(problem: RodProblem, q: Tensor, cyl: Cylinders, shifted: bool = False) -> _descent.Descent:
    """:func:`torchcont.solver.descent.penalty_descent` compiled, one sample per thread (its answer is
    the same alone and in any batch)."""
    _descent.check_forward(problem)
    stages = [(k, 0.0) for k in _descent.KAPPAS]
    qn, _, forces, out, dt = _run_descent(problem, q, cyl, problem.tip_force, stages, len(stages), False, shifted)
    t = torch.from_numpy
    return _descent.Descent(t(qn).to(dt), t(forces).to(dt), t(out[:, 2]).to(dt), t(out[:, 0]).to(dt))


def inverse_descent(
    problem: RodProblem, q: Tensor, cyl: Cylinders, multiplier: Tensor, shifted: bool = False
) -> _descent.Descent:
    """:func:`torchcont.solver.descent.inverse_descent` compiled, one sample per thread: every stage,
    the augmented-Lagrangian updates and each row's own tip rounds in one call (its answer is the
    same alone and in any batch)."""
    _descent.check_inverse(problem)
    stages = list(_descent.INVERSE_STAGES) + [_descent.INVERSE_STAGES[-1]] * (_descent.TIP_ROUNDS - 1)
    main = len(_descent.INVERSE_STAGES)
    qn, tipf, forces, out, dt = _run_descent(problem, q, cyl, -multiplier, stages, main, True, shifted)
    t = torch.from_numpy
    return _descent.Descent(t(qn).to(dt), t(forces).to(dt), t(out[:, 2]).to(dt), t(out[:, 0]).to(dt),
                            -t(tipf).to(dt), t(out[:, 1]).to(dt))  # fmt: skip


def descent_model(
    problem: RodProblem, q: Tensor, cyl: Cylinders, kappa: float, k_tip: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(Π (B,), ∇Π (B, 3n), the modified Hessian (B, 3n, 3n), its eigenvalue floor (B,)) of the
    descent kernel's Newton model at q for the forward problem ``problem`` (tip force a dead load,
    ``problem.target`` held by k_tip): what :func:`torchcont.solver.descent._model` computes."""
    arrays = _descent_arrays(problem, q, cyl, problem.tip_force)
    B, n = q.shape[0], problem.n
    prm, iprm = _descent_settings()
    pi, g, H, floor = np.zeros(B), np.zeros((B, 3 * n)), np.zeros((B, 3 * n, 3 * n)), np.zeros(B)
    run(model_batch, *arrays, float(kappa), float(k_tip), prm, iprm, pi, g, H, floor)
    return tuple(torch.from_numpy(x) for x in (pi, g, H, floor))
