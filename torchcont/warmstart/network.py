"""The warm-start network: an MLP from targets (and cylinders) to a start of the solver, and its file.

The network outputs n·δ (the increments of :mod:`.features`, ≈ curvature × L), the tip force over
F_ref = EI/L² + wL and, with K obstacle slots, the logits of the contact multipliers (B, K, 2n)
of Table 2's loop. With ``prior="catenary"`` the shape and tip force are corrections to the
closed-form hanging chain (:func:`torchcont.model.initial.catenary`). A ``mode="forward"`` network starts
the forward model ``tc.equilibrium(robot, rest_curvature=ω0)`` instead: from the rest curvature it
gives the shape (no tip force), with ``prior="rest_shape"`` as a correction to the unloaded shape. Training
(``train/train_warmstart.py``) fits the increments, the node positions and the tip position
through :func:`torchcont.model.rod.positions` (differentiable), so that the network's own tip error is
what is minimised, not just a proxy.

A checkpoint is a ``torch.save`` file of ``{"state_dict", "metadata"}`` (the metadata as JSON,
also written beside it as ``<file>.json``): format, robot, n, K, architecture and what the
training script adds (versions, date, dataset hash, metrics).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch
from torch import Tensor, nn

from ..model import rod
from ..model.initial import catenary
from ..model.robot import Robot
from .features import INPUT_FEATURES, compose, forward_input_features, increments, input_features, obstacle_features

CHECKPOINT_FORMAT = "torchcont-warmstart"
CHECKPOINT_VERSION = 1
ROW_BLOCK = 16  # rows per matrix product in WarmStart.rows (a fixed shape: the same kernel for any batch)


@dataclasses.dataclass(frozen=True)
class WarmStartConfig:
    """Architecture of the network.

    Attributes:
        hidden: widths of the hidden layers.
        activation: "silu" or "tanh" (smooth: the map target → shape is smooth).
        input_features: names of the input features, in order: the target over L, then
            ``len(SLOT_FEATURES)`` features per obstacle slot (:func:`input_features`; filled in
            from ``obstacle_slots`` when left at the free-space default).
        prior: "none" (the network gives the increments and tip force itself) or "catenary" (it
            gives corrections to the closed-form hanging-chain start of :func:`torchcont.model.initial.catenary`:
            δ = δ_chain + Δδ, f = f_chain + Δf; heavy robots with weight only). The prior is the
            free hanging chain, with obstacles too (the network learns the detour). A forward
            network: "none" or "rest_shape" (δ = δ_rest + Δδ with δ_rest,i = ω0_i·L/n, the shape
            without gravity; the network learns the sag).
        mode: "inverse" (input: the tip target; the start of ``tc.solve``) or "forward" (input:
            the rest curvature ω0 (B, n, 3), :func:`forward_input_features`; the start of
            ``tc.equilibrium(robot, rest_curvature=ω0)``, free space, no tip force).
        obstacle_slots: K, the number of cylinder slots (0: a free-space network). With K > 0 the
            network also outputs the contact multipliers (B, K, 2n), N.
        multiplier_floor: predicted multipliers below this share of F_ref = EI/L² + wL are set to
            exactly 0 by the predict methods (softplus never gives 0, and a multiplier > 0 gives its
            candidate a contact slot in the solve's first outer iteration).
        backbone_features: with obstacle slots, also give the network where the closed-form hanging
            chain (:func:`torchcont.model.initial.catenary`, the free shape's closed form) meets each
            cylinder: per slot and node j = 1..n, near_j = max(0, b − φ_j) and near_j·∇φ_j, with
            φ_j the signed distance (units of L) of node j to the inflated cylinder and b =
            ``BACKBONE_BAND`` (4n more inputs per slot; needs a robot with weight).
    """

    hidden: tuple[int, ...] = (256, 256, 256)
    activation: str = "silu"
    input_features: tuple[str, ...] = INPUT_FEATURES
    prior: str = "none"
    obstacle_slots: int = 0
    multiplier_floor: float = 0.005
    backbone_features: bool = False
    mode: str = "inverse"

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        object.__setattr__(self, "input_features", tuple(self.input_features))
        K = self.obstacle_slots
        if self.mode not in ("inverse", "forward"):
            raise ValueError(f"mode must be 'inverse' or 'forward', got {self.mode!r}")
        if isinstance(K, bool) or not isinstance(K, int) or K < 0:
            raise ValueError(f"obstacle_slots must be an integer ≥ 0, got {K!r}")
        if not (0.0 <= self.multiplier_floor < 1.0):
            raise ValueError(f"multiplier_floor must be in [0, 1), got {self.multiplier_floor!r}")
        if self.backbone_features and not K:
            raise ValueError("backbone_features needs obstacle_slots > 0")
        if self.mode == "forward":
            if K:
                raise ValueError(f"a forward network is for free space: obstacle_slots must be 0, got {K}")
            if self.prior not in ("none", "rest_shape"):
                raise ValueError(f"prior of a forward network must be 'none' or 'rest_shape', got {self.prior!r}")
            if not self.hidden or min(self.hidden) < 1:
                raise ValueError(f"hidden must be a non-empty sequence of positive widths, got {self.hidden!r}")
            if self.activation not in ("silu", "tanh"):
                raise ValueError(f"activation must be 'silu' or 'tanh', got {self.activation!r}")
            return  # its input names depend on n: WarmStart fills them in
        if K and self.input_features == INPUT_FEATURES and not self.backbone_features:
            object.__setattr__(self, "input_features", input_features(K))
        if self.input_features[3:] and not self.backbone_features and self.input_features != input_features(K):
            raise ValueError(
                f"input_features for obstacle_slots={K} must be torchcont.warmstart.input_features({K}), "
                f"got {len(self.input_features)} names"
            )
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden must be a non-empty sequence of positive widths, got {self.hidden!r}")
        if self.activation not in ("silu", "tanh"):
            raise ValueError(f"activation must be 'silu' or 'tanh', got {self.activation!r}")
        if self.prior not in ("none", "catenary"):
            raise ValueError(f"prior must be 'none' or 'catenary', got {self.prior!r}")
        if tuple(self.input_features[:3]) != INPUT_FEATURES:
            raise ValueError(f"input_features must start with {INPUT_FEATURES}, got {self.input_features!r}")


MULTIPLIER_BIAS = -6.0  # initial bias of the multiplier outputs: softplus(−6)·F_ref is below the floor


class WarmStart(nn.Module):
    """MLP from targets (and cylinder obstacles) to a starting configuration of the solver, for one
    robot and n.

    Args:
        robot: the robot the network is for (its length, base, weight fix the scaling).
        n_elements: n.
        config: :class:`WarmStartConfig` (``obstacle_slots`` K > 0: a network with obstacle inputs
            that also predicts the contact multipliers).

    Example:
        >>> import torchcont as tc
        >>> net = WarmStart(tc.Robot.paper(), 4, WarmStartConfig(hidden=(8,)))
        >>> q, f, lam = net.predict(torch.tensor([[300.0, 0.0, -800.0]]))
        >>> tuple(q.shape), tuple(f.shape), tuple(lam.shape), bool(torch.allclose(q.norm(dim=-1), torch.ones(1, 5)))
        ((1, 5, 4), (1, 3), (1, 0, 8), True)
        >>> net3 = WarmStart(tc.Robot.paper(), 4, WarmStartConfig(hidden=(8,), obstacle_slots=3))
        >>> cyl = tc.Cylinder((150.0, 0.0, -400.0), (0.0, 1.0, 0.0), 50.0, 300.0)
        >>> q, f, lam = net3.predict(torch.tensor([[300.0, 0.0, -800.0]]), [cyl])
        >>> tuple(lam.shape), bool((lam >= 0).all())
        ((1, 1, 8), True)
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
        if self.config.mode == "forward":
            names = forward_input_features(n_elements)
            if self.config.input_features == INPUT_FEATURES:
                self.config = dataclasses.replace(self.config, input_features=names)
            elif self.config.input_features != names:
                raise ValueError(
                    f"input_features of a forward network at n={n_elements} must be torchcont.warmstart."
                    f"forward_input_features({n_elements}), got {len(self.config.input_features)} names"
                )
        if self.config.backbone_features:
            if robot.weight_per_length <= 0:
                raise ValueError("backbone_features needs a robot with weight_per_length > 0 (the hanging chain)")
            names = input_features(self.config.obstacle_slots, n_elements)
            if self.config.input_features == INPUT_FEATURES:
                self.config = dataclasses.replace(self.config, input_features=names)
            elif self.config.input_features != names:
                raise ValueError(
                    f"input_features for obstacle_slots={self.config.obstacle_slots} with backbone features at "
                    f"n={n_elements} must be torchcont.warmstart.input_features(K, n), got "
                    f"{len(self.config.input_features)} names"
                )
        act = {"silu": nn.SiLU, "tanh": nn.Tanh}[self.config.activation]
        layers: list[nn.Module] = []
        width = len(self.config.input_features)
        for h in self.config.hidden:
            layers += [nn.Linear(width, h), act()]
            width = h
        K = self.config.obstacle_slots
        # outputs: n·δ (3n), tip force / F_ref (3; not for a forward network), then K·2n multiplier
        # logits (obstacle networks)
        self._force_outputs = 0 if self.config.mode == "forward" else 3
        layers.append(nn.Linear(width, 3 * n_elements + self._force_outputs + K * 2 * n_elements))
        self.net = nn.Sequential(*layers)
        if self.config.prior != "none":  # start as the prior itself: the network learns a correction
            nn.init.zeros_(layers[-1].weight)
            nn.init.zeros_(layers[-1].bias)
        if K:
            with torch.no_grad():  # start with (almost) no contact force
                layers[-1].bias[3 * n_elements + self._force_outputs :] = MULTIPLIER_BIAS
        L = robot.length
        self.register_buffer("base", torch.tensor(robot.base_position, dtype=torch.float32))
        self.register_buffer("base_quaternion", torch.tensor(robot.base_quaternion, dtype=torch.float32))
        self.f_ref = robot.EI / L**2 + robot.weight_per_length * L  # N, as in the solver's scaling

    @property
    def input_dim(self) -> int:
        return len(self.config.input_features)

    @property
    def obstacle_slots(self) -> int:
        """K, the number of cylinder slots (0: free space)."""
        return self.config.obstacle_slots

    def inputs(self, targets: Tensor, obstacles=None, prior=None) -> tuple[Tensor, Tensor, int]:
        """The network input for targets (B, 3) mm and cylinders (see :func:`obstacle_features`), or
        for a forward network for the rest curvature ω0 (B, n, 3), 1/mm, in place of the targets.

        ``prior``: ``self.prior(targets, force=True)`` if already computed (the backbone features use it).

        Returns:
            features (B, input_dim): (P − base)/L, then K slots of :func:`obstacle_features`
            (networks with obstacle slots; ``obstacles`` None: every slot empty); the slot order
            (B, K); the given cylinder count.

        Raises:
            ValueError: targets not (B, 3) (rest curvature not (B, n, 3)); obstacles for a free-space
                network; more cylinders than slots.
        """
        if self.config.mode == "forward":
            n = self.n_elements
            if targets.dim() != 3 or targets.shape[1:] != (n, 3):
                raise ValueError(f"rest_curvature must have shape (B, {n}, 3), got {tuple(targets.shape)}")
            if obstacles is not None:
                raise ValueError("a forward warm-start network is for free space: obstacles must be None")
            x = (targets * (self.robot.length / self.robot.n_sections)).flatten(1)  # rad per section length
            return x, torch.zeros(targets.shape[0], 0, dtype=torch.long, device=targets.device), 0
        if targets.dim() != 2 or targets.shape[1] != 3:
            raise ValueError(f"targets must have shape (B, 3), got {tuple(targets.shape)}")
        x = (targets - self.base.to(targets)) / self.robot.length
        K = self.obstacle_slots
        order = torch.zeros(targets.shape[0], 0, dtype=torch.long, device=targets.device)
        count = 0
        if K:
            backbone = None
            if self.config.backbone_features:
                d, _ = self.prior(targets, force=True) if prior is None else prior
                q = compose(torch.tensor(self.robot.base_quaternion, dtype=d.dtype, device=d.device), d)
                backbone = rod.positions(q, self.robot.length / self.n_elements, self.base.to(q))
            feats, order, count = obstacle_features(self.robot, targets, obstacles, K, backbone)
            x = torch.cat((x, feats.to(x)), dim=1)
        elif obstacles is not None:
            raise ValueError(
                "this warm-start network has no obstacle slots (a free-space checkpoint): "
                "use one trained with obstacles (obstacle_slots > 0)"
            )
        if x.shape[1] != self.input_dim:
            raise ValueError(f"this network expects {self.input_dim} input features, got {x.shape[1]}")
        return x, order, count

    def prior(self, targets: Tensor, force: bool = False) -> tuple[Tensor, Tensor] | None:
        """The closed-form start the network corrects: (increments (B, n, 3), tip force (B, 3) N) of
        the hanging chain, computed in float64; None without a prior (unless ``force``). A forward
        network: the rest shape δ_i = ω0_i·L/n of the rest curvature ``targets`` (B, n, 3), no force."""
        if self.config.prior == "none" and not force:
            return None
        if self.config.mode == "forward":
            w0 = targets.detach().to(torch.float64)
            return w0 * (self.robot.length / self.n_elements), w0.new_zeros(w0.shape[0], 3)
        P = targets.detach().to(torch.float64)
        L = self.robot.length
        base = P.new_tensor(self.robot.base_position)
        reach = (P - base).norm(dim=-1, keepdim=True)
        P = torch.where(reach < 0.999 * L, P, base + (P - base) * (0.999 * L / reach.clamp_min(1e-300)))
        q, f = catenary(self.robot, P, self.n_elements)
        return increments(q), f

    def forward(
        self, x: Tensor, prior: tuple[Tensor, Tensor] | None = None, rowwise: bool = False
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Increments δ (B, n, 3) rad, tip force (B, 3) N and contact multipliers (B, K, 2n) N
        (softplus × F_ref, ≥ 0, in the canonical slot order of the features; K = 0: empty) from
        features x (B, input_dim) and the prior (required when the config has one). ``rowwise``:
        each row's output does not depend on the batch (:meth:`rows`; what :meth:`predict` uses)."""
        out = self.rows(x) if rowwise else self.net(x)
        n = self.n_elements
        m = 3 * n + self._force_outputs
        delta = out[:, : 3 * n].reshape(-1, n, 3) / n  # the network outputs δ·n (≈ curvature × L), O(1)
        force = out[:, 3 * n : m] * self.f_ref if self._force_outputs else out.new_zeros(out.shape[0], 3)
        lam = nn.functional.softplus(out[:, m:]).reshape(out.shape[0], self.obstacle_slots, 2 * n)
        lam = lam * self.f_ref
        if self.config.prior != "none":
            if prior is None:
                raise ValueError(
                    f"this network corrects the {self.config.prior!r} start: pass prior=net.prior(targets)"
                )
            delta = delta + prior[0].to(delta)  # δ = δ_chain + Δδ
            force = force + prior[1].to(force)  # f = f_chain + Δf
        return delta, force, lam

    def rows(self, x: Tensor) -> Tensor:
        """``self.net(x)`` with every row computed alone of the batch: in blocks of ``ROW_BLOCK`` rows
        (zero-padded), so every matrix product has the same shape whatever B. A plain ``nn.Linear``
        takes another kernel for a batch of 1–3 rows, and its float32 rounding then made a start (and
        a solve from it) depend on the sample's neighbours."""
        B = x.shape[0]
        h = torch.cat((x, x.new_zeros((-B) % ROW_BLOCK, x.shape[1]))).reshape(-1, ROW_BLOCK, x.shape[1])
        for layer in self.net:
            if isinstance(layer, nn.Linear):
                h = torch.baddbmm(layer.bias, h, layer.weight.t().expand(h.shape[0], -1, -1))
            else:
                h = layer(h)
        return h.reshape(-1, h.shape[-1])[:B]

    @torch.no_grad()
    def predict(self, targets: Tensor, obstacles=None) -> tuple[Tensor, Tensor, Tensor]:
        """The start for targets (B, 3) mm and C ≤ K cylinders (see :func:`obstacle_features`), in
        the dtype and on the device of ``targets``; for a forward network, of the forward solve with
        the rest curvature (B, n, 3), 1/mm, given in place of the targets (tip force zero).

        Returns:
            quaternions (B, n+1, 4), unit, q_0 = the base; tip force (B, 3), N; contact multipliers
            (B, C, 2n), N, in the order the cylinders were given, zero below
            ``config.multiplier_floor``·F_ref (C = 0 for a free-space network or no obstacles).

        Raises:
            ValueError: targets not (B, 3); obstacles for a free-space network; more cylinders than slots.
        """
        p = next(self.parameters())
        # the closed-form chain once, for the backbone features and the prior the network corrects
        prior = self.prior(targets, force=bool(self.obstacle_slots and self.config.backbone_features))
        x, order, count = self.inputs(targets, obstacles, prior)
        delta, force, lam = self(x.to(p.dtype), prior, rowwise=True)
        q = compose(self.base_quaternion.to(delta), delta)
        if self.obstacle_slots:  # back from the canonical order to the given one
            lam = torch.zeros_like(lam).scatter(1, order[..., None].expand_as(lam), lam)[:, :count]
            lam = torch.where(lam < self.config.multiplier_floor * self.f_ref, torch.zeros_like(lam), lam)
        return q.to(targets.dtype), force.to(targets.dtype), lam.to(targets.dtype)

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
            obstacle_slots=self.obstacle_slots,
            architecture=json.loads(json.dumps(dataclasses.asdict(self.config))),
        )
        state = {k: v.detach().to("cpu", torch.float32).clone() for k, v in self.state_dict().items()}
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"state_dict": state, "metadata": json.dumps(meta)}, path)
        path.with_name(path.name + ".json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")

    @classmethod
    def load(cls, path: str | Path, robot: Robot, n_elements: int, obstacle_slots: int = 0) -> WarmStart:
        """Load a checkpoint made for ``robot``, ``n_elements`` and ``obstacle_slots`` (K; 0: free space).

        Raises:
            FileNotFoundError: no file at ``path``.
            ValueError: the file is not a readable warm-start checkpoint (truncated, not a
                ``torch.save`` file, other contents, weights that do not fit its architecture), or
                it was made for another robot, n or K (the differing robot fields are named). The
                message names the file.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no warm-start checkpoint at {path}")
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
        except OSError:
            raise
        except Exception as exc:  # torch raises UnpicklingError, EOFError, RuntimeError, ... by damage
            raise ValueError(
                f"{path} is not a readable warm-start checkpoint ({path.stat().st_size} bytes; truncated, damaged "
                f"or not a torch.save file: torch.load raised {type(exc).__name__})"
            ) from exc
        if not isinstance(blob, dict) or not isinstance(blob.get("metadata"), str) or "state_dict" not in blob:
            got = sorted(map(str, blob)) if isinstance(blob, dict) else type(blob).__name__
            raise ValueError(
                f"{path} is not a torchcont warm-start checkpoint: expected a dict with 'state_dict' and "
                f"'metadata' (a JSON string), got {got}"
            )
        meta = parse_metadata(blob["metadata"], str(path))
        check_metadata(meta, robot, n_elements, str(path), obstacle_slots)
        try:
            net = cls(robot, n_elements, WarmStartConfig(**dict(meta["architecture"])))
            net.load_state_dict(blob["state_dict"])
        except (TypeError, ValueError, RuntimeError, KeyError, AttributeError) as exc:
            raise ValueError(
                f"{path}: its weights do not fit its architecture: {type(exc).__name__}: {_first_line(exc)}"
            ) from exc
        net.metadata = meta
        return net.eval()


def _first_line(exc: BaseException) -> str:
    """The informative line of an exception's message ("Error(s) in loading ...:" is followed by it)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()] or [""]
    line = lines[1] if lines[0].endswith(":") and len(lines) > 1 else lines[0]
    return line[:200]


def parse_metadata(text: str, where: str) -> dict:
    """A checkpoint's metadata from its JSON text (the blob's or the sidecar's); ValueError naming
    ``where`` if it is not a JSON object."""
    try:
        meta = json.loads(text)
    except ValueError as exc:
        raise ValueError(f"{where}: the metadata is not valid JSON ({exc})") from exc
    if not isinstance(meta, dict):
        raise ValueError(f"{where}: the metadata is not a JSON object, got {type(meta).__name__}")
    return meta


def mode_of(meta: dict) -> str:
    """The mode of a checkpoint's metadata, "inverse" or "forward" ("inverse" for the checkpoints
    that predate the field)."""
    return str(meta.get("architecture", {}).get("mode", "inverse"))


def slots_of(meta: dict) -> int:
    """K of a checkpoint's metadata (0 for the free-space checkpoints, which predate the field)."""
    return int(meta.get("architecture", {}).get("obstacle_slots", 0))


def check_metadata(
    meta: dict, robot: Robot, n_elements: int, where: str = "checkpoint", obstacle_slots: int | None = 0
) -> None:
    """Raise ValueError unless ``meta`` describes a warm-start checkpoint for ``robot``, ``n_elements``
    and ``obstacle_slots`` (None: any)."""
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{where} is not a torchcont warm-start checkpoint (format {meta.get('format')!r})")
    if meta.get("format_version") != CHECKPOINT_VERSION:
        raise ValueError(
            f"{where}: checkpoint format_version {meta.get('format_version')!r} is not {CHECKPOINT_VERSION}"
        )
    missing = [k for k in ("n_elements", "robot", "architecture") if k not in meta]
    if missing:
        raise ValueError(f"{where}: the checkpoint's metadata lacks {', '.join(missing)}")
    if int(meta["n_elements"]) != int(n_elements):
        raise ValueError(
            f"{where} was trained for n_elements={meta['n_elements']}, but n_elements={n_elements} was asked"
        )
    mine = json.loads(json.dumps(dataclasses.asdict(robot)))
    if meta["robot"] != mine:
        diff = sorted(k for k in set(mine) | set(meta["robot"]) if mine.get(k) != meta["robot"].get(k))
        def show(v):  # a stiffness left None is derived from the material and the rod's diameter
            return "unset (derived)" if v is None else repr(v)

        detail = ", ".join(f"{k}: checkpoint {show(meta['robot'].get(k))} vs {show(mine.get(k))}" for k in diff)
        raise ValueError(f"{where} was trained for another robot ({detail})")
    if obstacle_slots is not None and slots_of(meta) != int(obstacle_slots):
        raise ValueError(
            f"{where} has obstacle_slots={slots_of(meta)} (cylinder slots), but obstacle_slots={obstacle_slots} "
            "was asked"
        )
