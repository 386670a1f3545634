"""What is rendered: scene files and built-in scenes (``files``), mesh files (``meshio``), the camera
(``camera``) and the lights (``lights``).
"""
from .files import Scene, list_scenes, load_scene  # noqa: F401  (the package's entry points)
