"""Writes testdata/robust/, OpenCV's robust estimators on seeded two-view scenes
(`gctnet_tools.fixtures.robust_cases`, in python/; the committed files name this
command)."""

import sys

from gctnet_tools.fixtures.robust_cases import main

if __name__ == "__main__":
    sys.exit(main())
