"""One GridLAB-D simulation of a case, driven 1 ms deltamode step by step through the ``gridlabd`` wheel.

What the wheel does on this feeder (measured; ``validate/README.md`` has the findings, this module's tests
check them):

* ``DirectGridLabD`` runs GridLAB-D inside this process, one model per process, so each simulation lives in
  a process of its own (:mod:`validate.gridlabd.federate`) and dies with it: no worker to orphan.
* After ``set_time_step(0.001)`` each ``step()`` is one deltamode step of 1 ms. Property writes (``Vset``,
  ``Pset``) are safe from the fourth step on; a write in the first steps after the deltamode entry made the
  next ``step()`` hang, so :meth:`GridLabDGrid.start` waits for :data:`SETTLING_STEPS` before its first write.
* ``inverter_dyn`` overwrites each GFM's ``Vset`` and ``Pset`` at its first deltamode step with the values that
  make the initial power flow an equilibrium. :meth:`start` then writes the case's own set-points, and the
  warm-up lets GridLAB-D settle to its own droop equilibrium before the episode's clock starts.
* At every whole second of its clock GridLAB-D also runs its quasi-steady-state step; a ``Vset`` write that
  lands on that step made the dynamic Newton-Raphson fail ("sticking at same iteration"). The warm-up is
  stretched (by under 20 ms) so that the episode's writes, on the JAX model's 20 ms grid, stay 10 ms away
  from every whole second.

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

from jaxmg import outputs
from jaxmg.grid.case import Case
from jaxmg.grid.tables import PHASES
from validate.gridlabd.glm_export import TIME_ACCURATE_CRITERIA, export_model, trigger_player
from validate.gridlabd.glm_format import inverter_name, node_name

STEP_S = 1e-3
# inverter_dyn's own exit criteria (its defaults), used on the steps around each whole second.
DEFAULT_CRITERIA = {
    "voltage_convergence_criterion": "0.01",
    "frequency_convergence_criterion": "1e-5",
    "current_convergence_criterion": "0.01",
}
CROSSING_WINDOW_S = (1.5e-3, 2.5e-3)  # before and after a whole second
SETTLING_STEPS = 4  # deltamode steps before the first property write (see the module docstring)
_NUMBER = r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?"
_COMPLEX = re.compile(rf"^({_NUMBER})({_NUMBER})?([jdr]?)(?:\s+\S+)?$")
_REAL = re.compile(rf"^({_NUMBER})(?:\s+\S+)?$")


def _ok(code: object) -> bool:
    """GridLAB-D's return codes are an enum in the direct binding and ints in the isolated one."""
    return int(getattr(code, "value", code)) == 0


def _fraction_of_second(when: str) -> float:
    """The fractional second of a GridLAB-D time string ('2026-01-01 00:00:01.000927448 UTC'); 0 if none."""
    clock = when.split()[1] if len(when.split()) > 1 else ""
    return float("0." + clock.split(".")[1]) if "." in clock else 0.0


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
    gfm_p: np.ndarray  # (n_gfm,) measured terminal P (inverter_dyn p_measure), per unit of each GFM's rating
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
        outputs.write_text(trigger, trigger_player())
        model = export_model(
            case, gfm_terminal_voltage, stop_s=duration_s + 1.0, trigger_file=str(trigger), time_accurate=time_accurate
        )
        outputs.write_text(glm, model.text)
        self.bus_phases = model.bus_phases  # every exported bus's phases
        self._v_base_of = model.bus_base_volts
        self._gld = gridlabd.DirectGridLabD()
        code = self._gld.load_glm([str(glm)] + (["--verbose"] if verbose else []))
        if not _ok(code):
            raise GridLabDError(f"{glm}: GridLAB-D could not load the model ({code}); run with verbose=True")
        if not _ok(self._gld.set_time_step(STEP_S)):
            raise GridLabDError(f"{glm}: set_time_step({STEP_S}) failed")
        self.time_accurate = time_accurate
        self._guarding = not time_accurate
        self.steps = 0  # deltamode steps taken since the load
        self.warmup_steps = 0
        self.gld_time = ""

    # --- stepping ---

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            if self.time_accurate and self.steps >= SETTLING_STEPS:
                self._guard_whole_second()
            code, when = self._gld.step()
            if not _ok(code):
                raise GridLabDError(f"{self.case.name}: GridLAB-D step {self.steps + 1} failed ({code}) at {when}")
            self.steps += 1
            self.gld_time = when

    def start(self, warmup_s: float, write_grid_s: float = 0.02) -> None:
        """Enter deltamode, write the case's own GFM set-points, and settle for at least ``warmup_s``.

        The episode's writes fall on a grid of ``write_grid_s``; the warm-up is stretched by under one grid
        step so that the episode clock starts half a grid step off GridLAB-D's whole seconds."""
        self.step(SETTLING_STEPS)
        for inv in self.case.gfms:
            self.set(inverter_name(inv.number), "Vset", inv.gfm.v_set_pu)
            self.set(inverter_name(inv.number), "Pset", inv.p_set_kw / inv.rating_kva)
        warmup = round(warmup_s / STEP_S)
        grid = round(write_grid_s / STEP_S)
        self.step(warmup + (grid // 2 - self.steps - warmup) % grid)
        self.warmup_steps = self.steps

    def _guard_whole_second(self) -> None:
        """GridLAB-D's own convergence criteria for the steps around a whole second of its clock.

        Each whole second GridLAB-D runs a quasi-steady step; with the always-met criteria the inverters
        re-enter deltamode from that step's solution and the grid left its equilibrium (GFM 1 went from
        +382 kW to -438 kW and 61.2 Hz in one step, never to recover). With GridLAB-D's criteria on the
        crossing the deltamode episode absorbs it: a two-step glitch, then the same operating point.
        """
        fraction = _fraction_of_second(self.gld_time)
        near = fraction + CROSSING_WINDOW_S[0] >= 1.0 or fraction < CROSSING_WINDOW_S[1]
        if near == self._guarding:
            return
        criteria = DEFAULT_CRITERIA if near else TIME_ACCURATE_CRITERIA
        for inv in self.case.inverters:
            for prop, value in criteria.items():
                if (prop == "current_convergence_criterion") == (inv.kind == "gfl"):
                    self.set(inverter_name(inv.number), prop, float(value))
        self._guarding = near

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
        self.set(inverter_name(self.case.gfms[gfm_position].number), "Vset", value_pu)

    def set_p_set(self, gfm_position: int, value_pu: float) -> None:
        """Per unit of the GFM's rating, as the JAX model's ``p_set``."""
        self.set(inverter_name(self.case.gfms[gfm_position].number), "Pset", value_pu)

    def node_voltage(self, node: str, phase: str) -> complex:
        """Per unit of the node's own base (the feeder's, or a transformer's secondary)."""
        where = f"{node_name(node)}.voltage_{phase}"
        base = self._v_base_of[node]
        return parse_complex(self.get(node_name(node), f"voltage_{phase}"), where) / base

    def observe(self) -> Observation:
        case = self.case
        voltage = np.array([[abs(self.node_voltage(inv.node, p)) for p in PHASES] for inv in case.inverters])
        p, q, f, e = [], [], [], []
        for inv in case.gfms:
            name = inverter_name(inv.number)
            # The controller's own measured P and Q (per unit of rating), the quantities its droops act on.
            p.append(parse_real(self.get(name, "p_measure"), f"{name}.p_measure"))
            q.append(parse_real(self.get(name, "q_measure"), f"{name}.q_measure"))
            f.append(parse_real(self.get(name, "freq"), f"{name}.freq") / case.base.frequency_hz)
            e.append(parse_real(self.get(name, "E_mag"), f"{name}.E_mag"))
        return Observation(self.time_s, voltage, np.array(p), np.array(q), np.array(f), np.array(e))

    def all_node_voltages(self, node_phases: list[tuple[str, str]]) -> np.ndarray:
        """Complex per-unit voltages of the given (node, phase) pairs, each on its node's base."""
        return np.array([self.node_voltage(node, phase) for node, phase in node_phases])


__all__ = ["STEP_S", "GridLabDError", "GridLabDGrid", "Observation", "parse_complex", "parse_real"]
