"""Writes the fuzz targets' starting inputs (one folder per target) from the shared real meshes,
the repository's manifests and fixtures, and a few hand-made small files. The shared meshes are
never copied into the repository: the seeds are made here, into the (ignored) fuzz output folder.

    python3 fuzz/seeds.py --meshes ../shared/meshes --out fuzz/out/seeds

Each input is laid out as fuzz/src/targets.rs reads it: the target's files joined by SEP, with
the names a mesh uses for its MTL and texture rewritten to the ones the target writes
(`m.mtl`, `t.png`, `b.bin`).
"""
import argparse
import json
import re
import struct
import subprocess
import tempfile
import zlib
from pathlib import Path

SEP = b"\n\x00--8<--\x00\n"
REPO = Path(__file__).resolve().parent.parent
CUBE = (b"v -1 -1 -1\nv 1 -1 -1\nv 1 1 -1\nv -1 1 -1\nv -1 -1 1\nv 1 -1 1\nv 1 1 1\nv -1 1 1\n"
        b"vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvn 0 0 1\nmtllib m.mtl\nusemtl m\n"
        b"f 1/1/1 4/2/1 3/3/1 2/4/1\nf 5/1 6/2 7/3 8/4\nf 1 2 6 5\nf 2 3 7 6\nf 3 4 8 7\nf 4 1 5 8\n")


def png(w: int, h: int) -> bytes:
    """A small RGB PNG, made without any library."""
    rows = b"".join(b"\x00" + bytes(v for x in range(w) for v in (x * 40 % 256, y * 60 % 256, 128)) for y in range(h))
    chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))  # noqa: E731
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def obj_seed(obj: Path) -> bytes:
    """An OBJ with its first MTL and that MTL's first diffuse texture, renamed m.mtl and t.png."""
    text = obj.read_bytes()
    m = re.search(rb"^mtllib\s+(.+?)\s*$", text, re.M)
    if not m:
        return text
    mtl_path = obj.parent / m.group(1).decode()
    text = text[: m.start(1)] + b"m.mtl" + text[m.end(1):]
    mtl = mtl_path.read_bytes() if mtl_path.is_file() else b""
    t = re.search(rb"^\s*map_Kd\s+(.+?)\s*$", mtl, re.M)
    if not t:
        return text + SEP + mtl
    tex = mtl_path.parent / t.group(1).decode()
    mtl = mtl[: t.start(1)] + b"t.png" + mtl[t.end(1):]
    return text + SEP + mtl + SEP + (tex.read_bytes() if tex.is_file() else b"")


def gltf_seed(gltf: Path) -> bytes | None:
    """A .gltf with one external buffer and at most one external image, renamed b.bin and t.png."""
    doc = json.loads(gltf.read_text())
    buffers = doc.get("buffers", [])
    images = [i for i in doc.get("images", []) if "uri" in i and not i["uri"].startswith("data:")]
    if len(buffers) != 1 or "uri" not in buffers[0] or len(images) > 1:
        return None
    bin_bytes = (gltf.parent / buffers[0]["uri"]).read_bytes()
    buffers[0]["uri"] = "b.bin"
    img = b""
    if images:
        img = (gltf.parent / images[0]["uri"]).read_bytes()
        images[0]["uri"] = "t.png"
    return json.dumps(doc).encode() + SEP + bin_bytes + SEP + img


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--meshes", default=str(REPO / "../shared/meshes"))
    ap.add_argument("--out", default=str(REPO / "fuzz/out/seeds"))
    ap.add_argument("--bin", default=str(REPO / "target/release/mesh2nerf"), help="bakes the format-3 shard seeds")
    args = ap.parse_args()
    meshes, out = Path(args.meshes).resolve(), Path(args.out)
    seeds: dict[str, dict[str, bytes]] = {t: {} for t in
                                          ("obj", "gltf", "glb", "manifest", "cameras", "train_manifest", "shard")}
    mtl = b"newmtl m\nKd 0.8 0.2 0.1\nKs 0.5 0.5 0.5\nNs 20\nmap_Kd t.png\n"
    seeds["obj"]["cube"] = CUBE + SEP + mtl + SEP + png(4, 3)
    for rel in ("kenney-car-kit/obj/sedan.obj", "common-3d-test-models/suzanne.obj"):
        seeds["obj"][Path(rel).stem] = obj_seed(meshes / rel)
    for rel in ("khronos-BoxTextured/glTF/BoxTextured.gltf", "polyhaven-wooden_table_02/wooden_table_02_1k.gltf",
                "khronos-Avocado/glTF/Avocado.gltf"):
        s = gltf_seed(meshes / rel)
        if s is not None and len(s) < 1 << 20:
            seeds["gltf"][Path(rel).stem] = s
    for rel in ("khronos-BoxTextured/glTF-Binary/BoxTextured.glb", "kenney-car-kit/glb/taxi.glb"):
        seeds["glb"][Path(rel).stem] = (meshes / rel).read_bytes()
    cams = json.loads((REPO / "tests/fixtures/blender/kenney-sedan/cameras.json").read_text())
    seeds["cameras"]["sedan"] = json.dumps(cams).encode()
    two = dict(cams, cam2world_opencv=cams["cam2world_opencv"][:2])
    seeds["cameras"]["two"] = json.dumps(two).encode()
    seeds["manifest"]["rig"] = json.dumps({"name": "f", "out": "out", "scenes": [{"name": "c", "mesh": "cube.obj"}],
                                           "defaults": {"cameras": {"rig": "sphere", "n_views": 4, "radius": 2.7},
                                                        "intrinsics": {"width": 32, "height": 24, "fov_deg": 50},
                                                        "samples": {"n_strat": 8, "n_shell": 8}}}).encode()
    seeds["manifest"]["list"] = json.dumps({"name": "f", "out": "out", "scenes": [{"name": "c", "mesh": "cube.obj"}],
                                            "defaults": {"cameras": {"rig": "list", "file": "cams.json"},
                                                         "shard_format": 2, "layouts": ["srn"]}}).encode() \
        + SEP + json.dumps(two).encode()
    seeds["manifest"]["glob"] = json.dumps({"name": "f", "out": "out", "scene_globs": [{"pattern": "*.obj",
                                                                                       "name": "m_{0}", "limit": 2}]}).encode()
    for p in sorted((REPO / "manifests/train").glob("*.json"))[:4]:
        seeds["train_manifest"][p.stem] = p.read_bytes()
    for p in sorted((REPO / "tests/fixtures/format2/cube/shards").glob("*.safetensors")):
        seeds["shard"][f"format2-{p.stem}"] = p.read_bytes()
    with tempfile.TemporaryDirectory() as tmp:  # outside the repository: no lock applies
        fixture = REPO / "tests/fixtures/format2"
        m = json.loads((fixture / "manifest.json").read_text())
        m["defaults"]["shard_format"] = 3
        m["scenes"][0]["mesh"] = str(fixture / "cube.obj")
        (Path(tmp) / "m.json").write_text(json.dumps(m))
        subprocess.run([args.bin, "bake", "--manifest", str(Path(tmp) / "m.json"), "--quiet", "--trust-references"],
                       check=True)
        for p in sorted((Path(tmp) / "out/cube/shards").glob("*.safetensors")):
            seeds["shard"][f"format3-{p.stem}"] = p.read_bytes()
    for target, files in seeds.items():
        (out / target).mkdir(parents=True, exist_ok=True)
        for name, data in files.items():
            (out / target / name).write_bytes(data)
        print(f"{target}: {len(files)} seeds, {sum(map(len, files.values()))} bytes")


if __name__ == "__main__":
    main()
