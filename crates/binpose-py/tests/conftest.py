"""Shared fixtures: the repository's committed scans and the `binpose` CLI to compare with."""

import json
import os
import pathlib
import shutil

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[3]
SCANS = ROOT / "fixtures" / "scans"


@pytest.fixture(scope="session")
def scans():
    """The committed scans with their bin sizes (fixtures/scans/scans.json)."""
    meta = json.loads((SCANS / "scans.json").read_text())
    return [
        {
            "path": SCANS / s["scan"],
            "bin_height": s["bin_height_mm"],
            "bin_top": tuple(s["bin_top_mm"]),
        }
        for s in meta["scans"]
    ]


@pytest.fixture(scope="session")
def cli():
    """The `binpose` binary: $BINPOSE_CLI, else the newest of target/{debug,release}/binpose
    (`cargo build -p binpose` makes one)."""
    given = os.environ.get("BINPOSE_CLI")
    if given:
        return given
    found = [ROOT / "target" / p / "binpose" for p in ("debug", "release")]
    found = [p for p in found if p.is_file()]
    if not found:
        on_path = shutil.which("binpose")
        if on_path:
            return on_path
        pytest.fail("no binpose CLI: run `cargo build -p binpose` or set BINPOSE_CLI")
    return str(max(found, key=lambda p: p.stat().st_mtime))
