"""The environment layer: the attack definition (``attacks``), the multi-agent environment (``environment``) and
its extras, each alone (``actions``, ``arming``, ``link``, ``meters``, ``history``, ``faults``), its settings
(``config``), whole-episode rollouts (``rollout``), hand-written controllers (``controllers``), the ``simulate``
CLI and the Gymnasium/PettingZoo ``wrappers``."""
