import pytest
import torch

from torchcont.solver import backends as _backends

BACKENDS = {"torch": _backends.TORCH, "compiled": _backends.COMPILED}
# the torch backend of a test that takes minutes there (the CPU runs it per batch; CUDA's path)
SLOW_ON_TORCH = ["compiled", pytest.param("torch", marks=pytest.mark.slow)]


@pytest.fixture(autouse=True, scope="session")
def _sb3_logs_in_pytest_tmp(tmp_path_factory):
    """stable-baselines3's default logger makes a folder SB3-<time> in the system temp dir on every
    ``learn`` call; keep those under pytest's own temp dir."""
    mp = pytest.MonkeyPatch()
    mp.setenv("SB3_LOGDIR", str(tmp_path_factory.mktemp("sb3")))
    yield
    mp.undo()


def pytest_collection_modifyitems(config, items):
    """``slow`` tests are not in the default set (pyproject's marker): ``-m slow`` runs them."""
    if config.getoption("-m"):
        return
    skip = pytest.mark.skip(reason="slow: run with -m slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="module", params=["torch", "compiled"])
def backend(request) -> str:
    """The solver backend of a core test, which then runs on both on the CPU: "torch" (the batched
    loops that CUDA runs) and "compiled" (numba). ``BACKENDS[backend]`` gives its loops."""
    return request.param


def random_quaternions(B: int, n: int, seed: int = 0, spread: float = 0.4) -> torch.Tensor:
    """(B, n+1, 4) unit quaternions of a smooth random shape (neighbours close)."""
    from torchcont.model import quaternion as quat

    g = torch.Generator().manual_seed(seed)
    steps = spread * torch.randn(B, n + 1, 3, generator=g, dtype=torch.float64)
    q = quat.exp_map(steps[:, :1] * 3)
    out = [q[:, 0]]
    for i in range(1, n + 1):
        out.append(quat.multiply(out[-1], quat.exp_map(steps[:, i])))
    return torch.stack(out, dim=1)


@pytest.fixture
def rq():
    return random_quaternions
