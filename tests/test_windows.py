"""Where the default method's time windows split (usdlattice/methods/windows.py)."""
from __future__ import annotations

import json

import numpy as np

from helpers import SHOTS, read_world, requires_shared
from usdlattice import constants as K
from usdlattice.methods.windows import split_where_clear


def test_split_at_the_clearest_frame_between_contacts_only_when_clear():
    F = 60
    frames = np.arange(10, 50)
    active = np.zeros(F, bool)
    active[15:20] = active[30:34] = active[42:45] = True
    gap = np.full(F, 0.1)
    gap[24] = K.IDLE_DISTANCE + 0.01      # clear between the first two contacts
    gap[38] = K.IDLE_DISTANCE - 0.01      # not quite clear between the last two
    pieces = split_where_clear(frames, active, gap)
    assert [(int(p[0]), int(p[-1])) for p in pieces] == [(10, 23), (24, 49)]
    np.testing.assert_array_equal(np.concatenate(pieces), frames)
    gap[38] = K.IDLE_DISTANCE
    assert len(split_where_clear(frames, active, gap)) == 3
    one = np.zeros(F, bool)
    one[20:30] = True
    assert len(split_where_clear(frames, one, np.full(F, 1.0))) == 1


@requires_shared()
def test_two_contacts_within_their_ramps_get_two_windows(tmp_path, monkeypatch):
    """The walk with its sphere, plus a ball thrown at the right hand 0.4 s after the
    first contact ends: the ramps overlap, but the body is clear (> 0.25 m) in
    between, so the window splits; both clear, and the split adds no jerk (the
    acceleration ratio within 1 % of the unsplit window's)."""
    from longtake import write_extra_sphere

    import usdlattice.methods.default as D
    from usdlattice.cli import main

    walk = SHOTS / "walk_still_sphere.usda"
    P = read_world(walk)[0]
    f, hand, r = 118, 13, 0.12                       # Hand_R of the Bandai layout
    side = P[f, hand] - P[f].mean(axis=0)
    side[1] = 0.0
    side /= np.linalg.norm(side)
    near = P[f, hand] + side * (r + 0.08 - 0.06)     # 6 cm deep at the hand
    far = near + side * 1.0 + np.array([0.0, 0.8, 0.0])
    shot = write_extra_sphere(walk, tmp_path / "walk_ball.usda",
                              [far, far, near, near, far, far], [0, 113, 116, 122, 125, 194], r)
    out = {}
    for split in (True, False):
        if not split:
            monkeypatch.setattr(D, "split_where_clear", lambda fr, a, g: [fr])
        o = tmp_path / f"o{split}"
        assert main(["apply", str(shot), "--out", str(o), "--report", str(o / "r.json"),
                     "--quiet"]) == 0
        out[split] = json.loads((o / "r.json").read_text())["skeletons"][0]
    a, b = out[True], out[False]
    assert b["lattice"]["windows"] == 1 and a["lattice"]["windows"] == 2
    assert a["penetration_m"]["before"]["max"] > 0.05
    assert a["penetration_m"]["after"]["max"] <= 0.01
    assert abs(a["metrics"]["acceleration_ratio"] - b["metrics"]["acceleration_ratio"]) <= \
        0.01 * b["metrics"]["acceleration_ratio"]
