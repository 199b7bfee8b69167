"""``python -m magman_drake.cli``: the magman command."""

import sys

from magman_drake.cli import main

sys.exit(main())
