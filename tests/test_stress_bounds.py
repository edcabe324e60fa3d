"""Issue 14's bounds on stress cases of the shared motions (``scripts/stress.py``).

A handful of the seeded stress cases that the default method is meant to pass: each is
generated as ``scripts/stress.py`` generates it (same seed, same sphere), run through
``usdlattice apply --report``, and every bound of the issue is asserted on what the
report measured: penetration, foot slide, idle displacement, mean and peak acceleration,
fastest joint, hinge reversals, twist, hips drop, and none of the defects never allowed.
The README's Plausibility section lists the cases that still fail. Skipped without
``../shared/data``.
"""
from __future__ import annotations

from pathlib import Path

import pytest

import stress
from samplegen import write_spheres_shot

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
MOTIONS = DATA / "motions"

#: (motion file under ../shared/data, case name) of cases that meet every bound.
CASES = [
    ("motions/bandai_kick_spin.usda", "bandai_kick_spin_chest@226_d4_sweep"),
    ("motions/bandai_punch_left.usda", "bandai_punch_left_knee@197_d8_still"),
    ("motions/bandai_walk.usda", "bandai_walk_head@119_d6_sweep"),
    ("usdskel/blender_walk.usda", "blender_walk_chest@46_d7_sweep"),
    ("usdskel/CesiumMan.usdz", "CesiumMan_head@26_d7_still"),
]

pytestmark = pytest.mark.skipif(not MOTIONS.is_dir(),
                                reason="../shared/data is absent: no shared motions")


@pytest.mark.parametrize("motion,name", CASES, ids=[c[1] for c in CASES])
def test_stress_case_meets_every_bound(tmp_path, motion, name):
    found = [c for c in stress.cases([str(DATA / motion)]) if c[2] == name]
    assert found, f"stress.py no longer generates {name}"
    mp, info, _, spheres = found[0]
    stage = write_spheres_shot(tmp_path / "case.usda", mp, info, spheres)
    sk = stress.run(stage, tmp_path)
    assert sk is not None
    row = stress.row_of(name, sk)
    assert row["pen_before_cm"] > 1.0          # the case does penetrate in the source
    failed = {label: row[key] for label, (key, lim) in stress.BOUNDS.items() if row[key] > lim}
    assert not failed, failed
    never = {label: row[key] for label, (key, lim) in stress.NEVER.items() if row[key] > lim}
    assert not never, never
    assert not sk["notes"]
