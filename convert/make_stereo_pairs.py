"""Writes testdata/stereo_pairs/, the real evaluation set
(`gctnet_tools.fixtures.stereo_pairs`, in python/; the committed files name this
command)."""

import sys

from gctnet_tools.fixtures.stereo_pairs import main

if __name__ == "__main__":
    sys.exit(main())
