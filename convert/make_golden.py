"""Writes testdata/fixture/ and testdata/golden/ from one seed
(`gctnet_tools.fixtures.golden`, in python/; the committed files name this command)."""

import sys

from gctnet_tools.fixtures.golden import main

if __name__ == "__main__":
    sys.exit(main())
