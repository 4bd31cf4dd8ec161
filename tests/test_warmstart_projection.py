"""A predicted shape moved onto the free space (torchcont.warmstart.projection) and the contact set
that a learned start with obstacles carries."""

import dataclasses
import json

import pytest
import torch

import torchcont as tc
from torchcont import warmstart as ws
from torchcont.model import initial, rod
from torchcont.warmstart.projection import contact_set, penetration, project_free

torch.set_num_threads(1)
ROBOT = tc.Robot.paper()
DT = torch.float64
# the straight (hanging) shape runs through this one's axis: 70 mm deep after the inflation by d/2
ACROSS = tc.Cylinder((0.0, 0.0, -500.0), (0.0, 1.0, 0.0), 50.0, 300.0)


def straight(B=1, n=20):
    return initial.straight(ROBOT, B, n, DT, None)


def tip(q):
    n = q.shape[1] - 1
    return rod.positions(q, ROBOT.length / n, torch.tensor(ROBOT.base_position, dtype=DT))[:, -1]


def test_penetration_counts_nodes_and_segments():
    assert torch.allclose(penetration(ROBOT, straight(), [ACROSS]), torch.tensor([70.0], dtype=DT))
    # n = 10: nodes 100 mm apart at z = −400 and −500, 50 mm from the axis of a cylinder inflated to
    # 30 mm: no node is inside, the segment between them runs through the axis (30 mm deep)
    thin = tc.Cylinder((0.0, 0.0, -450.0), (0.0, 1.0, 0.0), 10.0, 300.0)
    assert torch.allclose(penetration(ROBOT, straight(n=10), [thin]), torch.tensor([30.0], dtype=DT))
    assert float(penetration(ROBOT, straight(), [])[0]) == 0.0


def test_projection_leaves_a_valid_free_shape():
    thin = tc.Cylinder((0.0, 0.0, -450.0), (0.0, 1.0, 0.0), 10.0, 300.0)
    for q, cyl in ((straight(), ACROSS), (straight(n=10), thin)):
        p = project_free(ROBOT, q, [cyl])
        assert float(penetration(ROBOT, p, [cyl])[0]) == 0.0  # nodes and segments outside
        assert torch.allclose(p.norm(dim=-1), torch.ones(1, q.shape[1], dtype=DT), atol=1e-14)
        assert torch.equal(p[:, 0], q[:, 0])  # the clamped base


def test_projection_holds_the_tip_at_the_target():
    # the cold solution of a target beside the cylinder touches it; a hanging-chain start cuts through
    P = torch.tensor([[250.0, 0.0, -850.0], [-300.0, 100.0, -800.0]], dtype=DT)
    q, _ = initial.catenary(ROBOT, P, 20)
    assert (penetration(ROBOT, q, [ACROSS]) > 1.0).all()
    p = project_free(ROBOT, q, [ACROSS], P)
    assert (penetration(ROBOT, p, [ACROSS]) == 0).all()
    assert float((tip(p) - P).norm(dim=-1).max()) < 0.1  # mm


def test_free_shapes_are_returned_unchanged():
    P = torch.tensor([[250.0, 0.0, -850.0], [0.0, 0.0, -990.0]], dtype=DT)
    q, _ = initial.catenary(ROBOT, P, 20)
    far = tc.Cylinder((0.0, 800.0, 0.0), (1.0, 0.0, 0.0), 50.0, 300.0)
    assert torch.equal(project_free(ROBOT, q, [far], P), q)
    assert torch.equal(project_free(ROBOT, q, None, P), q)
    # one sample inside, one free: only the first moves
    c = tc.Cylinders.from_obstacles([ACROSS], 2)
    c.mask[1] = False
    p = project_free(ROBOT, straight(2), c)
    assert torch.equal(p[1], straight(2)[1]) and not torch.equal(p[0], straight(2)[0])


def test_projection_errors():
    with pytest.raises(ValueError, match=r"quaternions must have shape \(B, n\+1, 4\)"):
        project_free(ROBOT, torch.ones(2, 21, 3, dtype=DT), [ACROSS])
    with pytest.raises(ValueError, match=r"targets must have shape \(1, 3\), got \(2, 3\)"):
        project_free(ROBOT, straight(), [ACROSS], torch.zeros(2, 3, dtype=DT))
    with pytest.raises(ValueError, match="margin_mm must be ≥ 0"):
        project_free(ROBOT, straight(), [ACROSS], margin_mm=-1.0)


def test_contact_set_shares_segment_forces():
    n = 10
    q = straight(n=n)
    thin = tc.Cylinder((0.0, 0.0, -450.0), (0.0, 1.0, 0.0), 10.0, 300.0)
    lam = torch.zeros(1, 1, 2 * n, dtype=DT)
    lam[0, 0, n + 4] = 2.0  # the segment between nodes 4 and 5, its closest point at t = 1/2
    lam[0, 0, 0] = 1.0  # node 1
    forces, contacts = contact_set(ROBOT, q, [thin], lam)
    assert torch.allclose(forces.norm(dim=-1)[0, [1, 4, 5]], torch.tensor([1.0, 1.0, 1.0], dtype=DT))
    assert torch.equal(forces[0, 4], forces[0, 5])  # shared (1 − t, t) = (1/2, 1/2), along one normal
    assert contacts[0, :, 0].nonzero().flatten().tolist() == [1, 4, 5]
    assert torch.equal(contact_set(ROBOT, q, [thin], torch.zeros_like(lam))[0], torch.zeros(1, n + 1, 3, dtype=DT))
    with pytest.raises(ValueError, match=r"multipliers must have shape \(1, 1, 20\)"):
        contact_set(ROBOT, q, [thin], torch.zeros(1, 2, 2 * n, dtype=DT))


def held_out_problems(B):
    """B targets with their own 0–3 cylinders, from the obstacle datasets' sampler (an unused seed)."""
    from torchcont.data.obstacles import ObstacleConfig, chunk_problems, to_cylinders

    ident = dict(
        seed=987_654,
        samples=B,
        chunk=B,
        n_elements=20,
        sampling=dict(kind="ball", margin=0.05, min_radius=0.0),
        obstacles=json.loads(json.dumps(dataclasses.asdict(ObstacleConfig(max_count=3)))),
    )
    P, obs, _ = chunk_problems(ROBOT, ident, 0)
    return P, to_cylinders(obs)


def test_learned_start_with_obstacles_carries_its_contact_set():
    P, cyl = held_out_problems(64)
    q, f, lam = ws.load_cached(ROBOT, 20, obstacles=3).predict(P, cyl)
    assert ws.learned_contact_start(ROBOT, P, 20, cyl).contact_multipliers.shape == (64, 0, 40)  # the default
    start = ws.learned_contact_start(ROBOT, P, 20, cyl, multipliers=True)
    assert torch.equal(start.quaternions, q) and torch.equal(start.contact_multipliers, lam)
    # the contact set as a Solution reports it: node forces and contacts where the multipliers push
    assert bool(start.contacts.any()) and torch.equal(start.contacts.any(1), lam.gt(0).any(2))
    assert torch.equal(start.contact_forces, contact_set(ROBOT, q, cyl, lam)[0])
    assert torch.allclose(start.penetration, penetration(ROBOT, q, cyl))
    assert (start.penetration > 1.0).any()  # the network's shapes cut into the cylinders


def test_projected_learned_start_is_free_with_its_tip_on_the_target():
    P, cyl = held_out_problems(64)
    raw = ws.learned_contact_start(ROBOT, P, 20, cyl, multipliers=True)
    start = ws.learned_contact_start(ROBOT, P, 20, cyl, multipliers=True, project=True)
    assert float(start.penetration.max()) <= 0.01  # mm, the solver's tolerance
    assert torch.allclose(penetration(ROBOT, start.quaternions, cyl), start.penetration)
    # only the shapes that cut into a cylinder move, and those keep their tip on the target
    moved = (start.quaternions != raw.quaternions).any(2).any(1)
    assert torch.equal(moved, raw.penetration > 0)
    assert float((start.positions[moved, -1] - P[moved]).norm(dim=-1).median()) < 0.1  # mm
    assert torch.equal(start.contact_multipliers, raw.contact_multipliers)
    sol = tc.solve(ROBOT, P, 20, obstacles=cyl, init=start)
    assert float(sol.converged.double().mean()) >= 0.95
