//! Resolving a manifest into a [`Plan`]: defaults layered, every value checked (an error names
//! the manifest, the field and what is wrong), paths resolved, scene globs expanded.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::glob::{expand_glob, MAX_GLOB_MATCHES};
use super::*;
use crate::camera::{self, CameraError, CameraList, Intrinsics};
use crate::fsio::References;
use crate::geom::Pose;
use crate::mesh::{NormalSource, Normalisation};
use crate::raycast::BvhPreset;
use crate::shade::{PhongLight, Shading, TextureSampling};
use crate::supervision::{AlphaMode, Schedule};

impl Manifest {
    pub fn load(path: &Path) -> Result<Manifest, ManifestError> {
        super::load_json(path)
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

/// A field of a manifest (its file and its path inside it), for messages.
struct At<'a> {
    path: &'a Path,
    field: String,
}

impl At<'_> {
    fn invalid(&self, message: impl Into<String>) -> ManifestError {
        invalid(self.path, self.field.clone(), message)
    }

    fn no_data_root(&self, what: &str, env: &str) -> ManifestError {
        ManifestError::NoDataRoot {
            path: self.path.to_path_buf(),
            field: self.field.clone(),
            what: what.to_string(),
            env: env.to_string(),
        }
    }

    fn camera(&self, source: CameraError) -> ManifestError {
        ManifestError::Camera {
            path: self.path.to_path_buf(),
            field: self.field.clone(),
            source,
        }
    }
}

/// Surface samples a scene gets by default: 2^16 points, 2.4 MB (about 4% of a default scene's
/// shards), which cover a car's surface with points about 0.01 apart.
pub const DEFAULT_SURFACE_SAMPLES: usize = 1 << 16;
/// The most surface samples a scene may ask for (2^24 points, 600 MB).
pub const MAX_SURFACE_SAMPLES: usize = 1 << 24;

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
            surface: Some(DEFAULT_SURFACE_SAMPLES),
        }),
        max_hits: Some(4),
        bound: Some(1.0),
        layouts: Some(vec![Layout::DepthRenderer]),
        shard_max_rays: Some(1 << 18),
        color_dtype: Some(FloatDtype::F16),
        bvh: Some(BvhPreset::MediumBuild),
        shard_format: Some(3),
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
    let at = |name: &str| At {
        path: manifest,
        field: f(name),
    };
    let cameras = full.cameras.clone().expect("defaults set cameras");
    let mut extra_inputs = Vec::new();
    let (intrinsics, poses) = match &cameras {
        CameraSpec::List { file } => {
            let p = base_dir.join(file);
            let list = CameraList::load(&p).map_err(|e| at("cameras.file").camera(e))?;
            extra_inputs.push(p);
            (
                list.intrinsics(),
                list.poses().map_err(|e| at("cameras.file").camera(e))?,
            )
        }
        rig => {
            let k = resolve_intrinsics(
                full.intrinsics.as_ref().expect("defaults set intrinsics"),
                &at("intrinsics"),
            )?;
            let poses = match *rig {
                CameraSpec::Sphere { n_views, radius } => {
                    check_rig(n_views, radius, &at("cameras"))?;
                    camera::sphere(n_views, radius)
                }
                CameraSpec::Random { n_views, radius, seed } => {
                    check_rig(n_views, radius, &at("cameras"))?;
                    camera::random(n_views, radius, seed)
                }
                CameraSpec::SrnSpiral { n_views, radius } => {
                    check_rig(n_views, radius, &at("cameras"))?;
                    camera::srn_spiral(n_views, radius)
                }
                CameraSpec::Dodecahedron { radius } => {
                    check_rig(20, radius, &at("cameras"))?;
                    camera::dodecahedron(radius)
                }
                CameraSpec::List { .. } => unreachable!("handled above"),
            };
            camera::check_views(&k, &poses).map_err(|e| at("cameras").camera(e))?;
            (k, poses)
        }
    };
    let shading = resolve_shading(full.shading.as_ref().expect("defaults set shading"), &at("shading"))?;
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
    let surface_samples = s.surface.expect("default");
    if surface_samples > MAX_SURFACE_SAMPLES {
        return Err(invalid(
            manifest,
            f("samples.surface"),
            format!("{surface_samples} is more than the {MAX_SURFACE_SAMPLES} allowed"),
        ));
    }
    let shard_format = full.shard_format.expect("default");
    if !(shard_format == 2 || shard_format == 3) {
        return Err(invalid(
            manifest,
            f("shard_format"),
            format!("must be 2 or 3, got {shard_format}"),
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
        &at("shard_max_rays"),
    )?;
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
        surface_samples,
        max_hits,
        bound,
        layouts,
        shard_max_rays,
        color_dtype,
        bvh: full.bvh.expect("default"),
        shard_format,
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
    at: &At,
) -> Result<(), ManifestError> {
    let pixels = k.n_pixels() as u64;
    let samples = schedule.n_samples() as u64;
    let per_ray = 6 * 12 + 4 * max_hits as u64 + samples.div_ceil(8) + if store_sample_t { 4 * samples } else { 0 };
    let views = (shard_max_rays as u64 / pixels.max(1)).clamp(1, n_views.max(1) as u64);
    let bytes = per_ray.saturating_mul(pixels).saturating_mul(views);
    if bytes > MAX_BAKE_BUFFER_BYTES {
        return Err(at.invalid(format!(
            "a shard of {views} views of {}x{} ({per_ray} bytes a ray while baked) takes {} of memory, \
             more than the {} allowed; lower shard_max_rays, the image size, max_hits or the samples",
            k.width,
            k.height,
            crate::fsio::human_bytes(bytes),
            crate::fsio::human_bytes(MAX_BAKE_BUFFER_BYTES)
        )));
    }
    Ok(())
}

fn check_rig(n_views: usize, radius: f64, at: &At) -> Result<(), ManifestError> {
    if n_views == 0 || n_views > camera::MAX_VIEWS {
        return Err(at.invalid(format!("n_views must be 1 to {}, got {n_views}", camera::MAX_VIEWS)));
    }
    if !(radius.is_finite() && radius > 0.0) {
        return Err(at.invalid(format!("radius must be positive, got {radius}")));
    }
    Ok(())
}

fn resolve_intrinsics(s: &IntrinsicsSpec, at: &At) -> Result<Intrinsics, ManifestError> {
    let k = match (s.fov_deg, s.fx) {
        (Some(_), Some(_)) => return Err(at.invalid("give either fov_deg or fx/fy/cx/cy, not both")),
        (Some(fov), None) => {
            if !(fov > 0.0 && fov < 180.0) {
                return Err(at.invalid(format!("fov_deg must be in (0, 180), got {fov}")));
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
        (None, None) => return Err(at.invalid("needs fov_deg or fx")),
    };
    k.validate().map_err(|e| at.camera(e))?;
    Ok(k)
}

fn resolve_shading(s: &ShadingSpec, at: &At) -> Result<Shading, ManifestError> {
    match s.model {
        ShadingModel::Unlit => {
            if s.preset.is_some()
                || s.light.is_some()
                || s.ambient.is_some()
                || s.diffuse.is_some()
                || s.specular.is_some()
                || s.shininess.is_some()
            {
                return Err(at.invalid("unlit shading takes no light settings"));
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
                return Err(at.invalid("light settings must be finite"));
            }
            // pow(0, −5) is infinite: a negative exponent lights a surface seen edge-on infinitely.
            if !(l.shininess >= 0.0) {
                return Err(at.invalid(format!("shininess {} must not be negative", l.shininess)));
            }
            Ok(Shading::Phong(l))
        }
    }
}

/// Whether `name` may name a scene: scene names become folder names, so letters, digits, `_`,
/// `-`, `.`, not starting with `.` (and at most 200 characters).
pub fn is_scene_name(name: &str) -> bool {
    !name.is_empty()
        && !name.starts_with('.')
        && name.len() <= 200
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
}

/// [`is_scene_name`], or an error naming the field.
fn check_scene_name(name: &str, at: &At) -> Result<(), ManifestError> {
    if is_scene_name(name) {
        return Ok(());
    }
    Err(at.invalid(format!(
        "scene name {name:?} must be letters, digits, '_', '-' or '.', and not start with '.'"
    )))
}

/// Resolves `$DATA_ROOT/...` or a path relative to the manifest's folder.
fn resolve_path(
    raw: &str,
    base_dir: &Path,
    data_root: Option<&Path>,
    env: &str,
    at: &At,
) -> Result<PathBuf, ManifestError> {
    match raw.strip_prefix("$DATA_ROOT") {
        Some(rest) => {
            let root = data_root.ok_or_else(|| at.no_data_root(raw, env))?;
            Ok(root.join(rest.trim_start_matches('/')))
        }
        None => Ok(base_dir.join(raw)),
    }
}

pub fn resolve(m: &Manifest, path: &Path, cli: &CliOverrides) -> Result<Plan, ManifestError> {
    let base_dir = path.parent().unwrap_or(Path::new("")).to_path_buf();
    let at = |field: String| At { path, field };
    check_scene_name(&m.name, &at("name".into()))?;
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
        if g.n_cars > crate::datagen::DatasetSpec::MAX_CARS {
            return Err(invalid(
                path,
                "generate.n_cars",
                format!(
                    "{} is more than the {} cars a dataset may have",
                    g.n_cars,
                    crate::datagen::DatasetSpec::MAX_CARS
                ),
            ));
        }
    }
    let references = match (cli.trust_references, m.references) {
        (true, _) | (_, ReferencesSpec::Trusted) => References::Trusted,
        (_, ReferencesSpec::MeshFolder) => References::MeshFolder,
        (_, ReferencesSpec::DataRoot) => References::Within(
            data_root
                .clone()
                .ok_or_else(|| at("references".into()).no_data_root("\"data_root\"", &env))?,
        ),
    };

    let mut entries: Vec<(String, PathBuf, SceneOverrides, String)> = Vec::new();
    for (i, s) in m.scenes.iter().enumerate() {
        let field = format!("scenes[{i}]");
        let mesh = if Path::new(&s.mesh).is_absolute() {
            PathBuf::from(&s.mesh)
        } else {
            resolve_path(
                &s.mesh,
                &base_dir,
                data_root.as_deref(),
                &env,
                &at(format!("{field}.mesh")),
            )?
        };
        entries.push((s.name.clone(), mesh, s.config.clone(), field));
    }
    for (i, g) in m.scene_globs.iter().enumerate() {
        let field = format!("scene_globs[{i}]");
        let at_pattern = at(format!("{field}.pattern"));
        let pattern = resolve_path(&g.pattern, &base_dir, data_root.as_deref(), &env, &at_pattern)?;
        let matches = expand_glob(&pattern, g.limit.unwrap_or(usize::MAX)).ok_or_else(|| {
            at_pattern.invalid(format!(
                "{}: matches more than {MAX_GLOB_MATCHES} files; use `limit` or a narrower pattern",
                pattern.display()
            ))
        })?;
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
        check_scene_name(&name, &at(format!("{field}.name")))?;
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

impl Plan {
    /// The plan of `bake --mesh FILE --cameras FILE --out DIR`: one scene named after the mesh
    /// file ([`scene_name_from`]), the camera list's views, and `overrides` (shading, texture
    /// sampling) over the built-in defaults. Errors name the camera list.
    pub fn single_mesh(
        mesh: &Path,
        cameras: &Path,
        out: &Path,
        overrides: SceneOverrides,
        references: References,
    ) -> Result<Plan, ManifestError> {
        let o = SceneOverrides {
            cameras: Some(CameraSpec::List {
                file: cameras.display().to_string(),
            }),
            ..overrides
        };
        let (config, poses, extra_inputs) = resolve_config(&o, Path::new(""), cameras, "")?;
        let name = scene_name_from(mesh);
        Ok(Plan {
            manifest: cameras.to_path_buf(),
            name: name.clone(),
            out: out.to_path_buf(),
            generate: None,
            data_root: None,
            scenes: vec![ScenePlan {
                name,
                mesh: mesh.to_path_buf(),
                config,
                poses,
                extra_inputs,
                references,
            }],
        })
    }
}

/// A scene name from a mesh file's stem: characters a scene name may not have become `_`
/// (`scene` when nothing is left).
pub fn scene_name_from(path: &Path) -> String {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "scene".into());
    let clean: String = stem
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if clean.is_empty() || clean.starts_with('.') {
        "scene".into()
    } else {
        clean
    }
}
