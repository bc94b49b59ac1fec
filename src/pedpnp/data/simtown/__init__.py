"""SimTown: the built-in synthetic benchmark (street world, pedestrian crowd, ray-cast LiDAR)."""

from .generate import SimConfig, load_scene, sim_config_hash, simulate_scene, write_split
from .world import MAP_CHANNELS

__all__ = [
    "MAP_CHANNELS",
    "SimConfig",
    "load_scene",
    "sim_config_hash",
    "simulate_scene",
    "write_split",
]
