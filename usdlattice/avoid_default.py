"""Placeholder: the default method falls back to the paper's pass until built."""
from .avoid import deform_paper


def deform_default(motion, obstacles, settings, anim_to_skel=None, progress=None):
    return deform_paper(motion, obstacles, settings, anim_to_skel, progress)
