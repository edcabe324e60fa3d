"""The one exception tree of usdlattice.

Every problem the command line reports as ``usdlattice: error: ...`` (exit 1)
is a :class:`UsdLatticeError`. Library code raises these; only :mod:`usdlattice.cli`
turns them into messages and exit codes.
"""


class UsdLatticeError(Exception):
    """Base class: a problem with the input or the environment (exit status 1)."""


class StageError(UsdLatticeError):
    """The stage cannot be opened or composed (missing file, bad syntax, cyclic layers)."""


class SkeletonError(UsdLatticeError):
    """No usable Skeleton / SkelAnimation, unknown ``--skeleton`` paths, shared animations."""


class AnimationError(UsdLatticeError):
    """Animation data that cannot be used: wrong array sizes, NaN/inf, zero quaternions."""


class ObstacleError(UsdLatticeError):
    """Obstacle data that cannot be used: non-positive or non-finite radii, bad transforms."""


class SettingsError(UsdLatticeError):
    """Settings that cannot be used: bad cell size, lattice too large, bad ground prim."""


class OutputError(UsdLatticeError):
    """Outputs that cannot be written: unwritable ``--out``, would overwrite the source."""


class AlreadyDeformedError(UsdLatticeError):
    """The input already contains usdlattice output layers (use ``--force``)."""
