"""SimTown: the built-in synthetic benchmark (street world, pedestrian crowd, ray-cast LiDAR)."""

from .config import SimConfig, SimKnobs, sim_config_hash
from .generate import load_scene, simulate_scene, write_split
from .world import MAP_CHANNELS

__all__ = [
    "MAP_CHANNELS",
    "SimConfig",
    "SimKnobs",
    "load_scene",
    "sim_config_hash",
    "simulate_scene",
    "write_split",
]
