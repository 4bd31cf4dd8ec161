"""Cylinder geometry: signed distance, normals, closest points, validation, presets."""

import math

import pytest
import torch

import torchcont as tc
from torchcont.obstacles import Cylinders, as_cylinders, closest_on_segments, signed_distance


def reference_phi(p, a, r, h, x):
    """Signed distance to a capped cylinder, written out per point (independent of the batched code)."""
    v = [x[i] - p[i] for i in range(3)]
    s = sum(v[i] * a[i] for i in range(3))
    rho = math.sqrt(max(sum((v[i] - s * a[i]) ** 2 for i in range(3)), 0.0))
    dr, da = rho - r, abs(s) - h
    if dr > 0 and da > 0:
        return math.hypot(dr, da)
    return max(dr, da)


def cyl_batch(cyls):
    return Cylinders.from_obstacles(cyls, batch=1, dtype=torch.float64)


def test_signed_distance_matches_reference_and_normal_is_its_gradient():
    g = torch.Generator().manual_seed(0)
    cyls = [
        tc.Cylinder((10.0, -5.0, 3.0), (1.0, 2.0, -0.5), 7.0),
        tc.Cylinder((0.0, 4.0, -2.0), (0.0, 0.3, 1.0), 5.0, length=12.0),
    ]
    c = cyl_batch(cyls)
    x = 15 * torch.randn(1, 200, 3, generator=g, dtype=torch.float64)
    phi, normal = signed_distance(c, x)
    for k, cy in enumerate(cyls):
        h = math.inf if cy.length is None else cy.length / 2
        ref = torch.tensor([reference_phi(cy.point, cy.direction, cy.radius, h, x[0, i].tolist()) for i in range(200)])
        assert torch.allclose(phi[0, k], ref.double(), atol=1e-12)
    # ∇φ by central differences
    eps = 1e-6
    for i in range(3):
        dx = torch.zeros(3, dtype=torch.float64)
        dx[i] = eps
        fd = (signed_distance(c, x + dx)[0] - signed_distance(c, x - dx)[0]) / (2 * eps)
        ok = fd.isfinite()
        assert torch.allclose(fd[ok], normal[..., i][ok], atol=1e-5)
    assert torch.allclose(normal.norm(dim=-1), torch.ones(1, 2, 200, dtype=torch.float64))


def test_closest_point_on_segments_matches_dense_sampling():
    g = torch.Generator().manual_seed(1)
    cyls = [
        tc.Cylinder((0.0, 0.0, 0.0), (0.2, 1.0, 0.1), 4.0),
        tc.Cylinder((1.0, 1.0, 0.0), (1, 0, 0), 3.0, length=6.0),
    ]
    c = cyl_batch(cyls)
    a = 10 * torch.randn(1, 50, 3, generator=g, dtype=torch.float64)
    b = a + 10 * torch.randn(1, 50, 3, generator=g, dtype=torch.float64)
    t = closest_on_segments(c, a, b)
    ts = torch.linspace(0, 1, 2001, dtype=torch.float64)
    pts = a[:, :, None] + ts[:, None] * (b - a)[:, :, None]  # (1, 50, 2001, 3)
    phi_dense = signed_distance(c, pts.reshape(1, -1, 3))[0].reshape(1, 2, 50, 2001).amin(-1)
    x = a[:, None] + t[..., None] * (b - a)[:, None]
    phi_t = torch.stack([signed_distance(c.index(slice(0, 1)), x[:, k])[0][:, k] for k in range(2)], 1)
    assert (phi_t <= phi_dense + 1e-6).all()


def test_closest_point_cutoff_is_exact_within_the_cutoff_and_farther_beyond():
    """cutoff: segments that come within the cutoff get the exact point (the dense minimum);
    the others may get another point, but φ there stays above the cutoff."""
    g = torch.Generator().manual_seed(2)
    c = cyl_batch([tc.Cylinder((0.0, 0.0, 0.0), (0.3, 0.2, 1.0), 3.0, length=8.0)])
    a = 8 * torch.randn(1, 400, 3, generator=g, dtype=torch.float64)
    b = a + 3 * torch.randn(1, 400, 3, generator=g, dtype=torch.float64)
    ts = torch.linspace(0, 1, 4001, dtype=torch.float64)
    pts = a[:, :, None] + ts[:, None] * (b - a)[:, :, None]
    phi_dense = signed_distance(c, pts.reshape(1, -1, 3))[0].reshape(400, 4001).amin(-1)
    cutoff = 3.0
    t = closest_on_segments(c, a, b, cutoff=cutoff)[0, 0]
    phi_t = signed_distance(c, (a + t[None, :, None] * (b - a)))[0][0, 0]
    near = phi_dense <= cutoff
    assert 20 < int(near.sum()) < 380  # both kinds occur
    assert (phi_t[near] <= phi_dense[near] + 1e-6).all()
    assert (phi_t[~near] > cutoff).all()
    assert torch.equal(t[near], closest_on_segments(c, a, b)[0, 0][near])


def test_cylinder_validation_and_presets():
    with pytest.raises(ValueError, match="direction must be non-zero"):
        tc.Cylinder((0, 0, 0), (0, 0, 0), 1.0)
    with pytest.raises(ValueError, match="radius must be"):
        tc.Cylinder((0, 0, 0), (1, 0, 0), -1.0)
    with pytest.raises(ValueError, match="3 finite numbers"):
        tc.Cylinder((0, float("nan"), 0), (1, 0, 0), 1.0)
    with pytest.raises(ValueError, match="length must be"):
        tc.Cylinder((0, 0, 0), (1, 0, 0), 1.0, length=0.0)
    with pytest.raises(ValueError, match="unknown obstacle preset"):
        tc.Cylinder.preset("paper-e4")
    e31, e32 = tc.Cylinder.preset("paper-e3.1"), tc.Cylinder.preset("paper-e3.2")
    # both axes satisfy the paper's equations ∓1.42y + z + 37.79 = 0 (cm) at every point
    for cyl, sign in ((e31, -1.0), (e32, 1.0)):
        for s in (-300.0, 0.0, 250.0):
            y, z = (cyl.point[i] / 10 + s * cyl.direction[i] / 10 for i in (1, 2))
            assert abs(sign * 1.42 * y + z + 37.79) < 1e-9
        assert cyl.radius == 70.0 and cyl.length is None
    with pytest.raises(TypeError, match="must be a torchcont.Cylinder"):
        as_cylinders([1.0], 1, torch.float64, torch.device("cpu"))
    with pytest.raises(ValueError, match="radius must be finite and > 0"):
        Cylinders.from_tensors(torch.zeros(1, 1, 3), torch.ones(1, 1, 3), torch.zeros(1, 1))
    with pytest.raises(ValueError, match="direction must be non-zero"):
        Cylinders.from_tensors(torch.zeros(1, 1, 3), torch.zeros(1, 1, 3), torch.ones(1, 1))
