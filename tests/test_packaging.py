"""A regular (non-editable) install carries the network data: the wheel loads both cases from elsewhere."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    done = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(ROOT)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    (path,) = out.glob("*.whl")
    return path


def test_the_wheel_holds_only_the_library_and_its_data(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    top = {name.split("/")[0] for name in names}
    assert {t for t in top if not t.endswith(".dist-info")} == {"jaxmg"}
    assert wheel.name.startswith("jaxmg_microgrids-")
    for required in ("ieee123/line_segments.csv", "ieee123_3mg/case.toml", "ieee123_3mg/environment.toml"):
        assert f"jaxmg/network_data/{required}" in names
    assert "jaxmg/py.typed" in names  # PEP 561: type checkers read the wheel's annotations


def test_an_installed_wheel_loads_both_cases_outside_the_repository(wheel, tmp_path):
    site = tmp_path / "site"
    done = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    script = (
        "import jaxmg; from jaxmg.grid.case import load_case, network_data_root; "
        "print(jaxmg.__file__); print(network_data_root()); "
        "print(load_case('ieee123').name, load_case('ieee123_3mg').name)"
    )
    env = {k: v for k, v in os.environ.items() if k != "JAXMG_NETWORK_DATA"} | {"PYTHONPATH": str(site)}
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=tmp_path, env=env
    )
    assert done.returncode == 0, done.stderr[-3000:]
    package_file, data_root, names = done.stdout.splitlines()
    assert Path(package_file).is_relative_to(site)
    assert Path(data_root) == site / "jaxmg" / "network_data"
    assert names == "ieee123 ieee123_3mg"
