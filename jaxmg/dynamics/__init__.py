"""The dynamics layer: inverter parameters (``devices``) and the GFM/GFL state model with its integrator
(``model``)."""
