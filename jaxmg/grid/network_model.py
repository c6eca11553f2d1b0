"""The network model's types: what :func:`jaxmg.grid.network.build_network` assembles and the power flow solves.

:class:`Network` holds the dense linear maps of a case reduced to its non-linear injections, real-split;
:class:`NetworkInfo` the static names and index maps; :class:`LoadBands` OpenDSS's voltage dependence of
the loads of an imported feeder. Two builders produce them: the hand-built feeder's
(:mod:`jaxmg.grid.network`) and the imported OpenDSS feeder's (:mod:`jaxmg.grid.imported_network`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxmg.errors import DataError
from jaxmg.grid.case import Case

NodePhase = tuple[str, str]


@dataclass(frozen=True)
class NonlinearInjection:
    """A load or GFL whose current depends on its voltage: ``kind`` 'PQ' or 'I'; ``phases`` one phase (wye) or
    two (delta, from-to)."""

    node: str
    phases: str
    kind: str
    s_nominal: complex  # consumed power at nominal voltage, per-phase per unit (zero for inverters)
    v_nominal: float  # its terminals' nominal voltage, per unit of its node's base: 1 (wye) or sqrt(3) (delta)
    element: str = ""  # the load it is a phase of, where the feeder names its loads (an imported feeder)


@dataclass(frozen=True)
class SourceTerminal:
    """One phase of a source: a stiff source phase, or the EMF of a grid-forming inverter (in case order)."""

    node: str
    phase: str


@dataclass(frozen=True)
class NetworkInfo:
    """Names and index maps of a built network (static: not traced by JAX)."""

    case_name: str
    islanded: bool
    node_phases: tuple[NodePhase, ...]
    node_phase_index: dict[NodePhase, int]
    base_kv: dict[str, float]  # node -> line-to-line voltage base, kV
    injections: tuple[NonlinearInjection, ...]  # in branch-voltage order
    sources: tuple[SourceTerminal, ...]
    gfl_numbers: tuple[int, ...]
    deenergized_nodes: tuple[str, ...]
    microgrid_of_node: dict[str, int]
    # Anderson depth of the power flow's fixed point (jaxmg.grid.fixed_point); 0: plain iteration.
    fixed_point_acceleration: int = 0

    def index(self, node: str, phase: str) -> int:
        return self.node_phase_index[(node, phase)]

    def __hash__(self) -> int:
        return hash((self.case_name, self.node_phases))


class LoadBands(struct.PyTreeNode):
    """OpenDSS's voltage dependence of each branch, with ``x = |U| / v_nominal``: between ``v_min`` and ``v_max``
    a power branch draws ``P x^p_exponent + j Q x^q_exponent`` (a current branch its nominal current); above
    ``v_max`` and below ``v_low`` it is the constant impedance that matches there; in between its current
    magnitude is linear in ``x`` with slope ``low_slope`` (per unit of the nominal current)."""

    p_exponent: jax.Array  # (n_b,)
    q_exponent: jax.Array
    v_low: jax.Array
    v_min: jax.Array
    v_max: jax.Array
    low_slope: jax.Array


class Network(struct.PyTreeNode):
    """Dense linear maps of one case, real-split: a complex ``m x n`` map is a real ``2m x 2n`` block.

    Vectors are stacked ``[real; imag]`` with shape ``(2, n)``.
    """

    branch_from_source: jax.Array  # (2 n_b, 2 n_src)
    branch_from_branch: jax.Array  # (2 n_b, 2 n_b)
    node_from_source: jax.Array  # (2 N, 2 n_src)
    node_from_branch: jax.Array  # (2 N, 2 n_b)
    source_current_from_source: jax.Array  # (2 n_src, 2 n_src)
    source_current_from_branch: jax.Array  # (2 n_src, 2 n_b)
    load_s_nominal: jax.Array  # (2, n_load_injections) consumed power at nominal voltage
    branch_is_current: jax.Array  # (n_b,) 1 for constant-current, 0 for constant-power
    branch_v_nominal: jax.Array  # (n_b,)
    nominal_source: jax.Array  # (2, n_src) stiff-source phasors, or balanced 1 pu EMFs
    nominal_gfl_power: jax.Array  # (2, n_gfl) GFL set-points, three-phase, per unit of the kVA base
    info: NetworkInfo = struct.field(pytree_node=False)
    # None: constant-power and constant-current branches at every voltage (a hand-built feeder's loads).
    load_bands: LoadBands | None = None

    @property
    def n_branches(self) -> int:
        return self.branch_v_nominal.shape[0]

    @property
    def n_sources(self) -> int:
        return self.nominal_source.shape[1]

    @property
    def n_gfl(self) -> int:
        return len(self.info.gfl_numbers)

    def astype(self, dtype: jnp.dtype) -> Network:
        """The same network with every float array cast to ``dtype`` (float64 needs ``jax_enable_x64``)."""
        return jax.tree_util.tree_map(lambda x: x.astype(dtype), self)


def complex_block(matrix: np.ndarray) -> np.ndarray:
    """Real ``[[Re, -Im], [Im, Re]]`` block of a complex matrix, acting on stacked ``[re; im]`` vectors."""
    return np.block([[matrix.real, -matrix.imag], [matrix.imag, matrix.real]])


def split(vector: np.ndarray) -> np.ndarray:
    """Complex ``(n,)`` to real ``(2, n)``."""
    return np.stack([vector.real, vector.imag])


def unsplit(vector: np.ndarray | jax.Array) -> np.ndarray:
    """Real ``(2, ...)`` (JAX or NumPy) to complex128 NumPy ``(...)``."""
    return np.asarray(vector[0], np.float64) + 1j * np.asarray(vector[1], np.float64)


def balanced(magnitude: float, angle_rad: float = 0.0) -> np.ndarray:
    """Balanced positive-sequence phasors A, B, C."""
    shifts = np.array([0.0, -2.0 * np.pi / 3.0, 2.0 * np.pi / 3.0])
    return magnitude * np.exp(1j * (angle_rad + shifts))


# --- topology ----------------------------------------------------------------------------------


def assign_microgrids(case: Case, reach: Callable[[str], Iterable[str]], energized: set[str]) -> dict[str, int]:
    """Each energized node's microgrid: the microgrid of the GFM whose node ``reach``es it with the tie switches
    open. Two GFMs in one microgrid, a node no GFM reaches, and an inverter outside its microgrid are refused."""
    membership: dict[str, int] = {}
    path = case.folder / "case.toml"
    ties = list(case.tie_switches)
    for gfm in case.gfms:
        if gfm.node in membership:
            raise DataError(path, None, "microgrids.tie_switches", ties, f"GFM {gfm.number} shares a microgrid")
        membership.update(dict.fromkeys(reach(gfm.node), gfm.microgrid))
    orphans = sorted(energized - set(membership))
    if orphans:
        raise DataError(path, None, "microgrids.tie_switches", ties, f"nodes {orphans[:5]} in no MG")
    for inv in case.inverters:
        if membership[inv.node] != inv.microgrid:
            raise DataError(
                case.folder / "inverters.csv",
                None,
                "microgrid",
                inv.microgrid,
                f"inverter {inv.number} at node {inv.node} lies in microgrid {membership[inv.node]}",
            )
    return membership


LinearMaps = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""node_from_source, node_from_branch, current_from_source, current_from_branch (complex, float64)."""


def filter_impedance_pu(case: Case, inverter) -> complex:
    """A grid-forming inverter's filter impedance on the case's power base (its data is on its own rating)."""
    return complex(inverter.forming.r_filter_pu, inverter.forming.x_filter_pu) * case.base.kva / inverter.rating_kva


def as_network(
    case: Case,
    maps: LinearMaps,
    incidence: np.ndarray,
    n_load_injections: int,
    nominal_source: np.ndarray,
    info: NetworkInfo,
    *,
    dtype: Any = np.float32,
    load_bands: LoadBands | None = None,
) -> Network:
    """The :class:`Network` of the linear maps (computed in float64, cast once to ``dtype``), the branch-by-node
    ``incidence``, the injections' parameters (``info.injections``, loads first) and the nominal sources."""
    node_from_source, node_from_branch, current_from_source, current_from_branch = maps
    injections = info.injections
    return Network(
        branch_from_source=jnp.asarray(complex_block(incidence @ node_from_source), dtype),
        branch_from_branch=jnp.asarray(complex_block(incidence @ node_from_branch), dtype),
        node_from_source=jnp.asarray(complex_block(node_from_source), dtype),
        node_from_branch=jnp.asarray(complex_block(node_from_branch), dtype),
        source_current_from_source=jnp.asarray(complex_block(current_from_source), dtype),
        source_current_from_branch=jnp.asarray(complex_block(current_from_branch), dtype),
        load_s_nominal=jnp.asarray(split(np.array([b.s_nominal for b in injections[:n_load_injections]])), dtype),
        branch_is_current=jnp.asarray([b.kind == "I" for b in injections], dtype),
        branch_v_nominal=jnp.asarray([b.v_nominal for b in injections], dtype),
        nominal_source=jnp.asarray(split(nominal_source), dtype),
        nominal_gfl_power=jnp.asarray(
            split(np.array([complex(g.p_set_kw, g.q_set_kvar) / case.base.kva for g in case.gfls]).reshape(-1)),
            dtype,
        ),
        info=info,
        load_bands=load_bands,
    )
