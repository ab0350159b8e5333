//! The ray caster's queries on a GPU: [`RayCaster::closest`]'s and [`RayCaster::hits`]'
//! answers for a batch of rays, computed by one compute shader (`shaders/raycast.wgsl`) through
//! wgpu over the same 8-wide tree the CPU builds, uploaded as it is ([`RayCaster::gpu_words`]).
//!
//! Behind the `gpu` feature (on by default; the bake-only build leaves it out). Any Vulkan, Metal
//! or DX12 adapter serves, Mesa's lavapipe (a Vulkan driver on the CPU) included, which is how
//! the tests run it on a machine with no GPU. Where wgpu finds no adapter, [`context`] says so and
//! the CPU path is unchanged.
//!
//! The hits agree with the CPU's up to the shader's float rules (the shader's header says which);
//! tests/stage_one/gpu.rs measures the agreement on real meshes.

use crate::raycast::{Hit, RayCaster};

/// The most hits a ray may ask the GPU for (the shader's `K_MAX`).
pub const K_MAX: usize = 16;
/// The shader's traversal stack (`STACK`): entries, and so the deepest tree it takes.
const STACK: usize = 128;

#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    #[error("this build has no GPU support (build with the `gpu` feature, which is on by default)")]
    NotBuilt,
    #[error(
        "no GPU adapter found ({0}); a Vulkan driver is needed (on Debian, mesa-vulkan-drivers gives \
         lavapipe, which runs on the CPU)"
    )]
    NoAdapter(String),
    #[error("cannot open the GPU device {adapter}: {message}")]
    Device { adapter: String, message: String },
    #[error("{k} hits a ray were asked for; the GPU query keeps at most {K_MAX}")]
    TooManyHits { k: usize },
    #[error("the BVH is {depth} levels deep; the GPU traversal's stack holds at most {max} levels")]
    TooDeep { depth: usize, max: usize },
    #[error("the BVH needs a {bytes}-byte buffer; the GPU {adapter} takes at most {max}")]
    TooLarge { bytes: u64, max: u64, adapter: String },
    #[error("the GPU failed: {0}")]
    Failed(String),
    /// Opening the process's GPU failed (the first failure, as it was said then).
    #[error("{message}")]
    Unavailable { no_adapter: bool, message: String },
}

impl GpuError {
    /// Whether this says that the machine has no GPU adapter (rather than that one failed).
    pub fn no_adapter(&self) -> bool {
        match self {
            GpuError::NoAdapter(_) | GpuError::NotBuilt => true,
            GpuError::Unavailable { no_adapter, .. } => *no_adapter,
            _ => false,
        }
    }
}

/// The hits of a batch of rays: ray i's `count[i]` hits, closest first, in
/// `hits[i * k..][..count[i]]`.
pub struct Hits {
    pub k: usize,
    pub hits: Vec<Hit>,
    pub count: Vec<u8>,
}

impl Hits {
    pub fn ray(&self, i: usize) -> &[Hit] {
        &self.hits[i * self.k..i * self.k + self.count[i] as usize]
    }

    pub fn len(&self) -> usize {
        self.count.len()
    }

    pub fn is_empty(&self) -> bool {
        self.count.is_empty()
    }
}

/// The deepest tree (node levels below the root) the shader's stack takes: each inner node on
/// the way down is popped and pushes up to eight children, so a tree of depth d holds at most
/// 7·(d + 1) + 1 entries at once, the CPU's `stack_len`.
pub fn max_depth() -> usize {
    (STACK - 1) / (crate::raycast::WIDTH - 1) - 1
}

#[cfg(feature = "gpu")]
mod wgpu_impl;
#[cfg(feature = "gpu")]
pub use wgpu_impl::{context, Gpu, GpuScene};

/// Without the `gpu` feature: no context, and so no scene.
#[cfg(not(feature = "gpu"))]
pub fn context() -> Result<&'static Gpu, GpuError> {
    Err(GpuError::NotBuilt)
}

#[cfg(not(feature = "gpu"))]
pub enum Gpu {}

#[cfg(not(feature = "gpu"))]
impl Gpu {
    pub fn adapter(&self) -> &str {
        match *self {}
    }

    pub fn upload(&self, _caster: &RayCaster) -> Result<GpuScene, GpuError> {
        match *self {}
    }
}

#[cfg(not(feature = "gpu"))]
pub enum GpuScene {}

#[cfg(not(feature = "gpu"))]
impl GpuScene {
    pub fn hits(&self, _rays: &[[f32; 6]], _k: usize) -> Result<Hits, GpuError> {
        match *self {}
    }
}

/// Decodes the shader's output slots (t bits, triangle id, u bits, v bits) into [`Hits`].
#[cfg_attr(not(feature = "gpu"), allow(dead_code))]
fn decode(words: &[u32], k: usize, n: usize) -> Hits {
    let mut hits = Vec::with_capacity(n * k);
    let mut count = Vec::with_capacity(n);
    for slots in words.chunks_exact(4 * k).take(n) {
        let mut c = 0u8;
        for s in slots.chunks_exact(4) {
            let h = Hit {
                t: f32::from_bits(s[0]),
                tri: s[1],
                u: f32::from_bits(s[2]),
                v: f32::from_bits(s[3]),
            };
            if h.tri != u32::MAX {
                c += 1;
            }
            hits.push(h);
        }
        count.push(c);
    }
    Hits { k, hits, count }
}

/// Checks what a query asks against what the shader holds.
#[cfg_attr(not(feature = "gpu"), allow(dead_code))]
fn check_k(k: usize) -> Result<(), GpuError> {
    if k == 0 || k > K_MAX {
        return Err(GpuError::TooManyHits { k });
    }
    Ok(())
}

/// Refuses a tree deeper than the shader's stack.
#[cfg_attr(not(feature = "gpu"), allow(dead_code))]
fn check_depth(caster: &RayCaster) -> Result<(), GpuError> {
    let depth = caster.depth();
    if depth > max_depth() {
        return Err(GpuError::TooDeep {
            depth,
            max: max_depth(),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_stack_holds_its_deepest_tree() {
        let need = |d: usize| (crate::raycast::WIDTH - 1) * (d + 1) + 1;
        let d = max_depth();
        assert!(need(d) <= STACK && need(d + 1) > STACK, "{d}");
    }

    #[test]
    fn decode_counts_the_slots_before_the_first_empty_one() {
        let w = [1.0f32.to_bits(), 7, 0, 0, 2.0f32.to_bits(), u32::MAX, 0, 0];
        let h = decode(&w, 2, 1);
        assert_eq!(h.count, vec![1]);
        assert_eq!(h.ray(0)[0].tri, 7);
        assert!(check_k(0).is_err() && check_k(K_MAX + 1).is_err() && check_k(K_MAX).is_ok());
    }
}
