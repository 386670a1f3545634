import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("PYVISTA_OFF_SCREEN", "true")


def pytest_configure(config):
    """Warp quiet and initialised once, before any test runs."""
    import warp as wp

    from warp_sshao.runtime.parallel import quiet_warp

    quiet_warp()
    wp.init()
