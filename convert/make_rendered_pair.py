"""Writes testdata/rendered/, a rendered image pair with a known pose
(`gctnet_tools.fixtures.rendered_pair`, in python/; the committed files name this
command)."""

import sys

from gctnet_tools.fixtures.rendered_pair import main

if __name__ == "__main__":
    sys.exit(main())
