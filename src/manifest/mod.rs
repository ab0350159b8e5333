//! Manifests (JSON under `manifests/`) and `datasets.lock`: serde structs that reject unknown
//! fields, then one `resolve` step ([`resolve`]) that validates them, fills defaults, resolves
//! paths and returns a [`Plan`]; libraries only ever see the plan. Precedence: built-in defaults
//! < manifest `defaults` < a scene's own `config` < command line. [`lock`] holds everything of
//! `datasets.lock`; [`glob`] expands `scene_globs`.

mod glob;
pub mod lock;
mod resolve;
#[cfg(feature = "learn")]
pub mod train;

use std::path::{Component, Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use lock::{find_lock, lock_key, path_text, text_path, GeneratorStamp, Lock, LockEntry};
pub use resolve::{
    builtin_defaults, is_scene_name, resolve, resolve_config, resolve_file, scene_name_from, MAX_BAKE_BUFFER_BYTES,
};

use crate::camera::Intrinsics;
use crate::fsio::References;
use crate::geom::Pose;
use crate::mesh::{NormalSource, Normalisation};
use crate::raycast::BvhPreset;
use crate::shade::{Shading, TextureSampling};
use crate::supervision::{AlphaMode, Schedule};

/// The environment variable that names the data root of external datasets, unless the manifest
/// names another.
pub const DATA_ROOT_ENV: &str = "MESH2NERF_DATA_ROOT";

#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    #[error("{path}: cannot read")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}")]
    Parse {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: {field}: {message}")]
    Invalid {
        path: PathBuf,
        field: String,
        message: String,
    },
    #[error("{path}: {field}")]
    Camera {
        path: PathBuf,
        field: String,
        #[source]
        source: crate::camera::CameraError,
    },
    #[error("{path}: {field}: {what} uses $DATA_ROOT, but no data root is set: pass --data-root DIR or set {env}")]
    NoDataRoot {
        path: PathBuf,
        field: String,
        what: String,
        env: String,
    },
}

// ---------------------------------------------------------------------------------------------
// What a manifest file says.

#[derive(Clone, Debug, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub name: String,
    #[serde(default)]
    pub description: Option<String>,
    /// Output folder, relative to the manifest's folder (default `../out/<name>`).
    #[serde(default)]
    pub out: Option<String>,
    /// Generate the embedded procedural dataset into this folder before baking.
    #[serde(default)]
    pub generate: Option<GenerateSpec>,
    /// The environment variable holding `$DATA_ROOT` (default `MESH2NERF_DATA_ROOT`).
    #[serde(default)]
    pub data_root_env: Option<String>,
    #[serde(default)]
    pub defaults: SceneOverrides,
    #[serde(default)]
    pub scenes: Vec<SceneEntry>,
    /// Scenes found by a pattern with `*` path segments, e.g. a ShapeNet category.
    #[serde(default)]
    pub scene_globs: Vec<SceneGlob>,
    /// Where the files a mesh names (MTL libraries, textures, glTF buffers) may lie.
    #[serde(default)]
    pub references: ReferencesSpec,
}

/// Where a mesh's references may reach, symbolic links resolved.
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum ReferencesSpec {
    /// Inside the mesh file's folder.
    #[default]
    MeshFolder,
    /// Inside the data root (ShapeNet's models name `../images/...`).
    DataRoot,
    /// Anywhere (trusted data only).
    Trusted,
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GenerateSpec {
    pub dir: String,
    pub seed: u64,
    pub n_cars: usize,
    /// `default` (the embedded dataset's cars) or `varied` (a category, issue 24).
    #[serde(default)]
    pub family: crate::datagen::Family,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SceneEntry {
    pub name: String,
    pub mesh: String,
    #[serde(default)]
    pub config: SceneOverrides,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SceneGlob {
    /// A path whose segments may be `*` (or contain one `*`), e.g.
    /// `$DATA_ROOT/02958343/*/models/model_normalized.obj`.
    pub pattern: String,
    /// Scene name template; `{0}`, `{1}`, … are the texts matched by the stars.
    pub name: String,
    #[serde(default)]
    pub config: SceneOverrides,
    /// Bake at most this many matches (sorted by path), for trial runs.
    #[serde(default)]
    pub limit: Option<usize>,
}

/// Every scene setting, each optional so layers can be merged.
#[derive(Clone, Debug, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SceneOverrides {
    pub normalisation: Option<Normalisation>,
    pub normals: Option<NormalSource>,
    pub cameras: Option<CameraSpec>,
    pub intrinsics: Option<IntrinsicsSpec>,
    pub shading: Option<ShadingSpec>,
    pub texture_sampling: Option<TextureSampling>,
    pub background: Option<[f32; 3]>,
    pub samples: Option<SamplesSpec>,
    pub max_hits: Option<u32>,
    /// Half-extent of the cube that stratified samples span.
    pub bound: Option<f32>,
    pub layouts: Option<Vec<Layout>>,
    pub shard_max_rays: Option<usize>,
    pub color_dtype: Option<FloatDtype>,
    pub bvh: Option<BvhPreset>,
    /// The shard format written: 3 (the default; per-view cameras, per-ray geometry recomputed)
    /// or 2 (per-ray `origins`, `dirs` and `pixel`, for tools that read those tensors).
    pub shard_format: Option<u32>,
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(tag = "rig", rename_all = "snake_case", deny_unknown_fields)]
pub enum CameraSpec {
    Sphere {
        n_views: usize,
        radius: f64,
    },
    Random {
        n_views: usize,
        radius: f64,
        seed: u64,
    },
    SrnSpiral {
        n_views: usize,
        radius: f64,
    },
    Dodecahedron {
        radius: f64,
    },
    /// A camera-list JSON (the `--cameras` format); its intrinsics replace `intrinsics`.
    List {
        file: String,
    },
}

#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct IntrinsicsSpec {
    pub width: u32,
    pub height: u32,
    pub fov_deg: Option<f64>,
    pub fx: Option<f64>,
    pub fy: Option<f64>,
    pub cx: Option<f64>,
    pub cy: Option<f64>,
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ShadingSpec {
    pub model: ShadingModel,
    pub preset: Option<LightPreset>,
    pub light: Option<[f32; 3]>,
    pub ambient: Option<f32>,
    pub diffuse: Option<f32>,
    pub specular: Option<f32>,
    pub shininess: Option<f32>,
}

#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum ShadingModel {
    Phong,
    Unlit,
}

#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum LightPreset {
    Abo,
    Polyhaven,
}

#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SamplesSpec {
    pub n_strat: Option<u32>,
    pub n_shell: Option<u32>,
    pub thickness: Option<f32>,
    pub seed: Option<u64>,
    pub alpha: Option<AlphaMode>,
    /// Also write the sample positions (`sample_t`), for consumers outside the project.
    pub store_sample_t: Option<bool>,
    /// Points drawn on the mesh's surface by area, written to `surface.safetensors` with their
    /// normal and albedo: what a trainer supervises density and colour with away from the
    /// training rays (0: none).
    pub surface: Option<usize>,
}

#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// `color_###.png`, `depth_###.exr`, `cam_RT_###.txt`, `cam_K.txt`.
    DepthRenderer,
    /// `rgb/`, `pose/`, `intrinsics.txt`.
    Srn,
}

#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum FloatDtype {
    F16,
    F32,
}

impl SceneOverrides {
    /// `self` overridden by `top` field by field (samples merge per field).
    pub fn overlay(&self, top: &SceneOverrides) -> SceneOverrides {
        let samples = match (&self.samples, &top.samples) {
            (Some(a), Some(b)) => Some(SamplesSpec {
                n_strat: b.n_strat.or(a.n_strat),
                n_shell: b.n_shell.or(a.n_shell),
                thickness: b.thickness.or(a.thickness),
                seed: b.seed.or(a.seed),
                alpha: b.alpha.or(a.alpha),
                store_sample_t: b.store_sample_t.or(a.store_sample_t),
                surface: b.surface.or(a.surface),
            }),
            (a, b) => b.clone().or(a.clone()),
        };
        SceneOverrides {
            normalisation: top.normalisation.or(self.normalisation),
            normals: top.normals.or(self.normals),
            cameras: top.cameras.clone().or(self.cameras.clone()),
            intrinsics: top.intrinsics.clone().or(self.intrinsics.clone()),
            shading: top.shading.clone().or(self.shading.clone()),
            texture_sampling: top.texture_sampling.or(self.texture_sampling),
            background: top.background.or(self.background),
            samples,
            max_hits: top.max_hits.or(self.max_hits),
            bound: top.bound.or(self.bound),
            layouts: top.layouts.clone().or(self.layouts.clone()),
            shard_max_rays: top.shard_max_rays.or(self.shard_max_rays),
            color_dtype: top.color_dtype.or(self.color_dtype),
            bvh: top.bvh.or(self.bvh),
            shard_format: top.shard_format.or(self.shard_format),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// What the baker gets.

/// A scene's resolved configuration: every field set. Written into `scene.json` and hashed to
/// decide whether a scene is up to date.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SceneConfig {
    pub normalisation: Normalisation,
    pub normals: NormalSource,
    pub cameras: CameraSpec,
    pub intrinsics: Intrinsics,
    pub shading: Shading,
    pub texture_sampling: TextureSampling,
    pub background: [f32; 3],
    pub schedule: Schedule,
    pub sample_seed: u64,
    pub store_sample_t: bool,
    /// Surface samples in `surface.safetensors` (0 in records written before they were baked).
    #[serde(default)]
    pub surface_samples: usize,
    pub max_hits: u32,
    pub bound: f32,
    pub layouts: Vec<Layout>,
    pub shard_max_rays: usize,
    pub color_dtype: FloatDtype,
    pub bvh: BvhPreset,
    /// The shard format's version number (2 in records written before format 3 existed).
    #[serde(default = "shard_format_2")]
    pub shard_format: u32,
}

fn shard_format_2() -> u32 {
    2
}

#[derive(Clone, Debug)]
pub struct ScenePlan {
    pub name: String,
    pub mesh: PathBuf,
    pub config: SceneConfig,
    /// The camera poses (from the rig or the list file).
    pub poses: Vec<Pose>,
    /// Files beyond the mesh's own that the configuration reads (a camera list).
    pub extra_inputs: Vec<PathBuf>,
    /// Where the files the mesh names may lie (not part of the configuration: it changes what
    /// is refused, never what is baked).
    pub references: References,
}

#[derive(Clone, Debug)]
pub struct Plan {
    pub manifest: PathBuf,
    pub name: String,
    pub out: PathBuf,
    pub generate: Option<(PathBuf, GenerateSpec)>,
    pub data_root: Option<PathBuf>,
    pub scenes: Vec<ScenePlan>,
}

/// Command-line settings that take precedence over the manifest.
#[derive(Clone, Debug, Default)]
pub struct CliOverrides {
    pub out: Option<PathBuf>,
    pub data_root: Option<PathBuf>,
    /// `--trust-references`: the mesh's references may lie anywhere.
    pub trust_references: bool,
}

/// Reads the JSON file `path` into a `T` (a manifest, a lock, a training manifest), naming the
/// file in either error.
pub(crate) fn load_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, ManifestError> {
    let text = crate::fsio::read_text(path, crate::fsio::MAX_JSON_BYTES).map_err(|source| ManifestError::Io {
        path: path.into(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|source| ManifestError::Parse {
        path: path.into(),
        source,
    })
}

/// Removes `.` and resolvable `..` components without touching the file system.
pub fn normalize_lexically(p: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir => match out.components().next_back() {
                Some(Component::Normal(_)) => {
                    out.pop();
                }
                Some(Component::RootDir) => {}
                _ => out.push(".."),
            },
            other => out.push(other),
        }
    }
    // `.` and `a/..` name the current folder; an empty path names nothing (`read_dir("")` fails).
    if out.as_os_str().is_empty() {
        out.push(".");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(json: &str) -> Result<Manifest, String> {
        serde_json::from_str::<Manifest>(json).map_err(|e| e.to_string())
    }

    #[test]
    fn unknown_fields_are_rejected_everywhere() {
        assert!(parse(r#"{"name": "a", "scenes": [], "bogus": 1}"#)
            .unwrap_err()
            .contains("unknown field `bogus`"));
        let e = parse(r#"{"name": "a", "defaults": {"samples": {"tickness": 0.1}}}"#).unwrap_err();
        assert!(e.contains("unknown field `tickness`"), "{e}");
        let e =
            parse(r#"{"name": "a", "defaults": {"cameras": {"rig": "sphere", "n_views": 3, "radius": 2, "fov": 1}}}"#)
                .unwrap_err();
        assert!(e.contains("unknown field `fov`"), "{e}");
        let e = parse(r#"{"name": "a", "defaults": {"cameras": {"rig": "orbit"}}}"#).unwrap_err();
        assert!(e.contains("orbit"), "{e}");
    }

    #[test]
    fn layers_override_in_order() {
        let m = parse(
            r#"{"name": "a", "defaults": {"samples": {"n_strat": 8}, "max_hits": 2},
                "scenes": [{"name": "s", "mesh": "m.obj", "config": {"samples": {"n_shell": 4}, "shading": {"model": "unlit"}}}]}"#,
        )
        .unwrap();
        let plan = resolve(&m, Path::new("/tmp/x/manifest.json"), &CliOverrides::default()).unwrap();
        let c = &plan.scenes[0].config;
        assert_eq!((c.schedule.n_strat, c.schedule.n_shell, c.max_hits), (8, 4, 2));
        assert_eq!(c.shading, Shading::Unlit);
        assert_eq!(c.schedule.thickness, 0.005);
        assert_eq!(plan.scenes[0].mesh, PathBuf::from("/tmp/x/m.obj"));
        assert_eq!(plan.out, PathBuf::from("/tmp/out/a"));
    }

    #[test]
    fn invalid_values_name_the_field() {
        let m =
            parse(r#"{"name": "a", "scenes": [{"name": "s", "mesh": "m.obj", "config": {"max_hits": 0}}]}"#).unwrap();
        let e = resolve(&m, Path::new("m.json"), &CliOverrides::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("m.json") && e.contains("scenes[0].config.max_hits"), "{e}");
        let m = parse(r#"{"name": "a", "scenes": [{"name": "../x", "mesh": "m.obj"}]}"#).unwrap();
        assert!(resolve(&m, Path::new("m.json"), &CliOverrides::default())
            .unwrap_err()
            .to_string()
            .contains("scene name"));
        let m = parse(r#"{"name": "a", "data_root_env": "M2N_TEST_UNSET_VAR", "scenes": [{"name": "s", "mesh": "$DATA_ROOT/a.obj"}]}"#).unwrap();
        let e = resolve(&m, Path::new("m.json"), &CliOverrides::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("--data-root") && e.contains("M2N_TEST_UNSET_VAR"), "{e}");
    }

    #[test]
    fn paths_normalise_lexically() {
        assert_eq!(normalize_lexically(Path::new("a/./b/../c")), PathBuf::from("a/c"));
        assert_eq!(normalize_lexically(Path::new("m/../d/x")), PathBuf::from("d/x"));
        assert_eq!(normalize_lexically(Path::new("../../x")), PathBuf::from("../../x"));
        assert_eq!(normalize_lexically(Path::new("/../x")), PathBuf::from("/x"));
        assert_eq!(normalize_lexically(Path::new(".")), PathBuf::from("."));
        assert_eq!(normalize_lexically(Path::new("a/..")), PathBuf::from("."));
    }
}
