#!/usr/bin/env python3
"""Regenerate the bundled sample stages in ``samples/``.

Usage::

    python scripts/make_samples.py [--out DIR] [NAME ...]

Writes ``<DIR>/<name>.usda`` for each sample name (default: all of
:data:`usdlattice.samples.SAMPLE_NAMES`) with :func:`usdlattice.samples.write_sample`.
Output is deterministic, so the files in ``samples/`` can be checked against a
fresh run (``tests/test_samples.py`` does).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import samplegen as samples  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "samples",
                    help="output directory (default: samples/ in the repository)")
    ap.add_argument("names", nargs="*", metavar="NAME",
                    help="samples to write (default: all of %s)" % ", ".join(samples.SAMPLE_NAMES))
    args = ap.parse_args(argv)
    names = args.names or list(samples.SAMPLE_NAMES)
    unknown = [n for n in names if n not in samples.SAMPLE_NAMES]
    if unknown:
        ap.error("unknown sample(s): %s" % ", ".join(unknown))
    args.out.mkdir(parents=True, exist_ok=True)
    for name in names:
        path = args.out / (name + ".usda")
        samples.write_sample(name, path)
        print("wrote %s (%.1f KB)" % (path, path.stat().st_size / 1024.0))
    return 0


if __name__ == "__main__":
    sys.exit(main())
