"""usdlattice: lattice-guided collision avoidance for baked UsdSkel animation.

After M. Oshita, "Lattice-Guided Human Motion Deformation for Collision
Avoidance", MiG 2017.
"""
__version__ = "0.1.0"

from .usd import plugin as _plugin  # noqa: E402

_plugin.register()  # before any stage is opened: USD builds its schema registry once
