"""Simulation: host-side body and world compilation, and the JAX physics step."""

# the two evaluations of one model (DEVELOPERS.md, "Two physics"): `exact` reproduces EvoGym 2.0.0's
# float64 bits (physics.py), `fast` computes the same equations, constants and contact pairs in any
# floating-point order (fast.py)
PHYSICS = ("exact", "fast")
