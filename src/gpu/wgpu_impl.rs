//! The wgpu side of [`super`]: one device and pipeline per process, one upload per mesh, one
//! dispatch per batch of rays.

use std::sync::{Mutex, OnceLock};

use futures::executor::block_on;
use wgpu::util::DeviceExt;

use super::{check_depth, check_k, decode, GpuError, Hits};
use crate::raycast::RayCaster;

const SHADER: &str = include_str!("../../shaders/raycast.wgsl");
/// The shader's workgroup size.
const GROUP: u32 = 64;
/// Rays per dispatch at most: bounds the ray and hit buffers (16 MiB of rays, 8 MiB per hit a
/// ray) whatever the batch.
const CHUNK: usize = 1 << 19;

/// The errors wgpu reports outside any error scope (a lost device, say): kept here instead of
/// wgpu's default handler, which panics, and turned into the next call's error.
static UNCAPTURED: Mutex<Option<String>> = Mutex::new(None);

/// Runs `f` inside validation, out-of-memory and internal error scopes, and returns the first
/// error any of them caught, or one reported outside them meanwhile.
fn scoped<T>(device: &wgpu::Device, what: &str, f: impl FnOnce() -> T) -> Result<T, GpuError> {
    let scopes = [
        device.push_error_scope(wgpu::ErrorFilter::Validation),
        device.push_error_scope(wgpu::ErrorFilter::OutOfMemory),
        device.push_error_scope(wgpu::ErrorFilter::Internal),
    ];
    let out = f();
    let mut first = None;
    // Popped innermost first.
    for scope in scopes.into_iter().rev() {
        if let Some(e) = block_on(scope.pop()) {
            first.get_or_insert(e.to_string());
        }
    }
    if let Some(e) = UNCAPTURED.lock().unwrap_or_else(|e| e.into_inner()).take() {
        first.get_or_insert(e);
    }
    match first {
        Some(e) => Err(GpuError::Failed(format!("{what}: {e}"))),
        None => Ok(out),
    }
}

/// The process's GPU: its device, queue and the query's pipeline.
pub struct Gpu {
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    adapter: String,
    max_binding: u64,
}

/// The process's GPU, or why there is none: whether no adapter was found, and the message.
static CONTEXT: OnceLock<Result<Gpu, (bool, String)>> = OnceLock::new();

/// The process's GPU, opened on first use: the adapter wgpu picks by default, or the one that
/// wgpu's variables choose (`WGPU_BACKEND`, `WGPU_ADAPTER_NAME`, `WGPU_POWER_PREF`), with the
/// shader compiled.
pub fn context() -> Result<&'static Gpu, GpuError> {
    let opened =
        CONTEXT.get_or_init(|| open().map_err(|e| (matches!(e, GpuError::NoAdapter(_)), crate::error::chain(&e))));
    match opened {
        Ok(g) => Ok(g),
        Err((no_adapter, message)) => Err(GpuError::Unavailable {
            no_adapter: *no_adapter,
            message: message.clone(),
        }),
    }
}

fn open() -> Result<Gpu, GpuError> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapter = block_on(wgpu::util::initialize_adapter_from_env_or_default(&instance, None))
        .map_err(|e| GpuError::NoAdapter(e.to_string()))?;
    let info = adapter.get_info();
    let name = format!("{} ({:?}, {})", info.name, info.backend, info.driver);
    let limits = adapter.limits();
    let (device, queue) = block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("mesh2nerf raycast"),
        required_features: wgpu::Features::empty(),
        // The adapter's own limits: the largest storage buffers it allows (a mesh of millions of
        // triangles needs more than WebGPU's default 128 MiB).
        required_limits: limits.clone(),
        ..Default::default()
    }))
    .map_err(|e| GpuError::Device {
        adapter: name.clone(),
        message: e.to_string(),
    })?;
    device.on_uncaptured_error(std::sync::Arc::new(|e: wgpu::Error| {
        UNCAPTURED
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get_or_insert(e.to_string());
    }));
    let pipeline = scoped(&device, "shaders/raycast.wgsl", || {
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("shaders/raycast.wgsl"),
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some("raycast"),
            layout: None,
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        })
    })
    .map_err(|e| GpuError::Device {
        adapter: name.clone(),
        message: e.to_string(),
    })?;
    let layout = pipeline.get_bind_group_layout(0);
    Ok(Gpu {
        device,
        queue,
        pipeline,
        layout,
        adapter: name,
        max_binding: limits.max_storage_buffer_binding_size.min(limits.max_buffer_size),
    })
}

impl Gpu {
    /// The adapter's name, backend and driver.
    pub fn adapter(&self) -> &str {
        &self.adapter
    }

    /// Uploads a caster's tree.
    pub fn upload(&'static self, caster: &RayCaster) -> Result<GpuScene, GpuError> {
        check_depth(caster)?;
        let (nodes, packs) = caster.gpu_words();
        let n_nodes = (nodes.len() / 56) as u32;
        let buffer = |label: &str, words: &[u32]| -> Result<wgpu::Buffer, GpuError> {
            let bytes = (words.len() * 4) as u64;
            if bytes > self.max_binding {
                return Err(GpuError::TooLarge {
                    bytes,
                    max: self.max_binding,
                    adapter: self.adapter.clone(),
                });
            }
            // A binding may not be empty: an empty tree gets one zero pack (never read).
            let zeros = [0u32; 56];
            let contents: &[u32] = if words.is_empty() { &zeros } else { words };
            Ok(self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: bytemuck::cast_slice(contents),
                usage: wgpu::BufferUsages::STORAGE,
            }))
        };
        let (nodes, packs) = scoped(&self.device, "uploading the BVH", || {
            (buffer("nodes", &nodes), buffer("packs", &packs))
        })?;
        Ok(GpuScene {
            gpu: self,
            nodes: nodes?,
            packs: packs?,
            n_nodes,
            scratch: Mutex::new(None),
        })
    }
}

/// One mesh's tree on the GPU.
pub struct GpuScene {
    gpu: &'static Gpu,
    nodes: wgpu::Buffer,
    packs: wgpu::Buffer,
    n_nodes: u32,
    /// The ray, hit and read-back buffers of the last batch, reused while large enough.
    scratch: Mutex<Option<Scratch>>,
}

struct Scratch {
    rays: wgpu::Buffer,
    hits: wgpu::Buffer,
    read: wgpu::Buffer,
    params: wgpu::Buffer,
    bind: wgpu::BindGroup,
    /// Rays and hit slots the buffers hold.
    rays_cap: usize,
    slots_cap: usize,
}

impl GpuScene {
    /// The first `k` distinct hits of each ray (origin and direction, six floats), t in (0, ∞):
    /// `k` = 1 is [`RayCaster::closest`]'s query, more is [`RayCaster::hits`]'.
    pub fn hits(&self, rays: &[[f32; 6]], k: usize) -> Result<Hits, GpuError> {
        check_k(k)?;
        let mut out = Hits {
            k,
            hits: Vec::with_capacity(rays.len() * k),
            count: Vec::with_capacity(rays.len()),
        };
        let mut guard = self.scratch.lock().unwrap_or_else(|e| e.into_inner());
        // One dispatch's rays (32 bytes each) and hit slots (16 bytes each) must fit a binding.
        let per_ray = (16 * k as u64).max(32);
        let per_dispatch = CHUNK.min((self.gpu.max_binding / per_ray).max(1) as usize);
        for chunk in rays.chunks(per_dispatch) {
            let part = self.dispatch(&mut guard, chunk, k)?;
            out.hits.extend_from_slice(&part.hits);
            out.count.extend_from_slice(&part.count);
        }
        Ok(out)
    }

    fn dispatch(&self, scratch: &mut Option<Scratch>, rays: &[[f32; 6]], k: usize) -> Result<Hits, GpuError> {
        let g = self.gpu;
        let n = rays.len();
        if n == 0 {
            return Ok(decode(&[], k, 0));
        }
        let slots = n * k;
        if scratch.as_ref().is_none_or(|s| s.rays_cap < n || s.slots_cap < slots) {
            *scratch = None;
            let made = scoped(&self.gpu.device, "making the ray buffers", || {
                self.scratch_for(n.max(1024), slots.max(1024 * k))
            })?;
            *scratch = Some(made);
        }
        let s = scratch.as_ref().expect("made above");
        // A ray without a finite, non-zero direction (or with a non-finite origin) meets nothing,
        // as on the CPU; the shader gets a harmless stand-in and its answer is dropped.
        let valid: Vec<bool> = rays
            .iter()
            .map(|r| r.iter().all(|x| x.is_finite()) && r[3..].iter().any(|&x| x != 0.0))
            .collect();
        let mut words = Vec::with_capacity(8 * n);
        for (r, &ok) in rays.iter().zip(&valid) {
            let r = if ok { *r } else { [0.0, 0.0, 0.0, 1.0, 0.0, 0.0] };
            words.extend_from_slice(&[r[0], r[1], r[2], 0.0, r[3], r[4], r[5], 0.0]);
        }
        let groups = (n as u32).div_ceil(GROUP);
        let gx = groups.min(65_535);
        let gy = groups.div_ceil(gx);
        let params = [n as u32, k as u32, gx * GROUP, self.n_nodes];
        let bytes = (slots * 16) as u64;
        scoped(&g.device, "tracing on the GPU", || {
            g.queue.write_buffer(&s.rays, 0, bytemuck::cast_slice(&words));
            g.queue.write_buffer(&s.params, 0, bytemuck::cast_slice(&params));
            let mut encoder = g
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("raycast") });
            {
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("raycast"),
                    timestamp_writes: None,
                });
                pass.set_pipeline(&g.pipeline);
                pass.set_bind_group(0, &s.bind, &[]);
                pass.dispatch_workgroups(gx, gy, 1);
            }
            encoder.copy_buffer_to_buffer(&s.hits, 0, &s.read, 0, bytes);
            g.queue.submit(Some(encoder.finish()));
        })?;
        let slice = s.read.slice(..bytes);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        let waited = g
            .device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| GpuError::Failed(e.to_string()))
            .and_then(|_| rx.recv().map_err(|e| GpuError::Failed(e.to_string())))
            .and_then(|r| r.map_err(|e| GpuError::Failed(format!("reading the hits back: {e}"))));
        let mapped = waited.is_ok();
        let decoded = waited.and_then(|()| {
            let view = slice
                .get_mapped_range()
                .map_err(|e| GpuError::Failed(format!("reading the hits back: {e}")))?;
            Ok(decode(bytemuck::cast_slice(&view), k, n))
        });
        // Unmapped on every path, or the next batch could not map it again.
        if mapped {
            s.read.unmap();
        }
        let mut hits = decoded?;
        for (i, ok) in valid.iter().enumerate() {
            if !ok {
                hits.count[i] = 0;
            }
        }
        Ok(hits)
    }

    fn scratch_for(&self, rays_cap: usize, slots_cap: usize) -> Scratch {
        let d = &self.gpu.device;
        let buffer = |label: &str, size: u64, usage: wgpu::BufferUsages| {
            d.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size,
                usage,
                mapped_at_creation: false,
            })
        };
        use wgpu::BufferUsages as U;
        let rays = buffer("rays", (rays_cap * 32) as u64, U::STORAGE | U::COPY_DST);
        let hits = buffer("hits", (slots_cap * 16) as u64, U::STORAGE | U::COPY_SRC);
        let read = buffer("hits read-back", (slots_cap * 16) as u64, U::MAP_READ | U::COPY_DST);
        let params = buffer("params", 16, U::UNIFORM | U::COPY_DST);
        fn entry(binding: u32, b: &wgpu::Buffer) -> wgpu::BindGroupEntry<'_> {
            wgpu::BindGroupEntry {
                binding,
                resource: b.as_entire_binding(),
            }
        }
        let bind = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("raycast"),
            layout: &self.gpu.layout,
            entries: &[
                entry(0, &self.nodes),
                entry(1, &self.packs),
                entry(2, &rays),
                entry(3, &hits),
                entry(4, &params),
            ],
        });
        Scratch {
            rays,
            hits,
            read,
            params,
            bind,
            rays_cap,
            slots_cap,
        }
    }
}

#[cfg(test)]
mod tests {
    /// The shader parses and validates as WGSL (naga, as wgpu does before any driver sees it),
    /// with no adapter needed.
    #[test]
    fn the_shader_is_valid_wgsl() {
        use wgpu::naga;
        let module = naga::front::wgsl::parse_str(super::SHADER)
            .unwrap_or_else(|e| panic!("{}", e.emit_to_string(super::SHADER)));
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::empty())
            .validate(&module)
            .unwrap_or_else(|e| panic!("{}", e.emit_to_string(super::SHADER)));
        assert!(module.entry_points.iter().any(|e| e.name == "main"));
    }
}
