"""Shared pytest setup (keep it minimal and generic)."""
from __future__ import annotations

import sys
from pathlib import Path

# Let test modules import their helpers (``from helpers import ...``) under any import mode.
_TESTS = str(Path(__file__).resolve().parent)
if _TESTS not in sys.path:
    sys.path.insert(0, _TESTS)
# The sample generator is not part of the tool: it lives beside the scripts.
_SCRIPTS = str(Path(__file__).resolve().parents[1] / "scripts")
if _SCRIPTS not in sys.path:
    sys.path.insert(1, _SCRIPTS)

import usdlattice  # noqa: E402,F401  - registers the usdLattice schema before any stage opens


def pytest_addoption(parser):
    parser.addoption("--update-golden", action="store_true", default=False,
                     help="rewrite the golden layers under tests/golden (never automatic)")
