//! Reports over the runs of a training manifest: per scene, the held-out PSNR of every run
//! against training time (`psnr_vs_time.{png,svg}`, `comparison.json` with when each run first
//! reached every other run's final PSNR), or for seeded runs the mean and range over seeds
//! (`ablation.{png,svg,json}`, a run more than 3 dB below the best marked failing).

use std::path::{Path, PathBuf};

use crate::eval::chart::{draw, Chart, ChartError, Figure, Series};
use crate::manifest::train::TrainJob;
use crate::train::fit::FitReport;

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error(transparent)]
    Chart(#[from] ChartError),
    #[error("{path}: cannot write")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// A finished run's numbers, as `train-scene` prints them and the comparison lists them.
pub fn summary(r: &FitReport) -> serde_json::Value {
    serde_json::json!({
        "scene": r.scene,
        "supervision": r.supervision.name(),
        "steps": r.steps,
        "train_seconds": (r.train_seconds * 10.0).round() / 10.0,
        "model_bytes": r.model_bytes,
        "finest_resolution": r.model.grid.base_resolution as f64 * r.model.grid.per_level_scale.powi(r.model.grid.n_levels as i32 - 1),
        "log2_table": r.model.grid.log2_hashmap_size,
        "psnr": r.eval.psnr,
        "ssim": r.eval.ssim,
        "ssim_gaussian": r.eval.ssim_gaussian,
        "views": r.eval.views,
        "geometry": r.eval.geometry,
        "checkpoint": r.checkpoint,
    })
}

/// Per scene of a manifest: the held-out PSNR against training time of every run, drawn as
/// `<scene>/psnr_vs_time.{png,svg}`, and `<scene>/comparison.json` with each run's final numbers
/// and when each run first reached every other run's final PSNR.
/// Returns, per scene, the summary to show (when each run reached the others', or the seeded
/// runs' statistics).
pub fn compare_runs(reports: &[(TrainJob, FitReport)]) -> Result<Vec<(String, serde_json::Value)>, ReportError> {
    let mut scenes: Vec<&str> = reports.iter().map(|r| r.1.scene.as_str()).collect();
    scenes.dedup();
    let mut shown = Vec::new();
    for scene in scenes {
        let runs: Vec<&(TrainJob, FitReport)> = reports.iter().filter(|r| r.1.scene == scene).collect();
        let dir = runs[0].0.scene_out.clone();
        if runs.iter().any(|r| r.0.seed.is_some()) {
            shown.push((scene.to_string(), seeded_summary(scene, &dir, &runs)?));
            continue;
        }
        let curve = |r: &FitReport| -> Vec<[f64; 2]> {
            r.history
                .iter()
                .filter_map(|h| h.eval.as_ref().map(|e| [h.train_seconds, e.psnr]))
                .collect()
        };
        let series: Vec<Series> = runs
            .iter()
            .map(|(job, r)| Series {
                name: format!(
                    "{} ({} steps, {:.1} MB model)",
                    job.run,
                    r.steps,
                    r.model_bytes as f64 / 1e6
                ),
                points: curve(r),
                labels: Vec::new(),
                points_only: false,
            })
            .collect();
        let fig = Figure {
            title: format!("{scene}: held-out PSNR against training time"),
            caption: Some("mesh2nerf train-scene --manifest (one CPU run each; evaluation time excluded)".into()),
            panels: vec![
                Chart {
                    title: "test PSNR (dB) vs training seconds".into(),
                    x_label: "training time (s)".into(),
                    y_label: "PSNR (dB)".into(),
                    log_x: false,
                    log_y: false,
                    series,
                },
                Chart {
                    title: "final test PSNR (dB) vs model bytes".into(),
                    x_label: "model size (MB, f32 parameters)".into(),
                    y_label: "PSNR (dB)".into(),
                    log_x: true,
                    log_y: false,
                    series: vec![Series {
                        name: "runs".into(),
                        points: runs
                            .iter()
                            .map(|(_, r)| [r.model_bytes as f64 / 1e6, r.eval.psnr])
                            .collect(),
                        labels: runs.iter().map(|(job, _)| job.run.clone()).collect(),
                        points_only: true,
                    }],
                },
            ],
        };
        draw(&fig, &dir.join("psnr_vs_time"))?;
        let mut reach = serde_json::Map::new();
        for (a_job, a_r) in &runs {
            for (b_job, b_r) in &runs {
                let (a_name, b_name) = (a_job.label(), b_job.label());
                if a_name == b_name {
                    continue;
                }
                let target = b_r.eval.psnr;
                let when = curve(a_r).into_iter().find(|p| p[1] >= target).map(|p| p[0]);
                reach.insert(
                    format!("{a_name} reaches {b_name}'s final {target:.2} dB after (s)"),
                    when.map(serde_json::Value::from).unwrap_or(serde_json::Value::Null),
                );
            }
        }
        let finals: Vec<serde_json::Value> = runs.iter().map(|(_, r)| summary(r)).collect();
        let json = serde_json::json!({"scene": scene, "runs": finals, "time_to_reach": reach});
        write(&dir.join("comparison.json"), &json)?;
        shown.push((scene.to_string(), json["time_to_reach"].clone()));
    }
    Ok(shown)
}

/// Runs repeated over seeds: mean, min and max of the final held-out PSNR per run, in manifest
/// order, drawn as `<scene>/ablation.{png,svg}` and written to `<scene>/ablation.json`. A run
/// whose mean is more than 3 dB below the best run's is marked as failing.
fn seeded_summary(scene: &str, dir: &Path, runs: &[&(TrainJob, FitReport)]) -> Result<serde_json::Value, ReportError> {
    let mut groups: Vec<(String, Vec<&FitReport>)> = Vec::new();
    for (job, r) in runs {
        match groups.iter_mut().find(|g| g.0 == job.run) {
            Some(g) => g.1.push(r),
            None => groups.push((job.run.clone(), vec![r])),
        }
    }
    let stats: Vec<(String, f64, f64, f64, usize, bool)> = groups
        .iter()
        .map(|(n, rs)| {
            let p: Vec<f64> = rs.iter().map(|r| r.eval.psnr).collect();
            let mean = p.iter().sum::<f64>() / p.len() as f64;
            let finite = rs.iter().all(|r| r.final_loss.total.is_finite());
            (
                n.clone(),
                mean,
                p.iter().copied().fold(f64::INFINITY, f64::min),
                p.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                p.len(),
                finite,
            )
        })
        .collect();
    let best = stats.iter().map(|s| s.1).fold(f64::NEG_INFINITY, f64::max);
    let rows: Vec<serde_json::Value> = stats
        .iter()
        .map(|(n, mean, lo, hi, k, finite)| {
            serde_json::json!({"run": n, "psnr_mean": mean, "psnr_min": lo, "psnr_max": hi, "seeds": k,
                "finished_without_nan": finite, "failing": *mean < best - 3.0})
        })
        .collect();
    let x = |i: usize| (i + 1) as f64;
    let labels: Vec<String> = stats.iter().map(|s| s.0.clone()).collect();
    let fig = Figure {
        title: format!("{scene}: final held-out PSNR per configuration, mean and range over seeds"),
        caption: Some("mesh2nerf train-scene --manifest (make ablation); a run more than 3 dB below the best is marked failing in ablation.json".into()),
        panels: vec![Chart {
            title: "PSNR (dB) per configuration".into(),
            x_label: "configuration".into(),
            y_label: "PSNR (dB)".into(),
            log_x: false,
            log_y: false,
            series: vec![
                Series { name: "mean".into(), points: stats.iter().enumerate().map(|(i, s)| [x(i), s.1]).collect(), labels, points_only: true },
                Series { name: "min over seeds".into(), points: stats.iter().enumerate().map(|(i, s)| [x(i), s.2]).collect(), labels: Vec::new(), points_only: true },
                Series { name: "max over seeds".into(), points: stats.iter().enumerate().map(|(i, s)| [x(i), s.3]).collect(), labels: Vec::new(), points_only: true },
            ],
        }],
    };
    draw(&fig, &dir.join("ablation"))?;
    let json = serde_json::json!({"scene": scene, "runs": rows});
    write(&dir.join("ablation.json"), &json)?;
    Ok(json["runs"].clone())
}

fn write(path: &Path, json: &serde_json::Value) -> Result<(), ReportError> {
    let text = serde_json::to_string_pretty(json).expect("JSON values serialise");
    std::fs::write(path, text).map_err(|source| ReportError::Io {
        path: path.to_path_buf(),
        source,
    })
}
