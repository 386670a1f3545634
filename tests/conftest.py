import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("PYVISTA_OFF_SCREEN", "true")


@pytest.fixture(scope="package", autouse=True)
def _warp_quiet():
    """Warp quiet and initialised once, inside pytest's output capture (Warp's no-CUDA line)."""
    import warp as wp

    from warp_sshao.runtime.parallel import quiet_warp

    quiet_warp()
    wp.init()
