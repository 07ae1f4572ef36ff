"""Writes testdata/fundamental/, OpenCV's seven- and eight-point fundamental matrices on
seeded scenes in pixels (`gctnet_tools.fixtures.fundamental_cases`, in python/; the
committed files name this command)."""

import sys

from gctnet_tools.fixtures.fundamental_cases import main

if __name__ == "__main__":
    sys.exit(main())
