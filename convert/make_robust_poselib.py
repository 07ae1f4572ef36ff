"""Writes testdata/robust/poselib.npz and poselib.json, PoseLib's relative pose on the
robust cases of testdata/robust/cases.npz (`gctnet_tools.fixtures.robust_poselib`, in
python/; needs poselib from bench/requirements.txt)."""

import sys

from gctnet_tools.fixtures.robust_poselib import main

if __name__ == "__main__":
    sys.exit(main())
