"""Which warm-start network a solve uses: the checkpoint lookup, its cache, and ``init="learned"``.

:func:`learned_start` is what ``tc.solve(..., init="learned")`` calls: it finds a checkpoint made
for that robot and n in ``checkpoints/`` (or ``$TORCHCONT_CHECKPOINTS``) by the sidecar JSON,
caches the network, and returns the predicted shape and tip force; with obstacles ``tc.solve``
calls :func:`learned_solve_start`: a scene-specific checkpoint's start (:func:`learned_contact_start`)
in its scene, the default start elsewhere (the general network's start measured slower). The solver
result never depends on the network being good: the prediction is only LM's starting point; a bad
guess costs iterations, not correctness. A damaged checkpoint is a ValueError that names the file.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor

from ..model.obstacles import Cylinders, as_cylinders
from ..model.robot import Robot
from .bank import load_bank
from .network import WarmStart, check_metadata, mode_of, parse_metadata, slots_of
from .starts import solution_start


def default_checkpoint() -> Path:
    """Path of the shipped checkpoint for the paper robot at n = 20."""
    return checkpoint_dir() / "warmstart_paper_n20.pt"


def checkpoint_dir() -> Path:
    """Where the learned warm starts are looked for: ``$TORCHCONT_CHECKPOINTS`` if set, else the
    repository's ``checkpoints/`` folder (an editable install; a wheel does not carry it)."""
    env = os.environ.get("TORCHCONT_CHECKPOINTS")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "checkpoints"


_CACHE: dict = {}
_BANKS: dict = {}  # checkpoint path → its SceneBank (or None: it has none)
# the scene key rounds mm to 1 µm and axis components to 1e-6, coarser than float32 keeps them, so a
# scene given in float32 has its float64 key
SCENE_DECIMALS_MM, SCENE_DECIMALS_AXIS = 3, 6


def scene_key(obstacles) -> str | None:
    """A key of the cylinders of a fixed scene, or None when the samples do not all share them.

    ``obstacles``: :class:`~torchcont.Cylinders` (B samples, mm, as given to ``tc.solve``) or a
    sequence of Cylinder objects. The key does not depend on the order of the cylinders, on the sign
    of an axis, on which point of an infinite axis is given, or on empty slots; it is what a
    scene-specific checkpoint records (``"scene": {"key": ...}`` in its sidecar) and
    :func:`find_checkpoint` matches.

    Example:
        >>> import torchcont as tc
        >>> a = tc.Cylinder((0.0, 0.0, -377.9), (0.0, 1.0, 1.42), 70.0)
        >>> b = tc.Cylinder((0.0, 100.0, -235.9), (0.0, -1.0, -1.42), 70.0)  # the same infinite cylinder
        >>> scene_key([a]) == scene_key([b])
        True
    """
    canon = canonical_rows(obstacles)
    if canon is None:
        return None
    rows, m = canon
    if not len(rows):  # no samples: no scene they share
        return None
    if not bool((rows == rows[:1]).all() & (m == m[:1]).all()):
        return None
    present = sorted(tuple(float(v) + 0.0 for v in row) for row, on in zip(rows[0], m[0], strict=True) if bool(on))
    if not present:
        return None
    text = json.dumps(present)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def canonical_rows(obstacles) -> tuple[Tensor, Tensor] | None:
    """Each cylinder as the row that :func:`scene_key` hashes: (B, K, 8) float64 (the point, or for an
    infinite axis its foot from the origin, mm; the axis with the sign of its first clear component; radius,
    mm; length, mm, −1 for infinite; rounded to SCENE_DECIMALS_*; zeros in empty slots) and the mask (B, K);
    None without cylinders."""
    if isinstance(obstacles, Cylinders):
        cyl = obstacles if obstacles.count else None
    else:
        cyl = as_cylinders(obstacles, 1, torch.float64, torch.device("cpu"))
    if cyl is None:
        return None
    p, d, r, h = (t.detach().to("cpu", torch.float64) for t in (cyl.point, cyl.direction, cyl.radius, cyl.half_length))
    m = cyl.mask.detach().cpu()
    # a and −a are the same axis: the sign of its first clear component (a unit vector has one ≥ 0.57)
    lead = d.gather(-1, (d.abs() > 1e-3).to(torch.int64).argmax(-1, keepdim=True))
    d = torch.where(lead < 0, -d, d)
    inf = torch.isinf(h)
    foot = p - (p * d).sum(-1, keepdim=True) * d  # any point of an infinite axis: its foot from the origin
    p = torch.where(inf[..., None], foot, p)
    mm = torch.cat((p, r[..., None], torch.where(inf, -1.0, 2 * h)[..., None]), -1).round(decimals=SCENE_DECIMALS_MM)
    rows = torch.cat((mm[..., :3], d.round(decimals=SCENE_DECIMALS_AXIS), mm[..., 3:]), -1)
    return torch.where(m[..., None], rows, torch.zeros_like(rows)), m


def find_checkpoint(
    robot: Robot,
    n_elements: int,
    search: Sequence[str | Path] | None = None,
    obstacles: int = 0,
    mode: str = "inverse",
    scene: str | None = None,
) -> Path:
    """The ``warmstart_*.pt`` in ``search`` (default: ``checkpoints/``) whose sidecar JSON matches.

    Args:
        robot, n_elements: what the checkpoint must be made for.
        search: folders or files.
        obstacles: number of cylinders C of the solve: 0 needs a free-space checkpoint; C > 0 the
            one with the fewest obstacle slots K ≥ C (the extra slots stay empty, as in its data).
        mode: "inverse" (a start of ``tc.solve``) or "forward" (of ``tc.equilibrium`` with rest
            curvature, :func:`learned_forward_start`; free space only).
        scene: :func:`scene_key` of the solve's cylinders (None: they differ between samples). A
            scene-specific checkpoint (trained on one fixed scene, ``"scene"`` in its sidecar) is
            used only for a solve in exactly that scene, and then before any general one.

    Raises:
        ValueError: none matches (the error lists what exists, why each does not fit, and how to
            train one).
    """
    if mode not in ("inverse", "forward"):
        raise ValueError(f"mode must be 'inverse' or 'forward', got {mode!r}")
    if mode == "forward" and obstacles:
        raise ValueError(f"forward warm starts are for free space, got obstacles={obstacles}")
    files: list[Path] = []
    tried, found = [], []
    for s in search if search is not None else [checkpoint_dir()]:
        s = Path(s)
        if s.is_dir():
            files += sorted(s.glob("warmstart_*.pt"))
        elif s.exists():
            files.append(s)
        else:
            tried.append(f"{s} does not exist")
    for f in files:
        side = f.with_name(f.name + ".json")
        try:
            meta = parse_metadata(side.read_text(), str(side))
            check_metadata(meta, robot, n_elements, str(f), None)
            if mode_of(meta) != mode:
                raise ValueError(f"{f} is a {mode_of(meta)} network")
            K = slots_of(meta)
            if (obstacles == 0 and K != 0) or (obstacles > 0 and K < obstacles):
                raise ValueError(f"{f} has {K} obstacle slots")
            own = scene_of(meta)
            if own is not None and own != scene:
                raise ValueError(f"{f} is for another obstacle scene (key {own})")
            found.append((own is None, K, str(f), f))
        except (OSError, ValueError, KeyError) as exc:
            tried.append(str(exc))
    if found:
        return min(found)[3]
    where = f" (searched {checkpoint_dir()}; set TORCHCONT_CHECKPOINTS to another folder)"
    if obstacles:
        raise ValueError(
            f"no learned warm start with obstacles for this robot at n_elements={n_elements} with ≥ {obstacles} "
            f"cylinder slots: " + ("; ".join(tried) if tried else "no checkpoints found") + where + ". Train one: "
            f"torchcont dataset generate --out DIR --samples 36864 --elements {n_elements} --obstacles "
            f"{max(obstacles, 3)}, then python train/train_warmstart.py --config train/warmstart_obstacles.json "
            "--set dataset=DIR --set out=checkpoints/warmstart_NAME.pt; or use init='auto'"
        )
    if mode == "forward":
        raise ValueError(
            f"no learned forward warm start for this robot at n_elements={n_elements}: "
            + ("; ".join(tried) if tried else "no checkpoints found")
            + where
            + ". Train one: python train/train_warmstart.py --config train/warmstart_airbag_forward.json "
            "--set robot=ROBOT_JSON --set out=checkpoints/warmstart_NAME.pt"
        )
    raise ValueError(
        f"no learned warm start for this robot at n_elements={n_elements}: "
        + ("; ".join(tried) if tried else "no checkpoints found")
        + where
        + ". Train one with train/train_warmstart.py, or use init='auto'"
    )


def scene_of(meta: dict) -> str | None:
    """The scene key of a scene-specific checkpoint's metadata (None: a general one)."""
    scene = meta.get("scene")
    return None if not scene else str(scene["key"])


def load_cached(
    robot: Robot,
    n_elements: int,
    device=None,
    search=None,
    obstacles: int = 0,
    mode: str = "inverse",
    scene: str | None = None,
) -> WarmStart:
    """The warm-start network for ``robot``, ``n_elements``, ``obstacles`` cylinders, ``mode`` and
    ``scene`` (see :func:`find_checkpoint`), loaded once and cached (per device and checkpoint folder)."""
    key = (
        robot,
        int(n_elements),
        str(device or "cpu"),
        str(checkpoint_dir()) if search is None else tuple(map(str, search)),
        int(obstacles),
        mode,
        scene,
    )
    if key not in _CACHE:
        path = find_checkpoint(robot, n_elements, search, obstacles, mode, scene)
        meta = parse_metadata(path.with_name(path.name + ".json").read_text(), str(path) + ".json")
        with torch.inference_mode(False):  # ordinary parameters, also when first loaded inside tc.solve
            net = WarmStart.load(path, robot, n_elements, slots_of(meta))
            net.path = path
            _CACHE[key] = net.to(device or "cpu")
    return _CACHE[key]


def learned_init(robot: Robot, targets: Tensor, n_elements: int) -> Tensor:
    """Starting quaternions (B, n+1, 4) for ``tc.solve(..., init="learned")``.

    Args:
        robot: the robot (a checkpoint for exactly this robot and n must exist in ``checkpoints/``).
        targets: (B, 3) targets, mm; the result has their dtype and device.
        n_elements: n.

    Raises:
        ValueError: no checkpoint for this robot and n, or the one found is unreadable (the
            message names the file).

    Example:
        >>> import torchcont as tc
        >>> P = torch.tensor([[300.0, 0.0, -800.0]], dtype=torch.float64)
        >>> q = learned_init(tc.Robot.paper(), P, 20)
        >>> sol = tc.solve(tc.Robot.paper(), P, 20, init=q)
        >>> bool(sol.converged.all())
        True
    """
    return learned_start(robot, targets, n_elements)[0]


def learned_start(robot: Robot, targets: Tensor, n_elements: int) -> tuple[Tensor, Tensor]:
    """Like :func:`learned_init`, with the predicted tip force (B, 3), N, as well.

    For the kkt solve the tip force is the multiplier's start, y = −f / F_ref (F_ref = EI/L² + wL):
    with it the shipped network's start needs 3.4 LM iterations on average instead of 4.6
    (benchmarks/RESULTS.md).

    Example:
        >>> import torchcont as tc
        >>> q, f = learned_start(tc.Robot.paper(), torch.tensor([[300.0, 0.0, -800.0]]), 20)
        >>> tuple(q.shape), tuple(f.shape)
        ((1, 21, 4), (1, 3))
    """
    q, f, _ = load_cached(robot, n_elements, targets.device).predict(targets)
    return q, f


def learned_contact_start(robot: Robot, targets: Tensor, n_elements: int, obstacles):
    """The learned start with obstacles, a :class:`torchcont.Solution` to pass as ``init=``: the
    predicted shape and tip force of the checkpoint with obstacle slots for this robot and n
    (:func:`find_checkpoint`; a scene-specific one when the cylinders are its scene).

    In a scene whose checkpoint has a bank of stored solutions beside it (``<checkpoint>.bank``,
    :mod:`.bank`), a target with a stored neighbour within ``BANK_RADIUS_MM`` starts from the stored contact
    solutions round it (shape, tip force, multipliers; a first-order fit through the neighbours of the nearest's
    branch and contact set, :meth:`~.bank.SceneBank.start`) instead of the network's: the nearest's exact
    equilibrium 20 mm away (median) measured half the network's LM iterations, the fit about a fifth fewer
    again (docs/data.md).

    From a scene-specific network it also carries the predicted contact set and forces, so that
    ``tc.solve(..., init=learned_contact_start(...))`` starts its contact method in contact (a
    failure is re-solved from the default start): its shapes are near the scene's contact equilibria
    (0.8 mm median tip error held out) and that start measured faster. A general network's contact set
    measured slower than its shape alone (its shapes are not near equilibria), so it carries none;
    ``tc.solve`` then solves the free problem first and runs its contact method as from any free
    solution (docs/data.md). ``tc.solve(..., init="learned")`` is this start in a scene with its own
    checkpoint, the default start elsewhere (:func:`learned_solve_start`); from a contact set it runs
    the active-set finish whatever ``config.contact.method`` (measured faster than Table 2's warm
    loop from it), while ``init=`` this Solution follows the config's method.

    Args:
        robot: the robot.
        targets: (B, 3) targets, mm.
        n_elements: n.
        obstacles: the cylinders as given to ``tc.solve`` (a :class:`~torchcont.Cylinders` of B or 1
            samples, or Cylinder objects), C of them.

    Raises:
        ValueError: no checkpoint with ≥ C obstacle slots for this robot and n (the message says
            how to train one). C counts the slots that hold a cylinder where the samples share a scene
            (a padding slot, empty in every sample, does not count). Targets not (B, 3) with B ≥ 1, or not finite.

    Example:
        >>> import torchcont as tc
        >>> cyl = tc.Cylinder((150.0, 0.0, -400.0), (0.0, 1.0, 0.0), 50.0, 300.0)
        >>> P = torch.tensor([[300.0, 0.0, -800.0]])
        >>> start = learned_contact_start(tc.Robot.paper(), P, 20, [cyl])
        >>> tuple(start.quaternions.shape), tuple(start.contact_multipliers.shape)
        ((1, 21, 4), (1, 0, 40))
    """
    cyl, count, scene, slots = _obstacles_of(targets, obstacles)
    net = load_cached(robot, n_elements, targets.device, obstacles=len(slots), scene=scene)
    # the network sees the scene's cylinders, not its empty slots
    seen = cyl if cyl is None or len(slots) == count else cyl.index((slice(None), slots))

    def widen(lam: Tensor) -> Tensor:  # (B', K', 2n) multipliers of the cylinders seen → (B', K, 2n), the slots given
        out = lam.new_zeros(lam.shape[0], count, lam.shape[2])
        out[:, slots.to(lam.device)] = lam
        return out

    if scene_of(getattr(net, "metadata", {})) is None:
        q, f, _ = net.predict(targets, seen)
        return solution_start(robot, q, f, None)
    path = getattr(net, "path", None)
    bank = _bank_of(path, robot, scene, n_elements)
    if bank is None:
        q, f, lam = net.predict(targets, seen)
        return solution_start(robot, q, f, widen(lam))
    # the stored neighbours' contact solution where one is near; the network's start (only) elsewhere
    _, dist, q, f, lam = bank.start(targets, robot.length / n_elements, torch.tensor(robot.base_position))
    q, f, lam = _in_order(bank, q, f, lam, cyl, n_elements, targets, path)
    far = torch.isinf(dist).nonzero()[:, 0].to(targets.device)
    if far.numel():
        q[far], f[far], lam_far = net.predict(targets[far], seen.index(far))
        lam[far] = widen(lam_far)
    return solution_start(robot, q, f, lam)


def _stored(bank, idx: Tensor, cyl: Cylinders, n_elements: int, targets: Tensor, path) -> tuple[Tensor, Tensor, Tensor]:
    """Stored samples ``idx`` (B,) of ``bank``, as :func:`_in_order` gives them."""
    return _in_order(bank, bank.quaternions[idx], bank.tip_force[idx], bank.multipliers[idx], cyl, n_elements,
                     targets, path)  # fmt: skip


def _in_order(bank, q: Tensor, f: Tensor, lam_bank: Tensor, cyl: Cylinders, n_elements: int, targets: Tensor,
              path) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """A start from ``bank`` (shapes (B, n+1, 4), tip forces (B, 3), multipliers (B, K', 2n) in the bank's cylinder
    order) with the multipliers in the order of ``cyl`` (B, K, 2n) (zero in empty slots), in the dtype and on the
    device of targets."""
    dev, dt = targets.device, targets.dtype
    q, f = q.to(dev, dt), f.to(dev, dt)
    lam = torch.zeros(len(q), cyl.count, 2 * n_elements, dtype=dt, device=dev)
    rows, mask = canonical_rows(cyl)
    for j in range(cyl.count):  # the bank's cylinders in the order given
        if bool(mask[0, j]):
            match = (bank.rows == rows[0, j]).all(-1).nonzero()
            if not match.numel():
                raise ValueError(f"{path}.bank is not a readable scene bank for this scene: cylinder {j} is not in it")
            lam[:, j] = lam_bank[:, int(match[0, 0])].to(dev, dt)
    return q, f, lam


def learned_retry_start(robot: Robot, targets: Tensor, n_elements: int, obstacles) -> tuple[object, Tensor]:
    """A second start for targets whose ``init="learned"`` start from the scene's bank failed: the nearest stored
    solution on another branch of equilibria (:meth:`~torchcont.warmstart.bank.SceneBank.other_branch`), tried
    by ``tc.solve`` before its re-solve from the default start.

    Args:
        robot, targets (B, 3) mm, n_elements, obstacles: as :func:`learned_contact_start`.

    Returns:
        (a :class:`torchcont.Solution` start of the rows that have one, or None; which rows (B,) bool). None and
        no rows where the cylinders are no scene with a bank.
    """
    cyl, count, scene, slots = _obstacles_of(targets, obstacles)
    none = None, torch.zeros(len(targets), dtype=torch.bool, device=targets.device)
    if scene is None:
        return none
    net = load_cached(robot, n_elements, targets.device, obstacles=len(slots), scene=scene)
    path = getattr(net, "path", None)
    bank = _bank_of(path, robot, scene, n_elements) if scene_of(getattr(net, "metadata", {})) is not None else None
    if bank is None:
        return none
    idx, dist = bank.other_branch(targets, robot.length / n_elements, torch.tensor(robot.base_position))
    has = torch.isfinite(dist)
    if not bool(has.any()):
        return none
    rows = has.nonzero()[:, 0]
    q, f, lam = _stored(bank, idx[rows], cyl.index(rows.to(targets.device)), n_elements, targets, path)
    return solution_start(robot, q, f, lam), has.to(targets.device)


def _bank_of(path, robot: Robot, scene, n_elements: int):
    """The :class:`~.bank.SceneBank` beside scene checkpoint ``path`` (loaded once; None: it has none)."""
    if path is not None and path not in _BANKS:
        _BANKS[path] = load_bank(path, robot, str(scene), n_elements)
    return _BANKS.get(path)


def _obstacles_of(targets: Tensor, obstacles):
    """The cylinders of a learned start: (Cylinders or None, their slot count K, :func:`scene_key`, the slots the
    network sees (K',) int64). In a scene those are the slots that hold a cylinder (a padding slot, empty in every
    sample, would otherwise ask for a checkpoint with more slots than the scene's); elsewhere all K.

    Raises:
        ValueError: targets not (B, 3) with B ≥ 1, or not finite (as :func:`torchcont.solve`).
    """
    if not isinstance(targets, Tensor) or targets.dim() != 2 or targets.shape[1] != 3 or not len(targets):
        shape = tuple(targets.shape) if isinstance(targets, Tensor) else type(targets).__name__
        raise ValueError(f"targets must be a tensor of shape (B, 3) with B ≥ 1, got {shape}")
    if not bool(torch.isfinite(targets).all()):
        raise ValueError("targets must be finite, got NaN or inf")  # as torchcont.solve
    cyl = as_cylinders(obstacles, targets.shape[0], targets.dtype, targets.device)
    if cyl is None:
        return None, 0, None, torch.zeros(0, dtype=torch.long)
    scene = scene_key(cyl)
    slots = torch.arange(cyl.count)
    if scene is not None:  # every sample has the same slots filled
        slots = cyl.mask[0].cpu().nonzero()[:, 0]
    return cyl, cyl.count, scene, slots


def learned_solve_start(robot: Robot, targets: Tensor, n_elements: int, obstacles):
    """What ``tc.solve(..., obstacles=..., init="learned")`` starts from: :func:`learned_contact_start`
    where the cylinders are the scene of a scene-specific checkpoint, None (the default start) where the
    checkpoint found is a general one (per-sample cylinders).

    The general network's start, in every form measured (its shape and tip force; its contact set with
    the active-set finish; per-target routes between it and the default start), cost more than the default
    start on held-out targets with their own cylinders (docs/data.md, "Routing the general network"), so a
    user who asks for ``init="learned"`` does not pay for it. ``init=learned_contact_start(...)`` still
    solves from the network's start.

    Args, Raises: as :func:`learned_contact_start` (a ValueError where no checkpoint with ≥ C obstacle
    slots exists for this robot and n).

    Example:
        >>> import torchcont as tc
        >>> cyl = tc.Cylinder((150.0, 0.0, -400.0), (0.0, 1.0, 0.0), 50.0, 300.0)
        >>> learned_solve_start(tc.Robot.paper(), torch.tensor([[300.0, 0.0, -800.0]]), 20, [cyl]) is None
        True
    """
    cyl, _, scene, slots = _obstacles_of(targets, obstacles)
    net = load_cached(robot, n_elements, targets.device, obstacles=len(slots), scene=scene)
    if scene_of(getattr(net, "metadata", {})) is None:
        return None
    return learned_contact_start(robot, targets, n_elements, cyl)


def learned_forward_start(robot: Robot, rest_curvature: Tensor, n_elements: int) -> Tensor:
    """Starting quaternions (B, n+1, 4) of ``tc.equilibrium(robot, rest_curvature=..., init=q)``
    (free space, gravity, no tip load) from the forward network for this robot and n.

    The network (``WarmStartConfig(mode="forward")``) maps the rest curvature to the equilibrium
    shape; the solve then only refines it. For the stiff robot of ``TorchCont/AirbagReach-v0``
    (``checkpoints/warmstart_airbag_n20.pt``) the measured gain over the straight start is in
    benchmarks/RESULTS.md (section "warmstart_airbag").

    Args:
        robot: the robot (a forward checkpoint for exactly this robot and n must exist).
        rest_curvature: (B, n, 3) rest curvature ω0, 1/mm; the result has its dtype and device.
        n_elements: n.

    Raises:
        ValueError: no forward checkpoint for this robot and n, or rest_curvature not (B, n, 3).

    Example:
        >>> import dataclasses, torchcont as tc
        >>> robot = dataclasses.replace(tc.Robot.paper(), bending_stiffness=1e6, torsional_stiffness=8e5)
        >>> w0 = torch.zeros(1, 20, 3, dtype=torch.float64)
        >>> w0[:, :, 0] = 0.004
        >>> q = learned_forward_start(robot, w0, 20)
        >>> sol = tc.equilibrium(robot, rest_curvature=w0, n_elements=20, init=q)
        >>> bool(sol.converged.all()), int(sol.iterations[0]) <= 3
        (True, True)
    """
    net = load_cached(robot, n_elements, rest_curvature.device, mode="forward")
    return net.predict(rest_curvature)[0]
