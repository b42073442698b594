import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("WARP_ASPH_QUIET", "1")


@pytest.fixture(scope="session", autouse=True)
def _warp():
    import warp as wp

    wp.config.quiet = True
    wp.init()
    yield


@pytest.fixture(scope="session")
def root():
    return ROOT

#: device the physics tests run on: "cpu" in CI; WARP_ASPH_TEST_DEVICE=cuda:0 on a GPU machine
DEVICE = os.environ.get("WARP_ASPH_TEST_DEVICE", "cpu")
