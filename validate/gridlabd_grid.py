"""One GridLAB-D simulation of a case, driven 1 ms deltamode step by step through the ``gridlabd`` wheel.

What the wheel does on this feeder (measured; ``../shared/notes/gridlabd-helics.md`` and this module's tests):

* ``DirectGridLabD`` runs GridLAB-D inside this process, one model per process, so each simulation lives in
  a process of its own (:mod:`validate.gld_federate`) and dies with it: no worker to orphan.
* After ``set_time_step(0.001)`` each ``step()`` is one deltamode step of 1 ms. Property writes (``Vset``,
  ``Pset``) are safe from the fourth step on; a write in the first steps after the deltamode entry made the
  next ``step()`` hang, so :meth:`GridLabDGrid.start` waits for :data:`SETTLING_STEPS` before its first write.
* ``inverter_dyn`` overwrites each GFM's ``Vset`` and ``Pset`` at its first deltamode step with the values that
  make the initial power flow an equilibrium. :meth:`start` then writes the case's own set-points, and the
  warm-up lets GridLAB-D settle to its own droop equilibrium before the episode's clock starts.

Values come back as strings (``'+2369.95-117.27j V'``, ``'+60 Hz'``); :func:`parse_complex` and
:func:`parse_real` read them, and a string they cannot read raises :class:`GridLabDError` naming the object,
property and value.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxmg.case import Case
from jaxmg.tables import PHASES
from validate.glm_export import export_glm, gfm_name, node_name, trigger_player

STEP_S = 1e-3
SETTLING_STEPS = 4  # deltamode steps before the first property write (see the module docstring)
_NUMBER = r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?"
_COMPLEX = re.compile(rf"^({_NUMBER})({_NUMBER})?([jdr]?)(?:\s+\S+)?$")
_REAL = re.compile(rf"^({_NUMBER})(?:\s+\S+)?$")


def _ok(code: object) -> bool:
    """GridLAB-D's return codes are an enum in the direct binding and ints in the isolated one."""
    return int(getattr(code, "value", code)) == 0


class GridLabDError(RuntimeError):
    """GridLAB-D failed to load, step, or report a value."""


def parse_complex(text: str, where: str = "") -> complex:
    """A GridLAB-D complex string: rectangular ``a+bj`` or polar ``m+ad`` (degrees) / ``m+ar`` (radians)."""
    match = _COMPLEX.match(text.strip())
    if not match:
        raise GridLabDError(f"{where}: cannot read {text!r} as a complex number")
    a, b, kind = float(match.group(1)), float(match.group(2) or 0.0), match.group(3)
    if kind == "d":
        return a * complex(math.cos(math.radians(b)), math.sin(math.radians(b)))
    if kind == "r":
        return a * complex(math.cos(b), math.sin(b))
    return complex(a, b)


def parse_real(text: str, where: str = "") -> float:
    match = _REAL.match(text.strip())
    if not match:
        raise GridLabDError(f"{where}: cannot read {text!r} as a number")
    return float(match.group(1))


@dataclass(frozen=True)
class Observation:
    """What one read of the running model returns (per unit, inverter order where it applies)."""

    time_s: float  # episode time (GridLAB-D's clock minus the warm-up)
    terminal_voltage: np.ndarray  # (n_inv, 3) phase magnitudes at every inverter terminal, pu
    gfm_p: np.ndarray  # (n_gfm,) terminal P, per unit of each GFM's rating
    gfm_q: np.ndarray
    gfm_frequency: np.ndarray  # (n_gfm,) per unit
    gfm_emf: np.ndarray  # (n_gfm,) EMF magnitude, pu


class GridLabDGrid:
    """A GridLAB-D model of an islanded case, built from ``network_data/`` and stepped at 1 ms."""

    def __init__(
        self,
        case: Case,
        gfm_terminal_voltage: np.ndarray,
        workdir: Path,
        *,
        duration_s: float,
        verbose: bool = False,
        time_accurate: bool = True,
    ) -> None:
        import gridlabd  # the wheel prints its banner and sets GLPATH on import; keep it out of module import

        self.case = case
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        glm = self.workdir / f"{case.name}.glm"
        trigger = self.workdir / "deltamode_trigger.player"
        trigger.write_text(trigger_player())
        glm.write_text(
            export_glm(
                case,
                gfm_terminal_voltage,
                stop_s=duration_s + 1.0,
                trigger_file=str(trigger),
                time_accurate=time_accurate,
            )
        )
        self._v_base = case.base.kv_ll * 1000.0 / math.sqrt(3.0)
        self._gld = gridlabd.DirectGridLabD()
        code = self._gld.load_glm([str(glm)] + (["--verbose"] if verbose else []))
        if not _ok(code):
            raise GridLabDError(f"{glm}: GridLAB-D could not load the model ({code}); run with verbose=True")
        if not _ok(self._gld.set_time_step(STEP_S)):
            raise GridLabDError(f"{glm}: set_time_step({STEP_S}) failed")
        self.steps = 0  # deltamode steps taken since the load
        self.warmup_steps = 0
        self.gld_time = ""

    # --- stepping ---

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            code, when = self._gld.step()
            if not _ok(code):
                raise GridLabDError(f"{self.case.name}: GridLAB-D step {self.steps + 1} failed ({code}) at {when}")
            self.steps += 1
            self.gld_time = when

    def start(self, warmup_s: float) -> None:
        """Enter deltamode, write the case's own GFM set-points, and settle for ``warmup_s``."""
        self.step(SETTLING_STEPS)
        for inv in self.case.gfms:
            self.set(gfm_name(inv.number), "Vset", inv.gfm.v_set_pu)
            self.set(gfm_name(inv.number), "Pset", inv.p_set_kw / inv.rating_kva)
        self.step(round(warmup_s / STEP_S))
        self.warmup_steps = self.steps

    @property
    def time_s(self) -> float:
        """Episode time: deltamode steps since the warm-up ended, times the step."""
        return (self.steps - self.warmup_steps) * STEP_S

    # --- properties ---

    def get(self, obj: str, prop: str) -> str:
        code, value = self._gld.get_property(obj, prop)
        if not _ok(code) or value is None:
            raise GridLabDError(f"{self.case.name}: cannot read {obj}.{prop} ({code})")
        return str(value)

    def set(self, obj: str, prop: str, value: float) -> None:
        code = self._gld.set_property(obj, prop, f"{value:.12g}")
        if not _ok(code):
            raise GridLabDError(f"{self.case.name}: cannot write {obj}.{prop} = {value!r} ({code})")

    def set_v_set(self, gfm_position: int, value_pu: float) -> None:
        self.set(gfm_name(self.case.gfms[gfm_position].number), "Vset", value_pu)

    def node_voltage(self, node: str, phase: str) -> complex:
        where = f"{node_name(node)}.voltage_{phase}"
        return parse_complex(self.get(node_name(node), f"voltage_{phase}"), where) / self._v_base

    def observe(self) -> Observation:
        case = self.case
        voltage = np.array([[abs(self.node_voltage(inv.node, p)) for p in PHASES] for inv in case.inverters])
        p, q, f, e = [], [], [], []
        for inv in case.gfms:
            name = gfm_name(inv.number)
            power = parse_complex(self.get(name, "VA_Out"), f"{name}.VA_Out") / (inv.rating_kva * 1000.0)
            p.append(power.real)
            q.append(power.imag)
            f.append(parse_real(self.get(name, "freq"), f"{name}.freq") / case.base.frequency_hz)
            e.append(parse_real(self.get(name, "E_mag"), f"{name}.E_mag"))
        return Observation(self.time_s, voltage, np.array(p), np.array(q), np.array(f), np.array(e))

    def all_node_voltages(self, node_phases: list[tuple[str, str]]) -> np.ndarray:
        """Complex per-unit voltages of the given (node, phase) pairs on the feeder's primary base."""
        return np.array([self.node_voltage(node, phase) for node, phase in node_phases])


__all__ = ["STEP_S", "GridLabDError", "GridLabDGrid", "Observation", "parse_complex", "parse_real"]
