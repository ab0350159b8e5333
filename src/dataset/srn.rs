//! SRN-layout folders, as SRN's ShapeNet renders ship and SSDNeRF reads them:
//! `intrinsics.txt` (`f cx cy 0.`, `0. 0. 0.`, `1.`, `H W`), `rgb/NNNNNN.png` and
//! `pose/NNNNNN.txt` (the 4×4 cam2world matrix, OpenCV axes).
//!
//! SRN's world is Z up and half the project's scale (its cars fit a bounding-box diagonal of
//! 1, the project's SRN normalisation a diagonal of 2; REFERENCE §5): an SRN pose is the
//! project's rotated by [`srn_from_project`] with its position halved. The bake's SRN layout
//! writes poses so, and this reader maps them back, so that a real SRN folder and a baked one
//! mean the same cameras. Images are read as SSDNeRF reads them (RGB, an alpha channel
//! ignored), 8- or 16-bit.

use std::path::{Path, PathBuf};

use glam::{DMat3, DMat4, DVec4};

use super::files::{read_color_png, FileError};
use super::record::ViewImage;
use crate::camera::{srn_from_project, Intrinsics};
use crate::geom::Pose;

#[derive(Debug, thiserror::Error)]
pub enum SrnError {
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error(transparent)]
    File(#[from] FileError),
}

fn invalid(path: &Path, message: impl Into<String>) -> SrnError {
    SrnError::Invalid {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// The SRN file's rows of a project pose: rotated into SRN's Z-up world, position halved.
pub fn srn_rows_of(pose: &Pose) -> [[f64; 4]; 4] {
    let s = srn_from_project();
    let r = s * DMat3::from_mat4(pose.world_from_camera);
    let t = s * pose.eye() * 0.5;
    let m = DMat4::from_cols(
        r.x_axis.extend(0.0),
        r.y_axis.extend(0.0),
        r.z_axis.extend(0.0),
        DVec4::new(t.x, t.y, t.z, 1.0),
    );
    m.transpose().to_cols_array_2d()
}

/// The project pose of an SRN file's rows (the inverse of [`srn_rows_of`]).
pub fn pose_of_srn_rows(rows: [[f64; 4]; 4], path: &Path) -> Result<Pose, SrnError> {
    let srn = Pose::from_rows(rows).map_err(|e| invalid(path, format!("not a camera pose: {e}")))?;
    let back = srn_from_project().transpose();
    let r = back * DMat3::from_mat4(srn.world_from_camera);
    let t = back * srn.eye() * 2.0;
    Ok(Pose {
        world_from_camera: DMat4::from_cols(
            r.x_axis.extend(0.0),
            r.y_axis.extend(0.0),
            r.z_axis.extend(0.0),
            DVec4::new(t.x, t.y, t.z, 1.0),
        ),
    })
}

/// An SRN-layout folder opened for reading: its intrinsics and the views it has images of.
pub struct SrnFolder {
    pub dir: PathBuf,
    pub intrinsics: Intrinsics,
    /// The view numbers of `rgb/NNNNNN.png`, sorted.
    pub views: Vec<usize>,
}

fn numbers(path: &Path) -> Result<Vec<f64>, SrnError> {
    let text = crate::fsio::read_text(path, 1 << 20).map_err(|source| FileError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    text.split_whitespace()
        .map(|w| {
            w.parse::<f64>()
                .map_err(|_| invalid(path, format!("{w:?} is not a number")))
        })
        .collect()
}

impl SrnFolder {
    pub fn open(dir: &Path) -> Result<SrnFolder, SrnError> {
        let ip = dir.join("intrinsics.txt");
        let v = numbers(&ip)?;
        // f cx cy 0. / 0. 0. 0. / 1. / H W
        if v.len() != 10 {
            return Err(invalid(
                &ip,
                format!("{} numbers; SRN's intrinsics.txt has 10", v.len()),
            ));
        }
        let (f, cx, cy, h, w) = (v[0], v[1], v[2], v[8], v[9]);
        if !(h >= 1.0 && w >= 1.0 && h.fract() == 0.0 && w.fract() == 0.0 && h <= 65536.0 && w <= 65536.0) {
            return Err(invalid(
                &ip,
                format!("the image size {h} x {w} is not two positive integers"),
            ));
        }
        let intrinsics = Intrinsics {
            width: w as u32,
            height: h as u32,
            fx: f,
            fy: f,
            cx,
            cy,
        };
        intrinsics
            .validate()
            .map_err(|e| invalid(&ip, format!("not usable intrinsics: {e}")))?;
        let rgb = dir.join("rgb");
        let rd = std::fs::read_dir(&rgb).map_err(|source| FileError::Io {
            path: rgb.clone(),
            source,
        })?;
        let mut views: Vec<usize> = rd
            .filter_map(|e| {
                let name = e.ok()?.file_name().into_string().ok()?;
                name.strip_suffix(".png")?.parse().ok()
            })
            .collect();
        views.sort_unstable();
        if views.is_empty() {
            return Err(invalid(&rgb, "no NNNNNN.png images"));
        }
        Ok(SrnFolder {
            dir: dir.to_path_buf(),
            intrinsics,
            views,
        })
    }

    /// View `v`'s camera in the project's world.
    pub fn pose(&self, v: usize) -> Result<Pose, SrnError> {
        let p = self.dir.join(format!("pose/{v:06}.txt"));
        let n = numbers(&p)?;
        if n.len() != 16 {
            return Err(invalid(
                &p,
                format!("{} numbers; a pose has 16 (a 4x4 matrix)", n.len()),
            ));
        }
        let mut rows = [[0.0; 4]; 4];
        for (i, x) in n.iter().enumerate() {
            rows[i / 4][i % 4] = *x;
        }
        pose_of_srn_rows(rows, &p)
    }

    /// View `v`'s image (RGB in [0, 1]), checked against the intrinsics' size.
    pub fn image(&self, v: usize) -> Result<ViewImage, SrnError> {
        let p = self.dir.join(format!("rgb/{v:06}.png"));
        let img = read_color_png(&p)?;
        if (img.width, img.height) != (self.intrinsics.width, self.intrinsics.height) {
            return Err(invalid(
                &p,
                format!(
                    "the image is {}x{}, intrinsics.txt says {}x{}",
                    img.width, img.height, self.intrinsics.width, self.intrinsics.height
                ),
            ));
        }
        Ok(img)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn srn_rows_map_back_to_the_same_pose() {
        let pose = Pose::look_at(glam::DVec3::new(0.7, 1.9, -1.6), glam::DVec3::ZERO, glam::DVec3::Y);
        let rows = srn_rows_of(&pose);
        // Z up, half the distance.
        let srn_eye = glam::DVec3::new(rows[0][3], rows[1][3], rows[2][3]);
        assert!((srn_eye.length() - 0.5 * pose.eye().length()).abs() < 1e-12);
        assert!((srn_eye.z - 0.5 * 1.9).abs() < 1e-12, "project y is SRN z");
        let back = pose_of_srn_rows(rows, Path::new("p.txt")).unwrap();
        let d = (back.world_from_camera - pose.world_from_camera).to_cols_array();
        let d: Vec<f64> = d.iter().map(|x| x.abs()).collect();
        assert!(d.iter().all(|x| *x < 1e-12), "{d:?}");
    }
}
