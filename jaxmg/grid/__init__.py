"""The grid layer: feeder and case data, the three-phase network model, its power flow and steady states.

``tables`` (CSV/TOML readers), ``feeder`` (the IEEE 123-node feeder), ``case`` (an operating case of it),
``devices`` (the inverters' droop, filter and loop parameters: the droop steady state needs them as much as
the dynamics do), ``network`` (admittances and non-linear injections), ``fixed_point`` (implicit
differentiation of a solve), ``powerflow`` (the solver and its CLI), ``steady_state`` (the islanded droop
steady state).
"""
