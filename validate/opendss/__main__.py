"""``python -m validate.opendss``: see :mod:`validate.opendss.crosscheck`."""

import sys

from validate.opendss.crosscheck import main

sys.exit(main())
