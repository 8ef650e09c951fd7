"""``python -m mtnerve``: the command line, also what ``torchrun -m mtnerve train ...`` starts on every rank."""

import sys

from mtnerve.cli import main

sys.exit(main())
