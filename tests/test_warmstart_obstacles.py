"""The learned warm start with cylinder obstacles (torchcont.warmstart, obstacle slots): features,
multipliers, checkpoints, ``tc.solve(..., obstacles=..., init="learned")`` and the shipped network."""

import dataclasses
import json
import sys

import pytest
import torch

import torchcont as tc
from torchcont import warmstart as ws
from torchcont.model import rod
from torchcont.warmstart import checkpoints

torch.set_num_threads(1)
ROBOT = tc.Robot.paper()
F = len(ws.SLOT_FEATURES)
P = torch.tensor([[300.0, 0.0, -800.0], [-200.0, 300.0, -700.0], [100.0, 50.0, -900.0]], dtype=torch.float64)
# crosses the free (hanging) backbone of all three targets: their cold solutions touch it
BLOCK = tc.Cylinder((60.0, 0.0, -450.0), (0.0, 1.0, 0.0), 40.0, 400.0)
SIDE = tc.Cylinder((-400.0, -300.0, -300.0), (1.0, 1.0, 0.0), 30.0, 300.0)
FAR = tc.Cylinder((0.0, 800.0, 200.0), (0.0, 0.0, 1.0), 50.0, None)


def tiny(K=3, n=20, prior="catenary", seed=0, **kw):
    torch.manual_seed(seed)
    return ws.WarmStart(ROBOT, n, ws.WarmStartConfig(hidden=(16,), prior=prior, obstacle_slots=K, **kw))


def test_features_shape_masking_and_invariance():
    x, order, count = ws.obstacle_features(ROBOT, P, [BLOCK, SIDE], 3)
    assert x.shape == (3, 3 * F) and order.shape == (3, 3) and count == 2
    slots = x.reshape(3, 3, F)
    # the padding slot is all zeros and last; present slots carry mask 1, radius/L and length/L
    assert torch.equal(slots[:, 2], torch.zeros(3, F, dtype=torch.float64))
    assert (order[:, 2] == 2).all() and (slots[:, :2, -1] == 1).all()
    # the blocking cylinder is nearer the chord base → target than the side one: sorted first
    assert (order[:, 0] == 0).all()
    assert torch.allclose(slots[0, 0, :3], torch.tensor([0.06, 0.0, -0.45], dtype=torch.float64))
    assert torch.allclose(slots[0, 0, 9:11], torch.tensor([0.04, 0.4], dtype=torch.float64))
    # a·aᵀ of the unit axis: trace 1, and the same for −a
    assert torch.allclose(slots[:, :2, 3:6].sum(-1), torch.ones(3, 2, dtype=torch.float64))
    flipped = tc.Cylinder(SIDE.point, tuple(-c for c in SIDE.direction), SIDE.radius, SIDE.length)
    assert torch.allclose(ws.obstacle_features(ROBOT, P, [BLOCK, flipped], 3)[0], x, atol=1e-15)
    # the order the cylinders are given in does not matter (the slots are sorted)
    x2, order2, _ = ws.obstacle_features(ROBOT, P, [SIDE, BLOCK], 3)
    assert torch.equal(x2, x) and (order2[:, 0] == 1).all()
    # an infinite cylinder is the same whichever point of its axis is given
    moved = tc.Cylinder((0.0, 800.0, -700.0), (0.0, 0.0, 1.0), 50.0, None)
    a = ws.obstacle_features(ROBOT, P, [FAR], 2)[0]
    assert torch.allclose(ws.obstacle_features(ROBOT, P, [moved], 2)[0], a, atol=1e-12)
    assert torch.allclose(a[:, :3], torch.tensor([0.0, 0.8, 0.0], dtype=torch.float64).expand(3, 3))
    assert torch.allclose(a[:, 10], torch.full((3,), ws.LENGTH_CAP, dtype=torch.float64))  # saturated length
    # per-sample Cylinders with masked slots: the same features as the cylinders given alone
    c = tc.Cylinders.from_obstacles([BLOCK, SIDE, FAR], 3)
    c.mask[1, 1:] = False
    xc = ws.obstacle_features(ROBOT, P, c, 3)[0]
    assert torch.equal(xc[1], ws.obstacle_features(ROBOT, P[1:2], [BLOCK], 3)[0][0])
    assert torch.equal(xc[0], ws.obstacle_features(ROBOT, P[:1], [FAR, SIDE, BLOCK], 3)[0][0])
    with pytest.raises(ValueError, match="3 obstacle slots, got 4 cylinders"):
        ws.obstacle_features(ROBOT, P, [BLOCK, SIDE, FAR, BLOCK], 3)
    with pytest.raises(ValueError, match="no obstacle slots"):
        ws.WarmStart(ROBOT, 20, ws.WarmStartConfig(hidden=(4,))).inputs(P, [BLOCK])[0]
    assert tiny().inputs(P)[0].shape == (3, 3 + 3 * F)  # no obstacles: every slot empty


def test_backbone_features_locate_the_obstacle_on_the_hanging_chain(tmp_path):
    net = tiny(backbone_features=True)
    assert net.input_dim == 3 + 3 * F + 3 * 4 * 20 == len(ws.input_features(3, 20))
    x = net.inputs(P, [BLOCK, SIDE])[0]
    near = x[:, 3 + 3 * F :].reshape(3, 3, 20, 4)
    # an independent reference: the closed-form chain's nodes and their distance to the inflated cylinder
    q, _ = tc.model.initial.catenary(ROBOT, P, 20)
    nodes = rod.positions(q, 50.0, torch.zeros(3, dtype=torch.float64))[:, 1:]
    axis = torch.tensor(BLOCK.direction, dtype=torch.float64)
    v = nodes - torch.tensor(BLOCK.point, dtype=torch.float64)
    dr = (v - (v @ axis)[..., None] * axis).norm(dim=-1) - BLOCK.radius - 0.5 * ROBOT.diameter
    da = (v @ axis).abs() - 0.5 * BLOCK.length - 0.5 * ROBOT.diameter  # inflated: radius and caps
    # the 2-D box distance in (radial, axial): the signed distance to a finite cylinder
    phi = torch.hypot(dr.clamp_min(0), da.clamp_min(0)) + torch.maximum(dr, da).clamp_max(0)
    phi = phi / ROBOT.length
    assert torch.allclose(near[:, 0, :, 0], (ws.BACKBONE_BAND - phi).clamp_min(0), atol=1e-12)  # slot 0: BLOCK
    assert bool((near[:, 0, :, 0] > ws.BACKBONE_BAND).any(1)[[0, 2]].all())  # the chain passes through it
    assert torch.equal(near[:, 2], torch.zeros(3, 20, 4, dtype=torch.float64))  # the empty slot
    assert torch.equal(net.inputs(P, [SIDE, BLOCK])[0], x)  # order-free, as the slot features
    net.save(tmp_path / "warmstart_bb.pt")
    back = ws.WarmStart.load(tmp_path / "warmstart_bb.pt", ROBOT, 20, obstacle_slots=3)
    assert back.config.backbone_features and torch.equal(back.inputs(P, [BLOCK])[0], net.inputs(P, [BLOCK])[0])
    with pytest.raises(ValueError, match="needs obstacle_slots"):
        ws.WarmStartConfig(backbone_features=True)


def test_multipliers_are_non_negative_in_the_given_order():
    net = tiny(prior="none", seed=1)
    with torch.no_grad():
        net.net[-1].bias[3 * 20 + 3 :] += 6.0  # well above the floor
    q, f, lam = net.predict(P, [BLOCK, SIDE])
    assert q.shape == (3, 21, 4) and f.shape == (3, 3) and lam.shape == (3, 2, 40) and lam.dtype == torch.float64
    assert (lam > 0).all()
    # permuting the cylinders permutes their multipliers and changes nothing else
    q2, f2, lam2 = net.predict(P, [SIDE, BLOCK])
    assert torch.equal(q2, q) and torch.equal(f2, f) and torch.equal(lam2, lam.flip(1))
    # fresh network: (almost) no force, and below the floor exactly zero
    _, _, lam0 = tiny().predict(P, [BLOCK])
    assert lam0.shape == (3, 1, 40) and torch.equal(lam0, torch.zeros_like(lam0))
    st = ws.solution_start(ROBOT, *net.predict(P, [BLOCK]))
    assert isinstance(st, tc.Solution) and st.contact_multipliers.shape == (3, 1, 40)
    # forward(): increments, tip force and multipliers in the canonical slot order (K = 3 slots)
    delta, force, lam_k = net(net.inputs(P.float(), [BLOCK])[0])
    assert delta.shape == (3, 20, 3) and force.shape == (3, 3) and lam_k.shape == (3, 3, 40)


def test_save_load_round_trip_and_refusal_on_wrong_slots(tmp_path):
    net = tiny(K=2, n=6)
    path = tmp_path / "warmstart_k2.pt"
    net.save(path, {"obstacles": {"max_count": 2}})
    meta = json.loads((tmp_path / "warmstart_k2.pt.json").read_text())
    assert meta["obstacle_slots"] == 2 and meta["architecture"]["obstacle_slots"] == 2
    back = ws.WarmStart.load(path, ROBOT, 6, obstacle_slots=2)
    for a, b in zip(back.predict(P, [BLOCK, SIDE]), net.predict(P, [BLOCK, SIDE]), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="obstacle_slots=2 .*obstacle_slots=3 was asked"):
        ws.WarmStart.load(path, ROBOT, 6, obstacle_slots=3)
    with pytest.raises(ValueError, match="obstacle_slots=2 .*obstacle_slots=0 was asked"):
        ws.WarmStart.load(path, ROBOT, 6)  # a free-space load
    with pytest.raises(ValueError, match="n_elements=6, but n_elements=7"):
        ws.WarmStart.load(path, ROBOT, 7, obstacle_slots=2)
    # the search: one cylinder may use the K = 2 network (padded); three may not; free space not at all
    free = ws.WarmStart(ROBOT, 6, ws.WarmStartConfig(hidden=(4,)))
    free.save(tmp_path / "warmstart_free.pt")
    tiny(K=4, n=6).save(tmp_path / "warmstart_k4.pt")
    assert ws.find_checkpoint(ROBOT, 6, [tmp_path], obstacles=1) == path  # the fewest slots ≥ 1
    assert ws.find_checkpoint(ROBOT, 6, [tmp_path], obstacles=3) == tmp_path / "warmstart_k4.pt"
    assert ws.find_checkpoint(ROBOT, 6, [tmp_path]) == tmp_path / "warmstart_free.pt"
    with pytest.raises(ValueError, match="with ≥ 5 cylinder slots.*train_warmstart.py"):
        ws.find_checkpoint(ROBOT, 6, [tmp_path], obstacles=5)
    # a free-space checkpoint written before obstacle slots existed (no field) still loads
    blob = torch.load(tmp_path / "warmstart_free.pt", weights_only=True)
    old = json.loads(blob["metadata"])
    del old["architecture"]["obstacle_slots"], old["architecture"]["multiplier_floor"], old["obstacle_slots"]
    torch.save({"state_dict": blob["state_dict"], "metadata": json.dumps(old)}, tmp_path / "old.pt")
    assert ws.WarmStart.load(tmp_path / "old.pt", ROBOT, 6).obstacle_slots == 0


def _check_like_cold(sol, cold):
    tol = tc.LMConfig().contact.penetration_tol
    assert torch.equal(sol.converged, cold.converged) and bool(cold.converged.all())
    # as accurate as the cold solve (the contact method's own tolerance), at least 1e-6 mm
    assert float(sol.tip_error.max()) < max(1e-6, 2 * float(cold.tip_error.max()))
    assert float(sol.penetration.max()) <= tol + 1e-9
    # the same equilibrium as the cold solve, up to the contact loop's tolerances (gap and penetration
    # ≤ 1e-3 mm move this floppy robot's nodes by ~1e-2 mm; another equilibrium differs by tens of mm)
    assert float((sol.positions - cold.positions).norm(dim=-1).max()) < 0.05


@pytest.mark.parametrize("quality", ["fresh", "garbage"])
def test_init_learned_with_obstacles_converges_as_cold(tmp_path, monkeypatch, quality):
    """The answer does not depend on the network: from a fresh net (the catenary prior, no force) and a
    garbage one (random shape, several N on every contact candidate), as init= its start (shape and tip
    force; its contact set with the active-set finish) or init="learned", the cold solution."""
    if quality == "fresh":
        net = tiny()
    else:
        net = tiny(prior="none", seed=3)
        with torch.no_grad():
            net.net[-1].weight.mul_(30.0)
            net.net[-1].bias[3 * 20 + 3 :] = 1.0
    net.save(tmp_path / "warmstart_test_k3.pt")
    monkeypatch.setenv("TORCHCONT_CHECKPOINTS", str(tmp_path))
    cold = tc.solve(ROBOT, P, 20, obstacles=[BLOCK])
    assert bool(cold.contacts.flatten(1).any(1)[[0, 2]].all())  # the test exercises contact
    st = ws.solution_start(ROBOT, *net.predict(P, [BLOCK]))
    if quality == "garbage":
        lam = st.contact_multipliers
        assert (lam > 0).all() and float(lam.mean()) > 1.0  # force on every candidate, N
        tip = rod.positions(st.quaternions, 50.0, torch.zeros(3, dtype=torch.float64))[:, -1]
        assert float((tip - P).norm(dim=1).min()) > 50.0  # a bad start indeed
    _check_like_cold(tc.solve(ROBOT, P, 20, obstacles=[BLOCK], init="learned"), cold)
    _check_like_cold(
        tc.solve(ROBOT, P, 20, obstacles=[BLOCK], init=ws.learned_contact_start(ROBOT, P, 20, [BLOCK])), cold
    )
    with_set = ws.solution_start(ROBOT, *net.predict(P, [BLOCK]))
    _check_like_cold(tc.solve(ROBOT, P, 20, obstacles=[BLOCK], init=with_set, config=LEARNED), cold)
    # per-sample obstacles (a Cylinders), with a masked slot
    c = tc.Cylinders.from_obstacles([BLOCK, SIDE], 3)
    c.mask[1, 1] = False
    start = ws.learned_contact_start(ROBOT, P, 20, c)
    _check_like_cold(tc.solve(ROBOT, P, 20, obstacles=c, init=start), tc.solve(ROBOT, P, 20, obstacles=c))


def test_init_learned_with_a_general_network_is_the_default_start(tmp_path, monkeypatch):
    """issue #24: with per-sample cylinders (no scene network) init="learned" solves from the default
    start, bit for bit and chunked or not (the general network's starts measured slower); the network's
    start stays available as init=learned_contact_start(...), and a scene network's start is used."""
    net = tiny(seed=2)
    net.save(tmp_path / "warmstart_test_k3.pt")
    e31 = tc.Cylinder.preset("paper-e3.1")
    tiny(K=1, seed=1).save(tmp_path / "warmstart_scene.pt", {"scene": {"key": ws.scene_key([e31])}})
    monkeypatch.setenv("TORCHCONT_CHECKPOINTS", str(tmp_path))
    c = tc.Cylinders.from_obstacles([BLOCK, SIDE], 3)
    c.mask[1, 1] = False
    assert ws.learned_solve_start(ROBOT, P, 20, c) is None and ws.learned_solve_start(ROBOT, P, 20, [BLOCK]) is None
    scene = ws.learned_solve_start(ROBOT, P, 20, [e31])
    assert scene is not None and scene.contact_multipliers.shape == (3, 1, 40)
    default = tc.solve(ROBOT, P, 20, obstacles=c)
    network = tc.solve(ROBOT, P, 20, obstacles=c, init=ws.learned_contact_start(ROBOT, P, 20, c))
    assert not torch.equal(network.iterations, default.iterations)  # the network's start is another start
    from torchcont.solver import api

    for chunk in (0, 40):
        monkeypatch.setattr(api, "MIN_CHUNK", 2 if chunk else api.MIN_CHUNK)
        learned = tc.solve(ROBOT, P, 20, obstacles=c, init="learned", cpu_chunk=chunk)
        for field in ("quaternions", "iterations", "status", "contact_forces", "tip_force"):
            assert torch.equal(getattr(learned, field), getattr(default, field)), (chunk, field)


def test_init_learned_with_obstacles_needs_a_matching_checkpoint(tmp_path, monkeypatch):
    ws.WarmStart(ROBOT, 20, ws.WarmStartConfig(hidden=(4,))).save(tmp_path / "warmstart_free.pt")
    monkeypatch.setenv("TORCHCONT_CHECKPOINTS", str(tmp_path))
    with pytest.raises(ValueError, match=r"no learned warm start with obstacles.*n_elements=20 with ≥ 1 cylinder"):
        tc.solve(ROBOT, P, 20, obstacles=[BLOCK], init="learned")
    with pytest.raises(ValueError, match=r"--obstacles 3.*train/warmstart_obstacles.json"):
        tc.solve(ROBOT, P, 20, obstacles=[BLOCK], init="learned")
    # without obstacles the free checkpoint is used, as before
    assert tc.solve(ROBOT, P, 20, init="learned").converged.all()


def test_shipped_obstacle_checkpoint_loads_and_starts_solves():
    path = ws.checkpoint_dir() / "warmstart_paper_n20_k3.pt"
    assert path.is_file() and path.stat().st_size < 3e6
    meta = json.loads(path.with_name(path.name + ".json").read_text())
    for key in ("torchcont_version", "torch_version", "robot", "solver", "training", "dataset", "metrics"):
        assert key in meta, key
    assert meta["obstacle_slots"] == 3 and meta["obstacles"]["max_count"] == 3 and meta["obstacles"]["scenes"] == 0
    net = ws.WarmStart.load(path, ROBOT, 20, obstacle_slots=3)
    assert ws.find_checkpoint(ROBOT, 20, obstacles=3) == path
    assert ws.find_checkpoint(ROBOT, 20) == ws.default_checkpoint()  # free space keeps its network
    with torch.no_grad():
        q, f, lam = net.predict(P, [BLOCK])
    tip = rod.positions(q, 50.0, torch.zeros(3, dtype=torch.float64))[:, -1]
    assert float((tip - P).norm(dim=1).median()) < 50.0  # near the target (held-out median in the metadata)
    assert (lam >= 0).all() and bool((lam > 0).flatten(1).any(1)[[0, 2]].all())  # predicts contact where there is
    cold = tc.solve(ROBOT, P, 20, obstacles=[BLOCK])
    _check_like_cold(tc.solve(ROBOT, P, 20, obstacles=[BLOCK], init="learned"), cold)


def test_benchmark_script_quick_with_per_sample_obstacles(tmp_path, capsys):
    from pathlib import Path

    from torchcont.data import ObstacleConfig, generate

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import warmstart as bench

    data = tmp_path / "ds"
    generate(data, ROBOT, samples=16, n_elements=20, seed=1, chunk=16, progress=False, obstacles=ObstacleConfig())
    tiny().save(tmp_path / "warmstart_tiny_k3.pt")
    # a scene network for the one-cylinder case (in the same folder): its rows hand on the contact set
    tiny(K=1).save(
        tmp_path / "warmstart_tiny_e31.pt", {"scene": {"key": ws.scene_key([tc.Cylinder.preset("paper-e3.1")])}}
    )
    argv = ["--dataset", str(data), "--obstacles", "--quick", "--checkpoint", str(tmp_path / "warmstart_tiny_k3.pt")]
    with pytest.raises(SystemExit) as bad:
        bench.main([*argv, "--threads", "0"])
    assert bad.value.code == 2
    threads = torch.get_num_threads()
    assert bench.main([*argv, "--threads", "1"]) == 0
    assert torch.get_num_threads() == threads  # the caller's threads come back
    out = capsys.readouterr().out
    assert "## Learned warm start with obstacles" in out
    assert "(1 threads)" in out  # measured on the threads asked for
    for case in ("held-out, own 0–3 cylinders", "one cylinder (paper E3.1)", "three cylinders"):
        for start in ("default start", "default start, Table 2's loop (no descent)"):
            assert f"| {case} | {start} | " in out
        scene = case.startswith("one")
        for start in (
            "init='learned' (general network: the default start)",
            "network shape + tip force (learned_contact_start)",
            "the network's contact set, active-set finish",
        ):
            assert (f"| {case} | {start} | " in out) != scene
        for start in (
            "init='learned' (+ contact set, active-set finish)",
            "network shape + tip force only",
            "learned_contact_start (+ contact set), Table 2's warm loop",
        ):
            assert (f"| {case} | {start} | " in out) == scene
        assert (f"| {case} | `warmstart_tiny_e31.pt` (scene-specific, 0) |" in out) == scene
    assert "projected" not in out  # the option measured and removed


def test_learned_contact_start_is_a_free_start_a_solution_warm_rho(tmp_path, monkeypatch):
    """The network's guess carries no multipliers: its contact loop starts from the free solution at
    Table 2's ρ⁽⁰⁾; a previous contact Solution (multipliers of a solution) starts it at ``warm_rho``."""
    tiny().save(tmp_path / "warmstart_test_k3.pt")
    monkeypatch.setenv("TORCHCONT_CHECKPOINTS", str(tmp_path))
    from torchcont.solver import backends

    real, seen = backends.COMPILED.solve_contact, []

    def spy(problem, start, cyl, config, contact, active, length, multipliers=None):
        seen.append((multipliers is not None, contact.warm_rho, contact.rho))
        return real(problem, start, cyl, config, contact, active, length, multipliers=multipliers)

    monkeypatch.setattr(backends, "COMPILED", dataclasses.replace(backends.COMPILED, solve_contact=spy))
    config = tc.LMConfig(contact=tc.ContactConfig(warm_rho=300.0), continuation=0)
    start = ws.learned_contact_start(ROBOT, P, 20, [BLOCK])
    assert start.contact_multipliers.shape == (len(P), 0, 40) and not start.contacts.any()
    sol = tc.solve(ROBOT, P, 20, obstacles=[BLOCK], init="learned", config=config)
    assert seen[0] == (False, 300.0, 2.0)  # the network's shape and tip force only: a free solve first
    seen.clear()
    again = tc.solve(ROBOT, P, 20, obstacles=[BLOCK], init=sol, config=config)
    assert seen[0] == (True, 300.0, 2.0)
    assert again.converged.all() and sol.converged.all()


LEARNED = tc.LMConfig(contact=tc.ContactConfig(method="active_set", finish_rho=1e3))


def test_learned_scene_start_takes_the_active_set_finish(tmp_path, monkeypatch):
    """init="learned" with a scene network's contact set runs the active-set method with finish_rho 1e3
    (the finish and the re-solve of a failure) whatever config.contact's; the same start passed as
    init= and the default start keep the config's."""
    e31 = tc.Cylinder.preset("paper-e3.1")
    tiny(K=1, seed=1).save(tmp_path / "warmstart_scene.pt", {"scene": {"key": ws.scene_key([e31])}})
    tiny(K=3).save(tmp_path / "warmstart_k3.pt")
    monkeypatch.setenv("TORCHCONT_CHECKPOINTS", str(tmp_path))
    from torchcont.solver import backends

    real, seen = backends.COMPILED.solve_contact, []

    def spy(problem, start, cyl, config, contact, active, length, multipliers=None):
        if bool(active.any()):
            seen.append((multipliers is not None, contact.method, config.contact.method, contact.finish_rho))
        return real(problem, start, cyl, config, contact, active, length, multipliers=multipliers)

    monkeypatch.setattr(backends, "COMPILED", dataclasses.replace(backends.COMPILED, solve_contact=spy))
    table2 = tc.LMConfig(contact=tc.ContactConfig(method="table2"))
    tc.solve(ROBOT, P, 20, obstacles=[e31], init="learned", config=table2)
    assert seen[0] == (True, "active_set", "active_set", 1e3)
    # the untrained network's start fails for some: their re-solve from the default start is the method's too
    assert (False, "active_set", "active_set", 1e3) in seen[1:] and all(m == "active_set" for _, m, _, _ in seen)
    seen.clear()
    tc.solve(ROBOT, P, 20, obstacles=[e31], init=ws.learned_contact_start(ROBOT, P, 20, [e31]), config=table2)
    assert seen[0] == (True, "table2", "table2", 1e4)
    seen.clear()
    tc.solve(ROBOT, P, 20, obstacles=[e31], config=table2)
    assert seen[0] == (False, "table2", "table2", 1e4)
    seen.clear()
    tc.solve(ROBOT, P, 20, obstacles=[BLOCK], init="learned", config=table2)  # the general network: no set
    assert seen[0] == (False, "table2", "table2", 1e4)


def test_scene_checkpoint_is_used_only_in_its_scene(tmp_path, monkeypatch):
    e31 = tc.Cylinder.preset("paper-e3.1")
    key = ws.scene_key([e31])
    # the key: the same cylinders in another order, with a flipped axis or another point of an
    # infinite axis, per sample or given once; not another scene, and None when samples differ
    same = tc.Cylinder((0.0, 100.0, -235.9), (0.0, -1.0, -1.42), 70.0)
    assert ws.scene_key([same]) == key and ws.scene_key(tc.Cylinders.from_obstacles([e31], 4)) == key
    assert ws.scene_key([BLOCK, SIDE]) == ws.scene_key([SIDE, BLOCK]) != ws.scene_key([BLOCK])
    assert ws.scene_key([tc.Cylinder(e31.point, e31.direction, 71.0)]) != key
    # given in float32, or with an axis flipped and a zero component at 1e-11 (audit findings)
    assert ws.scene_key(tc.Cylinders.from_obstacles([e31], 2, dtype=torch.float32)) == key
    flipped = tuple(-x for x in e31.direction)
    assert ws.scene_key([tc.Cylinder(e31.point, (-1e-11,) + flipped[1:], 70.0)]) == key
    c = tc.Cylinders.from_obstacles([BLOCK, SIDE], 3)
    assert ws.scene_key(c) == ws.scene_key([BLOCK, SIDE])
    c.mask[1, 1] = False
    assert ws.scene_key(c) is None and ws.scene_key([]) is None
    # the lookup: the scene network for its scene (before a general one), never for another
    scene_net = tiny(K=1, n=20, seed=1)
    scene_net.save(tmp_path / "warmstart_scene.pt", {"scene": {"key": key}})
    with pytest.raises(ValueError, match="for another obstacle scene"):
        ws.find_checkpoint(ROBOT, 20, [tmp_path], obstacles=1, scene=ws.scene_key([BLOCK]))
    with pytest.raises(ValueError, match="for another obstacle scene"):
        ws.find_checkpoint(ROBOT, 20, [tmp_path], obstacles=1)
    tiny(K=3).save(tmp_path / "warmstart_k3.pt")
    assert ws.find_checkpoint(ROBOT, 20, [tmp_path], obstacles=1, scene=key) == tmp_path / "warmstart_scene.pt"
    assert ws.find_checkpoint(ROBOT, 20, [tmp_path], obstacles=1, scene=ws.scene_key([BLOCK])).name == "warmstart_k3.pt"
    assert ws.find_checkpoint(ROBOT, 20, [tmp_path], obstacles=1).name == "warmstart_k3.pt"
    monkeypatch.setenv("TORCHCONT_CHECKPOINTS", str(tmp_path))
    start = ws.learned_contact_start(ROBOT, P, 20, [same])
    q, f, lam = scene_net.predict(P, [same])
    assert torch.equal(start.quaternions, q) and torch.equal(start.tip_force, f)
    assert torch.equal(start.contact_multipliers, lam) and lam.shape == (3, 1, 40)  # its contact set goes on
    other = ws.learned_contact_start(ROBOT, P, 20, [BLOCK])  # the general network: shape and tip force only
    assert torch.equal(other.quaternions, tiny(K=3).predict(P, [BLOCK])[0])
    assert other.contact_multipliers.shape == (3, 0, 40)


@pytest.mark.parametrize("name", ["e31", "three"])
def test_shipped_scene_checkpoints_serve_their_scene_only(name):
    e31, e32 = tc.Cylinder.preset("paper-e3.1"), tc.Cylinder.preset("paper-e3.2")
    scene = [e31] if name == "e31" else [e31, e32, tc.Cylinder((-250.0, 0.0, -700.0), (0.0, 1.0, 0.0), 60.0)]
    path = ws.checkpoint_dir() / f"warmstart_paper_n20_scene_{name}.pt"
    assert path.is_file() and path.stat().st_size < 2e6
    meta = json.loads(path.with_name(path.name + ".json").read_text())
    assert meta["scene"]["key"] == ws.scene_key(scene) and meta["obstacles"]["cylinders"] == meta["scene"]["cylinders"]
    assert ws.find_checkpoint(ROBOT, 20, obstacles=len(scene), scene=ws.scene_key(scene)) == path
    assert ws.find_checkpoint(ROBOT, 20, obstacles=len(scene)).name == "warmstart_paper_n20_k3.pt"  # other scenes
    T = torch.tensor([[300.0, 100.0, -800.0], [150.0, -300.0, -750.0], [100.0, 50.0, -900.0]], dtype=torch.float64)
    start = ws.learned_contact_start(ROBOT, T, 20, scene)
    tip = rod.positions(start.quaternions, 50.0, torch.zeros(3, dtype=torch.float64))[:, -1]
    assert float((tip - T).norm(dim=1).median()) < 20.0  # held-out median 0.8 / 1.3 mm (the metadata)
    cold = tc.solve(ROBOT, T, 20, obstacles=scene)
    assert bool(cold.contacts.flatten(1).any(1).any())  # the test exercises contact
    assert start.contact_multipliers.shape == (3, len(scene), 40)
    touch = cold.contacts.flatten(1).any(1)
    assert bool((start.contact_multipliers.flatten(1).gt(0).any(1) | ~touch).all())  # contact predicted where it is
    warm = tc.solve(ROBOT, T, 20, obstacles=scene, init=start)
    assert torch.equal(warm.converged, cold.converged) and bool(cold.converged.all())
    assert float(warm.tip_error.max()) < max(1e-6, 2 * float(cold.tip_error.max()))
    assert float(warm.penetration.max()) <= tc.LMConfig().contact.penetration_tol + 1e-9
    # the cold solve's equilibrium up to the contact tolerances: a warm start in contact ends where its
    # segment contacts settle within gap_tol, 0.2–0.7 mm from the cold answer on this floppy robot
    # (another equilibrium is tens of mm away)
    assert float((warm.positions - cold.positions).norm(dim=-1).max()) < 1.0
    # init="learned" in the scene is that start with the active-set finish (config's method table2)
    learned = tc.solve(ROBOT, T, 20, obstacles=scene, init="learned")
    finish = tc.solve(ROBOT, T, 20, obstacles=scene, init=start, config=LEARNED)
    assert torch.equal(learned.iterations, finish.iterations) and torch.equal(learned.converged, cold.converged)
    assert float((learned.positions - finish.positions).abs().max()) < 1e-9


def test_training_penetration_loss_uses_the_solvers_rounded_rim():
    """train_warmstart's penetration depth is −φ of obstacles.signed_distance on the solver's
    inflated cylinders (Cylinders.scaled: the Minkowski sum, a rounded rim), also next to the rim,
    where a sharp rim would count points outside as inside; its gradient is finite."""
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))
    import train_warmstart

    from torchcont.model.obstacles import signed_distance

    base = torch.tensor(ROBOT.base_position, dtype=torch.float64)
    c = tc.Cylinders.from_obstacles([BLOCK, FAR], 1).scaled(base, ROBOT.length, 0.5 * ROBOT.diameter)
    batch = dict(cyl_point=c.point, cyl_direction=c.direction, cyl_radius=c.radius, cyl_half=c.half_length,
                 cyl_rounding=c.rounding, cyl_mask=c.mask)  # fmt: skip
    assert float(c.rounding[0, 0]) > 0 and not bool(torch.isfinite(c.half_length[0, 1]))
    # points round BLOCK's rim (axis y, end at y = 200 + d/2 mm) and on FAR's surface, in units of L
    g = torch.Generator().manual_seed(3)
    R, H, r = float(c.radius[0, 0]), float(c.half_length[0, 0]), float(c.rounding[0, 0])
    ang = torch.rand(400, generator=g, dtype=torch.float64) * 2 * torch.pi
    rho = R - r + (2 * r) * torch.rand(400, generator=g, dtype=torch.float64)
    s = H - r + (2 * r) * torch.rand(400, generator=g, dtype=torch.float64)
    x = c.point[0, 0] + torch.stack((rho * torch.cos(ang), s, rho * torch.sin(ang)), 1)
    x = torch.cat((x, c.point[0, 1] + 0.9 * float(c.radius[0, 1]) * torch.tensor([[1.0, 0.0, 0.0]]))).unsqueeze(0)
    x.requires_grad_(True)
    depth = train_warmstart.penetration_depth(batch, x)
    phi, _ = signed_distance(c, x.detach())
    expect = (-phi).clamp_min(0)
    assert torch.allclose(depth.detach(), expect, atol=1e-9)
    sharp = (rho <= R) & (s <= H)  # inside the sharp cylinder: some of these are outside the rounded one
    assert bool((sharp & (expect[0, 0, :400] == 0)).sum() > 20) and float(expect[0, 1, -1]) > 0
    depth.sum().backward()
    assert bool(torch.isfinite(x.grad).all())
    assert train_warmstart.cylinders_of(batch).rounding.equal(c.rounding)


def test_chunked_learned_solve_takes_the_whole_batchs_scene(tmp_path, monkeypatch):
    """audit6 F2: cylinders that are a scene in one cpu_chunk chunk only (E3.1 there, another cylinder in
    the other) are no scene for the batch: every chunk takes the general network and the config's contact
    method, as the unchunked solve does (was: the first chunk the scene network and the active-set finish)."""
    e31 = tc.Cylinder.preset("paper-e3.1")
    tiny(K=1, seed=1).save(tmp_path / "warmstart_scene.pt", {"scene": {"key": ws.scene_key([e31])}})
    tiny(K=3).save(tmp_path / "warmstart_k3.pt")
    monkeypatch.setenv("TORCHCONT_CHECKPOINTS", str(tmp_path))
    T = torch.cat((P[:2], P[:2]))
    cyl = [tc.Cylinders.from_obstacles([c], 2) for c in (e31, BLOCK)]
    both = tc.Cylinders.from_tensors(
        *(torch.cat((getattr(cyl[0], f), getattr(cyl[1], f))) for f in ("point", "direction", "radius")),
        length=torch.cat((cyl[0].half_length, cyl[1].half_length)) * 2,
    )
    assert ws.scene_key(both) is None and ws.scene_key(both.index(slice(0, 2))) == ws.scene_key([e31])
    from torchcont.solver import api, backends

    real, seen = backends.COMPILED.solve_contact, []

    def spy(problem, start, cyl, config, contact, active, length, multipliers=None):
        seen.append(contact.method)
        return real(problem, start, cyl, config, contact, active, length, multipliers=multipliers)

    monkeypatch.setattr(backends, "COMPILED", dataclasses.replace(backends.COMPILED, solve_contact=spy))
    table2 = tc.LMConfig(contact=tc.ContactConfig(method="table2"))
    whole = tc.solve(ROBOT, T, 20, obstacles=both, init="learned", config=table2, cpu_chunk=0)
    monkeypatch.setattr(api, "MIN_CHUNK", 2)
    chunked = tc.solve(ROBOT, T, 20, obstacles=both, init="learned", config=table2, cpu_chunk=40)  # 2 + 2
    assert set(seen) == {"table2"}
    for field in ("quaternions", "iterations", "status", "contact_forces"):
        assert torch.equal(getattr(chunked, field), getattr(whole, field)), field


@pytest.mark.parametrize("name", ["warmstart_paper_n20", "warmstart_paper_n20_k3", "warmstart_paper_n20_scene_three"])
def test_learned_start_does_not_depend_on_the_batch(name):
    """audit6 F1: a sample's learned start, and the solve from it, are bit-identical alone and in any
    batch (was: the float32 layers rounded a batch of 1–3 rows differently, 7.5e-9 in a start)."""
    K = {"warmstart_paper_n20": 0, "warmstart_paper_n20_k3": 3, "warmstart_paper_n20_scene_three": 3}[name]
    meta = json.loads((ws.checkpoint_dir() / f"{name}.pt.json").read_text())
    net = ws.WarmStart.load(ws.checkpoint_dir() / f"{name}.pt", ROBOT, 20, K)
    g = torch.Generator().manual_seed(3)
    T = torch.randn(40, 3, generator=g, dtype=torch.float64) * 200 + torch.tensor([0.0, 0.0, -700.0])
    scene = meta.get("scene", {}).get("cylinders")
    three = [
        tc.Cylinder.preset("paper-e3.1"),
        tc.Cylinder.preset("paper-e3.2"),
        tc.Cylinder((-250.0, 0.0, -700.0), (0.0, 1.0, 0.0), 60.0),
    ]
    cyl = None if not K else (three if scene else [BLOCK, SIDE])
    whole = net.predict(T, cyl)
    for rows in (slice(0, 1), slice(5, 7), slice(13, 16), slice(3, 20), slice(39, 40)):
        for a, b in zip(net.predict(T[rows], cyl), whole, strict=True):
            assert torch.equal(a, b[rows]), rows


def test_scene_bank_finds_the_nearest_stored_target_within_its_radius():
    """The k-d tree's answer is brute force's: the nearest stored target within the radius (one exactly at it
    included), inf beyond; the k nearest in order; each row's answer that of the row alone."""
    from torchcont.warmstart.bank import SceneBank

    g = torch.Generator().manual_seed(5)
    stored = torch.rand(400, 3, generator=g, dtype=torch.float64) * 400
    T = torch.rand(300, 3, generator=g, dtype=torch.float64) * 600 - 100  # some beyond the radius of any
    T = torch.cat((T, torch.tensor([[-30.0, 0.0, 0.0]], dtype=torch.float64)))
    stored[0] = 0.0  # the last target lies exactly 30 mm from it, all others farther
    bank = SceneBank(stored, torch.zeros(400, 3, 4), torch.zeros(400, 3), torch.zeros(400, 1, 6), torch.zeros(1, 8),
                     "k", radius=30.0)  # fmt: skip
    idx, dist = bank.nearest(T)
    d = torch.cdist(T, stored, compute_mode="donot_use_mm_for_euclid_dist")
    near = d.amin(1) <= 30.0
    assert 0 < int(near.sum()) < len(T) and bool(near[-1]) and int(idx[-1]) == 0 and float(dist[-1]) == 30.0
    assert torch.equal(idx[near], d.argmin(1)[near]) and bool(torch.isinf(dist[~near]).all())
    assert torch.allclose(dist[near], d.amin(1)[near], rtol=0, atol=1e-12)
    k_idx, k_dist = bank.neighbours(T, 4)
    order = d.argsort(1)[:, :4]
    inside = d.gather(1, order) <= 30.0
    assert torch.equal(torch.where(inside, order, 0), k_idx) and torch.equal(torch.isinf(k_dist), ~inside)
    for rows in (slice(0, 1), slice(7, 9), slice(100, 301)):
        assert torch.equal(bank.nearest(T[rows])[0], idx[rows]) and torch.equal(bank.nearest(T[rows])[1], dist[rows])


def _linear_bank(offsets, extra=None):
    """A SceneBank (n = 2, one cylinder) whose stored samples at ``offsets`` (mm) from the origin have a tip force
    and a multiplier linear in their target, f = (0.01 x, 1 + 0.02 y, −0.03 z) N and λ[0, 1] = 0.5 + 0.01 x N, and
    straight shapes turned by 0.001 rad/mm about x; ``extra``: (offset, quaternion (4,), tip force, multipliers
    (1, 4)) of one more sample."""
    from torchcont.warmstart.bank import SceneBank

    p = torch.tensor(offsets, dtype=torch.float64)
    f = torch.stack((0.01 * p[:, 0], 1 + 0.02 * p[:, 1], -0.03 * p[:, 2]), 1)
    lam = torch.zeros(len(p), 1, 4, dtype=torch.float64)
    lam[:, 0, 1] = 0.5 + 0.01 * p[:, 0]
    half = 0.0005 * p[:, 0]
    q = torch.stack((half.cos(), half.sin(), 0 * half, 0 * half), 1)[:, None].expand(len(p), 3, 4).clone()
    if extra is not None:
        p = torch.cat((p, torch.tensor([extra[0]], dtype=torch.float64)))
        q = torch.cat((q, torch.tensor(extra[1], dtype=torch.float64).expand(1, 3, 4)))
        f = torch.cat((f, torch.tensor([extra[2]], dtype=torch.float64)))
        lam = torch.cat((lam, torch.as_tensor(extra[3], dtype=torch.float64)[None]))
    return SceneBank(p, q, f, lam, torch.zeros(1, 8, dtype=torch.float64), "k", radius=30.0)


AROUND = [(2.0, 0.0, 0.0), (0.0, 3.0, 0.0), (0.0, 0.0, 4.0), (-5.0, 0.0, 0.0), (0.0, -6.0, 0.0), (4.0, 4.0, 4.0)]


def _bank_start(bank, target=(0.0, 0.0, 0.0)):
    return bank.start(torch.tensor([target], dtype=torch.float64), 50.0, torch.zeros(3, dtype=torch.float64))


def test_bank_start_fits_its_neighbours_of_one_branch_and_contact_pattern():
    """The bank's start is the first-order fit through the nearest stored neighbours: exact for data linear in the
    target (the nearest alone is 2 mm off); a neighbour with another contact pattern, or on another branch (its
    shape far from the nearest's), or stored with the other quaternion sign, changes nothing; fewer than FIT_MIN
    neighbours, or neighbours' targets in a plane (singular, or an extrapolation off it), give the nearest alone."""
    idx, d, q, f, lam = _bank_start(_linear_bank(AROUND))
    assert int(idx[0]) == 0 and float(d[0]) == 2.0
    assert torch.allclose(f[0], torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), rtol=0, atol=1e-12)
    assert float(lam[0, 0, 1]) == pytest.approx(0.5, abs=1e-12) and int((lam != 0).sum()) == 1
    assert torch.allclose(q[0], torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).expand(3, 4), rtol=0, atol=1e-6)
    ref = (q, f, lam)
    odd = torch.tensor([[[0.0, 0.7, 0.0, 0.9]]], dtype=torch.float64)  # another contact pattern
    turned = (0.5**0.5, 0.5**0.5, 0.0, 0.0)  # 90° about x: its nodes 141 mm from the nearest's
    flipped = (-1.0, 0.0, 0.0, 0.0)  # the nearest's rotation, the other sign: the same sample as at (0, 0, −2.5)
    for extra in (((0.0, 0.0, -2.5), (1.0, 0.0, 0.0, 0.0), (100.0, 100.0, 100.0), odd[0]),
                  ((0.0, 0.0, -2.5), turned, (100.0, 100.0, 100.0), [[0.0, 0.5, 0.0, 0.0]])):  # fmt: skip
        got = _bank_start(_linear_bank(AROUND, extra))[2:]
        assert all(torch.allclose(a, b, rtol=0, atol=1e-12) for a, b in zip(got, ref, strict=True)), extra
    same = (0.0, 0.0, -2.5), (1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.075), [[0.0, 0.5, 0.0, 0.0]]
    plus = _bank_start(_linear_bank(AROUND, same))[2:]
    minus = _bank_start(_linear_bank(AROUND, (same[0], flipped, *same[2:])))[2:]
    assert all(torch.equal(a, b) for a, b in zip(plus, minus, strict=True))
    assert torch.allclose(plus[1][0], ref[1][0], rtol=0, atol=1e-12)  # it fits the linear data as well
    for offsets, target in ((AROUND[:3], (0.0, 0.0, 0.0)),  # three neighbours
                            ([(2.0, 0, 0), (0, 3.0, 0), (-5.0, 0, 0), (0, -6.0, 0), (3.0, 3.0, 0)], (0, 0, 0)),
                            ([(2.0, 0, 0.01), (0, 3.0, -0.02), (-5.0, 0, 0.02), (0, -6.0, 0), (3.0, 3.0, -0.01)],
                             (0.0, 0.0, 2.0))):  # fmt: skip
        bank = _linear_bank(offsets)
        _, _, q, f, lam = _bank_start(bank, target)
        assert torch.equal(q[0], bank.quaternions[0]) and torch.equal(f[0], bank.tip_force[0]), offsets
        assert torch.equal(lam[0], bank.multipliers[0])


def test_bank_start_between_stored_neighbours_is_nearer_its_answer(monkeypatch):
    """Three E3.1 benchmark targets (benchmarks/warmstart.py --obstacles) 21–31 mm from their nearest stored
    neighbour: the fit's start is within 4 mm of the answer (the nearest's shape 21–31 mm), and init="learned"
    takes 3 LM iterations each instead of 6–7 from the nearest alone. The start of a row is that of the row alone."""
    from torchcont.warmstart import bank as bank_module
    from torchcont.warmstart.bank import SceneBank

    e31 = [tc.Cylinder.preset("paper-e3.1")]
    T = torch.tensor([[-180.23514515238224, 294.5095592013044, -48.736690392838405],
                      [-78.38820050347502, 252.68851639648466, -423.4539131454553],
                      [14.175011157409717, 387.1419365436604, -184.12103303956636]], dtype=torch.float64)  # fmt: skip
    cold = tc.solve(ROBOT, T, 20, obstacles=e31)
    start = ws.learned_contact_start(ROBOT, T, 20, e31)
    bank = checkpoints._BANKS[ws.checkpoint_dir() / "warmstart_paper_n20_scene_e31.pt"]
    idx, _ = bank.nearest(T)
    x = lambda q: rod.positions(q, 50.0, torch.zeros(3, dtype=torch.float64))  # noqa: E731
    off = lambda q: (x(q) - x(cold.quaternions)).norm(dim=-1).amax(1)  # noqa: E731
    assert bool((off(start.quaternions) < 4.0).all()) and bool((off(bank.quaternions[idx]) > 20.0).all())
    fit = tc.solve(ROBOT, T, 20, obstacles=e31, init="learned")

    def nearest_alone(self, targets, segment, base):
        i, d = self.nearest(targets)
        return i, d, self.quaternions[i], self.tip_force[i], self.multipliers[i]

    monkeypatch.setattr(SceneBank, "start", nearest_alone)
    near = tc.solve(ROBOT, T, 20, obstacles=e31, init="learned")
    assert fit.iterations.tolist() == [3, 3, 3] and bool((near.iterations >= 6).all())
    assert bool(fit.converged.all()) and float((fit.positions - cold.positions).norm(dim=-1).max()) < 0.05
    monkeypatch.undo()
    g = torch.Generator().manual_seed(11)
    P = bank.targets[torch.randint(len(bank.targets), (200,), generator=g)]
    P = P + 15.0 * torch.randn(200, 3, generator=g, dtype=torch.float64)
    seg, base = 50.0, torch.tensor(ROBOT.base_position)
    whole = bank.start(P, seg, base)
    for rows in (slice(0, 1), slice(5, 7), slice(60, 200)):
        part = bank.start(P[rows], seg, base)
        assert all(torch.equal(a, b[rows]) for a, b in zip(part, whole, strict=True)), rows
    monkeypatch.setattr(bank_module, "START_BLOCK", 64)  # in blocks: the same answers
    assert all(torch.equal(a, b) for a, b in zip(bank.start(P, seg, base), whole, strict=True))


def test_shipped_scene_bank_starts_from_the_stored_neighbour(monkeypatch):
    """In a scene with a bank, init="learned" starts from the bank's start (the fit through the stored contact
    solutions near the target: shape, tip force and multipliers, in the order the cylinders are given), alone as
    in any batch."""
    e31, e32 = tc.Cylinder.preset("paper-e3.1"), tc.Cylinder.preset("paper-e3.2")
    third = tc.Cylinder((-250.0, 0.0, -700.0), (0.0, 1.0, 0.0), 60.0)
    path = ws.checkpoint_dir() / "warmstart_paper_n20_scene_three.pt"
    from torchcont.warmstart.bank import load_bank

    bank = load_bank(path, ROBOT, ws.scene_key([e31, e32, third]), 20)
    touching = bank.multipliers.flatten(1).gt(0).any(1).nonzero()[:, 0]
    pick = touching[[0, 7, 300, 1000]]
    T = bank.targets[pick] + torch.tensor([1.0, -1.0, 0.5], dtype=torch.float64)
    start = ws.learned_contact_start(ROBOT, T, 20, [third, e31, e32])  # the bank's order is e31, e32, third
    idx, _, q, f, lam = bank.start(T, ROBOT.length / 20, torch.tensor(ROBOT.base_position))
    assert torch.equal(idx, pick) and torch.equal(start.quaternions, q) and torch.equal(start.tip_force, f)
    assert torch.equal(start.contact_multipliers, lam[:, [2, 0, 1]]) and bool(lam.any())
    sol = tc.solve(ROBOT, T, 20, obstacles=[third, e31, e32], init="learned")
    assert bool(sol.converged.all()) and int(sol.iterations.max()) <= 8
    for i in range(len(T)):
        one = tc.solve(ROBOT, T[i : i + 1], 20, obstacles=[third, e31, e32], init="learned")
        assert torch.equal(one.quaternions, sol.quaternions[i : i + 1]) and torch.equal(
            one.iterations, sol.iterations[i : i + 1]
        )
    # beyond the bank's radius the network's start, computed for those rows only
    from torchcont.warmstart import checkpoints
    from torchcont.warmstart.bank import SceneBank

    small = SceneBank(bank.targets, bank.quaternions, bank.tip_force, bank.multipliers, bank.rows, bank.key, radius=2.0)
    monkeypatch.setitem(checkpoints._BANKS, path, small)
    T2 = torch.cat((T, torch.tensor([[230.0, 140.0, -790.0]], dtype=torch.float64)))
    far = torch.isinf(small.nearest(T2)[1])
    assert far.tolist() == [False] * 4 + [True]
    mixed = ws.learned_contact_start(ROBOT, T2, 20, [third, e31, e32])
    net = ws.load_cached(ROBOT, 20, obstacles=3, scene=ws.scene_key([e31, e32, third]))
    q, f, lam = net.predict(T2[4:], [third, e31, e32])
    assert torch.equal(mixed.quaternions[4:], q) and torch.equal(mixed.contact_multipliers[4:], lam)
    near = small.start(T, ROBOT.length / 20, torch.tensor(ROBOT.base_position))[2]  # the neighbours within 2 mm
    assert torch.equal(mixed.quaternions[:4], near) and torch.equal(mixed.tip_force[4:], f)


def test_unreadable_banks_are_one_line_errors(tmp_path):
    """A bank file that is damaged or of another mesh is a ValueError naming the file."""
    from torchcont.warmstart import bank as bank_module

    e31 = tc.Cylinder.preset("paper-e3.1")
    path = ws.checkpoint_dir() / "warmstart_paper_n20_scene_e31.pt"
    key = ws.scene_key([e31])
    with pytest.raises(ValueError, match=r"\.pt\.bank is not a readable scene bank.*n = 10"):
        bank_module.load_bank(path, ROBOT, key, 10)  # a bank of another mesh
    ck = tmp_path / "scene.pt"
    for damage in (b"", b"\x80\x04garbage" * 7, b"not a bank"):
        (tmp_path / "scene.pt.bank").write_bytes(damage)
        with pytest.raises(ValueError, match="scene.pt.bank is not a readable scene bank"):
            bank_module.load_bank(ck, ROBOT, key, 20)
    blob = torch.load(path.with_name(path.name + ".bank"), weights_only=True)
    bad_index = blob["multiplier_index"].clone()
    bad_index[0, 0] = -1
    for field, value in (("rows", blob["rows"][:, :5]), ("multiplier_index", bad_index)):
        torch.save({**blob, field: value}, tmp_path / "scene.pt.bank")
        with pytest.raises(ValueError, match="scene.pt.bank is not a readable scene bank"):
            bank_module.load_bank(ck, ROBOT, key, 20)
    empty = {k: blob[k][:0] for k in ("targets", "quaternions", "tip_force", "multiplier_index", "multiplier_value")}
    empty = {**blob, **empty, "multiplier_shape": torch.tensor([0, 1, 40])}
    torch.save(empty, tmp_path / "scene.pt.bank")
    with pytest.raises(ValueError, match="scene.pt.bank is not a readable scene bank.*no stored samples"):
        bank_module.load_bank(ck, ROBOT, key, 20)  # a bank of no samples (it used to fail deep in the start)


def test_bank_start_nearest_and_bad_targets():
    """``nearest`` and ``start`` name the same nearest stored target where distances tie; a start of no targets is
    empty; ``learned_contact_start`` refuses targets that are not finite in one line, as ``tc.solve`` does."""
    from torchcont.warmstart.bank import SceneBank

    pts = torch.tensor([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    q = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64).expand(4, 3, 4).clone()
    bank = SceneBank(pts, q, torch.zeros(4, 3, dtype=torch.float64), torch.zeros(4, 1, 4, dtype=torch.float64),
                     torch.zeros(1, 8), "k", radius=30.0)  # fmt: skip
    P = torch.zeros(1, 3, dtype=torch.float64)  # all four 1 mm away
    base = torch.zeros(3, dtype=torch.float64)
    assert torch.equal(bank.nearest(P)[0], bank.start(P, 50.0, base)[0])
    first, d, q0, f0, lam0 = bank.start(P[:0], 50.0, base)
    assert first.shape == (0,) and d.shape == (0,) and q0.shape == (0, 3, 4) and f0.shape == (0, 3)
    assert lam0.shape == (0, 1, 4)
    cyl = [tc.Cylinder.preset("paper-e3.1")]
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match="targets must be finite"):
            ws.learned_contact_start(ROBOT, torch.tensor([[bad, 0.0, -800.0]], dtype=torch.float64), 20, cyl)


def test_a_padding_slot_keeps_the_scene_checkpoint_and_bank(monkeypatch):
    """audit7: a Cylinders batch with an absent (padding) slot is still its scene: the scene checkpoint (one
    slot for E3.1) and its bank serve it, the start equals the unpadded one, the padding slot's multipliers
    are zero (was: a checkpoint with ≥ 2 slots was asked for, the general network answered)."""
    from torchcont.model.obstacles import Cylinders
    from torchcont.warmstart import checkpoints
    from torchcont.warmstart.bank import SceneBank

    e31 = tc.Cylinder.preset("paper-e3.1")
    T = torch.tensor([[300.0, 100.0, -800.0], [150.0, -300.0, -750.0], [230.0, 140.0, -790.0]], dtype=torch.float64)
    one = Cylinders.from_obstacles([e31], batch=len(T))
    pad = lambda t, fill: torch.cat((torch.full_like(t[:, :1], fill), t), 1)  # noqa: E731  the empty slot first
    padded = Cylinders.from_tensors(pad(one.point, 0.0), pad(one.direction, 1.0), pad(one.radius, 1.0),
                                    pad(2 * one.half_length, 1.0), pad(one.mask, False))  # fmt: skip
    assert ws.scene_key(padded) == ws.scene_key([e31])
    path = ws.checkpoint_dir() / "warmstart_paper_n20_scene_e31.pt"
    ws.learned_contact_start(ROBOT, T[:1], 20, [e31])  # loads the bank
    bank = checkpoints._BANKS[path]
    small = SceneBank(bank.targets, bank.quaternions, bank.tip_force, bank.multipliers, bank.rows, bank.key, radius=2.0)
    for b in (bank, small, None):  # the bank's starts, the network's for the far rows, the network alone
        monkeypatch.setitem(checkpoints._BANKS, path, b)
        ref = ws.learned_contact_start(ROBOT, T, 20, [e31])
        got = ws.learned_contact_start(ROBOT, T, 20, padded)
        assert torch.equal(got.quaternions, ref.quaternions) and torch.equal(got.tip_force, ref.tip_force)
        assert got.contact_multipliers.shape == (3, 2, 40)
        assert torch.equal(got.contact_multipliers[:, 1], ref.contact_multipliers[:, 0])
        assert not bool(got.contact_multipliers[:, 0].any())
        assert bool(ref.contact_multipliers.any())
    monkeypatch.setitem(checkpoints._BANKS, path, bank)
    assert ws.learned_solve_start(ROBOT, T, 20, padded) is not None  # not the general network's None
    sol = tc.solve(ROBOT, T, 20, obstacles=padded, init="learned")
    ref = tc.solve(ROBOT, T, 20, obstacles=[e31], init="learned")
    assert torch.equal(sol.iterations, ref.iterations) and bool(sol.converged.all())
    assert float((sol.positions - ref.positions).abs().max()) < 1e-9


def test_learned_contact_start_of_no_targets_is_a_value_error():
    """audit7: B = 0 is refused as tc.solve refuses it (was an IndexError in the scene lookup)."""
    e31 = tc.Cylinder.preset("paper-e3.1")
    for cyl in ([e31], [BLOCK]):
        with pytest.raises(ValueError, match=r"targets must be .*\(B, 3\) with B ≥ 1, got \(0, 3\)"):
            ws.learned_contact_start(ROBOT, torch.zeros(0, 3, dtype=torch.float64), 20, cyl)
        with pytest.raises(ValueError, match=r"B ≥ 1"):
            ws.learned_solve_start(ROBOT, torch.zeros(0, 3, dtype=torch.float64), 20, cyl)
    assert ws.scene_key(tc.Cylinders.from_obstacles([e31], batch=0)) is None


def test_a_failed_bank_start_is_retried_from_another_branch():
    """Two of the benchmark's three-cylinder targets (benchmarks/warmstart.py --obstacles) whose nearest stored
    neighbours (21 / 27 mm away) lie on a branch of equilibria that ends before the target: their finish stalls
    and the default start's re-solve took 968 / 474 LM iterations in all. The nearest stored solution on the
    other branch (68 / 61 mm away) converges to the default start's answer in 9."""
    e31, e32 = tc.Cylinder.preset("paper-e3.1"), tc.Cylinder.preset("paper-e3.2")
    scene = [e31, e32, tc.Cylinder((-250.0, 0.0, -700.0), (0.0, 1.0, 0.0), 60.0)]
    T = torch.tensor([[-325.7607562855435, 340.96607693885676, -818.578841076372],
                      [-351.26499236536085, 118.98617083335024, -681.6157713319913]], dtype=torch.float64)  # fmt: skip
    checkpoints._BANKS.clear()  # audit10 F2: the second start loads the bank itself (a fresh process)
    alt, has = ws.learned_retry_start(ROBOT, T, 20, scene)
    first = ws.learned_contact_start(ROBOT, T, 20, scene)
    assert has.tolist() == [True, True]
    x = lambda s: rod.positions(s.quaternions, 50.0, torch.zeros(3, dtype=torch.float64))  # noqa: E731
    assert bool(((x(alt) - x(first)).norm(dim=-1).amax(1) > 100.0).all())  # another branch
    sol = tc.solve(ROBOT, T, 20, obstacles=scene, init="learned")
    cold = tc.solve(ROBOT, T, 20, obstacles=scene)
    assert bool(sol.converged.all()) and int(sol.iterations.max()) < 250  # the failed start's ~150 included
    assert float((sol.positions - cold.positions).norm(dim=-1).max()) < 0.05
    # a free-space target of no scene has no second start
    none, rows = ws.learned_retry_start(ROBOT, T, 20, [BLOCK])
    assert none is None and not bool(rows.any())
