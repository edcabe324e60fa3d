"""Packaging (issue 13, part 5): a new user's install prints no setuptools deprecation.

setuptools >= 77 deprecates ``project.license`` as a TOML table (``{ text = ... }``) and
warns on every build; an SPDX string needs setuptools >= 77 to build at all.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib", reason="tomllib is Python 3.11+") \
    if sys.version_info >= (3, 11) else pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[1]


def _pyproject():
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_license_is_an_spdx_string_and_the_backend_reads_it():
    meta = _pyproject()
    assert meta["project"]["license"] == "Apache-2.0"
    req = [r for r in meta["build-system"]["requires"] if r.startswith("setuptools")]
    assert req == ["setuptools>=77"]


def test_building_the_package_prints_no_deprecation(tmp_path):
    """The build ``make demo`` runs (pip, isolated build environment with the newest
    setuptools) says nothing about the license or anything deprecated."""
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-w", str(tmp_path), str(ROOT)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if r.returncode != 0 and ("No matching distribution" in r.stderr
                              or "Could not find a version" in r.stderr
                              or "Network is unreachable" in r.stderr):
        pytest.skip(f"no package index to build with: {r.stderr.strip().splitlines()[-1]}")
    assert r.returncode == 0, r.stderr
    text = r.stdout + r.stderr
    assert "deprecated" not in text.lower() and "BuildBackendWarning" not in text
    wheel, = tmp_path.glob("usdlattice-*.whl")
    import zipfile

    with zipfile.ZipFile(wheel) as z:
        meta = z.read(next(n for n in z.namelist() if n.endswith("METADATA"))).decode()
    assert "License-Expression: Apache-2.0" in meta
