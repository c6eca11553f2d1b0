"""``python -m validate.gridlabd``: see :mod:`validate.gridlabd.replay`."""

import sys

from validate.gridlabd.replay import main

sys.exit(main())
