"""Shared pytest setup for convert/: puts convert/ on sys.path so tests can
``import reference``, ``import convert``, ``import make_golden`` (the scripts
there import their siblings directly; convert/ is not a package)."""

import sys
from pathlib import Path

CONVERT_DIR = Path(__file__).resolve().parents[1]
REPO_ROOT = CONVERT_DIR.parent

if str(CONVERT_DIR) not in sys.path:
    sys.path.insert(0, str(CONVERT_DIR))
