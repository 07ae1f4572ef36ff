"""Writes the evaluation test data and testdata/synthetic_heldout/
(`gctnet_tools.fixtures.eval_data`, in python/; the committed files name this
command)."""

import sys

from gctnet_tools.fixtures.eval_data import main

if __name__ == "__main__":
    sys.exit(main())
