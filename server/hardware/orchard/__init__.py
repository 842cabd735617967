"""The simulated orchard seen by the simulated Xtion: scene, wind, light, renderer, ground truth.

It belongs to the simulated camera's world, not to the engine: the engine never sees it except
through camera frames (and, in tests and benchmarks, through their ground truth).
"""
