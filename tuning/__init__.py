"""Gradient-based gain tuning for jaxquad controllers (objectives, the optax loop, `jaxquad tune`)."""
