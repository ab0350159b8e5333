"""Blender oracle renders for the baker: depth and diffuse colour of a mesh from a camera list.

Blender is only a test oracle; the pipeline never calls it. Run with Blender as a Python module
(PyPI `bpy` 5.0.1, Python 3.11):

    python blender_render.py --mesh MESH --cameras CAMERAS.json --out DIR

MESH is an OBJ (`bpy.ops.wm.obj_import`, default axes: forward -Z, up Y) or a glTF / GLB
(`bpy.ops.import_scene.gltf`). CAMERAS.json is the baker's camera-list format
(`{"width", "height", "fx", "fy", "cx", "cy", "cam2world_opencv": [4x4 row-major, ...]}`) in the
baker's world (right-handed, Y up) with OpenCV camera axes (x right, y down, z forward).

Writes DIR/view_###.exr (multilayer OpenEXR, ZIP: the Depth pass `ViewLayer.Depth.Z`, f32, and
the Diffuse Color pass `ViewLayer.DiffCol.{R,G,B}`) and DIR/meta.json.

Conventions (checked, see tests/fixtures/blender/README.md):
- Both importers map a Y-up file to Blender's Z up as Blender (x, y, z) = ours (x, -z, y); the
  OBJ importer keeps the file's coordinates in the mesh and rotates the object by +90 deg about X,
  the glTF importer converts the vertex data and node transforms.
- Normalisation as the baker's `unit_cube`: bounding box of every evaluated mesh vertex in world
  space (after node transforms), centre to the origin, largest half-extent to 1, applied as one
  transform on an empty that every root object is parented to. Computed in double precision.
- Every material is reduced to a Diffuse BSDF fed by whatever the importer connected to the
  Principled BSDF's Base Color (texture x base-colour factor, texture transforms, ...), so the
  Diffuse Color pass is exactly that colour: no metallic, specular, sheen, coat, transmission or
  alpha layering scales it, and alpha does not let rays through (the baker ignores alpha too).
- Images are Non-Color (texel values as stored), alpha channel-packed (colour not premultiplied),
  sampled with Linear interpolation (Blender samples texel centres: x = u*W - 0.5).
- One Cycles CPU sample per pixel through a box filter of width 0.01 px (Blender's minimum), so
  the sample sits at the pixel centre to within 0.005 px.
"""
import argparse
import hashlib
import json
import math
import struct
import sys
import time
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

# Ours (Y up) -> Blender (Z up): Blender (x, y, z) = ours (x, -z, y).
BLENDER_FROM_OURS = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
# OpenCV camera axes (x right, y down, z forward) -> Blender camera axes (x right, y up, -z forward).
OPENCV_TO_BLENDER_CAM = np.diag([1.0, -1.0, -1.0])

FILTER_WIDTH = 0.01  # Blender's hard minimum for Cycles' pixel filter width.
VIEW_LAYER = "ViewLayer"


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def empty_scene() -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    for obj in list(bpy.data.objects):
        bpy.data.objects.remove(obj, do_unlink=True)
    for coll in (bpy.data.meshes, bpy.data.materials, bpy.data.cameras, bpy.data.lights, bpy.data.images):
        for block in list(coll):
            coll.remove(block)


def import_mesh(path: Path) -> None:
    ext = path.suffix.lower()
    if ext == ".obj":
        # The defaults, spelled out: the file is Y up, -Z forward.
        result = bpy.ops.wm.obj_import(filepath=str(path), forward_axis="NEGATIVE_Z", up_axis="Y")
    elif ext in (".gltf", ".glb"):
        # The baker uses the nodes' static transforms (glTF's pose without animation); the
        # importer would create the file's animations and pose the nodes at frame 1 of the first
        # one (CesiumMilkTruck's wheels turn by 21.8 instead of 10.15 deg). It has no option to
        # skip them, so its animation step is disabled for the import.
        from io_scene_gltf2.blender.imp.scene import BlenderScene

        create_animations = BlenderScene.create_animations
        BlenderScene.create_animations = staticmethod(lambda gltf: None)
        try:
            result = bpy.ops.import_scene.gltf(filepath=str(path), merge_vertices=False)
        finally:
            BlenderScene.create_animations = create_animations
    else:
        sys.exit(f"{path}: unsupported mesh format (expected .obj, .gltf or .glb)")
    if "FINISHED" not in result:
        sys.exit(f"{path}: import failed: {result}")
    animated = [o.name for o in bpy.data.objects if o.animation_data and o.animation_data.action]
    if animated:
        sys.exit(f"{path}: imported objects are animated: {animated}")


def mesh_objects() -> list:
    return [o for o in bpy.context.scene.objects if o.type == "MESH"]


def world_bounds() -> tuple[np.ndarray, np.ndarray, int]:
    """Min and max of every evaluated mesh vertex in Blender world space, in f64."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    n_total = 0
    for obj in mesh_objects():
        obj_eval = obj.evaluated_get(depsgraph)
        mesh = obj_eval.to_mesh()
        n = len(mesh.vertices)
        if n:
            co = np.empty(n * 3, dtype=np.float32)
            mesh.vertices.foreach_get("co", co)
            m = np.array(obj_eval.matrix_world, dtype=np.float64)
            world = co.reshape(-1, 3).astype(np.float64) @ m[:3, :3].T + m[:3, 3]
            lo = np.minimum(lo, world.min(0))
            hi = np.maximum(hi, world.max(0))
            n_total += n
        obj_eval.to_mesh_clear()
    if n_total == 0:
        sys.exit("the imported scene has no mesh vertices")
    return lo, hi, n_total


def normalise() -> dict:
    lo, hi, n = world_bounds()
    center = 0.5 * (lo + hi)
    scale = 2.0 / float((hi - lo).max())
    if not (math.isfinite(scale) and scale > 0):
        sys.exit(f"the mesh has zero extent {hi - lo} and cannot be normalised")
    roots = [o for o in bpy.context.scene.objects if o.parent is None]
    norm = bpy.data.objects.new("mesh2nerf_normalise", None)
    bpy.context.scene.collection.objects.link(norm)
    m = np.eye(4)
    m[:3, :3] *= scale
    m[:3, 3] = -scale * center
    norm.matrix_world = Matrix(m.tolist())
    for o in roots:
        basis = o.matrix_world.copy()
        o.parent = norm
        o.matrix_parent_inverse = Matrix.Identity(4)
        o.matrix_basis = basis
    bpy.context.view_layer.update()
    lo2, hi2, _ = world_bounds()
    return {
        "mode": "unit_cube",
        # p' = scale * (p - center), center in the baker's Y-up world.
        "center": (BLENDER_FROM_OURS.T @ center).tolist(),
        "scale": scale,
        "center_blender": center.tolist(),
        "n_vertices": n,
        "bounds_after_ours": [
            np.minimum(BLENDER_FROM_OURS.T @ lo2, BLENDER_FROM_OURS.T @ hi2).tolist(),
            np.maximum(BLENDER_FROM_OURS.T @ lo2, BLENDER_FROM_OURS.T @ hi2).tolist(),
        ],
    }


def node_trees(material):
    """The material's tree and every node group tree reachable from it."""
    seen = []
    stack = [material.node_tree] if material.node_tree else []
    while stack:
        tree = stack.pop()
        if tree in seen:
            continue
        seen.append(tree)
        for node in tree.nodes:
            if node.type == "GROUP" and node.node_tree:
                stack.append(node.node_tree)
    return seen


def prepare_materials() -> list[dict]:
    """Diffuse BSDF fed by the Principled BSDF's Base Color; Non-Color, Linear images."""
    report = []
    used = {slot.material for o in mesh_objects() for slot in o.material_slots if slot.material}
    for mat in sorted(used, key=lambda m: m.name):
        entry = {"name": mat.name, "base_color": None}
        if mat.node_tree is None:
            entry["base_color"] = "no node tree: left as imported"
            report.append(entry)
            continue
        tree = mat.node_tree
        for t in node_trees(mat):
            for node in t.nodes:
                if node.type == "TEX_IMAGE":
                    node.interpolation = "Linear"
        principled = [n for n in tree.nodes if n.type == "BSDF_PRINCIPLED"]
        if not principled:
            entry["base_color"] = "no Principled BSDF: left as imported"
            report.append(entry)
            continue
        bsdf = principled[0]
        base = bsdf.inputs["Base Color"]
        diffuse = tree.nodes.new("ShaderNodeBsdfDiffuse")
        diffuse.inputs["Roughness"].default_value = 0.0
        if base.is_linked:
            src = base.links[0].from_socket
            tree.links.new(src, diffuse.inputs["Color"])
            entry["base_color"] = f"linked from {src.node.bl_idname}:{src.name}"
        else:
            diffuse.inputs["Color"].default_value = tuple(base.default_value)
            entry["base_color"] = list(base.default_value)[:3]
        outputs = [n for n in tree.nodes if n.type == "OUTPUT_MATERIAL"]
        if not outputs:
            outputs = [tree.nodes.new("ShaderNodeOutputMaterial")]
        for out in outputs:
            for link in list(out.inputs["Surface"].links):
                tree.links.remove(link)
            for link in list(out.inputs["Displacement"].links):
                tree.links.remove(link)
            for link in list(out.inputs["Volume"].links):
                tree.links.remove(link)
            tree.links.new(diffuse.outputs["BSDF"], out.inputs["Surface"])
            out.target = "ALL"
        report.append(entry)
    for img in bpy.data.images:
        if img.source in ("FILE", "PACKED", "GENERATED", "TILED") and img.type == "IMAGE":
            img.colorspace_settings.name = "Non-Color"
            img.alpha_mode = "CHANNEL_PACKED"
    return report


def camera_matrices(cams: dict) -> list[np.ndarray]:
    mats = []
    for i, rows in enumerate(cams["cam2world_opencv"]):
        m = np.array(rows, dtype=np.float64)
        if m.shape != (4, 4):
            sys.exit(f"cam2world_opencv[{i}] is not 4x4")
        r = m[:3, :3]
        if np.abs(r.T @ r - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(r) - 1) > 1e-6:
            sys.exit(f"cam2world_opencv[{i}] is not a rotation")
        b = np.eye(4)
        b[:3, :3] = BLENDER_FROM_OURS @ r @ OPENCV_TO_BLENDER_CAM
        b[:3, 3] = BLENDER_FROM_OURS @ m[:3, 3]
        mats.append(b)
    return mats


def make_camera(cams: dict) -> bpy.types.Object:
    w, h = int(cams["width"]), int(cams["height"])
    fx, fy, cx, cy = (float(cams[k]) for k in ("fx", "fy", "cx", "cy"))
    if abs(fx - fy) > 1e-9 * max(fx, fy):
        sys.exit(
            f"fx = {fx} and fy = {fy} differ: non-square pixels are not supported "
            "(Blender's pixel aspect would change the sampling grid)"
        )
    data = bpy.data.cameras.new("mesh2nerf_camera")
    data.type = "PERSP"
    data.sensor_fit = "HORIZONTAL"
    data.sensor_width = 36.0
    # Horizontal fit: focal length in pixels = lens / sensor_width * W.
    data.lens = fx * data.sensor_width / w
    # Shifts are in units of the fitted dimension (W): the optical axis lands at
    # u = W/2 - shift_x*W (from the left) and v = H/2 + shift_y*W (from the top).
    data.shift_x = (0.5 * w - cx) / w
    data.shift_y = (cy - 0.5 * h) / w
    data.clip_start = 1e-3
    data.clip_end = 1e4
    data.dof.use_dof = False
    obj = bpy.data.objects.new("mesh2nerf_camera", data)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.scene.camera = obj
    return obj


def configure_render(w: int, h: int, color_depth: str) -> dict:
    scene = bpy.context.scene
    r = scene.render
    r.engine = "CYCLES"
    r.resolution_x, r.resolution_y, r.resolution_percentage = w, h, 100
    r.pixel_aspect_x = r.pixel_aspect_y = 1.0
    r.use_motion_blur = False
    r.use_border = False
    r.use_compositing = False
    r.use_sequencer = False
    r.film_transparent = False
    r.use_persistent_data = True
    r.threads_mode = "AUTO"
    # No date, render time, hostname, ... in the EXR headers, so reruns write the same bytes
    # (Cycles' own render-time entries remain).
    for prop in r.bl_rna.properties:
        if prop.identifier.startswith("use_stamp") and prop.type == "BOOLEAN":
            setattr(r, prop.identifier, False)
    c = scene.cycles
    c.device = "CPU"
    c.samples = 1
    c.use_adaptive_sampling = False
    c.use_denoising = False
    c.pixel_filter_type = "BOX"
    c.filter_width = FILTER_WIDTH
    c.seed = 0
    c.use_animated_seed = False
    c.max_bounces = 0
    c.diffuse_bounces = c.glossy_bounces = c.transmission_bounces = c.volume_bounces = 0
    c.transparent_max_bounces = 0
    c.sample_clamp_direct = c.sample_clamp_indirect = 0.0
    c.caustics_reflective = c.caustics_refractive = False
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    vl = scene.view_layers[0]
    vl.name = VIEW_LAYER
    vl.use_pass_combined = False
    vl.use_pass_z = True
    vl.use_pass_diffuse_color = True
    im = r.image_settings
    im.media_type = "MULTI_LAYER_IMAGE"
    im.file_format = "OPEN_EXR_MULTILAYER"
    im.color_depth = color_depth
    im.exr_codec = "ZIP"
    im.use_preview = False
    return {
        "engine": r.engine,
        "device": c.device,
        "samples": c.samples,
        "adaptive_sampling": c.use_adaptive_sampling,
        "denoising": c.use_denoising,
        "pixel_filter_type": c.pixel_filter_type,
        "filter_width_px": c.filter_width,
        "seed": c.seed,
        "max_bounces": c.max_bounces,
        "motion_blur": r.use_motion_blur,
        "persistent_data": r.use_persistent_data,
        "resolution": [w, h],
        "resolution_percentage": r.resolution_percentage,
        "passes": ["Depth", "DiffCol"],
        "file_format": im.file_format,
        "exr_codec": im.exr_codec,
        "color_depth": im.color_depth,
        "materials": "Diffuse BSDF fed by the importer's Principled Base Color input",
        "images": "Non-Color, alpha CHANNEL_PACKED, Linear interpolation",
    }


def exr_channels(path: Path) -> list[dict]:
    """Channel names and pixel types from an OpenEXR header, every part of a multipart file
    (Blender 5 writes one part per pass)."""
    types = {0: "uint", 1: "half", 2: "float"}
    data = path.read_bytes()
    magic, version = struct.unpack_from("<ii", data, 0)
    if magic != 20000630:
        raise ValueError(f"{path}: not an OpenEXR file")
    multipart = bool(version & 0x1000)
    pos = 8
    out = []
    while True:
        end = data.index(b"\0", pos)
        name = data[pos:end].decode()
        pos = end + 1
        if not name:  # end of one header
            if not multipart or data[pos] == 0:  # an empty header ends the list
                break
            continue
        end = data.index(b"\0", pos)
        pos = end + 1
        (size,) = struct.unpack_from("<i", data, pos)
        pos += 4
        value = data[pos:pos + size]
        pos += size
        if name == "channels":
            p = 0
            while value[p] != 0:
                e = value.index(b"\0", p)
                ch = value[p:e].decode()
                (ptype,) = struct.unpack_from("<i", value, e + 1)
                out.append({"name": ch, "type": types.get(ptype, str(ptype))})
                p = e + 1 + 16
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mesh", required=True)
    ap.add_argument("--cameras", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--color-depth", choices=["16", "32"], default="32",
                    help="EXR bits per channel (16: half float); Depth is always written as f32")
    ap.add_argument("--threads", type=int, default=0, help="0: Blender's automatic thread count")
    args = ap.parse_args()

    mesh = Path(args.mesh)
    cams_path = Path(args.cameras)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cams = json.loads(cams_path.read_text())
    w, h = int(cams["width"]), int(cams["height"])

    t_start = time.perf_counter()
    empty_scene()
    t0 = time.perf_counter()
    import_mesh(mesh)
    import_s = time.perf_counter() - t0
    norm = normalise()
    materials = prepare_materials()
    cam = make_camera(cams)
    settings = configure_render(w, h, args.color_depth)
    if args.threads:
        bpy.context.scene.render.threads_mode = "FIXED"
        bpy.context.scene.render.threads = args.threads
    settings["threads"] = bpy.context.scene.render.threads

    n_tris = 0
    depsgraph = bpy.context.evaluated_depsgraph_get()
    for o in mesh_objects():
        me = o.evaluated_get(depsgraph).to_mesh()
        me.calc_loop_triangles()
        n_tris += len(me.loop_triangles)
        o.evaluated_get(depsgraph).to_mesh_clear()

    times = []
    files = []
    for i, m in enumerate(camera_matrices(cams)):
        cam.matrix_world = Matrix(m.tolist())
        name = f"view_{i:03d}.exr"
        bpy.context.scene.render.filepath = str(out / name)
        t = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        times.append(time.perf_counter() - t)
        if not (out / name).exists():
            sys.exit(f"Blender did not write {out / name}")
        files.append(name)

    channels = exr_channels(out / files[0])
    meta = {
        "mesh": args.mesh,
        "mesh_sha256": sha256(mesh),
        "cameras": cams_path.name,
        "cameras_sha256": sha256(cams_path),
        "blender_version": bpy.app.version_string,
        "python": sys.version.split()[0],
        "n_views": len(files),
        "files": files,
        "n_triangles": n_tris,
        "normalisation": norm,
        "axes": {
            "blender_from_ours": BLENDER_FROM_OURS.tolist(),
            "camera": "Blender camera = OpenCV camera with y and z flipped",
            "intrinsics": {
                "sensor_fit": cam.data.sensor_fit,
                "sensor_width": cam.data.sensor_width,
                "lens": cam.data.lens,
                "shift_x": cam.data.shift_x,
                "shift_y": cam.data.shift_y,
            },
        },
        "render": settings,
        "materials": materials,
        "exr_channels": channels,
        "depth": "planar depth along the camera's forward axis (Blender Z pass); background 1e10",
        "animations": "ignored: glTF nodes keep their static transforms, as in the baker",
        "import_s": round(import_s, 4),
        "total_s": round(time.perf_counter() - t_start, 3),
        "render_s_per_view": [round(t, 4) for t in times],
        "render_s_mean": round(float(np.mean(times)), 4),
        "render_s_mean_after_first": round(float(np.mean(times[1:])), 4) if len(times) > 1 else None,
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"{mesh}: {len(files)} views, {np.mean(times):.3f} s/view -> {out}")


if __name__ == "__main__":
    main()
