"""The OpenDSS importer and the power flow on imported feeders, checked against OpenDSS's own solution."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.errors import DataError, InputError
from jaxmg.grid import powerflow as pf
from jaxmg.grid.case import load_case, network_data_root
from jaxmg.grid.imported import node_phase
from jaxmg.grid.imported_network import build_imported_network
from jaxmg.grid.opendss import import_feeder
from validate.opendss.imported import check_file, check_folder

OPENDSS = network_data_root() / "opendss"
IEEE13 = OPENDSS / "13Bus" / "IEEE13Nodeckt.dss"
IEEE37 = OPENDSS / "37Bus" / "ieee37.dss"
GOAL_PU = 1e-6


def test_the_imported_13_node_feeder_solves_as_opendss_does_at_every_node():
    check, _ = check_file(IEEE13)
    assert check.n_covered == check.n_opendss_nodes == 41
    assert check.max_magnitude_error_pu <= GOAL_PU
    assert check.max_angle_error_deg <= 1e-4


def test_opendss_load_bands_bind_on_the_37_node_feeder_and_the_model_follows_them(tmp_path):
    """Four constant-PQ/CVR load phases sit below vminpu in OpenDSS's solution: with the bands the model
    agrees with OpenDSS, with the nominal models everywhere it does not."""
    folder = tmp_path / "ieee37"
    import_feeder(IEEE37, folder)
    check, _ = check_folder(folder)
    assert check.loads_outside_band == 4
    assert check.max_magnitude_error_pu <= GOAL_PU

    case = load_case(folder)
    with jax.enable_x64(True):
        network = build_imported_network(case, np.float64)
        assert network.load_bands is not None
        unbanded = dataclasses.replace(
            network,
            load_bands=dataclasses.replace(
                network.load_bands,
                v_low=jnp.zeros_like(network.load_bands.v_low),
                v_min=jnp.zeros_like(network.load_bands.v_min),
                v_max=jnp.full_like(network.load_bands.v_max, 1e6),
            ),
        )
        errors = []
        for net in (network, unbanded):
            inputs = pf.nominal_inputs(net)
            solution = pf.solve(net, inputs, tol=1e-12, max_iter=200)
            v = np.asarray(pf.node_voltages(net, inputs, solution))
            index = net.info.node_phase_index
            feeder = case.feeder
            errors.append(
                max(
                    abs(np.hypot(*v[:, index[node_phase(n)]]) - abs(u) / (feeder.node_kv_base_ln[n] * 1e3))
                    for n, u in feeder.opendss_voltage.items()
                    if not n.split(".")[0].endswith("_emf")
                )
            )
    assert errors[0] <= GOAL_PU < errors[1]


def test_a_bus_voltage_gradient_with_respect_to_a_load_matches_central_differences():
    case = load_case("ieee13_dss")
    with jax.enable_x64(True):
        network = build_imported_network(case, np.float64)
        inputs = pf.nominal_inputs(network)
        row = network.info.node_phase_index[("675", "A")]
        load = next(k for k, b in enumerate(network.info.injections) if b.element == "Load.675a")

        def v675(p_load):
            s = network.load_s_nominal.at[0, load].set(p_load)
            net = dataclasses.replace(network, load_s_nominal=s)
            solution = pf.solve(net, inputs, tol=1e-13, max_iter=200)
            v = pf.node_voltages(net, inputs, solution)
            return jnp.hypot(v[0, row], v[1, row])

        p0 = network.load_s_nominal[0, load]
        grad = float(jax.jit(jax.grad(v675))(p0))
        voltage = jax.jit(v675)
        h = 1e-4
        central = float((voltage(p0 + h) - voltage(p0 - h)) / (2 * h))
    assert grad < 0
    assert abs(grad - central) <= 1e-6 * abs(central)


def _write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.write_text(text)
    return path


HEAD = "clear\nnew circuit.x basekv=4.16 bus1=a\nnew line.l1 bus1=a bus2=b phases=3 length=1\n"
BASES = "set voltagebases=[4.16]\ncalcv\n"


@pytest.mark.parametrize(
    ("text", "names"),
    [
        ("clear\nnew circuit.x basekv=4.16 bus1=a\nnew lin.l1 bus1=a bus2=b\n", ['"lin" not found', "line: 3"]),
        ("clear\nnew circuit.x basekv=4.16 bus1=a\nredirect nothere.dss\n", ["nothere.dss", "not found"]),
        (HEAD + "new generator.g1 bus1=b kw=100 kv=4.16\n" + BASES, ["Generator.g1", "not supported"]),
        (HEAD + "new load.l1 bus1=b kw=100 kv=4.16\nvsource.source.enabled=no\n" + BASES, ["no source"]),
        (HEAD + "new load.l1 bus1=b kw=100 kv=4.16\n", ["bus a", "no voltage base"]),
        (HEAD + "new load.l1 bus1=b kw=100 kv=4.16 model=6\n" + BASES, ["Load.l1", "model=6"]),
    ],
    ids=["does-not-compile", "missing-redirect", "unsupported-element", "no-source", "no-voltage-base", "load-model"],
)
def test_bad_opendss_input_is_refused_in_one_line_and_nothing_is_written(tmp_path, text, names):
    source = _write(tmp_path, "feeder.dss", text)
    out = tmp_path / "out"
    with pytest.raises(InputError) as raised:
        import_feeder(source, out)
    message = str(raised.value)
    assert "\n" not in message and str(source) in message
    for name in names:
        assert name in message
    assert sorted(p.name for p in tmp_path.iterdir()) == ["feeder.dss"]


def test_an_existing_folder_is_kept_unless_overwrite_is_asked(tmp_path):
    out = tmp_path / "ieee13"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    with pytest.raises(InputError, match="exists"):
        import_feeder(IEEE13, out)
    assert (out / "mine.txt").read_text() == "keep"
    import_feeder(IEEE13, out, overwrite=True)
    assert not (out / "mine.txt").exists() and (out / "case.toml").is_file()


def test_a_damaged_feeder_table_is_refused_naming_file_row_and_field(tmp_path):
    folder = tmp_path / "ieee13_dss"
    shutil.copytree(network_data_root() / "ieee13_dss", folder)
    loads = folder / "loads.csv"
    lines = loads.read_text().splitlines()
    fields = lines[2].split(",")
    fields[4] = "6"  # model
    lines[2] = ",".join(fields)
    loads.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError) as raised:
        load_case(folder)
    assert (raised.value.row, raised.value.field, raised.value.value) == (3, "model", 6)


@pytest.mark.slow
@pytest.mark.parametrize(
    "entry",
    [
        "34Bus/ieee34Mod1.dss",
        "123Bus/IEEE123Master.dss",
        pytest.param("8500-Node/Master.dss", marks=pytest.mark.long),  # a minute on 2 cores: before a release
    ],
    ids=["ieee34mod1", "ieee123", "ieee8500"],
)
def test_every_shipped_ieee_feeder_solves_as_opendss_does_at_every_node(entry):
    check, _ = check_file(OPENDSS / entry)
    assert check.n_covered == check.n_opendss_nodes
    assert check.max_magnitude_error_pu <= GOAL_PU


@pytest.mark.slow
@pytest.mark.long
def test_an_8500_node_bus_voltage_gradient_with_respect_to_a_load_matches_central_differences():
    case = load_case("ieee8500_dss")
    with jax.enable_x64(True):
        network = build_imported_network(case, np.float64)
        inputs = pf.nominal_inputs(network)
        load = next(k for k, b in enumerate(network.info.injections) if b.element.lower() == "load.138236b0")
        row = network.info.node_phase_index[(network.info.injections[load].node, "A")]

        def voltage(p_load):
            net = dataclasses.replace(network, load_s_nominal=network.load_s_nominal.at[0, load].set(p_load))
            solution = pf.solve(net, inputs, tol=1e-13, max_iter=300)
            v = pf.node_voltages(net, inputs, solution)
            return jnp.hypot(v[0, row], v[1, row])

        p0 = network.load_s_nominal[0, load]
        grad = float(jax.jit(jax.grad(voltage))(p0))
        h = 1e-3
        at = jax.jit(voltage)
        central = float((at(p0 + h) - at(p0 - h)) / (2 * h))
    assert grad < 0
    assert abs(grad - central) <= 1e-5 * abs(central)


@pytest.mark.slow
def test_the_device_scaling_script_runs_at_small_sizes_on_a_cpu(tmp_path):
    import os
    import subprocess

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "DEVICE_SMALL": "1", "PYTHONPATH": str(root)}
    done = subprocess.run(
        ["bash", str(root / "benchmarks" / "device_scaling.sh"), str(tmp_path)],
        capture_output=True, text=True, timeout=600, env=env,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    report = (tmp_path / "feeder_scaling.txt").read_text()
    assert "env-steps/s, ieee13_2mg, 16 envs" in report
    assert any(line.split()[:2] == ["13", "41"] for line in report.splitlines())  # the feeder's row, 41 nodes
    assert (tmp_path / "feeder_scaling.png").stat().st_size > 0


def test_anderson_acceleration_reaches_the_same_fixed_point_in_fewer_iterations_with_the_same_gradient():
    """A slowly contracting affine map (spectral radius 0.97): the accelerated forward pass lands on the plain
    one's fixed point in a fraction of its iterations, and the implicit gradient does not depend on it."""
    from jaxmg.grid.fixed_point import solve_fixed_point

    with jax.enable_x64(True):
        rng = np.random.default_rng(0)
        q, _ = np.linalg.qr(rng.normal(size=(40, 40)))
        a = jnp.asarray(q @ np.diag(np.linspace(0.2, 0.97, 40)) @ q.T)

        def f(x, theta):
            return a @ x + theta

        theta = jnp.asarray(rng.normal(size=40))
        plain = solve_fixed_point(f, theta, jnp.zeros(40), 1e-12, 5000)
        fast = solve_fixed_point(f, theta, jnp.zeros(40), 1e-12, 5000, 5)
        exact = np.linalg.solve(np.eye(40) - np.asarray(a), np.asarray(theta))
        assert np.max(np.abs(np.asarray(fast.value) - exact)) <= 1e-9
        assert int(fast.iterations) * 5 < int(plain.iterations)

        def loss(theta, acceleration):
            return jnp.sum(solve_fixed_point(f, theta, jnp.zeros(40), 1e-12, 5000, acceleration).value ** 2)

        grads = [np.asarray(jax.grad(loss)(theta, m)) for m in (0, 5)]
    np.testing.assert_allclose(grads[1], grads[0], rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_a_case_on_an_imported_feeder_builds_its_microgrids_and_environment():
    """ieee13_2mg: two microgrids joined by the feeder's switch, an environment of two agents whose first
    unattacked step holds the steady state."""
    from jaxmg.env.controllers import microgrid_adjacency, microgrid_of_node
    from jaxmg.env.environment import make

    case = load_case("ieee13_2mg")
    membership = microgrid_of_node(case)
    assert (membership["632"], membership["671"], membership["692"], membership["675"]) == (1, 1, 2, 2)
    env, params = make(case)
    np.testing.assert_array_equal(microgrid_adjacency(case, env), [[0.0, 1.0], [1.0, 0.0]])
    _, state = env.reset(jax.random.key(0), params)
    *_, info = env.step(jax.random.key(1), state, jnp.zeros(env.n_agents), params)
    assert env.n_agents == 2 and bool(info["converged"])
