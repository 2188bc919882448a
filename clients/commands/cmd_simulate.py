"""``evlcal simulate``: write a synthetic DAVIS346 + LiDAR recording and its ground truth."""

from __future__ import annotations


def run(args) -> int:
    from evlcal.clients.simulate import simulate_to_file

    path, truth = simulate_to_file(args.out, scene=args.scene, seed=args.seed, static_s=args.static_s,
                                   motion_s=args.motion_s, lidar=args.lidar, preview_dir=args.preview,
                                   peak_omega=args.peak_omega)
    print(f"wrote {path}")
    print(f"wrote {truth}")
    if args.preview:
        print(f"previews in {args.preview}")
    return 0


def register(sub) -> None:
    from evlcal.clients.simulate import LIDAR_PROFILES, SCENES

    p = sub.add_parser("simulate", help="simulate an event camera + LiDAR rig recording with ground truth")
    p.add_argument("--scene", default="office", choices=sorted(SCENES), help="scene preset (default office)")
    p.add_argument("--seed", type=int, default=0, help="random seed (scene, extrinsic, motion, noise)")
    p.add_argument("--out", required=True, metavar="PATH",
                   help="output recording: native HDF5 (.h5), or a ROS 1 bag when PATH ends in .bag; "
                        "the truth goes to PATH.truth.json")
    p.add_argument("--static-s", type=float, default=3.0, help="static stage length in s (default 3)")
    p.add_argument("--motion-s", type=float, default=4.0, help="hand-held motion length in s (default 4)")
    p.add_argument("--lidar", default="avia", choices=sorted(LIDAR_PROFILES), help="LiDAR profile (default avia)")
    p.add_argument("--peak-omega", type=float, default=3.0, help="peak angular speed in rad/s (default 3)")
    p.add_argument("--preview", metavar="DIR", help="also write preview PNGs into DIR")
    p.set_defaults(func=run)
