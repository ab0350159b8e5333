"""Writes a camera list in the baker's `--cameras` format, without Blender or numpy.

    python make_cameras.py --out FILE [--n 8] [--radius 2.7] [--size 96] [--fov 50] [--seed 0]

Cameras on the sphere of `radius` around the origin, looking at it, world Y up, OpenCV axes
(x right, y down, z forward), `cam2world_opencv` as 4x4 row-major matrices. View 0 sits near the
top (elevation 85 deg), view 1 near the side (elevation 2 deg), view 2 below the horizon
(elevation -35 deg); the others have seeded elevations spread over [-60, 75] deg. Azimuths are
seeded. Intrinsics: fx = fy = (size/2) / tan(fov/2), cx = cy = size/2 (square images).
"""
import argparse
import json
import math
import random


def normalise(v):
    n = math.sqrt(sum(x * x for x in v))
    return [x / n for x in v]


def cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0)):
    forward = normalise([t - e for t, e in zip(target, eye)])
    right = normalise(cross(forward, up))
    down = cross(forward, right)
    return [
        [right[0], down[0], forward[0], eye[0]],
        [right[1], down[1], forward[1], eye[1]],
        [right[2], down[2], forward[2], eye[2]],
        [0.0, 0.0, 0.0, 1.0],
    ]


def elevations(n, rng):
    fixed = [85.0, 2.0, -35.0]
    if n <= len(fixed):
        return fixed[:n]
    k = n - len(fixed)
    # Stratified over [-60, 75] so the rest do not bunch up.
    rest = [-60.0 + 135.0 * (j + rng.random()) / k for j in range(k)]
    rng.shuffle(rest)
    return fixed + rest


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--n", type=int, default=8)
    ap.add_argument("--radius", type=float, default=2.7)
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--fov", type=float, default=50.0, help="field of view in degrees")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.n < 1 or args.size < 1 or not 0 < args.fov < 180 or args.radius <= 0:
        ap.error("need n >= 1, size >= 1, 0 < fov < 180, radius > 0")

    rng = random.Random(args.seed)
    poses = []
    for el_deg in elevations(args.n, rng):
        az = rng.uniform(0.0, 2.0 * math.pi)
        el = math.radians(el_deg)
        eye = [
            args.radius * math.cos(el) * math.cos(az),
            args.radius * math.sin(el),
            args.radius * math.cos(el) * math.sin(az),
        ]
        poses.append(look_at(eye))
    f = 0.5 * args.size / math.tan(0.5 * math.radians(args.fov))
    cams = {
        "width": args.size,
        "height": args.size,
        "fx": f,
        "fy": f,
        "cx": 0.5 * args.size,
        "cy": 0.5 * args.size,
        "cam2world_opencv": poses,
    }
    with open(args.out, "w") as fh:
        json.dump(cams, fh, indent=1)
        fh.write("\n")


if __name__ == "__main__":
    main()
