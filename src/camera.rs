//! Cameras: pinhole intrinsics, pixel rays (OpenCV axes, pixel centres at +0.5) and the rigs
//! the datasets use: Fibonacci sphere, seeded random sphere, the SRN test spiral, the Blender
//! depth renderer's dodecahedron, and explicit camera lists (REFERENCE §5).

use serde::{Deserialize, Serialize};

use crate::geom::{DMat3, DVec3, Pose, Ray, Vec3};
use crate::rng::Stream;

/// Pinhole intrinsics in pixels.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// Square pixels, principal point at the image centre, horizontal field of view in degrees.
    pub fn from_fov(width: u32, height: u32, fov_x_deg: f64) -> Intrinsics {
        let fx = 0.5 * width as f64 / (0.5 * fov_x_deg.to_radians()).tan();
        Intrinsics {
            width,
            height,
            fx,
            fy: fx,
            cx: 0.5 * width as f64,
            cy: 0.5 * height as f64,
        }
    }

    pub fn n_pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Rows of K.
    pub fn k_rows(&self) -> [[f64; 3]; 3] {
        [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]]
    }

    pub fn validate(&self) -> Result<(), CameraError> {
        let (width, height) = (self.width, self.height);
        if width == 0 || height == 0 {
            return Err(CameraError::Empty { width, height });
        }
        // The bake's camera kernel stores pixel coordinates in 16 bits.
        if width > u16::MAX as u32 || height > u16::MAX as u32 {
            return Err(CameraError::TooWide { width, height });
        }
        // A view is traced and written whole: its rays' buffers (about 100 bytes a ray) and its
        // images are held at once, so its pixel count bounds a bake's memory.
        if width as u64 * height as u64 > MAX_VIEW_PIXELS {
            return Err(CameraError::TooManyPixels { width, height });
        }
        if !(self.fx.is_finite() && self.fy.is_finite() && self.fx > 0.0 && self.fy > 0.0) {
            return Err(CameraError::Focal {
                fx: self.fx,
                fy: self.fy,
            });
        }
        if !(self.cx.is_finite() && self.cy.is_finite()) {
            return Err(CameraError::PrincipalPoint);
        }
        Ok(())
    }
}

/// What is wrong with a camera, a camera list or its file.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("image size {width}x{height} is empty")]
    Empty { width: u32, height: u32 },
    #[error("image size {width}x{height} is larger than 65535 pixels a side")]
    TooWide { width: u32, height: u32 },
    #[error("image size {width}x{height} has more than the {MAX_VIEW_PIXELS} pixels (8192 x 8192) a view may have")]
    TooManyPixels { width: u32, height: u32 },
    #[error("focal lengths fx={fx} fy={fy} must be positive")]
    Focal { fx: f64, fy: f64 },
    #[error("principal point is not finite")]
    PrincipalPoint,
    #[error("view {view}: the camera centre {eye:?} is not finite as a 32-bit float")]
    Centre { view: usize, eye: [f64; 3] },
    #[error(
        "view {view}: the ray through pixel ({x}, {y}) has direction {dir:?}; check fx, fy ({fx}, {fy}) \
         and the camera matrix"
    )]
    Direction {
        view: usize,
        x: u32,
        y: u32,
        dir: [f32; 3],
        fx: f64,
        fy: f64,
    },
    #[error("cam2world_opencv is empty")]
    NoCameras,
    #[error("{0} cameras, more than the {MAX_VIEWS} a list may have")]
    TooManyCameras(usize),
    #[error("cam2world_opencv[{index}]")]
    Pose {
        index: usize,
        #[source]
        source: crate::geom::PoseError,
    },
    #[error("cannot read camera list {path}")]
    Read {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("camera list {path}")]
    Parse {
        path: std::path::PathBuf,
        #[source]
        source: serde_json::Error,
    },
}

/// The most pixels one view may have (8192²).
pub const MAX_VIEW_PIXELS: u64 = 1 << 26;
/// The most views a rig or a camera list may have.
pub const MAX_VIEWS: usize = 100_000;

/// Checks that every view's rays are finite in the f32 they are stored in: the camera centre, and
/// the directions through the four corner pixels (a direction is linear in the pixel before it is
/// normalised, so the corners bound every pixel's). A rig radius of 1e300 or 1e-300, or an fx of
/// 1e-308, wrote infinite origins or NaN directions.
pub fn check_views(k: &Intrinsics, poses: &[Pose]) -> Result<(), CameraError> {
    for (view, pose) in poses.iter().enumerate() {
        let rays = PixelRays::new(k, pose);
        if !rays.origin().is_finite() {
            return Err(CameraError::Centre {
                view,
                eye: pose.eye().to_array(),
            });
        }
        for (x, y) in [(0, 0), (k.width - 1, 0), (0, k.height - 1), (k.width - 1, k.height - 1)] {
            let d = rays.ray(x, y).dir;
            if !(d.is_finite() && d.length() > 0.5) {
                return Err(CameraError::Direction {
                    view,
                    x,
                    y,
                    dir: d.to_array(),
                    fx: k.fx,
                    fy: k.fy,
                });
            }
        }
    }
    Ok(())
}

/// The world-space ray through the centre of pixel (x, y):
/// direction = normalise(R · K⁻¹ · [x + 0.5, y + 0.5, 1]), origin = the camera centre.
#[inline]
pub fn pixel_ray(k: &Intrinsics, pose: &Pose, x: u32, y: u32) -> Ray {
    PixelRays::new(k, pose).ray(x, y)
}

/// [`pixel_ray`] for many pixels of one view, with the per-view work done once.
#[derive(Clone, Copy, Debug)]
pub struct PixelRays {
    k: Intrinsics,
    world_from_camera: DMat3,
    origin: Vec3,
}

impl PixelRays {
    pub fn new(k: &Intrinsics, pose: &Pose) -> PixelRays {
        PixelRays {
            k: *k,
            world_from_camera: DMat3::from_mat4(pose.world_from_camera),
            origin: pose.eye().as_vec3(),
        }
    }

    #[inline]
    pub fn ray(&self, x: u32, y: u32) -> Ray {
        Ray {
            origin: self.origin,
            dir: self.dir_through(self.column(x), self.row(y)),
        }
    }

    /// The camera-space x of pixel column x's centre on the plane z = 1, (x + 0.5 − cx) / fx.
    /// With [`row`](Self::row) and [`dir_through`](Self::dir_through) it gives [`ray`](Self::ray)'s
    /// direction to the bit, for callers that make a row's rays without a division per pixel.
    #[inline]
    pub fn column(&self, x: u32) -> f64 {
        (x as f64 + 0.5 - self.k.cx) / self.k.fx
    }

    /// The camera-space y of pixel row y's centre on the plane z = 1, (y + 0.5 − cy) / fy.
    #[inline]
    pub fn row(&self, y: u32) -> f64 {
        (y as f64 + 0.5 - self.k.cy) / self.k.fy
    }

    /// The world-space unit direction through the camera-space point (u, v, 1).
    #[inline]
    pub fn dir_through(&self, u: f64, v: f64) -> Vec3 {
        (self.world_from_camera * DVec3::new(u, v, 1.0)).normalize().as_vec3()
    }

    /// The rays' common origin, the camera centre.
    #[inline]
    pub fn origin(&self) -> Vec3 {
        self.origin
    }
}

/// Cameras on a Fibonacci lattice of the sphere of `radius`, looking at the origin, Y up.
pub fn sphere(n: usize, radius: f64) -> Vec<Pose> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let y = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let r = (1.0 - y * y).sqrt();
            let phi = golden * i as f64;
            let eye = DVec3::new(r * phi.cos(), y, r * phi.sin()) * radius;
            Pose::look_at(eye, DVec3::ZERO, DVec3::Y)
        })
        .collect()
}

/// Cameras uniform on the sphere of `radius` (seeded; view i depends only on seed and i).
pub fn random(n: usize, radius: f64, seed: u64) -> Vec<Pose> {
    (0..n)
        .map(|i| {
            let s = Stream::new(seed, 0x7261_6e64, i as u64, 0);
            let y = 1.0 - 2.0 * s.uniform_f64(0);
            let phi = std::f64::consts::TAU * s.uniform_f64(1);
            let r = (1.0 - y * y).max(0.0).sqrt();
            let eye = DVec3::new(r * phi.cos(), y, r * phi.sin()) * radius;
            Pose::look_at(eye, DVec3::ZERO, DVec3::Y)
        })
        .collect()
}

/// The SRN world is Z up (Blender's), the project's Y up: SRN (x, y, z) = project (x, −z, y),
/// the mapping Blender's OBJ importer applies to ShapeNet's Y-up files.
pub fn srn_from_project() -> DMat3 {
    DMat3::from_cols(
        DVec3::new(1.0, 0.0, 0.0),
        DVec3::new(0.0, 0.0, 1.0),
        DVec3::new(0.0, -1.0, 0.0),
    )
}

/// The SRN test spiral (as SSDNeRF ships it, `../shared/srn-spiral/`): view i of n at elevation
/// 90°·i/(n−1) and azimuth 0.08 rad·(n−1−i) in SRN's Z-up world, looking at the origin; the last
/// view sits at the pole, where SSDNeRF's files put the camera's x axis along −x. Returned in the
/// project's Y-up world; `radius` in project units (SRN distance × 2 for the SRN normalisation).
pub fn srn_spiral(n: usize, radius: f64) -> Vec<Pose> {
    let project_from_srn = srn_from_project().transpose();
    (0..n)
        .map(|i| {
            let last = (n.max(2) - 1) as f64;
            let el = std::f64::consts::FRAC_PI_2 * i as f64 / last;
            let az = 0.08 * (last - i as f64);
            let eye = DVec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()) * radius;
            let forward = -eye.normalize();
            let right = if forward.cross(DVec3::Z).length() < 1e-9 {
                -DVec3::X
            } else {
                forward.cross(DVec3::Z).normalize()
            };
            let down = forward.cross(right);
            let m = DMat3::from_cols(right, down, forward);
            let r = project_from_srn * m;
            let e = project_from_srn * eye;
            Pose {
                world_from_camera: crate::geom::DMat4::from_cols(
                    r.x_axis.extend(0.0),
                    r.y_axis.extend(0.0),
                    r.z_axis.extend(0.0),
                    e.extend(1.0),
                ),
            }
        })
        .collect()
}

/// The Blender depth renderer's 20 views on the vertices of a regular dodecahedron at distance
/// `radius` (2.078 there), looking at the origin, Y up.
pub fn dodecahedron(radius: f64) -> Vec<Pose> {
    let phi = (1.0 + 5f64.sqrt()) / 2.0;
    let inv = 1.0 / phi;
    let mut v = Vec::with_capacity(20);
    for &x in &[-1.0, 1.0] {
        for &y in &[-1.0, 1.0] {
            for &z in &[-1.0, 1.0] {
                v.push(DVec3::new(x, y, z));
            }
        }
    }
    for &a in &[-1.0, 1.0] {
        for &b in &[-1.0, 1.0] {
            v.push(DVec3::new(0.0, a * inv, b * phi));
            v.push(DVec3::new(a * inv, b * phi, 0.0));
            v.push(DVec3::new(a * phi, 0.0, b * inv));
        }
    }
    v.into_iter()
        .map(|p| Pose::look_at(p.normalize() * radius, DVec3::ZERO, DVec3::Y))
        .collect()
}

/// An explicit camera list, the JSON a Blender script writes:
/// `{"width", "height", "fx", "fy", "cx", "cy", "cam2world_opencv": [[4x4 rows], ...]}`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraList {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub cam2world_opencv: Vec<[[f64; 4]; 4]>,
}

impl CameraList {
    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics {
            width: self.width,
            height: self.height,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
        }
    }

    /// Reads a camera list (the `--cameras` JSON); [`CameraList::poses`] checks it.
    pub fn load(path: &std::path::Path) -> Result<CameraList, CameraError> {
        let text = crate::fsio::read_text(path, crate::fsio::MAX_JSON_BYTES).map_err(|source| CameraError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|source| CameraError::Parse {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Checks the intrinsics, that every matrix is a rigid transform and that every view's rays
    /// are finite ([`check_views`]).
    pub fn poses(&self) -> Result<Vec<Pose>, CameraError> {
        self.intrinsics().validate()?;
        if self.cam2world_opencv.is_empty() {
            return Err(CameraError::NoCameras);
        }
        if self.cam2world_opencv.len() > MAX_VIEWS {
            return Err(CameraError::TooManyCameras(self.cam2world_opencv.len()));
        }
        let poses: Vec<Pose> = self
            .cam2world_opencv
            .iter()
            .enumerate()
            .map(|(index, m)| Pose::from_rows(*m).map_err(|source| CameraError::Pose { index, source }))
            .collect::<Result<_, _>>()?;
        check_views(&self.intrinsics(), &poses)?;
        Ok(poses)
    }

    pub fn from_poses(k: &Intrinsics, poses: &[Pose]) -> CameraList {
        CameraList {
            width: k.width,
            height: k.height,
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            cam2world_opencv: poses.iter().map(Pose::rows).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_image_over_65535_pixels_a_side_is_refused_and_the_limit_itself_is_not() {
        let e = Intrinsics::from_fov(65536, 4, 50.0).validate().unwrap_err().to_string();
        assert!(e.contains("65536x4") && e.contains("65535"), "{e}");
        assert!(Intrinsics::from_fov(4, 65536, 50.0).validate().is_err());
        assert!(Intrinsics::from_fov(65535, 4, 50.0).validate().is_ok());
    }

    #[test]
    fn centre_pixel_looks_forward_and_corners_match_k() {
        let k = Intrinsics::from_fov(4, 4, 90.0);
        let pose = Pose::look_at(DVec3::new(0.0, 0.0, -2.0), DVec3::ZERO, DVec3::Y);
        // Pixel (2, 2)'s centre is at (2.5, 2.5): direction (0.25, 0.25, 1) in the camera.
        let r = pixel_ray(&k, &pose, 2, 2);
        let expected_cam = DVec3::new(0.5 / 2.0, 0.5 / 2.0, 1.0).normalize();
        let expected = (DMat3::from_mat4(pose.world_from_camera) * expected_cam).as_vec3();
        assert!((r.dir - expected).length() < 1e-6);
        // y down in the image is world -Y for this camera.
        assert!(r.dir.y < 0.0 && r.dir.z > 0.0);
    }

    #[test]
    fn rigs_look_at_the_origin_from_the_radius() {
        for poses in [
            sphere(50, 2.7),
            random(50, 2.0, 3),
            dodecahedron(2.078),
            srn_spiral(251, 2.6),
        ] {
            for p in &poses {
                let eye = p.eye();
                let fwd = p.world_from_camera.z_axis.truncate();
                assert!((fwd + eye.normalize()).length() < 1e-9);
                let r = DMat3::from_mat4(p.world_from_camera);
                assert!((r.transpose() * r).abs_diff_eq(DMat3::IDENTITY, 1e-9));
                assert!(r.determinant() > 0.0);
            }
        }
        assert_eq!(dodecahedron(1.0).len(), 20);
    }
}
