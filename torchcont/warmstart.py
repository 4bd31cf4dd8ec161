"""The learned inverse model that warm-starts the solver (inference, then LM refinement).

An MLP maps the target, normalised by L (later: followed by obstacle parameters), to a
configuration: per-element rotation increments δ_i in the body frame, composed from the clamped
base as

    q_0 = q_base,   q_i = q_{i−1} ⊗ Exp(δ_i),  i = 1..n,

and a guess of the tip force (the kkt multiplier, seed note 3). Why this representation:

* Exp maps every δ ∈ ℝ³ to a unit quaternion, so every output is a valid configuration, with the
  base fixed by construction.
* It is continuous both ways on the data: the increments are small (|δ_i| = |ω|·L/n, well below π),
  so the map shape → increments has no wrap-around, unlike absolute per-node axis-angle or Euler
  angles, which jump where a node turns through π (targets above a hanging robot's base turn the
  tip by up to π). Neighbouring quaternions keep the same sign, as the rod's interpolation needs.
* It is the solver's own retraction (q ⊗ Exp(δ)), and the increments are curvature × l.

Training (``train/train_warmstart.py``) fits the increments, the node positions and the tip
position through :func:`torchcont.rod.positions` (differentiable), so that the network's own tip
error is what is minimised, not just a proxy.

:func:`learned_init` is what ``tc.solve(..., init="learned")`` calls: it finds a checkpoint made for
that robot and n in ``checkpoints/`` (or the files given), caches the network, and returns the
quaternions. The solver result never depends on the network being good: the prediction is only LM's
starting point; a bad guess costs iterations, not correctness.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor, nn

from . import quaternion as quat
from . import rod
from .robot import Robot

CHECKPOINT_FORMAT = "torchcont-warmstart"
CHECKPOINT_VERSION = 1
INPUT_FEATURES = ("target_x/L", "target_y/L", "target_z/L")


def default_checkpoint() -> Path:
    """Path of the shipped checkpoint for the paper robot at n = 20."""
    return checkpoint_dir() / "warmstart_paper_n20.pt"


def checkpoint_dir() -> Path:
    """Where the learned warm starts are looked for: ``$TORCHCONT_CHECKPOINTS`` if set, else the
    repository's ``checkpoints/`` folder (an editable install; a wheel does not carry it)."""
    env = os.environ.get("TORCHCONT_CHECKPOINTS")
    return Path(env) if env else Path(__file__).resolve().parents[1] / "checkpoints"


def log_map(q: Tensor) -> Tensor:
    """Rotation vector v (..., 3), rad, with Exp(v) = q exactly (sign included) for unit q (..., 4).

    The angle |v| = 2·atan2(|q_vec|, q_scalar) lies in [0, 2π): q and −q give different vectors.
    The sign matters here: the rod interpolates neighbouring quaternions linearly (Eq. 26), so
    q_i and −q_i are different shapes of element i.
    """
    w, v = q[..., 0], q[..., 1:]
    s = v.norm(dim=-1)
    angle = 2.0 * torch.atan2(s, w)
    scale = torch.where(s > 1e-12, angle / s.clamp_min(1e-300), 2.0 / w.clamp_min(1e-300))
    return v * scale[..., None]


def increments(q: Tensor) -> Tensor:
    """Body-frame increments δ_i = Log(q̄_{i−1} ⊗ q_i) (B, n, 3), rad, of quaternions (B, n+1, 4);
    :func:`compose` inverts it."""
    return log_map(quat.multiply(quat.conjugate(q[:, :-1]), q[:, 1:]))


def compose(base_quaternion: Tensor, delta: Tensor) -> Tensor:
    """Quaternions (B, n+1, 4) from the base (4,) and increments δ (B, n, 3): q_i = q_{i−1} ⊗ Exp(δ_i)."""
    B, n, _ = delta.shape
    e = quat.exp_map(delta)
    out = [base_quaternion.to(delta).expand(B, 4)]
    for i in range(n):
        out.append(quat.multiply(out[-1], e[:, i]))
    return torch.stack(out, dim=1)


@dataclasses.dataclass(frozen=True)
class WarmStartConfig:
    """Architecture of the network.

    Attributes:
        hidden: widths of the hidden layers.
        activation: "silu" or "tanh" (smooth: the map target → shape is smooth).
        input_features: names of the input features, in order. Free space: the target over L;
            obstacle parameters will be appended (the first layer grows, the rest stays).
        prior: "none" (the network gives the increments and tip force itself) or "catenary" (it
            gives corrections to the closed-form hanging-chain start of :func:`torchcont.initial.catenary`:
            δ = δ_chain + Δδ, f = f_chain + Δf; heavy robots with weight only).
    """

    hidden: tuple[int, ...] = (256, 256, 256)
    activation: str = "silu"
    input_features: tuple[str, ...] = INPUT_FEATURES
    prior: str = "none"

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        object.__setattr__(self, "input_features", tuple(self.input_features))
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden must be a non-empty sequence of positive widths, got {self.hidden!r}")
        if self.activation not in ("silu", "tanh"):
            raise ValueError(f"activation must be 'silu' or 'tanh', got {self.activation!r}")
        if self.prior not in ("none", "catenary"):
            raise ValueError(f"prior must be 'none' or 'catenary', got {self.prior!r}")
        if tuple(self.input_features[:3]) != INPUT_FEATURES:
            raise ValueError(f"input_features must start with {INPUT_FEATURES}, got {self.input_features!r}")


class WarmStart(nn.Module):
    """MLP from targets to a starting configuration of the solver, for one robot and n.

    Args:
        robot: the robot the network is for (its length, base, weight fix the scaling).
        n_elements: n.
        config: :class:`WarmStartConfig`.

    Example:
        >>> import torchcont as tc
        >>> net = WarmStart(tc.Robot.paper(), 4, WarmStartConfig(hidden=(8,)))
        >>> q = net.predict(torch.tensor([[300.0, 0.0, -800.0]]))
        >>> tuple(q.shape), bool(torch.allclose(q.norm(dim=-1), torch.ones(1, 5)))
        ((1, 5, 4), True)
    """

    def __init__(self, robot: Robot, n_elements: int, config: WarmStartConfig | None = None) -> None:
        super().__init__()
        if not isinstance(robot, Robot):
            raise TypeError(f"robot must be a torchcont.Robot, got {type(robot).__name__}")
        if isinstance(n_elements, bool) or not isinstance(n_elements, int) or n_elements < 1:
            raise ValueError(f"n_elements must be an integer ≥ 1, got {n_elements!r}")
        self.robot = robot
        self.n_elements = n_elements
        self.config = config or WarmStartConfig()
        if self.config.prior == "catenary" and robot.weight_per_length <= 0:
            raise ValueError("prior='catenary' needs a robot with weight_per_length > 0")
        act = {"silu": nn.SiLU, "tanh": nn.Tanh}[self.config.activation]
        layers: list[nn.Module] = []
        width = len(self.config.input_features)
        for h in self.config.hidden:
            layers += [nn.Linear(width, h), act()]
            width = h
        layers.append(nn.Linear(width, 3 * n_elements + 3))
        self.net = nn.Sequential(*layers)
        if self.config.prior != "none":  # start as the prior itself: the network learns a correction
            nn.init.zeros_(layers[-1].weight)
            nn.init.zeros_(layers[-1].bias)
        L = robot.length
        self.register_buffer("base", torch.tensor(robot.base_position, dtype=torch.float32))
        self.register_buffer("base_quaternion", torch.tensor(robot.base_quaternion, dtype=torch.float32))
        self.f_ref = robot.EI / L**2 + robot.weight_per_length * L  # N, as in the solver's scaling

    @property
    def input_dim(self) -> int:
        return len(self.config.input_features)

    def features(self, targets: Tensor, obstacles: Tensor | None = None) -> Tensor:
        """Network input (B, input_dim): (P − base)/L, then the obstacle features (reserved)."""
        if targets.dim() != 2 or targets.shape[1] != 3:
            raise ValueError(f"targets must have shape (B, 3), got {tuple(targets.shape)}")
        x = (targets - self.base.to(targets)) / self.robot.length
        if obstacles is not None:
            raise NotImplementedError("obstacle features are not implemented yet (free-space network)")
        if x.shape[1] != self.input_dim:
            raise ValueError(f"this network expects {self.input_dim} input features, got {x.shape[1]}")
        return x

    def prior(self, targets: Tensor) -> tuple[Tensor, Tensor] | None:
        """The closed-form start the network corrects: (increments (B, n, 3), tip force (B, 3) N) of
        the hanging chain, computed in float64; None without a prior."""
        if self.config.prior == "none":
            return None
        from .initial import catenary

        P = targets.detach().to(torch.float64)
        L = self.robot.length
        base = P.new_tensor(self.robot.base_position)
        reach = (P - base).norm(dim=-1, keepdim=True)
        P = torch.where(reach < 0.999 * L, P, base + (P - base) * (0.999 * L / reach.clamp_min(1e-300)))
        q, f = catenary(self.robot, P, self.n_elements)
        return increments(q), f

    def forward(self, x: Tensor, prior: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor]:
        """Increments δ (B, n, 3), rad, and tip force (B, 3), N, from features x (B, input_dim) and
        the prior (required when the config has one)."""
        out = self.net(x)
        n = self.n_elements
        delta = out[:, : 3 * n].reshape(-1, n, 3) / n  # the network outputs δ·n (≈ curvature × L), O(1)
        force = out[:, 3 * n :] * self.f_ref
        if self.config.prior != "none":
            if prior is None:
                raise ValueError(
                    f"this network corrects the {self.config.prior!r} start: pass prior=net.prior(targets)"
                )
            delta = delta + prior[0].to(delta)
            force = force + prior[1].to(force)
        return delta, force

    def predict_all(self, targets: Tensor) -> tuple[Tensor, Tensor]:
        """(quaternions (B, n+1, 4), tip force (B, 3) N) in the dtype and on the device of ``targets``."""
        p = next(self.parameters())
        delta, force = self(self.features(targets.to(p.dtype)), self.prior(targets))
        q = compose(self.base_quaternion.to(delta), delta)
        return q.to(targets.dtype), force.to(targets.dtype)

    @torch.no_grad()
    def predict(self, targets: Tensor) -> Tensor:
        """Starting quaternions (B, n+1, 4), unit, q_0 = the base, for targets (B, 3) mm."""
        return self.predict_all(targets)[0]

    @torch.no_grad()
    def predict_tip_force(self, targets: Tensor) -> Tensor:
        """Tip force guess (B, 3), N, for targets (B, 3) mm."""
        return self.predict_all(targets)[1]

    def tip(self, targets: Tensor) -> Tensor:
        """The network's own tip position (B, 3), mm (forward kinematics of its prediction, Eq. 27)."""
        q, _ = self.predict_all(targets)
        return rod.positions(q, self.robot.length / self.n_elements, self.base.to(q))[:, -1]

    # ------------------------------------------------------------------------------------------
    # Checkpoints
    # ------------------------------------------------------------------------------------------

    def save(self, path: str | Path, metadata: dict | None = None) -> None:
        """Write the weights (float32) and metadata to ``path`` and the metadata to ``path`` + ``.json``."""
        path = Path(path)
        meta = dict(metadata or {})
        meta.update(
            format=CHECKPOINT_FORMAT,
            format_version=CHECKPOINT_VERSION,
            robot=json.loads(json.dumps(dataclasses.asdict(self.robot))),
            n_elements=self.n_elements,
            architecture=json.loads(json.dumps(dataclasses.asdict(self.config))),
        )
        state = {k: v.detach().to("cpu", torch.float32).clone() for k, v in self.state_dict().items()}
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"state_dict": state, "metadata": json.dumps(meta)}, path)
        path.with_name(path.name + ".json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")

    @classmethod
    def load(cls, path: str | Path, robot: Robot, n_elements: int) -> WarmStart:
        """Load a checkpoint made for ``robot`` and ``n_elements``.

        Raises:
            FileNotFoundError: no file at ``path``.
            ValueError: not a warm-start checkpoint, or made for another robot or n (the differing
                robot fields are named).
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no warm-start checkpoint at {path}")
        blob = torch.load(path, map_location="cpu", weights_only=True)
        meta = json.loads(blob["metadata"])
        check_metadata(meta, robot, n_elements, str(path))
        net = cls(robot, n_elements, WarmStartConfig(**meta["architecture"]))
        net.load_state_dict(blob["state_dict"])
        net.metadata = meta
        return net.eval()


def check_metadata(meta: dict, robot: Robot, n_elements: int, where: str = "checkpoint") -> None:
    """Raise ValueError unless ``meta`` describes a warm-start checkpoint for ``robot`` and ``n_elements``."""
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{where} is not a torchcont warm-start checkpoint (format {meta.get('format')!r})")
    if meta.get("format_version") != CHECKPOINT_VERSION:
        raise ValueError(
            f"{where}: checkpoint format_version {meta.get('format_version')!r} is not {CHECKPOINT_VERSION}"
        )
    if int(meta["n_elements"]) != int(n_elements):
        raise ValueError(
            f"{where} was trained for n_elements={meta['n_elements']}, but n_elements={n_elements} was asked"
        )
    mine = json.loads(json.dumps(dataclasses.asdict(robot)))
    if meta["robot"] != mine:
        diff = sorted(k for k in set(mine) | set(meta["robot"]) if mine.get(k) != meta["robot"].get(k))
        detail = ", ".join(f"{k}: checkpoint {meta['robot'].get(k)!r} vs {mine.get(k)!r}" for k in diff)
        raise ValueError(f"{where} was trained for another robot ({detail})")


_CACHE: dict = {}


def find_checkpoint(robot: Robot, n_elements: int, search: Sequence[str | Path] | None = None) -> Path:
    """The first ``warmstart_*.pt`` in ``search`` (default: ``checkpoints/``) whose sidecar JSON matches.

    Raises:
        ValueError: none matches (the error lists what exists).
    """
    files: list[Path] = []
    for s in search if search is not None else [checkpoint_dir()]:
        s = Path(s)
        files += sorted(s.glob("warmstart_*.pt")) if s.is_dir() else [s]
    tried = []
    for f in files:
        side = f.with_name(f.name + ".json")
        try:
            meta = json.loads(side.read_text())
            check_metadata(meta, robot, n_elements, str(f))
            return f
        except (OSError, ValueError, KeyError) as exc:
            tried.append(str(exc))
    raise ValueError(
        f"no learned warm start for this robot at n_elements={n_elements}: "
        + ("; ".join(tried) if tried else "no checkpoints found")
        + f" (searched {checkpoint_dir()}; set TORCHCONT_CHECKPOINTS to another folder). Train one with"
        " train/train_warmstart.py, or use init='auto'"
    )


def load_cached(robot: Robot, n_elements: int, device=None, search=None) -> WarmStart:
    """The warm-start network for ``robot`` and ``n_elements``, loaded once and cached (per device)."""
    key = (robot, int(n_elements), str(device or "cpu"), None if search is None else tuple(map(str, search)))
    if key not in _CACHE:
        net = WarmStart.load(find_checkpoint(robot, n_elements, search), robot, n_elements)
        _CACHE[key] = net.to(device or "cpu")
    return _CACHE[key]


def learned_init(robot: Robot, targets: Tensor, n_elements: int) -> Tensor:
    """Starting quaternions (B, n+1, 4) for ``tc.solve(..., init="learned")``.

    Args:
        robot: the robot (a checkpoint for exactly this robot and n must exist in ``checkpoints/``).
        targets: (B, 3) targets, mm; the result has their dtype and device.
        n_elements: n.

    Raises:
        ValueError: no checkpoint for this robot and n.

    Example:
        >>> import torchcont as tc
        >>> P = torch.tensor([[300.0, 0.0, -800.0]], dtype=torch.float64)
        >>> q = learned_init(tc.Robot.paper(), P, 20)
        >>> sol = tc.solve(tc.Robot.paper(), P, 20, init=q)
        >>> bool(sol.converged.all())
        True
    """
    net = load_cached(robot, n_elements, targets.device)
    return net.predict(targets)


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
    net = load_cached(robot, n_elements, targets.device)
    with torch.no_grad():
        return net.predict_all(targets)


# ------------------------------------------------------------------------------------------------
# Starts from stored solutions: nearest neighbour in a dataset, previous solution along a path
# ------------------------------------------------------------------------------------------------


def solution_start(robot: Robot, quaternions: Tensor, tip_force: Tensor, contact_multipliers: Tensor | None = None):
    """A :class:`torchcont.Solution` that carries only a start, to pass as ``tc.solve(init=...)``.

    ``tc.solve`` reads the shape, the tip force (kkt) and, with obstacles of the same count K, the
    contact multipliers (the contact loop then starts in contact, see :func:`torchcont.solve`);
    the other fields are placeholders (status NOT_RUN).

    Args:
        robot: robot (for the positions of the shape).
        quaternions: (B, n+1, 4) unit, scalar first.
        tip_force: (B, 3) N.
        contact_multipliers: (B, K, 2n) N, or None (no contact start: a (B, 0, 2n) empty tensor).

    Example:
        >>> import torchcont as tc
        >>> s = tc.solve(tc.Robot.paper(), torch.tensor([[300.0, 0.0, -800.0]]), 8)
        >>> st = solution_start(tc.Robot.paper(), s.quaternions, s.tip_force)
        >>> int(tc.solve(tc.Robot.paper(), torch.tensor([[305.0, 0.0, -800.0]]), 8, init=st).iterations[0]) <= 3
        True
    """
    from .lm import Status
    from .solve import Solution

    B, n1, _ = quaternions.shape
    n = n1 - 1
    if tip_force.shape != (B, 3):
        raise ValueError(f"tip_force must have shape ({B}, 3), got {tuple(tip_force.shape)}")
    dt, dev = quaternions.dtype, quaternions.device
    if contact_multipliers is None:
        contact_multipliers = torch.zeros(B, 0, 2 * n, dtype=dt, device=dev)
    if contact_multipliers.dim() != 3 or contact_multipliers.shape[0] != B or contact_multipliers.shape[2] != 2 * n:
        raise ValueError(
            f"contact_multipliers must have shape ({B}, K, {2 * n}), got {tuple(contact_multipliers.shape)}"
        )
    K = contact_multipliers.shape[1]
    base = torch.tensor(robot.base_position, dtype=dt, device=dev)
    zeros = torch.zeros(B, dtype=dt, device=dev)
    return Solution(
        positions=rod.positions(quaternions, robot.length / n, base),
        quaternions=quaternions,
        tip_force=tip_force,
        contact_forces=torch.zeros(B, n1, 3, dtype=dt, device=dev),
        status=torch.full((B,), int(Status.NOT_RUN), dtype=torch.long, device=dev),
        iterations=torch.zeros(B, dtype=torch.long, device=dev),
        residual=zeros,
        tip_error=zeros,
        curvature=torch.zeros(B, n, 3, dtype=dt, device=dev),
        formulation="kkt",
        seconds=0.0,
        contacts=torch.zeros(B, n1, K, dtype=torch.bool, device=dev),
        penetration=zeros,
        outer_iterations=torch.zeros(B, dtype=torch.long, device=dev),
        contact_multipliers=contact_multipliers.to(dt),
    )


def nearest_samples(
    stored_targets: Tensor,
    targets: Tensor,
    stored_scene: Tensor | None = None,
    scene: Tensor | None = None,
) -> Tensor:
    """Index (B,) of the stored sample whose target is nearest to each target, among the samples
    of the same obstacle scene when scenes are given.

    Args:
        stored_targets: (N, 3) targets of the stored samples, mm.
        targets: (B, 3) new targets, mm.
        stored_scene: (N,) int64 scene of each stored sample, or None.
        scene: (B,) int64 scene of each new target (with ``stored_scene``).

    Raises:
        ValueError: shapes, or a scene with no stored sample.

    Example:
        >>> T = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [0.0, 0, 0]])
        >>> nearest_samples(T, torch.tensor([[0.9, 0, 0], [0.9, 0, 0]]), torch.tensor([0, 0, 1]), torch.tensor([0, 1]))
        tensor([1, 2])
    """
    if targets.dim() != 2 or targets.shape[1] != 3 or stored_targets.dim() != 2 or stored_targets.shape[1] != 3:
        raise ValueError(
            f"targets must be (B, 3) and stored_targets (N, 3), "
            f"got {tuple(targets.shape)}, {tuple(stored_targets.shape)}"
        )
    if (stored_scene is None) != (scene is None):
        raise ValueError("give both stored_scene and scene, or neither")
    targets = targets.to(stored_targets.dtype)
    if scene is None:
        return torch.cdist(targets, stored_targets).argmin(dim=1)
    out = torch.empty(targets.shape[0], dtype=torch.long, device=targets.device)
    for s in torch.unique(scene).tolist():
        rows = (scene == s).nonzero().squeeze(1)
        pool = (stored_scene == s).nonzero().squeeze(1)
        if pool.numel() == 0:
            raise ValueError(f"no stored sample has scene {s}")
        out[rows] = pool[torch.cdist(targets[rows], stored_targets[pool]).argmin(dim=1)]
    return out


def dataset_start(dataset, targets: Tensor, scene: Tensor | None = None, multipliers: bool = True):
    """The nearest stored solution of ``dataset`` (a :class:`torchcont.data.TorchcontDataset`) as a
    start: a Solution with its shape, tip force and (obstacle datasets, ``multipliers``) contact
    multipliers. With scenes, ``scene`` (B,) picks the pool of samples with the same obstacles
    (the multipliers only carry over to a solve with the same cylinders in the same slots).

    Example:
        >>> import tempfile, torchcont as tc
        >>> from torchcont.data import TorchcontDataset, generate
        >>> d = tempfile.mkdtemp()
        >>> _ = generate(d, tc.Robot.paper(), samples=8, n_elements=4, chunk=8, progress=False)
        >>> s = dataset_start(TorchcontDataset(d), torch.tensor([[300.0, 0.0, -800.0]]))
        >>> tuple(s.quaternions.shape)
        (1, 5, 4)
    """
    T = dataset.tensors
    if scene is not None and "scene" not in T:
        raise ValueError("scene given but the dataset has no scenes")
    idx = nearest_samples(T["targets"], targets, T.get("scene") if scene is not None else None, scene)
    lam = T["contact_multipliers"][idx] if multipliers and "contact_multipliers" in T else None
    return solution_start(dataset.robot, T["quaternions"][idx], T["tip_force"][idx], lam)
