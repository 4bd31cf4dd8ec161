"""Datasets of solved inverse problems: sampling, batched generation, on-disk shards, a Dataset.

* :mod:`torchcont.data.sampling`: targets over the reachable workspace, seeded per chunk, and
  coverage statistics.
* :mod:`torchcont.data.obstacles`: per-sample cylinder obstacles (or a fixed set of scenes) that
  keep clear of base and target and often block the free solution.
* :mod:`torchcont.data.generate`: solve chunks of targets with :func:`torchcont.solve` and keep
  the converged samples with their full solution.
* :mod:`torchcont.data.storage`: safetensors chunk files with a JSON manifest; atomic, resumable
  and shardable writes; :class:`TorchcontDataset` reads a dataset directory as one
  ``torch.utils.data.Dataset``.
* :mod:`torchcont.data.cli`: ``torchcont dataset generate`` and ``torchcont dataset info``.

See ``docs/data.md`` for the format.
"""

from .generate import GenerateSummary, generate, solve_chunk
from .obstacles import ObstacleConfig
from .sampling import Coverage, SamplingConfig, chunk_generator, coverage, sample_targets
from .storage import TorchcontDataset, parse_shard

__all__ = [
    "Coverage",
    "GenerateSummary",
    "ObstacleConfig",
    "SamplingConfig",
    "TorchcontDataset",
    "chunk_generator",
    "coverage",
    "generate",
    "parse_shard",
    "sample_targets",
    "solve_chunk",
]
