"""Quality assurance: metrics, ``evaluate``, the contact sheet and plots.

The only subpackage that imports PyVista, VTK or matplotlib (lazily, inside the
rendering functions), so ``apply`` without ``--render`` never loads them.
"""
