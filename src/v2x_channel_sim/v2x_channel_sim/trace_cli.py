"""``v2x-trace --scene FILE --rx X Y Z [--json] [--max-order N]``: the paths at one receiver.

The transmitter is the scene's RSU reference point. JSON output: a list of objects with
``type``, ``length_m``, ``delay_s``, ``power_db`` (20 log10 |g|, isotropic antennas),
``departure_dir`` and ``arrival_dir`` (unit vectors in ``map``; arrival points from the
receiver towards where the wave comes from) and ``points`` (interaction points).
"""

from __future__ import annotations

import cmath
import json
import sys
from typing import Any

from v2x_msgs_py.startup import ArgumentParser

from .core.raytrace import RayPath, trace
from .core.scene import default_scene, load_scene
from .errors import ChannelSimError


def path_to_dict(p: RayPath) -> dict[str, Any]:
    return {
        "type": p.type,
        "length_m": p.length_m,
        "delay_s": p.delay_s,
        "power_db": p.power_db,
        "phase_rad": cmath.phase(p.gain),
        "departure_dir": [float(v) for v in p.departure_dir],
        "arrival_dir": [float(v) for v in p.arrival_dir],
        "points": [[float(v) for v in q] for q in p.points],
    }


def format_table(paths: list[RayPath]) -> str:
    head = f"{'type':<28} {'length_m':>10} {'delay_ns':>10} {'power_db':>9}  {'departure_dir':<26} {'arrival_dir':<26}"
    lines = [head, "-" * len(head)]
    for p in paths:
        dep = " ".join(f"{v:+.4f}" for v in p.departure_dir)
        arr = " ".join(f"{v:+.4f}" for v in p.arrival_dir)
        lines.append(
            f"{p.type:<28} {p.length_m:>10.4f} {p.delay_s * 1e9:>10.4f} {p.power_db:>9.2f}  {dep:<26} {arr:<26}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="v2x-trace", description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--scene", default="", help="scene YAML file (default: the built-in intersection)")
    parser.add_argument("--rx", nargs=3, type=float, required=True, metavar=("X", "Y", "Z"), help="receiver [m]")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--max-order", type=int, default=2, help="maximum reflection order (default 2)")
    args = parser.parse_args(argv)
    try:
        scene = load_scene(args.scene) if args.scene else default_scene()
        paths = trace(scene, scene.rsu_position, args.rx, max_order=args.max_order)
    except (ChannelSimError, OSError) as exc:
        print(f"v2x-trace: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps([path_to_dict(p) for p in paths], indent=2))
    else:
        print(format_table(paths))
    return 0


if __name__ == "__main__":
    sys.exit(main())
