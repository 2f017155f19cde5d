"""ivrom: IVROM (Li et al. 2008) in a NumPy Shear-Warp, measured against Mitsuba 3 path tracing.

Public API
----------
load_scene(name_or_path, overrides=()) -> Scene
render(scene, model="ivrom", *, prepared=None) -> Rendering
prepare(scene) -> Prepared (classification and light volumes shared across views)
"""

from ivrom.errors import InputError
from ivrom.render import MODELS, Prepared, Rendering, prepare, render
from ivrom.scene import Scene, builtin_scenes, load_scene

__version__ = "0.1.0"

__all__ = [
    "MODELS",
    "InputError",
    "Prepared",
    "Rendering",
    "Scene",
    "__version__",
    "builtin_scenes",
    "load_scene",
    "prepare",
    "render",
]
