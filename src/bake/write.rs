//! Writing a scene: its views traced shard by shard (each view's tiles in parallel), then the
//! per-view files and the shard, streamed from the tiles' buffers into the scene's stage.

use std::collections::BTreeMap;
use std::sync::Mutex;
use std::time::Instant;

use rayon::prelude::*;

use super::trace::{HitFinder, SceneCtx, TileOut, ViewPrep, BAND_SCRATCH, TILE_ROWS};
use super::{Progress, SceneError};
use crate::camera::{CameraList, PixelRays};
use crate::dataset::shard;
use crate::dataset::store::Stage;
use crate::dataset::{files, Counts, ShardRecord, TimeParts};
use crate::manifest::{FloatDtype, Layout, ScenePlan};
use crate::raycast::pinhole;
use crate::rng::RNG_NAME;

/// What [`write_scene`] traced and wrote.
pub(super) struct Written {
    pub shards: Vec<ShardRecord>,
    pub counts: Counts,
    pub trace_s: f64,
    pub write_s: f64,
    pub parts: TimeParts,
}

/// Traces all views shard by shard and puts every file of the scene into `stage`.
pub(super) fn write_scene(
    ctx: &SceneCtx,
    scene: &ScenePlan,
    mesh: &super::MeshId,
    stage: &impl Stage,
    progress: &dyn Progress,
) -> Result<Written, SceneError> {
    let c = ctx.config;
    let k = ctx.k;
    let n_views = scene.poses.len();
    let depth_renderer = c.layouts.contains(&Layout::DepthRenderer);
    let srn = c.layouts.contains(&Layout::Srn);
    if srn {
        stage.put("intrinsics.txt", files::srn_intrinsics_text(&k).as_bytes())?;
    }
    if depth_renderer {
        stage.put("cam_K.txt", files::cam_k_text(&k).as_bytes())?;
    }
    // The camera list in the `--cameras` format, so a Blender script can render the same views.
    let cams = serde_json::to_string_pretty(&CameraList::from_poses(&k, &scene.poses)).expect("cameras serialise");
    stage.put("cameras.json", cams.as_bytes())?;

    let views_per_shard = (c.shard_max_rays / k.n_pixels().max(1)).max(1);
    let (mut trace_s, mut write_s) = (0.0, 0.0);
    let mut parts = TimeParts::default();
    let mut shards = Vec::new();
    let mut counts = Counts {
        views: n_views,
        rays: 0,
        hit_rays: 0,
        samples_per_ray: c.schedule.n_samples(),
        max_hits: c.max_hits,
    };
    // Tile buffers live across shards: refilled in place rather than reallocated.
    let mut outs: Vec<TileOut> = Vec::new();
    // The camera kernel's binnings, one per view being traced (about one per thread), kept
    // across views and shards. Binning every view of a shard at once held 16 binnings, about
    // 40 MB on the Stanford bunny (peak RSS 150 -> 106 MB at one thread without them) and
    // hundreds of MB on a mesh of millions of triangles.
    let spare_bins: Mutex<Vec<pinhole::View>> = Mutex::new(Vec::new());
    let tiles_per_view = k.height.div_ceil(TILE_ROWS) as usize;
    for (shard_index, first_view) in (0..n_views).step_by(views_per_shard).enumerate() {
        let views = first_view..(first_view + views_per_shard).min(n_views);
        let t0 = Instant::now();
        // 1. Each view of the shard in parallel: for the camera kernel, its triangles sorted
        // into its tiles' bands; then its tiles, also in parallel, in row order.
        outs.resize_with(views.len() * tiles_per_view, TileOut::default);
        // On the GPU, the hits of the whole shard's rays in one batch first.
        let gpu_hits = match &ctx.hits {
            HitFinder::Gpu(g) => {
                let t = Instant::now();
                let mut rays = Vec::with_capacity(views.len() * k.n_pixels());
                for v in views.clone() {
                    let pr = PixelRays::new(&k, &scene.poses[v]);
                    for y in 0..k.height {
                        for x in 0..k.width {
                            let r = pr.ray(x, y);
                            rays.push([r.origin.x, r.origin.y, r.origin.z, r.dir.x, r.dir.y, r.dir.z]);
                        }
                    }
                }
                let found = g.hits(&rays, c.max_hits as usize).map_err(SceneError::Gpu)?;
                parts.hits_cpu_s += t.elapsed().as_secs_f64();
                Some(found)
            }
            _ => None,
        };
        outs.par_chunks_mut(tiles_per_view)
            .zip(views.clone().into_par_iter())
            .for_each(|(view_outs, v)| {
                let bins = match &ctx.hits {
                    HitFinder::Camera(kernel_scene) => {
                        let spare = spare_bins.lock().unwrap_or_else(|e| e.into_inner()).pop();
                        let mut b = spare.unwrap_or_else(|| pinhole::View::new(&k, TILE_ROWS));
                        b.bin(kernel_scene, &k, &scene.poses[v]);
                        Some(b)
                    }
                    HitFinder::Bvh(_) | HitFinder::Gpu(_) => None,
                };
                let prep = match (&bins, &gpu_hits) {
                    (Some(b), _) => ViewPrep::Bins(b),
                    (None, Some(hits)) => ViewPrep::Gpu {
                        hits,
                        first: (v - first_view) * k.n_pixels(),
                    },
                    (None, None) => ViewPrep::None,
                };
                view_outs.par_iter_mut().enumerate().for_each(|(tile, o)| {
                    let y0 = tile as u32 * TILE_ROWS;
                    let y1 = (y0 + TILE_ROWS).min(k.height);
                    BAND_SCRATCH.with_borrow_mut(|band| ctx.trace_tile(v, y0, y1, prep, band, o));
                    progress.rays_done(((y1 - y0) * k.width) as u64);
                });
                if let Some(b) = bins {
                    spare_bins.lock().unwrap_or_else(|e| e.into_inner()).push(b);
                }
            });
        trace_s += t0.elapsed().as_secs_f64();
        for t in &outs {
            parts.hits_cpu_s += t.hits_s;
            parts.shade_samples_cpu_s += t.tile_s - t.hits_s;
        }
        // Supervision must be finite as stored: a shininess or light that gives an infinite
        // colour fails the scene here, naming the first pixel, instead of writing inf.
        for (i, t) in outs.iter().enumerate() {
            if let Some((x, y, rgb, normal)) = t.non_finite {
                return Err(SceneError::NonFinite {
                    view: views.start + i / tiles_per_view,
                    x,
                    y,
                    rgb: rgb.to_array(),
                    normal: normal.to_array(),
                    dtype: c.color_dtype,
                });
            }
        }

        // 2. Per-view files, in parallel over views.
        let t1 = Instant::now();
        views
            .clone()
            .into_par_iter()
            .map(|v| {
                let i = v - first_view;
                let view_tiles = &outs[i * tiles_per_view..(i + 1) * tiles_per_view];
                // Sized up front: flat_map gives no exact size, and growing reallocates and faults.
                let kmax = c.max_hits as usize;
                let mut rgb: Vec<f32> = Vec::with_capacity(3 * k.n_pixels());
                let mut depth: Vec<f32> = Vec::with_capacity(k.n_pixels());
                for t in view_tiles {
                    rgb.extend_from_slice(&t.rgb);
                    depth.extend(t.hit_t.chunks_exact(kmax).map(|h| h[0]));
                }
                let pose = &scene.poses[v];
                let encode = |file: String| move |source| SceneError::Encode { file, source };
                let png = files::png16(k.width, k.height, &rgb).map_err(encode(format!("view {v}'s colour PNG")))?;
                if depth_renderer {
                    stage.put(&format!("color_{v:03}.png"), &png)?;
                    let exr = format!("depth_{v:03}.exr");
                    let bytes = files::depth_exr(k.width, k.height, &depth).map_err(encode(exr.clone()))?;
                    stage.put(&exr, &bytes)?;
                    stage.put(&format!("cam_RT_{v:03}.txt"), files::cam_rt_text(pose).as_bytes())?;
                }
                if srn {
                    stage.put(&format!("rgb/{v:06}.png"), &png)?;
                    stage.put(&format!("pose/{v:06}.txt"), files::srn_pose_text(pose).as_bytes())?;
                }
                Ok(())
            })
            .collect::<Result<Vec<()>, SceneError>>()?;
        let t2 = Instant::now();
        parts.view_files_s += (t2 - t1).as_secs_f64();

        // 3. The shard, streamed from the tiles in ray order: no shard-sized buffer is built.
        let kmax = c.max_hits as usize;
        let n_rays: usize = outs.iter().map(|t| t.hit_t.len() / kmax).sum();
        let color = match c.color_dtype {
            FloatDtype::F16 => shard::Dtype::F16,
            FloatDtype::F32 => shard::Dtype::F32,
        };
        let outs = &outs;
        let source =
            |name: &str, cols: usize, dtype: shard::Dtype, field: fn(&TileOut) -> &[f32]| shard::TensorSource {
                name: name.into(),
                dtype,
                shape: vec![n_rays, cols],
                chunks: Box::new(move |emit: &mut dyn FnMut(&[u8])| {
                    for t in outs {
                        tile_bytes(field(t), dtype, emit);
                    }
                }),
            };
        // Format 3: the views' cameras, once per view; every ray's pixel, origin and direction
        // follow from them (ShardReader::read_geometry). Format 2: those three per ray.
        let cam2world: Vec<f64> = scene.poses[views.clone()]
            .iter()
            .flat_map(|p| p.rows().into_iter().flatten())
            .collect();
        let mut tensors = match c.shard_format {
            2 => vec![
                source("origins", 3, shard::Dtype::F32, |t| &t.origins),
                source("dirs", 3, shard::Dtype::F32, |t| &t.dirs),
                shard::TensorSource {
                    name: "pixel".into(),
                    dtype: shard::Dtype::U32,
                    shape: vec![n_rays, 3],
                    chunks: Box::new(move |emit: &mut dyn FnMut(&[u8])| {
                        outs.iter().for_each(|t| emit(bytemuck::cast_slice(&t.pixel)))
                    }),
                },
            ],
            _ => vec![shard::TensorSource {
                name: shard::VIEW_CAM2WORLD.into(),
                dtype: shard::Dtype::F64,
                shape: vec![views.len(), 4, 4],
                chunks: Box::new(|emit: &mut dyn FnMut(&[u8])| emit(bytemuck::cast_slice(&cam2world))),
            }],
        };
        tensors.extend([
            source("hit_t", kmax, shard::Dtype::F32, |t| &t.hit_t),
            source("hit_rgb", 3, color, |t| &t.rgb),
            source("hit_normal", 3, color, |t| &t.normal),
            shard::TensorSource {
                name: "sample_alpha".into(),
                dtype: shard::Dtype::U8,
                shape: vec![n_rays, c.schedule.n_samples().div_ceil(8)],
                chunks: Box::new(move |emit: &mut dyn FnMut(&[u8])| outs.iter().for_each(|t| emit(&t.alpha))),
            },
        ]);
        if c.store_sample_t {
            tensors.push(source("sample_t", c.schedule.n_samples(), shard::Dtype::F32, |t| {
                &t.sample_t
            }));
        }
        let meta = shard_metadata(ctx, scene, mesh, views.start, views.len());
        let file = format!("shards/shard_{shard_index:04}.safetensors");
        let written = stage.put_shard(&file, &tensors, meta)?;
        write_s += t1.elapsed().as_secs_f64();
        parts.shards_s += t2.elapsed().as_secs_f64();
        shards.push(ShardRecord {
            file,
            first_view: views.start,
            n_views: views.len(),
            rays: n_rays as u64,
            bytes: written.bytes,
            data_blake3: written.data_blake3,
            header_blake3: Some(written.header_blake3),
        });
        counts.rays += n_rays as u64;
        counts.hit_rays += outs.iter().map(|t| t.n_hit).sum::<u64>();
        progress.views_done(views.len());
    }
    Ok(Written {
        shards,
        counts,
        trace_s,
        write_s,
        parts,
    })
}

/// Little-endian bytes of one tile's values as `dtype` (F32 is the memory itself, F16 converted).
pub(super) fn tile_bytes(values: &[f32], dtype: shard::Dtype, emit: &mut dyn FnMut(&[u8])) {
    const _: () = assert!(cfg!(target_endian = "little"), "shards are little-endian");
    match dtype {
        shard::Dtype::F32 => emit(bytemuck::cast_slice(values)),
        shard::Dtype::F16 => {
            // The slice conversion checks for F16C once, not once per value (`f16::from_f32`
            // did); both round to nearest even.
            use half::slice::HalfFloatSliceExt;
            let mut halves = vec![half::f16::ZERO; values.len()];
            halves.convert_from_f32_slice(values);
            let bits: &[u16] = halves.reinterpret_cast();
            emit(bytemuck::cast_slice(bits));
        }
        other => unreachable!("float tensors only, got {other:?}"),
    }
}

/// The shard header's metadata: everything a consumer needs to interpret and regenerate it.
fn shard_metadata(
    ctx: &SceneCtx,
    scene: &ScenePlan,
    mesh: &super::MeshId,
    first_view: usize,
    n_views: usize,
) -> BTreeMap<String, String> {
    let c = ctx.config;
    let json = |v: serde_json::Value| v.to_string();
    let mut m = BTreeMap::new();
    m.insert("format".into(), shard::format_name(c.shard_format).into());
    if c.shard_format >= 3 {
        m.insert(
            "ray_order".into(),
            "every pixel of each view in turn, y * width + x; origin and direction from view_cam2world and intrinsics"
                .into(),
        );
    }
    m.insert("scene".into(), scene.name.clone());
    m.insert("mesh".into(), mesh.key.to_string());
    m.insert("mesh_sha256".into(), mesh.sha256.to_string());
    m.insert(
        "config".into(),
        json(serde_json::to_value(c).expect("config serialises")),
    );
    m.insert(
        "views".into(),
        json(serde_json::json!({"first": first_view, "count": n_views})),
    );
    m.insert(
        "intrinsics".into(),
        json(serde_json::to_value(ctx.k).expect("intrinsics serialise")),
    );
    m.insert("thickness".into(), c.schedule.thickness.to_string());
    m.insert(
        "schedule".into(),
        json(serde_json::to_value(c.schedule).expect("schedule serialises")),
    );
    m.insert(
        "shading".into(),
        json(serde_json::to_value(c.shading).expect("shading serialises")),
    );
    m.insert(
        "background".into(),
        json(serde_json::to_value(c.background).expect("serialises")),
    );
    m.insert("rng".into(), RNG_NAME.into());
    m.insert(
        "rng_key".into(),
        json(serde_json::json!({"seed": c.sample_seed, "scene": ctx.scene_key.to_string(), "scene_hash": "fnv1a64(scene name)", "view": "pixel[0]", "pixel": "y * width + x"})),
    );
    m.insert("bound".into(), c.bound.to_string());
    m.insert("alpha_bit_order".into(), "little".into());
    m
}
