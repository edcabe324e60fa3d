"""The USD stage of the pipeline: read stages, resolve settings, write layers, the schema plugin.

The only subpackage that imports ``pxr``.
"""
