"""``python -m validate.gridlabd``: see :mod:`validate.gridlabd.replay`."""

import sys

from validate.gridlabd.replay import main

if __name__ == "__main__":  # Dask's spawned workers import this module again
    sys.exit(main())
