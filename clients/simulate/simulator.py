"""The simulator: scene + rig + motion -> a :class:`MemoryRecording` and its :class:`Truth`.

Timeline (int64 ns, absolute, starting near 1.7e18): a static stage of
``static_s`` seconds, then ``motion_s`` seconds of hand-held rotation.  The
event camera is rendered adaptively during motion so that the image moves at
most ``px_per_render`` pixels between renders (from the true angular and
linear velocity and the nearest depth); the static stage needs one render and
produces noise events only.  The LiDAR fires every point at its own time with
the pose of that time.

Randomness: one ``SeedSequence(seed)`` split into independent streams (scene,
extrinsic, trajectory, events, LiDAR), so equal seeds give identical output
and changing a duration does not change the scene or the extrinsic.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from evlcal.service.camera import CameraModel
from evlcal.service.errors import SimulationError
from evlcal.service.recording import EventArray, LidarPoints, MemoryRecording, RecordingReport

from .edges3d import true_edges
from .events import EventParams, EventSensor
from .geometry import invert_pose, make_pose, so3_exp
from .lidar import lidar_profile, scan_times, simulate_scan
from .presets import build_scene
from .render import CameraRenderer
from .textures import build_textures
from .trajectory import make_trajectory
from .truth import Truth

__all__ = ["Simulation", "simulate", "simulate_to_file", "default_camera", "default_extrinsic", "R_LIDAR_CAMERA_NOMINAL"]

T_START_NS = 1_700_000_000_000_000_000
# nominal: camera z = lidar x, camera x = -lidar y, camera y = -lidar z (columns: camera axes in lidar frame)
R_LIDAR_CAMERA_NOMINAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass
class Simulation:
    """What :func:`simulate` returns: the recording, its truth, and the world-frame scene."""

    recording: MemoryRecording
    truth: Truth
    scene: object = field(repr=False, default=None)
    textures: list = field(repr=False, default_factory=list)


def default_camera(rng: np.random.Generator | None = None) -> CameraModel:
    """DAVIS346-like: 346 x 260, ~4 mm lens (f ~ 235 px), barrel plumb_bob distortion."""
    j = (lambda a: 1.0 + rng.uniform(-a, a)) if rng is not None else (lambda a: 1.0)
    return CameraModel(346, 260, 235.0 * j(0.02), 235.0 * j(0.02), 173.0 * j(0.01), 130.0 * j(0.01), "plumb_bob",
                       (-0.33 * j(0.1), 0.12 * j(0.1), 2e-4, -3e-4, 0.0))


def default_extrinsic(rng: np.random.Generator) -> np.ndarray:
    """Nominal rotation times a 1.5-4 deg random rotation; a few cm random translation."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(rng.uniform(1.5, 4.0))
    R = R_LIDAR_CAMERA_NOMINAL @ so3_exp(axis * angle)
    t = rng.uniform(-0.06, 0.06, 3)
    return make_pose(R, t)


def _pixel_speed(traj, t_ns: int, cam: CameraModel, grid: np.ndarray, z_near: float, lever_m: float) -> float:
    """Upper estimate of the image speed (px/s) at time t: rotation flow on a pixel grid, plus the
    translation flow of the camera centre swinging at ``lever_m`` from the pivot (and drifting)."""
    w = traj.omega_camera(np.array([t_ns]))[0]
    b = grid  # (G,3) normalized rays (x, y, 1)
    bd = -np.cross(w, b)
    flow = bd[:, :2] - b[:, :2] * bd[:, 2:3]
    rot = float(np.max(np.linalg.norm(flow, axis=1)))
    v = float(np.linalg.norm(w)) * lever_m + 0.02
    r2 = float(np.max(np.sum(b[:, :2] ** 2, axis=1)))
    return max(cam.fx, cam.fy) * (rot + v / max(z_near, 0.2) * (1.0 + r2))


def simulate(scene: str = "office", seed: int = 0, static_s: float = 1.0, motion_s: float = 1.5,
             lidar: str = "avia", *, peak_omega: float = 3.0, px_per_render: float = 0.8,
             event_params: EventParams | dict | None = None, lidar_params: dict | None = None,
             T_lidar_camera: np.ndarray | None = None, camera: CameraModel | None = None,
             t_start_ns: int | None = None, truth_rate_hz: float = 1000.0, key_interval_s: float = 0.01,
             verbose: bool = False) -> Simulation:
    """Simulate a DAVIS346 + LiDAR rig recording with exact ground truth (see module doc)."""
    for name, v in (("static_s", static_s), ("motion_s", motion_s)):
        if not np.isfinite(v) or v < 0 or v > 600:
            raise SimulationError(f"{name} must be in [0, 600] seconds, got {v}")
    if static_s + motion_s <= 0:
        raise SimulationError(f"static_s + motion_s must be positive, got {static_s} + {motion_s}")
    if not (0 < px_per_render <= 5):
        raise SimulationError(f"px_per_render must be in (0, 5], got {px_per_render}")
    if not (0 <= peak_omega <= 10):
        raise SimulationError(f"peak_omega must be in [0, 10] rad/s, got {peak_omega}")
    lp = lidar_profile(lidar, **(lidar_params or {}))
    if isinstance(event_params, dict):
        try:
            event_params = EventParams(**event_params)
        except TypeError as exc:
            raise SimulationError(f"event_params: {exc}") from None
    ep = event_params or EventParams()
    key_interval_ns = int(key_interval_s * 1e9)
    clock = time.perf_counter()
    ss = np.random.SeedSequence(int(seed))
    r_scene, r_extr, r_traj, r_ev, r_lidar, r_tex, r_cam = (np.random.default_rng(s) for s in ss.spawn(7))

    # scene in the world frame (= LiDAR frame in the static stage)
    scene_room, T_room_lidar = build_scene(scene, r_scene)
    world = scene_room.transformed(invert_pose(T_room_lidar), "world")
    textures = build_textures(world, r_tex)
    cam = camera or default_camera(r_cam)
    T_lc = np.asarray(T_lidar_camera, float) if T_lidar_camera is not None else default_extrinsic(r_extr)

    t0 = int(t_start_ns) if t_start_ns is not None else T_START_NS + int(r_extr.integers(0, 10 ** 9)) * 1000
    t_motion = t0 + int(round(static_s * 1e9 / 1000)) * 1000
    t_end = t_motion + int(round(motion_s * 1e9 / 1000)) * 1000
    traj = make_trajectory(r_traj, t_motion, motion_s, T_lc, peak_omega=peak_omega)
    t_setup = time.perf_counter() - clock

    # ---- event camera ------------------------------------------------------------------
    renderer = CameraRenderer(cam, world, textures)
    sensor = EventSensor(cam.width, cam.height, ep, r_ev)
    img, z = renderer.render(traj.T_world_camera(np.array([t0]))[0])
    L_prev = sensor.reset(img)
    chunks: list[EventArray] = []
    step = 10_000_000
    for a in range(t0, t_motion, step):
        chunks.append(sensor.noise_only(a, min(a + step, t_motion)))
    gx, gy = np.meshgrid(np.linspace(0, cam.width - 1, 9), np.linspace(0, cam.height - 1, 7))
    grid_n = cam.pixels_to_normalized(np.stack([gx.ravel(), gy.ravel()], 1))
    grid = np.concatenate([grid_n, np.ones((grid_n.shape[0], 1))], 1)
    t = t_motion
    z_near = float(np.percentile(z[np.isfinite(z)], 2)) if np.isfinite(z).any() else 1.0
    dts = []
    lever = float(np.linalg.norm(T_lc[:3, 3] - traj.pivot_world))
    T_key = traj.T_world_camera(np.array([t]))[0]
    key_img, key_z = renderer.render_key(T_key)
    t_key, keys = t, 1
    while t < t_end:
        speed = _pixel_speed(traj, t, cam, grid, z_near, lever)
        dt = px_per_render / max(speed, 1e-6)
        dt_ns = int(np.clip(dt * 1e9, 10_000, 5_000_000) // 1000) * 1000
        t_next = min(t + dt_ns, t_end)
        T_next = traj.T_world_camera(np.array([t_next]))[0]
        # a new keyframe when the image has moved ~ margin - 3 px since the last one (or 10 ms passed)
        if (t_next - t_key) * 1e-9 * speed > renderer.M - 3 or t_next - t_key > key_interval_ns:
            T_key, t_key = T_next, t_next
            key_img, key_z = renderer.render_key(T_key)
            keys += 1
            fin = np.isfinite(key_z)
            if fin.any():
                z_near = float(np.percentile(key_z[fin], 2))
        img = renderer.from_key(key_img, key_z, T_key, T_next)
        L = sensor.log_intensity(img)
        chunks.append(sensor.step(L_prev, L, t, t_next))
        dts.append(t_next - t)
        L_prev, t = L, t_next
    events = EventArray.concatenate(chunks)
    del chunks
    t_events = time.perf_counter() - clock - t_setup
    if verbose:
        print(f"events: {len(events)} from {sensor.renders} renders in {t_events:.1f} s")

    # ---- LiDAR -------------------------------------------------------------------------
    scans, flags, stamps = [], [], []
    for sid, stamp, tt, idx in scan_times(lp, t0, t_end):
        pts, fl = simulate_scan(lp, world, textures, traj, tt, idx, t0, r_lidar, sid)
        if len(pts):
            scans.append(pts)
            flags.append(fl)
            stamps.append(stamp)
    points = LidarPoints.concatenate(scans)
    fl = np.concatenate(flags) if flags else np.zeros(0, np.uint8)
    t_lidar = time.perf_counter() - clock - t_setup - t_events

    # ---- truth -------------------------------------------------------------------------
    n_s = int(np.floor((t_end - t0) * 1e-9 * truth_rate_hz)) + 1
    times = t0 + np.round(np.arange(n_s) * (1e9 / truth_rate_hz)).astype(np.int64)
    if times[-1] < t_end:
        times = np.append(times, t_end)
    T_wc = traj.T_world_camera(times)
    omega = traj.omega_camera(times)
    eyes = [np.zeros(3), T_lc[:3, 3]]
    segs, types, geom, also, vis = true_edges(world, eyes)
    noise = {"events": ep.to_dict(), "expected_noise_rate_hz": sensor.noise_rate_hz,
             "hot_pixels_xy": [[int(p % cam.width), int(p // cam.width)] for p in sensor.hot],
             "lidar": lp.to_dict(), "optics_blur_px": renderer.blur_px}
    stats = dict(sensor.stats())
    dts_a = np.asarray(dts, float) if dts else np.zeros(1)
    stats.update({"keyframes": int(keys), "render_dt_us_median": float(np.median(dts_a) / 1e3), "render_dt_us_min": float(dts_a.min() / 1e3),
                  "events": int(len(events)), "points": int(len(points)),
                  "first_echo_points": int(np.count_nonzero(fl & 1)), "mixed_points": int(np.count_nonzero(fl & 2)),
                  "seconds_setup": t_setup, "seconds_events": t_events, "seconds_lidar": t_lidar,
                  "peak_omega_rad_s": float(np.max(np.linalg.norm(omega, axis=1)))})
    truth = Truth(scene=scene, seed=int(seed), lidar=lidar, T_lidar_camera=T_lc, times_ns=times, T_world_camera=T_wc,
                  omega_camera=omega, static_interval_ns=(t0, t_motion), motion_interval_ns=(t_motion, t_end),
                  edges=segs, edge_types=types, edge_geometry=geom, edge_also_albedo=also, edge_visible=vis,
                  lidar_first_echo_idx=np.flatnonzero(fl & 1).astype(np.int64),
                  lidar_mixed_idx=np.flatnonzero(fl & 2).astype(np.int64),
                  camera=cam.to_dict(), noise=noise, surfaces=[q.describe() for q in world.quads],
                  trajectory=traj.params(), stats=stats, sample_rate_hz=float(truth_rate_hz))
    report = RecordingReport(topics=[{"name": "simulated events", "count": int(len(events))},
                                     {"name": f"simulated {lp.name}", "count": int(len(points))}])
    rec = MemoryRecording(events, points, camera=cam, lidar=lp.info(), scan_stamps=np.asarray(stamps, np.int64),
                          source=f"simulate:{scene}:seed={seed}:lidar={lidar}", report=report)
    return Simulation(rec, truth, world, textures)


def simulate_to_file(out_path, scene: str = "office", seed: int = 0, static_s: float = 1.0, motion_s: float = 1.5,
                     lidar: str = "avia", *, preview_dir=None, **kwargs) -> tuple[Path, Path]:
    """Simulate and write the recording (native HDF5, or ROS 1 bag for ``*.bag``) plus ``PATH.truth.json``."""
    out = Path(out_path)
    if out.suffix == ".bag":
        try:
            from evlcal.service.io.rosbag_writer import write_ros1_bag
        except ImportError:
            raise SimulationError(f"{out}: writing ROS 1 bags needs evlcal.service.io.rosbag_writer, "
                                  f"which this installation does not have; write a .h5 instead") from None
    sim = simulate(scene, seed, static_s, motion_s, lidar, **kwargs)
    out.parent.mkdir(parents=True, exist_ok=True)
    truth_path = out.with_name(out.name + ".truth.json")
    if out.suffix == ".bag":
        write_ros1_bag(out, sim.recording, events_topic="/dvs/events", camera_info_topic="/dvs/camera_info",
                       lidar_topic="/livox/lidar", lidar_layout="livox_pointcloud2")
    else:
        from evlcal.service.io import write_native

        write_native(out, sim.recording, extra={"simulator": {"scene": scene, "seed": int(seed), "lidar": lidar,
                                                              "truth": truth_path.name}})
    sim.truth.save(truth_path)
    if preview_dir is not None:
        from .preview import write_previews

        write_previews(sim, Path(preview_dir))
    return out, truth_path
