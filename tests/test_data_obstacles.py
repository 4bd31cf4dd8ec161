"""Datasets with per-sample obstacles (torchcont.data.obstacles, generate(..., obstacles=...))."""

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import torchcont as tc
from torchcont import warmstart as ws
from torchcont.data import ObstacleConfig, TorchcontDataset, cli, generate, storage
from torchcont.data.generate import chunk_targets
from torchcont.data.obstacles import FIELDS, chunk_problems, sample_cylinders, scenes
from torchcont.data.sampling import chunk_generator
from torchcont.model.obstacles import signed_distance

torch.set_num_threads(1)
ROBOT = tc.Robot.paper()
N_EL = 8
OBS = ObstacleConfig(max_count=2, min_count=1, p_block=1.0)  # slot 0 always blocks the free backbone
KW = dict(samples=12, n_elements=N_EL, seed=5, chunk=5, progress=False, obstacles=OBS)  # chunks of 5, 5, 2


def chunk_bytes(path: Path) -> dict[str, bytes]:
    return {f.name: f.read_bytes() for f in sorted((Path(path) / "chunks").iterdir())}


def inside_reference(point, direction, radius, length, mask, x, pad):
    """Independent point-in-finite-cylinder test: |radial| < R + pad and |axial| < h/2 + pad. (B,) bool."""
    a = direction / direction.norm(dim=-1, keepdim=True)
    v = x[:, None, :] - point
    s = (v * a).sum(-1)
    rho = (v - s[..., None] * a).norm(dim=-1)
    return ((rho < radius + pad) & (s.abs() < 0.5 * length + pad) & mask).any(-1)


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    d = tmp_path_factory.mktemp("obst")
    s = generate(d, ROBOT, **KW)
    assert s.complete and s.chunks_written == 3 and s.attempted == 12 and s.obstacles
    return d, s


def test_obstacle_samples_are_stored_and_physical(full):
    d, s = full
    ds = TorchcontDataset(d)
    T = ds.tensors
    K = len(ds)
    assert K == s.kept and K >= 9  # a few blocked samples may fail; they are recorded, not served
    assert T["obstacles.point"].shape == (K, 2, 3) and T["contacts"].shape == (K, N_EL + 1, 2)
    assert T["contact_multipliers"].shape == (K, 2, 2 * N_EL) and T["penetration"].shape == (K,)
    assert ds.obstacle_config == OBS
    m = T["obstacles.mask"]
    assert m[:, 0].all()  # min_count 1 and p_block 1: slot 0 is always placed
    # neither the base nor the target is inside an inflated cylinder (independent point test)
    pad = 0.5 * ROBOT.diameter
    args = [T[f"obstacles.{f}"] for f in FIELDS]
    assert not inside_reference(*args, T["targets"], pad).any()
    assert not inside_reference(*args, torch.zeros(K, 3, dtype=torch.float64), pad).any()
    # converged, on target, no deeper than the contact tolerance; the blocking cylinders make contact happen
    assert (T["status"] == int(tc.Status.CONVERGED)).all() and T["tip_error"].max() < 1e-6
    assert T["penetration"].max() < 1e-2
    touching = T["contacts"].flatten(1).any(1)
    assert s.in_contact == int(touching.sum()) and touching.double().mean() > 0.3
    # a node in contact carries a contact force; the multipliers of touching samples are not all zero
    force = T["contact_forces"].norm(dim=-1)
    assert (force[T["contacts"].any(-1)] > 0).all()
    assert (T["contact_multipliers"][touching].flatten(1).abs().amax(1) > 0).all()
    # the free solution of a blocked sample runs through its obstacle: the contact is not incidental
    free = tc.solve(ROBOT, T["targets"][touching], N_EL)
    cyl = ds.cylinders(touching)
    phi, _ = signed_distance(cyl, free.positions)
    infl = (phi - pad).flatten(1).amin(1)
    assert (infl < 0).double().mean() > 0.5
    # the stored problems are the chunk's problems, regenerated from the identity alone
    ident = ds.identity
    P0, obs0, scene0 = chunk_problems(ROBOT, ident, 0)
    assert scene0 is None and torch.equal(P0, chunk_targets(ROBOT, ident, 0))  # same targets as a free dataset
    rows = T["index"] < 5
    j = T["index"][rows]
    assert torch.equal(T["targets"][rows], P0[j])
    for f in FIELDS:
        assert torch.equal(T[f"obstacles.{f}"][rows], obs0[f][j])
    item = ds[0]
    assert item["obstacles.radius"].shape == (2,) and item["contacts"].shape == (N_EL + 1, 2)
    # the failed samples keep their obstacles, which are the chunk's problems too
    raw = [storage.read_chunk(f) for f in sorted((d / "chunks").iterdir())]
    F = sum(len(r["failed_targets"]) for r in raw)
    assert F == s.failed and sum(len(r["failed_obstacles.point"]) for r in raw) == F
    fi = raw[0]["failed_index"]
    assert torch.equal(raw[0]["failed_obstacles.radius"], obs0["radius"][fi])


def test_obstacle_dataset_resume_kill_and_shards_give_the_same_bytes(full, tmp_path, monkeypatch):
    d, _ = full
    ref = chunk_bytes(d)
    s1 = generate(tmp_path / "resumed", ROBOT, **KW, max_chunks=1)
    assert s1.chunks_written == 1 and not s1.complete

    def killed(tmp: Path):
        if "chunk-000002" in tmp.name:
            raise KeyboardInterrupt("simulated kill after the temporary file was written")

    monkeypatch.setattr(storage, "_before_replace", killed)
    with pytest.raises(KeyboardInterrupt):
        generate(tmp_path / "resumed", ROBOT, **KW)
    monkeypatch.setattr(storage, "_before_replace", lambda tmp: None)
    assert sorted(chunk_bytes(tmp_path / "resumed")) == ["chunk-000000.safetensors", "chunk-000001.safetensors"]
    s2 = generate(tmp_path / "resumed", ROBOT, **KW)
    assert s2.chunks_written == 1 and s2.chunks_skipped == 2 and s2.complete
    assert chunk_bytes(tmp_path / "resumed") == ref
    generate(tmp_path / "sharded", ROBOT, **KW, shard=(1, 2))
    s = generate(tmp_path / "sharded", ROBOT, **KW, shard=(0, 2))
    assert s.complete and chunk_bytes(tmp_path / "sharded") == ref


def test_scenes_are_fixed_and_shared_across_dataset_seeds(tmp_path):
    cfg = ObstacleConfig(max_count=2, min_count=2, scenes=2, radius_mm=(60.0, 100.0), length_mm=(600.0, 900.0))
    kw = dict(samples=6, n_elements=N_EL, chunk=6, progress=False, obstacles=cfg)
    generate(tmp_path / "a", ROBOT, seed=0, **kw)
    generate(tmp_path / "b", ROBOT, seed=1, **kw)
    sc = scenes(ROBOT, cfg, N_EL)
    assert sc["mask"].all()  # min_count = max_count: every slot is placed
    for d in ("a", "b"):
        T = TorchcontDataset(tmp_path / d).tensors
        for f in FIELDS:
            assert torch.equal(T[f"obstacles.{f}"], sc[f][T["scene"]])  # every sample carries its scene
        pad = 0.5 * ROBOT.diameter
        assert not inside_reference(*[T[f"obstacles.{f}"] for f in FIELDS], T["targets"], pad).any()
    a, b = TorchcontDataset(tmp_path / "a"), TorchcontDataset(tmp_path / "b")
    assert not torch.equal(a.tensors["targets"][:3], b.tensors["targets"][:3])
    both = TorchcontDataset([tmp_path / "a", tmp_path / "b"])  # same scenes, other targets: may be mixed
    assert len(both) == len(a) + len(b)
    # a stored contact solution, with its multipliers, warm-starts a nearby solve in the same scene
    T = both.tensors
    P = T["targets"] + torch.tensor([3.0, -2.0, 2.0], dtype=torch.float64)
    scene = T["scene"]
    start = ws.dataset_start(both, P, scene)
    assert torch.equal(start.contact_multipliers, T["contact_multipliers"])  # the nearest is the sample itself
    cyl = both.cylinders()
    warm = tc.solve(ROBOT, P, N_EL, obstacles=cyl, init=start)
    cold = tc.solve(ROBOT, P, N_EL, obstacles=cyl)
    assert warm.converged.all() and cold.converged.all()
    assert (warm.tip - P).norm(dim=1).max() < 1e-6 and warm.penetration.max() < 1e-2
    # cheaper on more samples than dearer (a warm start that fails is re-solved cold, and its
    # iterations then count both attempts)
    assert (warm.iterations < cold.iterations).sum() > (warm.iterations > cold.iterations).sum()
    assert warm.iterations.median() <= cold.iterations.median()


def test_free_format_is_unchanged_and_mixing_obstacles_is_refused(full, tmp_path):
    # stream 0 of the chunk generator is the free-space datasets' (seed, chunk) seeding
    state = np.random.SeedSequence([7, 2]).generate_state(1, dtype=np.uint64)[0]
    g = torch.Generator().manual_seed(int(state) & ((1 << 63) - 1))
    assert torch.equal(torch.rand(4, generator=chunk_generator(7, 2)), torch.rand(4, generator=g))
    assert not torch.equal(
        torch.rand(4, generator=chunk_generator(7, 2, 1)), torch.rand(4, generator=chunk_generator(7, 2))
    )
    free = tmp_path / "free"
    generate(free, ROBOT, samples=4, n_elements=N_EL, chunk=4, seed=5, progress=False)
    m = storage.read_manifest(free)
    assert m["identity"]["obstacles"] is None
    raw = storage.read_chunk(free / "chunks" / "chunk-000000.safetensors")
    assert set(raw) == set(storage.SAMPLE_FIELDS + storage.FAILED_FIELDS)  # no new arrays in free space
    ds = TorchcontDataset(free)
    assert set(ds.tensors) == set(storage.SAMPLE_FIELDS) and ds.obstacle_config is None
    with pytest.raises(ValueError, match="no obstacle"):
        ds.cylinders()
    d, _ = full
    with pytest.raises(ValueError, match="other obstacles"):
        TorchcontDataset([d, free])
    with pytest.raises(ValueError, match="obstacles"):  # resuming with another obstacle config
        generate(d, ROBOT, **{**KW, "obstacles": ObstacleConfig(max_count=3)})
    with pytest.raises(ValueError, match="fields must be among"):
        TorchcontDataset(free, fields=("contacts",))
    assert set(TorchcontDataset(d, fields=("targets", "contacts")).tensors) == {"targets", "contacts"}


def test_obstacle_config_validation_and_sampler_keep_out():
    for bad in (
        dict(max_count=0),
        dict(min_count=4),
        dict(p_block=1.5),
        dict(radius_mm=(0.0, 1.0)),
        dict(tries=0),
        dict(scenes=-1),
    ):
        with pytest.raises(ValueError, match="ObstacleConfig"):
            ObstacleConfig(**bad)
    assert ObstacleConfig.from_dict(json.loads(json.dumps(ObstacleConfig().__dict__))) == ObstacleConfig()
    # a keep-out point on the backbone itself: no blocking cylinder may be placed over it
    bb = (
        torch.stack([torch.zeros(11), torch.zeros(11), -torch.linspace(0, 1000, 11)], -1)
        .double()[None]
        .repeat(64, 1, 1)
    )
    keep = bb[:, 3:9]  # the middle of the backbone, where slot 0 would go
    o = sample_cylinders(torch.Generator().manual_seed(1), ObstacleConfig(max_count=1, min_count=1), bb, keep, 20.0)
    args = [o[f] for f in FIELDS]
    for j in range(keep.shape[1]):
        assert not inside_reference(*args, keep[:, j], 20.0).any()
    assert o["mask"].double().mean() < 1  # some samples found no placement within `tries`


def _parser():
    p = argparse.ArgumentParser()
    cli.add_parser(p.add_subparsers(dest="command"))
    return p


def test_cli_obstacles_and_info_contact_share(tmp_path, capsys):
    p = _parser()
    out = tmp_path / "cli"
    args = ["dataset", "generate", "--out", str(out), "--samples", "4", "--elements", "6", "--no-progress"]
    assert cli.run(p.parse_args(args + ["--obstacles", "2", "--scenes", "2"])) == 0
    assert "in contact" in capsys.readouterr().out
    assert cli.run(p.parse_args(["dataset", "info", str(out), "--json"])) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["obstacles"]["max_count"] == 2 and info["obstacles"]["scenes"] == 2
    ds = TorchcontDataset(out)
    assert info["in_contact"] == int(ds.tensors["contacts"].flatten(1).any(1).sum())
    assert cli.run(p.parse_args(["dataset", "info", str(out)])) == 0
    assert "in contact:" in capsys.readouterr().out
    assert cli.run(p.parse_args(args + ["--out", str(tmp_path / "x"), "--scenes", "2"])) == 2
    assert "--scenes needs --obstacles" in capsys.readouterr().err
    assert cli.run(p.parse_args(args + ["--out", str(tmp_path / "y"), "--obstacles", "-1"])) == 2


def test_a_given_scene_is_every_samples_obstacles_and_the_cli_reads_it(tmp_path, capsys):
    e31, side = tc.Cylinder.preset("paper-e3.1"), tc.Cylinder((-250.0, 0.0, -700.0), (0.0, 1.0, 0.0), 60.0, 400.0)
    cfg = ObstacleConfig(max_count=3, scenes=1, cylinders=(e31, (-250.0, 0.0, -700.0, 0.0, 2.0, 0.0, 60.0, 400.0)))
    assert cfg.cylinders[1] == (-250.0, 0.0, -700.0, 0.0, 1.0, 0.0, 60.0, 400.0)  # validated, axis normalised
    assert ObstacleConfig.from_dict(json.loads(json.dumps(cfg.__dict__))) == cfg
    sc = scenes(ROBOT, cfg, N_EL)
    want = tc.Cylinders.from_obstacles([e31, side], 1)
    assert sc["mask"].tolist() == [[True, True, False]]  # the third slot stays empty
    assert torch.equal(sc["point"][:, :2], want.point) and torch.equal(sc["direction"][:, :2], want.direction)
    assert sc["length"][0, 0] == float("inf") and sc["length"][0, 1] == 400.0
    generate(tmp_path / "a", ROBOT, samples=6, n_elements=N_EL, seed=3, chunk=6, progress=False, obstacles=cfg)
    T = TorchcontDataset(tmp_path / "a").tensors
    for f in FIELDS:
        assert torch.equal(T[f"obstacles.{f}"], sc[f].expand_as(T[f"obstacles.{f}"]))
    assert not inside_reference(*[T[f"obstacles.{f}"] for f in FIELDS], T["targets"], 0.5 * ROBOT.diameter).any()
    # drawn scenes keep the identity (and the hash) they had before the field existed
    from torchcont.data.generate import identity
    from torchcont.data.sampling import SamplingConfig

    drawn = identity(ROBOT, 6, N_EL, 0, 6, SamplingConfig(), tc.LMConfig(), ObstacleConfig(scenes=2))
    given = identity(ROBOT, 6, N_EL, 0, 6, SamplingConfig(), tc.LMConfig(), cfg)
    assert "cylinders" not in drawn["obstacles"] and len(given["obstacles"]["cylinders"]) == 2
    for bad, match in (
        (dict(max_count=1, scenes=1, cylinders=(e31, e31)), "more than max_count=1"),
        (dict(max_count=1, cylinders=(e31,)), "needs scenes=1"),
        (dict(max_count=1, scenes=1, cylinders=((0.0, 0.0, 1.0),)), r"\(px, py, pz, dx, dy, dz, radius, length\)"),
        (dict(max_count=1, scenes=1, cylinders=((0.0, 0.0, 0.0, 0.0, 0.0, 1.0, -5.0, None),)), "radius"),
    ):
        with pytest.raises(ValueError, match=match):
            ObstacleConfig(**bad)
    # the CLI: --scene FILE.json
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps([{"point": [0.0, 0.0, -377.9], "direction": [0.0, 1.0, 1.42], "radius": 70.0}]))
    p = _parser()
    args = ["dataset", "generate", "--samples", "4", "--elements", "6", "--chunk", "4", "--no-progress"]
    assert cli.run(p.parse_args(args + ["--out", str(tmp_path / "c"), "--obstacles", "1", "--scene", str(scene)])) == 0
    ds = TorchcontDataset(tmp_path / "c")
    assert ds.obstacle_config.cylinders == ObstacleConfig(max_count=1, scenes=1, cylinders=(e31,)).cylinders
    capsys.readouterr()
    for extra, match in (
        (["--scene", str(scene)], "--scene needs --obstacles"),
        (["--obstacles", "1", "--scenes", "2", "--scene", str(scene)], "and no --scenes"),
        (["--obstacles", "1", "--scene", str(tmp_path / "none.json")], "none.json: cannot read it (No such file"),
    ):
        assert cli.run(p.parse_args(args + ["--out", str(tmp_path / "x")] + extra)) == 2
        err = capsys.readouterr().err
        assert match in err and err.count("\n") == 1
    bad = args + ["--out", str(tmp_path / "x"), "--obstacles", "1", "--scene", str(scene)]
    holds_base = '[{"point": [0, 0, 0], "direction": [0, 1, 0], "radius": 50}]'  # every target INFEASIBLE
    for text, match in (
        ("{", "not JSON"),
        ('[{"point": [0, 0]}]', "must be an object"),
        ("[]", "non-empty"),
        (holds_base, "scene cylinder 0 holds the robot's base"),
    ):
        scene.write_text(text)
        assert cli.run(p.parse_args(bad)) == 2
        assert match in capsys.readouterr().err
