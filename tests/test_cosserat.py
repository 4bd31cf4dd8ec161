"""Cosserat-rod baseline (model 3) against the elastica references and the VC model."""

import dataclasses
import math

import pytest
import torch
from references import BISSHOPP_DRUCKER_TABLE, self_weight_cantilever, tip_loaded_cantilever

import torchcont as tc
from torchcont.baselines import cosserat

F64 = torch.float64
ALONG_X = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)  # tangent +x, gravity −z
WEIGHTLESS = tc.Robot(weight_per_length=0.0, base_quaternion=ALONG_X)
PAPER = tc.Robot.paper()
# ×1000 in bending and torsion: w·L³/EI ≈ 336, still a heavy rod, but √(wL/EI)·L ≈ 18 lets the
# VC start converge in one stage (the paper robot needs the stiffness continuation)
STIFF = dataclasses.replace(PAPER, bending_stiffness=PAPER.EI * 1e3, torsional_stiffness=PAPER.GJ * 1e3)
TAUT = [[300.0, 0.0, -900.0], [-200.0, 350.0, -750.0]]


@pytest.mark.parametrize("alpha", sorted(BISSHOPP_DRUCKER_TABLE))
def test_tip_loaded_cantilever_matches_bisshopp_drucker(alpha):
    L, EI = WEIGHTLESS.length, WEIGHTLESS.EI
    P = alpha * EI / L**2
    cfg = cosserat.CosseratConfig(tol=1e-12)
    sol = cosserat.equilibrium(WEIGHTLESS, tip_force=[0.0, 0.0, -P], init="straight", config=cfg)
    assert sol.converged.all(), sol.status
    x, _, z = (sol.tip[0] / L).tolist()
    dv, dh = BISSHOPP_DRUCKER_TABLE[alpha]
    assert abs(-z - dv) < 1e-5 and abs((1 - x) - dh) < 1e-5  # the table's 5 digits
    dv_q, dh_q, theta0 = tip_loaded_cantilever(alpha)  # quadrature of the elastica
    assert abs(-z - dv_q) < 1e-10 and abs((1 - x) - dh_q) < 1e-10
    # free tip: zero moment, so zero curvature at the tip
    assert sol.curvature[0, -1].norm().item() * L < 0.05 * theta0


def test_inverse_recovers_the_bisshopp_drucker_load():
    L, EI = WEIGHTLESS.length, WEIGHTLESS.EI
    dv, dh, _ = tip_loaded_cantilever(5.0)
    sol = cosserat.solve(WEIGHTLESS, [[(1 - dh) * L, 0.0, -dv * L]], config=cosserat.CosseratConfig(tol=1e-12))
    assert sol.converged.all() and sol.tip_error.item() < 1e-6
    assert torch.allclose(sol.tip_force[0], torch.tensor([0.0, 0.0, -5.0 * EI / L**2], dtype=F64), atol=1e-9)


@pytest.mark.parametrize("beta", [1.0, 5.0, 20.0])
def test_self_weight_cantilever_matches_the_bvp_reference(beta):
    w = 0.004
    EI = w * 1000.0**3 / beta  # GJ/EI as for the paper robot (a torsion ~100× softer only slows LM)
    robot = tc.Robot(weight_per_length=w, bending_stiffness=EI, torsional_stiffness=0.77 * EI, base_quaternion=ALONG_X)
    sol = cosserat.equilibrium(robot, config=cosserat.CosseratConfig(tol=1e-11))
    assert sol.converged.all(), sol.status
    x_ref, z_ref = self_weight_cantilever(beta)
    x, y, z = (sol.tip[0] / robot.length).tolist()
    assert abs(x - x_ref) < 1e-8 and abs(z - z_ref) < 1e-8 and abs(y) < 1e-12


def test_rk4_step_count_is_converged():
    """Halving the step changes the result ~16× less (4th order); the default is far below 1e-6 L."""
    robot = tc.Robot(weight_per_length=0.004, bending_stiffness=2e5, torsional_stiffness=1.5e5, base_quaternion=ALONG_X)
    tips = []
    for steps in (4, 8, 16, 32):
        cfg = cosserat.CosseratConfig(steps=steps, segments=4, tol=1e-12)
        sol = cosserat.equilibrium(robot, config=cfg)
        assert sol.converged.all()
        tips.append(sol.tip[0])
    d = [(tips[i] - tips[i + 1]).norm().item() for i in range(3)]
    assert 12 < d[0] / d[1] < 20 and 12 < d[1] / d[2] < 20, d
    assert d[2] < 1e-7 * robot.length  # 64 vs 128 steps in all (the default has min_steps = 256)


@pytest.mark.parametrize("robot", [WEIGHTLESS, STIFF], ids=["weightless", "heavy-stiff"])
def test_vc_converges_to_the_cosserat_rod_like_n_squared(robot):
    targets = [[600.0, 0.0, -500.0], [500.0, 300.0, -400.0]] if robot is WEIGHTLESS else TAUT
    ref = cosserat.solve(robot, targets, n_elements=40)
    assert ref.converged.all()
    f_err, p_err = [], []
    for n in (10, 20, 40):
        vc = tc.solve(robot, targets, n_elements=n)
        assert vc.converged.all()
        f_err.append((vc.tip_force - ref.tip_force).norm(dim=-1).max().item())
        sub = ref.positions[:, :: 40 // n]  # Cosserat sampled at the VC nodes
        p_err.append((vc.positions - sub).norm(dim=-1).max().item())
    for e in (f_err, p_err):
        assert 3.3 < e[0] / e[1] < 4.7 and 3.3 < e[1] / e[2] < 4.7, e
    assert p_err[-1] < 1e-3 * robot.length


def test_batch_isolation_infeasible_target_and_float32():
    targets = torch.tensor([TAUT[0], [0.0, 0.0, -1500.0], TAUT[1]], dtype=F64)
    sol = cosserat.solve(STIFF, targets)
    assert sol.status.tolist() == [tc.Status.CONVERGED, tc.Status.INFEASIBLE, tc.Status.CONVERGED]
    assert sol.formulation == "cosserat"
    for f in ("positions", "quaternions", "tip_force", "residual", "tip_error", "curvature"):
        assert torch.isfinite(getattr(sol, f)).all(), f
    assert sol.positions.shape == (3, 21, 3) and sol.curvature.shape == (3, 20, 3)
    assert torch.allclose(sol.positions[:, 0], torch.zeros(3, 3, dtype=F64))
    alone = cosserat.solve(STIFF, targets[[0, 2]])
    assert torch.allclose(sol.positions[[0, 2]], alone.positions, atol=1e-9)
    assert torch.allclose(sol.tip_force[[0, 2]], alone.tip_force, atol=1e-12)
    # global balance: the base carries the tip force plus the weight, n(0) = F + w·L·g
    s32 = cosserat.solve(STIFF, torch.tensor(TAUT, dtype=torch.float32))
    assert s32.positions.dtype == torch.float32 and s32.converged.all()
    assert torch.allclose(s32.positions.double(), alone.positions, atol=0.05)
    assert torch.allclose(s32.tip_force.double(), alone.tip_force, atol=1e-3)


def test_forward_pure_moment_is_an_arc():
    robot = tc.Robot(weight_per_length=0.0, base_quaternion=(1, 0, 0, 0))
    k = 1e-3
    sol = cosserat.equilibrium(robot, tip_moment=[0.0, robot.EI * k, 0.0], init="straight")
    assert sol.converged.all()
    assert torch.allclose(sol.curvature[0, :, 1], torch.full((20,), k, dtype=F64), rtol=1e-9)
    x = (1 - math.cos(k * 1000.0)) / k
    assert torch.allclose(sol.tip[0], torch.tensor([x, 0.0, math.sin(k * 1000.0) / k], dtype=F64), atol=1e-8)


@pytest.mark.parametrize(
    "targets, exc, msg",
    [
        ([[1.0, 2.0]], ValueError, r"targets must have shape \(B, 3\), got \(1, 2\)"),
        ([[float("inf"), 0.0, -500.0]], ValueError, "finite"),
        (torch.zeros(2, 3, dtype=torch.int64), TypeError, "floating-point"),
    ],
)
def test_bad_input_raises(targets, exc, msg):
    with pytest.raises(exc, match=msg):
        cosserat.solve(STIFF, targets)


def test_bad_arguments():
    with pytest.raises(TypeError, match="CosseratConfig"):
        cosserat.solve(STIFF, TAUT, config=tc.LMConfig())
    with pytest.raises(ValueError, match="init must be"):
        cosserat.solve(STIFF, TAUT, init="catenary")
    with pytest.raises(ValueError, match="incompatible batch sizes"):
        cosserat.equilibrium(STIFF, tip_force=torch.zeros(2, 3, dtype=F64), tip_moment=torch.zeros(3, 3, dtype=F64))
    with pytest.raises(ValueError, match="segments"):
        cosserat.CosseratConfig(segments=0)


def test_progress_bar_on_stderr_only_when_asked(capsys):
    paper = tc.Robot.paper()
    stiff = dataclasses.replace(paper, bending_stiffness=paper.EI * 1e3, torsional_stiffness=paper.GJ * 1e3)
    P = [[300.0, 0.0, -900.0]]
    quiet = cosserat.solve(stiff, P, init="straight")
    assert capsys.readouterr().err == ""
    shown = cosserat.solve(stiff, P, init="straight", progress=True)
    err = capsys.readouterr().err
    assert "Cosserat (1 targets), stage 1/" in err and "LM iteration" in err
    assert torch.equal(shown.positions, quiet.positions)  # the bar changes nothing
    cosserat.solve(stiff, P, init="straight", progress=None)  # None: only on a terminal (pytest's is not)
    assert capsys.readouterr().err == ""
