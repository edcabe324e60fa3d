"""Regenerate the README's pictures (docs/images/) from the pipeline itself.

    .venv/bin/python scripts/make_readme_images.py

Runs ``usdlattice apply --render`` on the bundled walk sample and, when
``../shared/data`` is present, on the shared punch shot, then copies the contact
sheets and penetration plots into ``docs/images/``.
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


def main() -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for stage in CASES:
            if not stage.is_file():
                print(f"skipped {stage} (not found)", file=sys.stderr)
                continue
            prefix = "sample_" if stage.parent.name == "samples" else "shared_"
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
