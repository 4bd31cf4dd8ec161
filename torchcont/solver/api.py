"""Public entry points: the inverse model :func:`solve` and the forward model :func:`equilibrium`.

Each validates its input, builds the non-dimensional problem and its start, picks the backend
once (:func:`torchcont.solver.backends.select`), runs the LM loop and the contact loop there, then
the fallbacks (:mod:`torchcont.solver.fallbacks`), and converts the answer to a :class:`Solution`.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import numbers
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor

from ..model import initial
from ..model.obstacles import Cylinder, Cylinders, as_cylinders
from ..model.robot import Robot
from ..warmstart import learned_forward_start, learned_retry_start, learned_solve_start, learned_start
from . import backends, fallbacks, implicit
from .config import LMConfig
from .inputs import (
    ArrayLike,
    as_tensor,
    batch_slice,
    check_batch,
    check_common,
    check_init,
    finish,
    initial_quaternions,
    inside,
    not_converged,
    replace_rows,
    robot_tensors,
    scaled_loads,
    scaled_obstacles,
    warm_multipliers,
)
from .lm import LMResult
from .residuals import RodProblem, State
from .result import Solution
from .status import Status

MIN_CHUNK = 1024  # CPU batches are never split below this many samples (cpu_chunk)
CPU_CHUNK = 32768  # default cpu_chunk: elements B·n per chunk (×1.4 at B = 8192, n = 20)

# The baselines of Sect. 3 behind solve(model=...): name → solve(robot, targets, n_elements, init).
# torchcont.baselines registers "pcc" and "cosserat" (it imports this module, not the reverse).
BASELINES: dict[str, Callable[..., Solution]] = {}


def register_baseline(name: str, fn: Callable[..., Solution]) -> None:
    """Make ``solve(..., model=name)`` call ``fn(robot, targets, n_elements, init)``."""
    BASELINES[name] = fn


def _without_autograd(fn):
    """Run a solver entry point under ``torch.inference_mode`` and return ordinary tensors.

    The solver's Jacobians are analytic, and outside inference mode every torch operation still
    pays autograd's dispatch and version counting (most of an iteration's cost at tiny batches).
    The returned tensors are copied out of inference mode, so that callers may update them in
    place or use them in autograd; a caller already in inference mode gets them as they are. The
    baselines (``model`` other than "vc") use autograd Jacobians and run as they are.
    """

    signature = inspect.signature(fn)

    @functools.wraps(fn)
    def run(*args, **kwargs):
        model = signature.bind_partial(*args, **kwargs).arguments.get("model", "vc")
        if torch.is_inference_mode_enabled() or model != "vc":
            return fn(*args, **kwargs)
        if torch.is_grad_enabled():  # inputs that require grad: implicit gradients (solver/implicit.py)
            bound = signature.bind(*args, **kwargs)
            bound.apply_defaults()
            if implicit.needs_grad(bound.arguments):
                return implicit.differentiate(fn.__name__, run, dict(bound.arguments))
        with torch.inference_mode():
            sol = fn(*args, **kwargs)
        fields = {f.name: getattr(sol, f.name) for f in dataclasses.fields(sol)}
        return dataclasses.replace(sol, **{k: v.clone() for k, v in fields.items() if isinstance(v, Tensor)})

    return run


@_without_autograd
def solve(
    robot: Robot,
    targets: ArrayLike,
    n_elements: int = 20,
    obstacles: Sequence = (),
    init: Any = None,
    formulation: str = "kkt",
    config: LMConfig | None = None,
    rest_curvature: ArrayLike | None = None,
    model: str = "vc",
    *,
    backend: str = "auto",
    cpu_chunk: int = CPU_CHUNK,
    _fallback: bool = True,  # internal: the re-solves inside the obstacle fallbacks run without them
    _stabilise: bool = True,  # internal: the fallbacks' re-solves are tested by their caller
    _learned: Solution | None = None,  # internal: init="learned"'s start with obstacles, made for the whole batch
) -> Solution:
    """Inverse model: the equilibrium shape whose tip is at each target (Eqs. 31–33).

    Args:
        robot: robot parameters.
        targets: (B, 3) or (3,) desired tip positions P_des, mm, world frame. float64 by default;
            a float32 tensor solves in float32. Device follows the tensor.
        n_elements: number of elements n (≥ 1).
        obstacles: cylinders the backbone may touch but not enter (Sect. 2.4): a
            :class:`~torchcont.Cylinder`, a sequence of them (shared by every sample) or a
            :class:`~torchcont.Cylinders` (per sample). They are inflated by the robot's radius;
            the contact loop is Table 2's (see :mod:`torchcont.solver.contact`, parameters in
            ``config.contact``). A target or a base inside an inflated obstacle is INFEASIBLE.
        init: "auto" (default: "catenary" for heavy robots, w·L³/EI ≥ 100, with the kkt formulation
            and no rest curvature; else "straight"), "straight" (every node at the base orientation,
            the paper's start; bent into an arc with an axial tip-force guess for targets near the
            base axis, where the straight rod is a critical point: :func:`torchcont.model.initial.tilted`;
            turned back for targets behind the base tangent plane: :func:`torchcont.model.initial.uturn`),
            "catenary" (the hanging-chain shape through base and target, and its tip tension as
            the tip-force guess; see :mod:`torchcont.model.initial`), "learned" (the warm-start network
            shipped in ``checkpoints/`` for this robot and n, :mod:`torchcont.warmstart`; with
            obstacles the one with obstacle slots: a network of exactly these cylinders (a scene
            network) hands on its shape, tip force and contact set (or, where its bank of stored
            solutions has neighbours, their contact solution fitted to the target), and the active-set finish starts
            from it in contact (``method="active_set"``, ``finish_rho=1e3`` in place of those fields of
            ``config.contact``; ``init=learned_contact_start(...)`` keeps the config's; a failed start from
            the bank is tried again from a stored solution on another branch of equilibria,
            :func:`torchcont.warmstart.learned_retry_start`, before the default start's re-solve); a general
            network (per-sample cylinders) gives the default start, which measured faster than any
            start of it (:func:`torchcont.warmstart.learned_solve_start`); a clear ValueError if
            there is none), a previous
            :class:`Solution` (shape and tip force), or quaternions (B, n+1, 4). A Solution and "learned" are
            starts near the answer: their free solve begins with μ⁽⁰⁾ = ``config.mu_warm``.
        formulation: "kkt" (constrained minimum, seed note 3) or "paper" (Eq. 33 as least squares).
        config: :class:`LMConfig`; ``LMConfig()`` when None.
        rest_curvature: optional (B, n, 3) or (n, 3) rest curvature ω0 per element, 1/mm.
        model: "vc" (the paper's variable-curvature model, default), or one of its baselines
            (Sect. 3): "pcc" (piecewise constant curvature, minimum bending energy,
            :mod:`torchcont.baselines.pcc`) or "cosserat" (Kirchhoff rod by multiple shooting,
            :mod:`torchcont.baselines.cosserat`). The baselines take no obstacles, formulation,
            rest curvature or LMConfig; ``init`` is passed on.
        backend: the loops that run the solve: "torch" (batched tensor operations, any device),
            "compiled" (numba, one sample per thread, the CPU only; :mod:`torchcont.compiled`: the
            same iterates up to rounding, 9–25× faster for free solves at n = 20; float32 is
            computed in float64 and returned in float32) or "auto" (default: compiled where it
            covers the solve, i.e. on the CPU for the kkt formulation and n ≥ 2, else torch).
        cpu_chunk: on the CPU, batches are solved in chunks of at most this many elements (B·n),
            but never below 1024 samples, so that the working set stays in cache; 0: one chunk.
            Results do not depend on it; CUDA batches are never split.

    Returns:
        :class:`Solution`. Targets farther than L from the base (or inside an obstacle) are
        ``Status.INFEASIBLE`` and are not solved; they never affect the other samples.

    Raises:
        TypeError, ValueError: malformed input (shape, dtype, device, NaN/inf, n_elements < 1), an
            unknown backend, or backend="compiled" for a solve it does not cover.

    Example:
        >>> import torchcont as tc
        >>> sol = tc.solve(tc.Robot.paper(), [[300.0, 0.0, -800.0]])
        >>> bool(sol.converged.all()), float(sol.tip_error.max()) < 1e-6
        (True, True)
    """
    t0 = time.perf_counter()
    if model != "vc":
        return _baseline(
            model, robot, targets, n_elements, obstacles, init, formulation, config, rest_curvature, backend
        )
    config = check_common(robot, n_elements, obstacles, config)
    P, n = _check_targets(targets, formulation), int(n_elements)
    chunk = _chunk_size(cpu_chunk, P, n)
    if P.shape[0] > chunk:  # each chunk a solve of its own (the working set stays in cache)
        check_init(init)
        # init="learned" with obstacles: the network (a scene's or the general one) and with it the contact
        # method are the whole batch's, not each chunk's (cylinders that are a scene in some chunks only)
        learned_init = isinstance(init, str) and init == "learned" and formulation == "kkt"
        cyl_mm = as_cylinders(obstacles, len(P), P.dtype, P.device) if learned_init else None
        learned = learned_solve_start(robot, P, n, cyl_mm) if cyl_mm is not None else None
        if cyl_mm is not None and learned is None:  # a general network: the default start, in every chunk
            init = "auto"
        rows = [slice(s, s + chunk) for s in range(0, len(P), chunk)]
        parts = [
            solve(robot, P[sl], n, batch_slice(obstacles, sl, len(P)), batch_slice(init, sl, len(P)), formulation,
                  config, batch_slice(rest_curvature, sl, len(P)), backend=backend, cpu_chunk=0, _fallback=_fallback,
                  _stabilise=_stabilise, _learned=batch_slice(learned, sl, len(P)))
            for sl in rows
        ]  # fmt: skip
        return dataclasses.replace(Solution.cat(parts), seconds=time.perf_counter() - t0)
    case = _Inverse.build(robot, P, n, obstacles, formulation, rest_curvature)
    run = backends.select(backend, P.device, P.dtype, formulation, n)
    start = case.start(robot, init, _learned)
    if start.finish:  # a scene network's contact set: the active-set method, its finish and its fallbacks
        config = dataclasses.replace(config, contact=dataclasses.replace(config.contact, **LEARNED_CONTACT))

    def resolve(rows: Tensor, targets: Tensor | None, init: Any, cfg: LMConfig, fallback: bool, n_r: int = n):
        rest = None if case.rest is None else case.rest[rows].repeat_interleave(n_r // n, 1)
        P_rows = P[rows] if targets is None else targets
        cyl = () if case.cyl_mm is None else case.cyl_mm.index(rows)
        kw = dict(backend=backend, cpu_chunk=cpu_chunk, _fallback=fallback, _stabilise=False)
        return solve(robot, P_rows, n_r, cyl, init, formulation, cfg, rest, **kw)

    L = robot.length
    if start.multipliers is not None:  # a previous contact solution: the contact loop starts in contact
        contact = run.solve_contact(
            case.problem, start.result, case.cyl, config, config.contact, case.feasible, L, start.multipliers
        )
        sol = case.finish(robot, contact.result, contact, t0, run)
        if start.finish and _fallback:  # init="learned" from the scene's bank: another branch before the cold re-solve
            _retry_learned(robot, sol, case, n, config, resolve)
        fallbacks.cold_restart(sol, case.feasible, config, resolve)
    else:
        free_config = config.for_warm_start() if start.near else config
        test = _stabilise and formulation == "kkt" and case.cyl is None  # the loop tests its answers
        result = run.levenberg_marquardt(
            case.problem, start.result.state, free_config, active=case.feasible, stability=test
        )
        if formulation == "kkt" and config.continuation:
            fallbacks.ray_continuation(case.problem, result, case.qb, config, run)
            fallbacks.patient_restart(case.problem, result, start.result.state, free_config, run)
        contact = None
        if case.cyl is not None:  # Table 2: the free solution first, then the interference loop
            contact = run.solve_contact(case.problem, result, case.cyl, config, config.contact, case.feasible, L)
            result = contact.result
        sol = case.finish(robot, result, contact, t0, run)
        if case.cyl is not None and _fallback:
            # float32's first loop fails on rows its resume brings to the float64 answer: it keeps the retries
            descends = fallbacks.descent_runs(config, formulation) and P.dtype == torch.float64
            fallbacks.contact_retries(sol, case.feasible, config, resolve, descends)
            fallbacks.contact_ray_continuation(sol, case.feasible, P, case.base, L, config, resolve)
            if fallbacks.descent_runs(config, formulation):
                fallbacks.contact_descent(robot, sol, case.feasible, case.problem, case.F_ref, case.cyl, case.rest,
                                          config, run, resolve)  # fmt: skip
    if _stabilise and formulation == "kkt":  # CONVERGED means a stable equilibrium (issue #23)
        has = case.cyl is not None
        problem, F_ref = case.problem, case.F_ref
        known = result.stable if start.multipliers is None and not has else None
        fallbacks.stabilise_inverse(robot, sol, problem, F_ref, case.cyl, has, case.rest, config, run, resolve, known,
                                    catenary_tried=start.catenary)  # fmt: skip
    sol.seconds = time.perf_counter() - t0
    return sol


def _retry_learned(robot: Robot, sol: Solution, case: _Inverse, n: int, config: LMConfig, resolve) -> None:
    """The samples whose start from a stored neighbour failed, solved again (in place) from the nearest stored
    solution on another branch (:func:`torchcont.warmstart.learned_retry_start`); the iterations of both add up."""
    redo = (case.feasible & ~sol.converged).nonzero().squeeze(1)
    if not redo.numel():
        return
    alt, has = learned_retry_start(robot, case.P[redo], n, case.cyl_mm.index(redo))
    if alt is None:
        return
    rows = redo[has]
    cfg = dataclasses.replace(config, contact=dataclasses.replace(config.contact, cold_restart=False))
    again = resolve(rows, None, alt, cfg, False)
    ok = again.converged
    replace_rows(sol, rows[ok], again.index(ok))
    sol.iterations[rows[~ok]] += again.iterations[~ok]


def _check_targets(targets: Any, formulation: str) -> Tensor:
    if formulation not in ("kkt", "paper"):
        raise ValueError(f"formulation must be 'kkt' or 'paper', got {formulation!r}")
    device = targets.device if isinstance(targets, Tensor) else None
    P = check_batch(as_tensor(targets, "targets", device=device), "targets", (3,), None)
    if P.shape[0] == 0:
        raise ValueError("targets must have at least one row, got shape (0, 3)")
    return P


def _chunk_size(cpu_chunk: Any, P: Tensor, n: int) -> int:
    """Samples per chunk: ≥ MIN_CHUNK (smaller batches pay more fixed per-operation cost than they
    save in cache); CUDA batches and ``cpu_chunk=0`` are one chunk."""
    if isinstance(cpu_chunk, bool) or not isinstance(cpu_chunk, numbers.Integral):
        raise TypeError(f"cpu_chunk must be an integer, got {cpu_chunk!r}")
    if cpu_chunk < 0:
        raise ValueError(f"cpu_chunk must be ≥ 0, got {cpu_chunk!r}")
    return max(MIN_CHUNK, int(cpu_chunk) // n) if cpu_chunk and P.device.type == "cpu" else P.shape[0]


# The contact settings of init="learned" from a scene network's contact set, whatever config.contact's:
# the active-set finish from that set, with a softer proximal ρ than a previous answer's (the forces are a
# network's guess). Measured against Table 2's warm loop and other ρ in docs/data.md.
LEARNED_CONTACT = dict(method="active_set", finish_rho=1e3)


@dataclasses.dataclass
class _Start:
    """The start of a solve: ``result`` (its state, not yet converged), ``multipliers`` (B, K, 2n) of
    a previous contact solution (or None), ``near``: a start near the answer (μ⁽⁰⁾ = mu_warm),
    ``finish``: the solve runs with :data:`LEARNED_CONTACT` in ``config.contact`` (``init="learned"``
    with a scene network's contact set: the finish from it, and the re-solve of a failure)."""

    result: LMResult
    multipliers: Tensor | None = None
    near: bool = False
    finish: bool = False
    catenary: bool = False  # the hanging-chain start (a re-solve from it would repeat the solve)


def _unsolved(state: State) -> LMResult:
    B, dev = state.q.shape[0], state.q.device
    return LMResult(
        state, not_converged(B, dev), torch.zeros(B, dtype=torch.long, device=dev), state.q.new_full((B,), float("inf"))
    )


@dataclasses.dataclass
class _Inverse:
    """The non-dimensional problem of :func:`solve` (lengths in L, forces in F_ref) and what turns
    its answer back into mm and N."""

    problem: RodProblem
    feasible: Tensor  # (B,) bool: target within reach and outside every (inflated) obstacle
    P: Tensor  # (B, 3) targets, mm
    base: Tensor
    qb: Tensor
    F_ref: Tensor
    cyl: Cylinders | None  # relative to the base, in L, inflated by the robot's radius
    cyl_mm: Cylinders | None  # as given, for the re-solves
    rest: Tensor | None  # (B, n, 3) rest curvature, 1/mm

    @staticmethod
    def build(robot: Robot, P: Tensor, n: int, obstacles: Any, formulation: str, rest_curvature: Any) -> _Inverse:
        B, dtype, device = P.shape[0], P.dtype, P.device
        base, qb, g, D = robot_tensors(robot, dtype, device)
        cyl = scaled_obstacles(robot, obstacles, B, base)
        if cyl is not None and formulation != "kkt":
            raise ValueError(f"obstacles need formulation='kkt' (the paper form has no contact), got {formulation!r}")
        rest = None
        if rest_curvature is not None:
            rest = check_batch(as_tensor(rest_curvature, "rest_curvature", dtype, device), "rest_curvature", (n, 3), B)
            rest = rest.expand(B, n, 3)
        L = robot.length
        F_ref = torch.full((B,), robot.EI / L**2 + robot.weight_per_length * L, dtype=dtype, device=device)
        feasible = (P - base).norm(dim=-1) <= L
        if cyl is not None:
            feasible &= ~inside(cyl, (P - base) / L) & ~inside(cyl, torch.zeros_like(P))
        gravity_forces, stiffness = scaled_loads(robot, n, F_ref, g, D, dtype, device)
        problem = RodProblem(
            formulation=formulation,
            n=n,
            stiffness=stiffness,
            gravity_forces=gravity_forces,
            target=(P - base) / L,
            rest_curvature=None if rest is None else rest * L,
        )
        cyl_mm = as_cylinders(obstacles, B, dtype, device)
        return _Inverse(problem, feasible, P, base, qb, F_ref, cyl, cyl_mm, rest)

    def start(self, robot: Robot, init: Any, learned: Solution | None = None) -> _Start:
        """The start named by ``init`` (see :func:`solve`); ``learned``: init="learned"'s start with
        obstacles if already made (for the whole batch of a chunked solve)."""
        check_init(init)
        P, B, n, kkt = self.P, self.P.shape[0], self.problem.n, self.problem.formulation == "kkt"
        dtype, device = P.dtype, P.device
        y = torch.zeros(B, 3 if kkt else 0, dtype=dtype, device=device)
        if isinstance(init, str) and init == "learned" and self.cyl is not None:
            # a scene network's start; elsewhere (a general network) the default start, measured faster
            learned = learned if learned is not None else learned_solve_start(robot, P, n, self.cyl_mm)
            init = "auto" if learned is None else init
        if init is None or (isinstance(init, str) and init == "auto"):
            heavy = initial.is_heavy(robot) and self.rest is None and kkt
            init = "catenary" if heavy else "straight"
        predicted = isinstance(init, str) and init == "learned"
        use_finish = False
        if isinstance(init, str) and init == "straight":
            q, f_guess = initial.tilted(robot, P, n)
            y = -f_guess / self.F_ref[:, None] if kkt else y
        elif isinstance(init, str) and init == "catenary":
            if robot.weight_per_length <= 0:
                raise ValueError("init='catenary' needs a robot with weight_per_length > 0")
            # infeasible targets are not solved; give them a reachable point for the guess
            reach = (P - self.base).norm(dim=-1)
            scale = (0.99 * robot.length / reach.clamp_min(1e-300))[:, None]
            q, f_guess = initial.catenary(
                robot, torch.where(self.feasible[:, None], P, self.base + (P - self.base) * scale), n
            )
            y = -f_guess / self.F_ref[:, None] if kkt else y
        elif predicted:
            if self.cyl is not None:  # a scene network's start: its shape, tip force and contact set
                init = learned
                q, f_guess = init.quaternions, init.tip_force
                use_finish = init.contact_multipliers.shape[1] > 0
            else:
                q, f_guess = learned_start(robot, P, n)
            q = q.to(dtype)
            y = -f_guess.to(dtype) / self.F_ref[:, None] if kkt else y
        else:
            q = initial_quaternions(init, B, n, self.qb, dtype, device)
            if kkt and isinstance(init, Solution) and init.formulation == "kkt":
                y = (-init.tip_force.to(dtype) / self.F_ref[:, None]).expand(B, 3).clone()
        warm = warm_multipliers(init, self.cyl, B, n, self.F_ref)
        near = predicted or isinstance(init, Solution)
        catenary = isinstance(init, str) and init == "catenary"
        return _Start(_unsolved(State(q, y)), warm, near=near, finish=use_finish, catenary=catenary)

    def finish(self, robot: Robot, result: LMResult, contact: Any, t0: float, run: backends.Backend) -> Solution:
        result.status[~self.feasible] = int(Status.INFEASIBLE)
        return finish(robot, self.problem, result, self.base, self.F_ref, self.P, None, t0, contact, run.positions)


@_without_autograd
def equilibrium(
    robot: Robot,
    tip_force: ArrayLike | None = None,
    tip_moment: ArrayLike | None = None,
    rest_curvature: ArrayLike | None = None,
    n_elements: int = 20,
    obstacles: Sequence = (),
    init: Any = None,
    config: LMConfig | None = None,
    *,
    backend: str = "auto",
    _stabilise: bool = True,  # internal: the contact re-solves of a saddle are tested by their caller
) -> Solution:
    """Forward model: the equilibrium shape under gravity and the given loads (Eq. 31).

    Args:
        robot: robot parameters.
        tip_force: (B, 3) or (3,) external force on the tip, N, world frame.
        tip_moment: (B, 3) or (3,) external moment on the tip, N·mm, world frame (fixed direction).
        rest_curvature: (B, n, 3) or (n, 3) rest curvature ω0 per element, 1/mm (actuation).
        init: None or "straight" (default), "learned" (the shipped forward network of this robot
            and n, from the rest curvature; ValueError where none matches), a Solution or
            quaternions (B, n+1, 4).
        n_elements, obstacles, config, backend: as in :func:`solve` ("auto": compiled on the
            CPU without a tip moment, n ≥ 2). With obstacles the batch size is
            also that of a per-sample :class:`~torchcont.Cylinders`; a base inside an obstacle is
            INFEASIBLE. The contact loop solves the equilibrium equations by least squares; an
            answer that is a saddle of the total potential is replaced by the lowest-energy stable
            answer of its re-solves (:func:`torchcont.solver.fallbacks.stabilise_forward`), or is
            UNSTABLE.

    Returns:
        :class:`Solution` with B = the batch size of the loads (1 if none is batched).

    Example:
        >>> import torchcont as tc
        >>> robot = tc.Robot(weight_per_length=0.0, base_quaternion=(1, 0, 0, 0))
        >>> sol = tc.equilibrium(robot, tip_moment=[0.0, robot.EI * 1e-3, 0.0])  # κ = 1e-3 /mm
        >>> bool(sol.converged.all())
        True
    """
    t0 = time.perf_counter()
    config = check_common(robot, n_elements, obstacles, config)
    case = _Forward.build(robot, tip_force, tip_moment, rest_curvature, int(n_elements), obstacles, init)
    run = backends.select(backend, case.f.device, case.f.dtype, "forward", case.problem.n, case.tau)
    start = case.start(robot, init)

    def resolve(rows: Tensor, scale: float | None, init: Any, cfg: LMConfig, fallback: bool,
                n_r: int | None = None) -> Solution:  # fmt: skip
        """The rows again (on n_r elements), their loads (tip force, tip moment, rest curvature) ×
        ``scale`` (None: 1)."""
        s = 1.0 if scale is None else scale
        n = case.problem.n if n_r is None else n_r
        rest = None if case.rest is None else (case.rest[rows] * s).repeat_interleave(n // case.problem.n, 1)
        cyl = case.cyl_mm.index(rows)
        return equilibrium(robot, case.f[rows] * s, case.tau[rows] * s, rest, n, cyl, init, cfg, backend=backend,
                           _stabilise=False)  # fmt: skip

    L = robot.length
    if start.multipliers is not None:  # a previous contact solution: the contact loop starts in contact
        contact = run.solve_contact(
            case.problem, start.result, case.cyl, config, config.contact, case.feasible, L, start.multipliers
        )
        sol = case.finish(robot, contact.result, contact, t0, run)
        fallbacks.cold_restart(sol, case.feasible, config, resolve)
        case.stabilise(robot, sol, config, run, resolve, _stabilise)
        sol.seconds = time.perf_counter() - t0
        return sol
    conservative = case.problem.conservative  # the loop tests its converged answers (leave_saddles)
    result = run.levenberg_marquardt(case.problem, start.result.state, config, active=case.feasible,
                                     stability=conservative)  # fmt: skip
    if config.continuation:
        fallbacks.load_ramp(case.problem, result, case.qb, config, run)
    if case.problem.conservative:  # pushes off saddles are a fallback; the test always runs
        tries = fallbacks.SADDLE_TRIES if config.continuation else 0
        fallbacks.leave_saddles(case.problem, result, config, run, tries)
    contact = None
    if case.cyl is not None:
        contact = run.solve_contact(case.problem, result, case.cyl, config, config.contact, case.feasible, L)
        result = contact.result
    sol = case.finish(robot, result, contact, t0, run)
    if case.cyl is not None:
        case.stabilise(robot, sol, config, run, resolve, _stabilise)
        sol.seconds = time.perf_counter() - t0
    return sol


@dataclasses.dataclass
class _Forward:
    """The non-dimensional problem of :func:`equilibrium` and what turns its answer back into mm and N."""

    problem: RodProblem
    feasible: Tensor  # (B,) bool: the base outside every (inflated) obstacle
    f: Tensor  # (B, 3) tip force, N
    tau: Tensor  # (B, 3) tip moment, N·mm
    rest: Tensor | None  # (B, n, 3) rest curvature, 1/mm
    base: Tensor
    qb: Tensor
    F_ref: Tensor
    cyl: Cylinders | None
    cyl_mm: Cylinders | None

    @staticmethod
    def build(
        robot: Robot, tip_force: Any, tip_moment: Any, rest_curvature: Any, n: int, obstacles: Any, init: Any
    ) -> _Forward:
        given = [x for x in (tip_force, tip_moment, rest_curvature, init) if isinstance(x, Tensor)]
        dtype = given[0].dtype if given else torch.float64
        device = given[0].device if given else torch.device("cpu")

        def batch(x, name, trailing):
            return None if x is None else check_batch(as_tensor(x, name, dtype, device), name, trailing, None)

        f, tau = batch(tip_force, "tip_force", (3,)), batch(tip_moment, "tip_moment", (3,))
        rest = batch(rest_curvature, "rest_curvature", (n, 3))
        for name, t in (("tip_force", f), ("tip_moment", tau), ("rest_curvature", rest)):
            if t is not None and t.shape[0] == 0:
                raise ValueError(f"{name} must have at least one row, got shape {tuple(t.shape)}")
        if isinstance(obstacles, Cylinders) and obstacles.batch == 0:
            raise ValueError(
                f"obstacles must have at least one sample, got radius of shape {tuple(obstacles.radius.shape)}"
            )
        sizes = {t.shape[0] for t in (f, tau, rest) if t is not None} - {1}
        if isinstance(obstacles, Cylinders) and obstacles.batch != 1:
            sizes.add(obstacles.batch)
        if len(sizes) > 1:
            raise ValueError(
                f"tip_force, tip_moment, rest_curvature and obstacles have incompatible batch sizes {sorted(sizes)}"
            )
        B = sizes.pop() if sizes else 1
        f = (f if f is not None else torch.zeros(1, 3, dtype=dtype, device=device)).expand(B, 3)
        tau = (tau if tau is not None else torch.zeros(1, 3, dtype=dtype, device=device)).expand(B, 3)
        rest = None if rest is None else rest.expand(B, n, 3)
        base, qb, g, D = robot_tensors(robot, dtype, device)
        L = robot.length
        F_ref = robot.EI / L**2 + robot.weight_per_length * L + f.norm(dim=-1) + tau.norm(dim=-1) / L
        if rest is not None:
            F_ref = F_ref + robot.EI * rest.norm(dim=-1).amax(-1) / L
        gravity_forces, stiffness = scaled_loads(robot, n, F_ref, g, D, dtype, device)
        problem = RodProblem(
            formulation="forward",
            n=n,
            stiffness=stiffness,
            gravity_forces=gravity_forces,
            tip_force=f / F_ref[:, None],
            tip_moment=tau / (F_ref[:, None] * L),
            rest_curvature=None if rest is None else rest * L,
        )
        cyl = scaled_obstacles(robot, obstacles, B, base)
        feasible = torch.ones(B, dtype=torch.bool, device=device)
        if cyl is not None:
            feasible &= ~inside(cyl, torch.zeros(B, 3, dtype=dtype, device=device))
        cyl_mm = as_cylinders(obstacles, B, dtype, device)
        return _Forward(problem, feasible, f, tau, rest, base, qb, F_ref, cyl, cyl_mm)

    def start(self, robot: Robot, init: Any) -> _Start:
        """None or "straight" (the paper's start), "learned" (the forward network of this robot and
        n, from the rest curvature), a Solution (its shape, and in contact its multipliers) or
        quaternions (B, n+1, 4)."""
        B, n, dtype, device = self.f.shape[0], self.problem.n, self.f.dtype, self.f.device
        if init is None or (isinstance(init, str) and init == "straight"):
            q = initial.straight(robot, B, n, dtype, device)
        elif isinstance(init, str) and init == "learned":
            rest = self.rest if self.rest is not None else torch.zeros(B, n, 3, dtype=dtype, device=device)
            q = learned_forward_start(robot, rest.expand(B, n, 3), n).to(dtype)
        elif isinstance(init, str):
            raise ValueError(
                f"init of equilibrium must be None, 'straight', 'learned', a Solution or a tensor, got {init!r}"
            )
        else:
            q = initial_quaternions(init, B, n, self.qb, dtype, device)
        warm = warm_multipliers(init, self.cyl, B, n, self.F_ref)
        return _Start(_unsolved(State(q, q.new_zeros(B, 0))), warm)

    def finish(self, robot: Robot, result: LMResult, contact: Any, t0: float, run: backends.Backend) -> Solution:
        result.status[~self.feasible] = int(Status.INFEASIBLE)
        return finish(robot, self.problem, result, self.base, self.F_ref, None, self.f, t0, contact, run.positions)

    def stabilise(self, robot: Robot, sol: Solution, config: LMConfig, run: backends.Backend, resolve, on: bool):
        """CONVERGED contact answers are stable ones (issue #23; conservative loads: a tip moment
        is a follower load, not tested); ``on`` False in the re-solves, which their caller tests."""
        if on and self.problem.conservative:
            fallbacks.stabilise_forward(robot, sol, self.problem, self.F_ref, self.cyl, self.rest, self.f, config,
                                        run, resolve)  # fmt: skip


def _baseline(model, robot, targets, n_elements, obstacles, init, formulation, config, rest_curvature, backend):
    """``solve(..., model="pcc"|"cosserat")``: the baselines of Sect. 3 behind the same call."""
    if model != "vc" and model not in BASELINES:
        raise ValueError(f"model must be one of {('vc', *BASELINES)}, got {model!r}")
    has_obstacles = isinstance(obstacles, (Cylinder, Cylinders)) or bool(tuple(obstacles or ()))
    unsupported = {
        "obstacles": has_obstacles,
        "formulation": formulation != "kkt",
        "config": config is not None,
        "rest_curvature": rest_curvature is not None,
        "backend": backend != "auto",
    }
    bad = [k for k, v in unsupported.items() if v]
    if bad:
        raise ValueError(f"model={model!r} does not take {', '.join(bad)}; those apply to the VC model only")
    return BASELINES[model](robot, targets, n_elements, init)
