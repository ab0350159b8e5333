//! The GPU ray caster (`shaders/raycast.wgsl` through wgpu) against the CPU's on every shared
//! mesh, and `bake --device wgpu` against the CPU bake. Any adapter serves, Mesa's lavapipe (a
//! Vulkan driver on the CPU) included: `make test` installs it where it is missing and then sets
//! MESH2NERF_REQUIRE_GPU, so that a test that finds no adapter fails there. Elsewhere a machine
//! with no adapter skips these tests and says why.

use std::path::Path;

use crate::common::*;
use crate::shared_meshes::{oracle_rays, MESHES};
use mesh2nerf::dataset::shard::{ShardReader, VIEW_PREFIX};
use mesh2nerf::gpu;
use mesh2nerf::mesh::Mesh;
use mesh2nerf::raycast::{BvhPreset, Hit, RayCaster};

/// Whether two hits are one surface to a float's precision (a tie the GPU may break the other
/// way: a shared edge, coplanar duplicates).
fn tied(a: &Hit, b: &Hit) -> bool {
    (a.t - b.t).abs() <= 1e-5 * a.t.abs().max(1.0)
}

#[derive(Default)]
struct Agreement {
    rays: usize,
    /// Rays where the CPU and the GPU found a different number of hits.
    count_differs: usize,
    /// Rays with as many hits, one of which is another triangle and not a tie.
    other_triangle: usize,
    hit_rays: usize,
    /// |Δt| of every hit both found (first hits for the closest query).
    dt: Vec<f32>,
}

impl Agreement {
    fn add(&mut self, cpu: &[Hit], gpu: &[Hit]) {
        self.rays += 1;
        if cpu.len() != gpu.len() {
            self.count_differs += 1;
            return;
        }
        if !cpu.is_empty() {
            self.hit_rays += 1;
        }
        if cpu.iter().zip(gpu).any(|(a, b)| a.tri != b.tri && !tied(a, b)) {
            self.other_triangle += 1;
        }
        self.dt.extend(cpu.iter().zip(gpu).map(|(a, b)| (a.t - b.t).abs()));
    }

    fn median_dt(&mut self) -> f32 {
        if self.dt.is_empty() {
            return 0.0;
        }
        self.dt.sort_unstable_by(f32::total_cmp);
        self.dt[self.dt.len() / 2]
    }

    fn max_dt(&self) -> f32 {
        self.dt.iter().copied().fold(0.0, f32::max)
    }
}

/// The issue's bar: hit/miss (and hit count) agreement ≥ 99.99%, median |Δt| ≤ 1e-6, the same
/// triangles except at ties on ≥ 99.99% of the rays.
fn check(what: &str, a: &mut Agreement) -> String {
    let agree = 1.0 - a.count_differs as f64 / a.rays as f64;
    let same = 1.0 - a.other_triangle as f64 / a.rays as f64;
    let median = a.median_dt();
    let line = format!(
        "{what}: {} rays, {} hit, count agreement {agree:.6}, same triangles {same:.6}, median |dt| {median:.1e}, max {:.1e}",
        a.rays,
        a.hit_rays,
        a.max_dt()
    );
    assert!(a.hit_rays > 1000, "{line}: the rays must actually hit");
    assert!(agree >= 0.9999, "{line}");
    assert!(same >= 0.9999, "{line}");
    assert!(median <= 1e-6, "{line}");
    line
}

#[test]
fn gpu_hits_agree_with_the_cpu_on_every_shared_mesh() {
    let Some(g) = gpu_or_skip("gpu_hits_agree_with_the_cpu_on_every_shared_mesh") else {
        return;
    };
    let root = shared_meshes();
    let mut report = Vec::new();
    let (mut all1, mut all4) = (Agreement::default(), Agreement::default());
    for (i, &(rel, _, _)) in MESHES.iter().enumerate() {
        let mesh = Mesh::load(&root.join(rel)).unwrap();
        let flat = oracle_rays(&mesh, i as u64);
        let rays: Vec<[f32; 6]> = flat.chunks_exact(6).map(|r| r.try_into().unwrap()).collect();
        let caster = RayCaster::build(&mesh.positions, &mesh.triangles, BvhPreset::MediumBuild);
        let scene = g
            .upload(&caster)
            .unwrap_or_else(|e| panic!("{rel}: {}", mesh2nerf::error::chain(&e)));
        let closest = scene.hits(&rays, 1).unwrap();
        let four = scene.hits(&rays, 4).unwrap();
        let (mut a1, mut a4) = (Agreement::default(), Agreement::default());
        let mut cpu4 = Vec::new();
        for (j, r) in rays.iter().enumerate() {
            let (o, d) = (r[0..3].try_into().unwrap(), r[3..6].try_into().unwrap());
            let (o, d) = (
                mesh2nerf::geom::Vec3::from_array(o),
                mesh2nerf::geom::Vec3::from_array(d),
            );
            let c1: Vec<Hit> = caster.closest(o, d, f32::INFINITY).into_iter().collect();
            a1.add(&c1, closest.ray(j));
            all1.add(&c1, closest.ray(j));
            caster.hits(o, d, f32::INFINITY, 4, &mut cpu4);
            a4.add(&cpu4, four.ray(j));
            all4.add(&cpu4, four.ray(j));
        }
        report.push(check(&format!("{rel} closest"), &mut a1));
        report.push(check(&format!("{rel} 4 hits"), &mut a4));
    }
    report.push(check("all closest", &mut all1));
    report.push(check("all 4 hits", &mut all4));
    eprintln!("{}", report.join("\n"));
}

#[test]
fn the_gpu_refuses_what_its_shader_cannot_hold_and_answers_an_empty_mesh() {
    let Some(g) = gpu_or_skip("the_gpu_refuses_what_its_shader_cannot_hold_and_answers_an_empty_mesh") else {
        return;
    };
    let empty = RayCaster::build(&[], &[], BvhPreset::MediumBuild);
    let scene = g.upload(&empty).unwrap();
    let rays = [[0.0, 0.0, -3.0, 0.0, 0.0, 1.0]; 3];
    let h = scene.hits(&rays, 4).unwrap();
    assert_eq!(h.count, vec![0, 0, 0]);
    let e = scene.hits(&rays, gpu::K_MAX + 1).err().expect("too many hits");
    assert!(e.to_string().contains("at most 16"), "{e}");
    assert!(scene.hits(&[], 2).unwrap().is_empty());
    // A tetrahedron: a ray through it meets two faces, and K = 4 says so.
    let p = [
        mesh2nerf::geom::Vec3::new(-1.0, -1.0, 0.0),
        mesh2nerf::geom::Vec3::new(1.0, -1.0, 0.0),
        mesh2nerf::geom::Vec3::new(0.0, 1.0, 0.0),
        mesh2nerf::geom::Vec3::new(0.0, 0.0, 1.0),
    ];
    let tris = [[0, 1, 2], [0, 1, 3], [1, 2, 3], [2, 0, 3]];
    let tet = g.upload(&RayCaster::build(&p, &tris, BvhPreset::MediumBuild)).unwrap();
    let h = tet.hits(&[[0.0, -0.2, -2.0, 0.0, 0.0, 1.0]], 4).unwrap();
    assert_eq!(h.count, vec![2]);
    assert_eq!(h.ray(0)[0].tri, 0);
    assert!((h.ray(0)[0].t - 2.0).abs() < 1e-6, "{}", h.ray(0)[0].t);
}

/// Every per-ray tensor of two bakes' shards: rows that differ, and the hit distances' |Δt|.
fn compare_shards(a: &Path, b: &Path) -> (usize, usize, Agreement) {
    let (mut rows, mut differ) = (0, 0);
    let mut agreement = Agreement::default();
    for entry in std::fs::read_dir(a).unwrap() {
        let file = entry.unwrap().file_name();
        let (mut ra, mut rb) = (
            ShardReader::open(&a.join(&file)).unwrap(),
            ShardReader::open(&b.join(&file)).unwrap(),
        );
        assert_eq!(
            ra.tensors.keys().collect::<Vec<_>>(),
            rb.tensors.keys().collect::<Vec<_>>()
        );
        let n = ra.n_rows();
        assert_eq!(n, rb.n_rows());
        let mut differs = vec![false; n];
        let names: Vec<String> = ra
            .tensors
            .keys()
            .filter(|k| !k.starts_with(VIEW_PREFIX))
            .cloned()
            .collect();
        for name in &names {
            let (x, y) = (ra.read_raw(name).unwrap(), rb.read_raw(name).unwrap());
            let row = x.len() / n;
            for (i, d) in differs.iter_mut().enumerate() {
                *d |= x[i * row..(i + 1) * row] != y[i * row..(i + 1) * row];
            }
        }
        let (ta, tb) = (ra.read_f32("hit_t").unwrap(), rb.read_f32("hit_t").unwrap());
        let k = ta.len() / n;
        let hits = |t: &[f32]| -> Vec<Hit> {
            t.iter()
                .filter(|t| t.is_finite())
                .map(|&t| Hit {
                    t,
                    tri: 0,
                    u: 0.0,
                    v: 0.0,
                })
                .collect()
        };
        for i in 0..n {
            agreement.add(&hits(&ta[i * k..(i + 1) * k]), &hits(&tb[i * k..(i + 1) * k]));
        }
        rows += n;
        differ += differs.iter().filter(|&&d| d).count();
        assert_eq!(
            ra.read_raw("view_cam2world").unwrap(),
            rb.read_raw("view_cam2world").unwrap()
        );
    }
    (rows, differ, agreement)
}

#[test]
fn bake_on_the_gpu_writes_the_cpus_shards_up_to_the_shaders_rounding() {
    let Some(_) = gpu_or_skip("bake_on_the_gpu_writes_the_cpus_shards_up_to_the_shaders_rounding") else {
        return;
    };
    let root = shared_meshes();
    let dir = tempfile::tempdir().unwrap();
    let scenes = [
        ("sedan", root.join("kenney-car-kit/obj/sedan.obj")),
        (
            "truck",
            root.join("khronos-CesiumMilkTruck/glTF-Binary/CesiumMilkTruck.glb"),
        ),
        ("bunny", root.join("common-3d-test-models/stanford-bunny.obj")),
    ];
    let list: Vec<(&str, &Path)> = scenes.iter().map(|(n, p)| (*n, p.as_path())).collect();
    let manifest = write_manifest(
        dir.path(),
        "gpu",
        &list,
        r#"{"cameras": {"rig": "sphere", "n_views": 6, "radius": 2.7},
            "intrinsics": {"width": 64, "height": 48, "fov_deg": 50}, "shard_max_rays": 8192}"#,
    );
    let (cpu, gpu_out) = (dir.path().join("cpu"), dir.path().join("gpu"));
    bake_ok(&manifest, Some(&cpu), &["--hits", "bvh"]);
    bake_ok(&manifest, Some(&gpu_out), &["--device", "wgpu"]);
    let mut report = Vec::new();
    for (name, _) in &scenes {
        let (rows, differ, mut a) = compare_shards(&cpu.join(name).join("shards"), &gpu_out.join(name).join("shards"));
        report.push(format!("{name}: {differ} of {rows} rays differ in some tensor"));
        report.push(check(&format!("{name} shard hit_t"), &mut a));
        assert!(rows == 6 * 64 * 48, "{name}: {rows}");
        // A ray whose hits agree to a float gets the same colour, normal and alphas, except where
        // a last-bit difference in t moves a sample across the surface's shell.
        assert!(
            (differ as f64) < 0.01 * rows as f64,
            "{name}: {differ} of {rows} rays differ"
        );
        // The per-view files are written as on the CPU.
        for f in ["color_000.png", "depth_005.exr", "cam_K.txt", "cam_RT_003.txt"] {
            assert!(gpu_out.join(name).join(f).is_file(), "{name}: {f}");
        }
        assert_eq!(
            std::fs::read(cpu.join(name).join("cam_RT_003.txt")).unwrap(),
            std::fs::read(gpu_out.join(name).join("cam_RT_003.txt")).unwrap()
        );
    }
    eprintln!("{}", report.join("\n"));
}

#[test]
fn bake_on_the_gpu_without_an_adapter_says_so_and_writes_nothing() {
    // A backend this build has no adapter for (Metal, on Linux) stands for a machine without a
    // GPU driver, whatever this machine has. Elsewhere there is nothing to check this way.
    if !cfg!(target_os = "linux") {
        return;
    }
    let root = shared_meshes();
    let dir = tempfile::tempdir().unwrap();
    let car = root.join("kenney-car-kit/obj/sedan.obj");
    let manifest = write_manifest(dir.path(), "nogpu", &[("sedan", car.as_path())], "");
    let out = dir.path().join("out");
    let o = bake_in(
        &manifest,
        &out,
        &["--quiet", "--device", "wgpu"],
        &[("WGPU_BACKEND", "metal")],
    );
    let err = stderr(&o);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("bake --device wgpu") && err.contains("no GPU adapter"),
        "{err}"
    );
    assert!(!out.join("sedan").exists(), "{err}");
}

/// A closed, watertight mesh (an octahedron subdivided four times, pushed onto the unit sphere)
/// seen from its centre: every ray through a vertex or an edge's midpoint, where two or more
/// triangles meet, must hit, on the GPU as on the CPU. A fused multiply-add in the driver's
/// edge functions would open gaps exactly there (the shader's `edge`).
#[test]
fn gpu_rays_through_shared_edges_and_vertices_of_a_closed_mesh_all_hit() {
    let Some(g) = gpu_or_skip("gpu_rays_through_shared_edges_and_vertices_of_a_closed_mesh_all_hit") else {
        return;
    };
    use mesh2nerf::geom::Vec3;
    let mut p = vec![Vec3::X, -Vec3::X, Vec3::Y, -Vec3::Y, Vec3::Z, -Vec3::Z];
    let mut tris: Vec<[u32; 3]> = vec![
        [0, 2, 4],
        [2, 1, 4],
        [1, 3, 4],
        [3, 0, 4],
        [2, 0, 5],
        [1, 2, 5],
        [3, 1, 5],
        [0, 3, 5],
    ];
    for _ in 0..4 {
        let mut mid = std::collections::HashMap::new();
        let mut next = Vec::new();
        for t in &tris {
            let m = [0, 1, 2].map(|i| {
                let (a, b) = (t[i].min(t[(i + 1) % 3]), t[i].max(t[(i + 1) % 3]));
                *mid.entry((a, b)).or_insert_with(|| {
                    p.push(((p[a as usize] + p[b as usize]) * 0.5).normalize());
                    p.len() as u32 - 1
                })
            });
            next.extend([
                [t[0], m[0], m[2]],
                [m[0], t[1], m[1]],
                [m[2], m[1], t[2]],
                [m[0], m[1], m[2]],
            ]);
        }
        tris = next;
    }
    let caster = RayCaster::build(&p, &tris, BvhPreset::MediumBuild);
    let mut targets: Vec<Vec3> = p.clone();
    for t in &tris {
        for i in 0..3 {
            targets.push((p[t[i] as usize] + p[t[(i + 1) % 3] as usize]) * 0.5);
        }
    }
    let origins = [Vec3::ZERO, Vec3::new(0.013, -0.021, 0.007)];
    let rays: Vec<[f32; 6]> = origins
        .iter()
        .flat_map(|o| targets.iter().map(move |t| (*o, *t - *o)))
        .map(|(o, d)| [o.x, o.y, o.z, d.x, d.y, d.z])
        .collect();
    let scene = g.upload(&caster).unwrap();
    for k in [1, 4] {
        let h = scene.hits(&rays, k).unwrap();
        let gpu_misses = (0..rays.len()).filter(|&i| h.ray(i).is_empty()).count();
        let cpu_misses = rays
            .iter()
            .filter(|r| {
                let (o, d) = (Vec3::new(r[0], r[1], r[2]), Vec3::new(r[3], r[4], r[5]));
                caster.closest(o, d, f32::INFINITY).is_none()
            })
            .count();
        assert_eq!(
            (gpu_misses, cpu_misses),
            (0, 0),
            "K = {k}: {} rays through edges and vertices",
            rays.len()
        );
    }
}

/// A scene that asks for more hits than the shader keeps fails before anything is built, saying
/// which setting and what to do; the other scenes still bake.
#[test]
fn bake_on_the_gpu_refuses_more_hits_than_the_shader_keeps() {
    if gpu_or_skip("bake_on_the_gpu_refuses_more_hits_than_the_shader_keeps").is_none() {
        return;
    }
    let root = shared_meshes();
    let dir = tempfile::tempdir().unwrap();
    let car = root.join("kenney-car-kit/obj/sedan.obj");
    let m = serde_json::json!({"name": "k", "out": "out",
        "defaults": {"cameras": {"rig": "sphere", "n_views": 2, "radius": 2.7},
                     "intrinsics": {"width": 16, "height": 16, "fov_deg": 50}},
        "scenes": [{"name": "many", "mesh": car, "config": {"max_hits": 17}},
                   {"name": "few", "mesh": car}]});
    let manifest = dir.path().join("k.json");
    std::fs::write(&manifest, m.to_string()).unwrap();
    let out = dir.path().join("out");
    let o = run(&[
        "bake",
        "--manifest",
        manifest.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--device",
        "wgpu",
    ]);
    let text = format!("{}{}", stdout(&o), stderr(&o));
    assert!(!o.status.success(), "{text}");
    assert!(
        text.contains("many") && text.contains("max_hits 17") && text.contains("--device cpu"),
        "{text}"
    );
    assert!(
        !out.join("many").exists() && out.join("few/scene.json").is_file(),
        "{text}"
    );
}
