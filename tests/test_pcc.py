"""PCC baseline (model 2): closed-form arcs, the VC model under a pure tip moment, minimum-energy IK."""

import dataclasses
import math

import pytest
import torch
from references import arc_under_end_moment

import torchcont as tc
from torchcont.baselines import cosserat, pcc

F64 = torch.float64
# tangent along +x, body x along −z: curvature about body y bends the arc towards −z
ALONG_X = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)
WEIGHTLESS = tc.Robot(weight_per_length=0.0, base_quaternion=ALONG_X)


def equal_curvatures(robot, kappa_y, B=1, dtype=F64):
    k = torch.zeros(B, robot.n_sections, 2, dtype=dtype)
    k[..., 1] = kappa_y
    return k


@pytest.mark.parametrize("kappa", [1e-3, 3e-3, 6e-3])
def test_kinematics_equal_a_closed_form_arc(kappa):
    n = 20
    sol = pcc.forward(WEIGHTLESS, equal_curvatures(WEIGHTLESS, kappa), n_elements=n)
    for i in range(n + 1):
        x, z = arc_under_end_moment(kappa, i * WEIGHTLESS.length / n)
        assert torch.allclose(sol.positions[0, i], torch.tensor([x, 0.0, z], dtype=F64), atol=1e-9), i
    # the frames turn by κ·s about the body y axis: tangent (cos κs, 0, −sin κs)
    s = torch.arange(n + 1, dtype=F64) * WEIGHTLESS.length / n
    t = tc.model.quaternion.rotation_matrix(sol.quaternions[0])[..., :, 2]
    ref = torch.stack((torch.cos(kappa * s), torch.zeros_like(s), -torch.sin(kappa * s)), -1)
    assert torch.allclose(t, ref, atol=1e-12)
    assert torch.allclose(sol.curvature[0, :, 1], torch.full((n,), kappa, dtype=F64), rtol=1e-12)


def test_straight_sections_have_exact_values_and_finite_gradients():
    robot = tc.Robot(base_quaternion=(1, 0, 0, 0))
    k = torch.zeros(1, 10, 2, dtype=F64, requires_grad=True)
    pos, _ = pcc.configuration(robot, k, 20)
    assert pos[0, -1].tolist() == [0.0, 0.0, 1000.0]
    (gx,) = torch.autograd.grad(pos[0, -1, 0], k)
    # small bend of section j moves the tip by ∫_j (L − s) ds·κ_y along x (linear beam kinematics)
    ell = 100.0
    expected = torch.tensor([ell * (1000.0 - (j + 0.5) * ell) for j in range(10)], dtype=F64)
    assert torch.isfinite(gx).all()
    assert torch.allclose(gx[0, :, 1], expected, rtol=1e-12)
    assert torch.allclose(gx[0, :, 0], torch.zeros(10, dtype=F64), atol=1e-9)


def test_arc_functions_are_smooth_across_the_series_switch():
    t = torch.tensor([0.25 * (1 - 1e-12), 0.25 * (1 + 1e-12)], dtype=F64)  # series | closed form
    r = t.sqrt()
    closed = (torch.sin(r) / r, 2 * torch.sin(r / 2) ** 2 / t, (r - torch.sin(r)) / r**3)
    for f, ref in zip(pcc.arc_functions(t), closed, strict=True):
        assert torch.allclose(f, ref, rtol=1e-13, atol=0), (f, ref)
    th = torch.tensor([0.0, 1e-4, 0.3, 2.0], dtype=F64)
    A, B, C = pcc.arc_functions(th * th)
    safe = th.clamp_min(1e-300)
    assert torch.allclose(A[1:], (torch.sin(th) / safe)[1:], rtol=1e-14)
    assert torch.allclose(B[2:], ((1 - torch.cos(th)) / safe**2)[2:], rtol=1e-12)
    assert torch.allclose(C[2:], ((th - torch.sin(th)) / safe**3)[2:], rtol=1e-9)
    assert (A[0], B[0], C[0]) == (1.0, 0.5, 1.0 / 6.0)

    def tip(k):
        return pcc.arc(k, 100.0)[1]

    for k0 in ([0.0, 0.0], [1e-6, -2e-6], [3e-3, 1e-3]):
        k = torch.tensor(k0, dtype=F64, requires_grad=True)
        assert torch.autograd.gradcheck(tip, (k,))


def test_vc_under_a_pure_tip_moment_is_the_pcc_arc():
    """Weightless rod, pure tip moment M = EI·κ: both models give an arc of constant curvature.

    VC's curvature is uniform along the rod to 1e-9 (a discrete arc) and planar, but its chord-based
    measure ω = (2/l)·vec(q̄_{i−1} ⊗ q_i) differs from the arc's κ by O((κl)²); PCC is the exact arc.
    So the curvatures and the node positions agree up to VC's discretisation error, falling like n⁻².
    """
    kappa = 2e-3
    moment = [0.0, WEIGHTLESS.EI * kappa, 0.0]
    pos_err, curv_err = [], []
    for n in (10, 20, 40):
        vc = tc.equilibrium(WEIGHTLESS, tip_moment=moment, n_elements=n)
        assert vc.converged.all()
        w = vc.curvature[0, :, 1]
        assert torch.allclose(w, w.mean().expand(n), rtol=1e-9)  # uniform: an arc
        assert vc.curvature[0, :, [0, 2]].abs().max() < 1e-12  # planar, untwisted
        arc = pcc.forward(WEIGHTLESS, equal_curvatures(WEIGHTLESS, kappa), n_elements=n)
        curv_err.append(abs(w.mean().item() / kappa - 1.0))
        pos_err.append((vc.positions - arc.positions).norm(dim=-1).max().item())
    for e in (pos_err, curv_err):
        assert 3.5 < e[0] / e[1] < 4.5 and 3.5 < e[1] / e[2] < 4.5, e
    assert pos_err[1] < 5e-3 * WEIGHTLESS.length and curv_err[1] < 2e-3


def test_inverse_reaches_a_target_on_the_arc_with_less_energy_than_the_arc():
    kappa = 2e-3
    arc = pcc.forward(WEIGHTLESS, equal_curvatures(WEIGHTLESS, kappa))
    sol = pcc.solve(WEIGHTLESS, arc.tip)
    assert sol.converged.all() and sol.tip_error.item() < 1e-8
    k = sol.curvature[:, ::2, :2]  # n = 20, two elements per section
    e_min = pcc.energy(WEIGHTLESS, k)
    e_arc = pcc.energy(WEIGHTLESS, equal_curvatures(WEIGHTLESS, kappa))
    # the free tip moment lets the minimum put less curvature near the tip: not the equal arc
    assert e_min.item() < 0.9 * e_arc.item()
    assert abs(k[0, -1, 1]) < 0.3 * abs(k[0, 0, 1])
    # KKT: the tip force is the multiplier; the bending moment at the base balances it
    assert sol.tip_force.norm() > 0


@pytest.mark.parametrize("gravity", [False, True])
def test_tip_force_is_the_derivative_of_the_minimum_energy(gravity):
    """Envelope theorem: dE*/dP = −μ = tip_force (central differences of the minimum energy)."""
    robot = dataclasses.replace(tc.Robot.paper(), bending_stiffness=2e4)
    cfg = pcc.PCCConfig(gravity=gravity)
    P = torch.tensor([[250.0, -100.0, -850.0]], dtype=F64)
    sol = pcc.solve(robot, P, config=cfg)
    assert sol.converged.all()
    h = 1e-2
    shifts = torch.cat((torch.eye(3, dtype=F64), -torch.eye(3, dtype=F64))) * h  # ±h along x, y, z
    near = pcc.solve(robot, P + shifts, config=cfg, init=sol.curvature[:, ::2, :2].expand(6, -1, -1))
    assert near.converged.all()
    e = pcc.energy(robot, near.curvature[:, ::2, :2], gravity=gravity)
    grad = (e[:3] - e[3:]) / (2 * h)
    assert torch.allclose(sol.tip_force[0], grad, rtol=1e-5, atol=1e-8)


def test_pcc_converges_to_the_cosserat_rod_like_sections_squared():
    """Weightless: minimum-energy PCC is a Ritz discretisation of the elastica with a tip force."""
    robot = tc.Robot(weight_per_length=0.0)
    P = torch.tensor([[400.0, 0.0, -700.0], [-300.0, 300.0, -600.0]], dtype=F64)
    ref = cosserat.solve(robot, P, n_elements=40)
    assert ref.converged.all()
    errs = []
    for m in (10, 20, 40):
        sol = pcc.solve(dataclasses.replace(robot, n_sections=m), P, n_elements=40)
        assert sol.converged.all()
        errs.append((sol.positions - ref.positions).norm(dim=-1).max().item())
        assert torch.allclose(sol.tip_force, ref.tip_force, atol=2e-5 * (10 / m) ** 2)
    assert 3.5 < errs[0] / errs[1] < 4.5 and 3.5 < errs[1] / errs[2] < 4.5, errs


def test_batch_isolation_infeasible_target_and_float32():
    robot = tc.Robot.paper()
    good = [[300.0, 0.0, -800.0], [-200.0, 350.0, -600.0]]
    targets = torch.tensor([good[0], [0.0, 0.0, -1500.0], good[1], [2000.0, 0.0, 0.0]], dtype=F64)
    sol = pcc.solve(robot, targets)
    assert sol.status.tolist() == [tc.Status.CONVERGED, tc.Status.INFEASIBLE, tc.Status.CONVERGED, tc.Status.INFEASIBLE]
    assert sol.formulation == "pcc"
    for f in ("positions", "quaternions", "tip_force", "residual", "tip_error", "curvature"):
        assert torch.isfinite(getattr(sol, f)).all(), f
    alone = pcc.solve(robot, targets[[0, 2]])
    assert torch.allclose(sol.positions[[0, 2]], alone.positions, atol=1e-10)
    assert torch.equal(sol.iterations[[0, 2]], alone.iterations)
    assert sol.positions.shape == (4, 21, 3) and sol.quaternions.shape == (4, 21, 4)
    assert sol.contact_forces.shape == (4, 21, 3) and not sol.contact_forces.any()
    s32 = pcc.solve(robot, torch.tensor(good, dtype=torch.float32))
    assert s32.positions.dtype == torch.float32 and s32.converged.all()
    assert s32.tip_error.max() < 0.05
    assert torch.allclose(s32.positions.double(), alone.positions, atol=0.5)


@pytest.mark.parametrize(
    "targets, exc, msg",
    [
        ([[1.0, 2.0]], ValueError, r"targets must have shape \(B, 3\), got \(1, 2\)"),
        ([[float("nan"), 0.0, -500.0]], ValueError, "finite"),
        (torch.zeros(2, 3, dtype=torch.int64), TypeError, "floating-point"),
        (torch.zeros(0, 3, dtype=F64), ValueError, "at least one row"),
    ],
)
def test_bad_input_raises(targets, exc, msg):
    with pytest.raises(exc, match=msg):
        pcc.solve(tc.Robot.paper(), targets)


def test_bad_arguments():
    with pytest.raises(TypeError, match="PCCConfig"):
        pcc.solve(tc.Robot.paper(), [[0.0, 0.0, -900.0]], config=tc.LMConfig())
    with pytest.raises(ValueError, match="init must be"):
        pcc.solve(tc.Robot.paper(), [[0.0, 0.0, -900.0]], init="learned")
    with pytest.raises(ValueError, match=r"curvatures must have shape \(B, 10, 2\)"):
        pcc.forward(tc.Robot.paper(), torch.zeros(9, 2, dtype=F64))
    with pytest.raises(ValueError, match="max_iterations"):
        pcc.PCCConfig(max_iterations=-1)
