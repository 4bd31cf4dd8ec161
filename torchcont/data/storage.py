"""On-disk format of torchcont datasets: safetensors chunk files and a JSON manifest.

Layout of a dataset directory (see ``docs/data.md``)::

    DIR/manifest.json                    identity (robot, n, solver, sampling, seed, layout) + creation info
    DIR/chunks/chunk-000000.safetensors  one file per chunk of targets, written atomically
    DIR/progress/shard-0-of-1.json       per-shard log: chunks done, kept, failed, seconds

The identity part of the manifest decides everything that goes into the files; a chunk file holds
only arrays that are a deterministic function of (identity, chunk index), and the SHA-256 of the
identity in its header. Timings and dates live outside the chunk files, so that a resumed run and an
uninterrupted one give byte-identical chunk files.

Every file is written to a temporary name in the same directory, flushed and fsynced, then renamed
over its final name with :func:`os.replace` (atomic on POSIX): a run killed at any point leaves
complete files and, at worst, a ``.tmp`` file that is ignored and removed on the next run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import re
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor

from .. import _io
from ..model.robot import Robot

FORMAT = "torchcont-dataset"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
CHUNK_DIR = "chunks"
PROGRESS_DIR = "progress"
_CHUNK_RE = re.compile(r"^chunk-(\d{6})\.safetensors$")
CONTENT_HASH = "content_sha256"  # chunk header key: SHA-256 of the file (see verify_chunk_bytes)
_HASH_KEY = f'"{CONTENT_HASH}":"'.encode()
_UNSEALED = b"0" * 64
_IDENTITY_KEYS = ("robot", "n_elements", "samples", "chunk", "chunks", "seed", "sampling", "solver")
_UNHASHED_KEYS = {"format", "chunk", "identity_sha256", "kept", "failed"}  # chunks written before the hash

# Per-sample arrays of a chunk file (converged samples only), with their shapes for n elements.
SAMPLE_FIELDS = (
    "index",  # (K,) int64: global sample index chunk·C + j (the j-th target drawn for the chunk)
    "targets",  # (K, 3) mm
    "quaternions",  # (K, n+1, 4)
    "positions",  # (K, n+1, 3) mm
    "tip_force",  # (K, 3) N
    "contact_forces",  # (K, n+1, 3) N
    "iterations",  # (K,) int64
    "status",  # (K,) int64 (Status.CONVERGED)
    "residual",  # (K,)
    "tip_error",  # (K,) mm
)
# Attempted but not converged: kept for coverage reports, never served by the Dataset.
FAILED_FIELDS = ("failed_index", "failed_targets", "failed_status")
# Datasets with obstacles (identity.obstacles not null) add, per converged sample (M = max_count):
OBSTACLE_SAMPLE_FIELDS = (
    "obstacles.point",  # (K, M, 3) mm
    "obstacles.direction",  # (K, M, 3) unit
    "obstacles.radius",  # (K, M) mm, before the solver's inflation by d/2
    "obstacles.length",  # (K, M) mm
    "obstacles.mask",  # (K, M) bool: the slot holds a cylinder
    "contacts",  # (K, n+1, M) bool
    "contact_multipliers",  # (K, M, 2n) N
    "penetration",  # (K,) mm
    "outer_iterations",  # (K,) int64
)
SCENE_FIELDS = ("scene",)  # (K,) int64, scene datasets only (identity.obstacles.scenes > 0)
OBSTACLE_FAILED_FIELDS = tuple(f"failed_{f}" for f in OBSTACLE_SAMPLE_FIELDS[:5])  # + failed_scene


def sample_fields(identity: dict) -> tuple[str, ...]:
    """The per-sample fields served for a dataset with this identity (free space: SAMPLE_FIELDS)."""
    obstacles = identity.get("obstacles")
    if not obstacles:
        return SAMPLE_FIELDS
    return SAMPLE_FIELDS + OBSTACLE_SAMPLE_FIELDS + (SCENE_FIELDS if obstacles.get("scenes") else ())


def chunk_name(k: int) -> str:
    return f"chunk-{k:06d}.safetensors"


def parse_shard(text: str | None, env: dict | None = None) -> tuple[int, int]:
    """The shard (i, N) from ``--shard i/N``, else from torchrun's RANK/WORLD_SIZE, else (0, 1).

    Example:
        >>> parse_shard("2/4"), parse_shard(None, {"RANK": "1", "WORLD_SIZE": "3"}), parse_shard(None, {})
        ((2, 4), (1, 3), (0, 1))
    """
    env = os.environ if env is None else env
    if text is None:
        if "RANK" in env and "WORLD_SIZE" in env:
            text = f"{env['RANK']}/{env['WORLD_SIZE']}"
        else:
            return 0, 1
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if not m:
        raise ValueError(f"shard must look like i/N with integers 0 ≤ i < N, got {text!r}")
    i, n = int(m.group(1)), int(m.group(2))
    if n < 1 or not (0 <= i < n):
        raise ValueError(f"shard must satisfy 0 ≤ i < N and N ≥ 1, got {i}/{n}")
    return i, n


def shard_chunks(n_chunks: int, shard: tuple[int, int]) -> list[int]:
    """Chunks of shard (i, N): k ≡ i (mod N). Disjoint across i; together all chunks."""
    i, n = shard
    return list(range(i, n_chunks, n))


def identity_hash(identity: dict) -> str:
    """SHA-256 of the canonical JSON of the manifest's identity."""
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()


# ------------------------------------------------------------------------------------------------
# Atomic writes
# ------------------------------------------------------------------------------------------------


def _before_replace(tmp: Path) -> None:
    """Hook between writing the temporary file and renaming it (tests raise here to simulate a kill)."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (:func:`torchcont._io.atomic_write_bytes`), with the
    test hook :func:`_before_replace` between the write and the rename."""
    _io.atomic_write_bytes(path, data, before_replace=lambda tmp: _before_replace(tmp))


def atomic_write_json(path: Path, obj: dict) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode())


def remove_stale_temporaries(root: Path, names: Sequence[str]) -> int:
    """Remove leftover ``.NAME.*.tmp`` files of the given final names (a killed run's). Returns the count."""
    count = 0
    for name in names:
        for tmp in Path(root).glob(f".{name}.*.tmp"):
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
                count += 1
    return count


# ------------------------------------------------------------------------------------------------
# Manifest and chunk files
# ------------------------------------------------------------------------------------------------


def read_manifest(path: Path) -> dict:
    """The manifest of dataset directory ``path``.

    Raises:
        FileNotFoundError: no manifest.json there.
        ValueError: not a torchcont dataset or an unknown format version.
    """
    f = Path(path) / MANIFEST
    if not f.is_file():
        raise FileNotFoundError(f"{path} is not a torchcont dataset: {MANIFEST} not found")
    m = _io.json_object(_io.load_json(f, "dataset manifest"), str(f))
    if m.get("format") != FORMAT:
        raise ValueError(f"{f}: format must be {FORMAT!r}, got {m.get('format')!r:.40}")
    if m.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{f}: format_version {m.get('format_version')!r:.40} is not supported (expected {FORMAT_VERSION})"
        )
    ident = m.get("identity")
    if not isinstance(ident, dict):
        raise ValueError(f"{f}: no 'identity' object (the settings that made the dataset); the manifest is damaged")
    missing = [k for k in _IDENTITY_KEYS if k not in ident]
    if missing:
        raise ValueError(f"{f}: identity lacks {missing}; the manifest is damaged")
    for k in ("n_elements", "samples", "chunk", "chunks", "seed"):
        _io.integer(ident[k], f"{f}: identity.{k}", 0)
    for k in ("robot", "sampling", "solver"):
        _io.json_object(ident[k], f"{f}: identity.{k}")
    if ident["chunks"] != -(-ident["samples"] // max(ident["chunk"], 1)):
        raise ValueError(f"{f}: identity.chunks does not match samples and chunk; the manifest is damaged")
    if not isinstance(m.get("created", {}), dict):
        raise ValueError(f"{f}: 'created' must be a JSON object")
    return m


def same_content(old: dict, new: dict) -> bool:
    """Whether identities ``old`` and ``new`` make the same chunks: equal, or both free space and differing
    only in ``solver.contact`` (the contact settings never run without obstacles, so a free-space dataset
    begun before a change of the contact defaults is resumed, under its own identity)."""
    if old == new:
        return True
    if old.get("obstacles") is not None or new.get("obstacles") is not None:
        return False

    def without_contact(ident: dict) -> dict:
        solver = ident.get("solver")
        if not isinstance(solver, dict):
            return ident
        return {**ident, "solver": {k: v for k, v in solver.items() if k != "contact"}}

    return without_contact(old) == without_contact(new)


def open_or_create(path: Path, identity: dict, created: dict) -> dict:
    """Create the manifest of a new dataset, or check that an existing one makes the same chunks
    (:func:`same_content`). Returns the manifest on disk: its identity (and hash) is the dataset's, also
    where it differs from ``identity`` in the contact settings of a free-space dataset.

    Raises:
        ValueError: the directory holds a dataset made with other settings (the differing keys are named).
    """
    path = Path(path)
    f = path / MANIFEST
    manifest = {"format": FORMAT, "format_version": FORMAT_VERSION, "identity": identity, "created": created}
    if f.is_file():
        old = read_manifest(path)
        if not same_content(old["identity"], identity):
            keys = sorted(k for k in set(old["identity"]) | set(identity) if old["identity"].get(k) != identity.get(k))
            raise ValueError(
                f"{path} holds a dataset made with other settings (differ: {', '.join(keys)}); "
                "use a new --out directory or the original arguments"
            )
        return old
    (path / CHUNK_DIR).mkdir(parents=True, exist_ok=True)
    (path / PROGRESS_DIR).mkdir(parents=True, exist_ok=True)
    try:  # two shards may start at once: the first rename wins, both then hold the same identity
        atomic_write_json(f, manifest)
    except OSError:
        pass
    return read_manifest(path) if f.is_file() else manifest


_ST_DTYPES = {
    torch.float64: "F64",
    torch.float32: "F32",
    torch.float16: "F16",
    torch.bfloat16: "BF16",
    torch.int64: "I64",
    torch.int32: "I32",
    torch.int16: "I16",
    torch.int8: "I8",
    torch.uint8: "U8",
    torch.bool: "BOOL",
}


def safetensors_bytes(tensors: dict[str, Tensor], metadata: dict[str, str]) -> bytes:
    """Serialise to the safetensors format in a canonical byte order.

    The library's own writer orders the header keys of ``__metadata__`` by a per-process random
    hash (measured: identical tensors gave different file bytes in two runs), which breaks
    "resume gives byte-identical files". This writer follows the format (8-byte little-endian
    header size, JSON header, contiguous data, header padded with spaces to 8 bytes) with sorted
    JSON keys and tensors in order of (element size descending, name), so every offset stays
    aligned. Files are read back with ``safetensors.torch.load_file``.
    """
    if sys.byteorder != "little":
        raise RuntimeError("safetensors stores little-endian data; this writer supports little-endian hosts only")
    names = sorted(tensors, key=lambda k: (-tensors[k].element_size(), k))
    header: dict = {"__metadata__": {str(k): str(v) for k, v in metadata.items()}}
    blobs, offset = [], 0
    for name in names:
        t = tensors[name].detach().cpu().contiguous()
        if t.dtype not in _ST_DTYPES:
            raise TypeError(f"tensor {name!r} has dtype {t.dtype}, which safetensors cannot store")
        raw = t.view(torch.uint8).numpy().tobytes() if t.dtype != torch.bool else t.numpy().tobytes()
        header[name] = {
            "dtype": _ST_DTYPES[t.dtype],
            "shape": list(t.shape),
            "data_offsets": [offset, offset + len(raw)],
        }
        blobs.append(raw)
        offset += len(raw)
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    raw = len(text).to_bytes(8, "little") + text + b"".join(blobs)
    if CONTENT_HASH in metadata:  # seal: the hash of the whole file with the hash's own digits zeroed
        at = raw.index(_HASH_KEY) + len(_HASH_KEY)
        if raw[at : at + 64] != _UNSEALED:
            raise ValueError(f"metadata {CONTENT_HASH!r} must be the placeholder {_UNSEALED.decode()!r}")
        raw = raw[:at] + hashlib.sha256(raw).hexdigest().encode() + raw[at + 64 :]
    return raw


def verify_chunk_bytes(raw: bytes, name: str = "chunk") -> bool:
    """Check a chunk file's bytes against the content hash in its own header.

    The hash (``__metadata__.content_sha256``) is the SHA-256 of the whole file with the 64 hex
    digits of the hash replaced by zeros: it covers the size prefix, the header (shapes, offsets,
    metadata) and the data, so any changed byte is found.

    Returns:
        True when the hash matches; False for an intact-looking chunk written before content
        hashes existed (its metadata holds exactly the keys of that format).

    Raises:
        ValueError: ``"{name} is corrupt: …"``, the bytes do not match their hash or do not parse.
    """
    bad = f"{name} is corrupt"
    if len(raw) < 8:
        raise ValueError(f"{bad}: {len(raw)} bytes, shorter than a safetensors size prefix")
    n = int.from_bytes(raw[:8], "little")
    if not 2 <= n <= len(raw) - 8:
        raise ValueError(f"{bad}: header size {n} does not fit the file's {len(raw)} bytes")
    try:
        meta = json.loads(raw[8 : 8 + n]).get("__metadata__")
    except (ValueError, AttributeError):
        raise ValueError(f"{bad}: its header is not a JSON object") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{bad}: its header has no metadata")
    at = raw.find(_HASH_KEY, 8, 8 + n)
    if CONTENT_HASH not in meta or at < 0:
        if set(meta) == _UNHASHED_KEYS and at < 0:
            return False
        raise ValueError(f"{bad}: its header lost the content hash")
    at += len(_HASH_KEY)
    stored = raw[at : at + 64]
    actual = hashlib.sha256(raw[:at] + _UNSEALED + raw[at + 64 :]).hexdigest().encode()
    if stored != actual:
        raise ValueError(f"{bad}: its content hash does not match (a changed byte)")
    return True


def write_chunk(path: Path, k: int, tensors: dict[str, Tensor], identity_sha: str) -> Path:
    """Write chunk ``k`` atomically. ``tensors``: the SAMPLE_FIELDS and FAILED_FIELDS arrays (CPU)."""
    missing = [name for name in SAMPLE_FIELDS + FAILED_FIELDS if name not in tensors]
    if missing:
        raise ValueError(f"chunk tensors lack {missing}")
    header = {
        "format": FORMAT,
        "chunk": str(k),
        "identity_sha256": identity_sha,
        "kept": str(int(tensors["targets"].shape[0])),
        "failed": str(int(tensors["failed_targets"].shape[0])),
        CONTENT_HASH: _UNSEALED.decode(),
    }
    data = safetensors_bytes(tensors, header)
    out = Path(path) / CHUNK_DIR / chunk_name(k)
    atomic_write_bytes(out, data)
    return out


def chunk_header(file: Path) -> dict:
    """The string metadata of a chunk file (raises ValueError when it is not one)."""
    from safetensors import safe_open

    try:
        with safe_open(str(file), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception as exc:  # safetensors raises its own error types for corrupt headers
        raise ValueError(
            f"{file} is not a readable safetensors chunk ({exc}); rerun 'torchcont dataset generate' "
            "(same arguments) to regenerate it"
        ) from exc
    if meta.get("format") != FORMAT:
        raise ValueError(f"{file} is not a torchcont chunk")
    return meta


def completed_chunks(path: Path, identity_sha: str) -> dict[int, Path]:
    """Chunk files present in ``path`` (index → file), each checked to belong to this dataset.

    Raises:
        ValueError: a chunk file belongs to another dataset or is unreadable.
    """
    out = {}
    d = Path(path) / CHUNK_DIR
    if not d.is_dir():
        return out
    for f in sorted(d.iterdir()):
        m = _CHUNK_RE.match(f.name)
        if not m:
            continue
        meta = chunk_header(f)
        if meta.get("identity_sha256") != identity_sha:
            raise ValueError(f"{f} belongs to another dataset (its identity hash differs from {MANIFEST})")
        if int(meta["chunk"]) != int(m.group(1)):
            raise ValueError(f"{f} holds chunk {meta['chunk']}, not the one its name says")
        out[int(m.group(1))] = f
    return out


def read_chunk(file: Path, fields: Sequence[str] | None = None) -> dict[str, Tensor]:
    """The tensors of a chunk file, after checking its content hash (:func:`verify_chunk_bytes`).

    A chunk without a hash (written before torchcont 0.2) is read with a warning.

    Raises:
        ValueError: the file is corrupt (the message says to regenerate it) or lacks a field.
    """
    from safetensors.torch import load

    raw = Path(file).read_bytes()
    try:
        hashed = verify_chunk_bytes(raw, str(file))
        t = load(raw)
    except ValueError as exc:
        raise ValueError(f"{exc}; rerun 'torchcont dataset generate' (same arguments) to regenerate it") from None
    except Exception as exc:  # safetensors raises its own error types for malformed files
        raise ValueError(f"{file} is corrupt ({exc}); rerun 'torchcont dataset generate' to regenerate it") from None
    if not hashed:
        warnings.warn(
            f"chunks of {Path(file).parent.parent} carry no content hash (written before torchcont 0.2): "
            "they are read unverified; regenerate the dataset to add hashes",
            stacklevel=2,
        )
    missing = [k for k in fields or () if k not in t]
    if missing:
        raise ValueError(f"{file} lacks the fields {missing}")
    return t if fields is None else {k: t[k] for k in fields}


@dataclasses.dataclass
class ChunkScan:
    """Chunk files of a dataset checked byte for byte (:func:`scan_chunks`).

    Attributes:
        good: chunk index → file, hash verified (or, in ``unverified``, a chunk without a hash).
        corrupt: chunk index → (file, why): changed bytes, unreadable, or another dataset's chunk.
        unverified: indices of good chunks written before content hashes existed.
    """

    good: dict[int, Path]
    corrupt: dict[int, tuple[Path, str]]
    unverified: list[int]


def scan_chunks(path: Path, identity_sha: str) -> ChunkScan:
    """Read every chunk file of dataset ``path`` and check its content hash and identity."""
    scan = ChunkScan({}, {}, [])
    d = Path(path) / CHUNK_DIR
    if not d.is_dir():
        return scan
    for f in sorted(d.iterdir()):
        m = _CHUNK_RE.match(f.name)
        if not m:
            continue
        k = int(m.group(1))
        try:
            raw = f.read_bytes()
            hashed = verify_chunk_bytes(raw, f.name)
            meta = json.loads(raw[8 : 8 + int.from_bytes(raw[:8], "little")])["__metadata__"]
            if meta.get("format") != FORMAT or meta.get("chunk") != str(k):
                raise ValueError(f"{f.name} is not chunk {k} of a torchcont dataset")
            if meta.get("identity_sha256") != identity_sha:
                raise ValueError(f"{f.name} belongs to another dataset (its identity hash differs from {MANIFEST})")
        except (OSError, ValueError) as exc:
            scan.corrupt[k] = (f, str(exc))
            continue
        scan.good[k] = f
        if not hashed:
            scan.unverified.append(k)
    return scan


def file_sha256(file: Path) -> str:
    h = hashlib.sha256()
    with open(file, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def dataset_hash(path: Path) -> str:
    """SHA-256 over the manifest identity and the bytes of every chunk file, in chunk order."""
    m = read_manifest(path)
    sha = identity_hash(m["identity"])
    h = hashlib.sha256(sha.encode())
    for k, f in sorted(completed_chunks(path, sha).items()):
        h.update(f"{k}:{file_sha256(f)}".encode())
    return h.hexdigest()


def read_progress(path: Path) -> list[dict]:
    """All per-shard progress records (one dict per completed chunk, any shard)."""
    out = []
    d = Path(path) / PROGRESS_DIR
    if d.is_dir():
        for f in sorted(d.glob("shard-*.json")):
            log = _io.json_object(_io.load_json(f, "progress log"), str(f))
            out.extend(r for r in log.get("chunks", []) if isinstance(r, dict) and isinstance(r.get("chunk"), int))
    return sorted(out, key=lambda r: r["chunk"])


# ------------------------------------------------------------------------------------------------
# Reading a dataset
# ------------------------------------------------------------------------------------------------


class TorchcontDataset(torch.utils.data.Dataset):
    """All chunks of one or several dataset directories as one map-style Dataset.

    Loads the converged samples into memory (≈ 1.8 kB per sample at n = 20 in float64: 100,000
    samples ≈ 180 MB). Item i is a dict of tensors: ``targets`` (3,) mm, ``quaternions``
    (n+1, 4), ``positions`` (n+1, 3) mm, ``tip_force`` (3,) N, ``contact_forces`` (n+1, 3) N,
    ``iterations``, ``status``, ``residual``, ``tip_error`` mm, ``index`` (global sample index).
    Datasets with obstacles also serve ``obstacles.point`` (M, 3) mm, ``obstacles.direction``
    (M, 3), ``obstacles.radius`` (M,) mm, ``obstacles.length`` (M,) mm, ``obstacles.mask`` (M,)
    bool, ``contacts`` (n+1, M) bool, ``contact_multipliers`` (M, 2n) N, ``penetration`` mm,
    ``outer_iterations``, and with scenes ``scene`` (see :attr:`obstacle_config`).

    Args:
        path: a dataset directory, or a sequence of them (same robot and n_elements, e.g.
            different seeds).
        fields: load only these per-sample fields (default: all).
        allow_incomplete: read a dataset whose chunks are not all written yet.

    Attributes:
        metadata: the manifest (of the first directory) as a dict.
        robot: :class:`torchcont.Robot` the data were solved for.
        n_elements: n.
        tensors: field → (N, ...) tensor over all samples.

    Raises:
        FileNotFoundError: a directory has no manifest.
        ValueError: robots, n_elements or obstacle configs differ between directories, the same dataset is given
            twice, a chunk belongs to another dataset, or chunks are missing (without
            ``allow_incomplete``).

    Example:
        >>> import tempfile, torchcont as tc
        >>> from torchcont.data import generate
        >>> d = tempfile.mkdtemp()
        >>> _ = generate(d, tc.Robot.paper(), samples=8, n_elements=4, chunk=4, progress=False)
        >>> ds = TorchcontDataset(d)
        >>> len(ds), tuple(ds[0]["quaternions"].shape)
        (8, (5, 4))
    """

    def __init__(self, path, fields: Sequence[str] | None = None, allow_incomplete: bool = False) -> None:
        paths = [Path(path)] if isinstance(path, (str, os.PathLike)) else [Path(p) for p in path]
        if not paths:
            raise ValueError("path must name at least one dataset directory")
        manifests = [read_manifest(p) for p in paths]
        first = manifests[0]["identity"]
        available = sample_fields(first)
        if fields is not None:
            bad = [f for f in fields if f not in available]
            if bad:
                raise ValueError(f"fields must be among {available}, got {bad}")
        self.fields = tuple(fields) if fields is not None else available
        seen: list[dict] = []
        for p, m in zip(paths, manifests, strict=True):
            ident = m["identity"]
            if ident["robot"] != first["robot"]:
                raise ValueError(f"{p} was made for another robot than {paths[0]}: cannot mix robots in one Dataset")
            if ident["n_elements"] != first["n_elements"]:
                raise ValueError(
                    f"{p} has n_elements={ident['n_elements']} but {paths[0]} has {first['n_elements']}: "
                    "cannot mix discretisations in one Dataset"
                )
            if ident.get("obstacles") != first.get("obstacles"):
                raise ValueError(
                    f"{p} has other obstacles than {paths[0]} (identity.obstacles differs: "
                    f"{ident.get('obstacles')} vs {first.get('obstacles')}): cannot mix them in one Dataset"
                )
            if any(same_content(other, ident) for other in seen):
                raise ValueError(
                    f"{p} is the same dataset as an earlier directory (same identity): samples would repeat"
                )
            seen.append(ident)
        self.metadata = manifests[0]
        self.paths = paths
        self.n_elements = int(first["n_elements"])
        self.robot = robot_from_dict(first["robot"])
        parts: dict[str, list[Tensor]] = {f: [] for f in self.fields}
        self.chunks_read = 0
        for p, m in zip(paths, manifests, strict=True):
            ident = m["identity"]
            done = completed_chunks(p, identity_hash(ident))
            missing = sorted(set(range(ident["chunks"])) - set(done))
            if missing and not allow_incomplete:
                raise ValueError(
                    f"{p} is incomplete: {len(missing)} of {ident['chunks']} chunks missing (first {missing[0]}); "
                    "rerun the generator with the same arguments, or pass allow_incomplete=True"
                )
            for _, f in sorted(done.items()):
                t = read_chunk(f, self.fields)
                for name in self.fields:
                    parts[name].append(t[name])
                self.chunks_read += 1
        n1 = self.n_elements + 1
        M = int((first.get("obstacles") or {}).get("max_count", 0))
        empty = {
            "targets": (0, 3),
            "quaternions": (0, n1, 4),
            "positions": (0, n1, 3),
            "tip_force": (0, 3),
            "contact_forces": (0, n1, 3),
            "obstacles.point": (0, M, 3),
            "obstacles.direction": (0, M, 3),
            "obstacles.radius": (0, M),
            "obstacles.length": (0, M),
            "obstacles.mask": (0, M),
            "contacts": (0, n1, M),
            "contact_multipliers": (0, M, 2 * (n1 - 1)),
        }
        ints = ("index", "iterations", "status", "outer_iterations", "scene")
        self.tensors = {}
        for name in self.fields:
            if parts[name]:
                self.tensors[name] = torch.cat(parts[name])
            else:
                dt = torch.int64 if name in ints else torch.bool if name in ("contacts", "obstacles.mask") else None
                self.tensors[name] = torch.zeros(empty.get(name, (0,)), dtype=dt or torch.float64)

    def __len__(self) -> int:
        return int(next(iter(self.tensors.values())).shape[0])

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        return {name: t[i] for name, t in self.tensors.items()}

    @property
    def identity(self) -> dict:
        return self.metadata["identity"]

    @property
    def obstacle_config(self):
        """The :class:`~torchcont.data.obstacles.ObstacleConfig` of the data, or None in free space."""
        from .obstacles import ObstacleConfig

        d = self.identity.get("obstacles")
        return None if not d else ObstacleConfig.from_dict(d)

    def cylinders(self, idx=slice(None)):
        """:class:`torchcont.Cylinders` of samples ``idx`` (all by default), for ``tc.solve(obstacles=...)``.

        Raises:
            ValueError: a free-space dataset, or the obstacle fields were not loaded.
        """
        from .obstacles import FIELDS, to_cylinders

        names = [f"obstacles.{f}" for f in FIELDS]
        if self.obstacle_config is None or any(n not in self.tensors for n in names):
            raise ValueError("this dataset has no obstacle fields loaded (free space, or left out by fields=)")
        return to_cylinders({f: self.tensors[f"obstacles.{f}"][idx] for f in FIELDS})


def robot_from_dict(d: dict) -> Robot:
    """Inverse of ``dataclasses.asdict(robot)`` (lists back to tuples)."""
    names = {f.name for f in dataclasses.fields(Robot)}
    return Robot(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in names})
