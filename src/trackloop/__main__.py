"""``python -m trackloop``: the same as the ``trackloop`` console script."""

import sys

from trackloop.cli import main

sys.exit(main())
