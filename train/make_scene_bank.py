"""Write the stored-solution bank of a scene checkpoint from its scene's dataset (torchcont.warmstart.bank).

    python train/make_scene_bank.py --dataset /tmp/lstart/ds_e31 \
        --checkpoint checkpoints/warmstart_paper_n20_scene_e31.pt

Every converged sample of the dataset goes in (``<checkpoint>.bank``); the dataset must be of the checkpoint's
scene (the same cylinders, ``torchcont dataset generate --scene``), robot and n_elements.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from torchcont.data import TorchcontDataset
from torchcont.warmstart.bank import save_bank
from torchcont.warmstart.checkpoints import canonical_rows, scene_key


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, required=True, help="the scene dataset (dataset generate --scene)")
    ap.add_argument("--checkpoint", type=Path, required=True, help="the scene checkpoint (.pt with its .json sidecar)")
    args = ap.parse_args(argv)
    try:
        meta = json.loads(args.checkpoint.with_name(args.checkpoint.name + ".json").read_text())
        key = meta["scene"]["key"]
        ds = TorchcontDataset(args.dataset)
        cyl = ds.identity["obstacles"]["cylinders"]
    except (OSError, KeyError, TypeError, ValueError) as exc:
        print(f"make_scene_bank: {exc}", file=sys.stderr)
        return 2
    import torchcont as tc

    cylinders = [tc.Cylinder(tuple(c[:3]), tuple(c[3:6]), c[6], c[7]) for c in cyl]
    for field in ("robot", "n_elements"):  # the checkpoint's robot and mesh, or the starts are another robot's
        if ds.identity.get(field) != meta.get(field):
            ours, theirs = ds.identity.get(field), meta.get(field)
            print(f"make_scene_bank: the dataset's {field} is {ours}, the checkpoint's {theirs}", file=sys.stderr)
            return 2
    if scene_key(cylinders) != key:
        print(f"make_scene_bank: the dataset's cylinders are scene {scene_key(cylinders)}, the checkpoint's {key}",
              file=sys.stderr)  # fmt: skip
        return 2
    T = ds.tensors
    ok = T["status"] == int(tc.Status.CONVERGED)
    T = {k: T[k][ok] for k in ("targets", "quaternions", "tip_force", "contact_multipliers")}
    rows = canonical_rows(cylinders)[0][0]
    out = args.checkpoint.with_name(args.checkpoint.name + ".bank")
    save_bank(out, T["targets"], T["quaternions"], T["tip_force"], T["contact_multipliers"], rows, key)
    print(f"{out}: {len(T['targets'])} samples, {out.stat().st_size / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
