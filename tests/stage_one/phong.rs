//! The baker's Phong colours against an independent numpy re-implementation of PyTorch3D's
//! formula on Embree's hits (tests/crosscheck/phong_check.py): the same rays from the shard,
//! shaded twice by unrelated code.

use crate::common::*;

#[test]
fn phong_matches_an_independent_pytorch3d_reimplementation() {
    let meshes = shared_meshes();
    for (name, rel, preset) in [
        ("spot", "spot/spot_triangulated_mtl.obj", "abo"),
        ("sedan", "kenney-car-kit/obj/sedan.obj", "polyhaven"),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let mesh = meshes.join(rel);
        let defaults = format!(
            r#"{{"cameras": {{"rig": "sphere", "n_views": 6, "radius": 2.7}}, "intrinsics": {{"width": 64, "height": 64, "fov_deg": 60}},
                "shading": {{"model": "phong", "preset": "{preset}"}}, "color_dtype": "f32"}}"#
        );
        let m = write_manifest(dir.path(), "m", &[(name, &mesh)], &defaults);
        let o = run(&["bake", "--manifest", m.to_str().unwrap(), "--quiet"]);
        assert!(o.status.success(), "{}", stderr(&o));
        let shard = dir.path().join(format!("out/{name}/shards/shard_0000.safetensors"));
        let r = python_json("phong_check.py", &[mesh.to_str().unwrap(), shard.to_str().unwrap()]);
        eprintln!("{name}: {r}");
        assert!(r["hits"].as_u64().unwrap() > 3000, "{r}");
        // f32 against f64, and Embree's barycentrics against ours, through a 1024² texture.
        assert!(r["p99_abs"].as_f64().unwrap() <= 1e-5, "{name}: {r}");
        assert!(r["max_abs"].as_f64().unwrap() <= 1e-4, "{name}: {r}");
        assert!(
            r["max_color"].as_f64().unwrap() > 1.0,
            "{name}: the highlight should exceed 1 unclamped: {r}"
        );
    }
}
