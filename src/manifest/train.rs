//! Training manifests (`manifests/train/*.json`): every run is fitted to every scene, each seed
//! of a seeded run separately. [`TrainManifest::jobs`] expands one into typed [`TrainJob`]s,
//! refusing runs that would share a folder or leave theirs.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::ManifestError;
use crate::train::config::TrainConfig;

/// A training manifest: scenes × runs.
#[derive(Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TrainManifest {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// Baked scene folders, relative to the manifest; an `index.json` (`mesh2nerf index`)
    /// stands for every scene it lists.
    pub scenes: Vec<PathBuf>,
    /// Output root, relative to the manifest; run r of scene s goes to OUT/<scene>/<r>.
    pub out: PathBuf,
    pub runs: Vec<TrainRun>,
}

#[derive(Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TrainRun {
    pub name: String,
    pub config: TrainConfig,
    /// Repeat the run with each of these seeds (outputs `<name>/seed_<s>`); the comparison then
    /// reports each run's mean and spread over its seeds.
    #[serde(default)]
    pub seeds: Vec<u64>,
}

/// One fit to carry out.
#[derive(Clone, Debug)]
pub struct TrainJob {
    /// The baked scene folder.
    pub scene: PathBuf,
    /// The scene's folder name (the runs of one scene are compared together).
    pub scene_name: String,
    /// OUT/<scene>: where the scene's runs and their comparison go.
    pub scene_out: PathBuf,
    /// The run's name in the manifest.
    pub run: String,
    /// The seed of a seeded run.
    pub seed: Option<u64>,
    /// The run's own folder: OUT/<scene>/<run>[/seed_<s>].
    pub out: PathBuf,
    pub config: TrainConfig,
}

impl TrainJob {
    /// `<scene>/<run>[/seed_<s>]`, for progress lines and errors.
    pub fn label(&self) -> String {
        match self.seed {
            Some(s) => format!("{}/{}/seed_{s}", self.scene_name, self.run),
            None => format!("{}/{}", self.scene_name, self.run),
        }
    }
}

/// What the command line changes in every job of a manifest.
#[derive(Clone, Debug, Default)]
pub struct JobOverrides {
    pub steps: Option<u64>,
    pub seconds: Option<f64>,
    /// The output root instead of the manifest's `out`.
    pub out: Option<PathBuf>,
}

impl TrainManifest {
    pub fn load(path: &Path) -> Result<TrainManifest, ManifestError> {
        super::load_json(path)
    }

    /// Every (scene, run, seed) of the manifest at `path` as a job, in manifest order. Runs that
    /// would share a folder (two of one name, two scenes of one folder name) or leave it (`../a`)
    /// are refused before any training: two runs named `a` trained into one folder, the second
    /// over the first's checkpoints.
    pub fn jobs(&self, path: &Path, overrides: &JobOverrides) -> Result<Vec<TrainJob>, ManifestError> {
        let invalid = |field: String, message: String| ManifestError::Invalid {
            path: path.to_path_buf(),
            field,
            message,
        };
        let base = path.parent().unwrap_or(Path::new("."));
        let out = overrides.out.clone().unwrap_or_else(|| base.join(&self.out));
        for (i, r) in self.runs.iter().enumerate() {
            // Any folder name that stays in its parent (the shipped names use '+' and '^').
            if r.name.is_empty()
                || r.name.starts_with('.')
                || r.name.contains(['/', '\\'])
                || r.name.chars().any(char::is_control)
            {
                return Err(invalid(
                    format!("runs[{i}].name"),
                    format!(
                        "run name {:?} must be a folder name: not empty, no '/' or '\\', not starting with '.'",
                        r.name
                    ),
                ));
            }
            if let Some(j) = self.runs[..i].iter().position(|o| o.name == r.name) {
                return Err(invalid(
                    format!("runs[{i}].name"),
                    format!("run name {} is also used by runs[{j}]", r.name),
                ));
            }
        }
        // An index stands for its scenes, each checked to be the generation it indexed.
        let mut scenes: Vec<PathBuf> = Vec::new();
        for (i, s) in self.scenes.iter().enumerate() {
            let full = base.join(s);
            if crate::dataset::index::is_index_file(&full) {
                let dirs = crate::dataset::index::scene_dirs(&full)
                    .map_err(|e| invalid(format!("scenes[{i}]"), crate::error::chain(&e)))?;
                scenes.extend(
                    dirs.into_iter()
                        .map(|d| d.strip_prefix(base).map(Path::to_path_buf).unwrap_or(d)),
                );
            } else {
                scenes.push(s.clone());
            }
        }
        let name_of = |s: &Path| {
            s.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        };
        for (i, s) in scenes.iter().enumerate() {
            let name = name_of(s);
            if let Some(j) = scenes[..i].iter().position(|o| name_of(o) == name) {
                return Err(invalid(
                    format!("scenes[{i}]"),
                    format!(
                        "{} has the folder name {name:?} of scenes[{j}], and both would train into {}",
                        s.display(),
                        out.join(&name).display()
                    ),
                ));
            }
        }
        let mut jobs = Vec::new();
        for s in &scenes {
            let scene_name = name_of(s);
            let scene_out = out.join(&scene_name);
            for r in &self.runs {
                let seeds: Vec<Option<u64>> = if r.seeds.is_empty() {
                    vec![None]
                } else {
                    r.seeds.iter().copied().map(Some).collect()
                };
                for seed in seeds {
                    let mut config = r.config.clone();
                    if let Some(n) = overrides.steps {
                        config.steps = n;
                    }
                    if overrides.seconds.is_some() {
                        config.max_seconds = overrides.seconds;
                    }
                    let mut run_out = scene_out.join(&r.name);
                    if let Some(sd) = seed {
                        config.seed = sd;
                        run_out = run_out.join(format!("seed_{sd}"));
                    }
                    jobs.push(TrainJob {
                        scene: base.join(s),
                        scene_name: scene_name.clone(),
                        scene_out: scene_out.clone(),
                        run: r.name.clone(),
                        seed,
                        out: run_out,
                        config,
                    });
                }
            }
        }
        Ok(jobs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every shipped training manifest parses, its configurations validate, and its paths climb
    /// out of `manifests/train/` to the repository root (they are relative to the manifest).
    #[test]
    fn shipped_training_manifests_parse_and_validate() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("manifests/train");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_none_or(|e| e != "json") {
                continue;
            }
            let m = TrainManifest::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            assert!(!m.runs.is_empty(), "{}: no runs", path.display());
            for r in &m.runs {
                r.config
                    .validate()
                    .unwrap_or_else(|e| panic!("{}: run {}: {e}", path.display(), r.name));
            }
            for p in m.scenes.iter().chain([&m.out]) {
                let joined = dir.join(p);
                let up = joined
                    .components()
                    .filter(|c| matches!(c, std::path::Component::ParentDir))
                    .count();
                assert_eq!(
                    up,
                    2,
                    "{}: {} should climb to the repository root",
                    path.display(),
                    p.display()
                );
            }
            let jobs = m.jobs(&path, &JobOverrides::default()).unwrap();
            let seeds: usize = m.runs.iter().map(|r| r.seeds.len().max(1)).sum();
            assert_eq!(jobs.len(), m.scenes.len() * seeds, "{}", path.display());
            n += 1;
        }
        assert!(n >= 5, "found {n} training manifests");
    }
}
