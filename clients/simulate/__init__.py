"""Synthetic event camera + LiDAR rig simulator with exact ground truth.

    from evlcal.clients.simulate import simulate, SCENES, Truth
    sim = simulate(scene="office", seed=0, static_s=1.0, motion_s=1.5, lidar="avia")
    sim.recording   # MemoryRecording: events (DAVIS346-like), LiDAR scans, camera model
    sim.truth       # Truth: T_lidar_camera, trajectory, omega, intervals, 3D edges, noise

See :mod:`.simulator` for the timeline, :mod:`.truth` for the frames.
"""

from .events import EventParams
from .lidar import LIDAR_PROFILES
from .presets import SCENES
from .simulator import Simulation, default_camera, simulate, simulate_to_file
from .truth import Truth

__all__ = ["simulate", "simulate_to_file", "Simulation", "SCENES", "Truth", "EventParams", "LIDAR_PROFILES",
           "default_camera"]
