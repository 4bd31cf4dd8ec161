"""Evaluate a trained policy (or a scripted baseline) on held-out episodes; same as ``torchcont rl evaluate``.

    python train/rl/evaluate.py --policy train/logs/ppo_reach/model.zip --episodes 200 --out reports/ppo_reach
    python train/rl/evaluate.py --policy straight-line --episodes 200
    python train/rl/evaluate.py --policy model-based --env TorchCont/AirbagReach-v0 --episodes 200

Metrics: success rate, final distance, contact force, path length, for all episodes and for those
whose straight line is blocked by an obstacle, against the env's scripted baseline (straight-line
tip motion for Reach; inverse model → gravity-compensated airbag lengths for AirbagReach).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # the envs/ package of the repository
    sys.path.insert(0, str(ROOT))

from torchcont import rl_cli  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="evaluate.py")
    sub = parser.add_subparsers(dest="command")
    rl_cli.add_parser(sub)
    return rl_cli.run(parser.parse_args(["rl", "evaluate", *(sys.argv[1:] if argv is None else argv)]))


if __name__ == "__main__":
    raise SystemExit(main())
