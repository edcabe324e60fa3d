"""Write a clip at another frame rate, as a DCC would export it (held-out material for
``scripts/stress.py --motions``).

    .venv/bin/python scripts/resample.py SRC.usda DST.usda FACTOR

Every time-sampled attribute of ``SRC``'s root layer is sampled at ``FACTOR`` times the
rate (``FACTOR`` 0.25: every fourth sample; 2: USD's own interpolation between samples)
and written at integer time codes from 0, with ``timeCodesPerSecond`` and
``framesPerSecond`` times ``FACTOR``. ``SRC`` is only read.
"""
from __future__ import annotations

import sys


def main(argv=None) -> int:
    from pxr import Sdf, Usd

    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 3:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    src, dst, k = argv[0], argv[1], float(argv[2])
    stage = Usd.Stage.Open(src)
    layer = Sdf.Layer.CreateNew(dst)
    layer.TransferContent(stage.GetRootLayer())
    s0, s1 = stage.GetStartTimeCode(), stage.GetEndTimeCode()
    n = int(round((s1 - s0) * k)) + 1
    for prim in stage.Traverse():
        for a in prim.GetAttributes():
            if len(a.GetTimeSamples()) < 2 or layer.GetAttributeAtPath(a.GetPath()) is None:
                continue
            values = [a.Get(s0 + i / k) for i in range(n)]
            for t in layer.ListTimeSamplesForPath(a.GetPath()):
                layer.EraseTimeSample(a.GetPath(), t)
            for i, v in enumerate(values):
                layer.SetTimeSample(a.GetPath(), float(i), v)
    layer.startTimeCode, layer.endTimeCode = 0, n - 1
    layer.timeCodesPerSecond = stage.GetTimeCodesPerSecond() * k
    layer.framesPerSecond = stage.GetFramesPerSecond() * k
    layer.Save()
    print(f"{dst}: {n} frames at {layer.timeCodesPerSecond:g} per second")
    return 0


if __name__ == "__main__":
    sys.exit(main())
