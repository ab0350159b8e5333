//! Geometry primitives shared by every stage: rays, boxes and rigid transforms.
//!
//! Conventions (DESIGN.md): right-handed world, Y up; cameras in OpenCV axes (x right, y down,
//! z forward). Transforms are named by their spaces, `world_from_camera` maps camera coordinates
//! to world coordinates.

pub use glam::{DMat3, DMat4, DVec3, Mat3, Mat4, Vec2, Vec3, Vec3A, Vec4};

/// A ray with a unit direction; distances `t` are measured along `dir`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ray {
    pub origin: Vec3,
    pub dir: Vec3,
}

impl Ray {
    pub fn at(&self, t: f32) -> Vec3 {
        self.origin + self.dir * t
    }
}

/// Axis-aligned bounding box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    pub min: Vec3,
    pub max: Vec3,
}

impl Aabb {
    /// The empty box: growing it by any point gives that point.
    pub const EMPTY: Aabb = Aabb {
        min: Vec3::splat(f32::INFINITY),
        max: Vec3::splat(f32::NEG_INFINITY),
    };

    /// The cube `[-h, h]^3`.
    pub fn cube(half_extent: f32) -> Aabb {
        Aabb {
            min: Vec3::splat(-half_extent),
            max: Vec3::splat(half_extent),
        }
    }

    pub fn grow(&mut self, p: Vec3) {
        self.min = self.min.min(p);
        self.max = self.max.max(p);
    }

    pub fn is_empty(&self) -> bool {
        self.min.x > self.max.x || self.min.y > self.max.y || self.min.z > self.max.z
    }

    pub fn center(&self) -> Vec3 {
        (self.min + self.max) * 0.5
    }

    pub fn extent(&self) -> Vec3 {
        self.max - self.min
    }

    /// Entry and exit distances of a ray through the box (slab test), or `None` when it misses
    /// or the box lies behind the origin. `t_enter` is clamped to 0 for an origin inside.
    pub fn intersect(&self, ray: &Ray) -> Option<(f32, f32)> {
        let inv = ray.dir.recip();
        let t0 = (self.min - ray.origin) * inv;
        let t1 = (self.max - ray.origin) * inv;
        // NaN (0 * inf for an origin on a slab with a parallel ray) must not widen the interval:
        // f32::max/min ignore NaN operands, which is the conservative choice here.
        let t_near = t0.min(t1);
        let t_far = t0.max(t1);
        let t_enter = t_near.x.max(t_near.y).max(t_near.z).max(0.0);
        let t_exit = t_far.x.min(t_far.y).min(t_far.z);
        (t_enter <= t_exit).then_some((t_enter, t_exit))
    }
}

/// A camera pose: `world_from_camera` as a 4x4 rigid transform in OpenCV axes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub world_from_camera: DMat4,
}

impl Pose {
    /// A camera at `eye` looking at `target`, with `up` giving the world's up direction.
    /// OpenCV axes: z forward (towards the target), y down, x right.
    pub fn look_at(eye: DVec3, target: DVec3, up: DVec3) -> Pose {
        let forward = (target - eye).normalize();
        // If the view is parallel to `up`, pick any perpendicular up so the pose stays defined.
        let up = if forward.cross(up).length_squared() < 1e-12 {
            if forward.x.abs() < 0.9 {
                DVec3::X
            } else {
                DVec3::Z
            }
        } else {
            up
        };
        let right = forward.cross(up).normalize();
        let down = forward.cross(right);
        Pose {
            world_from_camera: DMat4::from_cols(
                right.extend(0.0),
                down.extend(0.0),
                forward.extend(0.0),
                eye.extend(1.0),
            ),
        }
    }

    pub fn eye(&self) -> DVec3 {
        self.world_from_camera.w_axis.truncate()
    }

    pub fn camera_from_world(&self) -> DMat4 {
        // Rigid inverse: transpose the rotation, rotate the negated translation.
        let r = DMat3::from_mat4(self.world_from_camera).transpose();
        let t = -(r * self.eye());
        DMat4::from_cols(
            r.x_axis.extend(0.0),
            r.y_axis.extend(0.0),
            r.z_axis.extend(0.0),
            t.extend(1.0),
        )
    }

    /// Rows of the 4x4 `world_from_camera` matrix, as written in files.
    pub fn rows(&self) -> [[f64; 4]; 4] {
        self.world_from_camera.transpose().to_cols_array_2d()
    }

    /// Builds a pose from row-major 4x4 values, checking it is a rigid transform.
    pub fn from_rows(rows: [[f64; 4]; 4]) -> Result<Pose, PoseError> {
        let m = DMat4::from_cols_array_2d(&rows).transpose();
        if !m.is_finite() {
            return Err(PoseError::NonFinite);
        }
        let last = m.row(3);
        if (last - glam::DVec4::new(0.0, 0.0, 0.0, 1.0)).abs().max_element() > 1e-6 {
            return Err(PoseError::LastRow(last.to_array()));
        }
        let r = DMat3::from_mat4(m);
        let err = (r.transpose() * r - DMat3::IDENTITY)
            .to_cols_array()
            .iter()
            .fold(0.0f64, |a, v| a.max(v.abs()));
        if err > 1e-4 || r.determinant() < 0.0 {
            return Err(PoseError::NotRotation(err));
        }
        Ok(Pose { world_from_camera: m })
    }
}

/// Why a matrix is not a camera pose.
#[derive(Debug, thiserror::Error)]
pub enum PoseError {
    #[error("matrix has non-finite entries")]
    NonFinite,
    #[error("last row is {0:?}, expected [0, 0, 0, 1]")]
    LastRow([f64; 4]),
    #[error("rotation part is not a proper rotation (orthonormality error {0:.2e})")]
    NotRotation(f64),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn look_at_points_z_forward_and_y_down() {
        let pose = Pose::look_at(DVec3::new(0.0, 0.0, 3.0), DVec3::ZERO, DVec3::Y);
        let m = pose.world_from_camera;
        assert!((m.z_axis.truncate() - DVec3::new(0.0, 0.0, -1.0)).length() < 1e-12);
        assert!((m.y_axis.truncate() - DVec3::new(0.0, -1.0, 0.0)).length() < 1e-12);
        let inv = pose.camera_from_world() * m;
        assert!(inv.abs_diff_eq(DMat4::IDENTITY, 1e-12));
    }

    #[test]
    fn box_slab_test() {
        let b = Aabb::cube(1.0);
        let r = Ray {
            origin: Vec3::new(0.0, 0.0, -3.0),
            dir: Vec3::Z,
        };
        assert_eq!(b.intersect(&r), Some((2.0, 4.0)));
        let miss = Ray {
            origin: Vec3::new(2.0, 0.0, -3.0),
            dir: Vec3::Z,
        };
        assert_eq!(b.intersect(&miss), None);
        let inside = Ray {
            origin: Vec3::ZERO,
            dir: Vec3::X,
        };
        assert_eq!(b.intersect(&inside), Some((0.0, 1.0)));
    }
}
