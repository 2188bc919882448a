"""Simulator physics tests (first set; the shared small recording lives in conftest.py)."""

import numpy as np
import pytest

from evlcal.clients.simulate import SCENES, Truth, simulate
from evlcal.service.errors import SimulationError


def test_truth_json_round_trip_and_frames():
    sim = simulate("office", seed=3, static_s=0.1, motion_s=0.1)
    tr = sim.truth
    back = Truth.from_json(tr.to_json())
    np.testing.assert_array_equal(back.times_ns, tr.times_ns)
    np.testing.assert_allclose(back.T_world_camera, tr.T_world_camera)
    np.testing.assert_allclose(back.edges, tr.edges)
    assert back.edge_types == tr.edge_types
    # world = LiDAR frame during the static stage
    t_static = (tr.static_interval_ns[0] + tr.static_interval_ns[1]) // 2
    np.testing.assert_allclose(tr.T_world_lidar_at(t_static), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(tr.T_world_camera_at(t_static), tr.T_lidar_camera, atol=1e-12)


def test_unknown_scene_is_a_clear_error():
    with pytest.raises(SimulationError, match="'nowhere'"):
        simulate("nowhere")
    assert {"office", "corridor", "lab", "textureless"} <= set(SCENES)
