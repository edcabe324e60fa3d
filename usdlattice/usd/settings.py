"""Reading usdlattice settings authored in the stage (``usdLattice`` schema).

Deformer settings live on a Skeleton or its enclosing SkelRoot as the
attributes of ``LatticeDeformerAPI`` (``usdlattice:cellSize``, ...); obstacle
settings live on obstacle prims as the attributes of ``LatticeObstacleAPI``.
The attributes are read **by name**, whether or not the API schema is applied,
and only **authored** values count (schema fallbacks are not "authored": the
defaults come from :data:`DEFAULTS`, i.e. :mod:`usdlattice.constants`).

Precedence, strongest first (see :func:`resolve`)::

    command line  >  Skeleton  >  enclosing SkelRoot  >  DEFAULTS

All lengths are in meters, as authored: this module does no unit conversion.

These are pure reading helpers: nothing here edits the stage.
"""

from __future__ import annotations

import math

import numpy as np
from pxr import Sdf, Usd, UsdSkel

from usdlattice.constants import BODY_RADIUS, CELL_SIZE, MARGIN, MAX_ITERATIONS, ROM_MARGIN_DEG
from usdlattice.errors import SettingsError

#: Fallback value of every deformer setting (the schema's fallbacks, in meters).
DEFAULTS = dict(
    cell_size=CELL_SIZE,
    body_radius=BODY_RADIUS,
    margin=MARGIN,
    method="default",
    max_iterations=MAX_ITERATIONS,
    rom_margin=ROM_MARGIN_DEG,
    enabled=True,
    ground=None,
)

#: Allowed values of ``usdlattice:method``.
METHODS = ("default", "paper")

#: Settings key -> attribute name (LatticeDeformerAPI); ``ground`` is a relationship.
DEFORMER_ATTRS = {
    "cell_size": "usdlattice:cellSize",
    "body_radius": "usdlattice:bodyRadius",
    "margin": "usdlattice:margin",
    "method": "usdlattice:method",
    "max_iterations": "usdlattice:maxIterations",
    "rom_margin": "usdlattice:romMargin",
    "enabled": "usdlattice:enabled",
}
#: Relationship holding the ground prim (first target used).
GROUND_REL = "usdlattice:ground"
#: Obstacle attributes (LatticeObstacleAPI).
OBSTACLE_ENABLED = "usdlattice:enabled"
OBSTACLE_PADDING = "usdlattice:padding"


def _fail(prim: Usd.Prim, name: str, msg: str) -> SettingsError:
    return SettingsError(f"{prim.GetPath()}.{name}: {msg}")


def _authored_value(prim: Usd.Prim, name: str):
    """The authored value of attribute ``name`` on ``prim`` (``None`` if not authored).

    Reads the default time value; when only time samples are authored (not
    meaningful for these uniform settings), the earliest sample is used.
    Single-precision values come back as the shortest decimal that rounds to
    them (an authored ``0.05`` reads 0.05, not 0.05000000074505806).
    """
    attr = prim.GetAttribute(name)
    if not attr or not attr.HasAuthoredValue():
        return None
    value = attr.Get()
    if value is None:
        value = attr.Get(Usd.TimeCode.EarliestTime())
    if (
        isinstance(value, float)
        and math.isfinite(value)
        and attr.GetTypeName() in (Sdf.ValueTypeNames.Float, Sdf.ValueTypeNames.Half)
    ):
        value = float(str(np.float32(value)))
    return value


def _as_float(prim, name, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(prim, name, f"expected a number, got {value!r}")
    return float(value)


def _check_length(prim, name, value, *, allow_zero: bool) -> float:
    x = _as_float(prim, name, value)
    if not math.isfinite(x):
        raise _fail(prim, name, f"must be finite, got {x!r}")
    if allow_zero and x < 0:
        raise _fail(prim, name, f"must be >= 0 (meters), got {x:g}")
    if not allow_zero and x <= 0:
        raise _fail(prim, name, f"must be > 0 (meters), got {x:g}")
    return x


def _check_bool(prim, name, value) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    raise _fail(prim, name, f"expected a bool, got {value!r}")


def _check_key(prim: Usd.Prim, key: str, value):
    """Validate and normalise the authored value of deformer setting ``key``."""
    name = DEFORMER_ATTRS[key]
    if key in ("cell_size", "body_radius"):
        return _check_length(prim, name, value, allow_zero=False)
    if key == "margin":
        return _check_length(prim, name, value, allow_zero=True)
    if key == "rom_margin":
        v = _as_float(prim, name, value)
        if not (0.0 <= v <= 180.0):
            raise _fail(prim, name, f"must be between 0 and 180 degrees, got {v!r}")
        return v
    if key == "max_iterations":
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise _fail(prim, name, f"expected an integer, got {value!r}")
        if value < 0:
            raise _fail(prim, name, f"must be >= 0, got {value}")
        return int(value)
    if key == "method":
        method = str(value)
        if method not in METHODS:
            raise _fail(prim, name, f"must be one of {', '.join(METHODS)}, got {method!r}")
        return method
    if key == "enabled":
        return _check_bool(prim, name, value)
    raise KeyError(key)  # pragma: no cover - DEFORMER_ATTRS and this function agree


def _authored_ground(prim: Usd.Prim) -> str | None:
    rel = prim.GetRelationship(GROUND_REL)
    if not rel or not rel.HasAuthoredTargets():
        return None
    targets = rel.GetTargets()
    return str(targets[0]) if targets else None


def _settings_prims(skel_prim: Usd.Prim) -> list[Usd.Prim]:
    """``[skel_prim, enclosing SkelRoot]`` (strongest first), without duplicates."""
    prims = [skel_prim]
    root = UsdSkel.Root.Find(skel_prim)
    if root and root.GetPrim() != skel_prim:
        prims.append(root.GetPrim())
    return prims


def setting_attribute(skel_prim: Usd.Prim, key: str):
    """The attribute's full path (``/Char/Skel.usdlattice:margin``) whose authored value
    :func:`authored_deformer_settings` takes for ``key``: on the Skeleton, else on its
    SkelRoot; ``None`` where neither authors one."""
    name = DEFORMER_ATTRS[key]
    for prim in _settings_prims(skel_prim):
        if _authored_value(prim, name) is not None:
            return f"{prim.GetPath()}.{name}"
    return None


def authored_deformer_settings(skel_prim: Usd.Prim) -> dict:
    """Deformer settings authored on a Skeleton and on its enclosing SkelRoot.

    For each setting, a value authored on ``skel_prim`` wins over one authored
    on the nearest SkelRoot at or above it. Only authored values count
    (``HasAuthoredValue``; the schema fallbacks do not), and they are read by
    attribute name even when ``LatticeDeformerAPI`` is not applied. Only the
    winning value of each setting is validated.

    Parameters
    ----------
    skel_prim : pxr.Usd.Prim
        The Skeleton prim (a SkelRoot is also accepted: then only its own
        values are read).

    Returns
    -------
    dict
        Subset of the keys ``cell_size`` (float, m), ``body_radius`` (float,
        m), ``margin`` (float, m), ``method`` (str), ``max_iterations`` (int),
        ``enabled`` (bool) and ``ground`` (str, path of the first target of
        ``usdlattice:ground``). Keys without an authored value are absent;
        an authored but empty ``usdlattice:ground`` counts as absent.

    Raises
    ------
    SettingsError
        When the winning value is unusable: ``cell_size``/``body_radius`` not
        finite or not > 0, ``margin`` not finite or < 0, ``max_iterations``
        < 0 or not an integer, ``method`` not ``default``/``paper``,
        ``enabled`` not a bool. The one-line message names the prim path and
        the attribute.
    """
    out: dict = {}
    for prim in _settings_prims(skel_prim):
        for key, name in DEFORMER_ATTRS.items():
            if key in out:
                continue
            value = _authored_value(prim, name)
            if value is not None:
                out[key] = _check_key(prim, key, value)
        if "ground" not in out:
            ground = _authored_ground(prim)
            if ground is not None:
                out["ground"] = ground
    return out


def resolve(cli: dict, authored: dict) -> dict:
    """Merge command-line, authored and default settings.

    For each key of :data:`DEFAULTS`: a command-line value that is not None
    wins, then the authored value, then the default. Keys that are not
    settings (e.g. a whole ``vars(args)``) are ignored.

    Parameters
    ----------
    cli : dict
        Command-line values; None means "not given".
    authored : dict
        Output of :func:`authored_deformer_settings`.

    Returns
    -------
    dict
        Every key of :data:`DEFAULTS` with its resolved value, plus
        ``"sources"``: a dict mapping each key to ``"cli"``, ``"authored"``
        or ``"default"``.
    """
    cli = cli or {}
    authored = authored or {}
    out: dict = {}
    sources: dict = {}
    for key, default in DEFAULTS.items():
        if cli.get(key) is not None:
            out[key], sources[key] = cli[key], "cli"
        elif authored.get(key) is not None:
            out[key], sources[key] = authored[key], "authored"
        else:
            out[key], sources[key] = default, "default"
    out["sources"] = sources
    return out


def obstacle_settings(prim: Usd.Prim) -> tuple[bool, float]:
    """Obstacle settings of ``prim`` (``LatticeObstacleAPI`` attributes).

    Parameters
    ----------
    prim : pxr.Usd.Prim
        An obstacle prim (a gprim or a Skeleton). The attributes are read by
        name, applied API or not; only authored values count.

    Returns
    -------
    tuple of (bool, float)
        ``(enabled, padding_m)`` from ``usdlattice:enabled`` (default True)
        and ``usdlattice:padding`` (meters, default 0.0).

    Raises
    ------
    SettingsError
        When ``usdlattice:padding`` is not finite or < 0, or
        ``usdlattice:enabled`` is not a bool.
    """
    enabled = True
    padding = 0.0
    value = _authored_value(prim, OBSTACLE_ENABLED)
    if value is not None:
        enabled = _check_bool(prim, OBSTACLE_ENABLED, value)
    value = _authored_value(prim, OBSTACLE_PADDING)
    if value is not None:
        padding = _check_length(prim, OBSTACLE_PADDING, value, allow_zero=True)
    return enabled, padding
