"""The world: map generation, kinematics, range sensing, the radio link model and metrics.

numpy only, no I/O; every random draw comes from a passed ``numpy.random.Generator``.
"""
