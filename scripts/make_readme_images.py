"""Regenerate the README's pictures (docs/images/) from the pipeline itself.

    .venv/bin/python scripts/make_readme_images.py

Runs ``usdlattice apply --render`` on the bundled walk sample and, when
``../shared/data`` is present, on the shared punch shot and on one ``scripts/stress.py``
case whose result steps around a ball on its path (``--seed 3``, the Blender walk: the
sheet's view from above), then copies the contact sheets and penetration plots into
``docs/images/``.
"""
import shutil
import sys
import tempfile
from pathlib import Path

from usdlattice.cli import main as cli

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "images"
CASES = [ROOT / "samples" / "walk_still_sphere.usda",
         ROOT / ".." / "shared" / "data" / "shots" / "punch_moving_sphere.usda"]
#: (seed, case name) of the stress case drawn, and its motion under ../shared/data.
DETOUR = (3, "blender_walk_ball_on_path@78", "usdskel/blender_walk.usda")


def _detour_stage(tmp: Path):
    """The stress case's shot, written as ``scripts/stress.py`` writes it (None without
    ``../shared/data``)."""
    sys.path.insert(0, str(ROOT / "scripts"))
    import stress
    from samplegen import write_spheres_shot

    seed, name, motion = DETOUR
    path = ROOT / ".." / "shared" / "data" / motion
    if not path.is_file():
        return None
    for mp, info, case, spheres in stress.cases([str(path)], seed=seed):
        if case == name:
            return write_spheres_shot(tmp / f"stress_seed{seed}_{name.split('@')[0]}.usda",
                                      mp, info, spheres)
    return None


def main() -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        detour = _detour_stage(Path(tmp))
        for stage in CASES + ([Path(detour)] if detour else []):
            if not stage.is_file():
                print(f"skipped {stage} (not found)", file=sys.stderr)
                continue
            prefix = "sample_" if stage.parent.name == "samples" else \
                "" if stage.stem.startswith("stress_") else "shared_"
            rc = cli(["apply", str(stage), "--out", tmp, "--render", "--quiet"])
            if rc != 0:
                return rc
            for kind in ("qa", "penetration"):
                src = Path(tmp) / f"{stage.stem}.{kind}.png"
                dst = OUT / f"{prefix}{stage.stem}.{kind}.png"
                shutil.copy(src, dst)
                print(f"wrote {dst.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
