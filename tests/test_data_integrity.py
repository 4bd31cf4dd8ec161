"""Dataset integrity (issue 25): every chunk carries a content hash that catches any changed byte,
in reads, ``dataset info`` and resume; damaged manifests and hostile ``--robot``/``--device`` input
end in one line and exit 2."""

import argparse
import functools
import json
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import torchcont as tc
from torchcont.data import TorchcontDataset, cli, generate, storage

torch.set_num_threads(1)
ROBOT = tc.Robot.paper()
KW = dict(samples=6, n_elements=4, seed=1, chunk=3, progress=False)  # 2 chunks of 3 targets


def _parser():
    p = argparse.ArgumentParser()
    cli.add_parser(p.add_subparsers(dest="command"))
    return p


def chunk_file(d: Path, k: int = 0) -> Path:
    return Path(d) / "chunks" / storage.chunk_name(k)


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    d = tmp_path_factory.mktemp("ds")
    assert generate(d, ROBOT, **KW).complete
    return d


@functools.cache
def sealed_chunk() -> bytes:
    t = {"a": torch.arange(6, dtype=torch.float64).reshape(2, 3), "b": torch.tensor([True, False])}
    meta = {"format": storage.FORMAT, "chunk": "0", storage.CONTENT_HASH: "0" * 64}
    return storage.safetensors_bytes(t, meta)


def test_a_written_chunk_verifies_and_is_readable(ds):
    raw = chunk_file(ds).read_bytes()
    assert storage.verify_chunk_bytes(raw) is True
    assert storage.CONTENT_HASH in storage.chunk_header(chunk_file(ds))
    assert len(TorchcontDataset(ds)) > 0


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_any_single_flipped_byte_is_detected(data):
    raw = sealed_chunk()
    i = data.draw(st.integers(0, len(raw) - 1), label="byte")
    mask = data.draw(st.integers(1, 255), label="xor")
    bad = raw[:i] + bytes([raw[i] ^ mask]) + raw[i + 1 :]
    with pytest.raises(ValueError, match="corrupt"):
        storage.verify_chunk_bytes(bad)


def test_every_byte_of_a_real_chunk_is_covered(ds):
    raw = chunk_file(ds).read_bytes()
    for i in range(0, len(raw), max(1, len(raw) // 400)):  # ~400 positions across header and data
        with pytest.raises(ValueError, match="corrupt"):
            storage.verify_chunk_bytes(raw[:i] + bytes([raw[i] ^ 0x01]) + raw[i + 1 :])
    with pytest.raises(ValueError, match="corrupt"):
        storage.verify_chunk_bytes(raw[:-1])  # truncated


def _flip_data_byte(f: Path) -> None:
    raw = bytearray(f.read_bytes())
    raw[-5] ^= 0x10  # in the last tensor's data: the header still parses
    f.write_bytes(bytes(raw))


def test_info_reports_a_corrupt_chunk_and_resume_regenerates_it(ds, tmp_path, capsys):
    d = tmp_path / "copy"
    assert generate(d, ROBOT, **KW).complete
    good = chunk_file(d, 1).read_bytes()
    assert good == chunk_file(ds, 1).read_bytes()  # deterministic
    _flip_data_byte(chunk_file(d, 1))
    p = _parser()
    assert cli.run(p.parse_args(["dataset", "info", str(d)])) == 1
    out = capsys.readouterr()
    assert "CORRUPT: 1 chunks (1)" in out.out and "content hash does not match" in out.err
    assert cli.run(p.parse_args(["dataset", "info", str(d), "--json"])) == 1
    info = json.loads(capsys.readouterr().out)
    assert list(info["chunks_corrupt"]) == ["1"] and not info["complete"] and info["chunks_present"] == 1
    with pytest.raises(ValueError, match="corrupt.*regenerate"):
        TorchcontDataset(d)
    with pytest.warns(UserWarning, match="regenerating chunk 1"):
        s = generate(d, ROBOT, **KW)
    assert s.chunks_written == 1 and s.chunks_regenerated == 1 and s.complete
    assert chunk_file(d, 1).read_bytes() == good
    assert cli.run(p.parse_args(["dataset", "info", str(d)])) == 0
    capsys.readouterr()


def test_chunks_without_a_hash_load_with_a_warning(ds, tmp_path, capsys):
    """Chunks written before content hashes: read (unverified) with a warning, counted by info."""
    d = tmp_path / "old"
    assert generate(d, ROBOT, **KW).complete
    for k in range(2):
        t = storage.read_chunk(chunk_file(d, k))
        meta = {key: v for key, v in storage.chunk_header(chunk_file(d, k)).items() if key != storage.CONTENT_HASH}
        chunk_file(d, k).write_bytes(storage.safetensors_bytes(t, meta))
    assert storage.verify_chunk_bytes(chunk_file(d, 0).read_bytes()) is False
    with pytest.warns(UserWarning, match="no content hash"):
        assert len(TorchcontDataset(d)) == len(TorchcontDataset(ds))
    assert cli.run(_parser().parse_args(["dataset", "info", str(d), "--json"])) == 0
    assert json.loads(capsys.readouterr().out)["chunks_unverified"] == 2
    with pytest.warns(UserWarning, match="no content hash"):
        s = generate(d, ROBOT, **KW)  # resume keeps them (nothing is corrupt) and says they are unverified
    assert s.chunks_written == 0 and s.chunks_regenerated == 0


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda m: m.pop("identity"), "no 'identity' object"),
        (lambda m: m["identity"].pop("chunks"), r"identity lacks \['chunks'\]"),
        (lambda m: m["identity"].update(seed="3"), "identity.seed must be an integer"),
        (lambda m: m["identity"].update(chunks=99), "identity.chunks does not match"),
        (lambda m: m.update(identity=[1]), "no 'identity' object"),
    ],
)
def test_a_damaged_manifest_is_one_line_and_exit_2(ds, tmp_path, capsys, edit, message):
    d = tmp_path / "m"
    (d / "chunks").mkdir(parents=True)
    m = json.loads((ds / "manifest.json").read_text())
    edit(m)
    (d / "manifest.json").write_text(json.dumps(m))
    assert cli.run(_parser().parse_args(["dataset", "info", str(d)])) == 2
    err = capsys.readouterr().err
    assert err.startswith("torchcont: error:") and err.count("\n") == 1 and message.split("\\")[0][:12] in err
    with pytest.raises(ValueError, match=message):
        storage.read_manifest(d)


@pytest.mark.parametrize(
    "text, message",
    [
        ("[" * 100_000 + "]" * 100_000, "nested more than 64 levels"),
        ('{"length": 1e999}', "out of the float64 range"),
        ('{"length": NaN}', "not a finite number"),
        ('{"length": "300"}', "length must be a finite number, got '300'"),
        ('{"length": true}', "length must be a finite number, got True"),
        ('{"lenght": 500}', r"unknown fields \['lenght'\]"),
        ("[500]", "must be a JSON object"),
    ],
)
def test_hostile_robot_files_are_one_line_and_exit_2(tmp_path, capsys, text, message):
    f = tmp_path / "robot.json"
    f.write_text(text)
    argv = ["dataset", "generate", "--out", str(tmp_path / "o"), "--samples", "2", "--robot", str(f)]
    assert cli.run(_parser().parse_args(argv)) == 2
    err = capsys.readouterr().err
    assert err.startswith("torchcont: error: robot file") and err.count("\n") == 1
    import re

    assert re.search(message, err)


@pytest.mark.parametrize("device", ["bogus", "cuda:99", "gpu"])
def test_a_bad_device_is_one_line_and_exit_2(tmp_path, capsys, device):
    argv = ["dataset", "generate", "--out", str(tmp_path / "o"), "--samples", "2", "--device", device]
    assert cli.run(_parser().parse_args(argv)) == 2
    err = capsys.readouterr().err
    assert err.startswith("torchcont: error: --device") and err.count("\n") == 1
