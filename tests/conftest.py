import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("PYVISTA_OFF_SCREEN", "true")


@pytest.fixture(scope="session", autouse=True)
def _warp_quiet():
    import warp as wp

    from warp_sshao.runtime.parallel import quiet_warp

    quiet_warp()
    wp.init()
