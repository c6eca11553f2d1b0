"""How the GLM exports write GridLAB-D text: objects, modules, complex values, and the names they give nodes and
inverters (which :mod:`validate.gridlabd.grid` reads back)."""

from __future__ import annotations

import numpy as np

from jaxmg.grid.case import Case
from jaxmg.grid.tables import PHASES


def node_name(node: str) -> str:
    """A feeder bus's GridLAB-D object name."""
    return f"n{node}"


def inverter_name(number: int) -> str:
    """An inverter's GridLAB-D object name, by its number in the case."""
    return f"inv{number}"


def glm_complex(value: complex) -> str:
    """A complex value in GridLAB-D's rectangular form, to 12 significant digits."""
    return f"{value.real:+.12g}{value.imag:+.12g}j"


def glm_object(kind: str, properties: dict[str, object]) -> str:
    """One ``object KIND { ... }`` block, its properties in the given order."""
    body = "".join(f"    {key} {value};\n" for key, value in properties.items())
    return f"object {kind} {{\n{body}}}\n"


def glm_module(name: str, properties: dict[str, object]) -> str:
    """One ``module NAME { ... }`` block."""
    body = "".join(f"    {key} {value};\n" for key, value in properties.items())
    return f"module {name} {{\n{body}}}\n"


def bus_objects(case: Case, bus_phases: dict[str, str], bases: dict[str, float], gfm_voltage: np.ndarray) -> list[str]:
    """Every bus of ``bus_phases`` (in its order) as a ``node`` at its line-to-neutral base ``bases``; the GFMs'
    as swing meters (GFM 1's ``SWING``, the others ``SWING_PQ``) started at ``gfm_voltage`` ((n_gfm, 3) pu)."""
    gfm_of = {inv.node: k for k, inv in enumerate(case.gfms)}
    out = []
    for bus, phases in bus_phases.items():
        props: dict[str, object] = {
            "name": node_name(bus),
            "phases": phases + "N",
            "nominal_voltage": f"{bases[bus]:.12g}",
        }
        kind = "node"
        if bus in gfm_of:
            k = gfm_of[bus]
            kind = "meter"
            props["bustype"] = "SWING" if k == 0 else "SWING_PQ"
            for p, v in zip(PHASES, gfm_voltage[k], strict=True):
                props[f"voltage_{p}"] = glm_complex(v * bases[bus])
        out.append(glm_object(kind, props))
    return out


__all__ = ["bus_objects", "glm_complex", "glm_module", "glm_object", "inverter_name", "node_name"]
