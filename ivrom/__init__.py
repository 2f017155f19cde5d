"""ivrom: IVROM (Li et al. 2008) in a NumPy Shear-Warp, measured against Mitsuba 3 path tracing.

Public API
----------
load_scene(name_or_path, overrides=()) -> Scene
render(scene, model="ivrom") -> Rendering
"""

from ivrom.errors import InputError
from ivrom.scene import Scene, builtin_scenes, load_scene

__version__ = "0.1.0"

__all__ = ["InputError", "Scene", "__version__", "builtin_scenes", "load_scene"]
