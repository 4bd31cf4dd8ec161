"""The learned inverse model that warm-starts the solver (inference, then LM refinement).

* :mod:`.features` — the network's inputs (target, cylinder slots) and its shape representation
  (body-frame increments composed from the base);
* :mod:`.network` — :class:`WarmStart`, the MLP and its checkpoint file;
* :mod:`.checkpoints` — which checkpoint a solve uses, and ``tc.solve(..., init="learned")``
  (:func:`learned_start`, :func:`learned_contact_start`), and the forward model's start from the
  rest curvature (:func:`learned_forward_start`);
* :mod:`.starts` — starts from stored solutions (a dataset's nearest sample, a previous solution);
* :mod:`.bank` — a scene checkpoint's stored solutions, the start of `init="learned"` near one.

Example:
    >>> import torch, torchcont as tc
    >>> q, f = learned_start(tc.Robot.paper(), torch.tensor([[300.0, 0.0, -800.0]]), 20)
    >>> tuple(q.shape), tuple(f.shape)
    ((1, 21, 4), (1, 3))
"""

from .checkpoints import (
    checkpoint_dir,
    default_checkpoint,
    find_checkpoint,
    learned_contact_start,
    learned_forward_start,
    learned_init,
    learned_retry_start,
    learned_solve_start,
    learned_start,
    load_cached,
    scene_key,
    scene_of,
)
from .features import (
    BACKBONE_BAND,
    INPUT_FEATURES,
    LENGTH_CAP,
    SLOT_FEATURES,
    compose,
    forward_input_features,
    increments,
    input_features,
    log_map,
    obstacle_features,
)
from .network import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    MULTIPLIER_BIAS,
    WarmStart,
    WarmStartConfig,
    check_metadata,
    mode_of,
    slots_of,
)
from .starts import dataset_start, nearest_samples, solution_start

__all__ = [
    "BACKBONE_BAND",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "INPUT_FEATURES",
    "LENGTH_CAP",
    "MULTIPLIER_BIAS",
    "SLOT_FEATURES",
    "WarmStart",
    "WarmStartConfig",
    "check_metadata",
    "checkpoint_dir",
    "compose",
    "dataset_start",
    "default_checkpoint",
    "find_checkpoint",
    "forward_input_features",
    "increments",
    "input_features",
    "learned_contact_start",
    "learned_forward_start",
    "learned_init",
    "learned_retry_start",
    "learned_solve_start",
    "learned_start",
    "load_cached",
    "log_map",
    "mode_of",
    "nearest_samples",
    "obstacle_features",
    "scene_key",
    "scene_of",
    "slots_of",
    "solution_start",
]
