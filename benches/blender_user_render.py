"""One object rendered the way the Blender depth renderer's users run it (issue 26's yardstick).

    .venv-blender/bin/python benches/blender_user_render.py --mesh MESH --cameras CAMERAS.json --out DIR

A fresh Blender (5.0.1 as a Python module) per object, as the depth renderer's shell loop starts
one per object: import the mesh, normalise it to the unit cube, light it with a sun, and for
every camera of the list render with Cycles on the CPU (1 sample, Blender's default light paths
and settings otherwise: no persistent data, no tuning) the Combined colour and the Depth pass,
then write per view a colour PNG (16-bit RGB), a depth EXR (the multilayer file, which holds the
Depth pass) and the camera's `cam_RT_###.txt`, plus `cam_K.txt`. Unlike the cross-check oracle
(tests/crosscheck/blender_render.py, whose mesh import, normalisation and cameras it reuses),
nothing is set up to match the baker: this is the work users pay for today.
"""
import argparse
import json
import sys
import time
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests/crosscheck"))
import blender_render as br  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mesh", required=True)
    ap.add_argument("--cameras", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cams = json.loads(Path(args.cameras).read_text())
    t0 = time.perf_counter()
    br.empty_scene()
    br.import_mesh(Path(args.mesh))
    br.normalise()
    cam = br.make_camera(cams)
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", type="SUN"))
    bpy.context.scene.collection.objects.link(sun)
    sun.rotation_euler = (0.6, 0.2, 0.8)
    scene = bpy.context.scene
    r = scene.render
    r.engine = "CYCLES"
    r.resolution_x, r.resolution_y, r.resolution_percentage = int(cams["width"]), int(cams["height"]), 100
    if args.threads:
        r.threads_mode, r.threads = "FIXED", args.threads
    scene.cycles.device = "CPU"
    scene.cycles.samples = 1
    scene.view_layers[0].use_pass_z = True
    k = np.array([[cams["fx"], 0, cams["cx"]], [0, cams["fy"], cams["cy"]], [0, 0, 1]])
    np.savetxt(out / "cam_K.txt", k)
    for i, m in enumerate(br.camera_matrices(cams)):
        cam.matrix_world = Matrix(m.tolist())
        im = r.image_settings
        im.media_type, im.file_format, im.color_depth = "MULTI_LAYER_IMAGE", "OPEN_EXR_MULTILAYER", "32"
        r.filepath = str(out / f"depth_{i:03d}.exr")
        bpy.ops.render.render(write_still=True)
        im.media_type, im.file_format, im.color_mode, im.color_depth = "IMAGE", "PNG", "RGB", "16"
        bpy.data.images["Render Result"].save_render(filepath=str(out / f"color_{i:03d}.png"))
        np.savetxt(out / f"cam_RT_{i:03d}.txt", np.asarray(cams["cam2world_opencv"][i])[:3])
    n = len(cams["cam2world_opencv"])
    if not all((out / f"depth_{i:03d}.exr").exists() and (out / f"color_{i:03d}.png").exists() for i in range(n)):
        sys.exit(f"Blender did not write every view into {out}")
    files = [f"depth_{i:03d}.exr" for i in range(n)]
    (out / "meta.json").write_text(json.dumps({"files": files, "total_s": time.perf_counter() - t0,
                                               "blender_version": bpy.app.version_string}) + "\n")


if __name__ == "__main__":
    main()
