//! Checkpoints: the model's burn record, the optimiser state, the learned or mesh occupancy
//! grid and the state of the run (its resolved configuration, views, step, history), written
//! atomically into `checkpoints/step_N/`, the newest two kept; and reading them back, filling
//! options that older checkpoints predate with the values they trained with.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device};
use serde::{Deserialize, Serialize};

use crate::dataset::files::write_atomic;
use crate::dataset::Scene;
use crate::field::ngp::{Ngp, NgpConfig};
use crate::render::OccupancyGrid;
use crate::train::config::TrainConfig;
use crate::train::fit::{input, io, HistoryPoint, TrainError};

pub const CHECKPOINT_FORMAT: &str = "mesh2nerf-checkpoint/1";

/// What a checkpoint records besides the tensors.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointState {
    pub format: String,
    pub scene_dir: PathBuf,
    pub scene: String,
    pub config: TrainConfig,
    pub model: NgpConfig,
    pub model_bytes: usize,
    /// Views trained on and held out.
    pub train_views: Vec<usize>,
    pub test_views: Vec<usize>,
    pub background: [f32; 3],
    pub step: u64,
    pub train_seconds: f64,
    /// Mean loss of the first steps (the divergence test's reference).
    pub reference_loss: Option<f32>,
    pub history: Vec<HistoryPoint>,
    pub occupancy_resolution: usize,
    pub occupancy_bound: f32,
    /// The trained scene's [`crate::dataset::SceneRecord::object_key`] (absent in checkpoints
    /// written before it was kept): `eval` accepts another scene of the same object.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object: Option<String>,
}

/// Where the checkpoints of a run live.
pub fn checkpoint_dir(out: &Path) -> PathBuf {
    out.join("checkpoints")
}

/// The latest complete checkpoint of a run folder (or the folder itself when it is one).
pub fn latest_checkpoint(out: &Path) -> Option<PathBuf> {
    if out.join("state.json").is_file() {
        return Some(out.to_path_buf());
    }
    let name = crate::fsio::read_text(&checkpoint_dir(out).join("latest"), 4096).ok()?;
    let p = checkpoint_dir(out).join(name.trim());
    p.join("state.json").is_file().then_some(p)
}

/// A loaded checkpoint: the model on `device`, its occupancy grid and its state.
pub struct Checkpoint {
    pub dir: PathBuf,
    pub state: CheckpointState,
    pub model: Ngp,
    pub occupancy: OccupancyGrid,
}

impl Checkpoint {
    /// Refuses a scene other than the one this checkpoint was trained on: resuming on it, or
    /// evaluating against its images, would mean nothing.
    pub fn check_scene(&self, scene: &Scene) -> Result<(), TrainError> {
        if self.state.scene == scene.record.scene {
            return Ok(());
        }
        Err(input(
            &self.dir,
            format!(
                "the checkpoint is of scene {}, and {} holds scene {}",
                self.state.scene,
                scene.dir.display(),
                scene.record.scene
            ),
        ))
    }

    /// Refuses a scene of another object than the one this checkpoint was trained on (the same
    /// scene, or another bake of the same mesh with other cameras, is accepted): evaluating on
    /// another object's images would mean nothing.
    pub fn check_object(&self, scene: &Scene) -> Result<(), TrainError> {
        if self.state.scene == scene.record.scene || self.state.object.as_deref() == Some(&scene.record.object_key()) {
            return Ok(());
        }
        Err(input(
            &self.dir,
            format!(
                "the checkpoint is of scene {}, and {} holds scene {} of another object (other inputs, \
                 normalisation or bound)",
                self.state.scene,
                scene.dir.display(),
                scene.record.scene
            ),
        ))
    }
}

pub fn load_checkpoint(path: &Path, device: &Device) -> Result<Checkpoint, TrainError> {
    let dir = latest_checkpoint(path)
        .ok_or_else(|| input(path, "no checkpoint here (no state.json, no checkpoints/latest)"))?;
    let sp = dir.join("state.json");
    let text = crate::fsio::read_text(&sp, crate::fsio::MAX_JSON_BYTES).map_err(io(&sp))?;
    let state = parse_checkpoint_state(&text).map_err(|source| TrainError::State {
        path: sp.clone(),
        source,
    })?;
    if state.format != CHECKPOINT_FORMAT {
        return Err(input(
            &sp,
            format!("format {} is not {CHECKPOINT_FORMAT}", state.format),
        ));
    }
    let record = read_record(&dir.join("model.bpk"))?;
    let model = Ngp::new(state.model.clone(), 0, device).load_record(record);
    let op = dir.join("occupancy.bin");
    let bytes = crate::fsio::read_regular(&op, crate::fsio::MAX_MESH_BYTES).map_err(io(&op))?;
    let occupancy = OccupancyGrid::from_cells(
        state.occupancy_resolution,
        state.occupancy_bound,
        bytes.iter().map(|&b| b != 0).collect(),
    )
    .ok_or_else(|| input(&op, "the occupancy grid has the wrong number of cells"))?;
    Ok(Checkpoint {
        dir,
        state,
        model,
        occupancy,
    })
}

/// The options a checkpoint's configuration may lack because it was written before they
/// existed, with the value that such a run trained with (the paper's form of the losses). Missing
/// fields otherwise take today's defaults, which would switch an old run's losses on resume.
fn options_added_later() -> [(&'static str, serde_json::Value); 8] {
    [
        ("surface_hits", serde_json::json!(0)),
        ("surface_views", serde_json::json!("training")),
        ("surface_points", serde_json::json!(0)),
        ("surface_grid", serde_json::json!(false)),
        ("n_front", serde_json::json!(0)),
        ("integral_quadrature", serde_json::json!(false)),
        ("integral_opacity", serde_json::json!(false)),
        ("sample_space", serde_json::json!("cube")),
    ]
}

/// Reads a checkpoint's `state.json`, filling [`options_added_later`] where its configuration
/// has no such field.
pub(crate) fn parse_checkpoint_state(text: &str) -> Result<CheckpointState, serde_json::Error> {
    let mut v: serde_json::Value = serde_json::from_str(text)?;
    if let Some(config) = v.get_mut("config").and_then(|c| c.as_object_mut()) {
        for (key, old) in options_added_later() {
            config.entry(key).or_insert(old);
        }
    }
    serde_json::from_value(v)
}

/// The bytes of a record file, read whole now. burn's own file reader maps a record's tensors
/// and reads them when a device first needs them, by which time a run still training may have
/// pruned that checkpoint (a panic in the device's thread, and parameters that are not the
/// file's). Refuses anything but a regular file, and a file above [`MAX_RECORD_BYTES`].
pub(crate) fn read_record_file(path: &Path) -> Result<Vec<u8>, TrainError> {
    crate::fsio::read_regular(path, MAX_RECORD_BYTES).map_err(io(path))
}

/// The largest record file read: the paper's 122 M-parameter U-Net's Adam state is about 1 GB.
pub const MAX_RECORD_BYTES: u64 = 4 << 30;

/// A burn model record from the bytes of the file at `path` (named in the error).
pub(crate) fn record_from(bytes: Vec<u8>, path: &Path) -> Result<ModuleRecord, TrainError> {
    ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes)).map_err(|source| TrainError::Record {
        path: path.to_path_buf(),
        what: "read a model record",
        source,
    })
}

/// Reads a burn model record (see [`read_record_file`]).
pub(crate) fn read_record(path: &Path) -> Result<ModuleRecord, TrainError> {
    record_from(read_record_file(path)?, path)
}

/// Loads an optimiser's state into `optim` (see [`read_record_file`]).
pub(crate) fn read_optimizer(optim: ModuleOptimizer, path: &Path) -> Result<ModuleOptimizer, TrainError> {
    optim
        .from_bytes(Bytes::from_bytes_vec(read_record_file(path)?))
        .map_err(|source| TrainError::Record {
            path: path.to_path_buf(),
            what: "read an optimiser state",
            source,
        })
}

/// Makes the complete checkpoint folder `tmp` the run's checkpoint `name` under `root`: renamed
/// into place, then named in `root/latest`; of the other checkpoints only the previous latest
/// is kept. Returns the checkpoint's folder and the previous latest's name.
pub(crate) fn commit_checkpoint(root: &Path, tmp: &Path, name: &str) -> Result<(PathBuf, Option<String>), TrainError> {
    let dest = root.join(name);
    let _ = std::fs::remove_dir_all(&dest);
    std::fs::rename(tmp, &dest).map_err(io(&dest))?;
    let lp = root.join("latest");
    let previous = crate::fsio::read_text(&lp, 4096).ok().map(|p| p.trim().to_string());
    write_atomic(&lp, name.as_bytes()).map_err(io(&lp))?;
    // Keep the newest two.
    if let Some(prev) = &previous {
        if prev != name {
            let mut all: Vec<String> = std::fs::read_dir(root)
                .map_err(io(root))?
                .filter_map(|e| e.ok()?.file_name().into_string().ok())
                .filter(|n| n.starts_with("step_") && n != name && n != prev)
                .collect();
            all.sort();
            for old in all {
                let _ = std::fs::remove_dir_all(root.join(old));
            }
        }
    }
    Ok((dest, previous))
}

pub(crate) fn save_checkpoint(
    out: &Path,
    state: &CheckpointState,
    model: &Ngp,
    optim: &ModuleOptimizer,
    occupancy: &OccupancyGrid,
) -> Result<PathBuf, TrainError> {
    let root = checkpoint_dir(out);
    std::fs::create_dir_all(&root).map_err(io(&root))?;
    let name = format!("step_{:08}", state.step);
    let tmp = root.join(format!(".{name}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    let mp = tmp.join("model.bpk");
    model
        .clone()
        .into_record()
        .save(&mp)
        .map_err(|source| TrainError::Record {
            path: mp.clone(),
            what: "write the model record",
            source,
        })?;
    let op = tmp.join("optim.bpk");
    optim.save(&op).map_err(|source| TrainError::Record {
        path: op.clone(),
        what: "write the optimiser state",
        source,
    })?;
    let gp = tmp.join("occupancy.bin");
    let cells: Vec<u8> = occupancy.cells().iter().map(|&c| c as u8).collect();
    write_atomic(&gp, &cells).map_err(io(&gp))?;
    let sp = tmp.join("state.json");
    let json = serde_json::to_vec_pretty(state).expect("state serialises");
    write_atomic(&sp, &json).map_err(io(&sp))?;
    let (dest, _) = commit_checkpoint(&root, &tmp, &name)?;
    Ok(dest)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::config::SampleSpace;

    /// A record read is in memory: the checkpoint it came from may be pruned (a run still
    /// training keeps only its newest two) before the parameters reach a device.
    #[test]
    fn a_record_read_outlives_its_file() {
        use burn::nn::LinearConfig;
        let device = Device::flex();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("layer.bpk");
        let layer = LinearConfig::new(300, 7).init(&device);
        let want = crate::field::to_vec(layer.weight.val());
        layer.clone().into_record().save(&p).unwrap();
        let record = read_record(&p).unwrap();
        std::fs::remove_file(&p).unwrap();
        let fresh = LinearConfig::new(300, 7).init(&device).load_record(record);
        assert_eq!(crate::field::to_vec(fresh.weight.val()), want);
    }

    #[test]
    fn a_checkpoint_from_before_the_halo_options_resumes_in_the_paper_form() {
        let state = CheckpointState {
            format: CHECKPOINT_FORMAT.into(),
            scene_dir: "out/default/car_000".into(),
            scene: "car_000".into(),
            config: TrainConfig::default(),
            model: NgpConfig::ngp(512.0, 14, 1.0),
            model_bytes: 0,
            train_views: vec![0, 1],
            test_views: vec![2],
            background: [1.0; 3],
            step: 10,
            train_seconds: 1.0,
            reference_loss: None,
            history: Vec::new(),
            occupancy_resolution: 8,
            occupancy_bound: 1.0,
            object: None,
        };
        let mut v = serde_json::to_value(&state).unwrap();
        // Today's checkpoints keep what they record.
        let now = parse_checkpoint_state(&v.to_string()).unwrap();
        assert_eq!(
            (
                now.config.n_front,
                now.config.integral_quadrature,
                now.config.integral_opacity
            ),
            (16, true, true)
        );
        assert_eq!(now.config.sample_space, SampleSpace::Occupied);
        // One written after the halo options but before `sample_space` drew its samples over
        // the cube, and keeps the rest.
        let config = v["config"].as_object_mut().unwrap();
        config.remove("sample_space");
        let mid = parse_checkpoint_state(&v.to_string()).unwrap();
        assert_eq!(mid.config.sample_space, SampleSpace::Cube);
        assert_eq!((mid.config.n_front, mid.config.integral_opacity), (16, true));
        // One written before the options existed trained without them, and resumes so.
        let config = v["config"].as_object_mut().unwrap();
        for key in ["n_front", "integral_quadrature", "integral_opacity"] {
            config.remove(key);
        }
        let old = parse_checkpoint_state(&v.to_string()).unwrap();
        assert_eq!(
            (
                old.config.n_front,
                old.config.integral_quadrature,
                old.config.integral_opacity
            ),
            (0, false, false)
        );
        assert_eq!(
            old.config.n_strat, state.config.n_strat,
            "every other field as recorded"
        );
    }
}
