"""Golden snapshots of the three generated layers for two small samples.

One still obstacle (the walk) and one moving obstacle (the punch), run with a
coarse lattice (--cell-size 0.25) so the golden files stay small. The layers are
compared as text (see ``golden_compare`` for the float tolerance and why).
Regenerate deliberately with ``pytest tests/test_golden.py --update-golden`` (or
``USDLATTICE_UPDATE_GOLDEN=1``); it is never automatic, and a missing golden file
fails the test.
"""
import os
import shutil
from pathlib import Path

import pytest

from golden_compare import compare
from usdlattice.cli import main

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = Path(__file__).resolve().parent / "golden"
CASES = ["walk_still_sphere", "punch_moving_sphere"]
KINDS = ["anim", "lattice", "deformed"]


def _update(request):
    return request.config.getoption("--update-golden") or \
        os.environ.get("USDLATTICE_UPDATE_GOLDEN") == "1"


def _generate(case, tmp_path):
    src = tmp_path / "src"
    src.mkdir(parents=True)
    shutil.copy(ROOT / "samples" / f"{case}.usda", src / f"{case}.usda")
    out = tmp_path / "out"
    rc = main(["apply", str(src / f"{case}.usda"), "--out", str(out), "--cell-size", "0.25",
               "--quiet"])
    assert rc == 0
    return out


@pytest.mark.parametrize("case", CASES)
def test_layers_match_golden(case, tmp_path, request):
    out = _generate(case, tmp_path)
    problems = []
    for kind in KINDS:
        got = (out / f"{case}.{kind}.usda").read_text()
        gold = GOLDEN / case / f"{case}.{kind}.usda"
        if _update(request):
            gold.parent.mkdir(parents=True, exist_ok=True)
            gold.write_text(got)
            continue
        if not gold.is_file():
            problems.append(f"missing golden file {gold.relative_to(ROOT)}; run "
                            "`pytest tests/test_golden.py --update-golden` and review the diff")
            continue
        problems += compare(got, gold.read_text(), gold.name)
    assert not problems, "\n".join(problems)


def test_comparison_catches_one_changed_value(tmp_path):
    out = _generate("walk_still_sphere", tmp_path)
    text = (out / "walk_still_sphere.anim.usda").read_text()
    assert compare(text, text) == []
    # change a single rotation component by 1e-3 (a visible 0.1 degree-ish change)
    i = text.index("quatf[] rotations.timeSamples")
    j = text.index("(", text.index("0: [", i) + 4)
    k = text.index(",", j)
    val = float(text[j + 1:k])
    changed = text[:j + 1] + repr(val + 1e-3) + text[k:]
    diff = compare(changed, text, "walk_still_sphere.anim.usda")
    assert diff and any(line.startswith("@@ line") for line in diff)
    # and a change below the tolerance is not reported
    tiny = text[:j + 1] + repr(val + 1e-7) + text[k:]
    assert compare(tiny, text) == []


def test_rerun_is_byte_identical(tmp_path):
    a = _generate("punch_moving_sphere", tmp_path / "a")
    b = _generate("punch_moving_sphere", tmp_path / "b")
    for kind in KINDS:
        name = f"punch_moving_sphere.{kind}.usda"
        assert (a / name).read_bytes() == (b / name).read_bytes()
    # and in place: a second run into the same folder rewrites identical bytes
    before = {k: (a / f"punch_moving_sphere.{k}.usda").read_bytes() for k in KINDS}
    rc = main(["apply", str(tmp_path / "a" / "src" / "punch_moving_sphere.usda"), "--out", str(a),
               "--cell-size", "0.25", "--quiet"])
    assert rc == 0
    for k in KINDS:
        assert (a / f"punch_moving_sphere.{k}.usda").read_bytes() == before[k]
