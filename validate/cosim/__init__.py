"""HELICS co-simulation plumbing shared by the orchestrator and every federate: the ``protocol`` (case
spec, constants), ``helics_io`` (federate setup and teardown), the ``orchestrator`` (one case's processes),
the owners' ``policy_federate`` and the ``owner_policy`` files."""
