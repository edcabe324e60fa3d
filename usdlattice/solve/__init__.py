"""Geometry and solvers: lattice, ARAP backends, constraints, the body, pose refit, IK, foot plants.

NumPy and SciPy only (libigl for the reference ARAP backend); no USD, no plotting.
"""
