"""Writes testdata/chessboard/, an undistorted stereo chessboard pair with its pose
(`gctnet_tools.fixtures.chessboard_pair`, in python/; the committed files name this
command)."""

import sys

from gctnet_tools.fixtures.chessboard_pair import main

if __name__ == "__main__":
    sys.exit(main())
