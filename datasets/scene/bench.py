"""Render-time benchmark: a scene of ~20 primitives at 320x240 and 640x480.

    python -m fleetloc.datasets.scene.bench [--repeats N]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from fleetloc.datasets.scene import robots
from fleetloc.datasets.scene.camera import Camera
from fleetloc.datasets.scene.world import World


def bench_world(seed: int = 0) -> World:
    """Pawn (QR), adversary, docking station, stairs, LED robot, two small robots, two walls and
    clutter: 20 primitives in front of a camera at the origin looking along +x."""
    rng = np.random.default_rng(seed)
    parts = (robots.pawn("pawn", (1.2, 0.0, math.pi), qr_payload="pawn"),
             robots.adversary("adv", (2.2, 0.9, 0.3)),
             robots.docking_station("dock", (2.6, -0.8, 0.0)),
             robots.stairs("stairs", (3.0, 0.4, math.pi / 2)),
             robots.led_robot("led", (1.6, -0.5, 0.0)),
             robots.small_robot("r0", (0.9, 0.4, 0.0), "red"),
             robots.small_robot("r1", (1.0, -0.3, 0.0), "green"),
             (robots.wall("wall_a", 4.0, -2.0, 4.0, 2.0), robots.wall("wall_b", 0.5, 2.0, 4.0, 2.0)),
             robots.clutter(rng, 4, (0.8, -1.5, 3.5, 1.5)))
    return World().with_objects(*parts)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5, help="renders per size (median reported)")
    args = ap.parse_args(argv)
    world = bench_world()
    print(f"{len(world.objects)} primitives, shadows on, pixel noise 2.0")
    for w, h in ((320, 240), (640, 480)):
        cam = Camera.from_hfov(w, h, 70.0, x=0.0, y=0.0, z=0.35, yaw=0.0, pitch=0.15)
        wall, cpu = [], []
        for k in range(args.repeats + 1):
            t0, c0 = time.perf_counter(), time.process_time()
            cam.render(world, rng=np.random.default_rng(k), pixel_noise_sigma=2.0)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        print(f"{w}x{h}: first {wall[0]:.3f} s; median of {args.repeats}: wall {np.median(wall[1:]):.3f} s, "
              f"cpu {np.median(cpu[1:]):.3f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
