"""Writes testdata/geometry/, OpenCV's answers on seeded two-view scenes
(`gctnet_tools.fixtures.geometry_cases`, in python/; the committed files name this
command)."""

import sys

from gctnet_tools.fixtures.geometry_cases import main

if __name__ == "__main__":
    sys.exit(main())
