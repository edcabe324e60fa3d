"""Write a UsdSkel asset as Blender's own USD exporter writes it (a DCC export to test on).

    .venv-client/bin/python scripts/blender_export.py SRC DST [OPTION=VALUE ...]

Runs in the client Python (``make client-check`` creates ``.venv-client``: the ``bpy``
wheel, Blender 5.0 as a Python module). Blender imports ``SRC`` with its USD importer
(skeletons, skinned meshes, animation, units converted to meters) and exports the scene
to ``DST`` with ``bpy.ops.wm.usd_export``: a SkelRoot with the bound meshes where the
source has them, Blender's joint names, its xform ops. ``OPTION=VALUE`` pairs are passed
to the exporter as they are (``True``/``False`` as booleans), for instance
``convert_orientation=True`` (Y-up), ``convert_scene_units=CENTIMETERS`` (or
``INCHES``, ``FEET``), ``xform_op_mode=MAT``. Then, with the main environment,
``.venv/bin/python scripts/stress.py --motions DST`` tries the default method on it.
Exit status 0 when Blender exported the file, 1 otherwise.
"""
from __future__ import annotations

import sys


def _value(v: str):
    return True if v == "True" else False if v == "False" else v


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) < 2 or any("=" not in a for a in argv[2:]):
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    import bpy  # noqa: PLC0415 - only in the client environment

    src, dst = argv[0], argv[1]
    opts = {k: _value(v) for k, v in (a.split("=", 1) for a in argv[2:])}
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if "FINISHED" not in bpy.ops.wm.usd_import(filepath=src, import_skeletons=True,
                                               set_frame_range=True,
                                               apply_unit_conversion_scale=True):
        print(f"blender_export: Blender could not import {src}", file=sys.stderr)
        return 1
    done = bpy.ops.wm.usd_export(filepath=dst, export_animation=True, export_armatures=True,
                                 selected_objects_only=False, **opts)
    if "FINISHED" not in done:
        print(f"blender_export: Blender could not export {dst}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
