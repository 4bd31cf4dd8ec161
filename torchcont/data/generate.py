"""Generate a dataset: draw targets per chunk, solve them in batches, store the converged samples.

Chunk k of a dataset with seed s, chunk size C and N samples holds the targets
j = k·C … min((k+1)·C, N) − 1, drawn from :func:`~torchcont.data.sampling.chunk_generator` (s, k) and
solved in one call of :func:`torchcont.solve` (init "auto": the closed-form hanging-chain start for
heavy robots). Its content depends on nothing but (identity, k), so chunks can be produced in any
order, skipped when already on disk (resume), or split across processes (``shard=(i, N)`` takes the
chunks k ≡ i mod N).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import time
import warnings
from pathlib import Path

import torch
from torch import Tensor

from .. import _io
from ..model.obstacles import signed_distance
from ..model.robot import Robot
from ..solver.api import solve
from ..solver.config import LMConfig
from ..solver.inputs import scaled_obstacles
from ..solver.status import Status
from . import storage
from .obstacles import FIELDS as OBSTACLE_FIELDS
from .obstacles import ObstacleConfig, chunk_problems, scene_cylinders, to_cylinders
from .obstacles import scenes as scene_set_of
from .sampling import Coverage, SamplingConfig, chunk_generator, coverage, sample_targets

INIT = "auto"


@dataclasses.dataclass
class GenerateSummary:
    """What one call of :func:`generate` did, for its shard.

    Attributes:
        path: dataset directory.
        shard: (i, N).
        chunks: chunks of this shard.
        chunks_written: chunks solved and written by this call.
        chunks_skipped: chunks already on disk (resume).
        attempted: targets of this shard's chunks (all, written or skipped).
        kept: converged samples among them.
        coverage: :class:`Coverage` of this shard's targets and failures.
        seconds: wall-clock time of this call.
        solve_seconds: time spent inside :func:`torchcont.solve` by this call.
        complete: every chunk of the whole dataset (all shards) is on disk.
        attempted_now: targets solved by this call.
        obstacles: the dataset has per-sample obstacles.
        in_contact: kept samples (this shard) whose solution touches an obstacle.
        chunks_regenerated: chunks found corrupt on disk (content hash) and written again by this call.
    """

    path: str
    shard: tuple[int, int]
    chunks: int
    chunks_written: int
    chunks_skipped: int
    attempted: int
    kept: int
    coverage: Coverage
    seconds: float
    solve_seconds: float
    complete: bool
    attempted_now: int = 0
    obstacles: bool = False
    in_contact: int = 0
    chunks_regenerated: int = 0

    @property
    def failed(self) -> int:
        return self.attempted - self.kept

    @property
    def failed_share(self) -> float:
        return self.failed / self.attempted if self.attempted else 0.0

    def text(self) -> str:
        solving = (f"{self.solve_seconds:.1f} s solving, {self.attempted_now / self.solve_seconds:.0f} solves/s"
                   if self.solve_seconds > 0 else "nothing left to solve")  # fmt: skip
        return "\n".join(
            [
                f"dataset {self.path} shard {self.shard[0]}/{self.shard[1]}: {self.chunks} chunks "
                f"({self.chunks_written} written now, {self.chunks_skipped} already on disk"
                + (
                    f", {self.chunks_regenerated} corrupt {'one' if self.chunks_regenerated == 1 else 'ones'} "
                    "regenerated)"
                    if self.chunks_regenerated
                    else ")"
                ),
                f"samples: {self.attempted} attempted, {self.kept} kept, {self.failed} failed "
                f"({100 * self.failed_share:.2f}%)",
                *(
                    [
                        f"obstacles: {self.in_contact} of {self.kept} kept samples in contact "
                        f"({100 * self.in_contact / max(self.kept, 1):.1f}%)"
                    ]
                    if self.obstacles
                    else []
                ),
                f"time: {self.seconds:.1f} s ({solving})",
                "coverage:",
                self.coverage.text(),
                "complete" if self.complete else "incomplete: other shards or chunks still missing",
            ]
        )


def identity(
    robot: Robot,
    samples: int,
    n_elements: int,
    seed: int,
    chunk: int,
    sampling: SamplingConfig,
    solver: LMConfig,
    obstacles: ObstacleConfig | None = None,
) -> dict:
    """The settings that determine a dataset's content (JSON-normalised: tuples become lists).

    ``obstacles`` is None in free space (the identity, and so its hash, is then the one of the
    free-space datasets written before obstacles existed)."""
    from .. import __version__

    ident = {
        "robot": dataclasses.asdict(robot),
        "n_elements": int(n_elements),
        "samples": int(samples),
        "chunk": int(chunk),
        "chunks": -(-int(samples) // int(chunk)),
        "seed": int(seed),
        "sampling": dataclasses.asdict(sampling),
        "solver": dataclasses.asdict(solver),
        "formulation": "kkt",
        "init": INIT,
        "dtype": "float64",
        "obstacles": None if obstacles is None else dataclasses.asdict(obstacles),
        "torchcont_version": __version__,
    }
    if obstacles is not None and not obstacles.cylinders:
        del ident["obstacles"]["cylinders"]  # drawn scenes: the identity (and hash) of the datasets before the field
    return json.loads(json.dumps(ident))


def chunk_targets(robot: Robot, ident: dict, k: int) -> Tensor:
    """(count, 3) targets of chunk k (count = C, or the remainder for the last chunk)."""
    C, N = ident["chunk"], ident["samples"]
    count = min(C, N - k * C)
    if count <= 0:
        raise ValueError(f"chunk {k} is out of range for {N} samples in chunks of {C}")
    return sample_targets(robot, count, chunk_generator(ident["seed"], k), SamplingConfig(**ident["sampling"]))


def solve_chunk(
    robot: Robot,
    targets: Tensor,
    n_elements: int,
    solver: LMConfig | None = None,
    first_index: int = 0,
    device: str | torch.device = "cpu",
    obstacles: dict[str, Tensor] | None = None,
    scene: Tensor | None = None,
) -> dict[str, Tensor]:
    """Solve ``targets`` (B, 3) and split the result into stored arrays (all on the CPU).

    Args:
        obstacles: per-sample cylinders as stored (``point`` (B, K, 3), ``direction``,
            ``radius`` (B, K), ``length``, ``mask``), or None in free space.
        scene: (B,) int64 scene index of each sample (scene datasets), stored as ``scene``.

    Returns:
        the SAMPLE_FIELDS of the converged samples and the FAILED_FIELDS of the others
        (see :mod:`torchcont.data.storage`); with obstacles also the OBSTACLE_SAMPLE_FIELDS
        and OBSTACLE_FAILED_FIELDS.

    Example:
        >>> import torchcont as tc
        >>> t = solve_chunk(tc.Robot.paper(), torch.tensor([[300.0, 0.0, -800.0]]), 4)
        >>> tuple(t["quaternions"].shape), tuple(t["failed_targets"].shape)
        ((1, 5, 4), (0, 3))
    """
    cyl = None
    if obstacles is not None:
        cyl = to_cylinders({f: obstacles[f].to(device) for f in OBSTACLE_FIELDS})
    sol = solve(
        robot, targets.to(device), n_elements=n_elements, init=INIT, config=solver, obstacles=() if cyl is None else cyl
    )
    ok = sol.converged.cpu()
    index = torch.arange(first_index, first_index + targets.shape[0], dtype=torch.int64)

    def cpu(t: Tensor) -> Tensor:
        return t.detach().cpu()

    out = {
        "index": index[ok],
        "targets": targets[ok].to(torch.float64).cpu(),
        "quaternions": cpu(sol.quaternions)[ok],
        "positions": cpu(sol.positions)[ok],
        "tip_force": cpu(sol.tip_force)[ok],
        "contact_forces": cpu(sol.contact_forces)[ok],
        "iterations": cpu(sol.iterations).to(torch.int64)[ok],
        "status": cpu(sol.status).to(torch.int64)[ok],
        "residual": cpu(sol.residual)[ok],
        "tip_error": cpu(sol.tip_error)[ok],
        "failed_index": index[~ok],
        "failed_targets": targets[~ok].to(torch.float64).cpu(),
        "failed_status": cpu(sol.status).to(torch.int64)[~ok],
    }
    if obstacles is not None:
        K = obstacles["radius"].shape[1]
        B, n1 = sol.positions.shape[:2]
        contacts = cpu(sol.contacts)
        lam = cpu(sol.contact_multipliers)
        if contacts.shape[-1] != K:  # the solver drops an obstacle set with no cylinder at all
            contacts = torch.zeros(B, n1, K, dtype=torch.bool)
            lam = torch.zeros(B, K, 2 * (n1 - 1), dtype=sol.positions.dtype)
        out.update(
            contacts=contacts[ok],
            contact_multipliers=lam[ok],
            penetration=cpu(sol.penetration)[ok],
            outer_iterations=cpu(sol.outer_iterations).to(torch.int64)[ok],
        )
        for f in OBSTACLE_FIELDS:
            o = obstacles[f].cpu()
            out[f"obstacles.{f}"] = o[ok]
            out[f"failed_obstacles.{f}"] = o[~ok]
        if scene is not None:
            out["scene"] = scene.cpu().to(torch.int64)[ok]
            out["failed_scene"] = scene.cpu().to(torch.int64)[~ok]
    return {k: v.contiguous() for k, v in out.items()}


def _coverage_of_chunk(robot: Robot, t: dict[str, Tensor], sampling: SamplingConfig) -> Coverage:
    P = torch.cat((t["targets"], t["failed_targets"]))
    failed = torch.cat(
        (torch.zeros(len(t["targets"]), dtype=torch.bool), torch.ones(len(t["failed_targets"]), dtype=torch.bool))
    )
    return coverage(robot, P, failed, sampling)


def _check_scene(robot: Robot, obstacles: ObstacleConfig) -> None:
    """A given scene whose cylinder (inflated by the robot's radius) holds the base makes every
    target INFEASIBLE: refuse it before solving anything."""
    base = torch.tensor(robot.base_position, dtype=torch.float64)
    cyl = scaled_obstacles(robot, scene_cylinders(obstacles), 1, base)
    phi, _ = signed_distance(cyl, torch.zeros(1, 1, 3, dtype=torch.float64))
    for k in (phi.flatten() <= 0).nonzero().flatten().tolist():
        raise ValueError(f"scene cylinder {k} holds the robot's base (inflated by d/2): every target is INFEASIBLE")


def generate(
    out: str | os.PathLike,
    robot: Robot,
    samples: int,
    n_elements: int = 20,
    seed: int = 0,
    chunk: int = 4096,
    shard: tuple[int, int] = (0, 1),
    sampling: SamplingConfig | None = None,
    solver: LMConfig | None = None,
    device: str | torch.device = "cpu",
    progress: bool = True,
    max_chunks: int | None = None,
    obstacles: ObstacleConfig | None = None,
) -> GenerateSummary:
    """Generate (or resume) the dataset in ``out``: this shard's missing chunks.

    Args:
        out: dataset directory (created if needed).
        robot: robot to solve for.
        samples: number of targets drawn in total (all shards); the dataset keeps the converged ones.
        n_elements: n.
        seed: dataset seed; chunk k draws from (seed, k).
        chunk: targets per chunk (one solve call, one file).
        shard: (i, N): this process writes chunks k ≡ i (mod N).
        sampling: :class:`SamplingConfig` (default when None).
        solver: :class:`LMConfig` (default when None).
        device: where to solve ("cpu", "cuda", "cuda:1"); stored data are always on the CPU.
        progress: show a tqdm bar (samples/s, ETA) on stderr.
        max_chunks: stop after writing this many chunks (for tests and partial runs).
        obstacles: :class:`~torchcont.data.obstacles.ObstacleConfig` for per-sample cylinders
            (solved with Table 2's contact loop, contact outputs stored); None: free space.

    Returns:
        :class:`GenerateSummary`.

    Raises:
        ValueError: bad sizes or shard, or ``out`` holds a dataset made with other settings.

    Example:
        >>> import tempfile, torchcont as tc
        >>> d = tempfile.mkdtemp()
        >>> s = generate(d, tc.Robot.paper(), samples=6, n_elements=8, chunk=4, progress=False)
        >>> s.attempted, s.chunks_written, s.complete
        (6, 2, True)
        >>> generate(d, tc.Robot.paper(), samples=6, n_elements=8, chunk=4, progress=False).chunks_skipped
        2
    """
    t_start = time.perf_counter()
    for name, v in (("samples", samples), ("chunk", chunk), ("n_elements", n_elements)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be an integer ≥ 1, got {v!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an integer ≥ 0, got {seed!r}")
    i, N = shard
    if N < 1 or not (0 <= i < N):
        raise ValueError(f"shard must satisfy 0 ≤ i < N, got {i}/{N}")
    sampling = sampling or SamplingConfig()
    solver = solver or LMConfig()
    if obstacles is not None and not isinstance(obstacles, ObstacleConfig):
        raise TypeError(f"obstacles must be an ObstacleConfig or None, got {type(obstacles).__name__}")
    if obstacles is not None and obstacles.cylinders:
        _check_scene(robot, obstacles)
    ident = identity(robot, samples, n_elements, seed, chunk, sampling, solver, obstacles)
    from .. import __version__

    created = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "torchcont_version": __version__,
        "torch_version": torch.__version__,
        "host": platform.node(),
    }
    path = Path(out)
    ident = storage.open_or_create(path, ident, created)["identity"]  # a resumed dataset keeps its own
    sha = storage.identity_hash(ident)
    mine = storage.shard_chunks(ident["chunks"], (i, N))
    storage.remove_stale_temporaries(path / storage.CHUNK_DIR, [storage.chunk_name(k) for k in mine])
    storage.remove_stale_temporaries(path / storage.PROGRESS_DIR, [f"shard-{i}-of-{N}.json"])
    scan = storage.scan_chunks(path, sha)
    done = {k: f for k, f in scan.good.items() if k in mine}
    corrupt = sorted(k for k in scan.corrupt if k in mine)
    for k in corrupt:  # deterministic per chunk: solving it again gives the bytes it should hold
        warnings.warn(f"{scan.corrupt[k][1]}: regenerating chunk {k}", stacklevel=2)
    todo = [k for k in mine if k not in done]
    progress_file = path / storage.PROGRESS_DIR / f"shard-{i}-of-{N}.json"
    log = _io.load_json(progress_file, "progress log") if progress_file.is_file() else {"shard": [i, N], "chunks": []}
    log["chunks"] = [r for r in log["chunks"] if r["chunk"] in done]

    covs, attempted, kept, solve_s, written, attempted_now, touching, regenerated = [], 0, 0, 0.0, 0, 0, 0, 0
    for k in mine:
        if k in done:
            t = storage.read_chunk(done[k], ("targets", "failed_targets") + (("contacts",) if obstacles else ()))
            covs.append(_coverage_of_chunk(robot, t, sampling))
            attempted += len(t["targets"]) + len(t["failed_targets"])
            kept += len(t["targets"])
            if obstacles is not None:
                touching += int(t["contacts"].flatten(1).any(1).sum())
    scene_set = scene_set_of(robot, obstacles, n_elements) if obstacles is not None and obstacles.scenes else None
    bar = None
    if progress and todo:
        from tqdm import tqdm

        C = ident["chunk"]
        total = sum(min(C, ident["samples"] - k * C) for k in todo)
        bar = tqdm(total=total, unit="sample", unit_scale=True, desc=f"shard {i}/{N}", dynamic_ncols=True)
    try:
        for k in todo:
            if max_chunks is not None and written >= max_chunks:
                break
            t0 = time.perf_counter()
            obs = scene = None
            if obstacles is None:
                P = chunk_targets(robot, ident, k)
            else:  # per-sample obstacles need the free solution (solved here, timed with the chunk)
                P, obs, scene = chunk_problems(robot, ident, k, scene_set)
            t = solve_chunk(
                robot, P, n_elements, solver, first_index=k * ident["chunk"], device=device, obstacles=obs, scene=scene
            )
            dt = time.perf_counter() - t0
            in_contact = int(t["contacts"].flatten(1).any(1).sum()) if obstacles is not None else 0
            touching += in_contact
            storage.write_chunk(path, k, t, sha)
            regenerated += k in corrupt
            solve_s += dt
            written += 1
            attempted_now += len(P)
            attempted += len(P)
            kept += len(t["targets"])
            covs.append(_coverage_of_chunk(robot, t, sampling))
            log["chunks"].append(
                {
                    "chunk": k,
                    "attempted": len(P),
                    "kept": len(t["targets"]),
                    "failed": len(t["failed_targets"]),
                    "solve_seconds": round(dt, 4),
                    "iterations_mean": float(t["iterations"].double().mean()) if len(t["iterations"]) else None,
                    "device": str(device),
                    **({"in_contact": in_contact} if obstacles is not None else {}),
                }
            )
            storage.atomic_write_json(progress_file, log)
            if bar is not None:
                bar.update(len(P))
                bar.set_postfix(failed=f"{100 * (attempted - kept) / max(attempted, 1):.2f}%")
    finally:
        if bar is not None:
            bar.close()
    all_done = storage.completed_chunks(path, sha)
    if covs:
        cov = Coverage.merge(covs)
    else:
        cov = coverage(robot, torch.zeros(0, 3, dtype=torch.float64), config=sampling)
    return GenerateSummary(
        path=str(path),
        shard=(i, N),
        chunks=len(mine),
        chunks_written=written,
        chunks_skipped=len(mine) - len(todo),
        chunks_regenerated=regenerated,
        attempted=attempted,
        kept=kept,
        coverage=cov,
        seconds=time.perf_counter() - t_start,
        solve_seconds=solve_s,
        complete=len(all_done) == ident["chunks"],
        attempted_now=attempted_now,
        obstacles=obstacles is not None,
        in_contact=touching,
    )


def failed_statuses(t: dict[str, Tensor]) -> dict[str, int]:
    """Counts of the failure statuses in a chunk's tensors, by name."""
    return {
        Status(int(s)).name: int(c) for s, c in zip(*torch.unique(t["failed_status"], return_counts=True), strict=True)
    }
