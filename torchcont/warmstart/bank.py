"""Stored solutions of one obstacle scene: ``init="learned"``'s start where a solved target lies near.

A scene checkpoint (``warmstart_*_scene_*.pt``) may have a bank beside it, ``<checkpoint>.bank``: the
converged samples of its scene's dataset (targets, shapes, tip forces, contact multipliers). For a target
whose nearest stored target is within :data:`BANK_RADIUS_MM`, the start is a first-order fit through the stored
contact solutions round it that share the nearest's branch and contact set (:meth:`SceneBank.start`; the
nearest's own solution where too few do); elsewhere the network's. The stored targets are found in a k-d tree
(``scipy.spatial.cKDTree``, built with the bank), each target's query alone, so a sample's start does not depend
on its batch (docs/data.md, "Stored solutions of the scene").
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from ..model import rod
from ..model.robot import Robot

BANK_FORMAT = "torchcont-scene-bank"
BANK_RADIUS_MM = 80.0  # beyond it the network's start (the stored targets lie 20 mm apart, median; from 40–80 mm
# the stored neighbour measured fewer iterations than the network)
BRANCH_RATIO, BRANCH_MIN_MM = 2.0, 50.0  # SceneBank.other_branch: shapes this far apart lie on other branches
# SceneBank.start's fit: through the FIT_NEIGHBOURS nearest of the FIT_CANDIDATES nearest stored samples that have
# the nearest's contact pattern and lie on its branch (shapes ≤ FIT_RATIO × their targets' distance + FIT_MM apart;
# tested on the FIT_NEIGHBOURS + FIT_SPARE nearest with its pattern); the nearest alone where fewer than FIT_MIN
# qualify or a coefficient exceeds FIT_MAX_COEF (an extrapolation: such starts measured 70–840 mm from the answer)
FIT_NEIGHBOURS, FIT_MIN, FIT_CANDIDATES, FIT_SPARE = 5, 4, 16, 2
FIT_RATIO, FIT_MM, FIT_MAX_COEF = 2.0, 20.0, 3.0
START_BLOCK = 4096  # targets per block of SceneBank.start (its scratch: ~7 kB a target, peak RSS measured)


class SceneBank:
    """The stored solutions of a scene, with a k-d tree of their targets.

    Attributes:
        targets (N, 3): mm. quaternions (N, n+1, 4), tip_force (N, 3) N, multipliers (N, K, 2n) N, in the
        order of ``rows`` (K, 8), the bank's cylinders as :func:`canonical_rows` gives them.
    """

    def __init__(self, targets: Tensor, quaternions: Tensor, tip_force: Tensor, multipliers: Tensor, rows: Tensor,
                 key: str, radius: float = BANK_RADIUS_MM) -> None:  # fmt: skip
        self.targets, self.quaternions, self.tip_force, self.multipliers = targets, quaternions, tip_force, multipliers
        self.rows, self.key, self.radius = rows, key, float(radius)
        self.tree = cKDTree(targets.detach().to("cpu", torch.float64).numpy())
        self._positions: dict = {}
        self._codes: Tensor | None = None

    def positions(self, segment: float, base: Tensor) -> Tensor:
        """Node positions (N, n+1, 3) of the stored shapes, mm, float32 (computed once per segment and base)."""
        key = (float(segment), tuple(base.tolist()))
        if key not in self._positions:
            b = base.to(torch.float64)
            self._positions[key] = torch.cat([rod.positions(q, segment, b).to(torch.float32)
                                              for q in self.quaternions.split(512)])  # fmt: skip
        return self._positions[key]

    def start(self, targets: Tensor, segment: float, base: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """The bank's start of each target p (B, 3) mm: a first-order fit y ≈ a + B·(p_k − p) (least squares, weights
        1 / (d_k + 1 mm)) through the stored neighbours p_k on the nearest's branch with its contact pattern, of
        their quaternions (each node's sign aligned to the nearest's), tip forces and multipliers; the start is a
        (quaternions normalised, multipliers ≥ 0 and only where the nearest's are > 0). The nearest's own solution
        where too few neighbours qualify (module constants FIT_*). Each row alone (batch-independent).

        Args:
            targets: (B, 3) mm. segment: L / n, mm. base: (3,) the base, mm.

        Returns:
            The nearest stored target's index (B,) and distance (B,) mm (inf: none within the radius, its rows then
            stored sample 0's), quaternions (B, n+1, 4), tip forces (B, 3) N and multipliers (B, K, 2n) N in the
            bank's cylinder order, float64 on the CPU.
        """
        P = targets.detach().to("cpu", torch.float64)
        if not len(P):
            n1, K, m = self.quaternions.shape[1], self.multipliers.shape[1], self.multipliers.shape[2]
            empty = torch.zeros(0, dtype=torch.float64)
            return (torch.zeros(0, dtype=torch.long), empty, empty.new_zeros(0, n1, 4), empty.new_zeros(0, 3),
                    empty.new_zeros(0, K, m))  # fmt: skip
        if len(P) > START_BLOCK:  # in blocks: the same answers (each row alone), bounded scratch
            parts = [self.start(blk, segment, base) for blk in P.split(START_BLOCK)]
            return tuple(torch.cat(t) for t in zip(*parts, strict=True))  # type: ignore[return-value]
        idx, d = self.neighbours(P, FIT_CANDIDATES)
        first, d0 = idx[:, 0], d[:, 0]
        q0, f0, lam0 = _rows(self.quaternions, first), _rows(self.tip_force, first), _rows(self.multipliers, first)
        code = self.codes()
        ok = (_rows(code, idx) == _rows(code, first)[:, None]).all(-1) & torch.isfinite(d)  # the nearest's pattern
        pick = _first(ok, FIT_NEIGHBOURS + FIT_SPARE)  # the branch test on these only (it costs a shape gather)
        idx, d, ok = idx.gather(1, pick), d.gather(1, pick), ok.gather(1, pick)
        x = self.positions(segment, base)
        apart = (_rows(x, idx) - _rows(x, first)[:, None]).norm(dim=-1).amax(-1)  # largest node distance
        gap = (_rows(self.targets, idx) - _rows(self.targets, first)[:, None]).norm(dim=-1)
        ok &= apart <= FIT_RATIO * gap + FIT_MM
        sel = _first(ok, FIT_NEIGHBOURS)
        c, used = idx.gather(1, sel), ok.gather(1, sel)
        w = torch.where(used, 1.0 / (d.gather(1, sel).clamp_max(self.radius) + 1.0), 0.0)  # (B, k); 0: not used
        # a = Σ_k coef_k y_k with coef = W X (XᵀWX)⁻¹ e₁, X = [1, (p_k − p) / radius] (B, k, 4). The sums over k are
        # written out (elementwise, the same operations in any batch).
        X = torch.cat((torch.ones_like(w)[..., None], (_rows(self.targets, c) - P[:, None]) / self.radius), -1)
        k = c.shape[1]
        A = sum(w[:, j, None, None] * X[:, j, :, None] * X[:, j, None, :] for j in range(k))
        fit = used.sum(1) >= FIT_MIN
        A = torch.where(fit[:, None, None], A, torch.eye(4, dtype=A.dtype))
        e1 = torch.zeros(len(P), 4, 1, dtype=A.dtype)
        e1[:, 0] = 1.0
        v, info = torch.linalg.solve_ex(A, e1)  # info > 0: singular (the neighbours' targets in a plane)
        coef = w * sum(X[..., i] * v[:, i, None, 0] for i in range(4))  # (B, k)
        fit &= (info == 0) & (coef.abs().amax(1) <= FIT_MAX_COEF)  # NaN fails it too
        qk = _rows(self.quaternions, c)  # (B, k, n+1, 4)
        cq = coef[..., None] * torch.where((qk * q0[:, None]).sum(-1) < 0, -1.0, 1.0)  # (B, k, n+1)
        q = sum(cq[:, j, :, None] * qk[:, j] for j in range(k))
        q = q / q.norm(dim=-1, keepdim=True)
        fk = _rows(self.tip_force, c)
        f = sum(coef[:, j, None] * fk[:, j] for j in range(k))
        fit &= torch.isfinite(q).flatten(1).all(1)
        # the multipliers at the nearest's non-zero entries only (those of the neighbours with its pattern)
        flat = lam0.flatten(1)
        nz = flat > 0
        pos = _first(nz, max(int(nz.sum(1).max()), 1))  # (B, m)
        vals = torch.take(self.multipliers, c[..., None] * flat.shape[1] + pos[:, None, :])  # (B, k, m)
        lam = sum(coef[:, j, None] * vals[:, j] for j in range(k)).clamp_min(0.0)
        keep = fit[:, None] & nz.gather(1, pos)
        lam = flat.scatter(1, pos, torch.where(keep, lam, flat.gather(1, pos))).view(lam0.shape)
        q = torch.where(fit[:, None, None], q, q0)
        f = torch.where(fit[:, None], f, f0)
        return first, d0, q, f, lam

    def codes(self) -> Tensor:
        """The contact pattern of each stored sample (which multipliers are > 0) as (N, W) int64 bit words."""
        if self._codes is None:
            bits = (self.multipliers > 0).flatten(1)
            bits = torch.cat((bits, bits.new_zeros(len(bits), -bits.shape[1] % 62)), 1).view(len(bits), -1, 62)
            self._codes = (bits.long() << torch.arange(62)).sum(-1)
        return self._codes

    def nearest(self, targets: Tensor) -> tuple[Tensor, Tensor]:
        """Index (B,) of the nearest stored target and its distance (B,), mm (inf and index 0: none within the
        radius)."""
        idx, d = self.neighbours(targets, FIT_CANDIDATES)  # start's query: the same nearest where distances tie
        return idx[:, 0], d[:, 0]

    def neighbours(self, targets: Tensor, k: int) -> tuple[Tensor, Tensor]:
        """The k nearest stored targets within the radius of each target (B, 3) mm, nearest first: indices (B, k)
        (0 where fewer lie within it) and distances (B, k), mm (inf there)."""
        P = targets.detach().to("cpu", torch.float64).numpy()
        # cKDTree keeps distances < its bound: the next float above the radius keeps those equal to it
        d, i = self.tree.query(P, k=[*range(1, k + 1)], distance_upper_bound=np.nextafter(self.radius, np.inf))
        d, i = torch.from_numpy(d), torch.from_numpy(i).to(torch.long)
        near = d <= self.radius
        return torch.where(near, i, 0), torch.where(near, d, torch.inf)

    def other_branch(self, targets: Tensor, segment: float, base: Tensor) -> tuple[Tensor, Tensor]:
        """For targets (B, 3) mm whose start from :meth:`start` failed: the nearest stored sample within the
        radius on another branch of equilibria, index (B,) and distance (B,) mm (inf: none). Another branch:
        the largest node distance of its shape from the nearest's exceeds ``BRANCH_RATIO`` × the distance of
        their targets and ``BRANCH_MIN_MM`` (on one branch it is about the targets' distance, 1.4× at p99 in the
        three-cylinder bank). ``segment``: L / n, mm; ``base`` (3,): the base, mm.

        Stored neighbours 20–30 mm away on a branch that ends before the target made two of 1,024 benchmark
        targets fail their start (the finish then stalls); a neighbour 60–70 mm away on the other branch
        converged in 9 LM iterations where the default start's re-solve took 330–800 (docs/data.md)."""
        P = targets.detach().to("cpu", torch.float64)
        first, _ = self.nearest(P)
        out_i = torch.zeros(len(P), dtype=torch.long)
        out_d = torch.full((len(P),), torch.inf, dtype=torch.float64)
        for b in range(len(P)):  # few rows (the failures): each alone
            c = torch.tensor(sorted(self.tree.query_ball_point(P[b].numpy(), self.radius)), dtype=torch.long)
            db = (self.targets[c] - P[b]).norm(dim=-1)
            c, db = c[db <= self.radius], db[db <= self.radius]
            if not len(c):
                continue
            x = rod.positions(self.quaternions[torch.cat((first[b : b + 1], c))], segment, base.to(torch.float64))
            apart = (x[1:] - x[:1]).norm(dim=-1).amax(1)
            gap = (self.targets[c] - self.targets[first[b]]).norm(dim=-1)
            other = (apart > BRANCH_RATIO * gap) & (apart > BRANCH_MIN_MM)
            if bool(other.any()):
                k = torch.where(other, db, torch.inf).argmin()
                out_i[b], out_d[b] = c[k], db[k]
        return out_i, out_d


def _first(mask: Tensor, k: int) -> Tensor:
    """Columns (B, k) of each row of ``mask`` (B, M): its first k True ones in order, then the others."""
    return torch.argsort((~mask).to(torch.int8), dim=1, stable=True)[:, :k]


def _rows(t: Tensor, idx: Tensor) -> Tensor:
    """``t[idx]`` for an index tensor of any shape (index_select: several times faster than advanced indexing)."""
    return t.index_select(0, idx.flatten()).view(*idx.shape, *t.shape[1:])


def save_bank(path: str | Path, targets: Tensor, quaternions: Tensor, tip_force: Tensor, multipliers: Tensor,
              rows: Tensor, key: str) -> None:  # fmt: skip
    """Write a bank (float16 shapes and forces, float32 targets, the multipliers as their non-zero entries)."""
    nz = multipliers.nonzero()
    blob = {
        "format": BANK_FORMAT,
        "scene_key": key,
        "rows": rows.to(torch.float64),
        "targets": targets.to(torch.float32),
        "quaternions": quaternions[:, 1:].to(torch.float16),  # q_0 is the base
        "tip_force": tip_force.to(torch.float32),
        "multiplier_shape": torch.tensor(multipliers.shape),
        "multiplier_index": nz.to(torch.int32),
        "multiplier_value": multipliers[tuple(nz.t())].to(torch.float32),
    }
    torch.save(blob, path)


def load_bank(checkpoint: Path, robot: Robot, key: str, n_elements: int) -> SceneBank | None:
    """The bank beside ``checkpoint`` (``<checkpoint>.bank``) for the scene ``key`` and ``n_elements``, or None
    if there is none (the checkpoint's robot: :func:`train/make_scene_bank.py` checks the dataset's).

    Raises:
        ValueError: the file is not a bank of this scene (names the file).
    """
    path = checkpoint.with_name(checkpoint.name + ".bank")
    if not path.is_file():
        return None
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        if blob.get("format") != BANK_FORMAT:
            raise ValueError(f"format {blob.get('format')!r}")
        if blob["scene_key"] != key:
            raise ValueError(f"scene key {blob['scene_key']} instead of {key}")
        q = blob["quaternions"].to(torch.float64)
        base = q.new_tensor(robot.base_quaternion).expand(len(q), 1, 4)
        q = torch.cat((base, q), 1)
        q = q / q.norm(dim=-1, keepdim=True)
        T, f, rows = blob["targets"].to(torch.float64), blob["tip_force"].to(torch.float64), blob["rows"]
        N, K = len(T), len(rows)
        if N == 0:
            raise ValueError("no stored samples")
        shape = tuple(blob["multiplier_shape"].tolist())
        if (q.shape != (N, n_elements + 1, 4) or f.shape != (N, 3) or shape != (N, K, 2 * n_elements)
                or rows.shape != (K, 8) or T.shape != (N, 3)):  # fmt: skip
            raise ValueError(f"shapes {tuple(q.shape)}, {tuple(f.shape)}, {shape}, rows {tuple(rows.shape)} for "
                             f"{N} samples, {K} cylinders and n = {n_elements}")  # fmt: skip
        index = blob["multiplier_index"]
        if index.dtype.is_floating_point or bool(((index < 0) | (index >= torch.tensor(shape))).any()):
            raise ValueError("multiplier indices outside the multipliers")
        if not bool(torch.isfinite(T).all() & torch.isfinite(q).all() & torch.isfinite(f).all()):
            raise ValueError("non-finite targets, shapes or forces")
        lam = torch.zeros(shape, dtype=torch.float64)
        lam[tuple(index.long().t())] = blob["multiplier_value"].to(torch.float64)
        return SceneBank(T, q, f, lam, rows, key)
    except (OSError, EOFError, pickle.UnpicklingError, RuntimeError, KeyError, IndexError, TypeError, ValueError,
            AttributeError) as exc:  # fmt: skip
        raise ValueError(f"{path} is not a readable scene bank for this scene: {exc}") from exc
