"""Train the learned warm start (torchcont.warmstart.WarmStart) on a generated dataset.

    torchcont dataset generate --out /tmp/ds100k --samples 100000          # the data (not in the repo)
    python train/train_warmstart.py --config train/warmstart.json           # → checkpoints/…pt + .json

    torchcont dataset generate --out /tmp/ds_obst --samples 36864 --obstacles 3   # per-sample cylinders
    python train/train_warmstart.py --config train/warmstart_obstacles.json      # → …_k3.pt: obstacle inputs

    python train/train_warmstart.py --config train/warmstart_airbag_forward.json  # forward model, see below

The config (JSON) names the dataset, the held-out share, the architecture and the optimiser; any key
can be overridden on the command line (``--set epochs=5``). The script logs the loss curves to
``<log_dir>/loss.csv`` (and ``loss.png`` when matplotlib is installed), evaluates the network-only
tip error on the held-out split after every epoch, and writes the checkpoint with its metadata
(torchcont and torch versions, robot, n_elements, solver config, training config, dataset hash,
metrics, date).

Loss (all terms dimensionless, per sample):
    w_inc · mean((n·δ̂ − n·δ)²)          increments (≈ curvature × L), rad
  + w_pos · mean(|r̂_i − r_i|²) / L²      node positions through rod.positions (Eq. 27)
  + w_tip · |r̂_n − P|² / L²             the network's own tip error
  + w_f   · |f̂ − f|² / F_ref²           tip-force guess (the kkt multiplier)

and, for a dataset with obstacles (the network then has K = ObstacleConfig.max_count slots,
torchcont.warmstart.obstacle_features):
  + w_λ   · Σ_{k,c} (λ̂_kc − λ_kc)² / F_ref²   contact multipliers (B, K, 2n), in the canonical slot order
  + w_pen · Σ_{k,j} max(0, −φ_k(r̂_j))²        penetration of the predicted nodes into the inflated
                                              cylinders (φ in units of L; the solution has none)

Forward mode (``"mode": "forward"``; the start of ``tc.equilibrium(robot, rest_curvature=ω0)``, as
``TorchCont/AirbagReach-v0`` solves it): ``torchcont dataset generate`` solves the inverse problem
only, so the script makes its data itself, seeded and in seconds (:func:`forward_data`): airbag
lengths drawn as the AirbagReach goal bank draws them (a section bend of U(0, max_bend) rad whose
direction drifts along the robot), mapped to rest curvature (Eq. G2) and solved from the straight
start under gravity; the converged solves are kept. ``"robot"`` gives the fields that differ from
``Robot.paper()``. The tip term compares with the solution's own tip, and there is no tip force.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import math
import sys
import time
from pathlib import Path

import torch

import torchcont as tc
from torchcont import warmstart as ws
from torchcont.actuation import geometry as airbags
from torchcont.data import TorchcontDataset
from torchcont.data.obstacles import FIELDS as OBSTACLE_FIELDS
from torchcont.data.storage import dataset_hash
from torchcont.model import rod
from torchcont.model.obstacles import Cylinders, signed_distance

ROOT = Path(__file__).resolve().parents[1]


def load_config(path: Path, overrides: list[str]) -> dict:
    cfg = json.loads(Path(path).read_text())
    for item in overrides:
        key, _, value = item.partition("=")
        if not _:
            raise SystemExit(f"train_warmstart: --set expects key=value, got {item!r}")
        try:
            cfg[key] = json.loads(value)
        except json.JSONDecodeError:
            cfg[key] = value
    return cfg


def forward_data(robot: tc.Robot, n: int, spec: dict) -> dict:
    """Forward solves (float64, CPU) of random airbag lengths for a forward network.

    ``spec``: samples, seed, max_bend [lo, hi] (the per-sample bound of the section bends, rad),
    drift [lo, hi] (the per-sample std of the direction's random walk along the sections, rad),
    chunk. Returns rest_curvature (N, n, 3), quaternions, positions, tip and the solver status
    counts; the unconverged solves are left out.
    """
    g = torch.Generator().manual_seed(int(spec["seed"]))
    N, S, chunk = int(spec["samples"]), robot.n_sections, int(spec.get("chunk", 4096))
    lo, hi = (float(v) for v in spec["max_bend"])
    dlo, dhi = (float(v) for v in spec["drift"])
    out: dict[str, list] = {"rest_curvature": [], "quaternions": [], "positions": []}
    dropped = 0
    for s in range(0, N, chunk):
        m = min(chunk, N - s)
        f64 = dict(generator=g, dtype=torch.float64)
        bound = lo + (hi - lo) * torch.rand(m, 1, 1, **f64)
        mag = bound * torch.rand(m, S, 1, **f64)
        drift = dlo + (dhi - dlo) * torch.rand(m, 1, 1, **f64)
        ang = 2 * math.pi * torch.rand(m, 1, 1, **f64) + (drift * torch.randn(m, S, 1, **f64)).cumsum(1)
        theta = torch.cat([mag * torch.cos(ang), mag * torch.sin(ang), torch.zeros_like(mag)], -1)
        rest = airbags.rest_curvature(robot, airbags.lengths_from_bending(theta), n)
        sol = tc.equilibrium(robot, rest_curvature=rest, n_elements=n)
        ok = sol.converged
        dropped += int((~ok).sum())
        out["rest_curvature"].append(rest[ok])
        out["quaternions"].append(sol.quaternions[ok])
        out["positions"].append(sol.positions[ok])
    data = {k: torch.cat(v) for k, v in out.items()}
    data["unconverged_left_out"] = dropped
    return data


def tensor_hash(*tensors: torch.Tensor) -> str:
    """sha256 of the tensors' float64 bytes (the identity of generated data)."""
    import hashlib

    h = hashlib.sha256()
    for t in tensors:
        h.update(t.detach().to(torch.float64).contiguous().numpy().tobytes())
    return h.hexdigest()


def prepare_forward(robot: tc.Robot, n: int, gen: dict, cfg: dict):
    """Float32 training tensors of forward data (:func:`forward_data`) and a seeded held-out split."""
    q = gen["quaternions"]
    N = q.shape[0]
    net = ws.WarmStart(robot, n, ws.WarmStartConfig(hidden=(1,), mode="forward", prior=cfg.get("prior", "none")))
    rest = gen["rest_curvature"]
    data = {
        "targets": gen["positions"][:, -1].float(),  # the tip of the solution (the tip term's reference)
        "theta": (ws.increments(q) * n).float(),
        "positions": gen["positions"].float(),
        "tip_force": torch.zeros(N, 3),
        "x": net.inputs(rest)[0].float(),
    }
    if cfg.get("prior", "none") != "none":
        d, f = net.prior(rest)
        data["prior_delta"], data["prior_force"] = d.float(), f.float()
    g = torch.Generator().manual_seed(int(cfg["seed"]))
    perm = torch.randperm(N, generator=g)
    n_hold = max(1, int(round(cfg["holdout"] * N)))
    return data, perm[n_hold:], perm[:n_hold], 0


def robot_of(cfg: dict) -> tc.Robot:
    """``Robot.paper()`` with the fields of ``cfg["robot"]`` (a dict) replaced."""
    import dataclasses

    fields = cfg.get("robot") or {}
    if not isinstance(fields, dict):
        raise SystemExit(f"train_warmstart: robot must be an object of torchcont.Robot fields, got {fields!r}")
    try:
        return dataclasses.replace(tc.Robot.paper(), **fields)
    except (TypeError, ValueError) as exc:
        raise SystemExit(f"train_warmstart: robot: {exc}") from None


def prepare(ds: TorchcontDataset, cfg: dict, slots: int = 0):
    """Float32 training tensors (network inputs included) and a seeded held-out split."""
    T = ds.tensors
    n = ds.n_elements
    q = T["quaternions"]
    data = {
        "targets": T["targets"].float(),
        "theta": (ws.increments(q) * n).float(),  # n·δ, O(1)
        "positions": T["positions"].float(),
        "tip_force": T["tip_force"].float(),
    }
    N = q.shape[0]
    backbone = bool(cfg.get("backbone_features", False))
    tmp = ws.WarmStart(ds.robot, n, ws.WarmStartConfig(hidden=(1,), obstacle_slots=slots, backbone_features=backbone))
    xs, orders = [], []
    for s in range(0, N, 16384):
        cyl = ds.cylinders(slice(s, s + 16384)) if slots else None
        x, order, _ = tmp.inputs(T["targets"][s : s + 16384], cyl)
        xs.append(x)
        orders.append(order)
    data["x"] = torch.cat(xs).float()
    if slots:
        # multipliers in the canonical slot order of the features (the network's output order)
        order = torch.cat(orders)
        lam = T["contact_multipliers"]
        data["multipliers"] = lam.gather(1, order[..., None].expand_as(lam)).float()
        # the cylinders as the solver sees them: relative to the base, units of L, inflated by d/2
        c = ds.cylinders().scaled(
            torch.tensor(ds.robot.base_position, dtype=torch.float64), ds.robot.length, 0.5 * ds.robot.diameter
        )
        data.update(
            cyl_point=c.point.float(),
            cyl_direction=c.direction.float(),
            cyl_radius=c.radius.float(),
            cyl_half=c.half_length.float(),
            cyl_rounding=c.rounding.float(),
            cyl_mask=c.mask,
        )
    if cfg.get("prior", "none") != "none":  # the closed-form start, once for the whole dataset
        tmp = ws.WarmStart(ds.robot, n, ws.WarmStartConfig(hidden=(1,), prior=cfg["prior"]))
        pd, pf = [], []
        for s in range(0, N, 16384):
            d, f = tmp.prior(T["targets"][s : s + 16384])
            pd.append(d)
            pf.append(f)
        data["prior_delta"] = torch.cat(pd).float()
        data["prior_force"] = torch.cat(pf).float()
    g = torch.Generator().manual_seed(int(cfg["seed"]))
    perm = torch.randperm(N, generator=g)
    n_hold = max(1, int(round(cfg["holdout"] * N)))
    hold, train = perm[:n_hold], perm[n_hold:]
    # Optional outlier filter of the training split (the held-out split keeps every sample): a few
    # contact solutions have a sign-flipped neighbour pair (an increment angle > π) or a tip force or
    # contact force far above the robot's weight; squared-error terms of such samples dominate the loss.
    keep = torch.ones(N, dtype=torch.bool)
    if "max_increment_rad" in cfg:
        keep &= (data["theta"] / n).norm(dim=-1).amax(1) <= float(cfg["max_increment_rad"])
    if "max_tip_force_N" in cfg:
        keep &= data["tip_force"].norm(dim=-1) <= float(cfg["max_tip_force_N"])
    if "max_multiplier_sum_N" in cfg and "multipliers" in data:
        keep &= data["multipliers"].sum((1, 2)) <= float(cfg["max_multiplier_sum_N"])
    dropped = int((~keep[train]).sum())
    return data, train[keep[train]], hold, dropped


def losses(net: ws.WarmStart, batch: dict, w: dict) -> tuple[torch.Tensor, dict]:
    robot, n = net.robot, net.n_elements
    L = robot.length
    x = batch["x"]
    prior = (batch["prior_delta"], batch["prior_force"]) if "prior_delta" in batch else None
    delta, force, lam = net(x, prior)
    q = ws.compose(net.base_quaternion, delta)
    pos = rod.positions(q, L / n, net.base)
    terms = {
        "increments": ((delta * n - batch["theta"]) ** 2).mean(),
        "positions": ((pos - batch["positions"]) ** 2).sum(-1).mean() / L**2,
        "tip": ((pos[:, -1] - batch["targets"]) ** 2).sum(-1).mean() / L**2,
        "tip_force": ((force - batch["tip_force"]) ** 2).sum(-1).mean() / net.f_ref**2,
    }
    if net.obstacle_slots:
        terms["multipliers"] = ((lam - batch["multipliers"]) ** 2).sum((1, 2)).mean() / net.f_ref**2
        depth = penetration_depth(batch, (pos[:, 1:] - net.base) / L)  # (B, K, n), units of L
        terms["penetration"] = (depth**2).sum((1, 2)).mean()
    total = sum(w.get(k, 0.0) * v for k, v in terms.items())  # a forward network has no tip-force weight
    return total, {k: float(v.detach()) for k, v in terms.items()}


def penetration_depth(batch: dict, x: torch.Tensor) -> torch.Tensor:
    """max(0, −φ) (B, K, N) of points x (B, N, 3) in the batch's inflated cylinders, differentiable.

    The solver's geometry (``Cylinders.scaled``: a finite cylinder's rim rounded by ``rounding``):
    inside, φ = max(ρ − R, |s| − H), except beyond the core cylinder's rim (ρ > R − r and
    |s| > H − r), where φ is the distance to the rim circle less r; outside the depth is 0, so
    nothing else is needed (cheaper than obstacles.signed_distance, which also gives normals).
    """
    v = x[:, None] - batch["cyl_point"][:, :, None]
    a = batch["cyl_direction"][:, :, None]
    s = (v * a).sum(-1)
    rho = ((v - s[..., None] * a) ** 2).sum(-1).add(1e-12).sqrt()
    dr, da = rho - batch["cyl_radius"][..., None], s.abs() - batch["cyl_half"][..., None]
    rc = batch["cyl_rounding"][..., None]
    qr, qa = dr + rc, da + rc  # −inf along an infinite axis: never at a rim
    corner = (qr > 0) & (qa > 0)
    rim = (qr.clamp_min(0) ** 2 + qa.clamp_min(0) ** 2).add(1e-24).sqrt() - rc
    phi = torch.where(corner, rim, torch.maximum(dr, da))
    return torch.where(batch["cyl_mask"][..., None], (-phi).clamp_min(0), torch.zeros_like(phi))


def cylinders_of(batch: dict) -> Cylinders:
    """The batch's inflated cylinders as the solver sees them (with the rounded rim)."""
    return Cylinders(
        batch["cyl_point"],
        batch["cyl_direction"],
        batch["cyl_radius"],
        batch["cyl_half"],
        batch["cyl_mask"],
        batch["cyl_rounding"],
    )


@torch.no_grad()
def evaluate(net: ws.WarmStart, data: dict, idx: torch.Tensor, w: dict, batch_size: int = 8192) -> dict:
    net.eval()
    tips, forces, tot, pens, lam_err, hits = [], [], 0.0, [], [], []
    L = net.robot.length
    for s in range(0, len(idx), batch_size):
        b = {k: v[idx[s : s + batch_size]] for k, v in data.items()}
        loss, _ = losses(net, b, w)
        tot += float(loss) * len(b["targets"])
        prior = (b["prior_delta"], b["prior_force"]) if "prior_delta" in b else None
        delta, f, lam = net(b["x"], prior)
        q = ws.compose(net.base_quaternion, delta)
        pos = rod.positions(q, L / net.n_elements, net.base)
        tips.append((pos[:, -1] - b["targets"]).norm(dim=-1))
        forces.append((f - b["tip_force"]).norm(dim=-1))
        if net.obstacle_slots:
            phi = signed_distance(cylinders_of(b), (pos[:, 1:] - net.base) / L)[0]
            pens.append((-phi).clamp_min(0).flatten(1).amax(1) * L)  # mm, nodes of the predicted shape
            floor = net.config.multiplier_floor * net.f_ref
            lam = torch.where(lam < floor, torch.zeros_like(lam), lam)
            lam_err.append((lam - b["multipliers"]).abs().sum((1, 2)))
            hits.append(torch.stack(((lam > 0).flatten(1).any(1), (b["multipliers"] > 0).flatten(1).any(1)), 1))
    net.train()
    e = torch.cat(tips).double()
    fe = torch.cat(forces).double()
    extra = {}
    if net.obstacle_slots:
        pen = torch.cat(pens).double()
        le = torch.cat(lam_err).double()
        h = torch.cat(hits)
        extra = {
            "penetration_median_mm": float(pen.median()),
            "penetration_p95_mm": float(pen.quantile(0.95)),
            "penetration_max_mm": float(pen.max()),
            "penetrating_over_1mm_share": float((pen > 1.0).double().mean()),
            "multiplier_abs_error_sum_mean_N": float(le.mean()),
            "contact_predicted_share": float(h[:, 0].double().mean()),
            "contact_true_share": float(h[:, 1].double().mean()),
            "contact_detection_recall": float((h[:, 0] & h[:, 1]).sum() / h[:, 1].sum().clamp_min(1)),
            "contact_detection_precision": float((h[:, 0] & h[:, 1]).sum() / h[:, 0].sum().clamp_min(1)),
        }
    return extra | {
        "loss": tot / len(idx),
        "tip_error_median_mm": float(e.median()),
        "tip_error_p95_mm": float(e.quantile(0.95)),
        "tip_error_mean_mm": float(e.mean()),
        "tip_error_max_mm": float(e.max()),
        "tip_error_median_pct_L": float(100 * e.median() / L),
        "tip_error_p95_pct_L": float(100 * e.quantile(0.95) / L),
        "tip_force_error_median_N": float(fe.median()),
    }


def plot(csv_path: Path, png: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("train_warmstart: no plot (pip install matplotlib)", file=sys.stderr)
        return False
    rows = list(csv.DictReader(csv_path.open()))
    ep = [int(r["epoch"]) for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].semilogy(ep, [float(r["train_loss"]) for r in rows], label="train")
    ax[0].semilogy(ep, [float(r["holdout_loss"]) for r in rows], label="held out")
    ax[0].set_xlabel("epoch")
    ax[0].set_ylabel("loss")
    ax[0].legend()
    ax[1].semilogy(ep, [float(r["tip_error_median_mm"]) for r in rows], label="median")
    ax[1].semilogy(ep, [float(r["tip_error_p95_mm"]) for r in rows], label="95th percentile")
    ax[1].axhline(10.0, color="k", ls=":", label="1 % L")
    ax[1].set_xlabel("epoch")
    ax[1].set_ylabel("held-out network tip error (mm)")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return True


def fit(net: ws.WarmStart, data: dict, train_idx, hold_idx, cfg: dict, slots: int, t_start: float):
    """The training loop (AdamW, cosine schedule); logs loss.csv (and loss.png) to ``cfg["log_dir"]``.
    Returns the held-out metrics and the loss weights used."""
    opt = torch.optim.AdamW(net.parameters(), lr=cfg["lr"], weight_decay=cfg["weight_decay"])
    B = int(cfg["batch_size"])
    steps_per_epoch = math.ceil(len(train_idx) / B)
    total_steps = steps_per_epoch * int(cfg["epochs"])
    lr0, lr1 = float(cfg["lr"]), float(cfg["lr_final"])
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: (lr1 + 0.5 * (lr0 - lr1) * (1 + math.cos(math.pi * min(s, total_steps) / total_steps))) / lr0
    )
    w = {k: v for k, v in cfg["loss_weights"].items() if slots or k not in ("multipliers", "penetration")}
    log_dir = Path(cfg["log_dir"])
    log_dir = log_dir if log_dir.is_absolute() else ROOT / log_dir
    log_dir.mkdir(parents=True, exist_ok=True)
    csv_path = log_dir / "loss.csv"
    fields = ["epoch", "train_loss", "holdout_loss", "tip_error_median_mm", "tip_error_p95_mm", "lr", "seconds"]
    fields += [f"train_{k}" for k in w]
    watch = ("penetration_p95_mm", "multiplier_abs_error_sum_mean_N", "contact_detection_recall") if slots else ()
    fields += [f"holdout_{k}" for k in watch]
    g = torch.Generator().manual_seed(int(cfg["seed"]) + 1)
    with csv_path.open("w", newline="") as fcsv:
        writer = csv.DictWriter(fcsv, fieldnames=fields)
        writer.writeheader()
        for epoch in range(1, int(cfg["epochs"]) + 1):
            perm = train_idx[torch.randperm(len(train_idx), generator=g)]
            tot, parts, count = 0.0, dict.fromkeys(w, 0.0), 0
            for s in range(0, len(perm), B):
                b = {k: v[perm[s : s + B]] for k, v in data.items()}
                loss, terms = losses(net, b, w)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
                opt.step()
                sched.step()
                m = len(b["targets"])
                tot += float(loss.detach()) * m
                count += m
                for k in parts:
                    parts[k] += terms[k] * m
            ev = evaluate(net, data, hold_idx, w)
            row = {
                "epoch": epoch,
                "train_loss": tot / count,
                "holdout_loss": ev["loss"],
                "tip_error_median_mm": ev["tip_error_median_mm"],
                "tip_error_p95_mm": ev["tip_error_p95_mm"],
                "lr": opt.param_groups[0]["lr"],
                "seconds": time.perf_counter() - t_start,
            }
            row.update({f"train_{k}": parts[k] / count for k in w})
            row.update({f"holdout_{k}": ev[k] for k in watch})
            writer.writerow(row)
            fcsv.flush()
            print(
                f"epoch {epoch:3d}  train {row['train_loss']:.3e}  held-out {ev['loss']:.3e}  tip error median "
                f"{ev['tip_error_median_mm']:.2f} mm  p95 {ev['tip_error_p95_mm']:.2f} mm"
                + (
                    f"  penetration p95 {ev['penetration_p95_mm']:.2f} mm  contact recall "
                    f"{ev['contact_detection_recall']:.2f}"
                    if slots
                    else ""
                )
                + f"  ({row['seconds']:.0f} s)",
                flush=True,
            )
    metrics = evaluate(net, data, hold_idx, w)
    metrics.update(
        train_samples=len(train_idx), holdout_samples=len(hold_idx), train_seconds=time.perf_counter() - t_start
    )
    plot(csv_path, log_dir / "loss.png")
    return metrics, w


def main_forward(cfg: dict, t_start: float) -> int:
    """Forward mode: generate the data (:func:`forward_data`), train, write the checkpoint."""
    robot, n = robot_of(cfg), int(cfg.get("n_elements", 20))
    gen = forward_data(robot, n, cfg["data"])
    t_data = time.perf_counter() - t_start
    data, train_idx, hold_idx, _ = prepare_forward(robot, n, gen, cfg)
    print(
        f"forward data: {len(data['x'])} converged solves ({gen['unconverged_left_out']} unconverged left out) "
        f"in {t_data:.0f} s; train {len(train_idx)}, held out {len(hold_idx)}",
        flush=True,
    )
    arch = ws.WarmStartConfig(
        hidden=tuple(cfg["hidden"]), activation=cfg["activation"], prior=cfg.get("prior", "none"), mode="forward"
    )
    net = ws.WarmStart(robot, n, arch)
    metrics, _ = fit(net, data, train_idx, hold_idx, cfg, 0, t_start)
    metrics.update(data_seconds=t_data, unconverged_left_out=gen["unconverged_left_out"])
    meta = {
        "torchcont_version": tc.__version__,
        "torch_version": torch.__version__,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "solver": "tc.equilibrium defaults (LMConfig()), float64, CPU",
        "solver_init": "straight",
        "formulation": "forward",
        "dataset": {
            "generated_by": "train/train_warmstart.py forward_data",
            "spec": cfg["data"],
            "samples": len(data["x"]),
            "hash_sha256": tensor_hash(gen["rest_curvature"], gen["quaternions"]),
        },
        "training": cfg,
        "holdout_indices": "torch.randperm(N, generator=manual_seed(seed))[:round(holdout·N)] "
        "over the converged samples in generation order",
        "metrics": metrics,
        "input_features": list(net.config.input_features),
        "robot_to_dict": robot.to_dict(),
    }
    out = Path(cfg["out"])
    out = out if out.is_absolute() else ROOT / out
    net.save(out, meta)
    print(json.dumps(metrics, indent=1))
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) and {out.name}.json")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=ROOT / "train" / "warmstart.json")
    ap.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key (JSON value)"
    )
    args = ap.parse_args(argv)
    cfg = load_config(args.config, args.set)
    torch.set_num_threads(int(cfg.get("threads", 1)))
    torch.manual_seed(int(cfg["seed"]))
    t_start = time.perf_counter()
    if cfg.get("mode", "inverse") == "forward":
        return main_forward(cfg, t_start)

    fields = ("targets", "quaternions", "positions", "tip_force")
    obstacle_cfg = TorchcontDataset(cfg["dataset"], fields=("targets",)).obstacle_config
    slots = 0 if obstacle_cfg is None else obstacle_cfg.max_count
    if "obstacle_slots" in cfg and int(cfg["obstacle_slots"]) != slots:
        raise SystemExit(
            f"train_warmstart: the config asks for obstacle_slots={cfg['obstacle_slots']}, but the dataset has "
            f"{slots} (ObstacleConfig.max_count; 0: free space)"
        )
    if slots:
        if obstacle_cfg.scenes and not obstacle_cfg.cylinders:
            raise SystemExit(
                "train_warmstart: obstacle networks are trained on per-sample obstacles (scenes = 0) or on one "
                "given scene (torchcont dataset generate --scene FILE)"
            )
        fields += tuple(f"obstacles.{f}" for f in OBSTACLE_FIELDS) + ("contact_multipliers",)
        missing = [k for k in ("multipliers", "penetration") if k not in cfg["loss_weights"]]
        if missing:
            raise SystemExit(f"train_warmstart: an obstacle dataset needs loss_weights for {missing}")
    ds = TorchcontDataset(cfg["dataset"], fields=fields)
    robot, n = ds.robot, ds.n_elements
    data, train_idx, hold_idx, dropped = prepare(ds, cfg, slots)
    print(
        f"dataset {cfg['dataset']}: {len(ds)} samples, n = {n}, {slots} obstacle slots; "
        f"train {len(train_idx)} ({dropped} outliers left out), held out {len(hold_idx)}"
    )
    arch = ws.WarmStartConfig(
        hidden=tuple(cfg["hidden"]),
        activation=cfg["activation"],
        prior=cfg.get("prior", "none"),
        obstacle_slots=slots,
        **({"multiplier_floor": float(cfg["multiplier_floor"])} if "multiplier_floor" in cfg else {}),
        backbone_features=bool(cfg.get("backbone_features", False)),
    )
    net = ws.WarmStart(robot, n, arch)
    if cfg.get("init_checkpoint"):  # fine-tune: start from a checkpoint of the same robot, n, K and architecture
        start = ws.WarmStart.load(cfg["init_checkpoint"], robot, n, obstacle_slots=slots)
        if start.config != net.config:
            raise SystemExit(f"train_warmstart: init_checkpoint has architecture {start.config}, the config {arch}")
        net.load_state_dict(start.state_dict())
    metrics, w = fit(net, data, train_idx, hold_idx, cfg, slots, t_start)
    metrics.update(train_outliers_left_out=dropped)
    log_dir = Path(cfg["log_dir"])
    log_dir = log_dir if log_dir.is_absolute() else ROOT / log_dir
    ident = ds.identity
    meta = {
        "torchcont_version": tc.__version__,
        "torch_version": torch.__version__,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "solver": ident["solver"],
        "solver_init": ident["init"],
        "formulation": ident["formulation"],
        "sampling": ident["sampling"],
        "dataset": {
            "path": str(cfg["dataset"]),
            "hash_sha256": dataset_hash(cfg["dataset"]),
            "seed": ident["seed"],
            "samples": len(ds),
        },
        "training": cfg,
        "holdout_indices": "torch.randperm(N, generator=manual_seed(seed))[:round(holdout·N)] "
        "over the dataset's sample order",
        "metrics": metrics,
        "input_features": list(net.config.input_features),
        "obstacles": ident.get("obstacles"),
        "robot_to_dict": robot.to_dict(),
    }
    if slots and obstacle_cfg.cylinders:  # scene-specific: find_checkpoint uses it for this scene only
        meta["scene"] = {"key": ws.scene_key(ds.cylinders(slice(0, 1))), "cylinders": ident["obstacles"]["cylinders"]}
    out = Path(cfg["out"])
    out = out if out.is_absolute() else ROOT / out
    net.save(out, meta)
    print(json.dumps(metrics, indent=1))
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) and {out.name}.json; logs in {log_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
