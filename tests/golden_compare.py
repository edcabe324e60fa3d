"""Compare generated .usda text against golden files, numbers with a tolerance.

Why a tolerance: the layers hold solver output printed as floats. The ARAP solve
and the pose refit are deterministic on one machine (re-runs are byte-identical,
tested separately), but another BLAS, CPU or NumPy may change the last printed
digit of a float32. Every *token* must match exactly, and every *number* must
match within ``ABS + REL * |golden|``: far below anything visible (1e-4 stage
units is 1 µm in cm stages), far above float32 round-off noise.
"""
from __future__ import annotations

import difflib
import re

ABS = 1e-4
REL = 1e-5

_NUM = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?|[-+]?inf|nan")


def _split(line: str):
    nums = [float(m.group()) for m in _NUM.finditer(line)]
    shape = _NUM.sub("#", line)
    return shape, nums


def compare(got: str, want: str, name: str = "layer", context: int = 1) -> list:
    """Differences between two layer texts, as readable unified-diff hunks (empty = same)."""
    g_lines, w_lines = got.splitlines(), want.splitlines()
    bad = []
    if len(g_lines) != len(w_lines):
        bad = list(range(min(len(g_lines), len(w_lines))))
    else:
        for i, (g, w) in enumerate(zip(g_lines, w_lines)):
            if g == w:
                continue
            gs, gn = _split(g)
            ws, wn = _split(w)
            if gs != ws or len(gn) != len(wn) or any(
                    abs(a - b) > ABS + REL * abs(b) for a, b in zip(gn, wn)):
                bad.append(i)
    if not bad:
        return []
    if len(g_lines) != len(w_lines):
        diff = difflib.unified_diff(w_lines, g_lines, f"golden/{name}", f"generated/{name}",
                                    n=context, lineterm="")
        return [_clip(d) for d in list(diff)[:60]]
    out = [f"--- golden/{name}", f"+++ generated/{name}"]
    for i in bad[:20]:
        out.append(f"@@ line {i + 1} @@")
        out.append("-" + _clip(w_lines[i]))
        out.append("+" + _clip(g_lines[i]))
    if len(bad) > 20:
        out.append(f"... {len(bad) - 20} more differing lines")
    return out


def _clip(s: str, n: int = 240) -> str:
    return s if len(s) <= n else s[:n] + " ..."
