"""jaxmg: a JAX-native lab for cyber-resilient control of networked microgrids (IEEE 123-node feeder)."""

__version__ = "0.1.0"
