"""``python -m lie_estimation.cli``: the ``localisation`` command without an installed console script."""

import sys

from . import main

sys.exit(main())
