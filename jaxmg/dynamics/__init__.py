"""The dynamics layer: the GFM/GFL state model and its integrator (``model``), with the inverter
parameters of :mod:`jaxmg.grid.devices`."""
