//! PSNR and SSIM against the values scikit-image computed on the committed images in
//! tests/fixtures/ssim (tests/crosscheck/ssim_reference.py made them), in both settings.

use crate::common::repo;
use mesh2nerf::eval::metrics::{psnr, ssim, Image, SsimSettings};

fn load(name: &str) -> Image {
    let img = image::open(repo().join("tests/fixtures/ssim").join(name))
        .unwrap()
        .to_rgb8();
    let (w, h) = img.dimensions();
    Image::new(
        w as usize,
        h as usize,
        3,
        img.into_raw().into_iter().map(|v| v as f64 / 255.0).collect(),
    )
}

#[test]
fn psnr_and_ssim_match_scikit_image_in_both_settings() {
    let expected: serde_json::Value =
        serde_json::from_slice(&std::fs::read(repo().join("tests/fixtures/ssim/expected.json")).unwrap()).unwrap();
    let cases = expected["cases"].as_object().unwrap();
    assert!(cases.len() >= 10);
    for (name, c) in cases {
        let a = load(c["a"].as_str().unwrap());
        let b = load(c["b"].as_str().unwrap());
        for (key, settings) in [
            ("ssim_uniform7", SsimSettings::Uniform7),
            ("ssim_gaussian11", SsimSettings::Gaussian11),
        ] {
            let want = c[key].as_f64().unwrap();
            let got = ssim(&a, &b, 1.0, settings);
            assert!((got - want).abs() < 1e-9, "{name} {key}: {got} vs scikit-image {want}");
        }
        let want = c["psnr"].as_f64().unwrap();
        let got = psnr(&a, &b, 1.0);
        assert!((got - want).abs() < 1e-9, "{name} psnr: {got} vs {want}");
    }
}
