"""Registration of the ``usdLattice`` codeless USD schema plugin.

The package ships a codeless schema library (``LatticeDeformerAPI`` and
``LatticeObstacleAPI``) in ``usdlattice/usd/resources/usdLattice``.
:func:`register` makes it known to USD's plugin registry.

.. important::

   USD builds its schema registry **once**, the first time anything needs it
   (opening a stage, applying an API, querying :class:`pxr.Usd.SchemaRegistry`).
   Plugins registered after that are not seen by the schema registry, so
   :func:`register` must run before the first stage is opened in the process.
   ``import usdlattice`` calls it; scripts that use pxr before importing
   usdlattice should import it (or call :func:`register`) first, or set
   ``PXR_PLUGINPATH_NAME`` to :func:`plugin_path` before starting Python.

This module is cheap to import: it only imports :mod:`pxr.Plug` when
:func:`register` is called, and never :mod:`pxr.Usd`.
"""

from __future__ import annotations

import os
import sys
import threading
import warnings

#: Name of the plugin, the ``libraryName`` of the schema.
PLUGIN_NAME = "usdLattice"
#: Schema identifiers provided by the plugin.
SCHEMAS = ("LatticeDeformerAPI", "LatticeObstacleAPI")

_lock = threading.Lock()
_registered = False


def plugin_path() -> str:
    """Absolute path of the plugin folder (the one holding ``plugInfo.json``).

    Computed from the location of the installed package, so it is right for
    a wheel install (``site-packages/usdlattice/usd/resources/usdLattice``) as
    well as for an editable install (the source tree).

    Returns
    -------
    str
        Absolute, symlink-resolved folder path; suitable for
        ``PXR_PLUGINPATH_NAME``.
    """
    here = os.path.dirname(os.path.realpath(__file__))
    return os.path.join(here, "resources", PLUGIN_NAME)


def register() -> bool:
    """Register the usdLattice schema plugin with USD (idempotent).

    Calls ``Plug.Registry().RegisterPlugins(plugin_path())`` the first time,
    unless a plugin named ``usdLattice`` is already registered (for example
    through ``PXR_PLUGINPATH_NAME``). Later calls do nothing. Thread-safe.

    Must run before the first stage is opened in the process (see the module
    documentation). If :mod:`pxr.Usd` was already imported when the plugin
    gets registered and the schemas turn out to be missing from the schema
    registry, a :class:`RuntimeWarning` says so.

    Returns
    -------
    bool
        True when this call registered the plugin, False when it was already
        registered.

    Raises
    ------
    RuntimeError
        When ``plugInfo.json`` is missing from the package or USD does not
        accept it.
    """
    global _registered
    with _lock:
        if _registered:
            return False
        from pxr import Plug

        registry = Plug.Registry()
        if registry.GetPluginWithName(PLUGIN_NAME) is not None:
            _registered = True
            return False
        path = plugin_path()
        if not os.path.isfile(os.path.join(path, "plugInfo.json")):
            raise RuntimeError(f"usdlattice: schema plugin is missing: no plugInfo.json in {path}")
        registry.RegisterPlugins(path)
        if registry.GetPluginWithName(PLUGIN_NAME) is None:
            raise RuntimeError(f"usdlattice: USD did not register the schema plugin in {path}")
        _registered = True
    if "pxr.Usd" in sys.modules and not schemas_available():
        warnings.warn(
            "usdlattice: the usdLattice schemas were registered after USD built its schema "
            "registry, so LatticeDeformerAPI/LatticeObstacleAPI are unknown in this process; "
            "import usdlattice before opening any stage, or set PXR_PLUGINPATH_NAME to "
            f"{plugin_path()}",
            RuntimeWarning,
            stacklevel=2,
        )
    return True


def schemas_available() -> bool:
    """Whether USD's schema registry knows both usdLattice API schemas.

    Imports :mod:`pxr.Usd` and, if it was not built yet, builds the schema
    registry: call it only after :func:`register`.

    Returns
    -------
    bool
        True when ``FindAppliedAPIPrimDefinition`` finds every schema of
        :data:`SCHEMAS`.
    """
    from pxr import Usd

    reg = Usd.SchemaRegistry()
    return all(reg.FindAppliedAPIPrimDefinition(name) is not None for name in SCHEMAS)
