//! Image metrics: PSNR and SSIM exactly as scikit-image computes them
//! (`skimage.metrics.structural_similarity`, `peak_signal_noise_ratio`), in its two common
//! settings. Reports must name the setting they used ([`SsimSettings::name`]).
//!
//! SSIM (skimage/metrics/_structural_similarity.py): per channel, local means and (co)variances
//! from a separable filter with `reflect` (half-sample symmetric) borders; the SSIM map
//! ((2 μx μy + C1)(2 σxy + C2)) / ((μx² + μy² + C1)(σx² + σy² + C2)), C1 = (0.01 R)², C2 = (0.03 R)²,
//! averaged over the map with (win − 1)/2 pixels cropped from every border, then over channels.
//! LPIPS needs network weights that cannot be fetched here: it is not computed, and no
//! substitute is reported under its name.

/// The two settings papers use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SsimSettings {
    /// scikit-image's defaults, as SSDNeRF evaluates: 7×7 uniform window, sample covariance.
    Uniform7,
    /// The Gaussian setting of most NeRF papers: σ = 1.5 (11 taps, truncate 3.5), population
    /// covariance (`gaussian_weights=True, sigma=1.5, use_sample_covariance=False`).
    Gaussian11,
}

impl SsimSettings {
    pub fn name(self) -> &'static str {
        match self {
            SsimSettings::Uniform7 => "ssim(uniform 7x7, sample covariance; skimage defaults)",
            SsimSettings::Gaussian11 => {
                "ssim(gaussian sigma 1.5, 11x11; skimage gaussian_weights=True, use_sample_covariance=False)"
            }
        }
    }

    fn kernel(self) -> Vec<f64> {
        match self {
            SsimSettings::Uniform7 => vec![1.0 / 7.0; 7],
            SsimSettings::Gaussian11 => {
                // scipy.ndimage.gaussian_filter1d: radius = int(truncate · σ + 0.5) = 5.
                let sigma: f64 = 1.5;
                let w: Vec<f64> = (-5..=5)
                    .map(|x: i32| (-0.5 / (sigma * sigma) * (x * x) as f64).exp())
                    .collect();
                let sum: f64 = w.iter().sum();
                w.into_iter().map(|v| v / sum).collect()
            }
        }
    }

    fn cov_norm(self) -> f64 {
        match self {
            SsimSettings::Uniform7 => 49.0 / 48.0,
            SsimSettings::Gaussian11 => 1.0,
        }
    }
}

/// An image as planar-free interleaved f64 values in [0, 1] (or any range with `data_range`).
#[derive(Clone, Debug)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    /// Row-major, channels interleaved.
    pub data: Vec<f64>,
}

impl Image {
    pub fn new(width: usize, height: usize, channels: usize, data: Vec<f64>) -> Image {
        assert_eq!(
            data.len(),
            width * height * channels,
            "image data does not match {width}x{height}x{channels}"
        );
        Image {
            width,
            height,
            channels,
            data,
        }
    }

    fn channel(&self, c: usize) -> Vec<f64> {
        self.data.iter().skip(c).step_by(self.channels).copied().collect()
    }
}

/// scipy's `reflect` mode: d c b a | a b c d | d c b a.
fn reflect(mut i: isize, n: isize) -> usize {
    loop {
        if i < 0 {
            i = -i - 1;
        } else if i >= n {
            i = 2 * n - i - 1;
        } else {
            return i as usize;
        }
    }
}

/// Separable correlation with `kernel` along rows then columns (scipy applies axis 0 first; the
/// two orders agree to rounding).
fn filter(src: &[f64], w: usize, h: usize, kernel: &[f64]) -> Vec<f64> {
    let r = (kernel.len() / 2) as isize;
    let mut tmp = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (k, kv) in kernel.iter().enumerate() {
                acc += kv * src[reflect(y as isize + k as isize - r, h as isize) * w + x];
            }
            tmp[y * w + x] = acc;
        }
    }
    let mut out = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (k, kv) in kernel.iter().enumerate() {
                acc += kv * tmp[y * w + reflect(x as isize + k as isize - r, w as isize)];
            }
            out[y * w + x] = acc;
        }
    }
    out
}

/// Mean SSIM over channels, as `structural_similarity(a, b, data_range, channel_axis=-1, ...)`.
pub fn ssim(a: &Image, b: &Image, data_range: f64, settings: SsimSettings) -> f64 {
    assert_eq!(
        (a.width, a.height, a.channels),
        (b.width, b.height, b.channels),
        "SSIM needs images of one size"
    );
    let (w, h) = (a.width, a.height);
    let kernel = settings.kernel();
    let pad = (kernel.len() - 1) / 2;
    assert!(
        w > 2 * pad && h > 2 * pad,
        "image {w}x{h} is smaller than the SSIM window"
    );
    let c1 = (0.01 * data_range).powi(2);
    let c2 = (0.03 * data_range).powi(2);
    let norm = settings.cov_norm();
    let mut total = 0.0;
    for c in 0..a.channels {
        let x = a.channel(c);
        let y = b.channel(c);
        let prod = |p: &[f64], q: &[f64]| p.iter().zip(q).map(|(u, v)| u * v).collect::<Vec<f64>>();
        let ux = filter(&x, w, h, &kernel);
        let uy = filter(&y, w, h, &kernel);
        let uxx = filter(&prod(&x, &x), w, h, &kernel);
        let uyy = filter(&prod(&y, &y), w, h, &kernel);
        let uxy = filter(&prod(&x, &y), w, h, &kernel);
        let mut sum = 0.0;
        for row in pad..h - pad {
            for col in pad..w - pad {
                let i = row * w + col;
                let vx = norm * (uxx[i] - ux[i] * ux[i]);
                let vy = norm * (uyy[i] - uy[i] * uy[i]);
                let vxy = norm * (uxy[i] - ux[i] * uy[i]);
                let num = (2.0 * ux[i] * uy[i] + c1) * (2.0 * vxy + c2);
                let den = (ux[i] * ux[i] + uy[i] * uy[i] + c1) * (vx + vy + c2);
                sum += num / den;
            }
        }
        total += sum / ((w - 2 * pad) * (h - 2 * pad)) as f64;
    }
    total / a.channels as f64
}

/// PSNR in dB: 10·log10(R² / MSE) over every value (skimage `peak_signal_noise_ratio`); +inf for
/// identical images.
pub fn psnr(a: &Image, b: &Image, data_range: f64) -> f64 {
    assert_eq!(a.data.len(), b.data.len(), "PSNR needs images of one size");
    let mse = a.data.iter().zip(&b.data).map(|(x, y)| (x - y) * (x - y)).sum::<f64>() / a.data.len() as f64;
    10.0 * (data_range * data_range / mse).log10()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_images_are_perfect_and_reflection_is_scipys() {
        let img = Image::new(16, 12, 3, (0..16 * 12 * 3).map(|i| (i % 17) as f64 / 17.0).collect());
        for s in [SsimSettings::Uniform7, SsimSettings::Gaussian11] {
            assert!((ssim(&img, &img, 1.0, s) - 1.0).abs() < 1e-12);
        }
        assert!(psnr(&img, &img, 1.0).is_infinite());
        assert_eq!(
            [-3, -2, -1, 0, 3, 4, 5, 6].map(|i| reflect(i, 4)),
            [2, 1, 0, 0, 3, 3, 2, 1]
        );
        let k = SsimSettings::Gaussian11.kernel();
        assert_eq!(k.len(), 11);
        assert!((k.iter().sum::<f64>() - 1.0).abs() < 1e-15);
    }
}
