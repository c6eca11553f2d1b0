"""How the GLM exports write GridLAB-D text: objects, modules, complex values, and the names they give nodes and
inverters (which :mod:`validate.gridlabd.grid` reads back)."""

from __future__ import annotations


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


__all__ = ["glm_complex", "glm_module", "glm_object", "inverter_name", "node_name"]
