"""``python -m stlsynth`` runs the command line."""

import sys

from stlsynth.cli import main

sys.exit(main())
