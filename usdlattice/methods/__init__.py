"""The avoidance methods: a motion and its obstacles in, a deformed motion out.

``METHODS`` maps each ``--method`` name to its function; every function takes
``(motion, obstacles, settings, anim_to_skel=None, progress=None)`` and returns a
:class:`~usdlattice.methods.common.Deformation`.

``paper``
    The faithful single pass of Oshita (MiG 2017): :mod:`usdlattice.methods.paper`.
``default``
    Windows, iteration, feet and the rest beyond the paper: :mod:`usdlattice.methods.default`.
"""
from __future__ import annotations

from .common import Deformation, LatticeSolve, Settings
from .default import deform_default
from .paper import deform_paper

METHODS = {"default": deform_default, "paper": deform_paper}


def deform(motion, obstacles, settings: Settings, anim_to_skel=None, progress=None) -> Deformation:
    """Deform ``motion`` with the method named by ``settings.method``."""
    return METHODS[settings.method](motion, obstacles, settings, anim_to_skel, progress)


__all__ = ["METHODS", "Deformation", "LatticeSolve", "Settings", "deform"]
