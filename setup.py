"""Ships the repository's ``network_data/`` inside the wheel, as ``jaxmg/network_data``.

The case data lives at the repository root (one home for the IEEE-123 tables and their sources, read by
a source checkout and by an editable install); a regular install copies it into the package, where
:func:`jaxmg.grid.case.network_data_root` finds it. Everything else is in ``pyproject.toml``.
"""

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

# The OpenDSS files of the IEEE feeders (and their license) travel with the imported feeders.
DATA_SUFFIXES = {".csv", ".toml", ".md", ".dss", ".txt"}


class BuildPyWithNetworkData(build_py):
    def run(self) -> None:
        super().run()
        if self.editable_mode:
            return  # an editable install reads the checkout's network_data/ directly
        source = Path(__file__).resolve().parent / "network_data"
        target = Path(self.build_lib) / "jaxmg" / "network_data"
        for path in sorted(source.rglob("*")):
            if path.is_file() and path.suffix.lower() in DATA_SUFFIXES:
                destination = target / path.relative_to(source)
                destination.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(path, destination)


setup(cmdclass={"build_py": BuildPyWithNetworkData})
