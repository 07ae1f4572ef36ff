"""The CPU benchmark's documented command; the driver is `gctnet_tools.bench.run`
(python/), see bench/README.md.

    .venv/bin/python bench/run.py            # the grid and the scaling run
    .venv/bin/python bench/run.py --quick    # N = 2000, B = 1 only
"""

import sys

from gctnet_tools.bench.run import main

if __name__ == "__main__":
    sys.exit(main())
