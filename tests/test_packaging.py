"""pyproject.toml lists its packages by name (so that envs/ installs as torchcont.envs): every
package folder of torchcont/ must be in that list, or a wheel would leave it out."""

from __future__ import annotations

import pathlib

import pytest

tomllib = pytest.importorskip("tomllib")  # Python ≥ 3.11

TOP = pathlib.Path(__file__).resolve().parents[1]


def test_every_package_folder_is_listed_in_pyproject():
    setup = tomllib.loads((TOP / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(setup["packages"])
    found = {".".join(p.parent.relative_to(TOP).parts) for p in (TOP / "torchcont").rglob("__init__.py")} | {
        "torchcont.envs"
    }
    assert found == listed, f"missing from pyproject: {sorted(found - listed)}; stale: {sorted(listed - found)}"
    assert setup["package-dir"] == {"torchcont.envs": "envs"}
