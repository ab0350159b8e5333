//! The `mesh2nerf` command line: argument parsing, progress bars and exit codes, one file per
//! command group ([`bake`]: bake, inspect, lock, generate, chart; [`raycast`]; [`train`]:
//! train-scene, render, eval; [`generator`]: train-cars, reconstruct, sample). Everything else lives in the library; this module only decides
//! what to print and how to exit.
//!
//! Exit codes: 0 all scenes baked or up to date (or the check passed), 1 some scenes failed
//! (or the lock check found differences), 2 usage or manifest error.

mod bake;
#[cfg(feature = "learn")]
mod generator;
mod raycast;
#[cfg(feature = "learn")]
mod train;

use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "mesh2nerf", version, about = "Mesh2NeRF: bake meshes into NeRF supervision")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Bake the scenes of a manifest (or one mesh with a camera list) into shards and per-view files.
    Bake(bake::BakeArgs),
    /// Closest hits of rays from a .npy file (the interface for oracles and benchmarks).
    Raycast(raycast::RaycastArgs),
    /// Summarise a shard or a baked scene folder, verifying checksums.
    Inspect { path: std::path::PathBuf },
    /// Check or update datasets.lock against the inputs of every manifest.
    Lock(bake::LockArgs),
    /// After the workers of a partitioned bake: write OUT/index.json and the change report.
    Index(bake::IndexArgs),
    /// Download a baked scene from an object store into a folder, verifying every checksum.
    #[cfg(feature = "s3")]
    Pull {
        /// s3://bucket/prefix/scene
        from: String,
        /// The folder to write (replaced whole if it holds a scene baked by mesh2nerf).
        dir: std::path::PathBuf,
    },
    /// Draw a figure (a JSON `Figure` of measured series) as STEM.png and STEM.svg.
    Chart {
        /// The figure's JSON (`eval::chart::Figure`: a title, panels of measured series, a caption).
        #[arg(long)]
        figure: std::path::PathBuf,
        /// Output path without extension: STEM.png and STEM.svg are written.
        #[arg(long)]
        out: std::path::PathBuf,
    },
    /// Fit an Instant-NGP model to baked scenes, from the mesh or from images.
    #[cfg(feature = "learn")]
    TrainScene(train::TrainSceneArgs),
    /// Render a checkpoint's views from a camera list into PNGs.
    #[cfg(feature = "learn")]
    Render(train::RenderArgs),
    /// PSNR and SSIM of a checkpoint on a baked scene's held-out views (JSON on stdout).
    #[cfg(feature = "learn")]
    Eval(train::EvalArgs),
    /// Train the car generator of a generator manifest, with mesh or image supervision.
    #[cfg(feature = "learn")]
    TrainCars(generator::TrainCarsArgs),
    /// Reconstruct a car from a few views of an SRN-layout folder with a trained generator.
    #[cfg(feature = "learn")]
    Reconstruct(generator::ReconstructArgs),
    /// Draw new cars from a trained generator, rendered as turntables.
    #[cfg(feature = "learn")]
    Sample(generator::SampleArgs),
    /// Whether a trained generator's prior denoises its training codes better than their mean.
    #[cfg(feature = "learn")]
    PriorCheck(generator::PriorCheckArgs),
    /// Write the embedded procedural dataset.
    Generate {
        /// The dataset's folder (cars/ and primitives/ are written under it).
        #[arg(long)]
        out: std::path::PathBuf,
        /// The seed the cars are drawn from (the same seed writes the same files).
        #[arg(long, default_value_t = 2024)]
        seed: u64,
        /// How many cars.
        #[arg(long, default_value_t = 4)]
        n_cars: usize,
        /// Which cars: the embedded dataset's family (`default`) or the varied one (`varied`).
        #[arg(long, value_enum, default_value_t = FamilyArg::Default)]
        family: FamilyArg,
    },
}

/// `--family` of `generate`.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum FamilyArg {
    Default,
    Varied,
}

impl From<FamilyArg> for mesh2nerf::datagen::Family {
    fn from(f: FamilyArg) -> Self {
        match f {
            FamilyArg::Default => mesh2nerf::datagen::Family::Default,
            FamilyArg::Varied => mesh2nerf::datagen::Family::Varied,
        }
    }
}

/// Parses the command line, runs the command and turns its outcome into an exit code; an error
/// is printed once, with its causes ([`mesh2nerf::error::chain`]).
pub fn run() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Bake(a) => bake::cmd_bake(a),
        Command::Raycast(a) => raycast::cmd_raycast(a).map(|_| ExitCode::SUCCESS),
        Command::Inspect { path } => bake::cmd_inspect(&path).map(|_| ExitCode::SUCCESS),
        Command::Lock(a) => bake::cmd_lock(a),
        Command::Index(a) => bake::cmd_index(a),
        #[cfg(feature = "s3")]
        Command::Pull { from, dir } => bake::cmd_pull(&from, &dir),
        Command::Chart { figure, out } => bake::cmd_chart(&figure, &out).map(|_| ExitCode::SUCCESS),
        #[cfg(feature = "learn")]
        Command::TrainScene(a) => train::cmd_train_scene(a).map(|_| ExitCode::SUCCESS),
        #[cfg(feature = "learn")]
        Command::Render(a) => train::cmd_render(a).map(|_| ExitCode::SUCCESS),
        #[cfg(feature = "learn")]
        Command::Eval(a) => train::cmd_eval(a).map(|_| ExitCode::SUCCESS),
        #[cfg(feature = "learn")]
        Command::TrainCars(a) => generator::cmd_train_cars(a).map(|_| ExitCode::SUCCESS),
        #[cfg(feature = "learn")]
        Command::Reconstruct(a) => generator::cmd_reconstruct(a).map(|_| ExitCode::SUCCESS),
        #[cfg(feature = "learn")]
        Command::Sample(a) => generator::cmd_sample(a).map(|_| ExitCode::SUCCESS),
        #[cfg(feature = "learn")]
        Command::PriorCheck(a) => generator::cmd_prior_check(a).map(|_| ExitCode::SUCCESS),
        Command::Generate {
            out,
            seed,
            n_cars,
            family,
        } => bake::cmd_generate(&out, seed, n_cars, family.into()),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            let chain: &(dyn std::error::Error + 'static) = e.as_ref();
            eprintln!("error: {}", mesh2nerf::error::chain(chain));
            if e.downcast_ref::<UsageError>().is_some()
                || e.chain()
                    .any(|c| c.downcast_ref::<mesh2nerf::manifest::ManifestError>().is_some())
            {
                ExitCode::from(2)
            } else {
                ExitCode::from(1)
            }
        }
    }
}

/// A usage error (exit code 2): what was wrong with the command line.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct UsageError(&'static str);

/// More threads than any machine has cores: `--threads 100000000` spent minutes starting them.
const MAX_THREADS: usize = 4096;

fn thread_pool(threads: Option<usize>) -> Result<rayon::ThreadPool> {
    let mut b = rayon::ThreadPoolBuilder::new();
    if let Some(n) = threads {
        if n == 0 {
            bail!("--threads must be at least 1");
        }
        if n > MAX_THREADS {
            bail!("--threads {n} is more than {MAX_THREADS}");
        }
        b = b.num_threads(n);
    }
    b.build().context("cannot start the thread pool")
}
