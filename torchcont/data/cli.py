"""``torchcont dataset generate`` and ``torchcont dataset info``.

The lead's ``torchcont/cli.py`` calls :func:`add_parser` on its subparsers and dispatches
``args.command == "dataset"`` to :func:`run`.

    torchcont dataset generate --out DIR --samples N [--elements 20] [--seed 0] [--shard i/N] [--chunk 4096]
                               [--obstacles K [--scenes S] [--scene-seed 0] | --scene FILE.json]
    torchcont dataset info DIR [--json]

Under ``torchrun`` without ``--shard``, each rank writes shard RANK/WORLD_SIZE of the same directory.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings

import torch

from .. import _io


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``dataset`` command (with ``generate`` and ``info``) to an argparse subparsers object."""
    p = subparsers.add_parser(
        "dataset",
        help="generate or inspect datasets of solved inverse problems",
        description="Datasets of solved inverse problems (safetensors chunks, see docs/data.md).",
    )
    sub = p.add_subparsers(dest="dataset_command", required=True)
    g = sub.add_parser(
        "generate",
        help="solve targets over the workspace and store the converged samples (resumable)",
        description="Generate or resume a dataset. Rerunning with the same arguments continues where it stopped.",
    )
    g.add_argument("--out", required=True, help="dataset directory")
    g.add_argument("--samples", type=int, required=True, help="targets drawn in total (all shards)")
    g.add_argument("--elements", type=int, default=20, help="number of elements n (default 20)")
    g.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    g.add_argument("--chunk", type=int, default=4096, help="targets per chunk file (default 4096)")
    g.add_argument("--shard", default=None, help="i/N: write chunks k ≡ i mod N (default: RANK/WORLD_SIZE or 0/1)")
    g.add_argument("--margin", type=float, default=0.05, help="sample |P| ≤ (1 − margin)·L (default 0.05)")
    g.add_argument(
        "--robot",
        metavar="JSON",
        help="robot parameters: a JSON file of torchcont.Robot fields or a calibration.json (default: the paper's)",
    )
    g.add_argument(
        "--obstacles",
        type=int,
        default=0,
        metavar="K",
        help="up to K cylinders per sample, solved with contact (default 0: free space)",
    )
    g.add_argument(
        "--scenes",
        type=int,
        default=0,
        metavar="S",
        help="with --obstacles: S fixed obstacle scenes shared by all samples (default 0: obstacles per sample)",
    )
    g.add_argument("--scene-seed", type=int, default=0, help="seed of the fixed scenes (default 0)")
    g.add_argument(
        "--scene",
        metavar="JSON",
        help="with --obstacles K: one fixed scene, a JSON list of up to K cylinders "
        '{"point": [x, y, z], "direction": [dx, dy, dz], "radius": r, "length": l or null} (mm)',
    )
    g.add_argument("--device", default=None, help="cpu or cuda (default cpu; under torchrun cuda:LOCAL_RANK if any)")
    g.add_argument(
        "--threads",
        type=int,
        default=0,
        metavar="N",
        help="CPU threads of the solves (default 0: torch's default, every core; 1 where other jobs share the cores: "
        "two threads then wait for each other, 3–6× slower)",
    )
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    g.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    i = sub.add_parser("info", help="describe a dataset directory", description="Describe a dataset directory.")
    i.add_argument("path", help="dataset directory")
    i.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def _err(msg: str, code: int) -> int:
    print(f"torchcont: error: {msg}", file=sys.stderr)
    return code


def run(args) -> int:
    """Run ``torchcont dataset ...``: 0 ok, 1 failure, 2 bad input."""
    if args.dataset_command == "generate":
        return _generate(args)
    if args.dataset_command == "info":
        return _info(args)
    return _err(f"unknown dataset command {args.dataset_command!r}", 2)


def _device(arg, env) -> str:
    import torch

    if arg is not None:
        return arg
    if "LOCAL_RANK" in env and torch.cuda.is_available():
        return f"cuda:{int(env['LOCAL_RANK']) % torch.cuda.device_count()}"
    return "cpu"


def _scene_file(path: str) -> tuple:
    """The cylinders of a ``--scene`` JSON file as ObstacleConfig.cylinders rows."""
    try:
        items = json.loads(open(path, encoding="utf-8").read())
    except json.JSONDecodeError as exc:
        raise ValueError(f"--scene {path}: not JSON ({exc})") from None
    except OSError as exc:
        raise ValueError(f"--scene {path}: cannot read it ({exc.strerror or exc})") from None
    if not isinstance(items, list) or not items:
        raise ValueError(f"--scene {path}: expected a non-empty JSON list of cylinders, got {type(items).__name__}")
    rows = []
    for i, c in enumerate(items):
        if (
            not isinstance(c, dict)
            or not {"point", "direction", "radius"} <= set(c)
            or set(c) - {"point", "direction", "radius", "length"}
        ):
            raise ValueError(
                f"--scene {path}: cylinder {i} must be an object with point, direction, radius and optional length, "
                f"got {c!r}"
            )
        p, d = c["point"], c["direction"]
        if not (isinstance(p, list) and len(p) == 3 and isinstance(d, list) and len(d) == 3):
            raise ValueError(f"--scene {path}: cylinder {i}: point and direction must be lists of 3 numbers")
        rows.append((*p, *d, c["radius"], c.get("length")))
    return tuple(rows)


def _generate(args) -> int:
    import os

    from ..model.robot import Robot
    from .obstacles import ObstacleConfig
    from .sampling import SamplingConfig
    from .storage import parse_shard

    try:
        shard = parse_shard(args.shard)
        sampling = SamplingConfig(margin=args.margin)
        for name in ("samples", "chunk", "elements"):
            if getattr(args, name) < 1:
                raise ValueError(f"--{name} must be ≥ 1, got {getattr(args, name)}")
        if args.seed < 0:
            raise ValueError(f"--seed must be ≥ 0, got {args.seed}")
        if args.threads < 0:
            raise ValueError(f"--threads must be ≥ 0, got {args.threads}")
        robot = Robot.paper()
        if args.robot:  # Robot fields or a calibration.json
            from ..calibration.result import load_robot

            robot = load_robot(args.robot)
        if args.obstacles < 0:
            raise ValueError(f"--obstacles must be ≥ 0, got {args.obstacles}")
        if args.obstacles == 0 and args.scenes:
            raise ValueError("--scenes needs --obstacles K ≥ 1")
        if args.scene and (args.obstacles == 0 or args.scenes):
            raise ValueError("--scene needs --obstacles K ≥ 1 and no --scenes")
        if args.scene:
            obstacles = ObstacleConfig(max_count=args.obstacles, scenes=1, cylinders=_scene_file(args.scene))
        else:
            obstacles = (
                ObstacleConfig(max_count=args.obstacles, scenes=args.scenes, scene_seed=args.scene_seed)
                if args.obstacles
                else None
            )
        device = str(_io.device(_device(args.device, os.environ)))
    except (ValueError, TypeError, OSError) as exc:
        return _err(str(exc), 2)
    threads = torch.get_num_threads()
    if args.threads:
        torch.set_num_threads(args.threads)
    with warnings.catch_warnings():  # e.g. a corrupt chunk regenerated: one line, not Python's warning format
        warnings.showwarning = lambda message, *_, **__: print(f"torchcont: {message}", file=sys.stderr)
        return _run_generate(args, robot, shard, sampling, obstacles, device, threads)


def _run_generate(args, robot, shard, sampling, obstacles, device, threads) -> int:
    from ..solver.config import LMConfig
    from .generate import generate

    try:
        summary = generate(
            args.out,
            robot,
            samples=args.samples,
            n_elements=args.elements,
            seed=args.seed,
            chunk=args.chunk,
            shard=shard,
            sampling=sampling,
            solver=LMConfig(),
            device=device,
            progress=not args.no_progress,
            obstacles=obstacles,
        )
    except ValueError as exc:
        return _err(str(exc), 2)
    except OSError as exc:
        return _err(str(exc), 1)
    finally:
        torch.set_num_threads(threads)
    if args.json:
        d = {
            "path": summary.path,
            "shard": list(summary.shard),
            "chunks": summary.chunks,
            "chunks_written": summary.chunks_written,
            "chunks_skipped": summary.chunks_skipped,
            "attempted": summary.attempted,
            "kept": summary.kept,
            "failed_share": summary.failed_share,
            "seconds": summary.seconds,
            "solve_seconds": summary.solve_seconds,
            "complete": summary.complete,
            "coverage": summary.coverage.to_dict(),
            "in_contact": summary.in_contact if summary.obstacles else None,
        }
        print(json.dumps(d))
    else:
        print(summary.text())
    return 0


def info(path) -> dict:
    """Summary of a dataset directory as a dict (manifest, chunks present, samples, failures)."""
    from . import storage

    m = storage.read_manifest(path)
    ident = m["identity"]
    scan = storage.scan_chunks(path, storage.identity_hash(ident))
    done = scan.good
    kept = failed = 0
    for f in done.values():
        h = storage.chunk_header(f)
        kept += int(h["kept"])
        failed += int(h["failed"])
    in_contact = None
    if ident.get("obstacles"):
        from safetensors import safe_open

        in_contact = 0
        for f in done.values():
            with safe_open(str(f), framework="pt") as st:
                in_contact += int(st.get_tensor("contacts").flatten(1).any(1).sum())
    progress = storage.read_progress(path)
    solve_s = sum(r["solve_seconds"] for r in progress if _io.is_number(r.get("solve_seconds")))
    return {
        "path": str(path),
        "robot": ident["robot"],
        "n_elements": ident["n_elements"],
        "seed": ident["seed"],
        "samples": ident["samples"],
        "chunk": ident["chunk"],
        "chunks": ident["chunks"],
        "chunks_present": len(done),
        "complete": len(done) == ident["chunks"],
        "chunks_corrupt": {str(k): why for k, (_, why) in sorted(scan.corrupt.items())},
        "chunks_unverified": len(scan.unverified),
        "kept": kept,
        "failed": failed,
        "failed_share": failed / (kept + failed) if kept + failed else 0.0,
        "solve_seconds": solve_s,
        "sampling": ident["sampling"],
        "obstacles": ident.get("obstacles"),
        "in_contact": in_contact,
        "in_contact_share": (in_contact / kept if kept else 0.0) if in_contact is not None else None,
        "solver": ident["solver"],
        "torchcont_version": ident["torchcont_version"],
        "created": m.get("created", {}),
    }


def _info(args) -> int:
    try:
        d = info(args.path)
    except (FileNotFoundError, ValueError) as exc:  # no dataset there, or a damaged manifest
        return _err(str(exc), 2)
    code = 1 if d["chunks_corrupt"] else 0
    if args.json:
        print(json.dumps(d))
        return code
    for k, why in d["chunks_corrupt"].items():
        print(f"torchcont: error: chunk {k}: {why}", file=sys.stderr)
    print(
        f"{d['path']}: torchcont dataset, n = {d['n_elements']}, seed {d['seed']}, "
        f"created {d['created'].get('date', '?')}\n"
        f"robot: L = {d['robot']['length']} mm, w = {d['robot']['weight_per_length']} N/mm\n"
        f"chunks: {d['chunks_present']} of {d['chunks']} ({'complete' if d['complete'] else 'INCOMPLETE'}), "
        f"{d['chunk']} targets each\n"
        f"samples: {d['kept']} kept, {d['failed']} failed ({100 * d['failed_share']:.2f}%) of "
        f"{d['kept'] + d['failed']} attempted ({d['samples']} planned)\n"
        f"sampling: {d['sampling']}\n"
        + (
            f"obstacles: {d['obstacles']}\n"
            f"in contact: {d['in_contact']} of {d['kept']} kept samples ({100 * d['in_contact_share']:.1f}%)\n"
            if d["obstacles"]
            else "obstacles: none (free space)\n"
        )
        + f"solve time logged: {d['solve_seconds']:.1f} s"
        + (
            f"\nCORRUPT: {len(d['chunks_corrupt'])} chunks ({', '.join(d['chunks_corrupt'])}); "
            "rerun 'torchcont dataset generate' with the same arguments to regenerate them"
            if d["chunks_corrupt"]
            else ""
        )
        + (
            f"\nunverified: {d['chunks_unverified']} chunks carry no content hash (written before torchcont 0.2)"
            if d["chunks_unverified"]
            else ""
        )
    )
    return code


def main(argv=None) -> int:
    """Stand-alone entry (``python -m torchcont.data.cli dataset ...``) until the lead wires the CLI."""
    p = argparse.ArgumentParser(prog="torchcont")
    sub = p.add_subparsers(dest="command", required=True)
    add_parser(sub)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
