"""Evaluation commands: a trained policy on the test attacks (``policy``), the suite of every test family for
every controller (``benchmark``), worst-case attacks (``attack``), the baselines' tuning (``tune_baselines``) and
choices made on training draws (``selection``)."""
