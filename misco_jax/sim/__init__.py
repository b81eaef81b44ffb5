"""Simulation: host-side body and world compilation, and the JAX physics step."""
