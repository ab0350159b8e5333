//! `raycast`: closest hits of rays from a `.npy` file or of a camera list's pixel rays, the
//! interface for oracles and benchmarks.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::ValueEnum;

use super::thread_pool;
use mesh2nerf::camera::{CameraList, PixelRays};
use mesh2nerf::fsio::References;
use mesh2nerf::mesh::{Mesh, Normalisation};
use mesh2nerf::npy;
use mesh2nerf::raycast::batch::{self, BatchHits, Tracer};
use mesh2nerf::raycast::{pinhole, BvhPreset, RayCaster};

/// Rays one `raycast` traces: their origins, directions and hits take about 44 bytes each
/// (2^27 rays: 5.9 GB).
const MAX_RAYCAST_RAYS: usize = 1 << 27;

#[derive(clap::Args)]
pub struct RaycastArgs {
    /// The mesh (OBJ or glTF / GLB), traced as loaded unless --normalise says otherwise.
    #[arg(long)]
    mesh: PathBuf,
    /// float32 [N, 6]: origin, direction (in the mesh's own coordinates).
    #[arg(long, required_unless_present = "cameras", conflicts_with = "cameras")]
    rays: Option<PathBuf>,
    /// A camera list (the baker's `--cameras` JSON): trace the pixel rays of every view, row by
    /// row, view after view, and write them to OUT/rays.npy so that other systems can trace the
    /// same rays.
    #[arg(long)]
    cameras: Option<PathBuf>,
    /// How the closest hits are found: a BVH traversal per ray, or (with --cameras only) the
    /// camera kernel, which projects each triangle and tests the pixels its footprint covers.
    /// Both return the same hits, to the bit.
    #[arg(long, value_enum, default_value = "bvh")]
    kernel: KernelArg,
    /// Where the BVH queries run: `cpu`, or `wgpu` (the same tree on a GPU through wgpu,
    /// `shaders/raycast.wgsl`; BVH kernel only). Timed passes then include the rays' upload and
    /// the hits' read-back.
    #[arg(long, value_enum, default_value = "cpu")]
    device: DeviceArg,
    /// Output folder for t.npy, tri.npy and bary.npy (and rays.npy with --cameras).
    #[arg(long)]
    out: PathBuf,
    /// Worker threads (default: every core).
    #[arg(long)]
    threads: Option<usize>,
    /// The BVH build preset.
    #[arg(long, value_enum, default_value = "medium-build")]
    bvh: BvhArg,
    /// Normalise the mesh as `bake` does before tracing (`unit-cube` is its default), so that
    /// the rays of a camera list made for a bake meet the mesh where the bake's rays do. Rays,
    /// hits and the mesh that --write-mesh writes are then in the normalised frame.
    #[arg(long, value_enum, default_value = "none")]
    normalise: NormaliseArg,
    /// Also write the triangle soup that was traced (vertices.npy, faces.npy).
    #[arg(long)]
    write_mesh: bool,
    /// Trace the rays this many times and report the fastest pass.
    #[arg(long, default_value_t = 1)]
    repeat: usize,
    /// Read the files the mesh names wherever they are (trusted data only; see `bake`).
    #[arg(long)]
    trust_references: bool,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum DeviceArg {
    Cpu,
    Wgpu,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum KernelArg {
    Bvh,
    Camera,
}

/// The manifest's `normalisation` modes, for `raycast --normalise`.
#[derive(Clone, Copy, ValueEnum)]
enum NormaliseArg {
    None,
    UnitCube,
    Srn,
    UnitLongestSide,
}

impl From<NormaliseArg> for Normalisation {
    fn from(a: NormaliseArg) -> Normalisation {
        match a {
            NormaliseArg::None => Normalisation::None,
            NormaliseArg::UnitCube => Normalisation::UnitCube,
            NormaliseArg::Srn => Normalisation::Srn,
            NormaliseArg::UnitLongestSide => Normalisation::UnitLongestSide,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum BvhArg {
    FastestBuild,
    VeryFastBuild,
    FastBuild,
    MediumBuild,
    SlowBuild,
    VerySlowBuild,
}

impl BvhArg {
    fn preset(self) -> BvhPreset {
        match self {
            BvhArg::FastestBuild => BvhPreset::FastestBuild,
            BvhArg::VeryFastBuild => BvhPreset::VeryFastBuild,
            BvhArg::FastBuild => BvhPreset::FastBuild,
            BvhArg::MediumBuild => BvhPreset::MediumBuild,
            BvhArg::SlowBuild => BvhPreset::SlowBuild,
            BvhArg::VerySlowBuild => BvhPreset::VerySlowBuild,
        }
    }
}

pub fn cmd_raycast(a: RaycastArgs) -> Result<()> {
    if a.repeat == 0 {
        bail!("--repeat must be at least 1");
    }
    let refs = if a.trust_references {
        References::Trusted
    } else {
        References::MeshFolder
    };
    let mut mesh = Mesh::load_with(&a.mesh, &refs)?;
    mesh.normalise(a.normalise.into())?;
    // The rays: a file of them, or the pixel rays of a camera list.
    let (rays, cameras) = match (&a.rays, &a.cameras) {
        (Some(path), _) => {
            let (shape, rays) = npy::read_f32(path)?;
            if shape.len() == 2 && shape[0] > MAX_RAYCAST_RAYS {
                bail!(
                    "{}: {} rays, more than the {MAX_RAYCAST_RAYS} one run traces",
                    path.display(),
                    shape[0]
                );
            }
            if shape.len() != 2 || shape[1] != 6 {
                bail!(
                    "{}: expected float32 [N, 6] rays (origin, direction), got shape {shape:?}",
                    path.display()
                );
            }
            (rays, None)
        }
        (None, Some(path)) => {
            let list = CameraList::load(path)?;
            let poses = list
                .poses()
                .with_context(|| format!("camera list {}", path.display()))?;
            let k = list.intrinsics();
            let n = k.n_pixels() as u64 * poses.len() as u64;
            if n > MAX_RAYCAST_RAYS as u64 {
                bail!(
                    "camera list {}: {} views of {}x{} are {n} rays, more than the {MAX_RAYCAST_RAYS} one run traces",
                    path.display(),
                    poses.len(),
                    k.width,
                    k.height
                );
            }
            let mut rays = Vec::with_capacity(6 * k.n_pixels() * poses.len());
            for pose in &poses {
                let pixel = PixelRays::new(&k, pose);
                for y in 0..k.height {
                    for x in 0..k.width {
                        let r = pixel.ray(x, y);
                        rays.extend(r.origin.to_array().into_iter().chain(r.dir.to_array()));
                    }
                }
            }
            (rays, Some((k, poses)))
        }
        (None, None) => bail!("raycast needs --rays or --cameras"),
    };
    if a.kernel == KernelArg::Camera && cameras.is_none() {
        bail!("--kernel camera traces the pixel rays of a camera list: pass --cameras");
    }
    let n = rays.len() / 6;
    let pool = thread_pool(a.threads)?;
    let t0 = Instant::now();
    // What each kernel builds: the BVH, or the camera kernel's Morton sort of the triangles.
    let (caster, scene) = match a.kernel {
        KernelArg::Bvh => (
            Some(pool.install(|| RayCaster::build(&mesh.positions, &mesh.triangles, a.bvh.preset()))),
            None,
        ),
        KernelArg::Camera => (None, Some(pinhole::Scene::new(&mesh.positions, &mesh.triangles))),
    };
    let build_s = t0.elapsed().as_secs_f64();
    let tracer = match (&caster, &scene, &cameras) {
        (_, Some(scene), Some((k, poses))) => Tracer::Camera { scene, k: *k, poses },
        (Some(caster), _, _) => Tracer::Bvh(caster),
        _ => unreachable!("the camera kernel is refused without a camera list"),
    };
    let mut gpu_fields = serde_json::Value::Null;
    let (BatchHits { t, tri, bary }, best) = match (a.device, &caster) {
        (DeviceArg::Wgpu, Some(caster)) => {
            let (hits, best, fields) = trace_on_gpu(caster, &rays, a.repeat)?;
            gpu_fields = fields;
            (hits, best)
        }
        (DeviceArg::Wgpu, None) => bail!("--device wgpu runs the BVH kernel: leave out --kernel camera"),
        (DeviceArg::Cpu, _) => batch::trace(&pool, &tracer, &rays, a.repeat),
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    npy::write_f32(&a.out.join("t.npy"), &[n], &t)?;
    npy::write_i64(&a.out.join("tri.npy"), &[n], &tri)?;
    npy::write_f32(&a.out.join("bary.npy"), &[n, 2], &bary)?;
    if cameras.is_some() {
        npy::write_f32(&a.out.join("rays.npy"), &[n, 6], &rays)?;
    }
    if a.write_mesh {
        let v: Vec<f32> = mesh.positions.iter().flat_map(|p| p.to_array()).collect();
        let f: Vec<i32> = mesh.triangles.iter().flat_map(|t| t.map(|i| i as i32)).collect();
        npy::write_f32(&a.out.join("vertices.npy"), &[mesh.positions.len(), 3], &v)?;
        npy::write_i32(&a.out.join("faces.npy"), &[mesh.triangles.len(), 3], &f)?;
    }
    let mut summary = serde_json::json!({
        "rays": n, "hits": t.iter().filter(|x| x.is_finite()).count(), "triangles": mesh.triangles.len(),
        "threads": pool.current_num_threads(), "build_s": build_s,
        "kernel": match a.kernel { KernelArg::Bvh => "bvh", KernelArg::Camera => "camera" },
        "trace_s": best, "rays_per_s": n as f64 / best.max(1e-12),
    });
    // The BVH's preset and statistics, where one was built.
    if let Some(c) = &caster {
        let st = c.stats();
        let fields = serde_json::json!({
            "bvh": a.bvh.preset().name(),
            "bvh_nodes": st.nodes, "bvh_leaves": st.leaves, "bvh_packs": st.packs,
            "bvh_node_fill": st.node_fill, "bvh_pack_fill": st.pack_fill,
            "bvh_node_sah": st.node_sah, "bvh_pack_sah": st.pack_sah,
        });
        for (key, value) in fields.as_object().expect("an object") {
            summary[key] = value.clone();
        }
    }
    if let Some(fields) = gpu_fields.as_object() {
        for (key, value) in fields {
            summary[key] = value.clone();
        }
    }
    println!("{summary}");
    eprintln!(
        "{:.3} Mrays/s ({n} rays, {} threads, best of {})",
        n as f64 / best.max(1e-12) / 1e6,
        pool.current_num_threads(),
        a.repeat
    );
    Ok(())
}

/// The closest hits of `rays` on the process's GPU, best of `repeat` passes (each uploads the
/// rays and reads the hits back), with the adapter and the tree's upload time.
fn trace_on_gpu(caster: &RayCaster, rays: &[f32], repeat: usize) -> Result<(BatchHits, f64, serde_json::Value)> {
    let gpu = mesh2nerf::gpu::context().context("raycast --device wgpu")?;
    let t0 = Instant::now();
    let scene = gpu.upload(caster).context("uploading the BVH to the GPU")?;
    let upload_s = t0.elapsed().as_secs_f64();
    let rays: Vec<[f32; 6]> = rays
        .chunks_exact(6)
        .map(|r| r.try_into().expect("six floats"))
        .collect();
    let mut best = f64::INFINITY;
    let mut found = None;
    // One untimed pass first: the driver compiles the shader on its first dispatch.
    scene
        .hits(&rays[..rays.len().min(64)], 1)
        .context("tracing on the GPU")?;
    for _ in 0..repeat.max(1) {
        let start = Instant::now();
        let h = scene.hits(&rays, 1).context("tracing on the GPU")?;
        best = best.min(start.elapsed().as_secs_f64());
        found = Some(h);
    }
    let h = found.expect("at least one pass");
    let n = rays.len();
    let mut out = BatchHits {
        t: vec![f32::INFINITY; n],
        tri: vec![-1; n],
        bary: vec![0.0; 2 * n],
    };
    for i in 0..n {
        if let Some(hit) = h.ray(i).first() {
            out.t[i] = hit.t;
            out.tri[i] = hit.tri as i64;
            out.bary[2 * i] = hit.u;
            out.bary[2 * i + 1] = hit.v;
        }
    }
    let fields = serde_json::json!({"device": "wgpu", "adapter": gpu.adapter(), "upload_s": upload_s});
    Ok((out, best, fields))
}
