//! Manifests (JSON under `manifests/`) and `datasets.lock`: serde structs that reject unknown
//! fields, then one `resolve` step that validates them, fills defaults, resolves paths and
//! returns a [`Plan`]; libraries only ever see the plan. Precedence: built-in defaults <
//! manifest `defaults` < a scene's own `config` < command line.

use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::camera::{self, CameraList, Intrinsics};
use crate::fsio::References;
use crate::geom::Pose;
use crate::mesh::{NormalSource, Normalisation};
use crate::raycast::BvhPreset;
use crate::shade::{PhongLight, Shading, TextureSampling};
use crate::supervision::{AlphaMode, Schedule};

/// The environment variable that names the data root of external datasets, unless the manifest
/// names another.
pub const DATA_ROOT_ENV: &str = "MESH2NERF_DATA_ROOT";

#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    #[error("{path}: cannot read: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{path}: {field}: {message}")]
    Invalid {
        path: PathBuf,
        field: String,
        message: String,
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
    pub max_hits: u32,
    pub bound: f32,
    pub layouts: Vec<Layout>,
    pub shard_max_rays: usize,
    pub color_dtype: FloatDtype,
    pub bvh: BvhPreset,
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

impl Manifest {
    pub fn load(path: &Path) -> Result<Manifest, ManifestError> {
        let text = crate::fsio::read_text(path, crate::fsio::MAX_JSON_BYTES).map_err(|source| ManifestError::Io {
            path: path.into(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|e| ManifestError::Parse {
            path: path.into(),
            message: e.to_string(),
        })
    }
}

/// Loads and resolves a manifest file into a plan.
pub fn resolve_file(path: &Path, cli: &CliOverrides) -> Result<Plan, ManifestError> {
    let manifest = Manifest::load(path)?;
    resolve(&manifest, path, cli)
}

fn invalid(path: &Path, field: impl Into<String>, message: impl Into<String>) -> ManifestError {
    ManifestError::Invalid {
        path: path.into(),
        field: field.into(),
        message: message.into(),
    }
}

/// The built-in defaults: ABO-style sphere of 50 views at radius 2.7, 128², Phong with the ABO
/// light, 32 stratified + 32 shell samples, thickness 0.005, depth-renderer layout.
pub fn builtin_defaults() -> SceneOverrides {
    SceneOverrides {
        normalisation: Some(Normalisation::UnitCube),
        normals: Some(NormalSource::AreaWeighted),
        cameras: Some(CameraSpec::Sphere {
            n_views: 50,
            radius: 2.7,
        }),
        intrinsics: Some(IntrinsicsSpec {
            width: 128,
            height: 128,
            fov_deg: Some(60.0),
            ..Default::default()
        }),
        shading: Some(ShadingSpec {
            model: ShadingModel::Phong,
            preset: Some(LightPreset::Abo),
            light: None,
            ambient: None,
            diffuse: None,
            specular: None,
            shininess: None,
        }),
        texture_sampling: Some(TextureSampling::AlignCorners),
        background: None,
        samples: Some(SamplesSpec {
            n_strat: Some(32),
            n_shell: Some(32),
            thickness: Some(0.005),
            seed: Some(0),
            alpha: Some(AlphaMode::FirstHit),
            store_sample_t: Some(false),
        }),
        max_hits: Some(4),
        bound: Some(1.0),
        layouts: Some(vec![Layout::DepthRenderer]),
        shard_max_rays: Some(1 << 18),
        color_dtype: Some(FloatDtype::F16),
        bvh: Some(BvhPreset::MediumBuild),
    }
}

/// Fills and checks one scene's configuration. `field` prefixes messages (`scenes[3].config`).
pub fn resolve_config(
    o: &SceneOverrides,
    base_dir: &Path,
    manifest: &Path,
    field: &str,
) -> Result<(SceneConfig, Vec<Pose>, Vec<PathBuf>), ManifestError> {
    let full = builtin_defaults().overlay(o);
    let f = |name: &str| {
        if field.is_empty() {
            name.to_string()
        } else {
            format!("{field}.{name}")
        }
    };
    let cameras = full.cameras.clone().expect("defaults set cameras");
    let mut extra_inputs = Vec::new();
    let (intrinsics, poses) = match &cameras {
        CameraSpec::List { file } => {
            let p = base_dir.join(file);
            let list = load_camera_list(&p).map_err(|m| invalid(manifest, f("cameras.file"), m))?;
            extra_inputs.push(p);
            (
                list.intrinsics(),
                list.poses().map_err(|m| invalid(manifest, f("cameras.file"), m))?,
            )
        }
        rig => {
            let k = resolve_intrinsics(full.intrinsics.as_ref().expect("defaults set intrinsics"))
                .map_err(|m| invalid(manifest, f("intrinsics"), m))?;
            let poses = match *rig {
                CameraSpec::Sphere { n_views, radius } => {
                    check_rig(n_views, radius).map_err(|m| invalid(manifest, f("cameras"), m))?;
                    camera::sphere(n_views, radius)
                }
                CameraSpec::Random { n_views, radius, seed } => {
                    check_rig(n_views, radius).map_err(|m| invalid(manifest, f("cameras"), m))?;
                    camera::random(n_views, radius, seed)
                }
                CameraSpec::SrnSpiral { n_views, radius } => {
                    check_rig(n_views, radius).map_err(|m| invalid(manifest, f("cameras"), m))?;
                    camera::srn_spiral(n_views, radius)
                }
                CameraSpec::Dodecahedron { radius } => {
                    check_rig(20, radius).map_err(|m| invalid(manifest, f("cameras"), m))?;
                    camera::dodecahedron(radius)
                }
                CameraSpec::List { .. } => unreachable!("handled above"),
            };
            camera::check_views(&k, &poses).map_err(|m| invalid(manifest, f("cameras"), m))?;
            (k, poses)
        }
    };
    let shading = resolve_shading(full.shading.as_ref().expect("defaults set shading"))
        .map_err(|m| invalid(manifest, f("shading"), m))?;
    let s = full.samples.clone().expect("defaults set samples");
    let schedule = Schedule {
        n_strat: s.n_strat.expect("default"),
        n_shell: s.n_shell.expect("default"),
        thickness: s.thickness.expect("default"),
        alpha: s.alpha.expect("default"),
    };
    if schedule.n_strat + schedule.n_shell == 0 || schedule.n_samples() > crate::supervision::MAX_SAMPLES {
        return Err(invalid(
            manifest,
            f("samples"),
            "n_strat + n_shell must be between 1 and 4096",
        ));
    }
    if !(schedule.thickness.is_finite() && schedule.thickness > 0.0) {
        return Err(invalid(
            manifest,
            f("samples.thickness"),
            format!("must be positive, got {}", schedule.thickness),
        ));
    }
    let max_hits = full.max_hits.expect("default");
    if !(1..=64).contains(&max_hits) {
        return Err(invalid(
            manifest,
            f("max_hits"),
            format!("must be 1 to 64, got {max_hits}"),
        ));
    }
    let bound = full.bound.expect("default");
    if !(bound.is_finite() && bound > 0.0) {
        return Err(invalid(manifest, f("bound"), "must be positive"));
    }
    let layouts = full.layouts.clone().expect("default");
    let background = match full.background {
        Some(b) if b.iter().all(|c| c.is_finite()) => b,
        Some(_) => return Err(invalid(manifest, f("background"), "must be finite")),
        // The depth renderer's background is black; SRN's white.
        None if layouts == [Layout::Srn] => [1.0; 3],
        None => [0.0; 3],
    };
    // The background is stored as the colour of a miss: it must be finite in the shard's dtype.
    let color_dtype = full.color_dtype.expect("default");
    let largest = match color_dtype {
        FloatDtype::F16 => half::f16::MAX.to_f32(),
        FloatDtype::F32 => f32::MAX,
    };
    if let Some(c) = background.iter().find(|c| !(c.abs() <= largest)) {
        return Err(invalid(
            manifest,
            f("background"),
            format!("{c} does not fit the shard's {color_dtype:?} colours (largest {largest})"),
        ));
    }
    let shard_max_rays = full.shard_max_rays.expect("default");
    if shard_max_rays == 0 {
        return Err(invalid(manifest, f("shard_max_rays"), "must be positive"));
    }
    check_bake_memory(
        &intrinsics,
        poses.len(),
        max_hits,
        &schedule,
        s.store_sample_t.expect("default"),
        shard_max_rays,
    )
    .map_err(|m| invalid(manifest, f("shard_max_rays"), m))?;
    let config = SceneConfig {
        normalisation: full.normalisation.expect("default"),
        normals: full.normals.expect("default"),
        cameras,
        intrinsics,
        shading,
        texture_sampling: full.texture_sampling.expect("default"),
        background,
        schedule,
        sample_seed: s.seed.expect("default"),
        store_sample_t: s.store_sample_t.expect("default"),
        max_hits,
        bound,
        layouts,
        shard_max_rays,
        color_dtype,
        bvh: full.bvh.expect("default"),
    };
    Ok((config, poses, extra_inputs))
}

/// The most memory the bake's buffers for one shard of views may take.
pub const MAX_BAKE_BUFFER_BYTES: u64 = 8 << 30;

/// Refuses a configuration whose shard buffers would not fit [`MAX_BAKE_BUFFER_BYTES`]: a shard's
/// views are traced into memory whole before they are written (origins, directions, pixel,
/// K hits, colour and normal as f32, the alpha bits, and the sample distances when stored).
fn check_bake_memory(
    k: &Intrinsics,
    n_views: usize,
    max_hits: u32,
    schedule: &Schedule,
    store_sample_t: bool,
    shard_max_rays: usize,
) -> Result<(), String> {
    let pixels = k.n_pixels() as u64;
    let samples = schedule.n_samples() as u64;
    let per_ray = 6 * 12 + 4 * max_hits as u64 + samples.div_ceil(8) + if store_sample_t { 4 * samples } else { 0 };
    let views = (shard_max_rays as u64 / pixels.max(1)).clamp(1, n_views.max(1) as u64);
    let bytes = per_ray.saturating_mul(pixels).saturating_mul(views);
    if bytes > MAX_BAKE_BUFFER_BYTES {
        return Err(format!(
            "a shard of {views} views of {}x{} ({per_ray} bytes a ray while baked) takes {} of memory, \
             more than the {} allowed; lower shard_max_rays, the image size, max_hits or the samples",
            k.width,
            k.height,
            crate::fsio::human_bytes(bytes),
            crate::fsio::human_bytes(MAX_BAKE_BUFFER_BYTES)
        ));
    }
    Ok(())
}

fn check_rig(n_views: usize, radius: f64) -> Result<(), String> {
    if n_views == 0 || n_views > camera::MAX_VIEWS {
        return Err(format!("n_views must be 1 to {}, got {n_views}", camera::MAX_VIEWS));
    }
    if !(radius.is_finite() && radius > 0.0) {
        return Err(format!("radius must be positive, got {radius}"));
    }
    Ok(())
}

fn resolve_intrinsics(s: &IntrinsicsSpec) -> Result<Intrinsics, String> {
    let k = match (s.fov_deg, s.fx) {
        (Some(_), Some(_)) => return Err("give either fov_deg or fx/fy/cx/cy, not both".into()),
        (Some(fov), None) => {
            if !(fov > 0.0 && fov < 180.0) {
                return Err(format!("fov_deg must be in (0, 180), got {fov}"));
            }
            Intrinsics::from_fov(s.width, s.height, fov)
        }
        (None, Some(fx)) => Intrinsics {
            width: s.width,
            height: s.height,
            fx,
            fy: s.fy.unwrap_or(fx),
            cx: s.cx.unwrap_or(0.5 * s.width as f64),
            cy: s.cy.unwrap_or(0.5 * s.height as f64),
        },
        (None, None) => return Err("needs fov_deg or fx".into()),
    };
    k.validate()?;
    Ok(k)
}

fn resolve_shading(s: &ShadingSpec) -> Result<Shading, String> {
    match s.model {
        ShadingModel::Unlit => {
            if s.preset.is_some()
                || s.light.is_some()
                || s.ambient.is_some()
                || s.diffuse.is_some()
                || s.specular.is_some()
                || s.shininess.is_some()
            {
                return Err("unlit shading takes no light settings".into());
            }
            Ok(Shading::Unlit)
        }
        ShadingModel::Phong => {
            let mut l = match s.preset.unwrap_or(LightPreset::Abo) {
                LightPreset::Abo => PhongLight::abo(),
                LightPreset::Polyhaven => PhongLight::polyhaven(),
            };
            if let Some(p) = s.light {
                l.position = p;
            }
            if let Some(a) = s.ambient {
                l.ambient = [a; 3];
            }
            if let Some(d) = s.diffuse {
                l.diffuse = [d; 3];
            }
            if let Some(sp) = s.specular {
                l.specular = [sp; 3];
            }
            if let Some(n) = s.shininess {
                l.shininess = n;
            }
            let all = l
                .position
                .iter()
                .chain(&l.ambient)
                .chain(&l.diffuse)
                .chain(&l.specular)
                .chain(std::iter::once(&l.shininess));
            if all.clone().any(|v| !v.is_finite()) {
                return Err("light settings must be finite".into());
            }
            // pow(0, −5) is infinite: a negative exponent lights a surface seen edge-on infinitely.
            if !(l.shininess >= 0.0) {
                return Err(format!("shininess {} must not be negative", l.shininess));
            }
            Ok(Shading::Phong(l))
        }
    }
}

pub fn load_camera_list(path: &Path) -> Result<CameraList, String> {
    let text = crate::fsio::read_text(path, crate::fsio::MAX_JSON_BYTES)
        .map_err(|e| format!("cannot read camera list {}: {e}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| format!("camera list {}: {e}", path.display()))
}

/// Scene names become folder names: letters, digits, `_`, `-`, `.`, not starting with `.`.
pub fn check_scene_name(name: &str) -> Result<(), String> {
    let ok = !name.is_empty()
        && !name.starts_with('.')
        && name.len() <= 200
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'));
    if ok {
        Ok(())
    } else {
        Err(format!(
            "scene name {name:?} must be letters, digits, '_', '-' or '.', and not start with '.'"
        ))
    }
}

/// Resolves `$DATA_ROOT/...` or a path relative to the manifest's folder.
fn resolve_path(raw: &str, base_dir: &Path, data_root: Option<&Path>, env: &str) -> Result<PathBuf, String> {
    match raw.strip_prefix("$DATA_ROOT") {
        Some(rest) => {
            let root = data_root.ok_or_else(|| {
                format!("{raw} uses $DATA_ROOT, but no data root is set: pass --data-root DIR or set {env}")
            })?;
            Ok(root.join(rest.trim_start_matches('/')))
        }
        None => Ok(base_dir.join(raw)),
    }
}

pub fn resolve(m: &Manifest, path: &Path, cli: &CliOverrides) -> Result<Plan, ManifestError> {
    let base_dir = path.parent().unwrap_or(Path::new("")).to_path_buf();
    check_scene_name(&m.name).map_err(|e| invalid(path, "name", e))?;
    let env = m.data_root_env.clone().unwrap_or_else(|| DATA_ROOT_ENV.to_string());
    let data_root = cli
        .data_root
        .clone()
        .or_else(|| std::env::var_os(&env).map(PathBuf::from));
    if let Some(root) = &data_root {
        if !root.is_dir() {
            return Err(invalid(
                path,
                "data root",
                format!("{} is not a folder", root.display()),
            ));
        }
    }
    let out = match (&cli.out, &m.out) {
        (Some(o), _) => o.clone(),
        (None, Some(o)) => base_dir.join(o),
        (None, None) => base_dir.join("..").join("out").join(&m.name),
    };
    let generate = m.generate.as_ref().map(|g| (base_dir.join(&g.dir), g.clone()));
    if let Some(g) = &m.generate {
        crate::datagen::DatasetSpec {
            seed: g.seed,
            n_cars: g.n_cars,
        }
        .check()
        .map_err(|e| invalid(path, "generate.n_cars", e))?;
    }
    let references = match (cli.trust_references, m.references) {
        (true, _) | (_, ReferencesSpec::Trusted) => References::Trusted,
        (_, ReferencesSpec::MeshFolder) => References::MeshFolder,
        (_, ReferencesSpec::DataRoot) => References::Within(data_root.clone().ok_or_else(|| {
            invalid(
                path,
                "references",
                format!("\"data_root\" keeps references inside $DATA_ROOT, but no data root is set: pass --data-root DIR or set {env}"),
            )
        })?),
    };

    let mut entries: Vec<(String, PathBuf, SceneOverrides, String)> = Vec::new();
    for (i, s) in m.scenes.iter().enumerate() {
        let field = format!("scenes[{i}]");
        let mesh = if Path::new(&s.mesh).is_absolute() {
            PathBuf::from(&s.mesh)
        } else {
            resolve_path(&s.mesh, &base_dir, data_root.as_deref(), &env)
                .map_err(|e| invalid(path, format!("{field}.mesh"), e))?
        };
        entries.push((s.name.clone(), mesh, s.config.clone(), field));
    }
    for (i, g) in m.scene_globs.iter().enumerate() {
        let field = format!("scene_globs[{i}]");
        let pattern = resolve_path(&g.pattern, &base_dir, data_root.as_deref(), &env)
            .map_err(|e| invalid(path, format!("{field}.pattern"), e))?;
        let matches = expand_glob(&pattern, g.limit.unwrap_or(usize::MAX))
            .map_err(|e| invalid(path, format!("{field}.pattern"), format!("{}: {e}", pattern.display())))?;
        if matches.is_empty() {
            return Err(invalid(
                path,
                format!("{field}.pattern"),
                format!("{} matches no file", pattern.display()),
            ));
        }
        for (file, captures) in matches {
            let mut name = g.name.clone();
            for (k, c) in captures.iter().enumerate() {
                let key = format!("{{{k}}}");
                if name.contains(&key) {
                    let text = c.to_str().ok_or_else(|| {
                        invalid(
                            path,
                            format!("{field}.name"),
                            format!(
                                "{} matched {c:?}, which is not UTF-8 and cannot name a scene",
                                file.display()
                            ),
                        )
                    })?;
                    name = name.replace(&key, text);
                }
            }
            entries.push((name, file, g.config.clone(), field.clone()));
        }
    }
    if entries.is_empty() {
        return Err(invalid(path, "scenes", "the manifest lists no scenes"));
    }
    let mut seen = BTreeMap::new();
    let mut scenes = Vec::new();
    for (name, mesh, overrides, field) in entries {
        check_scene_name(&name).map_err(|e| invalid(path, format!("{field}.name"), e))?;
        if let Some(prev) = seen.insert(name.clone(), field.clone()) {
            return Err(invalid(
                path,
                format!("{field}.name"),
                format!("scene name {name} is also used by {prev}"),
            ));
        }
        let layered = m.defaults.overlay(&overrides);
        let (config, poses, extra_inputs) = resolve_config(&layered, &base_dir, path, &format!("{field}.config"))?;
        scenes.push(ScenePlan {
            name,
            mesh: normalize_lexically(&mesh),
            config,
            poses,
            extra_inputs,
            references: references.clone(),
        });
    }
    Ok(Plan {
        manifest: path.to_path_buf(),
        name: m.name.clone(),
        out: normalize_lexically(&out),
        generate,
        data_root,
        scenes,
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

/// The most files one `scene_globs` pattern may match.
pub const MAX_GLOB_MATCHES: usize = 10_000_000;

/// Expands `*` within path segments (one star a segment; bytes, so names that are not UTF-8
/// match too): matches sorted by path, with the bytes each star matched. The walk is depth-first
/// in sorted order, so it stops as soon as it has `limit` matches (a trial run over a huge
/// category reads only what it needs), and a folder reached again through a link to itself or
/// to a folder above it is not entered again (a folder of links `lNN -> .` expanded without end).
fn expand_glob(pattern: &Path, limit: usize) -> Result<Vec<(PathBuf, Vec<std::ffi::OsString>)>, String> {
    use std::os::unix::ffi::OsStrExt;
    use std::os::unix::fs::MetadataExt;
    struct Walk<'a> {
        segments: Vec<&'a std::ffi::OsStr>,
        limit: usize,
        out: Vec<(PathBuf, Vec<std::ffi::OsString>)>,
    }
    impl Walk<'_> {
        fn visit(
            &mut self,
            base: PathBuf,
            i: usize,
            caps: &mut Vec<std::ffi::OsString>,
            ancestors: &mut Vec<(u64, u64)>,
        ) -> Result<(), String> {
            if self.out.len() >= self.limit {
                return Ok(());
            }
            let Some(seg) = self.segments.get(i) else {
                if base.is_file() {
                    if self.out.len() >= MAX_GLOB_MATCHES {
                        return Err(format!(
                            "matches more than {MAX_GLOB_MATCHES} files; use `limit` or a narrower pattern"
                        ));
                    }
                    self.out.push((base, caps.clone()));
                }
                return Ok(());
            };
            let bytes = seg.as_bytes();
            let Some(star) = bytes.iter().position(|&b| b == b'*') else {
                return self.visit(base.join(seg), i + 1, caps, ancestors);
            };
            let (pre, post) = (&bytes[..star], &bytes[star + 1..]);
            let dir = if base.as_os_str().is_empty() {
                PathBuf::from(".")
            } else {
                base.clone()
            };
            let Ok(meta) = std::fs::metadata(&dir) else {
                return Ok(());
            };
            let id = (meta.dev(), meta.ino());
            if ancestors.contains(&id) {
                return Ok(()); // a link back to a folder this path already passed through
            }
            let Ok(rd) = std::fs::read_dir(&dir) else {
                return Ok(());
            };
            let mut names: Vec<std::ffi::OsString> = rd.filter_map(|e| e.ok()).map(|e| e.file_name()).collect();
            names.sort();
            ancestors.push(id);
            for n in names {
                let nb = n.as_bytes();
                if nb.len() >= pre.len() + post.len() && nb.starts_with(pre) && nb.ends_with(post) {
                    caps.push(std::ffi::OsStr::from_bytes(&nb[pre.len()..nb.len() - post.len()]).to_os_string());
                    let r = self.visit(base.join(&n), i + 1, caps, ancestors);
                    caps.pop();
                    r?;
                    if self.out.len() >= self.limit {
                        break;
                    }
                }
            }
            ancestors.pop();
            Ok(())
        }
    }
    let mut walk = Walk {
        segments: pattern.components().map(|c| c.as_os_str()).collect(),
        limit,
        out: Vec::new(),
    };
    walk.visit(PathBuf::new(), 0, &mut Vec::new(), &mut Vec::new())?;
    Ok(walk.out)
}

// ---------------------------------------------------------------------------------------------
// datasets.lock

/// `datasets.lock`: every input file of every manifest with its sha256.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Lock {
    pub version: u32,
    /// Keyed by manifest path (relative to the lock's folder), then by file key.
    pub manifests: BTreeMap<String, BTreeMap<String, LockEntry>>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LockEntry {
    pub sha256: String,
    /// For generated files: the generator that made them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub generator: Option<GeneratorStamp>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GeneratorStamp {
    pub name: String,
    pub version: u32,
    pub seed: u64,
}

impl Lock {
    pub fn load(path: &Path) -> Result<Lock, ManifestError> {
        let text = crate::fsio::read_text(path, crate::fsio::MAX_JSON_BYTES).map_err(|source| ManifestError::Io {
            path: path.into(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|e| ManifestError::Parse {
            path: path.into(),
            message: e.to_string(),
        })
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("lock serialises") + "\n"
    }
}

/// The lock key of a file: `$DATA_ROOT/...` for files under the data root, else the path relative
/// to the lock's folder (with `..` where needed, as for `../shared/meshes/...`).
pub fn lock_key(file: &Path, lock_dir: &Path, data_root: Option<&Path>) -> String {
    let abs = |p: &Path| {
        normalize_lexically(
            &std::env::current_dir()
                .map(|d| d.join(p))
                .unwrap_or_else(|_| p.to_path_buf()),
        )
    };
    let file = abs(file);
    if let Some(root) = data_root {
        if let Ok(rest) = file.strip_prefix(abs(root)) {
            return format!("$DATA_ROOT/{}", path_text(rest));
        }
    }
    path_text(&relative_path(&file, &abs(lock_dir)))
}

/// A path as key text that [`text_path`] turns back into the same path: UTF-8 as it is, and
/// each byte that is not UTF-8 as NUL and two hex digits (no path holds a NUL). `display()`
/// replaced such bytes, so a scene in a folder whose name is not UTF-8 re-found none of its
/// inputs and was rebaked on every run.
pub fn path_text(p: &Path) -> String {
    use std::os::unix::ffi::OsStrExt;
    let mut out = String::new();
    for chunk in p.as_os_str().as_bytes().utf8_chunks() {
        out.push_str(chunk.valid());
        for b in chunk.invalid() {
            out.push_str(&format!("\0{b:02x}"));
        }
    }
    out
}

/// The path that [`path_text`] wrote as `text`.
pub fn text_path(text: &str) -> PathBuf {
    use std::os::unix::ffi::OsStringExt;
    if !text.contains('\0') {
        return PathBuf::from(text);
    }
    let mut bytes = Vec::with_capacity(text.len());
    let mut parts = text.split('\0');
    bytes.extend_from_slice(parts.next().unwrap_or_default().as_bytes());
    for part in parts {
        match part.get(..2).and_then(|h| u8::from_str_radix(h, 16).ok()) {
            Some(b) => {
                bytes.push(b);
                bytes.extend_from_slice(part[2..].as_bytes());
            }
            None => bytes.extend_from_slice(part.as_bytes()),
        }
    }
    PathBuf::from(std::ffi::OsString::from_vec(bytes))
}

fn relative_path(target: &Path, base: &Path) -> PathBuf {
    let t: Vec<_> = target.components().collect();
    let b: Vec<_> = base.components().collect();
    let common = t.iter().zip(&b).take_while(|(x, y)| x == y).count();
    let mut out = PathBuf::new();
    for _ in common..b.len() {
        out.push("..");
    }
    for c in &t[common..] {
        out.push(c);
    }
    out
}

/// Finds `datasets.lock` in the manifest's folder or a parent of it.
pub fn find_lock(manifest: &Path) -> Option<PathBuf> {
    let abs = std::env::current_dir().ok()?.join(manifest);
    let mut dir = abs.parent();
    while let Some(d) = dir {
        let candidate = d.join("datasets.lock");
        if candidate.is_file() {
            return Some(candidate);
        }
        dir = d.parent();
    }
    None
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
    fn lock_keys_are_relative_or_data_root() {
        assert_eq!(
            lock_key(Path::new("/r/a/b.obj"), Path::new("/r/repo"), None),
            "../a/b.obj"
        );
        assert_eq!(
            lock_key(Path::new("/d/x/b.obj"), Path::new("/r"), Some(Path::new("/d"))),
            "$DATA_ROOT/x/b.obj"
        );
        assert_eq!(normalize_lexically(Path::new("a/./b/../c")), PathBuf::from("a/c"));
        assert_eq!(normalize_lexically(Path::new("m/../d/x")), PathBuf::from("d/x"));
        assert_eq!(normalize_lexically(Path::new("../../x")), PathBuf::from("../../x"));
        assert_eq!(normalize_lexically(Path::new("/../x")), PathBuf::from("/x"));
        assert_eq!(normalize_lexically(Path::new(".")), PathBuf::from("."));
        // Keys of paths that are not UTF-8 turn back into the same paths.
        use std::os::unix::ffi::OsStrExt;
        let odd = Path::new(std::ffi::OsStr::from_bytes(b"/d/caf\xe9/x\xff\xfe.obj"));
        let key = lock_key(odd, Path::new("/d"), None);
        assert_eq!(key, "caf\u{0}e9/x\u{0}ff\u{0}fe.obj");
        assert_eq!(
            text_path(&key),
            Path::new(std::ffi::OsStr::from_bytes(b"caf\xe9/x\xff\xfe.obj"))
        );
        assert_eq!(text_path("plain/é.obj"), PathBuf::from("plain/é.obj"));
        assert_eq!(normalize_lexically(Path::new("a/..")), PathBuf::from("."));
    }
}
