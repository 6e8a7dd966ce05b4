"""``python -m warp_organs.cli``: the ``warp-organs`` command line (:func:`warp_organs.cli.main`)."""

import sys

from . import main

sys.exit(main())
