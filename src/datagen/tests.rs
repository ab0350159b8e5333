//! The generator's tests: determinism, seeds, the meshes it writes read back as written.

use super::cars::*;
use super::geometry::*;
use super::writers::*;
use super::*;
use glam::Vec3;
use serde_json::Value;
use std::collections::BTreeMap;

fn read_tree(dir: &Path, files: &[GeneratedFile]) -> Vec<(String, Vec<u8>)> {
    files
        .iter()
        .map(|f| {
            (
                f.rel_path.clone(),
                std::fs::read(dir.join(&f.rel_path)).expect("generated file is readable"),
            )
        })
        .collect()
}

fn all_meshes(seed: u64) -> Vec<Part> {
    let mut parts: Vec<Part> = (0..6).flat_map(|i| build_car(&car_params(seed, i))).collect();
    parts.extend((0..24).flat_map(|i| build_car(&car_params_varied(seed, i).1)));
    parts.extend([checker_cube(), uv_sphere(), plain_torus()]);
    parts
}

#[test]
fn reruns_are_byte_identical_and_layout_matches() {
    let (a, b) = (
        tempfile::tempdir().expect("tempdir"),
        tempfile::tempdir().expect("tempdir"),
    );
    let spec = DatasetSpec::default();
    let fa = generate(a.path(), &spec).expect("generate a");
    let fb = generate(b.path(), &spec).expect("generate b");
    assert_eq!(fa, fb);
    assert_eq!(read_tree(a.path(), &fa), read_tree(b.path(), &fb));
    let names: Vec<&str> = fa.iter().map(|f| f.rel_path.as_str()).collect();
    let mut sorted = names.clone();
    sorted.sort();
    assert_eq!(names, sorted);
    for want in [
        "cars/car_000.obj",
        "cars/car_000.mtl",
        "cars/car_000_palette.png",
        "cars/car_001.glb",
        "cars/car_002.obj",
        "cars/car_003.glb",
        "primitives/checker_cube.obj",
        "primitives/checker_cube.mtl",
        "primitives/checker_cube.png",
        "primitives/uv_sphere.glb",
        "primitives/plain_torus.obj",
        "primitives/plain_torus.mtl",
    ] {
        assert!(names.contains(&want), "missing {want}");
    }
    assert_eq!(names.len(), 2 * 3 + 2 + 6);
    // No temporaries left behind.
    for dir in ["cars", "primitives"] {
        for e in std::fs::read_dir(a.path().join(dir)).expect("read_dir") {
            let name = e.expect("entry").file_name().to_string_lossy().into_owned();
            assert!(!name.ends_with(".tmp"), "leftover {name}");
        }
    }
    // Rewriting over existing files works (rename replaces).
    assert_eq!(generate(a.path(), &spec).expect("regenerate"), fa);
}

#[test]
fn seeds_and_indices_change_cars() {
    assert_ne!(car_params(1, 0), car_params(2, 0));
    assert_ne!(car_params(1, 0), car_params(1, 1));
    assert_eq!(car_params(7, 3), car_params(7, 3));
    let (a, b) = (
        tempfile::tempdir().expect("tempdir"),
        tempfile::tempdir().expect("tempdir"),
    );
    let spec = |seed| DatasetSpec {
        seed,
        n_cars: 1,
        family: Family::Default,
    };
    generate(a.path(), &spec(1)).expect("seed 1");
    generate(b.path(), &spec(2)).expect("seed 2");
    let read = |d: &Path| std::fs::read(d.join("cars/car_000.obj")).expect("obj");
    assert_ne!(read(a.path()), read(b.path()));
}

#[test]
fn every_mesh_is_closed_outward_and_non_degenerate() {
    for seed in [0, 1, 2024, u64::MAX] {
        for part in all_meshes(seed) {
            let m = &part.mesh;
            let mut directed: BTreeMap<(u32, u32), u32> = BTreeMap::new();
            let mut volume = 0.0f64;
            for face in &m.faces {
                assert!(
                    face.len() == 3 || (face.len() == 4 && m.keep_quads),
                    "{}: bad face size",
                    part.name
                );
                let pts: Vec<Vec3> = face.iter().map(|c| m.positions[c.p as usize]).collect();
                if pts.len() == 4 {
                    let n = (pts[1] - pts[0]).cross(pts[2] - pts[0]).normalize();
                    assert!(n.dot(pts[3] - pts[0]).abs() < 1e-5, "{}: non-planar quad", part.name);
                }
                for k in 1..face.len() - 1 {
                    let (a, b, c) = (pts[0], pts[k], pts[k + 1]);
                    let cross = (b - a).cross(c - a);
                    assert!(cross.length() > 1e-6, "{}: degenerate triangle", part.name);
                    volume += a.as_dvec3().dot(b.as_dvec3().cross(c.as_dvec3())) / 6.0;
                }
                for (i, c) in face.iter().enumerate() {
                    let next = face[(i + 1) % face.len()].p;
                    assert_ne!(c.p, next, "{}: repeated corner", part.name);
                    *directed.entry((c.p, next)).or_default() += 1;
                }
            }
            // Each directed edge once and its twin once: closed, manifold, consistently wound.
            for (&(a, b), &count) in &directed {
                assert_eq!(count, 1, "{}: edge {a}->{b} used {count} times", part.name);
                assert_eq!(directed.get(&(b, a)), Some(&1), "{}: edge {a}-{b} is open", part.name);
            }
            assert!(volume > 1e-5, "{}: inward winding (volume {volume})", part.name);
            let used: std::collections::BTreeSet<u32> = m.faces.iter().flatten().map(|c| c.p).collect();
            assert_eq!(used.len(), m.positions.len(), "{}: unused positions", part.name);
        }
    }
}

#[test]
fn sin_cos_is_accurate() {
    for k in 0..64 {
        let (s, c) = sin_cos_turns(k as f64 / 64.0);
        let a = k as f64 / 64.0 * std::f64::consts::TAU;
        assert!(
            (s as f64 - a.sin()).abs() < 1e-6 && (c as f64 - a.cos()).abs() < 1e-6,
            "k={k}"
        );
    }
}

#[test]
fn glb_files_are_well_formed() {
    let dir = tempfile::tempdir().expect("tempdir");
    let files = generate(dir.path(), &DatasetSpec::default()).expect("generate");
    let mut checked = 0;
    for f in files.iter().filter(|f| f.rel_path.ends_with(".glb")) {
        let bytes = std::fs::read(dir.path().join(&f.rel_path)).expect("glb");
        let word = |at: usize| u32::from_le_bytes(bytes[at..at + 4].try_into().expect("4 bytes"));
        assert_eq!((word(0), word(4), word(8) as usize), (0x46546C67, 2, bytes.len()));
        let json_len = word(12) as usize;
        assert_eq!((json_len % 4, word(16)), (0, 0x4E4F534A));
        let bin_at = 20 + json_len;
        let bin_len = word(bin_at) as usize;
        assert_eq!((bin_len % 4, word(bin_at + 4)), (0, 0x004E4942));
        assert_eq!(bin_at + 8 + bin_len, bytes.len());
        let doc: Value = serde_json::from_slice(&bytes[20..bin_at]).expect("JSON chunk parses");
        assert_eq!(doc["asset"]["version"], "2.0");
        assert!(doc["buffers"][0]["byteLength"].as_u64().expect("byteLength") as usize <= bin_len);
        for view in doc["bufferViews"].as_array().expect("views") {
            let (off, len) = (
                view["byteOffset"].as_u64().expect("offset"),
                view["byteLength"].as_u64().expect("len"),
            );
            assert_eq!(off % 4, 0);
            assert!((off + len) as usize <= bin_len);
        }
        let root = &doc["nodes"][0];
        assert!(root["children"].as_array().expect("children").len() >= 1 && root["scale"].is_array());
        let wrap = if f.rel_path.contains("sphere") {
            REPEAT
        } else {
            CLAMP_TO_EDGE
        };
        assert_eq!(doc["samplers"][0]["wrapS"], wrap);
        // The real loader dependency must accept it too (validation included).
        let gdoc = gltf::Gltf::from_slice(&bytes).expect("gltf crate parses and validates the GLB");
        let blob = gdoc.blob.as_deref().expect("GLB has a BIN chunk");
        let image = gdoc.images().next().expect("one image");
        let gltf::image::Source::View { view, mime_type } = image.source() else {
            panic!("image must live in a bufferView")
        };
        assert_eq!(mime_type, "image/png");
        image::load_from_memory(&blob[view.offset()..view.offset() + view.length()]).expect("embedded PNG decodes");
        for mesh in gdoc.meshes() {
            for prim in mesh.primitives() {
                let reader = prim.reader(|_| Some(blob));
                let n = reader.read_positions().expect("positions").count();
                assert_eq!(reader.read_normals().expect("normals").count(), n);
                assert_eq!(reader.read_tex_coords(0).expect("uvs").into_f32().count(), n);
                assert_eq!(reader.read_indices().expect("indices").into_u32().count() % 3, 0);
            }
        }
        checked += 1;
    }
    assert_eq!(checked, 3);
    // Cars instance one tyre mesh from four nodes.
    let car = std::fs::read(dir.path().join("cars/car_001.glb")).expect("car glb");
    let gdoc = gltf::Gltf::from_slice(&car).expect("parse");
    let tyre_meshes: std::collections::BTreeSet<usize> = gdoc
        .nodes()
        .filter(|n| n.name().is_some_and(|s| s.starts_with("tyre_")))
        .filter_map(|n| n.mesh().map(|m| m.index()))
        .collect();
    assert_eq!(tyre_meshes.len(), 1);
}

#[test]
fn obj_files_have_quads_materials_and_load() {
    let dir = tempfile::tempdir().expect("tempdir");
    generate(dir.path(), &DatasetSpec::default()).expect("generate");
    let text = std::fs::read_to_string(dir.path().join("cars/car_000.obj")).expect("obj");
    assert!(
        text.lines()
            .any(|l| l.starts_with("f ") && l.split_whitespace().count() == 5),
        "no quads"
    );
    assert!(
        text.lines()
            .filter(|l| l.starts_with("usemtl "))
            .map(|l| l.to_string())
            .collect::<std::collections::BTreeSet<_>>()
            .len()
            >= 4
    );
    let torus = std::fs::read_to_string(dir.path().join("primitives/plain_torus.obj")).expect("torus");
    assert!(!torus.lines().any(|l| l.starts_with("vn") || l.starts_with("vt")));
    let opts = tobj::LoadOptions {
        triangulate: true,
        single_index: true,
        ..Default::default()
    };
    let (models, mats) = tobj::load_obj(dir.path().join("cars/car_000.obj"), &opts).expect("obj loads");
    let mats = mats.expect("mtl loads");
    assert_eq!(mats.len(), CAR_MATERIALS.len());
    assert!(mats
        .iter()
        .all(|m| m.diffuse_texture.as_deref() == Some("car_000_palette.png")));
    assert!(models.len() >= 5);
    let (cube, _) = tobj::load_obj(dir.path().join("primitives/checker_cube.obj"), &opts).expect("cube loads");
    assert_eq!(cube[0].mesh.positions.len(), 24 * 3);
    let png = image::open(dir.path().join("cars/car_000_palette.png")).expect("palette decodes");
    assert_eq!(
        (png.width(), png.height(), png.color()),
        (64, 64, image::ColorType::Rgb8)
    );
}

#[test]
fn the_varied_family_is_a_category_within_its_constraints() {
    let cars: Vec<(usize, CarParams)> = (0..80).map(|i| car_params_varied(7, i)).collect();
    // Every style appears in 80 cars, and so do stripes and plain tops.
    for (k, name) in STYLES.iter().enumerate() {
        assert!(cars.iter().filter(|(s, _)| *s == k).count() >= 5, "{name}");
    }
    let striped = cars.iter().filter(|(_, p)| p.stripe.is_some()).count();
    assert!((10..60).contains(&striped), "{striped} striped");
    // Proportions spread well beyond the default family's ranges.
    let spread = |f: &dyn Fn(&CarParams) -> f32| {
        let v: Vec<f32> = cars.iter().map(|(_, p)| f(p)).collect();
        v.iter().cloned().fold(f32::MIN, f32::max) - v.iter().cloned().fold(f32::MAX, f32::min)
    };
    assert!(spread(&|p| p.length) > 1.2, "lengths");
    assert!(spread(&|p| p.body_height) > 0.35, "body heights");
    assert!(spread(&|p| p.cabin_height) > 0.45, "cabin heights");
    assert!(spread(&|p| p.cabin_length / p.length) > 0.3, "cabin shares");
    let paints: std::collections::BTreeSet<[u8; 3]> = cars.iter().map(|(_, p)| p.colours[0]).collect();
    assert!(paints.len() > 40, "{} body colours", paints.len());
    for (i, (_, p)) in cars.iter().enumerate() {
        // The cabin on the body's flat top, its roof longer than 0.3 m.
        let (hl, z0, z1) = (
            p.length / 2.0,
            p.cabin_shift - p.cabin_length / 2.0,
            p.cabin_shift + p.cabin_length / 2.0,
        );
        assert!(
            z0 >= -hl + p.trunk.0 && z1 <= hl - p.hood_run,
            "car {i}: cabin off the flat top"
        );
        assert!(
            p.cabin_length - p.windshield_run - p.rear_run >= 0.3 - 1e-5,
            "car {i}: roof too short"
        );
        assert!(
            p.front_overhang > p.wheel_radius && p.rear_overhang > p.wheel_radius,
            "car {i}: wheels outside"
        );
    }
    // The same seed, the same cars; the default family is another stream.
    assert_eq!(car_params_varied(7, 3), car_params_varied(7, 3));
    assert_ne!(car_params_varied(7, 3).1, car_params(7, 3));
    // The files name their family; the default family's stay as they were (datasets.lock pins
    // their hashes, checked by make test).
    let spec = DatasetSpec {
        seed: 7,
        n_cars: 2,
        family: Family::Varied,
    };
    let files = dataset_files(Path::new("out"), &spec).expect("varied dataset");
    let obj = &files
        .iter()
        .find(|(n, _)| n == "cars/car_000.obj")
        .expect("car 0 is an OBJ")
        .1;
    let header = String::from_utf8_lossy(&obj[..120]).to_string();
    assert!(header.contains("seed 7 varied "), "{header}");
}
