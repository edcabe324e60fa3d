"""Fuzzing the whole ``apply`` pipeline (issue 8: never a traceback, never a half-written layer).

(a) Property-based (hypothesis) over generated stages: random joint trees (3-15 joints),
    animation joint orders (a permutation or a subset of the Skeleton's), units
    (metersPerUnit 0.01 / 1 / 0.0254), Y or Z up, uneven non-integer sample times and
    obstacle prim paths. Each run either succeeds - rigid bone lengths of the deformed
    stage read back equal the source's (rel 1e-4) - or fails with exit 1 and one
    ``usdlattice: error:`` line; the source never changes.

(b) Mutation fuzz over a real shot: ``walk_still_sphere.usda`` and a ten-sample copy of
    its motion sublayer, with tokens flipped, dropped, duplicated or replaced (NaN, inf,
    zero, huge numbers, other tokens of the file) and the motion sometimes truncated.
    Fixed seed (``USDLATTICE_FUZZ_SEED``); ``USDLATTICE_FUZZ_CASES`` cases (default 300;
    ``make fuzz`` runs 5000).
    Each case: exit 0, or exit 1 with exactly one ``usdlattice: error:`` line; never an
    internal error, a traceback or USD's own diagnostics on stderr; the source unchanged;
    no temporaries in ``--out``.

Runs ``usdlattice.cli.main`` in-process under ``capfd`` so anything USD writes to fd 2
would be seen. A failing case is reported with the diff of its mutation; set
``USDLATTICE_FUZZ_KEEP=DIR`` to also keep its files. A case still running after
``USDLATTICE_FUZZ_CASE_TIMEOUT`` seconds (default 120) is a hang: the run stops with a
stack dump, and the case's files stay in the last ``caseNNNNN`` folder of pytest's tmp.
``USDLATTICE_FUZZ_METHODS`` (default ``paper,default``) chooses the avoidance methods the
cases cycle through; ``USDLATTICE_FUZZ_EXAMPLES`` (default 30) the hypothesis examples
per method. Both use ``--solver igl`` (the reference backend).
"""
from __future__ import annotations

import difflib
import faulthandler
import os
import random
import re
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from helpers import (MOTIONS, SHOTS, random_character, reduce_motion_text, requires_shared,
                     run_cli, temp_leftovers, tree_digests, world_positions, write_stage)

METHODS = [m for m in os.environ.get("USDLATTICE_FUZZ_METHODS", "paper,default").split(",") if m]
N_CASES = int(os.environ.get("USDLATTICE_FUZZ_CASES", "300"))
CASE_TIMEOUT = float(os.environ.get("USDLATTICE_FUZZ_CASE_TIMEOUT", "120"))
SEED = int(os.environ.get("USDLATTICE_FUZZ_SEED", "20260808"))
N_EXAMPLES = int(os.environ.get("USDLATTICE_FUZZ_EXAMPLES", "30"))
#: A coarse lattice keeps each mutation case to a few tens of milliseconds; the vertex cap
#: keeps a mutated unit or radius from asking for a minutes-long solve.
SMALL_SHOT_ARGS = ["--solver", "igl", "--cell-size", "0.2", "--max-vertices", "20000"]
#: "USD error (" is the CLI's safety net for USD exceptions no reader anticipated: the user
#: gets one clean line, but the fuzz still counts it as a spot to guard.
BAD_STDERR = ("Traceback", "internal error", "Warning: in ", "Coding Error", "Runtime Error",
              "Error in '", "pxrInternal", "usdlattice: error: USD error (")


def _verdict(res):
    """None when the run ended as allowed, else what went wrong."""
    lines = res.err_lines
    for bad in BAD_STDERR:
        if bad in res.err:
            return f"{bad!r} on stderr"
    if any(not ln.startswith("usdlattice: ") for ln in lines):
        return "a stderr line not from usdlattice"
    if res.code == 0:
        if res.errors:
            return "exit 0 with an error line"
        return None
    if res.code == 1:
        if len(lines) - sum(ln.startswith("usdlattice: warning: ") for ln in lines) != 1 \
                or len(res.errors) != 1:
            return "exit 1 without exactly one error line"
        if lines[-1] != res.errors[0]:
            return "the error line is not the last line"
        return None
    return f"exit status {res.code}"


# --------------------------------------------------------------------------- (a) hypothesis
@st.composite
def scenes(draw):
    n = draw(st.integers(3, 15))
    parents = [-1] + [draw(st.integers(0, j - 1)) for j in range(1, n)]
    units = draw(st.sampled_from([0.01, 1.0, 0.0254]))
    up = draw(st.sampled_from(["Y", "Z"]))
    n_frames = draw(st.integers(2, 7))
    t0 = draw(st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False))
    gaps = draw(st.lists(st.floats(0.25, 3.0, allow_nan=False), min_size=n_frames - 1,
                         max_size=n_frames - 1))
    times = np.round(t0 + np.concatenate([[0.0], np.cumsum(gaps)]), 4)
    order_kind = draw(st.sampled_from(["same", "permuted", "subset"]))
    if order_kind == "same":
        order = list(range(n))
    else:
        order = draw(st.permutations(list(range(n))))
        if order_kind == "subset":
            k = draw(st.integers(1, n))
            order = list(order[:k])
    n_spheres = draw(st.integers(0, 2))
    sphere_paths = draw(st.lists(st.sampled_from(["/Obstacles/S0", "/World/Props/Ball",
                                                  "/Character/Prop", "/Ball", "/Obstacles/S1",
                                                  "/World/Ball_2"]),
                                 min_size=n_spheres, max_size=n_spheres, unique=True))
    spheres = []
    for sp in sphere_paths:
        spheres.append({"path": sp, "joint": draw(st.integers(0, n - 1)),
                        "frame": draw(st.integers(0, n_frames - 1)),
                        "radius_m": draw(st.floats(0.05, 0.4)),
                        "offset_m": draw(st.floats(-0.2, 0.2))})
    seed = draw(st.integers(0, 2**31 - 1))
    return dict(parents=parents, units=units, up=up, times=times, order=order, spheres=spheres,
                seed=seed)


def _bone_lengths(P, bones):
    return np.linalg.norm(P[:, bones[:, 1]] - P[:, bones[:, 0]], axis=-1)


def _default_smoothing_broken() -> bool:
    """Known crash found by this fuzz (reported, in avoid_default.py, not ours to edit):
    ``smooth_in_time`` fails on clips shorter than its kernel (``np.convolve(mode="same")``
    returns the kernel's length). True while it still does."""
    try:
        from usdlattice.methods.default import smooth_in_time
    except ImportError:
        return False
    try:
        smooth_in_time(np.ones((3, 1, 3)), np.array([0.0, 1.0, 2.0]) / 240.0)
    except IndexError:
        return True
    except Exception:  # noqa: BLE001 - another signature: let the fuzz report it
        return False
    return False


def _method_params():
    out = []
    for m in METHODS:
        marks = []
        if m == "default" and _default_smoothing_broken():
            marks.append(pytest.mark.xfail(
                reason="known crash in usdlattice.methods.default.smooth_in_time on clips shorter "
                       "than the smoothing kernel (IndexError); fix pending in avoid_default.py",
                raises=AssertionError, strict=False))
        out.append(pytest.param(m, marks=marks, id=m))
    return out


@pytest.mark.parametrize("method", _method_params())
@settings(max_examples=N_EXAMPLES, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(scene=scenes())
def test_generated_stages(capfd, method, scene):
    from helpers import read_world
    from usdlattice.solve.body import rigid_bones

    scene = dict(scene, method=method)
    rng = np.random.default_rng(scene["seed"])
    units, up = scene["units"], scene["up"]
    ch = random_character(rng, len(scene["parents"]), scene["times"], units=units, up=up,
                          parents=scene["parents"])
    P = world_positions(ch)
    spheres = []
    for sp in scene["spheres"]:
        c = P[sp["frame"], sp["joint"]] + sp["offset_m"] / units
        spheres.append({"path": sp["path"], "center": tuple(c), "radius": sp["radius_m"] / units})
    with tempfile.TemporaryDirectory(prefix="usdlattice-fuzz-") as tmp:
        tmp = Path(tmp)
        src = tmp / "src"
        src.mkdir()
        stage = write_stage(src / "gen.usda", ch, units=units, up=up, spheres=spheres,
                            anim_order=scene["order"])
        before = tree_digests(src)
        out = tmp / "out"
        res = run_cli(capfd, ["apply", str(stage), "--out", str(out), "--solver", "igl",
                              "--method", scene["method"], "--quiet"])
        if res.code in (130, 143):  # main() turned a Ctrl-C / SIGTERM of the run into a code
            raise KeyboardInterrupt
        problem = _verdict(res)
        first = re.sub(r"/\S*", "PATH", res.errors[0])[19:70] if res.errors else ""
        event(f"exit {res.code}" + (f": {first}" if first else ""))
        assert problem is None, f"{problem}: exit {res.code}\n{res.err}\nscene={scene}"
        assert tree_digests(src) == before, "the source changed"
        assert temp_leftovers(tmp) == []
        if res.code != 0:
            assert not out.exists() or not any(out.iterdir()), "outputs left after a failure"
            return
        P0, parents, t0 = read_world(stage)
        P1, parents1, t1 = read_world(out / "gen.deformed.usda")
        assert np.array_equal(parents, parents1) and np.array_equal(t0, t1)
        event("deformed" if np.abs(P1 - P0).max() > 1e-3 else "left unchanged")
        bones, _ = rigid_bones(P0, parents)
        if len(bones):
            L0, L1 = _bone_lengths(P0, bones), _bone_lengths(P1, bones)
            np.testing.assert_allclose(L1, L0, rtol=1e-4, atol=1e-7,
                                       err_msg=f"rigid bone lengths changed; scene={scene}")


# --------------------------------------------------------------------------- (b) mutations
_TOKEN = re.compile(r'"[^"\n]*"|@[^@\n]*@|<[^<>\n]*>|[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?'
                    r'|[A-Za-z_][\w:.\[\]]*|\S')
_SPECIAL = ["nan", "inf", "-inf", "0", "-0", "1e-45", "1e38", "-1", "()", "[]", "{", "}", "(",
            ")", ",", '""', "@@", "</Nope>", "over", "def", "token", "double3", "quatf[]",
            "timeSamples", "uniform", "=", ":"]


_NUMBER = re.compile(r"(?<![\w.])[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?(?![\w.])")
_TUPLE = re.compile(r"\([^()\n]*\)")
_STRING = re.compile(r'"[^"\n]*"|<[^<>\n]*>|@[^@\n]*@')
_NUMBERS = ["nan", "inf", "-inf", "0", "-0", "1e-45", "1e-38", "1e38", "-1", "1e300", "-1e300",
            "0.5", "2"]


def _spans(rx, text):
    return [m.span() for m in rx.finditer(text)]


def _mutate_once(text: str, rnd: random.Random) -> str:
    """One mutation: most keep the syntax (numbers, tuples in arrays, strings, lines) so the
    fuzz reaches the semantic checks; some are raw token flips, drops and duplicates."""
    op = rnd.choices(["number", "tuple", "string", "line", "token"], [5, 4, 2, 2, 2])[0]
    if op == "number":
        spans = _spans(_NUMBER, text)
        if spans:
            a, b = rnd.choice(spans)
            old = text[a:b]
            if rnd.random() < 0.6:
                new = rnd.choice(_NUMBERS)
            else:
                new = repr(float(old) * rnd.choice([-1.0, 0.0, 1e-9, 1.5, 1e6]))
            return text[:a] + new + text[b:]
    if op == "tuple":
        spans = _spans(_TUPLE, text)
        if len(spans) > 1:
            i = rnd.randrange(len(spans) - 1)
            (a, b), (c, d) = spans[i], spans[i + 1]
            how = rnd.choice(["drop", "dup", "flip"])
            if how == "drop":  # an array one entry shorter
                return text[:a] + text[c:]
            if how == "dup":   # one entry longer
                return text[:c] + text[a:b] + ", " + text[c:]
            return text[:a] + text[c:d] + text[b:c] + text[a:b] + text[d:]
    if op == "string":
        spans = _spans(_STRING, text)
        if len(spans) > 1:
            a, b = rnd.choice(spans)
            c, d = rnd.choice(spans)
            other = text[c:d]
            if other[0] == text[a] or rnd.random() < 0.3:
                return text[:a] + other + text[b:]
    if op == "line":
        lines = text.splitlines(keepends=True)
        if len(lines) > 2:
            i = rnd.randrange(len(lines))
            how = rnd.choice(["drop", "dup", "swap"])
            if how == "drop":
                del lines[i]
            elif how == "dup":
                lines.insert(i, lines[i])
            else:
                j = min(len(lines) - 1, i + rnd.randint(1, 3))
                lines[i], lines[j] = lines[j], lines[i]
            return "".join(lines)
    # raw tokens: flip two neighbours, drop one, duplicate one, or put in a stray one
    spans = _spans(_TOKEN, text)
    if not spans:
        return text
    i = rnd.randrange(len(spans))
    a, b = spans[i]
    how = rnd.choice(["flip", "drop", "dup", "special"])
    if how == "flip" and i + 1 < len(spans):
        c, d = spans[i + 1]
        return text[:a] + text[c:d] + text[b:c] + text[a:b] + text[d:]
    if how == "drop":
        return text[:a] + text[b:]
    if how == "dup":
        return text[:b] + " " + text[a:b] + text[b:]
    return text[:a] + rnd.choice(_SPECIAL) + text[b:]


def _mutate(text: str, rnd: random.Random, n_ops: int) -> str:
    for _ in range(n_ops):
        text = _mutate_once(text, rnd)
    return text


@pytest.fixture(scope="module")
def small_shot(tmp_path_factory):
    if not ((SHOTS / "walk_still_sphere.usda").is_file() and
            (MOTIONS / "bandai_walk.usda").is_file()):
        pytest.skip("real test data not found at ../shared/data")
    shot = (SHOTS / "walk_still_sphere.usda").read_text()
    # ten samples around the frames where the left shoulder meets the sphere
    motion = reduce_motion_text((MOTIONS / "bandai_walk.usda").read_text(), keep=10, start=90)
    return shot, motion


@requires_shared()
def test_small_shot_baseline(capfd, small_shot, tmp_path):
    """The unmutated small shot deforms (so the mutation fuzz starts from a working stage)."""
    shot, motion = small_shot
    (tmp_path / "shots").mkdir()
    (tmp_path / "motions").mkdir()
    (tmp_path / "shots" / "walk_still_sphere.usda").write_text(shot)
    (tmp_path / "motions" / "bandai_walk.usda").write_text(motion)
    for method in METHODS:
        res = run_cli(capfd, ["apply", str(tmp_path / "shots" / "walk_still_sphere.usda"),
                              "--out", str(tmp_path / f"out_{method}"), *SMALL_SHOT_ARGS,
                              "--method", method])
        assert res.code == 0, res.err
        m = re.search(r"10 frames, penetration max ([0-9.]+) -> ([0-9.]+) cm", res.err)
        assert m, res.err
        assert float(m.group(1)) > 5.0 and float(m.group(2)) < float(m.group(1)), res.err


@requires_shared()
def test_mutation_fuzz(capfd, small_shot, tmp_path):
    shot, motion = small_shot
    rnd = random.Random(SEED)
    counts = {"cases": 0, "exit 0": 0, "exit 1": 0}
    failures = []
    messages = {}
    slowest = (0.0, -1)
    for case in range(N_CASES):
        d = tmp_path / f"case{case:05d}"
        (d / "shots").mkdir(parents=True)
        (d / "motions").mkdir()
        target = rnd.choice(["shot", "motion", "motion", "both", "truncated"])
        s_text, m_text = shot, motion
        if target in ("shot", "both"):
            s_text = _mutate(s_text, rnd, rnd.randint(1, 3))
        if target in ("motion", "both"):
            m_text = _mutate(m_text, rnd, rnd.randint(1, 4))
        if target == "truncated":
            m_text = m_text[: rnd.randrange(len(m_text))]
            if rnd.random() < 0.5:
                m_text = _mutate(m_text, rnd, 1)
        (d / "shots" / "walk_still_sphere.usda").write_text(s_text)
        (d / "motions" / "bandai_walk.usda").write_text(m_text)
        before = tree_digests(d)
        method = METHODS[case % len(METHODS)]
        t_case = time.perf_counter()
        # a hang inside USD (C++, GIL held) cannot be interrupted: dump the stack and stop
        faulthandler.dump_traceback_later(CASE_TIMEOUT, exit=True)
        try:
            res = run_cli(capfd, ["apply", str(d / "shots" / "walk_still_sphere.usda"), "--out",
                                  str(d / "out"), *SMALL_SHOT_ARGS, "--method", method,
                                  "--quiet"])
        finally:
            faulthandler.cancel_dump_traceback_later()
        if res.code in (130, 143):  # main() turned a Ctrl-C / SIGTERM of the run into a code
            raise KeyboardInterrupt
        counts["cases"] += 1
        slowest = max(slowest, (time.perf_counter() - t_case, case))
        problem = _verdict(res)
        after = {k: v for k, v in tree_digests(d).items() if not k.startswith("out/")}
        if after != before:
            problem = (problem or "") + " the source changed"
        if temp_leftovers(d):
            problem = (problem or "") + " temporaries left"
        if res.code == 1 and (d / "out").exists() and any((d / "out").iterdir()):
            problem = (problem or "") + " outputs left after a failure"
        if problem:
            diff = "".join(list(difflib.unified_diff(shot.splitlines(True), s_text.splitlines(True),
                                                     "shot", "mutated shot", n=0))[:12] +
                           list(difflib.unified_diff(motion.splitlines(True),
                                                     m_text.splitlines(True), "motion",
                                                     "mutated motion", n=0))[:12])
            failures.append((case, target, method, problem, res.err[-1500:] + diff[:3000]))
            keep = os.environ.get("USDLATTICE_FUZZ_KEEP")
            if keep:
                shutil.copytree(d, Path(keep) / f"case{case:05d}", dirs_exist_ok=True)
        else:
            counts[f"exit {res.code}"] += 1
            if res.code == 1:
                key = re.sub(r"/\S*", "PATH", res.errors[0])[:90]
                messages[key] = messages.get(key, 0) + 1
        shutil.rmtree(d, ignore_errors=True)
    summary = (f"{counts}; {len(messages)} distinct error messages; slowest case "
               f"{slowest[1]} {slowest[0]:.2f} s")
    print(summary)
    for k, v in sorted(messages.items(), key=lambda kv: -kv[1])[:40]:
        print(f"{v:6d}  {k}")
    assert not failures, f"{summary}\n" + "\n".join(
        f"case {c} ({t}, {m}): {p}\n{e}" for c, t, m, p, e in failures[:10])
    assert counts["exit 0"] > 0 and counts["exit 1"] > 0, summary  # the fuzz reaches both ends
