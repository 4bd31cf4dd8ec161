"""CUDA checks; skipped on machines without a GPU (benchmarks/gpu.sh runs them on a lent one)."""

import pytest
import torch

import torchcont as tc

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]


def test_solve_stays_on_the_device_and_matches_the_cpu():
    targets = torch.tensor([[300.0, 0.0, -800.0], [-200.0, 350.0, -600.0], [0.0, 0.0, -1500.0]], dtype=torch.float64)
    cpu = tc.solve(tc.Robot.paper(), targets)
    gpu = tc.solve(tc.Robot.paper(), targets.cuda())
    for field in ("positions", "quaternions", "tip_force", "status", "iterations", "residual"):
        assert getattr(gpu, field).device.type == "cuda", field
    assert torch.equal(gpu.status.cpu(), cpu.status)
    assert torch.allclose(gpu.positions.cpu(), cpu.positions, atol=1e-7)


def test_equilibrium_on_the_device():
    f = torch.tensor([[1.0, 0.0, -0.5]], dtype=torch.float64, device="cuda")
    sol = tc.equilibrium(tc.Robot.paper(), tip_force=f)
    assert sol.converged.all() and sol.positions.device.type == "cuda"


def test_device_mix_is_rejected():
    targets = torch.zeros(1, 3, dtype=torch.float64, device="cuda")
    with pytest.raises(ValueError, match="is on cpu but the other inputs are on cuda"):
        tc.solve(tc.Robot.paper(), targets, init=torch.ones(1, 21, 4, dtype=torch.float64))


def test_the_compiled_backend_is_refused_on_cuda_and_auto_runs_torch():
    targets = torch.tensor([[300.0, 0.0, -800.0]], dtype=torch.float64, device="cuda")
    with pytest.raises(ValueError, match="^backend='compiled' runs on the CPU.*got device cuda"):
        tc.solve(tc.Robot.paper(), targets, backend="compiled")
    sol = tc.solve(tc.Robot.paper(), targets, obstacles=[tc.Cylinder.preset("paper-e3.1")])  # auto: torch loops
    assert sol.positions.device.type == "cuda" and bool(sol.converged.all())
