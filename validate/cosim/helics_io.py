"""One HELICS value federate on loopback: its setup, its exchange calls and its teardown, for every federate.

    with ValueFederate("owner_MG1", broker, timeout_s) as fed:
        out = fed.publish("MG1/v_correction", "double")
        inp = fed.subscribe("gridlabd/MG1/voltage")
        fed.enter()
        ...

Leaving the block disconnects and frees the federate and closes the library, whatever the way out is.
``helics`` is imported on first use: a process that never joins a co-simulation does not load it.
"""

from __future__ import annotations

from types import TracebackType
from typing import Any, Literal


class ValueFederate:
    """A zmq value federate connected to ``broker`` (``tcp://127.0.0.1:PORT``)."""

    def __init__(self, name: str, broker: str, timeout_s: float) -> None:
        import helics

        self.h = helics
        info = helics.helicsCreateFederateInfo()
        helics.helicsFederateInfoSetCoreTypeFromString(info, "zmq")
        helics.helicsFederateInfoSetCoreInitString(
            info, f"--federates=1 --broker_address={broker} --local_interface=tcp://127.0.0.1 --timeout={timeout_s}s"
        )
        self.fed = helics.helicsCreateValueFederate(name, info)

    def __enter__(self) -> ValueFederate:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self.close()

    def publish(self, key: str, kind: Literal["double", "vector"], units: str = "pu") -> Any:
        data_type = self.h.HELICS_DATA_TYPE_DOUBLE if kind == "double" else self.h.HELICS_DATA_TYPE_VECTOR
        return self.h.helicsFederateRegisterGlobalPublication(self.fed, key, data_type, units)

    def subscribe(self, key: str, units: str = "pu") -> Any:
        return self.h.helicsFederateRegisterSubscription(self.fed, key, units)

    def enter(self) -> None:
        self.h.helicsFederateEnterExecutingMode(self.fed)

    def request_time(self, time_s: float) -> float:
        return self.h.helicsFederateRequestTime(self.fed, time_s)

    def updated(self, subscription: Any) -> bool:
        return bool(self.h.helicsInputIsUpdated(subscription))

    def get_double(self, subscription: Any) -> float:
        return float(self.h.helicsInputGetDouble(subscription))

    def get_vector(self, subscription: Any) -> list[float]:
        return list(self.h.helicsInputGetVector(subscription))

    def send_double(self, publication: Any, value: float) -> None:
        self.h.helicsPublicationPublishDouble(publication, float(value))

    def send_vector(self, publication: Any, values: list[float]) -> None:
        self.h.helicsPublicationPublishVector(publication, [float(v) for v in values])

    def close(self) -> None:
        h = self.h
        h.helicsFederateDisconnect(self.fed)
        h.helicsFederateFree(self.fed)
        h.helicsCloseLibrary()


__all__ = ["ValueFederate"]
