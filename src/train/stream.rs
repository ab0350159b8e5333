//! Rays out of a baked scene's shards for training: every ray once per epoch, shuffled across
//! views, with bounded memory. The epoch's order is a seeded permutation of fixed-size chunks
//! of shard rows; `buffer_chunks` chunks are read at a time and their rays permuted together.
//! Memory holds at most `buffer_chunks × chunk_rays` rays, whatever the scene's size; the order
//! is a pure function of (seed, epoch).

use std::path::{Path, PathBuf};

pub use crate::dataset::shard::RayBatch;
use crate::dataset::shard::{ShardError, ShardReader};
use crate::dataset::{DatasetError, SceneRecord};
use crate::rng::Stream;

#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    #[error("{path}: {message}")]
    Scene { path: PathBuf, message: String },
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Shard(#[from] ShardError),
}

pub struct RayStream {
    shards: Vec<(PathBuf, usize)>,
    pub max_hits: usize,
    chunk_rays: usize,
    buffer_chunks: usize,
    seed: u64,
    /// Views whose rays are kept (`None`: all); indexed by view.
    views: Option<Vec<bool>>,
    /// Rays kept (`None`: all), from (origin, direction, hit distances).
    rays: Option<RayFilter>,
}

/// Which rays a stream keeps: called with a ray's origin, direction and its K hit distances.
pub type RayFilter = Box<dyn Fn(&[f32; 3], &[f32; 3], &[f32]) -> bool + Send + Sync>;

/// Seeded Fisher–Yates.
pub(crate) fn permute<T>(v: &mut [T], s: &Stream) {
    for i in (1..v.len()).rev() {
        let j = (s.uniform_f64(i as u64) * (i + 1) as f64) as usize;
        v.swap(i, j.min(i));
    }
}

impl RayStream {
    pub fn open(
        scene_dir: &Path,
        chunk_rays: usize,
        buffer_chunks: usize,
        seed: u64,
    ) -> Result<RayStream, StreamError> {
        if chunk_rays == 0 || buffer_chunks == 0 {
            return Err(StreamError::Scene {
                path: scene_dir.to_path_buf(),
                message: "chunk_rays and buffer_chunks must be positive".into(),
            });
        }
        let rec = SceneRecord::read(scene_dir)?;
        let shards = rec
            .shards
            .iter()
            .map(|s| SceneRecord::file_in(scene_dir, &s.file).map(|p| (p, s.rays as usize)))
            .collect::<Result<_, _>>()?;
        Ok(RayStream {
            shards,
            max_hits: rec.counts.max_hits as usize,
            chunk_rays,
            buffer_chunks,
            seed,
            views: None,
            rays: None,
        })
    }

    /// Keeps only the rays of the views marked true (held-out views are left out of training).
    pub fn with_views(mut self, keep: Vec<bool>) -> RayStream {
        self.views = Some(keep);
        self
    }

    /// Keeps only the rays `keep` accepts; batches are still full (`batch_rays` kept rays) and
    /// the order is still a pure function of (seed, epoch).
    pub fn with_ray_filter(mut self, keep: RayFilter) -> RayStream {
        self.rays = Some(keep);
        self
    }

    pub fn n_rays(&self) -> usize {
        self.shards.iter().map(|s| s.1).sum()
    }

    /// The most rays held in memory at once.
    pub fn buffer_rays(&self) -> usize {
        self.chunk_rays * self.buffer_chunks
    }

    /// Calls `f` with batches of `batch_rays` rays (the last may be shorter) covering every ray
    /// once, in the epoch's shuffled order.
    pub fn for_each_batch(
        &self,
        epoch: u64,
        batch_rays: usize,
        mut f: impl FnMut(&RayBatch),
    ) -> Result<(), StreamError> {
        let mut chunks: Vec<(usize, usize)> = Vec::new();
        for (s, (_, n)) in self.shards.iter().enumerate() {
            chunks.extend((0..*n).step_by(self.chunk_rays).map(|start| (s, start)));
        }
        permute(&mut chunks, &Stream::new(self.seed, 0x7374_7265_616d, epoch, 0));
        let mut readers: Vec<Option<ShardReader>> = (0..self.shards.len()).map(|_| None).collect();
        let mut pending = RayBatch::default();
        for (group_index, group) in chunks.chunks(self.buffer_chunks).enumerate() {
            let mut buf = RayBatch::default();
            for &(s, start) in group {
                let n = self.chunk_rays.min(self.shards[s].1 - start);
                if readers[s].is_none() {
                    let r = ShardReader::open(&self.shards[s].0)?;
                    // The rows this stream reads must be there with the format's columns (a
                    // shard that `train-scene` verified passes; this guards other callers).
                    r.check_ray_layout(self.max_hits)?;
                    if r.n_rows() != self.shards[s].1 {
                        return Err(StreamError::Scene {
                            path: self.shards[s].0.clone(),
                            message: format!("{} rays, its scene record says {}", r.n_rows(), self.shards[s].1),
                        });
                    }
                    readers[s] = Some(r);
                }
                let r = readers[s].as_mut().expect("opened above");
                r.read_rays(start, n, self.max_hits, &mut buf)?;
            }
            // Shuffle the buffer's rays together (an index permutation applied to every field).
            let mut order: Vec<usize> = (0..buf.len()).collect();
            permute(
                &mut order,
                &Stream::new(self.seed, 0x6275_6666, epoch, group_index as u64 + 1),
            );
            for i in order {
                if let Some(keep) = &self.views {
                    if !keep.get(buf.pixel[i][0] as usize).copied().unwrap_or(false) {
                        continue;
                    }
                }
                let hits = &buf.hit_t[i * self.max_hits..(i + 1) * self.max_hits];
                if let Some(keep) = &self.rays {
                    if !keep(&buf.origins[i], &buf.dirs[i], hits) {
                        continue;
                    }
                }
                pending.origins.push(buf.origins[i]);
                pending.dirs.push(buf.dirs[i]);
                pending.hit_t.extend_from_slice(hits);
                pending.hit_rgb.push(buf.hit_rgb[i]);
                pending.pixel.push(buf.pixel[i]);
                if pending.len() == batch_rays {
                    f(&pending);
                    pending = RayBatch::default();
                }
            }
        }
        if !pending.is_empty() {
            f(&pending);
        }
        Ok(())
    }
}
