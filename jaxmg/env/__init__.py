"""The environment layer: the attack definition (``attacks``), the multi-agent environment
(``environment``), whole-episode rollouts (``rollout``), hand-written controllers (``controllers``), the
``simulate`` CLI and the Gymnasium/PettingZoo ``wrappers``."""
