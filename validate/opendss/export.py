"""Write a case from ``network_data/`` as an OpenDSS model, element for element as the JAX model sees it.

The export applies the same topology rules (:func:`jaxmg.grid.network.topology`), so both engines simulate the
same grid: closed switches become near-zero lines, regulators ideal single-phase units at their fixed taps
(negligible leakage), loads single-phase objects at the nominal voltage of their connection. Constant-power
and constant-current loads keep their model over the whole voltage range (OpenDSS would otherwise switch
them to constant impedance outside 0.95-1.05 pu). Grid-forming inverters become voltage sources with the
filter as their internal impedance, their EMFs given by the caller (the islanded steady state).
"""

from __future__ import annotations

import math

import numpy as np

from jaxmg.grid.case import Case
from jaxmg.grid.network import topology
from jaxmg.grid.tables import PHASES

SWITCH_OHM = 1e-7
REGULATOR_XHL_PCT = 1e-4
STIFF_SOURCE_OHM = 1e-7
LOAD_MODEL = {"PQ": 1, "Z": 2, "I": 5}
LOAD_VOLTAGE_RANGE = (0.5, 1.5)


def _nodes(phases: str) -> str:
    return ".".join(str(PHASES.index(p) + 1) for p in phases)


def _lower_triangle(matrix: np.ndarray) -> str:
    rows = [" ".join(f"{matrix[i, j]:.12g}" for j in range(i + 1)) for i in range(matrix.shape[0])]
    return "[" + " | ".join(rows) + "]"


def export_dss(
    case: Case,
    gfm_emf: np.ndarray | None = None,
    gfl_power_kva: np.ndarray | None = None,
) -> str:
    """DSS commands for ``case``.

    Args:
        case: a case with a stiff source, or an islanded one.
        gfm_emf: complex, one per GFM, phase A, per unit; needed for an islanded case.
        gfl_power_kva: complex, one per GFL, three-phase; overrides the GFL set-points of the data.

    Returns:
        The commands: the sources, line codes, lines, switches and regulators, transformers, capacitors, loads,
        the GFLs as negative loads, and the solution settings, one per line.
    """
    topo = topology(case)
    kv_ln = case.base.kv_ll / math.sqrt(3.0)
    out = ["Clear", f"Set DefaultBaseFrequency={case.base.frequency_hz:g}"]
    out += _sources(case, gfm_emf)
    out += _linecodes(case, topo)
    out += _lines(topo)
    out += _links(topo, kv_ln)
    out += _transformers(topo)
    out += _capacitors(case, topo, kv_ln)
    out += _loads(case, topo, kv_ln)
    out += _gfls(case, gfl_power_kva, kv_ln)
    out += _settings(case, topo)
    return "\n".join(out) + "\n"


def _sources(case: Case, gfm_emf: np.ndarray | None) -> list[str]:
    """The circuit's source: the stiff source, or each GFM as a voltage source at its EMF behind its filter."""
    base = case.base
    if case.source:
        src = case.source
        return [
            f"New Circuit.{case.name} bus1={src.node} basekv={base.kv_ll:g} pu={src.v_pu:.12g} "
            f"angle={src.angle_deg:.12g} phases=3 R1={STIFF_SOURCE_OHM} X1={STIFF_SOURCE_OHM} "
            f"R0={STIFF_SOURCE_OHM} X0={STIFF_SOURCE_OHM}"
        ]
    if gfm_emf is None or len(gfm_emf) != len(case.gfms):
        raise ValueError(f"an islanded case needs one EMF per GFM ({len(case.gfms)})")
    out = []
    for k, (inv, emf) in enumerate(zip(case.gfms, gfm_emf, strict=True)):
        z_ohm = complex(inv.gfm.r_filter_pu, inv.gfm.x_filter_pu) * base.kv_ll**2 * 1000.0 / inv.rating_kva
        keyword = f"New Circuit.{case.name}" if k == 0 else f"New Vsource.gfm{inv.number}"
        out.append(
            f"{keyword} bus1={inv.node} basekv={base.kv_ll:g} pu={abs(emf):.12g} "
            f"angle={math.degrees(np.angle(emf)):.12g} phases=3 R1={z_ohm.real:.12g} X1={z_ohm.imag:.12g} "
            f"R0={z_ohm.real:.12g} X0={z_ohm.imag:.12g}"
        )
    return out


def _linecodes(case: Case, topo) -> list[str]:
    """One line code per line configuration in use: its phases' R, X and C matrices per mile."""
    out = []
    for config in sorted({ln.segment.config for ln in topo.lines}, key=int):
        cfg = case.feeder.configurations[config]
        idx = [PHASES.index(p) for p in cfg.phases]
        z = np.array(cfg.z_ohm_per_mile)[np.ix_(idx, idx)]
        c_nf = np.array(cfg.b_us_per_mile)[np.ix_(idx, idx)] * 1e3 / (2 * math.pi * case.base.frequency_hz)
        out.append(
            f"New Linecode.cfg{config} nphases={len(idx)} units=mi rmatrix={_lower_triangle(z.real)} "
            f"xmatrix={_lower_triangle(z.imag)} cmatrix={_lower_triangle(c_nf)}"
        )
    return out


def _lines(topo) -> list[str]:
    """Each line segment on its line code."""
    out = []
    for ln in topo.lines:
        nodes = _nodes(ln.phases)
        out.append(
            f"New Line.L_{ln.node_a}_{ln.node_b} phases={len(ln.phases)} bus1={ln.node_a}.{nodes} "
            f"bus2={ln.node_b}.{nodes} linecode=cfg{ln.segment.config} length={ln.segment.length_ft:.12g} units=ft"
        )
    return out


def _links(topo, kv_ln: float) -> list[str]:
    """Closed switches as near-zero lines; regulators as ideal single-phase transformers at their fixed taps."""
    out = []
    for link in topo.links:
        if link.name.startswith("switch"):
            out.append(
                f"New Line.SW_{link.parent}_{link.child} phases=3 bus1={link.parent} bus2={link.child} "
                f"r1={SWITCH_OHM} x1=0 r0={SWITCH_OHM} x0=0 c1=0 c0=0 length=1"
            )
            continue
        for phase, ratio in sorted(link.ratios.items()):
            node = PHASES.index(phase) + 1
            out.append(
                f"New Transformer.{link.name.replace(' ', '_')}_{phase} phases=1 windings=2 "
                f"buses=[{link.parent}.{node} {link.child}.{node}] conns=[wye wye] kvs=[{kv_ln:.12g} {kv_ln:.12g}] "
                f"kvas=[5000 5000] XHL={REGULATOR_XHL_PCT} %loadloss=0 %noloadloss=0 %imag=0 ppm=0 "
                f"taps=[1 {ratio:.12g}]"
            )
    return out


def _transformers(topo) -> list[str]:
    """Each three-phase transformer (XFM-1) on its own kVA base."""
    return [
        f"New Transformer.{x.name} phases=3 windings=2 buses=[{x.node_high} {x.node_low}] "
        f"conns=[{x.conn_high} {x.conn_low}] kvs=[{x.kv_high:g} {x.kv_low:g}] kvas=[{x.kva:g} {x.kva:g}] "
        f"%rs=[{x.r_pct / 2:.12g} {x.r_pct / 2:.12g}] XHL={x.x_pct:.12g} %noloadloss=0 %imag=0"
        for x in topo.transformers
    ]


def _capacitors(case: Case, topo, kv_ln: float) -> list[str]:
    """Each energized capacitor bank's phases as single-phase capacitors."""
    out = []
    for cap in case.feeder.capacitors:
        if cap.node not in topo.energized:
            continue
        for phase, kvar in zip(PHASES, cap.kvar, strict=True):
            if kvar:
                out.append(
                    f"New Capacitor.C_{cap.node}_{phase} bus1={cap.node}.{PHASES.index(phase) + 1} phases=1 "
                    f"kV={kv_ln:.12g} kvar={kvar:.12g}"
                )
    return out


def _loads(case: Case, topo, kv_ln: float) -> list[str]:
    """Each energized spot load's phases as single-phase loads at the nominal voltage of their connection,
    keeping their model over :data:`LOAD_VOLTAGE_RANGE`."""
    vmin, vmax = LOAD_VOLTAGE_RANGE
    out = []
    for load in case.feeder.loads:
        if load.node not in topo.energized:
            continue
        for k in range(3):
            kw, kvar = load.kw[k] * case.load_scale, load.kvar[k] * case.load_scale
            if not (kw or kvar):
                continue
            if load.connection == "wye":
                bus, conn, kv = f"{load.node}.{k + 1}", "wye", kv_ln
            else:
                bus, conn, kv = f"{load.node}.{k + 1}.{(k + 1) % 3 + 1}", "delta", case.base.kv_ll
            out.append(
                f"New Load.{load.node}_{k + 1} bus1={bus} phases=1 conn={conn} kV={kv:.12g} kW={kw:.12g} "
                f"kvar={kvar:.12g} model={LOAD_MODEL[load.kind]} vminpu={vmin} vmaxpu={vmax}"
            )
    return out


def _gfls(case: Case, gfl_power_kva: np.ndarray | None, kv_ln: float) -> list[str]:
    """Each GFL as three constant-power single-phase loads of minus a third of its output."""
    vmin, vmax = LOAD_VOLTAGE_RANGE
    gfls = case.gfls
    powers = [complex(g.p_set_kw, g.q_set_kvar) for g in gfls] if gfl_power_kva is None else list(gfl_power_kva)
    out = []
    for inv, power in zip(gfls, powers, strict=True):
        for k, _ in enumerate(PHASES):
            out.append(
                f"New Load.gfl{inv.number}_{k + 1} bus1={inv.node}.{k + 1} phases=1 conn=wye kV={kv_ln:.12g} "
                f"kW={-power.real / 3:.12g} kvar={-power.imag / 3:.12g} model=1 vminpu={vmin} vmaxpu={vmax}"
            )
    return out


def _settings(case: Case, topo) -> list[str]:
    """The voltage bases (the feeder's and each transformer secondary's) and the solution settings."""
    bases = sorted({case.base.kv_ll} | {x.kv_low for x in topo.transformers}, reverse=True)
    return [
        f"Set VoltageBases=[{', '.join(f'{b:g}' for b in bases)}]",
        "CalcVoltageBases",
        "Set ControlMode=Off",
        "Set MaxIterations=100",
        "Set Tolerance=1e-12",
    ]
