//! Procedural default dataset: a seeded family of low-poly cars plus a few textured primitives,
//! written as OBJ+MTL+PNG and as GLB (glTF 2.0 binary) without any asset from outside the repository.
//!
//! Conventions: Y up, right-handed, cars face +Z (so the car's left side is +X), wheels touch y = 0.
//! Every part is a closed mesh wound counter-clockwise seen from outside. UVs are kept in image
//! convention internally (v = 0 is the top row, as in glTF); the OBJ writer flips v on output.
//! Only IEEE basic operations are used on floats (no libm `sin`/`cos`), so output bytes match on
//! every machine.

mod cars;
mod geometry;
#[cfg(test)]
mod tests;
mod writers;

use std::path::{Path, PathBuf};

use cars::*;
use writers::*;

/// Version of the generator; bump when output bytes change.
pub const GENERATOR_VERSION: u32 = 1;

#[derive(Debug, thiserror::Error)]
pub enum DatagenError {
    #[error("cannot write {path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot encode {path}")]
    Encode {
        path: PathBuf,
        #[source]
        source: EncodeError,
    },
    #[error("--n-cars {n} is more than the {most} cars a dataset may have")]
    TooManyCars { n: usize, most: usize },
}

/// One file written by [`generate`].
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct GeneratedFile {
    /// Relative to `out_dir`, with '/' separators.
    pub rel_path: String,
}

/// Which cars: the embedded dataset's family, or the varied one a generator trains on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Family {
    /// One body style in proportions and colours (the embedded dataset; its bytes are pinned).
    #[default]
    Default,
    /// Six body styles (sedan, hatchback, wagon, SUV, van, coupé), twelve paints, two-tone
    /// cabins, window tints, rim finishes and stripes (issue 24's car set).
    Varied,
}

/// What to generate. Car `k` depends only on `(seed, k)` (and the family), so raising `n_cars`
/// keeps earlier cars.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DatasetSpec {
    pub seed: u64,
    pub n_cars: usize,
    pub family: Family,
}

impl DatasetSpec {
    /// The most cars one dataset holds (the embedded dataset has four; 10^8 aborted on allocation).
    pub const MAX_CARS: usize = 10_000;

    /// The spec, if its sizes are ones [`generate`] can write.
    pub fn check(self) -> Result<DatasetSpec, DatagenError> {
        if self.n_cars > Self::MAX_CARS {
            return Err(DatagenError::TooManyCars {
                n: self.n_cars,
                most: Self::MAX_CARS,
            });
        }
        Ok(self)
    }
}

impl Default for DatasetSpec {
    fn default() -> Self {
        Self {
            seed: 2024,
            n_cars: 4,
            family: Family::Default,
        }
    }
}

/// Writes the dataset under out_dir, atomically per file (write to a temporary name in the same
/// folder, then rename). Returns every file written, sorted by rel_path. Output bytes are a pure
/// function of the spec.
pub fn generate(out_dir: &Path, spec: &DatasetSpec) -> Result<Vec<GeneratedFile>, DatagenError> {
    let mut files = dataset_files(out_dir, spec)?;
    files.sort_by(|a, b| a.0.cmp(&b.0));
    let mut written = Vec::with_capacity(files.len());
    for (rel_path, bytes) in files {
        write_if_changed(out_dir, &rel_path, &bytes)?;
        written.push(GeneratedFile { rel_path });
    }
    Ok(written)
}

/// The generated files under `dir` that differ from what [`generate`] writes there (read only,
/// nothing written). A missing file is no difference: the next bake writes it.
pub fn modified_files(dir: &Path, spec: &DatasetSpec) -> Result<Vec<PathBuf>, DatagenError> {
    let mut modified = Vec::new();
    for (rel, bytes) in dataset_files(dir, spec)? {
        let mut path = dir.to_path_buf();
        path.extend(rel.split('/'));
        match crate::fsio::read_regular(&path, crate::fsio::MAX_MESH_BYTES) {
            Ok(on_disk) if on_disk == bytes => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            _ => modified.push(path),
        }
    }
    Ok(modified)
}

/// A scratch copy of the dataset in the system's temporary folder, removed when dropped: for a
/// check that must read the generated files without writing into the dataset's own folder.
pub struct Scratch {
    pub dir: PathBuf,
}

impl Scratch {
    pub fn generate(spec: &DatasetSpec) -> Result<Scratch, DatagenError> {
        let dir = std::env::temp_dir().join(format!("mesh2nerf-datagen-{}-{}", std::process::id(), spec.seed));
        let scratch = Scratch { dir };
        generate(&scratch.dir, spec)?;
        Ok(scratch)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Every output file as (rel_path, bytes), built in memory before anything touches the disk
/// (`out_dir` only names files in messages): what [`generate`] writes, for a check that must
/// not write.
pub fn dataset_files(out_dir: &Path, spec: &DatasetSpec) -> Result<Vec<(String, Vec<u8>)>, DatagenError> {
    let encode_err = |rel: &str, source: EncodeError| DatagenError::Encode {
        path: out_dir.join(rel),
        source,
    };
    let mut files = Vec::new();
    for index in 0..spec.n_cars {
        let (params, family) = match spec.family {
            Family::Default => (car_params(spec.seed, index), String::new()),
            Family::Varied => {
                let (style, p) = car_params_varied(spec.seed, index);
                (p, format!(" varied {}", STYLES[style]))
            }
        };
        let parts = build_car(&params);
        let stem = format!("car_{index:03}");
        let png_rel = format!("cars/{stem}_palette.png");
        let png = encode_png(&palette_image(&params)).map_err(|m| encode_err(&png_rel, m))?;
        if index % 2 == 0 {
            let header = format!(
                "mesh2nerf datagen v{GENERATOR_VERSION} seed {}{family} car {index}",
                spec.seed
            );
            let mtl = mtl_text(
                &header,
                &CAR_MATERIALS.map(|name| (name, [1.0; 3], Some(format!("{stem}_palette.png")))),
            );
            let obj = obj_text(&header, &format!("{stem}.mtl"), &parts, &CAR_MATERIALS);
            files.push((format!("cars/{stem}.obj"), obj.into_bytes()));
            files.push((format!("cars/{stem}.mtl"), mtl.into_bytes()));
            files.push((png_rel, png));
        } else {
            let glb_rel = format!("cars/{stem}.glb");
            let desc = GlbDesc {
                name: &stem,
                parts: &parts,
                materials: &CAR_MATERIALS,
                png: &png,
                wrap: CLAMP_TO_EDGE,
                // Non-identity root so loaders must compose the node hierarchy.
                root_translation: [0.0, 0.1, 0.0],
                root_rotation: [0.0, 0.0, 0.0, 1.0],
                root_scale: [0.5, 0.5, 0.5],
                wide_indices: false,
            };
            files.push((glb_rel.clone(), glb_bytes(&desc).map_err(|m| encode_err(&glb_rel, m))?));
        }
    }

    let header = format!("mesh2nerf datagen v{GENERATOR_VERSION} primitive");
    let cube_png_rel = "primitives/checker_cube.png";
    let cube_png = encode_png(&checker_image()).map_err(|m| encode_err(cube_png_rel, m))?;
    let cube_mtl = [("checker", [1.0; 3], Some("checker_cube.png".to_string()))];
    files.push((
        "primitives/checker_cube.obj".into(),
        obj_text(&header, "checker_cube.mtl", &[checker_cube()], &["checker"]).into_bytes(),
    ));
    files.push((
        "primitives/checker_cube.mtl".into(),
        mtl_text(&header, &cube_mtl).into_bytes(),
    ));
    files.push((cube_png_rel.into(), cube_png));

    let torus_mtl = [("torus", [0.8, 0.45, 0.1], None)];
    files.push((
        "primitives/plain_torus.obj".into(),
        obj_text(&header, "plain_torus.mtl", &[plain_torus()], &["torus"]).into_bytes(),
    ));
    files.push((
        "primitives/plain_torus.mtl".into(),
        mtl_text(&header, &torus_mtl).into_bytes(),
    ));

    let sphere_rel = "primitives/uv_sphere.glb";
    let sphere_png = encode_png(&stripe_image()).map_err(|m| encode_err(sphere_rel, m))?;
    let half_sqrt2 = std::f32::consts::FRAC_1_SQRT_2;
    let desc = GlbDesc {
        name: "uv_sphere",
        parts: &[uv_sphere()],
        materials: &["sphere"],
        png: &sphere_png,
        wrap: REPEAT,
        root_translation: [0.1, 0.0, -0.2],
        root_rotation: [0.0, half_sqrt2, 0.0, half_sqrt2], // 90 degrees about +Y
        root_scale: [0.75, 0.75, 0.75],
        wide_indices: true, // cars use u16 indices, so the sphere exercises u32
    };
    files.push((
        sphere_rel.into(),
        glb_bytes(&desc).map_err(|m| encode_err(sphere_rel, m))?,
    ));
    Ok(files)
}

/// Writes one generated file unless it already holds these bytes: idempotent, so several bake
/// workers sharing one folder may all generate the dataset, and a file that is there is never
/// rewritten under a reader. A changed or missing file is written beside its place under a name
/// of this host and process, then renamed into it (readers see the old file or the new one).
fn write_if_changed(out_dir: &Path, rel_path: &str, bytes: &[u8]) -> Result<(), DatagenError> {
    let mut path = out_dir.to_path_buf();
    path.extend(rel_path.split('/'));
    let err = |path: &Path| {
        let path = path.to_path_buf();
        move |source| DatagenError::Io { path, source }
    };
    match std::fs::symlink_metadata(&path) {
        Ok(m) if m.is_file() && m.len() == bytes.len() as u64 => {
            if crate::fsio::read_regular(&path, bytes.len() as u64 + 1).is_ok_and(|on_disk| on_disk == bytes) {
                return Ok(());
            }
        }
        _ => {}
    }
    let dir = path.parent().expect("a joined relative path has a parent folder");
    std::fs::create_dir_all(dir).map_err(err(dir))?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(
        ".{name}.tmp-{}-{}",
        crate::dataset::store::this_host(),
        std::process::id()
    ));
    let write = || -> std::io::Result<()> {
        use std::io::Write;
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, &path)
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        err(&path)(e)
    })
}
