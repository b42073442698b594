"""warp_asph: incompressible SPH liquids with continuously adaptive particle sizes, on NVIDIA Warp."""

from .scene import Scene, SceneError, load_scene, parse_scene
from .simulation import Simulation

__all__ = ["Scene", "SceneError", "Simulation", "load_scene", "parse_scene"]
__version__ = "0.1.0"
