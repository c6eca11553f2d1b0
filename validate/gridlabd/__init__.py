"""GridLAB-D 6 (the ``gridlabd`` wheel): the GLM export, the 1 ms driver, the HELICS federate, the JAX reference
traces, and the reports over one pipeline (``python -m validate.gridlabd {replay,suite,attacks,fidelity}``)."""
