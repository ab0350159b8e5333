//! A scene's surface samples (`surface.safetensors`): points drawn on the mesh by area, each with
//! its face normal, its shading normal and its albedo (the texture's value times the material's
//! colour), in the normalised frame of the scene's rays. They say where the surface is and what
//! colour it has everywhere, not only where the training rays hit it, so a trainer can supervise
//! density and colour between the rays (`TrainConfig::surface_points`).
//!
//! The file is a safetensors file in the shard format's spirit: four F32 [M, 3] tensors, the
//! data's BLAKE3 in its metadata, and its header's BLAKE3 and its size in `scene.json`; the points
//! are a function of (mesh, `samples.seed`, scene name, index), so a rebake writes the same bytes.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::shard::{self, Dtype, ShardError, ShardReader, Tensor};
use super::DatasetError;

/// The file's name inside a scene folder.
pub const SURFACE_FILE: &str = "surface.safetensors";
/// What the file's metadata says it holds.
const CONTENT: &str = "mesh2nerf-surface-samples/1";
/// The tensors, in file order.
const TENSORS: [&str; 4] = ["point", "face_normal", "normal", "albedo"];

/// What `scene.json` records of the file.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SurfaceRecord {
    pub file: String,
    pub points: usize,
    pub bytes: u64,
    pub data_blake3: String,
    pub header_blake3: String,
}

/// Surface samples, struct of arrays.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SurfaceSamples {
    pub point: Vec<[f32; 3]>,
    /// The unit normal of the triangle the point lies on (counter-clockwise seen from outside):
    /// the direction in which a point leaves the surface fastest.
    pub face_normal: Vec<[f32; 3]>,
    /// The interpolated shading normal, as the bake shades a hit at the point.
    pub normal: Vec<[f32; 3]>,
    pub albedo: Vec<[f32; 3]>,
}

impl SurfaceSamples {
    pub fn len(&self) -> usize {
        self.point.len()
    }

    pub fn is_empty(&self) -> bool {
        self.point.is_empty()
    }

    /// The file's bytes and what its scene record says of it; `format` is the container's
    /// version, the scene's shard format (`shard::FORMAT_VERSION` or `shard::FORMAT_V2`), so that a
    /// format-2 reader of a `shard_format: 2` bake accepts it.
    pub fn encode(&self, format: &str) -> (Vec<u8>, SurfaceRecord) {
        let flat = |v: &[[f32; 3]]| -> Vec<f32> { v.iter().flatten().copied().collect() };
        let m = self.len();
        let tensors: Vec<Tensor> = TENSORS
            .iter()
            .zip([&self.point, &self.face_normal, &self.normal, &self.albedo])
            .map(|(name, v)| Tensor::f32(name, &[m, 3], &flat(v)))
            .collect();
        let metadata = BTreeMap::from([
            ("content".to_string(), CONTENT.to_string()),
            ("format".to_string(), format.to_string()),
        ]);
        let (header, _) = shard::encode_header(&tensors, metadata.clone());
        let (bytes, data_blake3) = shard::encode(&tensors, metadata);
        let record = SurfaceRecord {
            file: SURFACE_FILE.into(),
            points: m,
            bytes: bytes.len() as u64,
            data_blake3,
            header_blake3: blake3::hash(&header).to_hex().to_string(),
        };
        (bytes, record)
    }

    /// Reads and checks the file at `path` against its record: header and data hashes, the four
    /// tensors' dtypes and shapes, the number of points, and that every value is finite.
    pub fn read(path: &Path, record: &SurfaceRecord) -> Result<SurfaceSamples, DatasetError> {
        let corrupt = |message: String| ShardError::Corrupt {
            path: path.to_path_buf(),
            message,
        };
        let mut reader = ShardReader::open(path)?;
        reader.check_hashes(Some(&record.header_blake3), &record.data_blake3)?;
        if reader.metadata.get("content").map(String::as_str) != Some(CONTENT) {
            return Err(corrupt(format!("its metadata does not say it holds {CONTENT}")).into());
        }
        for name in TENSORS {
            let info = reader.info(name)?;
            if info.dtype != Dtype::F32 || info.shape != [record.points, 3] {
                return Err(corrupt(format!(
                    "tensor {name} is {} {:?}; the scene record has F32 [{}, 3]",
                    info.dtype.name(),
                    info.shape,
                    record.points
                ))
                .into());
            }
        }
        reader.verify()?;
        let mut read = |name: &str| -> Result<Vec<[f32; 3]>, DatasetError> {
            let v = reader.read_f32(name)?;
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(corrupt(format!(
                    "tensor {name} holds a value that is not finite (point {})",
                    i / 3
                ))
                .into());
            }
            Ok(v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
        };
        Ok(SurfaceSamples {
            point: read("point")?,
            face_normal: read("face_normal")?,
            normal: read("normal")?,
            albedo: read("albedo")?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn samples() -> SurfaceSamples {
        SurfaceSamples {
            point: vec![[0.1, 0.2, 0.3], [-0.5, 0.0, 0.25]],
            face_normal: vec![[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]],
            normal: vec![[0.0, 0.6, 0.8], [1.0, 0.0, 0.0]],
            albedo: vec![[0.5, 0.25, 1.0], [0.0, 0.0, 0.0]],
        }
    }

    #[test]
    fn surface_samples_round_trip_and_a_changed_byte_is_caught() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(SURFACE_FILE);
        let s = samples();
        let (bytes, record) = s.encode(shard::FORMAT_VERSION);
        assert_eq!(record.points, 2);
        assert_eq!(record.bytes, bytes.len() as u64);
        std::fs::write(&path, &bytes).unwrap();
        assert_eq!(SurfaceSamples::read(&path, &record).unwrap(), s);
        // The same samples encode to the same bytes (a rebake is byte-identical).
        assert_eq!(s.encode(shard::FORMAT_VERSION).0, bytes);

        // A flipped bit in the data, then in the header, then a record of another size.
        let mut bad = bytes.clone();
        *bad.last_mut().unwrap() ^= 1;
        std::fs::write(&path, &bad).unwrap();
        let e = crate::error::chain(&SurfaceSamples::read(&path, &record).unwrap_err());
        assert!(e.contains("surface.safetensors") && e.contains("checksum"), "{e}");
        let mut bad = bytes.clone();
        let at = bad.windows(5).position(|w| w == b"point").unwrap();
        bad[at] = b'q';
        std::fs::write(&path, &bad).unwrap();
        let e = crate::error::chain(&SurfaceSamples::read(&path, &record).unwrap_err());
        assert!(e.contains("header"), "{e}");
        std::fs::write(&path, &bytes).unwrap();
        let wrong = SurfaceRecord {
            points: 3,
            ..record.clone()
        };
        let e = crate::error::chain(&SurfaceSamples::read(&path, &wrong).unwrap_err());
        assert!(e.contains("[3, 3]"), "{e}");
    }

    #[test]
    fn a_non_finite_value_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(SURFACE_FILE);
        let mut s = samples();
        s.albedo[1][2] = f32::NAN;
        let (bytes, record) = s.encode(shard::FORMAT_VERSION);
        std::fs::write(&path, bytes).unwrap();
        let e = crate::error::chain(&SurfaceSamples::read(&path, &record).unwrap_err());
        assert!(e.contains("albedo") && e.contains("point 1"), "{e}");
    }
}
