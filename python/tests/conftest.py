"""Shared fixtures: the shared data directory and the marsloc CLI to compare with."""

import os
import pathlib
import shutil

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def data() -> pathlib.Path:
    """../shared/data (or $MARSLOC_SHARED_DATA)."""
    return pathlib.Path(os.environ.get("MARSLOC_SHARED_DATA", ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def cli() -> str:
    """The marsloc binary: $MARSLOC_BIN, or the workspace's debug or release build."""
    for candidate in (
        os.environ.get("MARSLOC_BIN"),
        ROOT / "target" / "debug" / "marsloc",
        ROOT / "target" / "release" / "marsloc",
        shutil.which("marsloc"),
    ):
        if candidate and pathlib.Path(candidate).is_file():
            return str(candidate)
    pytest.fail("no marsloc binary: build it (cargo build -p marsloc) or set MARSLOC_BIN")
