"""Cylinder geometry: signed distance, normals, closest points, validation, presets."""

import math

import numpy as np
import pytest
import torch

import torchcont as tc
from torchcont.model.obstacles import Cylinders, as_cylinders, closest_on_segments, signed_distance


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


def test_cylinder_accepts_numpy_and_0d_torch_scalars():
    ref = tc.Cylinder((0.0, 0.0, -400.0), (1.0, 0.0, 0.0), 5.0, length=7.0)
    for radius, length in (
        (np.float32(5), np.float64(7)),
        (torch.tensor(5.0), torch.tensor(7.0, dtype=torch.float64)),
        (np.int64(5), torch.tensor(7)),
        (np.array(5.0), 7),
    ):
        cyl = tc.Cylinder(np.array([0, 0, -400]), torch.tensor([1.0, 0.0, 0.0]), radius, length=length)
        assert cyl == ref and type(cyl.radius) is float and type(cyl.length) is float
        assert all(type(c) is float for c in cyl.point + cyl.direction)


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(point="123"), "point must be 3 numbers"),  # was: accepted as (1, 2, 3)
        (dict(point=("0", "0", "1")), "point must be 3 numbers"),
        (dict(direction=torch.zeros(3, 1)), "direction must be 3 numbers"),
        (dict(radius=torch.tensor([5.0])), "radius must be a finite number > 0"),
        (dict(radius=True), "radius must be a finite number > 0"),
        (dict(radius=np.float32("nan")), "radius must be a finite number > 0"),
        (dict(length=torch.tensor(-1.0)), "length must be None"),
    ],
)
def test_cylinder_rejects_what_is_not_a_number(kw, msg):
    args = dict(point=(0.0, 0.0, 0.0), direction=(1.0, 0.0, 0.0), radius=1.0) | kw
    with pytest.raises(ValueError, match=msg):
        tc.Cylinder(**args)


def test_cylinders_refuse_integer_tensors_and_convert_arrays():
    """Integer tensors are a TypeError, as for the targets of tc.solve; arrays become float tensors."""
    point, direction = torch.zeros(1, 1, 3, dtype=torch.float64), torch.tensor([[[1.0, 0.0, 0.0]]], dtype=torch.float64)
    radius = torch.ones(1, 1, dtype=torch.float64)
    for args, name in (
        ((point, direction, torch.ones(1, 1, dtype=torch.long)), "radius"),  # was: RuntimeError (overflow)
        ((point.long(), direction, radius), "point"),
        ((point, direction, radius, torch.ones(1, 1, dtype=torch.int32)), "length"),
        ((point, direction.half(), radius), "direction"),
    ):
        with pytest.raises(TypeError, match=f"Cylinders {name} must be a float32 or float64 tensor"):
            Cylinders.from_tensors(*args)
    with pytest.raises(TypeError, match="Cylinders point has dtype torch.float32 but radius has torch.float64"):
        Cylinders.from_tensors(point.float(), direction, radius)
    with pytest.raises(TypeError, match="Cylinders radius must be a tensor, got ndarray"):
        Cylinders(point, direction, np.ones((1, 1)), radius, torch.ones(1, 1, dtype=torch.bool))
    with pytest.raises(TypeError, match="Cylinders point must be a tensor or an array of numbers"):
        Cylinders.from_tensors("abc", direction, radius)
    c = Cylinders.from_tensors(np.zeros((1, 1, 3)), np.full((1, 1, 3), 2.0), np.ones((1, 1)), np.full((1, 1), 4.0))
    assert c.point.dtype == c.radius.dtype == c.half_length.dtype == torch.float64 and c.mask.dtype == torch.bool
    assert torch.allclose(c.direction, torch.full((1, 1, 3), 3**-0.5, dtype=torch.float64))
    assert float(c.half_length) == 2.0
    c32 = Cylinders.from_tensors(np.zeros((1, 1, 3)), direction.float(), [[1.0]], mask=np.ones((1, 1), dtype=bool))
    assert c32.point.dtype == c32.radius.dtype == torch.float32  # arrays follow the tensors' dtype


def test_huge_directions_normalise_without_overflow():
    """‖(1e200, 1e200, 0)‖ overflows to inf: the direction used to become (0, 0, 0)."""
    cyl = tc.Cylinder((0.0, 0.0, -400.0), (1e200, 1e200, 0.0), 70.0)
    assert cyl.direction == pytest.approx((0.5**0.5, 0.5**0.5, 0.0), abs=1e-15)
    assert math.isfinite(sum(cyl.direction)) and abs(math.hypot(*cyl.direction) - 1.0) < 1e-15
    tiny = tc.Cylinder((0.0, 0.0, 0.0), (3e-8, 4e-8, 0.0), 1.0)
    assert tiny.direction == pytest.approx((0.6, 0.8, 0.0), abs=1e-15)
    for dtype, big in ((torch.float64, 1e200), (torch.float64, 1.7e308), (torch.float32, 1e30)):
        d = torch.tensor([[[big, big, big], [0.0, -big, 0.0]]], dtype=dtype)
        c = Cylinders.from_tensors(torch.zeros(1, 2, 3, dtype=dtype), d, torch.ones(1, 2, dtype=dtype))
        ref = torch.tensor([[[3**-0.5] * 3, [0.0, -1.0, 0.0]]], dtype=dtype)
        assert torch.isfinite(c.direction).all() and torch.allclose(
            c.direction, ref, rtol=0, atol=4 * torch.finfo(dtype).eps
        )
    # absent slots keep what they hold, and the gradient of the present ones stays finite
    d = torch.tensor([[[2.0, 0.0, 0.0], [math.nan, 0.0, 0.0]]], dtype=torch.float64, requires_grad=True)
    mask = torch.tensor([[True, False]])
    c = Cylinders.from_tensors(
        torch.zeros(1, 2, 3, dtype=torch.float64), d, torch.ones(1, 2, dtype=torch.float64), mask=mask
    )
    assert c.direction[0, 0].detach().tolist() == [1.0, 0.0, 0.0] and math.isnan(c.direction[0, 1, 0])
    (g,) = torch.autograd.grad(c.direction[0, 0, 1], d)
    assert torch.isfinite(g[0, 0]).all() and g[0, 0, 1] == 0.5


def _raw_surface(p, a, r, h, count=400):
    """Points of a finite cylinder's surface (mantle, caps and the rim circles), (M, 3) numpy."""
    a = np.asarray(a) / np.linalg.norm(a)
    u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(a, u)
    th = np.linspace(0, 2 * np.pi, count, endpoint=False)
    ring = np.cos(th)[:, None] * u + np.sin(th)[:, None] * w  # (count, 3)
    s = np.linspace(-h, h, count)
    mantle = (r * ring[:, None, :] + s[None, :, None] * a).reshape(-1, 3)
    rr = np.linspace(0, r, count // 2)
    caps = [(rr[None, :, None] * ring[:, None, :] + sg * h * a).reshape(-1, 3) for sg in (-1.0, 1.0)]
    return np.asarray(p) + np.concatenate([mantle, *caps])


def test_the_minkowski_inflation_is_the_distance_to_the_raw_cylinder_less_the_robot_radius():
    """Cylinders.scaled inflates a finite cylinder by the ball of radius d/2: φ = dist(raw) − d/2 at
    points near the rim, the caps and the mantle (brute force over sampled surface points), the
    normal is φ's gradient there, and torch and numba agree on φ, normals and closest points."""
    from torchcont.compiled import geometry as cg

    p, a, r, length, inflate = (1.0, -2.0, 0.5), (0.3, 1.0, -0.4), 6.0, 10.0, 2.5
    raw = cyl_batch([tc.Cylinder(p, a, r, length=length)])
    c = raw.scaled(torch.zeros(3, dtype=torch.float64), 1.0, inflate)
    assert float(c.radius[0, 0]) == r + inflate and float(c.half_length[0, 0]) == length / 2 + inflate
    A, P = raw.direction[0, 0].numpy(), np.asarray(p)
    u = np.cross(A, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    g = np.random.default_rng(0)
    pts = []
    for _ in range(120):  # around the rim, off the caps, off the mantle; outside the raw cylinder
        kind = g.integers(3)
        ang = g.uniform(-np.pi, np.pi)
        e = np.cos(ang) * u + np.sin(ang) * np.cross(A, u)
        sg = g.choice([-1.0, 1.0])
        if kind == 0:
            d, beta = g.uniform(0.5, 4.0), g.uniform(0.05, np.pi / 2 - 0.05)
            x = P + (r + d * np.cos(beta)) * e + sg * (length / 2 + d * np.sin(beta)) * A
        elif kind == 1:
            x = P + g.uniform(0, r - 0.3) * e + sg * (length / 2 + g.uniform(0.5, 4.0)) * A
        else:
            x = P + (r + g.uniform(0.5, 4.0)) * e + g.uniform(-length / 2 + 0.3, length / 2 - 0.3) * A
        pts.append(x)
    X = np.asarray(pts)
    surf = _raw_surface(p, A, r, length / 2, count=600)
    brute = np.sqrt(((X[:, None, :] - surf[None]) ** 2).sum(-1)).min(1) - inflate
    x = torch.from_numpy(X)[None]
    phi, normal = signed_distance(c, x)
    assert np.abs(phi[0, 0].numpy() - brute).max() < 2e-3  # the sampling's spacing, ≈ 0.06 mm
    assert np.abs(phi[0, 0].numpy() - brute).max() < 0.1 * inflate  # a sharp rim would be off by ~d/2 here
    eps = 1e-6
    for i in range(3):
        dx = torch.zeros(3, dtype=torch.float64)
        dx[i] = eps
        fd = (signed_distance(c, x + dx)[0] - signed_distance(c, x - dx)[0]) / (2 * eps)
        torch.testing.assert_close(fd[0, 0], normal[0, 0, :, i], rtol=0, atol=1e-6)
    # numba: the same φ and normals, and the closest points of segments through the rim region
    Pc, Ac = c.point[0, 0].numpy(), c.direction[0, 0].numpy()
    R, H, Q = float(c.radius[0, 0]), float(c.half_length[0, 0]), float(c.rounding[0, 0])
    nrm = np.empty(3)
    for i in range(len(X)):
        got = cg.signed_distance_point(Pc, Ac, R, H, Q, True, X[i], nrm)
        assert abs(got - float(phi[0, 0, i])) < 1e-12 and np.abs(nrm - normal[0, 0, i].numpy()).max() < 1e-12
    a_ = torch.from_numpy(X[None, :60] + 2.0 * g.standard_normal((1, 60, 3)))
    b_ = torch.from_numpy(X[None, 60:] + 2.0 * g.standard_normal((1, 60, 3)))
    t = closest_on_segments(c, a_, b_)
    ts = torch.linspace(0, 1, 4001, dtype=torch.float64)
    dense = a_[0, :, None] + ts[:, None] * (b_ - a_)[0, :, None]
    phi_dense = signed_distance(c, dense.reshape(1, -1, 3))[0].reshape(60, 4001).amin(-1)
    xt = a_[0] + t[0, 0, :, None] * (b_ - a_)[0]
    assert (signed_distance(c, xt[None])[0][0, 0] <= phi_dense + 1e-7).all()
    va, ab = np.empty(3), np.empty(3)
    for i in range(60):
        tn = cg.closest_t(Pc, Ac, R, H, Q, a_[0, i].numpy(), b_[0, i].numpy(), 30, 0.0, False, va, ab)
        assert abs(tn - float(t[0, 0, i])) < 1e-12


def test_an_infinite_cylinder_is_unchanged_by_the_rounding():
    """An infinite cylinder inflated by scaled() (rounding d/2) gives bit-identical φ, normals and
    closest points to the radius-only inflation (rounding 0, the inflation before the Minkowski sum)."""
    g = torch.Generator().manual_seed(4)
    raw = cyl_batch([tc.Cylinder((10.0, -5.0, 3.0), (1.0, 2.0, -0.5), 7.0), tc.Cylinder((0, 0, 0), (0, 0, 1), 3.0)])
    origin = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    new = raw.scaled(origin, 40.0, 2.5)
    old = Cylinders._derived((raw.point - origin) / 40.0, raw.direction, (raw.radius + 2.5) / 40.0,
                             raw.half_length / 40.0, raw.mask)  # fmt: skip
    assert float(new.rounding.min()) > 0 and float(old.rounding.max()) == 0
    x = torch.randn(1, 300, 3, generator=g, dtype=torch.float64)
    for got, want in zip(signed_distance(new, x), signed_distance(old, x), strict=True):
        assert torch.equal(got, want)
    b = x + 0.5 * torch.randn(1, 300, 3, generator=g, dtype=torch.float64)
    assert torch.equal(closest_on_segments(new, x, b), closest_on_segments(old, x, b))


def test_cylinders_rounding_is_validated():
    c = cyl_batch([tc.Cylinder((0, 0, 0), (0, 0, 1), 3.0, length=4.0)])
    with pytest.raises(ValueError, match="rounding must not exceed"):
        Cylinders(c.point, c.direction, c.radius, c.half_length, c.mask, torch.full_like(c.radius, 2.5))
    with pytest.raises(ValueError, match="rounding must be finite and >= 0"):
        Cylinders(c.point, c.direction, c.radius, c.half_length, c.mask, torch.full_like(c.radius, -1.0))
    with pytest.raises(TypeError, match="rounding must be a float32 or float64"):
        Cylinders(c.point, c.direction, c.radius, c.half_length, c.mask, torch.zeros(1, 1, dtype=torch.int64))
    assert float(c.index(slice(0, 1)).rounding) == 0.0 and c.expand(1).rounding.shape == (1, 1)
