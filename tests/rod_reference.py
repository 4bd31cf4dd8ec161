"""An independent reference for the rod model: a finely discretised inextensible Kirchhoff rod.

Written from scratch, sharing nothing with torchcont's model (no quaternions, no element
integrals): N straight segments of length ds = L/N with a rotation frame each (tangent = frame z
axis, as torchcont's base convention); frame k = frame k−1 · Exp(ds·κ_k), frame 0 = base · Exp(½ds·κ_0).
The unknowns are the joint curvatures κ_k (body frame, 1/mm). The energy is the midpoint rule of
the Kirchhoff rod, ½ Σ ℓ_k κ_kᵀ diag(EI, EI, GJ) κ_k (ℓ_0 = ds/2 at the clamp, ds elsewhere), plus
the weight of each segment at its midpoint and, for the forward problem, −f·r_N. Obstacles
(infinite cylinders, inflated by the robot's radius) are inequality constraints at every node and
segment midpoint. Solved with scipy's SLSQP (gradients by torch autograd, float64); the inverse
problem has r_N = P as equality constraints.

:func:`stability` gives the smallest eigenvalue of the Hessian of the Lagrangian restricted to the
tangent space of the active constraints (tip and touching points), with the multipliers from a
least-squares fit of the stationarity condition. Discretisation error against the continuum is
O(N⁻²) in shape and force.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg
import scipy.optimize
import torch

ACTIVE_MM = 1e-4  # a constraint point this close to its cylinder (mm) counts as touching


def _exp(v: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of rotation vectors v (..., 3) (Rodrigues; smooth at 0)."""
    th2 = (v * v).sum(-1, keepdim=True)[..., None]
    th = torch.sqrt(th2 + 1e-300)
    small = th2 < 1e-8
    a = torch.where(small, 1 - th2 / 6, torch.sin(th) / th)
    b = torch.where(small, 0.5 - th2 / 24, (1 - torch.cos(th)) / (th2 + 1e-300))
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    K = torch.stack((torch.stack((o, -z, y), -1), torch.stack((z, o, -x), -1), torch.stack((-y, x, o), -1)), -2)
    eye = torch.eye(3, dtype=v.dtype).expand(K.shape)
    return eye + a * K + b * (K @ K)


def _quat_matrix(q) -> torch.Tensor:
    w, x, y, z = (float(c) for c in q)
    return torch.tensor(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ],
        dtype=torch.float64,
    )


@dataclasses.dataclass
class ReferenceSolution:
    """positions (N+1, 3) mm; tip_force (3,) N (the force on the tip); contact_force (3,) N (sum of
    all contact forces); energy N·mm (elastic + weight, without the tip-force potential);
    min_eig: smallest eigenvalue of the restricted Hessian relative to the elastic one (> 0: a
    stable equilibrium; 1: as stiff as the bending alone); success: SLSQP's flag."""

    positions: np.ndarray
    tip_force: np.ndarray
    contact_force: np.ndarray
    energy: float
    min_eig: float
    success: bool
    kappa: np.ndarray

    @property
    def tip(self) -> np.ndarray:
        return self.positions[-1]

    def at(self, s: np.ndarray) -> np.ndarray:
        """Positions (len(s), 3) at arc lengths s/L ∈ [0, 1] (linear interpolation)."""
        grid = np.linspace(0.0, 1.0, len(self.positions))
        return np.stack([np.interp(s, grid, self.positions[:, k]) for k in range(3)], -1)


class RodReference:
    """The reference rod of a torchcont Robot (only its public parameters are read)."""

    def __init__(self, robot, segments: int = 200):
        self.N = segments
        self.L = float(robot.length)
        self.ds = self.L / segments
        self.D = torch.tensor([robot.EI, robot.EI, robot.GJ], dtype=torch.float64)
        self.w = float(robot.weight_per_length)
        self.g = torch.tensor(robot.gravity, dtype=torch.float64)
        self.base = torch.tensor(robot.base_position, dtype=torch.float64)
        self.R0 = _quat_matrix(robot.base_quaternion)
        self.radius = 0.5 * float(robot.diameter)
        self.scale = float(robot.EI) / self.L  # energy unit of the scaled problem
        lengths = torch.full((segments,), self.ds, dtype=torch.float64)
        lengths[0] = 0.5 * self.ds
        self.lengths = lengths

    # -------------------------------------------------------------------------------------------
    def shape(self, x: torch.Tensor) -> torch.Tensor:
        """Node positions (N+1, 3), mm, of the scaled curvatures x = κ·L (3N,)."""
        kap = x.reshape(self.N, 3) / self.L
        R = _exp(kap * self.lengths[:, None])
        step = 1
        while step < self.N:  # prefix products R_0…R_k by doubling (a short autograd graph)
            R = torch.cat((R[:step], R[:-step] @ R[step:]), 0)
            step *= 2
        d = (self.R0 @ R)[:, :, 2] * self.ds
        return torch.cat((self.base[None], self.base + torch.cumsum(d, 0)), 0)

    def energy(self, x: torch.Tensor, tip_force: torch.Tensor | None = None) -> torch.Tensor:
        kap = x.reshape(self.N, 3) / self.L
        e = 0.5 * (self.lengths[:, None] * self.D * kap * kap).sum()
        r = self.shape(x)
        mid = 0.5 * (r[1:] + r[:-1])
        e = e - self.w * self.ds * (mid @ self.g).sum()
        if tip_force is not None:
            e = e - tip_force @ r[-1]
        return e

    def kinematics(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N+1, 3) mm and their Jacobian (N+1, 3, 3N) with respect to x, analytically:
        a change δv of joint k's rotation vector v_k = ℓ_k κ_k turns every later segment about the
        world axis ω = F_k J_r(v_k) δv (F_k the frame after joint k) through node k."""
        v = (x.reshape(self.N, 3) / self.L) * self.lengths.numpy()[:, None]
        rots = _exp(torch.tensor(v)).numpy()
        F = np.empty((self.N, 3, 3))
        R = self.R0.numpy()
        for k in range(self.N):
            R = R @ rots[k]
            F[k] = R
        r = np.concatenate((self.base.numpy()[None], self.base.numpy() + np.cumsum(F[:, :, 2] * self.ds, 0)), 0)
        th2 = (v * v).sum(-1)[:, None, None]
        th = np.sqrt(th2)
        small = th2 < 1e-8
        c1 = np.where(small, 0.5 - th2 / 24, (1 - np.cos(th)) / np.where(small, 1, th2))
        c2 = np.where(small, 1 / 6 - th2 / 120, (th - np.sin(th)) / np.where(small, 1, th2 * th))
        Kv = _skew_np(v)
        Jr = np.eye(3) - c1 * Kv + c2 * (Kv @ Kv)
        W = F @ Jr * (self.lengths.numpy()[:, None, None] / self.L)  # (N, 3, 3): ω per unit of x_k
        J = np.zeros((self.N + 1, 3, 3 * self.N))
        for k in range(self.N):
            rel = r[k + 1 :] - r[k]  # nodes after joint k (joint k sits at node k)
            J[k + 1 :, :, 3 * k : 3 * k + 3] = -_skew_np(rel) @ W[k]
        return r, J

    def _clearance_np(self, r: np.ndarray, J: np.ndarray, cylinders) -> tuple[np.ndarray, np.ndarray]:
        pts = np.concatenate((r[1:], 0.5 * (r[1:] + r[:-1])), 0)
        Jp = np.concatenate((J[1:], 0.5 * (J[1:] + J[:-1])), 0)
        vals, rows = [], []
        for c in cylinders:
            p = np.asarray(c.point, dtype=np.float64)
            a = np.asarray(c.direction, dtype=np.float64)
            a = a / np.linalg.norm(a)
            rel = pts - p
            perp = rel - (rel @ a)[:, None] * a
            dist = np.linalg.norm(perp, axis=1)
            vals.append(dist - (float(c.radius) + self.radius))
            nrm = perp / dist[:, None]
            rows.append(np.einsum("pk,pkx->px", nrm, Jp))
        if not vals:
            return np.zeros(0), np.zeros((0, 3 * self.N))
        return np.concatenate(vals), np.concatenate(rows, 0)

    def _points(self, r: torch.Tensor) -> torch.Tensor:
        return torch.cat((r[1:], 0.5 * (r[1:] + r[:-1])), 0)  # nodes 1..N and segment midpoints

    def clearance(self, x: torch.Tensor, cylinders) -> torch.Tensor:
        """Distance (mm) of every node and midpoint from each inflated cylinder (K·2N,)."""
        pts = self._points(self.shape(x))
        out = []
        for c in cylinders:
            p = torch.tensor(c.point, dtype=torch.float64)
            a = torch.tensor(c.direction, dtype=torch.float64)
            a = a / a.norm()
            rel = pts - p
            perp = rel - (rel @ a)[:, None] * a
            out.append(torch.sqrt((perp * perp).sum(-1) + 1e-300) - (float(c.radius) + self.radius))
        return torch.cat(out) if out else pts.new_zeros(0)

    # -------------------------------------------------------------------------------------------
    def kappa_from_positions(self, positions: np.ndarray) -> np.ndarray:
        """Scaled curvatures x (3N,) of a backbone polyline (M+1, 3) mm (a start; twist-free frames)."""
        P = np.asarray(positions, dtype=np.float64)
        s = np.linspace(0, 1, len(P))
        mids = (np.arange(self.N) + 0.5) / self.N
        t = np.stack([np.interp(mids, 0.5 * (s[1:] + s[:-1]), np.diff(P[:, k])) for k in range(3)], -1)
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        R = self.R0.numpy()
        x = np.zeros((self.N, 3))
        for k in range(self.N):
            tb = R.T @ t[k]  # the next tangent in the current frame: rotate e_z onto it, no twist
            axis = np.cross([0.0, 0.0, 1.0], tb)
            sn, cs = np.linalg.norm(axis), tb[2]
            ang = np.arctan2(sn, cs)
            v = axis / sn * ang if sn > 1e-14 else np.zeros(3)
            x[k] = v / float(self.lengths[k]) * self.L
            R = R @ _exp(torch.tensor(v)).numpy()
        return x.ravel()

    def solve(
        self,
        target=None,
        tip_force=None,
        cylinders=(),
        x0: np.ndarray | None = None,
        maxiter: int = 500,
    ) -> ReferenceSolution:
        """Inverse (``target`` (3,) mm) or forward (``tip_force`` (3,) N) problem from x0 (straight)."""
        f = None if tip_force is None else torch.tensor(tip_force, dtype=torch.float64)
        P = None if target is None else torch.tensor(target, dtype=torch.float64)
        x0 = np.zeros(3 * self.N) if x0 is None else np.asarray(x0, dtype=np.float64)

        fn = None if f is None else f.numpy()
        Pn = None if P is None else P.numpy()
        D = self.D.numpy()
        lengths = self.lengths.numpy()
        g = self.g.numpy()
        cache = {}

        def kin(x):
            key = x.tobytes()
            if key not in cache:
                cache.clear()
                cache[key] = self.kinematics(x)
            return cache[key]

        def fun(x):
            r, J = kin(x)
            kap = x.reshape(self.N, 3) / self.L
            e = 0.5 * (lengths[:, None] * D * kap * kap).sum()
            ge = (lengths[:, None] * D * kap).ravel() / self.L
            mid = 0.5 * (r[1:] + r[:-1])
            e -= self.w * self.ds * (mid @ g).sum()
            ge -= self.w * self.ds * np.einsum("k,pkx->x", g, 0.5 * (J[1:] + J[:-1]))
            if fn is not None:
                e -= fn @ r[-1]
                ge -= fn @ J[-1]
            return e / self.scale, ge / self.scale

        cons = []
        if P is not None:
            cons.append(
                dict(type="eq", fun=lambda x: (kin(x)[0][-1] - Pn) / self.L, jac=lambda x: kin(x)[1][-1] / self.L)
            )
        if len(cylinders):
            cons.append(
                dict(
                    type="ineq",
                    fun=lambda x: self._clearance_np(*kin(x), cylinders)[0] / self.L,
                    jac=lambda x: self._clearance_np(*kin(x), cylinders)[1] / self.L,
                )
            )
        res = scipy.optimize.minimize(
            fun, x0, jac=True, method="SLSQP", constraints=cons, options=dict(maxiter=maxiter, ftol=1e-14)
        )
        return self._report(res.x, P, f, cylinders, bool(res.success))

    def _report(self, x, P, f, cylinders, success) -> ReferenceSolution:
        xt = torch.tensor(x)
        r = self.shape(xt)
        rows, kinds = [], []
        if P is not None:
            rows.append(_jac(lambda z: self.shape(z)[-1], x))
            kinds += ["tip"] * 3
        act = np.zeros(0, dtype=int)
        if len(cylinders):
            c = self.clearance(xt, cylinders).numpy()
            act = np.nonzero(c < ACTIVE_MM)[0]
            if act.size:
                rows.append(_jac(lambda z: self.clearance(z, cylinders)[act], x))
        A = np.concatenate(rows, 0) if rows else np.zeros((0, x.size))
        xg = torch.tensor(x, requires_grad=True)
        (grad,) = torch.autograd.grad(self.energy(xg, f), xg)
        grad = grad.numpy()
        # stationarity ∇E + μ·∂r_N/∂x − Σ λ ∂c/∂x = 0: multipliers by least squares
        signs = np.concatenate((np.ones(3 if P is not None else 0), -np.ones(act.size)))
        mult = np.linalg.lstsq((A * signs[:, None]).T, -grad, rcond=None)[0] if A.size else np.zeros(0)
        mu = mult[:3] if P is not None else np.zeros(0)
        lam = mult[3 if P is not None else 0 :]

        def lagrangian(z):
            e = self.energy(z, f)
            if P is not None:
                e = e + torch.tensor(mu) @ self.shape(z)[-1]
            if act.size:
                e = e - torch.tensor(lam) @ self.clearance(z, cylinders)[act]
            return e

        H = torch.autograd.functional.hessian(lagrangian, torch.tensor(x), vectorize=True).numpy()
        if A.shape[0]:
            u, s, vt = np.linalg.svd(A)
            rank = int((s > 1e-10 * s.max()).sum())
            Z = vt[rank:].T
        else:
            Z = np.eye(x.size)
        # relative to the elastic Hessian (diag(ℓ_k)·(EI, EI, GJ)): dimensionless, mesh independent
        M = np.diag(np.repeat(self.lengths.numpy(), 3) * np.tile(self.D.numpy(), self.N)) / self.L**2
        Hr, Mr = Z.T @ H @ Z, Z.T @ M @ Z
        min_eig = float(scipy.linalg.eigh(0.5 * (Hr + Hr.T), Mr, eigvals_only=True)[0]) if Hr.size else float("inf")
        contact = np.zeros(3)
        if act.size:
            pts = self._points(r)
            for lam_i, idx in zip(lam, act, strict=True):
                cyl = cylinders[idx // (2 * self.N)]
                p = np.asarray(cyl.point, dtype=np.float64)
                a = np.asarray(cyl.direction, dtype=np.float64)
                a = a / np.linalg.norm(a)
                rel = pts[idx % (2 * self.N)].numpy() - p
                nrm = rel - (rel @ a) * a
                contact += lam_i * nrm / np.linalg.norm(nrm)
        e_no_tip = float(self.energy(xt))
        tip_force = -mu if P is not None else f.numpy()
        return ReferenceSolution(
            r.detach().numpy(), np.asarray(tip_force, dtype=np.float64), contact, e_no_tip, min_eig, success, x
        )


def _skew_np(v: np.ndarray) -> np.ndarray:
    o = np.zeros(v.shape[:-1])
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.stack((np.stack((o, -z, y), -1), np.stack((z, o, -x), -1), np.stack((-y, x, o), -1)), -2)


def _jac(fn, x) -> np.ndarray:
    return torch.autograd.functional.jacobian(fn, torch.tensor(np.asarray(x)), vectorize=True).numpy()
