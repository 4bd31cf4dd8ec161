"""The structured LM step against a dense solve of the same normal equations."""

import pytest
import torch

from torchcont.solver import banded


def densify(J: banded.BandedJacobian) -> torch.Tensor:
    """Reference dense assembly, block by block (independent of banded.to_dense)."""
    B, n, m, p = J.Jd.shape
    h, g = J.Jy.shape[-1], J.Jt.shape[-2]
    A = torch.zeros(B, n * m + g, n * p + h, dtype=J.Jd.dtype)
    for i in range(n):
        r = slice(i * m, (i + 1) * m)
        A[:, r, i * p : (i + 1) * p] = J.Jd[:, i]
        if i > 0:
            A[:, r, (i - 1) * p : i * p] = J.Jl[:, i]
        if i < n - 1:
            A[:, r, (i + 1) * p : (i + 2) * p] = J.Ju[:, i]
        A[:, r, n * p :] = J.Jy[:, i]
        A[:, n * m :, i * p : (i + 1) * p] = J.Jt[:, i]
    A[:, n * m :, n * p :] = J.Jty
    return A


def random_jacobian(B, n, m, p, h, g, seed=0):
    gen = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=gen, dtype=torch.float64)  # noqa: E731
    Jl, Jd, Ju = r(B, n, m, p), r(B, n, m, p) + 3 * torch.eye(m, p, dtype=torch.float64), r(B, n, m, p)
    Jl[:, 0] = 0
    Ju[:, -1] = 0
    return banded.BandedJacobian(Jl, Jd, Ju, r(B, n, m, h), r(B, n, g, p), r(B, g, h)), r(B, n, m), r(B, g)


@pytest.mark.parametrize(
    "n,m,p,h,g", [(5, 3, 3, 3, 3), (6, 3, 3, 3, 3), (7, 5, 4, 0, 3), (4, 3, 3, 0, 0), (1, 3, 3, 3, 3)]
)
@pytest.mark.parametrize("marquardt", [True, False])
def test_lm_step_matches_dense(n, m, p, h, g, marquardt):
    B = 3
    J, Fn, Ft = random_jacobian(B, n, m, p, h, g)
    lam = torch.tensor([1e-3, 0.1, 10.0], dtype=torch.float64)
    dx, dy, gx, gy, failed = banded.lm_step(J, Fn, Ft, lam, marquardt)
    A = densify(J)
    F = torch.cat((Fn.flatten(1), Ft), 1)
    N = A.mT @ A
    S = torch.diagonal(N, dim1=-2, dim2=-1) if marquardt else torch.ones(B, N.shape[-1], dtype=torch.float64)
    grad = (A.mT @ F[..., None])[..., 0]
    d = -torch.linalg.solve(N + torch.diag_embed(lam[:, None] * S), grad[..., None])[..., 0]
    assert not failed.any()
    assert torch.allclose(torch.cat((dx.flatten(1), dy), 1), d, atol=1e-10, rtol=1e-9)
    assert torch.allclose(torch.cat((gx.flatten(1), gy), 1), grad, atol=1e-12)
    xn, xt = banded.apply(J, dx, dy)
    assert torch.allclose(torch.cat((xn.flatten(1), xt), 1), (A @ d[..., None])[..., 0], atol=1e-10)


def test_failed_block_is_flagged_not_nan():
    J, Fn, Ft = random_jacobian(2, 4, 3, 3, 3, 3)
    J.Jd[1] = float("nan")
    lam = torch.full((2,), 0.1, dtype=torch.float64)
    dx, dy, _, _, failed = banded.lm_step(J, Fn, Ft, lam)
    assert failed[1]
    assert not failed[0]
    assert torch.isfinite(dx[0]).all()


@pytest.mark.parametrize("n,m,p,h,g", [(5, 3, 3, 3, 3), (7, 5, 4, 0, 3), (4, 3, 3, 0, 0)])
def test_fast_dense_assembly_matches_reference(n, m, p, h, g):
    J, _, _ = random_jacobian(2, n, m, p, h, g, seed=4)
    assert torch.equal(banded.to_dense(J), densify(J))


@pytest.mark.parametrize("marquardt", [True, False])
def test_small_batches_take_the_dense_path_with_the_same_step(marquardt, monkeypatch):
    J, Fn, Ft = random_jacobian(3, 9, 3, 3, 3, 3, seed=5)
    lam = torch.tensor([1e-3, 0.1, 10.0], dtype=torch.float64)
    dense = banded.lm_step(J, Fn, Ft, lam, marquardt)  # B = 3 < DENSE_BELOW
    monkeypatch.setattr(banded, "DENSE_BELOW", 0)
    bandd = banded.lm_step(J, Fn, Ft, lam, marquardt)
    for a, b in zip(dense, bandd, strict=True):
        assert torch.allclose(a.double(), b.double(), atol=1e-9, rtol=1e-8)


def test_newton_step_dense_and_banded_agree(monkeypatch):
    from tests.test_residuals import make_problem

    prob, state = make_problem("forward", B=2, n=9, moment=False)
    Fn, _, J = prob.evaluate(state)
    lam = torch.tensor([0.5, 5.0], dtype=torch.float64)
    d1, f1 = banded.newton_step(J, Fn, lam)
    monkeypatch.setattr(banded, "DENSE_BELOW", 0)
    d2, f2 = banded.newton_step(J, Fn, lam)
    assert torch.equal(f1, f2)
    ok = ~f1
    assert torch.allclose(d1[ok], d2[ok], atol=1e-9)


def symmetric_jacobian(B, n, p, h, seed=0):
    """A random symmetric bordered block-tridiagonal J (indefinite, like a KKT matrix)."""
    J, Fn, Ft = random_jacobian(B, n, p, p, h, h, seed=seed)
    Jd = 0.5 * (J.Jd + J.Jd.mT)
    Jl = torch.cat((torch.zeros_like(J.Ju[:, :1]), J.Ju[:, :-1].mT), dim=1)
    return banded.BandedJacobian(Jl, Jd, J.Ju, J.Jy, J.Jy.mT, torch.zeros(B, h, h, dtype=J.Jd.dtype)), Fn, Ft


@pytest.mark.parametrize("n,p,h", [(9, 3, 3), (10, 3, 3), (8, 4, 0), (2, 3, 3)])
def test_symmetric_step_equals_the_normal_equations_step(n, p, h, monkeypatch):
    """(JᵀJ + λI)⁻¹JᵀF = Re[(J + i√λ)⁻¹F] for symmetric J: the complex-shift solve gives the
    LM step of the normal equations, for damping from 1e-12 to 10 (B ≥ SYMMETRIC_FROM)."""
    B = banded.SYMMETRIC_FROM
    J, Fn, Ft = symmetric_jacobian(B, n, p, h, seed=n)
    A = densify(J)
    assert torch.allclose(A, A.mT)
    lam = torch.logspace(-12, 1, B, dtype=torch.float64)
    ref = banded.lm_step(J, Fn, Ft, lam, False)
    sym = banded.symmetric_lm_step(J, Fn, Ft, lam)
    assert not sym[4].any()
    for a, b in zip(ref[:4], sym[:4], strict=True):
        if not a.numel():
            assert b.shape == a.shape
            continue
        scale = a.abs().flatten(1).amax(1).clamp_min(1e-300).reshape(-1, *([1] * (a.dim() - 1)))
        assert torch.allclose(a / scale, b / scale, atol=1e-8), (a - b).abs().max()


def test_symmetric_step_falls_back_where_the_complex_solve_is_not_finite():
    B = banded.SYMMETRIC_FROM
    J, Fn, Ft = symmetric_jacobian(B, 6, 3, 3, seed=2)
    J.Jd[3] = float("nan")
    lam = torch.full((B,), 0.1, dtype=torch.float64)
    dx, dy, _, _, failed = banded.symmetric_lm_step(J, Fn, Ft, lam)
    ref = banded.lm_step(J, Fn, Ft, lam, False)
    ok = torch.arange(B) != 3
    assert failed[3] and not failed[ok].any()
    assert torch.allclose(dx[ok], ref[0][ok], atol=1e-10) and torch.isfinite(dx[ok]).all()


def test_the_kkt_jacobian_is_symmetric():
    """What lets the free kkt solve use symmetric_lm_step."""
    from tests.test_residuals import make_problem

    prob, state = make_problem("kkt", B=2, n=7, moment=False)
    assert prob.symmetric_jacobian
    _, _, J = prob.evaluate(state)
    A = densify(J)
    assert torch.allclose(A, A.mT, atol=1e-13 * A.abs().max())


def test_large_batched_dense_solves_do_not_break_with_two_threads():
    """torch 2.13's threaded batched LU fails ("Parameter 6 was incorrect on entry to DLASWP") and
    can hang for ≥ 2 systems of order ≳ 160 with 2 threads: a small batch at n = 80 took that path
    (the dense LM step of B < DENSE_BELOW samples). Run in a subprocess so that a hang is a failure."""
    import subprocess
    import sys

    code = (
        "import torch, torchcont as tc\n"
        "from torchcont.solver import banded\n"
        "torch.set_num_threads(2)\n"
        "A = torch.randn(4, 200, 200, dtype=torch.float64); A = A @ A.mT + torch.eye(200)\n"
        "b = torch.randn(4, 200, 1, dtype=torch.float64)\n"
        "x, info = banded.solve_ex(A, b)\n"
        "assert (info == 0).all() and (A @ x - b).abs().max() < 1e-8\n"
        "assert torch.get_num_threads() == 2\n"
        "P = torch.tensor([[300.0, 0.0, -800.0], [100.0, 200.0, -700.0]], dtype=torch.float64)\n"
        "s = tc.solve(tc.Robot.paper(), P, n_elements=80, init='straight')\n"
        "assert bool(s.converged.all()), s.status\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "oneMKL ERROR" not in out.stderr and "oneMKL ERROR" not in out.stdout
