"""``python -m sim.bench`` is ``safety-bench``."""

import sys

from sim.bench.cli import main

sys.exit(main())
