//! Mesh supervision away from the training rays: each step draws points from the scene's surface
//! samples ([`crate::dataset::surface`]) and offsets them along their face normal, with the
//! alpha the mesh gives them (1 inside the shell of half-width h, 0 outside) and, inside the
//! shell, the colour the bake's shading gives the surface seen from a camera: by default one
//! anywhere on the sphere of the training cameras' mean distance, since the mesh's shading is
//! known from every direction and few training views leave most directions unsupervised
//! (`surface_views: "training"` keeps to the training cameras).
//!
//! The per-ray losses supervise the field only along the training rays. With dense rays (128²,
//! 50 views) that is everywhere that matters; with sparse ones (64², 48 views) the field between
//! them is free, and the mesh-supervised model came out as a cloud of points along the rays with
//! holes between them. These points cover the surface by area whatever the cameras, with the same
//! ground truth the rays have: the alpha of [`crate::supervision`] (the distance to the surface
//! against h) and the shading of [`crate::shade`].

use crate::dataset::surface::SurfaceSamples;
use crate::field::{sh4, SH_COEFFS};
use crate::geom::Vec3;
use crate::rng::Stream;
use crate::shade::{shade, Shading, Surface};

/// The `view` coordinate of the step's surface-point streams (no view has it).
const SURFACE_POINTS_STREAM: u64 = u64::MAX - 1;
/// Training cameras a point tries before it takes one that sees its front side.
const CAMERA_TRIES: u64 = 4;

/// The surface samples and what shading them needs.
pub(crate) struct SurfacePool {
    pub samples: SurfaceSamples,
    pub shading: Shading,
    pub cameras: Cameras,
    /// Points a step draws (`TrainConfig::surface_points_for` the scene's training hits).
    pub per_step: usize,
}

/// Where the cameras are that surface points are seen from (`TrainConfig::surface_views`).
pub(crate) enum Cameras {
    /// The training views' camera centres.
    Training(Vec<Vec3>),
    /// Anywhere on the sphere of this radius around the origin.
    Sphere(f32),
}

impl Cameras {
    /// Camera `k` (< [`CAMERA_TRIES`]) of the point whose stream is `r`: draw 4 + k picks a
    /// training view; draws 8 + 2k and 9 + 2k a place on the sphere.
    fn draw(&self, r: &Stream, k: u64) -> Vec3 {
        match self {
            Cameras::Training(eyes) => {
                let v = ((r.uniform(4 + k) * eyes.len() as f32) as usize).min(eyes.len() - 1);
                eyes[v]
            }
            // Uniform on the sphere: z uniform in [-1, 1], the azimuth uniform.
            Cameras::Sphere(radius) => {
                let z = 1.0 - 2.0 * r.uniform(8 + 2 * k);
                let phi = std::f32::consts::TAU * r.uniform(9 + 2 * k);
                let rho = (1.0 - z * z).max(0.0).sqrt();
                Vec3::new(rho * phi.cos(), z, rho * phi.sin()) * *radius
            }
        }
    }

    fn is_empty(&self) -> bool {
        matches!(self, Cameras::Training(eyes) if eyes.is_empty())
    }
}

/// One step's surface points and their ground truth, [P] layout.
pub(crate) struct SurfaceInputs {
    pub points: Vec<[f32; 3]>,
    pub sh: Vec<f32>,
    pub gt_alpha: Vec<f32>,
    /// [P, 3] the shaded colour (0 outside the shell).
    pub gt_rgb: Vec<f32>,
    /// 1 where the colour is supervised: inside the shell, with a camera that sees the point.
    pub color_mask: Vec<f32>,
}

impl SurfacePool {
    /// `n` points of the step with seed `seed`: point j takes sample ⌊u₀·M⌋, an offset s along
    /// its face normal (|s| < `h`·(1 − 2⁻¹⁰) with probability ½, else h ≤ |s| < `band`) and a
    /// camera among [`CAMERA_TRIES`] draws of [`Cameras`], the first on the front side of its face (the
    /// last drawn when none is); the colour target is the surface's shading seen from that camera,
    /// and the direction the field is asked for is the camera's ray to the point.
    pub fn draw(&self, n: usize, h: f32, band: f32, seed: u64, scene_key: u64) -> SurfaceInputs {
        let m = self.samples.len();
        let mut out = SurfaceInputs {
            points: Vec::with_capacity(n),
            sh: Vec::with_capacity(n * SH_COEFFS),
            gt_alpha: Vec::with_capacity(n),
            gt_rgb: Vec::with_capacity(3 * n),
            color_mask: Vec::with_capacity(n),
        };
        if m == 0 || self.cameras.is_empty() {
            return out;
        }
        // Inside the shell strictly: a point at |s| = h exactly would be α = 0 on a ray.
        let inner = h * (1.0 - 1.0 / 1024.0);
        let band = band.max(h);
        for j in 0..n {
            let r = Stream::new(seed, scene_key, SURFACE_POINTS_STREAM, j as u64);
            let i = ((r.uniform(0) * m as f32) as usize).min(m - 1);
            let p = Vec3::from_array(self.samples.point[i]);
            let face = Vec3::from_array(self.samples.face_normal[i]);
            let opaque = r.uniform(1) < 0.5;
            let sign = if r.uniform(2) < 0.5 { -1.0 } else { 1.0 };
            let s = if opaque {
                sign * inner * r.uniform(3)
            } else {
                sign * (h + (band - h) * r.uniform(3))
            };
            let q = p + face * s;
            let mut eye = Vec3::ZERO;
            let mut front = false;
            for k in 0..CAMERA_TRIES {
                eye = self.cameras.draw(&r, k);
                if face.dot(eye - p) > 0.0 {
                    front = true;
                    break;
                }
            }
            let dir = (q - eye).normalize_or_zero();
            out.points.push(q.to_array());
            out.sh.extend_from_slice(&sh4(dir.to_array()));
            out.gt_alpha.push(opaque as u8 as f32);
            let rgb = if opaque {
                let surface = Surface {
                    point: p,
                    normal: Vec3::from_array(self.samples.normal[i]),
                    albedo: Vec3::from_array(self.samples.albedo[i]),
                };
                shade(&self.shading, &surface, eye)
            } else {
                Vec3::ZERO
            };
            out.gt_rgb.extend_from_slice(&rgb.to_array());
            // A face that none of the drawn cameras sees from its front side gets its alpha but
            // no colour.
            out.color_mask.push((opaque && front) as u8 as f32);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shade::PhongLight;

    const EYE_ABOVE: Vec3 = Vec3::new(0.5, 0.5, 2.0);

    fn pool() -> SurfacePool {
        // A unit square's worth of samples on z = 0, facing +z, albedo (0.5, 0.25, 1).
        let n = 64;
        let point: Vec<[f32; 3]> = (0..n)
            .map(|i| [(i % 8) as f32 / 8.0, (i / 8) as f32 / 8.0, 0.0])
            .collect();
        SurfacePool {
            samples: SurfaceSamples {
                face_normal: vec![[0.0, 0.0, 1.0]; n],
                normal: vec![[0.0, 0.0, 1.0]; n],
                albedo: vec![[0.5, 0.25, 1.0]; n],
                point,
            },
            shading: Shading::Phong(PhongLight::abo()),
            // One camera above the square and one below it.
            cameras: Cameras::Training(vec![EYE_ABOVE, Vec3::new(0.5, 0.5, -2.0)]),
            per_step: 2000,
        }
    }

    #[test]
    fn surface_points_have_the_shells_alpha_and_the_shaded_colour() {
        let pool = pool();
        let (h, band) = (0.0025, 0.02);
        let inp = pool.draw(2000, h, band, 3, 5);
        assert_eq!(inp.points.len(), 2000);
        assert_eq!(inp.sh.len(), 2000 * SH_COEFFS);
        let mut opaque = 0;
        let mut seen_from_below = 0;
        let mut unseen = 0;
        for j in 0..2000 {
            let z = inp.points[j][2];
            let a = inp.gt_alpha[j];
            // The alpha is the supervision field's: 1 exactly where the distance is below h.
            assert_eq!(a, (z.abs() < h) as u8 as f32, "z {z}");
            assert!(z.abs() < band, "z {z}");
            opaque += a as usize;
            let rgb = &inp.gt_rgb[3 * j..3 * j + 3];
            if a == 1.0 && inp.color_mask[j] == 0.0 {
                // All four camera draws were the one below the square, which sees its back.
                unseen += 1;
            } else if a == 1.0 {
                // Seen from above (the front side): the Phong colour of the sample from there.
                let p = inp.points[j];
                let surface = Surface {
                    point: Vec3::new(p[0], p[1], 0.0),
                    normal: Vec3::Z,
                    albedo: Vec3::new(0.5, 0.25, 1.0),
                };
                let want = shade(&pool.shading, &surface, EYE_ABOVE);
                for k in 0..3 {
                    assert!((rgb[k] - want[k]).abs() < 1e-3, "{rgb:?} vs {want:?}");
                }
                // The direction is the front camera's ray to the point (SH's first order is ∝ −y, z, −x).
                let d = (Vec3::from_array(p) - EYE_ABOVE).normalize();
                let sh = &inp.sh[j * SH_COEFFS..(j + 1) * SH_COEFFS];
                assert!((sh[2] / sh[0] - 0.48860251 * d.z / 0.28209479).abs() < 1e-4);
            } else {
                assert_eq!((rgb, inp.color_mask[j]), (&[0.0f32, 0.0, 0.0][..], 0.0));
            }
            seen_from_below += (inp.points[j][2] < 0.0) as usize;
        }
        // Half in the shell, both sides of the surface offset.
        assert!((900..1100).contains(&opaque), "{opaque}");
        assert!((900..1100).contains(&seen_from_below), "{seen_from_below}");
        // (1/2)^4 of the opaque points draw no front camera.
        assert!((30..100).contains(&unseen), "{unseen}");
        // A step's points are a function of its seed.
        assert_eq!(pool.draw(2000, h, band, 3, 5).points, inp.points);
        assert_ne!(pool.draw(2000, h, band, 4, 5).points, inp.points);
    }

    #[test]
    fn sphere_cameras_lie_on_the_sphere_and_cover_it() {
        let cameras = Cameras::Sphere(2.5);
        let n = 4000;
        let mut mean = Vec3::ZERO;
        let mut above = 0;
        for j in 0..n {
            let r = Stream::new(7, 0, SURFACE_POINTS_STREAM, j);
            let eye = cameras.draw(&r, 0);
            assert!((eye.length() - 2.5).abs() < 1e-4, "{eye:?}");
            // Each of a point's tries is a new place.
            assert_ne!(cameras.draw(&r, 1), eye);
            mean += eye / n as f32;
            above += (eye.z > 0.0) as usize;
        }
        // Uniform on the sphere: centred, and each hemisphere holds half.
        assert!(mean.length() < 0.1, "{mean:?}");
        assert!((1850..2150).contains(&above), "{above}");
    }

    #[test]
    fn sphere_cameras_colour_the_front_side_from_every_direction_above_it() {
        let mut pool = pool();
        pool.cameras = Cameras::Sphere(3.0);
        let (h, band) = (0.0025, 0.02);
        let inp = pool.draw(2000, h, band, 3, 5);
        let (mut coloured, mut opaque) = (0, 0);
        let (mut lo, mut hi) = (Vec3::ZERO, Vec3::ZERO);
        for j in 0..2000 {
            if inp.gt_alpha[j] != 1.0 {
                continue;
            }
            opaque += 1;
            if inp.color_mask[j] == 1.0 {
                coloured += 1;
                // SH's first order gives the direction back: (−y, z, −x) ∝ sh[1..4].
                let sh = &inp.sh[j * SH_COEFFS..(j + 1) * SH_COEFFS];
                let d = Vec3::new(-sh[3], -sh[1], sh[2]) / (0.48860251 / 0.28209479 * sh[0]);
                // Seen from above the square, looking down at it.
                assert!(d.z < 0.0, "{d:?}");
                (lo, hi) = (lo.min(d), hi.max(d));
            }
        }
        // A camera on the upper half of the sphere is found in 4 tries but for (1/2)^4.
        assert!(coloured as f32 > 0.9 * opaque as f32, "{coloured} of {opaque}");
        // The directions spread over the hemisphere, grazing ones included (a training camera
        // would give one direction only).
        assert!(lo.x < -0.8 && lo.y < -0.8 && hi.x > 0.8 && hi.y > 0.8, "{lo:?} {hi:?}");
    }

    #[test]
    fn an_empty_pool_draws_nothing() {
        let mut p = pool();
        p.samples = SurfaceSamples::default();
        assert!(p.draw(10, 0.01, 0.02, 0, 0).points.is_empty());
    }
}
