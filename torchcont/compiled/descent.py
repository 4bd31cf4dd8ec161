"""The energy descents in contact of :mod:`torchcont.solver.descent`, one sample per thread (numba):
every stage's Newton steps, the inverse descent's augmented-Lagrangian updates and tip rounds, and
the penalty forces on the contact loop's candidates, in one call.

The steps are those of :func:`torchcont.solver.descent._minimise` (the torch reference, kept for
the torch backend): ∇Π and the energy's Hessian by the assembly (:func:`.assembly.evaluate` in its
energy mode, the penalty forces as dead loads through contact slots whose ``Jc`` rows are
∂(n·r_c)/∂δ), the penalty's κ·GᵀG and −(p/ρ)·TᵀT and the tip term's k·JᵀJ, an eigendecomposition,
the step on |H| and along negative curvature, the trust region and the backtracking line search.
A sample's answer depends on nothing but its own data, so it is the same alone and in any batch.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .assembly import WORKSPACE, evaluate, no_geometry, positions
from .geometry import closest_t, signed_distance_point
from .jit import JIT
from .layout import DESCENT_INT, DESCENT_REAL
from .lm import _retract


@njit(**JIT)
def _free_slots(n):
    """The slot tuple C of :func:`.assembly.evaluate` without contacts."""
    return (np.empty((0, n)), np.empty((0, 3)), np.empty(0), np.empty(0), np.ones(1), np.zeros(1, dtype=np.bool_),
            np.empty(0, dtype=np.bool_), np.empty(0), no_geometry())  # fmt: skip


@njit(**JIT)
def _penalty(pos, cp, ca, cr, ch, cq, cm, kappa, golden, tt, pp, nn):
    """descent._penalty of one sample at node positions pos (n+1, 3): returns ½κ·Σ max(0, −φ)² and
    fills, per cylinder k and segment e, the point of least φ tt (K, n), its force κ·max(0, −φ)
    pp (K, n) and the outward normal there nn (K, n, 3) (zero force for an empty slot)."""
    K, n = cr.shape[0], pos.shape[0] - 1
    va, ab, x = np.empty(3), np.empty(3), np.empty(3)
    total = 0.0
    for k in range(K):
        for e in range(n):
            tt[k, e], pp[k, e] = 1.0, 0.0
            if not cm[k]:
                nn[k, e, :] = 0.0
                continue
            t = closest_t(cp[k], ca[k], cr[k], ch[k], cq[k], pos[e], pos[e + 1], golden, 0.0, True, va, ab)
            for i in range(3):
                x[i] = pos[e, i] + t * (pos[e + 1, i] - pos[e, i])
            phi = signed_distance_point(cp[k], ca[k], cr[k], ch[k], cq[k], True, x, nn[k, e])
            tt[k, e] = t
            if phi < 0.0 and math.isfinite(phi):
                pp[k, e] = -kappa * phi
                total += phi * phi
    return 0.5 * kappa * total


@njit(**JIT)
def _merit(q, D, gforces, tipf, w0, target, k_tip, cp, ca, cr, ch, cq, cm, kappa, golden, s):
    """Π of one sample (descent._merit): the total potential under the weight and the tip force
    ``tipf`` (a dead load), the penalty and ½k_tip‖r_tip − target‖². ``s``: :func:`_scratch`."""
    n = q.shape[0] - 1
    d, pos, forces, ws, Fn, Jd, tt, pp, nn = s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8]
    for e in range(n):
        for k in range(3):
            forces[e, k] = gforces[e, k] - tipf[k]
    e_t, _ = evaluate(q, np.empty(0), D, forces, np.zeros(3), w0, _free_slots(n), True, False, ws, Fn, np.empty(0),
                      Jd, Jd, Jd, np.empty((n, 0, 3)), np.empty(0))  # fmt: skip
    positions(q, 1.0 / n, d, pos)
    total = e_t + _penalty(pos, cp, ca, cr, ch, cq, cm, kappa, golden, tt, pp, nn)
    if k_tip:
        m2 = 0.0
        for k in range(3):
            m2 += (pos[n, k] - target[k]) ** 2
        total += 0.5 * k_tip * m2
    return total if math.isfinite(total) else math.inf


@njit(**JIT)
def _scratch(n, K):
    """Per-sample arrays of :func:`_merit` and :func:`_model`: d, pos, forces, ws, Fn, Jd, tt, pp, nn."""
    return (np.empty((n, 3)), np.empty((n + 1, 3)), np.empty((n, 3)), np.empty(WORKSPACE), np.empty((n, 3)),
            np.empty((n, 3, 3)), np.empty((K, n)), np.empty((K, n)), np.empty((K, n, 3)))  # fmt: skip


@njit(**JIT)
def _model(q, D, gforces, tipf, w0, target, k_tip, cp, ca, cr, ch, cq, cm, kappa, golden, floor_factor, s, g, H):
    """The Newton model of one step (descent._minimise): fills ∇Π g (3n) and the Hessian H (3n, 3n)
    (the energy's under the penalty forces and the tip term's k·(r_tip − target) as dead loads,
    symmetrised, + κ·GᵀG − (p/ρ)·TᵀT + k·JᵀJ); returns the eigenvalue floor (× the energy Hessian's
    largest diagonal entry), or −1 where g or H is not finite."""
    n, K = q.shape[0] - 1, cr.shape[0]
    d, pos, forces, ws, Fn, Jd, tt, pp, nn = s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8]
    positions(q, 1.0 / n, d, pos)
    _penalty(pos, cp, ca, cr, ch, cq, cm, kappa, golden, tt, pp, nn)
    mp = 0
    for k in range(K):
        for e in range(n):
            if pp[k, e] > 0.0:
                mp += 1
    # slots 0..mp−1: the penalty forces along their normals; mp..2mp−1: no force, along the
    # circumferential direction a × n (their Jc rows are T)
    m = 2 * mp
    W, N, y, rho = np.zeros((m, n)), np.empty((m, 3)), np.zeros(m), np.empty(mp)
    c = 0
    for k in range(K):
        a = ca[k]
        for e in range(n):
            if not pp[k, e] > 0.0:
                continue
            for el in range(e):
                W[c, el] = 1.0
                W[mp + c, el] = 1.0
            W[c, e] = tt[k, e]
            W[mp + c, e] = tt[k, e]
            v = nn[k, e]
            N[c, 0], N[c, 1], N[c, 2] = v[0], v[1], v[2]
            N[mp + c, 0] = a[1] * v[2] - a[2] * v[1]
            N[mp + c, 1] = a[2] * v[0] - a[0] * v[2]
            N[mp + c, 2] = a[0] * v[1] - a[1] * v[0]
            y[c] = pp[k, e]
            rho[c] = max(cr[k], 1e-300)
            c += 1
    f0, f1, f2 = tipf[0], tipf[1], tipf[2]
    if k_tip:  # the tip term's force −k·(r_tip − target) as a dead load
        f0, f1, f2 = (
            f0 - k_tip * (pos[n, 0] - target[0]),
            f1 - k_tip * (pos[n, 1] - target[1]),
            f2 - k_tip * (pos[n, 2] - target[2]),
        )
    for e in range(n):
        forces[e, 0], forces[e, 1], forces[e, 2] = gforces[e, 0] - f0, gforces[e, 1] - f1, gforces[e, 2] - f2
    C = (W, N, np.zeros(m), np.zeros(m), np.ones(1), np.zeros(1, dtype=np.bool_), np.zeros(m, dtype=np.bool_),
         np.empty(m), no_geometry())  # fmt: skip
    Ju, Jt, Jc = np.zeros((n, 3, 3)), np.zeros((n, 3, 3)), np.zeros((n, m, 3))
    evaluate(q, y, D, forces, np.zeros(3), w0, C, True, True, ws, Fn, np.empty(m), Jd, Ju, Jt, Jc, np.empty(m))
    N3 = 3 * n
    H[:, :] = 0.0
    for j in range(n):
        for a in range(3):
            g[3 * j + a] = Fn[j, a]
            for b in range(3):
                H[3 * j + a, 3 * j + b] = 0.5 * (Jd[j, a, b] + Jd[j, b, a])
                if j + 1 < n:
                    H[3 * j + a, 3 * j + 3 + b] = Ju[j, a, b]
                    H[3 * j + 3 + b, 3 * j + a] = Ju[j, a, b]
    top = 0.0
    for i in range(N3):
        top = max(top, abs(H[i, i]))
    floor = floor_factor * max(top, 1e-300)
    for c in range(mp):  # κ·GᵀG − (p/ρ)·TᵀT
        wt = y[c] / rho[c]
        for j in range(n):
            for a in range(3):
                gi, ti = kappa * Jc[j, c, a], wt * Jc[j, mp + c, a]
                for l in range(n):
                    for b in range(3):
                        H[3 * j + a, 3 * l + b] += gi * Jc[l, c, b] - ti * Jc[l, mp + c, b]
    if k_tip:  # the tip term's Gauss–Newton part k·JᵀJ, J = ∂r_tip/∂δ (Jt)
        for j in range(n):
            for a in range(3):
                for l in range(n):
                    for b in range(3):
                        acc = 0.0
                        for i in range(3):
                            acc += Jt[j, i, a] * Jt[l, i, b]
                        H[3 * j + a, 3 * l + b] += k_tip * acc
    for i in range(N3):
        if not math.isfinite(g[i]):
            return -1.0
        for j in range(N3):
            if not math.isfinite(H[i, j]):
                return -1.0
    return floor


@njit(**JIT)
def _cholesky(H, shift, L):
    """The lower Cholesky factor L of H − shift·I (N, N), in place; False where a pivot is not > 0."""
    N = H.shape[0]
    for j in range(N):
        s = H[j, j] - shift
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, N):
            s = H[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    return True


@njit(**JIT)
def _shift_factor(H, L, start):
    """The Cholesky factor L of H + τI for the first τ of start × max|H_ii| × 4ᵏ (k < 40) that has one
    (descent.SHIFT_START); False where none has."""
    top = 0.0
    for i in range(H.shape[0]):
        top = max(top, abs(H[i, i]))
    tau = start * max(top, 1e-300)
    for _ in range(40):
        if _cholesky(H, -tau, L):
            return True
        tau *= 4.0
    return False


@njit(**JIT)
def _cholesky_solve(L, g, d):
    """d = −(L Lᵀ)⁻¹ g."""
    N = L.shape[0]
    for i in range(N):
        s = g[i]
        for k in range(i):
            s -= L[i, k] * d[k]
        d[i] = s / L[i, i]
    for i in range(N - 1, -1, -1):
        s = d[i]
        for k in range(i + 1, N):
            s -= L[k, i] * d[k]
        d[i] = s / L[i, i]
    for i in range(N):
        d[i] = -d[i]


@njit(**JIT)
def _stage(q, D, gforces, tipf, w0, target, k_tip, cp, ca, cr, ch, cq, cm, kappa, tol, prm, iprm, shifted):
    """One stage of descent._minimise for one sample, q (n+1, 4) in place: returns (Π, steps).
    ``shifted``: away from a stationary point an indefinite H takes the step on H + τI instead of |H|."""
    n = q.shape[0] - 1
    N3 = 3 * n
    golden = iprm[DESCENT_INT.golden_steps]
    max_rot, neg_step = prm[DESCENT_REAL.max_rotation], prm[DESCENT_REAL.negative_step]
    armijo, progress, shortest = prm[DESCENT_REAL.armijo], prm[DESCENT_REAL.progress], prm[DESCENT_REAL.shortest]
    window, stall_fall = iprm[DESCENT_INT.stall_window], prm[DESCENT_REAL.stall_fall]
    s = _scratch(n, cr.shape[0])
    g, H, L, dx = np.empty(N3), np.empty((N3, N3)), np.empty((N3, N3)), np.empty((n, 3))
    qt, ye = np.empty_like(q), np.empty(0)
    pi = _merit(q, D, gforces, tipf, w0, target, k_tip, cp, ca, cr, ch, cq, cm, kappa, golden, s)
    history = np.full(window, np.inf)
    steps = 0
    for it in range(iprm[DESCENT_INT.stage_iterations]):
        floor = _model(q, D, gforces, tipf, w0, target, k_tip, cp, ca, cr, ch, cq, cm, kappa, golden,
                       prm[DESCENT_REAL.curvature_floor], s, g, H)  # fmt: skip
        if floor < 0.0:  # not finite: the stage ends here
            break
        gmax, gnorm = 0.0, 0.0
        for i in range(N3):
            gmax = max(gmax, abs(g[i]))
            gnorm += g[i] * g[i]
        gnorm = math.sqrt(gnorm)
        d = np.zeros(N3)
        # every eigenvalue above the floor (H − floor·I has a Cholesky factor): the step on |H| is
        # the Newton step −H⁻¹g, at a fraction of the eigendecomposition's cost
        clear = _cholesky(H, floor, L) and _cholesky(H, 0.0, L)
        if not clear and shifted and gmax > prm[DESCENT_REAL.saddle_gradient]:
            clear = _shift_factor(H, L, prm[DESCENT_REAL.shift_start])
        if clear:
            _cholesky_solve(L, g, d)
            negative = False
        else:
            evals, V = np.linalg.eigh(H)
            negative = evals[0] < -floor
            for k in range(N3):  # −V·(Vᵀg / max(|λ|, floor))
                vg = 0.0
                for i in range(N3):
                    vg += V[i, k] * g[i]
                vg /= max(abs(evals[k]), floor)
                for i in range(N3):
                    d[i] -= V[i, k] * vg
        if gmax <= tol and not negative:
            break
        if negative and gmax <= prm[DESCENT_REAL.saddle_gradient]:  # a saddle: a step along v₀, downhill
            gv, big, vmax = 0.0, 0.0, 0.0
            for i in range(N3):
                gv += g[i] * V[i, 0]
                if abs(V[i, 0]) > abs(big):
                    big = V[i, 0]
            for j in range(n):
                vmax = max(vmax, math.sqrt(V[3 * j, 0] ** 2 + V[3 * j + 1, 0] ** 2 + V[3 * j + 2, 0] ** 2))
            if abs(gv) <= prm[DESCENT_REAL.tie_tol] * gnorm:  # no downhill side: v₀'s own sign decides
                sign = 1.0 if big >= 0 else -1.0
            else:
                sign = -1.0 if gv > 0 else 1.0
            f = neg_step / max(vmax, 1e-300) * sign
            for i in range(N3):
                d[i] += f * V[i, 0]
        dmax = 0.0
        for j in range(n):
            dmax = max(dmax, math.sqrt(d[3 * j] ** 2 + d[3 * j + 1] ** 2 + d[3 * j + 2] ** 2))
        f = max_rot / max(dmax, max_rot)
        slope, curv = 0.0, 0.0
        for i in range(N3):
            d[i] *= f
            dx[i // 3, i % 3] = d[i]
            slope += g[i] * d[i]
        for i in range(N3):
            hd = 0.0
            for j in range(N3):
                hd += H[i, j] * d[j]
            curv += d[i] * hd
        curv = min(curv, 0.0)
        p0, new_pi, length, accepted = pi, pi, 0.0, False
        for k in range(iprm[DESCENT_INT.lengths]):  # backtracking over 1, ½, ¼, …
            t = 0.5**k
            _retract(q, ye, dx, ye, t, qt, ye)
            pt = _merit(qt, D, gforces, tipf, w0, target, k_tip, cp, ca, cr, ch, cq, cm, kappa, golden, s)
            if math.isfinite(pt) and pt <= p0 + armijo * (t * slope + 0.5 * t * t * curv) and pt < p0:
                accepted, new_pi, length = True, pt, t
                break
        if not accepted:
            break
        steps += 1
        scale = max(abs(new_pi), 1.0)
        stuck = p0 - new_pi <= progress * scale or length < shortest
        stuck = stuck or history[it % window] - new_pi <= stall_fall * scale
        history[it % window] = new_pi
        q[:, :] = qt
        pi = new_pi
        if stuck:
            break
    return pi, steps


@njit(**JIT)
def descent_sample(q, D, gforces, tipf, w0, target, cp, ca, cr, ch, cq, cm, kappas, ktips, main, inverse, prm, iprm,
                   shifted, forces, out):  # fmt: skip
    """descent.penalty_descent (``inverse`` False) or descent.inverse_descent of one sample, q
    (n+1, 4) and the tip force ``tipf`` (3) (−μ) in place: the stages (κ, k) of ``kappas``,
    ``ktips`` (S) in turn, the last of the first ``main`` to a tight gradient and repeated (inverse)
    until the tip is within the tip tolerance, μ ← μ + k·(r_tip − target) after each. Fills the
    penalty forces on the contact loop's candidates ``forces`` (K, 2n) at the last κ and out =
    (Π of the last stage, tip miss, largest penetration, Newton steps); a start that is not finite
    is left as it is (out[0] = inf)."""
    n, K = q.shape[0] - 1, cr.shape[0]
    forces[:, :] = 0.0
    out[0], out[1], out[2], out[3] = math.inf, math.inf, 0.0, 0.0
    for j in range(n + 1):
        for k in range(4):
            if not math.isfinite(q[j, k]):
                return
    for k in range(3):
        if not math.isfinite(tipf[k]):
            return
    d, pos = np.empty((n, 3)), np.empty((n + 1, 3))
    pi, steps = math.inf, 0
    for st in range(kappas.shape[0]):
        last = st >= main - 1
        tol = prm[DESCENT_REAL.gradient_tol] if last else prm[DESCENT_REAL.stage_tol]
        pi, used = _stage(q, D, gforces, tipf, w0, target, ktips[st], cp, ca, cr, ch, cq, cm, kappas[st], tol, prm,
                          iprm, shifted)  # fmt: skip
        steps += used
        if inverse:
            positions(q, 1.0 / n, d, pos)
            m2 = 0.0
            for k in range(3):
                off = pos[n, k] - target[k]
                tipf[k] -= ktips[st] * off  # μ ← μ + k·(r_tip − target)
                m2 += off * off
            out[1] = math.sqrt(m2)
            if last and out[1] <= prm[DESCENT_REAL.tip_tol]:
                break
    out[0], out[3] = pi, steps
    kappa = prm[DESCENT_REAL.final_kappa]
    tt, pp, nn = np.empty((K, n)), np.empty((K, n)), np.empty((K, n, 3))
    positions(q, 1.0 / n, d, pos)
    _penalty(pos, cp, ca, cr, ch, cq, cm, kappa, iprm[DESCENT_INT.golden_steps], tt, pp, nn)
    end = prm[DESCENT_REAL.segment_end]
    deepest = 0.0
    for k in range(K):  # descent._candidate_forces: a point near an end is that node's
        for e in range(n):
            p = pp[k, e]
            deepest = max(deepest, p)
            c = e if tt[k, e] >= 1.0 - end else (e - 1 if tt[k, e] <= end else n + e)
            if c >= 0:
                forces[k, c] += p
    out[2] = deepest / kappa


@njit(parallel=True, **JIT)
def descent_batch(q, D, gforces, tipf, w0, target, cp, ca, cr, ch, cq, cm, kappas, ktips, main, inverse, prm, iprm,
                  shifted, forces, out):  # fmt: skip
    """:func:`descent_sample` of every sample (B, ...), one per thread."""
    for b in prange(q.shape[0]):
        descent_sample(q[b], D[b], gforces[b], tipf[b], w0[b], target[b], cp[b], ca[b], cr[b], ch[b], cq[b], cm[b],
                       kappas, ktips, main, inverse, prm, iprm, shifted, forces[b], out[b])  # fmt: skip


@njit(parallel=True, **JIT)
def model_batch(q, D, gforces, tipf, w0, target, cp, ca, cr, ch, cq, cm, kappa, k_tip, prm, iprm, pi, g, H, floor):
    """Π (B,), ∇Π g (B, 3n), the modified Hessian H (B, 3n, 3n) and the floor (B,) of the first
    step of a stage at q (:func:`_model`): what the tests compare with the torch reference."""
    n = q.shape[1] - 1
    for b in prange(q.shape[0]):
        s = _scratch(n, cr.shape[1])
        gold = iprm[DESCENT_INT.golden_steps]
        pi[b] = _merit(q[b], D[b], gforces[b], tipf[b], w0[b], target[b], k_tip, cp[b], ca[b], cr[b], ch[b], cq[b],
                       cm[b], kappa, gold, s)  # fmt: skip
        floor[b] = _model(q[b], D[b], gforces[b], tipf[b], w0[b], target[b], k_tip, cp[b], ca[b], cr[b], ch[b], cq[b],
                          cm[b], kappa, gold, prm[DESCENT_REAL.curvature_floor], s, g[b], H[b])  # fmt: skip
