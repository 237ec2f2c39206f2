"""``python -m pide_cli``: the same as the ``pide`` console script."""

import sys

from pide_cli.main import main

sys.exit(main())
