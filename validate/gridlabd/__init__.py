"""GridLAB-D 6 (the ``gridlabd`` wheel): the GLM export, the 1 ms driver, the HELICS federate, the JAX
reference traces, and the replay and fidelity reports (``python -m validate.gridlabd``)."""
