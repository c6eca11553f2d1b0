"""Adapters from :mod:`jaxmg.env` to the Gymnasium and PettingZoo APIs (NumPy in, NumPy out)."""
