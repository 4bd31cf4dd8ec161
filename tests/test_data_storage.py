"""Dataset files: atomic, resumable, shardable writes and the Dataset that reads them (torchcont.data)."""

import argparse
import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import torch

import torchcont as tc
from torchcont.data import TorchcontDataset, cli, generate, parse_shard, storage
from torchcont.data.generate import chunk_targets, identity
from torchcont.data.sampling import SamplingConfig
from torchcont.model import rod

torch.set_num_threads(1)
ROBOT = tc.Robot.paper()
KW = dict(samples=20, n_elements=8, seed=3, chunk=8, progress=False)  # 3 chunks: 8, 8, 4 targets


def chunk_bytes(path: Path) -> dict[str, bytes]:
    return {f.name: f.read_bytes() for f in sorted((Path(path) / "chunks").iterdir())}


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    d = tmp_path_factory.mktemp("full")
    s = generate(d, ROBOT, **KW)
    assert s.complete and s.chunks_written == 3 and s.attempted == 20
    return d


def test_stored_solutions_are_physical(full):
    ds = TorchcontDataset(full)
    assert len(ds) == 20 and ds.n_elements == 8 and ds.robot == ROBOT
    T = ds.tensors
    # the stored shape reproduces the stored positions and puts the tip on the target
    pos = rod.positions(T["quaternions"], ROBOT.length / 8, torch.zeros(3, dtype=torch.float64))
    assert torch.allclose(pos, T["positions"], atol=1e-9)
    assert (T["positions"][:, -1] - T["targets"]).norm(dim=1).max() < 1e-6
    assert torch.allclose(T["quaternions"].norm(dim=-1), torch.ones(20, 9, dtype=torch.float64))
    assert (T["status"] == int(tc.Status.CONVERGED)).all()
    # targets are the ones of the chunk generators, in order; global indices 0..19
    ident = ds.identity
    assert torch.equal(T["targets"], torch.cat([chunk_targets(ROBOT, ident, k) for k in range(3)]))
    assert torch.equal(T["index"], torch.arange(20))
    item = ds[5]
    assert item["quaternions"].shape == (9, 4) and torch.equal(item["targets"], T["targets"][5])


def test_resume_gives_the_same_bytes_as_an_uninterrupted_run(full, tmp_path):
    s1 = generate(tmp_path, ROBOT, **KW, max_chunks=1)
    assert s1.chunks_written == 1 and not s1.complete
    s2 = generate(tmp_path, ROBOT, **KW)
    assert s2.chunks_written == 2 and s2.chunks_skipped == 1 and s2.complete and s2.attempted == 20
    assert chunk_bytes(tmp_path) == chunk_bytes(full)
    s3 = generate(tmp_path, ROBOT, **KW)  # nothing left to do
    assert s3.chunks_written == 0 and s3.chunks_skipped == 3


def test_a_kill_during_a_write_leaves_no_corrupt_file(full, tmp_path, monkeypatch):
    def killed(tmp: Path):
        if "chunk-000001" in tmp.name:
            # the temporary file is complete on disk when the "kill" comes
            assert tmp.stat().st_size > 0
            raise KeyboardInterrupt("simulated kill after the temporary file was written")

    monkeypatch.setattr(storage, "_before_replace", killed)
    with pytest.raises(KeyboardInterrupt):
        generate(tmp_path, ROBOT, **KW)
    names = sorted(f.name for f in (tmp_path / "chunks").iterdir())
    assert names == ["chunk-000000.safetensors"]  # chunk 1 never became visible
    # a real kill -9 leaves the temporary file behind: plant a garbage one
    stale = tmp_path / "chunks" / ".chunk-000001.safetensors.99999.tmp"
    stale.write_bytes(b"half a file")
    with pytest.raises(ValueError, match="incomplete"):
        TorchcontDataset(tmp_path)
    assert len(TorchcontDataset(tmp_path, allow_incomplete=True)) == 8
    monkeypatch.setattr(storage, "_before_replace", lambda tmp: None)
    s = generate(tmp_path, ROBOT, **KW)
    assert s.chunks_skipped == 1 and s.complete
    assert not stale.exists()
    assert chunk_bytes(tmp_path) == chunk_bytes(full)


def test_shards_are_disjoint_and_together_the_whole(full, tmp_path):
    parts = []
    for i in range(2):
        d = tmp_path / f"part{i}"
        s = generate(d, ROBOT, **KW, shard=(i, 2))
        assert not s.complete
        parts.append(chunk_bytes(d))
    assert set(parts[0]).isdisjoint(parts[1])
    assert {**parts[0], **parts[1]} == chunk_bytes(full)
    # the same two shards written into one directory give the complete dataset
    same = tmp_path / "same"
    generate(same, ROBOT, **KW, shard=(1, 2))
    s = generate(same, ROBOT, **KW, shard=(0, 2))
    assert s.complete
    assert chunk_bytes(same) == chunk_bytes(full)
    assert len(TorchcontDataset(same)) == 20


def test_shard_parsing_and_torchrun_environment():
    assert parse_shard("1/3") == (1, 3)
    assert parse_shard(None, {"RANK": "2", "WORLD_SIZE": "4"}) == (2, 4)
    assert parse_shard("0/2", {"RANK": "2", "WORLD_SIZE": "4"}) == (0, 2)  # explicit wins
    assert parse_shard(None, {}) == (0, 1)
    for bad in ("3/3", "1", "a/b", "-1/2", "0/0"):
        with pytest.raises(ValueError, match="shard"):
            parse_shard(bad, {})
    assert storage.shard_chunks(7, (1, 3)) == [1, 4]


def test_mixed_or_foreign_data_is_refused(full, tmp_path):
    other_n = tmp_path / "n4"
    s = generate(other_n, ROBOT, **{**KW, "n_elements": 4})
    # n = 4 is too coarse for some of these targets: they are recorded as failures, not served
    ds4 = TorchcontDataset(other_n)
    assert s.failed > 0 and len(ds4) == s.kept == 20 - s.failed
    failed = torch.cat([storage.read_chunk(f)["failed_targets"] for f in sorted((other_n / "chunks").iterdir())])
    assert failed.shape == (s.failed, 3) and s.coverage.failed == s.failed
    again = tc.solve(ROBOT, failed, 4)
    assert not again.converged.any()
    with pytest.raises(ValueError, match="n_elements"):
        TorchcontDataset([full, other_n])
    heavy = dataclasses.replace(ROBOT, weight_per_length=0.005)
    other_robot = tmp_path / "heavy"
    generate(other_robot, heavy, **KW)
    with pytest.raises(ValueError, match="another robot"):
        TorchcontDataset([full, other_robot])
    with pytest.raises(ValueError, match="same dataset"):
        TorchcontDataset([full, full])
    other_seed = tmp_path / "seed4"
    generate(other_seed, ROBOT, **{**KW, "seed": 4})
    both = TorchcontDataset([full, other_seed])
    assert len(both) == 40
    # resuming into a directory made with other settings
    with pytest.raises(ValueError, match="seed"):
        generate(full, ROBOT, **{**KW, "seed": 5})
    # a chunk file copied in from another dataset
    shutil.copy(other_seed / "chunks" / "chunk-000000.safetensors", other_robot / "chunks" / "chunk-000000.safetensors")
    with pytest.raises(ValueError, match="another dataset"):
        TorchcontDataset(other_robot)
    with pytest.raises(FileNotFoundError, match="manifest"):
        TorchcontDataset(tmp_path)


def test_free_space_resume_across_a_change_of_the_contact_defaults(full, tmp_path):
    # audit9 F5: a free-space dataset begun under other contact settings (the defaults before the active-set
    # finish) resumes: contact settings never run without obstacles. It keeps its own identity and hash.
    before = tc.LMConfig(contact=tc.ContactConfig(method="table2", descent=False))
    s1 = generate(tmp_path, ROBOT, **KW, solver=before, max_chunks=1)
    assert s1.chunks_written == 1 and not s1.complete
    manifest = (tmp_path / "manifest.json").read_text()
    s2 = generate(tmp_path, ROBOT, **KW)  # today's defaults
    assert s2.chunks_skipped == 1 and s2.chunks_written == 2 and s2.complete
    assert (tmp_path / "manifest.json").read_text() == manifest
    a, b = TorchcontDataset(tmp_path).tensors, TorchcontDataset(full).tensors
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # any other solver field is still refused
    with pytest.raises(ValueError, match=r"differ: solver"):
        generate(tmp_path, ROBOT, **KW, solver=tc.LMConfig(max_iterations=7))
    # the same samples under other contact settings are one dataset when read together too (audit10 F1)
    with pytest.raises(ValueError, match="same dataset"):
        TorchcontDataset([full, tmp_path])


def test_obstacle_identities_differing_in_contact_settings_are_refused(tmp_path):
    from torchcont.data.obstacles import ObstacleConfig

    old = identity(ROBOT, 20, 4, 3, 8, SamplingConfig(), tc.LMConfig(contact=tc.ContactConfig(method="table2")),
                   ObstacleConfig(max_count=1))  # fmt: skip
    new = identity(ROBOT, 20, 4, 3, 8, SamplingConfig(), tc.LMConfig(), ObstacleConfig(max_count=1))
    storage.open_or_create(tmp_path, old, {})
    with pytest.raises(ValueError, match=r"differ: solver"):
        storage.open_or_create(tmp_path, new, {})
    assert storage.open_or_create(tmp_path, old, {})["identity"] == old
    free_old = identity(ROBOT, 20, 4, 3, 8, SamplingConfig(), tc.LMConfig(contact=tc.ContactConfig(method="table2")))
    free_new = identity(ROBOT, 20, 4, 3, 8, SamplingConfig(), tc.LMConfig())
    assert storage.same_content(free_old, free_new) and not storage.same_content(old, new)
    assert not storage.same_content(free_old, {**free_new, "torchcont_version": "9.9"})


def test_identity_is_json_and_hash_is_stable():
    a = identity(ROBOT, 20, 4, 3, 8, SamplingConfig(), tc.LMConfig())
    assert a == json.loads(json.dumps(a)) and a["chunks"] == 3 and a["obstacles"] is None
    assert storage.identity_hash(a) == storage.identity_hash(dict(reversed(list(a.items()))))
    b = identity(ROBOT, 20, 4, 3, 8, SamplingConfig(margin=0.1), tc.LMConfig())
    assert storage.identity_hash(a) != storage.identity_hash(b)


def test_safetensors_writer_is_canonical_and_readable():
    from safetensors.torch import load

    t = {"b": torch.arange(3), "a": torch.randn(2, 2, dtype=torch.float64), "e": torch.zeros(0, 3, dtype=torch.float64)}
    raw = storage.safetensors_bytes(t, {"z": "1", "y": "2"})
    assert raw == storage.safetensors_bytes(dict(reversed(list(t.items()))), {"y": "2", "z": "1"})
    back = load(raw)
    assert all(torch.equal(back[k], v) for k, v in t.items())
    assert int.from_bytes(raw[:8], "little") % 8 == 0


def _parser():
    p = argparse.ArgumentParser()
    cli.add_parser(p.add_subparsers(dest="command"))
    return p


def test_cli_generate_and_info(tmp_path, capsys):
    p = _parser()
    out = tmp_path / "cli"
    args = p.parse_args(
        ["dataset", "generate", "--out", str(out), "--samples", "6", "--elements", "3", "--chunk", "4", "--no-progress"]
    )
    assert cli.run(args) == 0
    text = capsys.readouterr().out
    assert "6 attempted" in text and "complete" in text and "r/L" in text
    assert cli.run(p.parse_args(["dataset", "info", str(out), "--json"])) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["kept"] + info["failed"] == 6 and info["complete"] and info["n_elements"] == 3
    bad = p.parse_args(["dataset", "generate", "--out", str(out), "--samples", "6", "--shard", "2/2"])
    assert cli.run(bad) == 2
    assert "torchcont: error: shard" in capsys.readouterr().err
    clash = p.parse_args(["dataset", "generate", "--out", str(out), "--samples", "7", "--no-progress"])
    assert cli.run(clash) == 2
    assert "other settings" in capsys.readouterr().err
    assert cli.run(p.parse_args(["dataset", "info", str(tmp_path / "nothing")])) == 2


def test_cli_robot_file_and_unavailable_device(tmp_path, capsys):
    p = _parser()
    robot_file = tmp_path / "robot.json"
    robot_file.write_text(json.dumps({"length": 500.0, "weight_per_length": 0.002}))
    out = tmp_path / "short"
    args = ["dataset", "generate", "--out", str(out), "--samples", "4", "--elements", "8", "--no-progress"]
    assert cli.run(p.parse_args(args + ["--robot", str(robot_file)])) == 0
    ds = TorchcontDataset(out)
    assert ds.robot.length == 500.0 and ds.robot.weight_per_length == 0.002
    assert (ds.tensors["targets"].norm(dim=1) <= 0.95 * 500.0 + 1e-9).all()
    capsys.readouterr()
    robot_file.write_text(json.dumps({"lenght": 500.0}))
    assert cli.run(p.parse_args(args + ["--robot", str(robot_file)])) == 2
    assert "torchcont: error:" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert cli.run(p.parse_args(args + ["--device", "cuda"])) == 2
        assert "CUDA is not available" in capsys.readouterr().err


def test_generate_cli_names_the_bad_option_and_sets_threads(tmp_path, capsys, monkeypatch):
    """One line naming the option and its value; ``--threads`` applies to the run and is restored after it."""
    import torch

    from torchcont.cli import main

    assert main(["dataset", "generate", "--out", str(tmp_path / "a"), "--samples", "0"]) == 2
    assert capsys.readouterr().err.strip() == "torchcont: error: --samples must be ≥ 1, got 0"
    assert main(["dataset", "generate", "--out", str(tmp_path / "a"), "--samples", "4", "--threads", "-1"]) == 2
    assert "--threads must be ≥ 0, got -1" in capsys.readouterr().err
    import importlib

    gen = importlib.import_module("torchcont.data.generate")  # the module (the package exports the function)
    outer = torch.get_num_threads()
    torch.set_num_threads(2)  # so that the run's one thread is the option's doing
    before, seen, real = torch.get_num_threads(), [], gen.generate

    def spy(*a, **k):
        seen.append(torch.get_num_threads())
        return real(*a, **k)

    monkeypatch.setattr(gen, "generate", spy)
    argv = ["dataset", "generate", "--out", str(tmp_path / "b"), "--samples", "8", "--chunk", "4", "--threads", "1"]
    assert main(argv + ["--no-progress"]) == 0
    assert main(argv + ["--no-progress"]) == 0  # everything on disk: no solve, no "nan solves/s"
    after = torch.get_num_threads()
    torch.set_num_threads(outer)
    assert seen == [1, 1] and after == before == 2
    assert "nothing left to solve" in capsys.readouterr().out
