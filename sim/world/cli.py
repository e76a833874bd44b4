"""The world's sub-commands: `snakefly scene list | check | plot | render`."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from sim.errors import UserInputError
from sim.world.mission import bundled_names, load_mission


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `scene` command group to the top-level parser."""
    scene = sub.add_parser("scene", help="list, check, plot and render mission scenes")
    actions = scene.add_subparsers(dest="scene_command", metavar="ACTION", required=True)

    p = actions.add_parser("list", help="list the bundled missions")
    p.set_defaults(func=_cmd_list)

    p = actions.add_parser("check", help="validate mission files; exit 2 with the problems if one is bad")
    p.add_argument("missions", nargs="+", metavar="NAME_OR_PATH", help="bundled name or YAML file")
    p.set_defaults(func=_cmd_check)

    p = actions.add_parser("plot", help="draw a top view: container, obstacles, margin zones, route")
    p.add_argument("mission", metavar="NAME_OR_PATH", help="bundled name (train, ts1, ...) or YAML file")
    p.add_argument("-o", "--out", required=True, type=Path, help="output image (PNG)")
    p.set_defaults(func=_cmd_plot)

    p = actions.add_parser("render", help="render the deep and shallow depth image from a pose")
    p.add_argument("mission", metavar="NAME_OR_PATH", help="bundled name (train, ts1, ...) or YAML file")
    p.add_argument("--at", required=True, type=_xyz, metavar="X,Y,Z",
                   help="camera position in the mission frame, metres (x along, y left, z up)")
    p.add_argument("--yaw", type=float, default=0.0, metavar="DEG",
                   help="heading in the mission frame, degrees counter-clockwise from +x (default 0)")
    p.add_argument("--width", type=int, default=None, help="image width in pixels (default: camera default)")
    p.add_argument("--height", type=int, default=None, help="image height in pixels (default: camera default)")
    p.add_argument("--hfov", type=float, default=None, metavar="DEG", help="horizontal field of view, degrees")
    p.add_argument("--truncate", type=float, default=3.0, metavar="M",
                   help="shallow-depth truncation distance, metres (default 3.0)")
    p.add_argument("-o", "--out", required=True, type=Path, help="output image (PNG)")
    p.set_defaults(func=_cmd_render)


def _xyz(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        values = tuple(float(v) for v in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected three finite numbers X,Y,Z in metres, got {text!r}")
    return values  # type: ignore[return-value]


def _cmd_list(args: argparse.Namespace) -> int:
    for name in bundled_names():
        mission = load_mission(name)
        c = mission.container
        print(f"{name:8s} {c.length_m:g} x {c.width_m:g} x {c.height_m:g} m, "
              f"{len(mission.obstacles)} obstacles, route {mission.route.length_m:.1f} m  {mission.description}")
    return 0


def _cmd_check(args: argparse.Namespace) -> int:
    failures = []
    for name in args.missions:
        try:
            mission = load_mission(name)
        except UserInputError as exc:
            failures.append(str(exc))
            continue
        print(f"ok: {name} ({mission.name}, {len(mission.obstacles)} obstacles)")
    if failures:
        raise UserInputError("\n".join(failures))
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from sim.world.scene_plot import plot_scene

    mission = load_mission(args.mission)
    path = plot_scene(mission, args.out)
    print(f"wrote {path}")
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    import dataclasses

    from sim.world.render import CameraConfig, write_depth_png

    mission = load_mission(args.mission)
    camera = CameraConfig()
    overrides = {k: v for k, v in (("width_px", args.width), ("height_px", args.height),
                                   ("hfov_deg", args.hfov)) if v is not None}
    try:
        camera = dataclasses.replace(camera, **overrides)
    except ValueError as exc:
        raise UserInputError(f"camera option: {exc}") from None
    if not args.truncate > 0.0:
        raise UserInputError(f"--truncate {args.truncate}: must be a positive distance in metres")
    try:
        write_depth_png(mission, args.at, args.yaw, args.out, camera=camera, truncate_m=args.truncate)
    except ValueError as exc:
        raise UserInputError(str(exc)) from None
    print(f"wrote {args.out}")
    return 0

