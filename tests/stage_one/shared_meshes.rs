//! The real meshes of `../shared/meshes/`: every one loads with the triangle and texture counts
//! its README table gives, `KHR_texture_transform` is applied as its specification says, the
//! ray caster agrees with Embree on all of them, the bake's camera kernel and the packets of
//! the batch query find the ray caster's hits to the bit, and the `srn_spiral` rig reproduces
//! SSDNeRF's shipped spiral poses.

use std::path::Path;

use crate::common::*;
use mesh2nerf::camera::{self, Intrinsics};
use mesh2nerf::geom::{DMat3, Vec3};
use mesh2nerf::mesh::Mesh;
use mesh2nerf::rng::Stream;

/// (path under ../shared/meshes, triangles, textures used by base colours)
pub(crate) const MESHES: &[(&str, usize, usize)] = &[
    ("spot/spot_triangulated_mtl.obj", 5856, 1),
    ("spot/spot_quadrangulated.obj", 5856, 0),
    ("common-3d-test-models/teapot.obj", 6320, 0),
    ("common-3d-test-models/suzanne.obj", 968, 0),
    ("common-3d-test-models/stanford-bunny.obj", 69451, 0),
    ("common-3d-test-models/cow.obj", 5804, 0),
    ("kenney-car-kit/obj/sedan.obj", 2032, 1),
    ("kenney-car-kit/obj/garbage-truck.obj", 3124, 1),
    ("kenney-car-kit/obj/race.obj", 1952, 1),
    ("kenney-car-kit/glb/sedan.glb", 2032, 1),
    ("kenney-car-kit/glb/tractor.glb", 2044, 1),
    ("polyhaven-concrete_cat_statue/concrete_cat_statue_1k.obj", 11950, 1),
    ("khronos-CesiumMilkTruck/glTF/CesiumMilkTruck.gltf", 3624, 1),
    ("khronos-CesiumMilkTruck/glTF-Binary/CesiumMilkTruck.glb", 3624, 1),
    ("khronos-SheenChair/glTF/SheenChair.gltf", 39936, 3),
    ("khronos-GlamVelvetSofa/glTF-Binary/GlamVelvetSofa.glb", 4196, 0),
    ("khronos-Avocado/glTF/Avocado.gltf", 682, 1),
    ("khronos-Suzanne/glTF/Suzanne.gltf", 3936, 1),
    ("khronos-BoxTextured/glTF/BoxTextured.gltf", 12, 1),
    ("khronos-BoxTextured/glTF-Binary/BoxTextured.glb", 12, 1),
    ("polyhaven-painted_wooden_stool/painted_wooden_stool_1k.gltf", 676, 1),
    ("polyhaven-sofa_03/sofa_03_1k.gltf", 8004, 2),
    ("polyhaven-wooden_table_02/wooden_table_02_1k.gltf", 196, 1),
    (
        "polyhaven-painted_wooden_cabinet/painted_wooden_cabinet_1k.gltf",
        2227,
        1,
    ),
    ("polyhaven-potted_plant_04/potted_plant_04.gltf", 8929, 1),
];

#[test]
fn every_shared_mesh_loads_with_its_published_counts() {
    let root = shared_meshes();
    for &(rel, tris, textures) in MESHES {
        let m = Mesh::load(&root.join(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"));
        assert_eq!(m.n_triangles(), tris, "{rel}");
        assert_eq!(m.textures.len(), textures, "{rel}");
        for t in &m.textures {
            assert!(
                t.width > 0 && t.texels.len() == (t.width * t.height) as usize,
                "{rel}: {}",
                t.name
            );
            assert!((0..t.texels.len()).all(|i| t.texels.get(i).iter().all(|v| (0.0..=1.0).contains(v))));
        }
        // Textured meshes have UVs where their materials have textures.
        for (i, &mat) in m.tri_material.iter().enumerate() {
            if m.materials[mat as usize].texture.is_some() {
                assert!(
                    m.corner_uvs[i].is_some(),
                    "{rel}: triangle {i} is textured but has no UVs"
                );
            }
        }
        assert_eq!(m.inputs[0], root.join(rel), "{rel}: the mesh file comes first");
        assert!(m.inputs.iter().all(|p| p.is_file()), "{rel}: inputs {:?}", m.inputs);
    }
    // The two copies of the milk truck (external buffer vs GLB) load to the same geometry.
    let a = Mesh::load(&root.join("khronos-CesiumMilkTruck/glTF/CesiumMilkTruck.gltf")).unwrap();
    let b = Mesh::load(&root.join("khronos-CesiumMilkTruck/glTF-Binary/CesiumMilkTruck.glb")).unwrap();
    assert_eq!(a.positions, b.positions);
    assert_eq!(a.triangles, b.triangles);
}

/// KHR_texture_transform (glTF spec, column-major GLSL): uv' = T · R · S · uv with
/// R = mat3(cos, sin, 0, −sin, cos, 0, 0, 0, 1), i.e. u' = cos·sx·u + sin·sy·v + ox,
/// v' = −sin·sx·u + cos·sy·v + oy; the loader then flips v into OBJ's convention.
#[test]
fn sheen_chair_texture_transforms_follow_the_specification() {
    let path = shared_meshes().join("khronos-SheenChair/glTF/SheenChair.gltf");
    let mesh = Mesh::load(&path).unwrap();
    let g = gltf::Gltf::open(&path).unwrap();
    let bin = std::fs::read(path.parent().unwrap().join(match g.buffers().next().unwrap().source() {
        gltf::buffer::Source::Uri(u) => u,
        gltf::buffer::Source::Bin => unreachable!("the .gltf has an external buffer"),
    }))
    .unwrap();
    // The chair's nodes carry no scaling of UVs; walk primitives in the loader's order.
    let mut expected: Vec<[f32; 2]> = Vec::new();
    let mut checked_rotation = false;
    for node in g
        .scenes()
        .next()
        .unwrap()
        .nodes()
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .flat_map(all_nodes)
    {
        let Some(m) = node.mesh() else { continue };
        for prim in m.primitives() {
            let info = prim.material().pbr_metallic_roughness().base_color_texture();
            let reader = prim.reader(|_| Some(&bin[..]));
            let uvs: Vec<[f32; 2]> = reader.read_tex_coords(0).unwrap().into_f32().collect();
            let idx: Vec<u32> = reader.read_indices().unwrap().into_u32().collect();
            let (o, r, s) = info
                .as_ref()
                .and_then(|i| i.texture_transform())
                .map_or(([0.0, 0.0], 0.0, [1.0, 1.0]), |t| (t.offset(), t.rotation(), t.scale()));
            checked_rotation |= r != 0.0;
            for &i in &idx {
                let [u, v] = uvs[i as usize];
                let (sin, cos) = r.sin_cos();
                let tu = cos * s[0] * u + sin * s[1] * v + o[0];
                let tv = -sin * s[0] * u + cos * s[1] * v + o[1];
                expected.push([tu, 1.0 - tv]);
            }
        }
    }
    assert!(checked_rotation, "the chair has a rotated transform");
    let got: Vec<[f32; 2]> = mesh
        .corner_uvs
        .iter()
        .flat_map(|c| c.unwrap().map(|p| [p.x, p.y]))
        .collect();
    assert_eq!(got.len(), expected.len());
    for (k, (a, b)) in got.iter().zip(&expected).enumerate() {
        assert!(
            (a[0] - b[0]).abs() < 1e-4 && (a[1] - b[1]).abs() < 1e-4,
            "corner {k}: {a:?} vs {b:?}"
        );
    }
}

fn all_nodes(n: gltf::Node) -> Vec<gltf::Node> {
    // The loader walks depth-first with a stack: a node, then its children in reverse order.
    let mut out = vec![n.clone()];
    for c in n.children().collect::<Vec<_>>().into_iter().rev() {
        out.extend(all_nodes(c));
    }
    out
}

/// Camera rays around the mesh's bounds plus incoherent rays from inside and around it, in the
/// mesh's own coordinates (f32 [N, 6]).
pub(crate) fn oracle_rays(mesh: &Mesh, seed: u64) -> Vec<f32> {
    let b = mesh.bounds();
    let c = b.center();
    let r = 0.5 * b.extent().length();
    let k = Intrinsics::from_fov(64, 64, 50.0);
    let mut rays = Vec::new();
    for pose in camera::sphere(16, (2.5 * r) as f64) {
        let pose = mesh2nerf::geom::Pose {
            world_from_camera: mesh2nerf::geom::DMat4::from_translation(c.as_dvec3()) * pose.world_from_camera,
        };
        for y in 0..64 {
            for x in 0..64 {
                let ray = camera::pixel_ray(&k, &pose, x, y);
                rays.extend_from_slice(&ray.origin.to_array());
                rays.extend_from_slice(&ray.dir.to_array());
            }
        }
    }
    for i in 0..40_000u64 {
        let s = Stream::new(seed, 1, 2, i);
        let o = c + (Vec3::new(s.uniform(0), s.uniform(1), s.uniform(2)) * 2.0 - 1.0) * 1.5 * r;
        let z = 2.0 * s.uniform(3) - 1.0;
        let phi = std::f32::consts::TAU * s.uniform(4);
        let q = (1.0 - z * z).max(0.0).sqrt();
        rays.extend_from_slice(&o.to_array());
        rays.extend_from_slice(&[q * phi.cos(), q * phi.sin(), z]);
    }
    rays
}

#[test]
fn ray_casting_agrees_with_embree_on_every_shared_mesh() {
    let root = shared_meshes();
    let mut report = Vec::new();
    for (i, &(rel, _, _)) in MESHES.iter().enumerate() {
        let path = root.join(rel);
        let mesh = Mesh::load(&path).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let rays = oracle_rays(&mesh, i as u64);
        mesh2nerf::npy::write_f32(&dir.path().join("rays.npy"), &[rays.len() / 6, 6], &rays).unwrap();
        let o = run(&[
            "raycast",
            "--mesh",
            path.to_str().unwrap(),
            "--rays",
            dir.path().join("rays.npy").to_str().unwrap(),
            "--out",
            dir.path().to_str().unwrap(),
            "--write-mesh",
        ]);
        assert!(o.status.success(), "{rel}: {}", stderr(&o));
        let ours: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
        let e = python_json("embree_raycast.py", &[dir.path().to_str().unwrap()]);
        let agreement = e["hit_agreement"].as_f64().unwrap();
        let median = e["median_abs_dt"].as_f64().unwrap();
        report.push(format!(
            "{rel}: hits {} / {}, agreement {agreement:.6}, median |dt| {median:.2e}, p99 {:.2e}, same tri {:.5}",
            e["hits_ours"],
            e["rays"],
            e["p99_abs_dt"].as_f64().unwrap(),
            e["same_triangle"].as_f64().unwrap()
        ));
        assert!(
            ours["hits"].as_u64().unwrap() > 1000,
            "{rel}: the rays must actually hit: {ours}"
        );
        assert!(
            agreement >= 0.9999,
            "{rel}: hit/miss agreement {agreement} < 99.99%: {e}"
        );
        assert!(median <= 1e-5, "{rel}: median |dt| {median} > 1e-5: {e}");
        // Where both hit at the same distance on a shared edge or on duplicated faces (the
        // Kenney cars have coplanar overlaps), either triangle is right: only ties may differ.
        assert!(e["same_triangle"].as_f64().unwrap() > 0.99, "{rel}: {e}");
        // Barycentrics of slivers are ill-conditioned, so bound the bulk tightly and the worst loosely.
        assert!(
            e["p99_abs_dbary"].as_f64().unwrap() < 1e-4,
            "{rel}: barycentrics disagree: {e}"
        );
        assert!(
            e["max_abs_dbary"].as_f64().unwrap() < 1e-2,
            "{rel}: barycentrics disagree: {e}"
        );
    }
    eprintln!("{}", report.join("\n"));
}

/// The bake's camera kernel (each triangle tests the pixels it projects onto) against the BVH's
/// K-hit query, pixel by pixel and bit by bit, on every shared mesh in the bake's normalisation:
/// views from outside at the bake's distance and field of view, a close one whose frustum cuts
/// the mesh, and one inside the mesh's box, where triangles cross the camera plane. Its
/// closest-hit entry point is checked the same way against the BVH's closest hit.
#[test]
fn the_camera_kernel_finds_the_ray_casters_hits_on_every_shared_mesh() {
    use mesh2nerf::geom::{DVec3, Pose};
    use mesh2nerf::raycast::pinhole::{BandHits, Scene, View};
    use mesh2nerf::raycast::{BvhPreset, RayCaster};
    let root = shared_meshes();
    let intr = Intrinsics::from_fov(48, 40, 50.0);
    let mut poses = camera::random(4, 2.7, 5);
    poses.push(Pose::look_at(
        DVec3::new(0.4, 0.9, 1.1),
        DVec3::new(0.0, -0.2, 0.0),
        DVec3::Y,
    ));
    poses.push(Pose::look_at(
        DVec3::new(0.05, 0.1, -0.15),
        DVec3::new(1.0, 0.3, 0.2),
        DVec3::Y,
    ));
    let (rows, k) = (8, 4);
    let (mut n_rays, mut n_hits) = (0usize, 0usize);
    let mut expected = Vec::new();
    let mut closest = vec![None; intr.n_pixels()];
    let mut n_closest = 0usize;
    for &(rel, _, _) in MESHES {
        let mut mesh = Mesh::load(&root.join(rel)).unwrap();
        mesh.normalise(Default::default()).unwrap();
        let caster = RayCaster::build(&mesh.positions, &mesh.triangles, BvhPreset::MediumBuild);
        let scene = Scene::new(&mesh.positions, &mesh.triangles);
        let mut view = View::new(&intr, rows);
        let mut band = BandHits::default();
        for (v, pose) in poses.iter().enumerate() {
            view.bin(&scene, &intr, pose);
            let rays = camera::PixelRays::new(&intr, pose);
            for b in 0..view.n_bands() {
                band.trace(&view, b, &scene, &rays, k);
                for y in (b as u32 * rows)..((b as u32 + 1) * rows).min(intr.height) {
                    for x in 0..intr.width {
                        let r = rays.ray(x, y);
                        caster.hits(r.origin, r.dir, f32::INFINITY, k, &mut expected);
                        let got = band.pixel((y - b as u32 * rows) as usize, x as usize);
                        let bits = |h: &[mesh2nerf::raycast::Hit]| {
                            h.iter()
                                .map(|h| (h.t.to_bits(), h.tri, h.u.to_bits(), h.v.to_bits()))
                                .collect::<Vec<_>>()
                        };
                        assert_eq!(bits(got), bits(&expected), "{rel}, view {v}, pixel ({x}, {y})");
                        n_rays += 1;
                        n_hits += got.len();
                    }
                }
            }
            // The closest-hit entry point (`mesh2nerf raycast --kernel camera`) against the
            // BVH's closest hit, which breaks exact ties by the smallest triangle id.
            band.closest_view(&view, &scene, &rays, &mut closest);
            // And the batch entry point (`mesh2nerf raycast --kernel bvh`), which traces runs
            // of eight neighbouring pixels as one packet where it can.
            let batch: Vec<[f32; 6]> = (0..intr.n_pixels() as u32)
                .map(|i| {
                    let r = rays.ray(i % intr.width, i / intr.width);
                    [r.origin.x, r.origin.y, r.origin.z, r.dir.x, r.dir.y, r.dir.z]
                })
                .collect();
            let mut batch_hits = vec![None; batch.len()];
            caster.closest_rays(&batch, &mut batch_hits);
            for y in 0..intr.height {
                for x in 0..intr.width {
                    let r = rays.ray(x, y);
                    let bits = |h: Option<mesh2nerf::raycast::Hit>| {
                        h.map(|h| (h.t.to_bits(), h.tri, h.u.to_bits(), h.v.to_bits()))
                    };
                    let single = bits(caster.closest(r.origin, r.dir, f32::INFINITY));
                    assert_eq!(
                        bits(closest[(y * intr.width + x) as usize]),
                        single,
                        "{rel}, view {v}, pixel ({x}, {y}): closest hit"
                    );
                    assert_eq!(
                        bits(batch_hits[(y * intr.width + x) as usize]),
                        single,
                        "{rel}, view {v}, pixel ({x}, {y}): the batch's closest hit"
                    );
                    n_closest += closest[(y * intr.width + x) as usize].is_some() as usize;
                }
            }
        }
    }
    assert!(n_closest > n_rays / 4, "{n_closest} closest hits on {n_rays} rays");
    // About a third of the pixels see a mesh, most of them two surfaces or more.
    assert!(
        n_hits > n_rays / 3,
        "{n_hits} hits on {n_rays} rays: the views must see the meshes"
    );
}

/// Writes the camera list of `poses` to `dir/cams.json` (the `--cameras` format) and returns
/// its path.
fn write_camera_list(dir: &Path, k: &Intrinsics, poses: &[mesh2nerf::geom::Pose]) -> std::path::PathBuf {
    let cams = dir.join("cams.json");
    let list = mesh2nerf::camera::CameraList::from_poses(k, poses);
    std::fs::write(&cams, serde_json::to_string(&list).unwrap()).unwrap();
    cams
}

/// `mesh2nerf raycast --mesh MESH --cameras CAMS --out OUT`, followed by `extra`.
fn raycast_cameras(mesh: &Path, cams: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let (mesh, cams, out) = (mesh.to_str().unwrap(), cams.to_str().unwrap(), out.to_str().unwrap());
    let mut args = vec!["raycast", "--mesh", mesh, "--cameras", cams, "--out", out];
    args.extend_from_slice(extra);
    run(&args)
}

/// Runs the CLI with `args` and checks that it fails with `why` in its message.
fn assert_refused(args: &[&str], why: &str) {
    let o = run(args);
    assert!(!o.status.success(), "{args:?} must fail");
    assert!(stderr(&o).contains(why), "{args:?}: {}", stderr(&o));
}

/// `raycast --cameras`: the rays it writes are the camera list's pixel rays, view after view and
/// row by row; the camera kernel finds the BVH's closest hits for them to the bit; and a wrong
/// camera list or a camera kernel without one is refused with a message that says why.
#[test]
fn raycast_traces_a_camera_lists_pixel_rays_with_either_kernel() {
    use mesh2nerf::camera::{CameraList, PixelRays};
    let mesh = shared_meshes().join("kenney-car-kit/obj/sedan.obj");
    let dir = tempfile::tempdir().unwrap();
    let k = Intrinsics::from_fov(40, 24, 55.0);
    let poses = camera::random(3, 2.5, 9);
    let cams = write_camera_list(dir.path(), &k, &poses);
    let mut outputs = Vec::new();
    for kernel in ["bvh", "camera"] {
        let out = dir.path().join(kernel);
        let o = raycast_cameras(&mesh, &cams, &out, &["--kernel", kernel, "--threads", "2"]);
        assert!(o.status.success(), "{kernel}: {}", stderr(&o));
        let read = |name: &str| std::fs::read(out.join(name)).unwrap();
        outputs.push([read("t.npy"), read("tri.npy"), read("bary.npy"), read("rays.npy")]);
        let (shape, rays) = mesh2nerf::npy::read_f32(&out.join("rays.npy")).unwrap();
        assert_eq!(shape, [3 * k.n_pixels(), 6]);
        for (v, pose) in poses.iter().enumerate() {
            let pixel = PixelRays::new(&k, pose);
            for (y, x) in [(0, 0), (5, 17), (23, 39)] {
                let r = pixel.ray(x, y);
                let i = 6 * (v * k.n_pixels() + (y * k.width + x) as usize);
                assert_eq!(rays[i..i + 3], r.origin.to_array(), "view {v}, pixel ({x}, {y})");
                assert_eq!(rays[i + 3..i + 6], r.dir.to_array(), "view {v}, pixel ({x}, {y})");
            }
        }
        let summary: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
        assert!(summary["hits"].as_u64().unwrap() > 300, "{kernel}: {summary}");
        assert_eq!(summary["kernel"], kernel);
    }
    assert!(
        outputs[0] == outputs[1],
        "the camera kernel's closest hits are the BVH's, byte for byte"
    );

    let out = dir.path().join("refused");
    let (m, o) = (mesh.to_str().unwrap(), out.to_str().unwrap());
    let rays = dir.path().join("bvh/rays.npy");
    assert_refused(
        &[
            "raycast",
            "--mesh",
            m,
            "--rays",
            rays.to_str().unwrap(),
            "--kernel",
            "camera",
            "--out",
            o,
        ],
        "--kernel camera traces the pixel rays of a camera list",
    );
    let bad = dir.path().join("bad.json");
    let mut list = CameraList::from_poses(&k, &poses);
    list.cam2world_opencv[1][0][0] = 3.0;
    std::fs::write(&bad, serde_json::to_string(&list).unwrap()).unwrap();
    assert_refused(
        &["raycast", "--mesh", m, "--cameras", bad.to_str().unwrap(), "--out", o],
        &format!("camera list {}: cam2world_opencv[1]", bad.display()),
    );
    std::fs::write(&bad, "{\"width\": 4}").unwrap();
    assert_refused(
        &["raycast", "--mesh", m, "--cameras", bad.to_str().unwrap(), "--out", o],
        &format!("camera list {}", bad.display()),
    );
    assert_refused(
        &[
            "raycast",
            "--mesh",
            m,
            "--rays",
            rays.to_str().unwrap(),
            "--out",
            o,
            "--repeat",
            "0",
        ],
        "--repeat must be at least 1",
    );
    assert!(!out.exists(), "a refused run writes nothing");
}

fn read_pose(path: &Path) -> [[f64; 4]; 4] {
    let v: Vec<f64> = std::fs::read_to_string(path)
        .unwrap()
        .split_whitespace()
        .map(|s| s.parse().unwrap())
        .collect();
    assert_eq!(v.len(), 16, "{}", path.display());
    [
        [v[0], v[1], v[2], v[3]],
        [v[4], v[5], v[6], v[7]],
        [v[8], v[9], v[10], v[11]],
        [v[12], v[13], v[14], v[15]],
    ]
}

#[test]
fn srn_spiral_reproduces_ssdnerfs_shipped_poses() {
    let srn_dir = repo().join("../shared/srn-spiral");
    // SRN distance 1.3 (cars) and 2.0 (chairs); the project works at twice SRN's scale.
    for (category, srn_radius) in [("cars", 1.3), ("chairs", 2.0)] {
        let poses = camera::srn_spiral(251, 2.0 * srn_radius);
        let srn_from_project = camera::srn_from_project();
        let mut worst = (0.0f64, 0.0f64);
        for (i, pose) in poses.iter().enumerate() {
            let file = read_pose(&srn_dir.join(category).join(format!("pose/{i:06}.txt")));
            // The bake's SRN layout writes the shipped file's numbers.
            let written: Vec<f64> = mesh2nerf::dataset::files::srn_pose_text(pose)
                .split_whitespace()
                .map(|w| w.parse().unwrap())
                .collect();
            for (j, w) in written.iter().enumerate() {
                assert!(
                    (w - file[j / 4][j % 4]).abs() < 1e-5,
                    "{category} view {i}: pose file value {j}"
                );
            }
            // And the reader maps the shipped file back to the rig's pose.
            let back = mesh2nerf::dataset::srn::pose_of_srn_rows(file, Path::new("pose.txt")).unwrap();
            let d = (back.world_from_camera - pose.world_from_camera)
                .to_cols_array()
                .iter()
                .fold(0.0f64, |m, x| m.max(x.abs()));
            assert!(d < 2e-5, "{category} view {i}: read back {d:.2e} off");
            let m = pose.world_from_camera;
            let r = srn_from_project * DMat3::from_mat4(m);
            let t = srn_from_project * pose.eye() * 0.5;
            for row in 0..3 {
                for col in 0..3 {
                    worst.0 = worst.0.max((r.col(col)[row] - file[row][col]).abs());
                }
                worst.1 = worst.1.max((t[row] - file[row][3]).abs());
            }
        }
        assert!(
            worst.0 < 1e-5 && worst.1 < 1e-5,
            "{category}: rotation error {:.2e}, position error {:.2e}",
            worst.0,
            worst.1
        );
    }
    // The intrinsics file the SRN layout writes matches the shipped one's numbers.
    let shipped = std::fs::read_to_string(srn_dir.join("cars/intrinsics.txt")).unwrap();
    let k = Intrinsics {
        width: 128,
        height: 128,
        fx: 131.25,
        fy: 131.25,
        cx: 64.0,
        cy: 64.0,
    };
    let ours = mesh2nerf::dataset::files::srn_intrinsics_text(&k);
    let nums = |s: &str| {
        s.split_whitespace()
            .map(|x| x.parse::<f64>().unwrap())
            .collect::<Vec<_>>()
    };
    assert_eq!(nums(&ours), nums(&shipped));
}

/// Every scene of the shipped manifests resolves (paths exist, fields valid), and every mesh of
/// `manifests/shared-real.json` bakes (one small view each) with its own configuration.
#[test]
fn the_shipped_manifests_resolve_and_every_shared_scene_bakes() {
    use mesh2nerf::manifest::{resolve_file, CliOverrides};
    let cli = CliOverrides::default();
    let default = resolve_file(&repo().join("manifests/default.json"), &cli).unwrap();
    assert_eq!(default.scenes.len(), 7);
    let shared = resolve_file(&repo().join("manifests/shared-real.json"), &cli).unwrap();
    assert_eq!(shared.scenes.len(), 44);
    for s in &shared.scenes {
        assert!(s.mesh.is_file(), "{}: {}", s.name, s.mesh.display());
    }
    // The same scenes with one 24² view each: a quick proof that each loads, normalises and bakes.
    let mut manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(repo().join("manifests/shared-real.json")).unwrap()).unwrap();
    for scene in manifest["scenes"].as_array_mut().unwrap() {
        let mesh = repo().join("manifests").join(scene["mesh"].as_str().unwrap());
        scene["mesh"] = serde_json::json!(mesh.display().to_string());
        let config = scene["config"].as_object_mut().unwrap();
        let radius = config
            .get("cameras")
            .map(|c| c["radius"].clone())
            .unwrap_or(serde_json::json!(2.7));
        config.insert(
            "cameras".into(),
            serde_json::json!({"rig": "sphere", "n_views": 1, "radius": radius}),
        );
        config.insert(
            "intrinsics".into(),
            serde_json::json!({"width": 24, "height": 24, "fov_deg": 60}),
        );
    }
    // In a folder of its own (no datasets.lock above it pins this variant's name).
    let dir = tempfile::tempdir().unwrap();
    let m = dir.path().join("shared-small.json");
    std::fs::write(&m, serde_json::to_string(&manifest).unwrap()).unwrap();
    let o = run(&[
        "bake",
        "--manifest",
        m.to_str().unwrap(),
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    for s in &shared.scenes {
        let rec: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join(&s.name).join("scene.json")).unwrap()).unwrap();
        assert!(
            rec["counts"]["hit_rays"].as_u64().unwrap() > 20,
            "{} barely hits: {}",
            s.name,
            rec["counts"]
        );
    }
}

/// `raycast --normalise`: the mesh is normalised as `bake` does before it is traced, so that a
/// bake's camera list meets the mesh where the bake's rays do; `--write-mesh` then writes the
/// normalised triangles, and the hits are those of the library's caster on that mesh.
#[test]
fn raycast_normalises_the_mesh_as_the_bake_does_when_asked() {
    use mesh2nerf::camera::PixelRays;
    use mesh2nerf::mesh::Normalisation;
    use mesh2nerf::raycast::{BvhPreset, RayCaster};
    let path = shared_meshes().join("kenney-car-kit/obj/sedan.obj");
    let dir = tempfile::tempdir().unwrap();
    let k = Intrinsics::from_fov(32, 24, 50.0);
    let poses = camera::random(2, 2.7, 3);
    let cams = write_camera_list(dir.path(), &k, &poses);
    let mut hits = Vec::new();
    for (flag, mode) in [("none", Normalisation::None), ("unit-cube", Normalisation::UnitCube)] {
        let out = dir.path().join(flag);
        let o = raycast_cameras(&path, &cams, &out, &["--normalise", flag, "--write-mesh"]);
        assert!(o.status.success(), "{flag}: {}", stderr(&o));
        let mut mesh = Mesh::load(&path).unwrap();
        mesh.normalise(mode).unwrap();
        let (shape, v) = mesh2nerf::npy::read_f32(&out.join("vertices.npy")).unwrap();
        assert_eq!(shape, [mesh.positions.len(), 3]);
        let want: Vec<f32> = mesh.positions.iter().flat_map(|p| p.to_array()).collect();
        assert!(
            v == want,
            "{flag}: the written vertices are the library's normalised ones"
        );
        let extent = v.iter().fold(0f32, |m, x| m.max(x.abs()));
        if flag == "unit-cube" {
            assert!(
                (extent - 1.0).abs() < 1e-6,
                "unit-cube fills [-1,1]: max |v| = {extent}"
            );
        } else {
            assert!(
                (extent - 1.0).abs() > 1e-2,
                "the sedan's own frame is not the unit cube: {extent}"
            );
        }
        let caster = RayCaster::build(&mesh.positions, &mesh.triangles, BvhPreset::MediumBuild);
        let (_, t) = mesh2nerf::npy::read_f32(&out.join("t.npy")).unwrap();
        for (vi, pose) in poses.iter().enumerate() {
            let rays = PixelRays::new(&k, pose);
            for y in 0..k.height {
                for x in 0..k.width {
                    let r = rays.ray(x, y);
                    let want = caster
                        .closest(r.origin, r.dir, f32::INFINITY)
                        .map_or(f32::INFINITY, |h| h.t);
                    let got = t[vi * k.n_pixels() + (y * k.width + x) as usize];
                    assert_eq!(got.to_bits(), want.to_bits(), "{flag}, view {vi}, pixel ({x}, {y})");
                }
            }
        }
        hits.push(t);
    }
    let n_hits = |t: &[f32]| t.iter().filter(|x| x.is_finite()).count();
    assert!(
        n_hits(&hits[1]) > k.n_pixels() / 5,
        "the normalised sedan fills the views"
    );
    assert!(hits[0] != hits[1], "normalising moves the mesh under the same rays");
    let x = dir.path().join("x");
    assert_refused(
        &[
            "raycast",
            "--mesh",
            path.to_str().unwrap(),
            "--cameras",
            cams.to_str().unwrap(),
            "--normalise",
            "sideways",
            "--out",
            x.to_str().unwrap(),
        ],
        "sideways",
    );
}
