"""`python -m sim.sitl ARGS`: the SITL as a process of its own (what `snakefly fly` and the full pipeline start)."""

import sys

from sim.sitl.cli import main

sys.exit(main())
