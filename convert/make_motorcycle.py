"""Writes testdata/motorcycle/, SIFT matches on Middlebury 2014 Motorcycle
(`gctnet_tools.fixtures.motorcycle`, in python/; the committed files name this
command)."""

import sys

from gctnet_tools.fixtures.motorcycle import main

if __name__ == "__main__":
    sys.exit(main())
