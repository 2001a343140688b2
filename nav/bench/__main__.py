"""python -m nav.bench: Table I (see nav/bench/cli.py)."""

import sys

from nav.bench.cli import main

sys.exit(main())
