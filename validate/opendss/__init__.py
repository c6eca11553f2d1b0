"""Cross-check of the JAX power flow against OpenDSS (dss-python): ``export`` writes a case as a DSS
model, ``crosscheck`` solves it and compares node by node (``python -m validate.opendss``)."""
