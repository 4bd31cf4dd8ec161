"""Starts from stored solutions: a :class:`torchcont.Solution` that only carries a start, and the
nearest stored sample of a dataset (of the same obstacle scene)."""

from __future__ import annotations

import torch
from torch import Tensor

from ..model import rod
from ..model.robot import Robot
from ..solver.result import Solution
from ..solver.status import Status


def solution_start(
    robot: Robot,
    quaternions: Tensor,
    tip_force: Tensor,
    contact_multipliers: Tensor | None = None,
):
    """A :class:`torchcont.Solution` that carries only a start, to pass as ``tc.solve(init=...)``.

    ``tc.solve`` reads the shape, the tip force (kkt) and, with obstacles of the same count K, the
    contact multipliers (the contact loop then starts in contact, see :func:`torchcont.solve`: the
    candidates with a multiplier > 0 are the initial contact set, the multipliers its forces). The
    other fields are placeholders (status NOT_RUN, no contact forces or contacts).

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
    forces = torch.zeros(B, n1, 3, dtype=dt, device=dev)
    contacts = torch.zeros(B, n1, K, dtype=torch.bool, device=dev)
    return Solution(
        positions=rod.positions(quaternions, robot.length / n, base),
        quaternions=quaternions,
        tip_force=tip_force,
        contact_forces=forces,
        status=torch.full((B,), int(Status.NOT_RUN), dtype=torch.long, device=dev),
        iterations=torch.zeros(B, dtype=torch.long, device=dev),
        residual=zeros,
        tip_error=zeros,
        curvature=torch.zeros(B, n, 3, dtype=dt, device=dev),
        formulation="kkt",
        seconds=0.0,
        contacts=contacts,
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
