//! The baker against Blender 5.0.1 renders committed in `tests/fixtures/blender/` (made by
//! `make fixtures`; see the README there). Blender is not needed to run this test.
//!
//! Per fixture (8 views at 96²): hit/miss masks, planar depth (Blender's Depth pass is planar;
//! the baker's depth EXR holds ray distance, converted here with each pixel's ray direction), and
//! the baker's unlit colour (texel × base colour, Blender's texture convention) against Blender's
//! Diffuse Color pass.

use std::path::Path;

use crate::common::*;
use mesh2nerf::camera::CameraList;
use mesh2nerf::dataset::files::{read_depth_exr, read_exr_channels};

fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

struct Stats {
    mask_agreement: f64,
    depth_median: f64,
    depth_p99: f64,
    color_mean: f64,
    color_p99: f64,
}

fn compare(fixture: &Path) -> Stats {
    let meta: serde_json::Value = serde_json::from_slice(&std::fs::read(fixture.join("meta.json")).unwrap()).unwrap();
    let mesh = repo().join(meta["mesh"].as_str().unwrap());
    let cams_path = fixture.join("cameras.json");
    let cams: CameraList = serde_json::from_slice(&std::fs::read(&cams_path).unwrap()).unwrap();
    let k = cams.intrinsics();
    let out = tempfile::tempdir().unwrap();
    let o = run(&[
        "bake",
        "--mesh",
        mesh.to_str().unwrap(),
        "--cameras",
        cams_path.to_str().unwrap(),
        "--out",
        out.path().to_str().unwrap(),
        "--shading",
        "unlit",
        "--texture-sampling",
        "pixel-centers",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}: {}", fixture.display(), stderr(&o));
    // The one scene folder (the scenes' lock folder, `.mesh2nerf-locks`, sits beside it).
    let scene = std::fs::read_dir(out.path())
        .unwrap()
        .flatten()
        .find(|e| !e.file_name().to_string_lossy().starts_with('.'))
        .unwrap()
        .path();
    let (mut agree, mut total) = (0usize, 0usize);
    let (mut depth_err, mut color_err) = (Vec::new(), Vec::new());
    for v in 0..cams.cam2world_opencv.len() {
        let (w, h, ch) = read_exr_channels(&fixture.join(format!("view_{v:03}.exr"))).unwrap();
        assert_eq!((w as u32, h as u32), (k.width, k.height));
        let z = &ch["ViewLayer.Depth.Z"];
        let diff: Vec<&Vec<f32>> = ["R", "G", "B"]
            .iter()
            .map(|c| &ch[&format!("ViewLayer.Diffuse Color.{c}")])
            .collect();
        let (_, _, t) = read_depth_exr(&scene.join(format!("depth_{v:03}.exr"))).unwrap();
        let png = image::open(scene.join(format!("color_{v:03}.png"))).unwrap().to_rgb16();
        for y in 0..k.height {
            for x in 0..k.width {
                let i = (y * k.width + x) as usize;
                // Blender writes 1e10 for background depth; the baker +inf.
                let hit_b = z[i] < 1e9;
                let hit_m = t[i].is_finite();
                total += 1;
                agree += (hit_b == hit_m) as usize;
                if hit_b && hit_m {
                    let d = mesh2nerf::geom::DVec3::new(
                        (x as f64 + 0.5 - k.cx) / k.fx,
                        (y as f64 + 0.5 - k.cy) / k.fy,
                        1.0,
                    );
                    let planar = t[i] as f64 * d.normalize().z;
                    depth_err.push((planar - z[i] as f64).abs());
                    for c in 0..3 {
                        let ours = png.get_pixel(x, y).0[c] as f64 / 65535.0;
                        color_err.push((ours - diff[c][i].clamp(0.0, 1.0) as f64).abs());
                    }
                }
            }
        }
    }
    let color_mean = color_err.iter().sum::<f64>() / color_err.len().max(1) as f64;
    Stats {
        mask_agreement: agree as f64 / total as f64,
        depth_median: quantile(&mut depth_err, 0.5),
        depth_p99: quantile(&mut depth_err, 0.99),
        color_mean,
        color_p99: quantile(&mut color_err, 0.99),
    }
}

/// Colour tolerances. With JPEGs decoded by libjpeg-turbo (as Blender and PIL do) the texels are
/// identical, so what remains is where the rays land: Blender's single sample may sit up to
/// 0.005 px from the pixel centre, which matters where textures are minified (the chair's fabric
/// is tiled 7x, worst p99 2.8e-3) and at texel-sharp palette edges and material seams; PNG
/// quantisation adds 1.5e-5. Measured worst mean 3.1e-4 (cat statue).
const COLOR_MEAN: f64 = 6e-4;
const COLOR_P99: f64 = 5e-3;

#[test]
fn the_baker_matches_blender_depth_masks_and_albedo() {
    let root = repo().join("tests/fixtures/blender");
    let mut names: Vec<_> = std::fs::read_dir(&root)
        .unwrap()
        .flatten()
        .filter(|e| e.path().is_dir())
        .map(|e| e.path())
        .collect();
    names.sort();
    assert!(names.len() >= 6, "expected at least 6 fixtures in {}", root.display());
    let mut failures = Vec::new();
    for f in &names {
        let s = compare(f);
        let name = f.file_name().unwrap().to_string_lossy();
        eprintln!(
            "{name}: mask {:.5}%, depth median {:.1e} p99 {:.1e}, colour mean {:.1e} p99 {:.1e}",
            100.0 * s.mask_agreement,
            s.depth_median,
            s.depth_p99,
            s.color_mean,
            s.color_p99
        );
        if s.mask_agreement < 0.999
            || s.depth_median > 5e-5
            || s.depth_p99 > 5e-3
            || s.color_mean > COLOR_MEAN
            || s.color_p99 > COLOR_P99
        {
            failures.push(name.into_owned());
        }
    }
    assert!(failures.is_empty(), "fixtures outside tolerance: {failures:?}");
}
