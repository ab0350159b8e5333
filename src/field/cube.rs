//! The fused hash-grid and triplane-lookup kernels on burn's CubeCL backends (wgpu, CUDA): the
//! GPU versions of [`super::hashgrid`] and [`super::triplane`], written in CubeCL as burn writes
//! its own kernels, so that one source compiles to WGSL, SPIR-V or CUDA for the device a tensor
//! lives on. They are the backend extensions' `CubeBackend` implementations
//! ([`super::encoding::HashGridBackend`], [`super::triplane_ops::TriplaneBackend`]); the
//! `Autodiff` implementations that call them are the CPU kernels' own.
//!
//! - Forward: one thread per point. The hash grid's levels and the planes are unrolled at
//!   compile time; each output feature sums its corners in the CPU kernel's order.
//! - Backward: one thread per point, each corner's share added atomically into a zeroed
//!   gradient. This replaces the plain twin's gradient, burn's `select_assign`, which walks
//!   every point in a serial loop with one thread per table column. The order in which atomic
//!   adds land is not fixed, so the low bits of a sum can differ from one run to the next
//!   (the CPU kernel is deterministic).
//! - Where the device cannot add f32 atomically (WebGPU without `SHADER_FLOAT32_ATOMIC`), the
//!   backward reads the points and the output gradient back and runs the CPU kernel: the same
//!   gradient, deterministic, at the cost of two copies. A hash grid of more than 32 levels
//!   (none that this program makes) runs both passes so.

use burn::tensor::{DType, TensorData};
use burn_cubecl::ops::into_data_sync;
use burn_cubecl::ops::numeric::{empty_device_dtype, zeros};
use burn_cubecl::tensor::CubeTensor;
use cubecl::features::AtomicUsage;
use cubecl::ir::{ElemType, FloatKind, Type};
use cubecl::prelude::*;
use cubecl::{calculate_cube_count_elemwise, CubeDim};

use super::hashgrid::{HashGrid, HashGridConfig};
use super::triplane::Triplane;

/// Instant-NGP's hash primes (`hashgrid::PRIMES`); the first is 1.
const PRIME_Y: u32 = 2_654_435_761;
const PRIME_Z: u32 = 805_459_861;

/// Whether `t`'s device adds f32 atomically in its kernels.
pub fn adds_f32_atomically(t: &CubeTensor) -> bool {
    t.client
        .properties()
        .atomic_type_usage(Type::atomic(ElemType::Float(FloatKind::F32)))
        .contains(AtomicUsage::Add)
}

fn require_f32(t: &CubeTensor, what: &str) {
    assert_eq!(
        t.dtype,
        DType::F32,
        "the fused kernels work in f32: {what} is {:?}",
        t.dtype
    );
}

/// A host copy of a cube tensor's f32 values (the fallback's input).
fn host(t: CubeTensor) -> Vec<f32> {
    into_data_sync(t)
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("f32 data")
}

/// The fallback of the module docs: `cpu` (a CPU kernel) run on host copies of `a` and `b`,
/// its zeroed output of `shape` uploaded to their device.
fn on_host(
    a: CubeTensor,
    b: CubeTensor,
    shape: [usize; 2],
    cpu: impl FnOnce(&[[f32; 3]], &[f32], &mut [f32]),
) -> CubeTensor {
    use burn::backend::ops::FloatTensorOps;
    let device = a.device.clone();
    let (a, b) = (host(a), host(b));
    let mut out = vec![0.0f32; shape[0] * shape[1]];
    cpu(bytemuck::cast_slice(&a), &b, &mut out);
    <burn_cubecl::CubeBackend as FloatTensorOps<burn_cubecl::CubeBackend>>::float_from_data(
        TensorData::new(out, shape),
        &device,
    )
}

fn launch_shape(t: &CubeTensor, units: usize) -> (CubeCount, CubeDim) {
    let dim = CubeDim::new(&t.client, units.max(1));
    (calculate_cube_count_elemwise(&t.client, units.max(1), dim), dim)
}

/// Table entry of vertex (v0, v1, v2) on a level: hashed levels xor the primes' products and
/// keep the bits under `mask`; dense levels clamp to the last vertex and index x + y·r + z·r².
#[cube]
fn vertex_entry(v0: u32, v1: u32, v2: u32, resolution: u32, mask: u32, offset: u32, #[comptime] hashed: bool) -> u32 {
    let last = resolution - 1;
    let local = if hashed {
        // u32 products wrap on every CubeCL target, as the CPU kernel's wrapping_mul does.
        (v0 ^ (v1 * PRIME_Y) ^ (v2 * PRIME_Z)) & mask
    } else {
        min(v0, last) + min(v1, last) * resolution + min(v2, last) * resolution * resolution
    };
    local + offset
}

/// The corner `c` (bit d: +1 on axis d) of a point's cell: its entry and trilinear weight,
/// w = w_x · w_y · w_z in the CPU kernel's order.
#[cube]
#[allow(clippy::too_many_arguments)]
fn corner(
    base: (u32, u32, u32),
    frac: (f32, f32, f32),
    resolution: u32,
    mask: u32,
    offset: u32,
    #[comptime] c: u32,
    #[comptime] hashed: bool,
) -> (u32, f32) {
    let (b0, b1, b2) = base;
    let (f0, f1, f2) = frac;
    let mut v0 = b0;
    let mut w0 = 1.0 - f0;
    if comptime!(c & 1 != 0) {
        v0 = b0 + 1;
        w0 = f0;
    }
    let mut v1 = b1;
    let mut w1 = 1.0 - f1;
    if comptime!(c & 2 != 0) {
        v1 = b1 + 1;
        w1 = f1;
    }
    let mut v2 = b2;
    let mut w2 = 1.0 - f2;
    if comptime!(c & 4 != 0) {
        v2 = b2 + 1;
        w2 = f2;
    }
    (vertex_entry(v0, v1, v2, resolution, mask, offset, hashed), w0 * w1 * w2)
}

/// Point `n` of a [N, 3] tensor, read through its strides.
#[cube]
fn load_point(points: &Tensor<f32>, n: usize) -> (f32, f32, f32) {
    let at = n * points.stride(0);
    let col = points.stride(1);
    (points[at], points[at + col], points[at + 2 * col])
}

/// A point's cell on a level of scale `scale`: x clamped to [0, 1], x · scale + 0.5, its floor
/// and the fraction past it.
#[cube]
fn cell(x: (f32, f32, f32), scale: f32) -> ((u32, u32, u32), (f32, f32, f32)) {
    let (x0, x1, x2) = x;
    let p0 = x0.clamp(0.0, 1.0) * scale + 0.5;
    let p1 = x1.clamp(0.0, 1.0) * scale + 0.5;
    let p2 = x2.clamp(0.0, 1.0) * scale + 0.5;
    let (g0, g1, g2) = (p0.floor(), p1.floor(), p2.floor());
    (
        (u32::cast_from(g0), u32::cast_from(g1), u32::cast_from(g2)),
        (p0 - g0, p1 - g1, p2 - g2),
    )
}

/// The levels of a grid as kernel arguments: scale, resolution, hash mask (size − 1) and offset
/// each, and the hashed ones as a bit mask (compiled in).
struct LevelArgs {
    scales: SequenceArg<f32>,
    resolutions: SequenceArg<u32>,
    masks: SequenceArg<u32>,
    offsets: SequenceArg<u32>,
    hashed: u32,
}

/// The most levels the GPU kernels compile in (the hashed ones are a 32-bit mask); a grid with
/// more runs the CPU kernel on host copies.
const MAX_GPU_LEVELS: usize = 32;

fn level_args(grid: &HashGrid) -> LevelArgs {
    assert!(
        grid.levels.len() <= MAX_GPU_LEVELS,
        "the GPU hash grid takes at most 32 levels"
    );
    let mut args = LevelArgs {
        scales: SequenceArg::new(),
        resolutions: SequenceArg::new(),
        masks: SequenceArg::new(),
        offsets: SequenceArg::new(),
        hashed: 0,
    };
    for (l, level) in grid.levels.iter().enumerate() {
        args.scales.push(level.scale);
        args.resolutions.push(level.resolution);
        args.masks.push(level.size - 1);
        args.offsets.push(level.offset);
        args.hashed |= (level.hashed as u32) << l;
    }
    args
}

#[cube(launch)]
#[allow(clippy::too_many_arguments)]
fn hashgrid_forward_kernel(
    points: &Tensor<f32>,
    table: &Tensor<f32>,
    out: &mut Tensor<f32>,
    scales: Sequence<f32>,
    resolutions: Sequence<u32>,
    masks: Sequence<u32>,
    offsets: Sequence<u32>,
    n_points: usize,
    #[comptime] hashed: u32,
    #[comptime] n_levels: usize,
    #[comptime] n_features: usize,
) {
    let n = ABSOLUTE_POS;
    if n >= n_points {
        terminate!();
    }
    let (out_row, out_col) = (out.stride(0), out.stride(1));
    let x = load_point(points, n);
    #[unroll]
    for l in 0..n_levels {
        let is_hashed = comptime!((hashed >> l) & 1 == 1);
        let (base, frac) = cell(x, scales[l]);
        // Each corner once, its weight applied to every feature (zeroed registers, summed in the
        // CPU kernel's corner order).
        let mut acc = Array::<f32>::new(n_features);
        #[unroll]
        for c in 0..8u32 {
            let (entry, w) = corner(base, frac, resolutions[l], masks[l], offsets[l], c, is_hashed);
            let row = entry as usize * table.stride(0);
            #[unroll]
            for k in 0..n_features {
                acc[k] += w * table[row + k * table.stride(1)];
            }
        }
        #[unroll]
        for k in 0..n_features {
            out[n * out_row + (l * n_features + k) * out_col] = acc[k];
        }
    }
}

#[cube(launch)]
#[allow(clippy::too_many_arguments)]
fn hashgrid_backward_kernel(
    points: &Tensor<f32>,
    grad_out: &Tensor<f32>,
    grad_table: &mut Tensor<Atomic<f32>>,
    scales: Sequence<f32>,
    resolutions: Sequence<u32>,
    masks: Sequence<u32>,
    offsets: Sequence<u32>,
    n_points: usize,
    #[comptime] hashed: u32,
    #[comptime] n_levels: usize,
    #[comptime] n_features: usize,
) {
    let n = ABSOLUTE_POS;
    if n >= n_points {
        terminate!();
    }
    let x = load_point(points, n);
    #[unroll]
    for l in 0..n_levels {
        let is_hashed = comptime!((hashed >> l) & 1 == 1);
        let (base, frac) = cell(x, scales[l]);
        let mut go = Array::<f32>::new(n_features);
        #[unroll]
        for k in 0..n_features {
            go[k] = grad_out[n * grad_out.stride(0) + (l * n_features + k) * grad_out.stride(1)];
        }
        #[unroll]
        for c in 0..8u32 {
            let (entry, w) = corner(base, frac, resolutions[l], masks[l], offsets[l], c, is_hashed);
            let row = entry as usize * grad_table.stride(0);
            #[unroll]
            for k in 0..n_features {
                grad_table[row + k * grad_table.stride(1)].fetch_add(w * go[k]);
            }
        }
    }
}

/// The hash grid's forward on the GPU: features [N, n_levels·F] of `points` [N, 3] from
/// `table` [n_entries, F].
pub fn hashgrid_forward(points: CubeTensor, table: CubeTensor, config: HashGridConfig) -> CubeTensor {
    require_f32(&points, "points");
    require_f32(&table, "the table");
    let grid = HashGrid::new(config);
    let f = config.n_features_per_level as usize;
    let n = points.meta.shape()[0];
    assert_eq!(points.meta.shape()[1], 3, "points must be [N, 3]");
    assert_eq!(
        (table.meta.shape()[0], table.meta.shape()[1]),
        (grid.n_entries as usize, f),
        "table has the wrong size"
    );
    let out = empty_device_dtype(
        points.client.clone(),
        points.device.clone(),
        [n, grid.n_output_dims()].into(),
        DType::F32,
    );
    if n == 0 {
        return out;
    }
    if grid.levels.len() > MAX_GPU_LEVELS {
        return on_host(points, table, [n, grid.n_output_dims()], |p, t, out| {
            grid.forward(p, t, out)
        });
    }
    let args = level_args(&grid);
    let (count, dim) = launch_shape(&points, n);
    hashgrid_forward_kernel::launch(
        &points.client.clone(),
        count,
        dim,
        points.into_tensor_arg(),
        table.into_tensor_arg(),
        out.clone().into_tensor_arg(),
        args.scales,
        args.resolutions,
        args.masks,
        args.offsets,
        n,
        args.hashed,
        grid.levels.len(),
        f,
    );
    out
}

/// ∂L/∂table [n_entries, F] from ∂L/∂features [N, n_levels·F], atomically where the device
/// can, else on the host (module docs).
pub fn hashgrid_backward(points: CubeTensor, grad_out: CubeTensor, config: HashGridConfig) -> CubeTensor {
    hashgrid_backward_with(points, grad_out, config, None)
}

/// [`hashgrid_backward`] with the atomic path forced on or off (`None`: as the device allows);
/// the tests run both.
fn hashgrid_backward_with(
    points: CubeTensor,
    grad_out: CubeTensor,
    config: HashGridConfig,
    atomics: Option<bool>,
) -> CubeTensor {
    require_f32(&points, "points");
    require_f32(&grad_out, "the output gradient");
    let grid = HashGrid::new(config);
    let f = config.n_features_per_level as usize;
    let n = points.meta.shape()[0];
    assert_eq!(
        (grad_out.meta.shape()[0], grad_out.meta.shape()[1]),
        (n, grid.n_output_dims()),
        "output gradient has the wrong size"
    );
    let shape = [grid.n_entries as usize, f];
    if n == 0 {
        return zeros(points.device.clone(), shape.into(), DType::F32);
    }
    if !atomics.unwrap_or_else(|| adds_f32_atomically(&points)) || grid.levels.len() > MAX_GPU_LEVELS {
        return on_host(points, grad_out, shape, |p, g, grad| grid.backward(p, g, grad));
    }
    let grad = zeros(points.device.clone(), shape.into(), DType::F32);
    let args = level_args(&grid);
    let (count, dim) = launch_shape(&points, n);
    hashgrid_backward_kernel::launch(
        &points.client.clone(),
        count,
        dim,
        points.into_tensor_arg(),
        grad_out.into_tensor_arg(),
        grad.clone().into_tensor_arg(),
        args.scales,
        args.resolutions,
        args.masks,
        args.offsets,
        n,
        args.hashed,
        grid.levels.len(),
        f,
    );
    grad
}

/// Four texel indices and their four weights.
type Taps = ((u32, u32, u32, u32), (f32, f32, f32, f32));

/// The four taps of plane coordinates (a, b) on an R-texel plane, as
/// [`Triplane::taps`] computes them: (row · R + column, weight), the second tap clamped to the
/// last texel.
#[cube]
fn plane_taps(a: f32, b: f32, resolution: u32) -> Taps {
    let r = f32::cast_from(resolution);
    let u = (((a + 1.0) * r - 1.0) / 2.0).clamp(0.0, r - 1.0);
    let v = (((b + 1.0) * r - 1.0) / 2.0).clamp(0.0, r - 1.0);
    let (u0, v0) = (u.floor(), v.floor());
    let (wu, wv) = (u - u0, v - v0);
    let last = resolution - 1;
    // Clamped again, so that a NaN coordinate (which survives `clamp`, and whose cast each
    // target defines its own way) still reads a texel of the plane.
    let (c0, r0) = (min(u32::cast_from(u0), last), min(u32::cast_from(v0), last));
    let (c1, r1) = (min(c0 + 1, last), min(r0 + 1, last));
    (
        (
            r0 * resolution + c0,
            r0 * resolution + c1,
            r1 * resolution + c0,
            r1 * resolution + c1,
        ),
        ((1.0 - wv) * (1.0 - wu), (1.0 - wv) * wu, wv * (1.0 - wu), wv * wu),
    )
}

/// A point's two coordinates on plane `p` (xy, xz, yz: `triplane::PLANE_AXES`).
#[cube]
fn plane_coords(x: (f32, f32, f32), #[comptime] p: u32) -> (f32, f32) {
    let (x0, x1, x2) = x;
    let mut ab = (x0, x1);
    if comptime!(p == 1) {
        ab = (x0, x2);
    }
    if comptime!(p == 2) {
        ab = (x1, x2);
    }
    ab
}

#[cube(launch)]
fn triplane_forward_kernel(
    points: &Tensor<f32>,
    planes: &Tensor<f32>,
    out: &mut Tensor<f32>,
    n_points: usize,
    per_scene: usize,
    resolution: u32,
    #[comptime] channels: usize,
) {
    let n = ABSOLUTE_POS;
    if n >= n_points {
        terminate!();
    }
    let (out_row, out_col) = (out.stride(0), out.stride(1));
    let x = load_point(points, n);
    let rr = resolution as usize * resolution as usize;
    let scene = planes.stride(0) * (n / per_scene);
    let inner = planes.stride(1);
    #[unroll]
    for p in 0..3u32 {
        let (a, b) = plane_coords(x, p);
        let (t, w) = plane_taps(a, b, resolution);
        let (t0, t1, t2, t3) = t;
        let (w0, w1, w2, w3) = w;
        #[unroll]
        for c in 0..channels {
            let texels = scene + (p as usize * channels + c) * rr * inner;
            let mut acc = 0.0f32;
            acc += w0 * planes[texels + t0 as usize * inner];
            acc += w1 * planes[texels + t1 as usize * inner];
            acc += w2 * planes[texels + t2 as usize * inner];
            acc += w3 * planes[texels + t3 as usize * inner];
            out[n * out_row + (c * 3 + p as usize) * out_col] = acc;
        }
    }
}

#[cube(launch)]
fn triplane_backward_kernel(
    points: &Tensor<f32>,
    grad_out: &Tensor<f32>,
    grad_planes: &mut Tensor<Atomic<f32>>,
    n_points: usize,
    per_scene: usize,
    resolution: u32,
    #[comptime] channels: usize,
) {
    let n = ABSOLUTE_POS;
    if n >= n_points {
        terminate!();
    }
    let x = load_point(points, n);
    let rr = resolution as usize * resolution as usize;
    let scene = grad_planes.stride(0) * (n / per_scene);
    let inner = grad_planes.stride(1);
    #[unroll]
    for p in 0..3u32 {
        let (a, b) = plane_coords(x, p);
        let (t, w) = plane_taps(a, b, resolution);
        let (t0, t1, t2, t3) = t;
        let (w0, w1, w2, w3) = w;
        #[unroll]
        for c in 0..channels {
            let go = grad_out[n * grad_out.stride(0) + (c * 3 + p as usize) * grad_out.stride(1)];
            let texels = scene + (p as usize * channels + c) * rr * inner;
            grad_planes[texels + t0 as usize * inner].fetch_add(w0 * go);
            grad_planes[texels + t1 as usize * inner].fetch_add(w1 * go);
            grad_planes[texels + t2 as usize * inner].fetch_add(w2 * go);
            grad_planes[texels + t3 as usize * inner].fetch_add(w3 * go);
        }
    }
}

fn per_scene(tri: Triplane, n_points: usize, planes_shape: &[usize], scenes: usize) -> usize {
    assert_eq!(planes_shape, [scenes, tri.scene_len()], "planes must be [S, 3·C·R²]");
    assert!(
        scenes > 0 && n_points.is_multiple_of(scenes),
        "{n_points} points do not split evenly over {scenes} scenes"
    );
    (n_points / scenes).max(1)
}

/// The triplane lookup's forward on the GPU: features [S·M, 3·C] of `points` [S·M, 3] from
/// `planes` [S, 3·C·R²].
pub fn triplane_forward(points: CubeTensor, planes: CubeTensor, tri: Triplane, scenes: usize) -> CubeTensor {
    require_f32(&points, "points");
    require_f32(&planes, "the planes");
    let n = points.meta.shape()[0];
    assert_eq!(points.meta.shape()[1], 3, "points must be [N, 3]");
    let m = per_scene(tri, n, planes.meta.shape(), scenes);
    let out = empty_device_dtype(
        points.client.clone(),
        points.device.clone(),
        [n, tri.n_features()].into(),
        DType::F32,
    );
    if n == 0 {
        return out;
    }
    let (count, dim) = launch_shape(&points, n);
    triplane_forward_kernel::launch(
        &points.client.clone(),
        count,
        dim,
        points.into_tensor_arg(),
        planes.into_tensor_arg(),
        out.clone().into_tensor_arg(),
        n,
        m,
        tri.resolution as u32,
        tri.channels,
    );
    out
}

/// ∂L/∂planes [S, 3·C·R²] from ∂L/∂features [S·M, 3·C], atomically where the device can, else
/// on the host (module docs).
pub fn triplane_backward(points: CubeTensor, grad_out: CubeTensor, tri: Triplane, scenes: usize) -> CubeTensor {
    triplane_backward_with(points, grad_out, tri, scenes, None)
}

/// [`triplane_backward`] with the atomic path forced on or off (`None`: as the device allows).
fn triplane_backward_with(
    points: CubeTensor,
    grad_out: CubeTensor,
    tri: Triplane,
    scenes: usize,
    atomics: Option<bool>,
) -> CubeTensor {
    require_f32(&points, "points");
    require_f32(&grad_out, "the output gradient");
    let n = points.meta.shape()[0];
    assert_eq!(
        (grad_out.meta.shape()[0], grad_out.meta.shape()[1]),
        (n, tri.n_features()),
        "output gradient has the wrong size"
    );
    let shape = [scenes, tri.scene_len()];
    let m = per_scene(tri, n, &shape, scenes);
    if n == 0 {
        return zeros(points.device.clone(), shape.into(), DType::F32);
    }
    if !atomics.unwrap_or_else(|| adds_f32_atomically(&points)) {
        return on_host(points, grad_out, shape, |p, g, grad| tri.backward(p, g, grad));
    }
    let grad = zeros(points.device.clone(), shape.into(), DType::F32);
    let (count, dim) = launch_shape(&points, n);
    triplane_backward_kernel::launch(
        &points.client.clone(),
        count,
        dim,
        points.into_tensor_arg(),
        grad_out.into_tensor_arg(),
        grad.clone().into_tensor_arg(),
        n,
        m,
        tri.resolution as u32,
        tri.channels,
    );
    grad
}

#[cfg(all(test, feature = "gpu-train"))]
mod tests {
    //! Each GPU kernel against its CPU kernel, values and gradients, on whatever adapter wgpu
    //! finds (lavapipe in `make test`); both backward paths, atomic and host, where the device
    //! has atomics. Without an adapter the tests say so and pass, unless MESH2NERF_REQUIRE_GPU
    //! is set.

    use super::*;
    use crate::field::encoding::encode;
    use crate::field::to_vec;
    use crate::field::triplane_ops::lookup;
    use crate::rng::Stream;
    use burn::backend::ops::FloatTensorOps;
    use burn::tensor::{Device, DeviceKind, Tensor};
    use burn_cubecl::CubeBackend;

    fn gpu(test: &str) -> Option<(Device, cubecl::Device)> {
        if let Err(e) = crate::gpu::context() {
            let why = crate::error::chain(&e);
            assert!(e.no_adapter(), "{test}: {why}");
            assert!(
                std::env::var_os("MESH2NERF_REQUIRE_GPU").is_none(),
                "{test}: MESH2NERF_REQUIRE_GPU is set, but {why}"
            );
            eprintln!("{test}: skipped: {why}");
            return None;
        }
        let device = Device::wgpu(DeviceKind::DefaultDevice);
        match device.as_dispatch() {
            burn::backend::DispatchDevice::Cube(d) => {
                let cube = d.clone();
                Some((device, cube))
            }
            other => panic!("{test}: wgpu's device is not a CubeCL one: {other:?}"),
        }
    }

    /// The backward paths to test on `cube`: the host's, and the atomic one where the device
    /// has f32 atomic add (said on stderr where it has not).
    fn backward_paths(cube: &cubecl::Device) -> Vec<bool> {
        if adds_f32_atomically(&up(&[0.0; 3], [1, 3], cube)) {
            vec![false, true]
        } else {
            eprintln!("this device has no f32 atomic add: its atomic backward path is not tested");
            vec![false]
        }
    }

    fn random(n: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
        let s = Stream::new(seed, 0, 0, 0);
        (0..n).map(|i| lo + (hi - lo) * s.uniform(i as u64)).collect()
    }

    fn up(v: &[f32], shape: [usize; 2], device: &cubecl::Device) -> CubeTensor {
        <CubeBackend as FloatTensorOps<CubeBackend>>::float_from_data(TensorData::new(v.to_vec(), shape), device)
    }

    /// The largest |a − b| / max(1, |b|): atomic sums land in any order, so gradients are
    /// compared relative to their size.
    fn worst(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs() / y.abs().max(1.0))
            .fold(0.0, f32::max)
    }

    /// Output and gradient of L = Σ out · g through burn's autodiff on `device`.
    fn autodiff(
        f: impl Fn(Tensor<2>, Tensor<2>) -> Tensor<2>,
        device: &Device,
        points: (&[f32], [usize; 2]),
        params: (&[f32], [usize; 2]),
        g: (&[f32], [usize; 2]),
    ) -> (Vec<f32>, Vec<f32>) {
        let device = device.clone().autodiff();
        let t = |(v, s): (&[f32], [usize; 2])| Tensor::<2>::from_data(TensorData::new(v.to_vec(), s), &device);
        let p = t(params).require_grad();
        // The points as a transposed view of a [3, N] tensor (strides 1 and N), so that the
        // kernels' stride arithmetic is exercised, not only the contiguous layout.
        let (v, [n, _]) = points;
        let columns: Vec<f32> = (0..3).flat_map(|d| (0..n).map(move |i| v[3 * i + d])).collect();
        let points = Tensor::<2>::from_data(TensorData::new(columns, [3, n]), &device).swap_dims(0, 1);
        let out = f(points, p.clone());
        let grads = (out.clone() * t(g)).sum().backward();
        (to_vec(out.inner()), to_vec(p.grad(&grads).expect("differentiated")))
    }

    #[test]
    fn the_gpu_hash_grid_matches_the_cpu_kernel_in_values_and_gradients() {
        let Some((device, cube)) = gpu("the_gpu_hash_grid_matches_the_cpu_kernel_in_values_and_gradients") else {
            return;
        };
        // Dense and hashed levels, 2 and 4 features, points on, inside and outside the cube; 32
        // levels (the hashed mask's last bit), and 40, past what the kernels compile in, which
        // run on the host.
        for (config, seed) in [
            (HashGridConfig::with_finest(8, 2, 12, 4, 128.0), 1),
            (HashGridConfig::with_finest(5, 4, 10, 8, 64.0), 2),
            (HashGridConfig::ngp(512.0), 3),
            (HashGridConfig::with_finest(32, 2, 10, 2, 256.0), 4),
            (HashGridConfig::with_finest(40, 2, 10, 2, 256.0), 5),
        ] {
            let grid = HashGrid::new(config);
            assert!(grid.levels.iter().any(|l| l.hashed) && grid.levels.iter().any(|l| !l.hashed));
            let (n, dims, f) = (700, grid.n_output_dims(), config.n_features_per_level as usize);
            let mut points = random(3 * n, seed, -0.05, 1.05);
            points[..6].copy_from_slice(&[0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
            let table = random(grid.n_params(), seed + 10, -1.0, 1.0);
            let g = random(n * dims, seed + 20, -1.0, 1.0);
            let mut want_out = vec![0.0; n * dims];
            grid.forward(bytemuck::cast_slice(&points), &table, &mut want_out);
            let mut want_grad = vec![0.0; grid.n_params()];
            grid.backward(bytemuck::cast_slice(&points), &g, &mut want_grad);
            assert!(
                want_grad.iter().filter(|v| **v != 0.0).count() > 2 * n,
                "touched entries"
            );

            let tshape = [grid.n_entries as usize, f];
            let out = host(hashgrid_forward(
                up(&points, [n, 3], &cube),
                up(&table, tshape, &cube),
                config,
            ));
            assert!(worst(&out, &want_out) <= 1e-5, "forward: {}", worst(&out, &want_out));
            for atomics in backward_paths(&cube) {
                let grad = host(hashgrid_backward_with(
                    up(&points, [n, 3], &cube),
                    up(&g, [n, dims], &cube),
                    config,
                    Some(atomics),
                ));
                if atomics && grid.levels.len() <= MAX_GPU_LEVELS {
                    assert!(
                        worst(&grad, &want_grad) <= 1e-5,
                        "backward (atomics): {}",
                        worst(&grad, &want_grad)
                    );
                } else {
                    // The host runs the CPU kernel itself: the same bits.
                    assert!(grad == want_grad, "backward on the host");
                }
            }
            // No points: no features, and a zero gradient.
            let none = hashgrid_forward(up(&[], [0, 3], &cube), up(&table, tshape, &cube), config);
            assert_eq!((none.meta.shape()[0], none.meta.shape()[1]), (0, dims));
            let zero = host(hashgrid_backward(
                up(&[], [0, 3], &cube),
                up(&[], [0, dims], &cube),
                config,
            ));
            assert!(zero.len() == grid.n_params() && zero.iter().all(|v| *v == 0.0));
            // Through burn's dispatch and autodiff, as the NGP field calls it.
            let (out, grad) = autodiff(
                |p, t| encode(p, t, config),
                &device,
                (&points, [n, 3]),
                (&table, tshape),
                (&g, [n, dims]),
            );
            assert!(worst(&out, &want_out) <= 1e-5 && worst(&grad, &want_grad) <= 1e-5);
        }
    }

    #[test]
    fn the_gpu_triplane_lookup_matches_the_cpu_kernel_in_values_and_gradients() {
        let Some((device, cube)) = gpu("the_gpu_triplane_lookup_matches_the_cpu_kernel_in_values_and_gradients") else {
            return;
        };
        for (tri, scenes, seed) in [
            (
                Triplane {
                    channels: 6,
                    resolution: 32,
                },
                3,
                1,
            ),
            (
                Triplane {
                    channels: 2,
                    resolution: 5,
                },
                1,
                2,
            ),
        ] {
            let (m, nf) = (400, tri.n_features());
            let n = scenes * m;
            // Inside and past the planes' border, and exactly on it.
            let mut points = random(3 * n, seed, -1.1, 1.1);
            points[..6].copy_from_slice(&[-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]);
            let planes = random(scenes * tri.scene_len(), seed + 10, -1.0, 1.0);
            let g = random(n * nf, seed + 20, -1.0, 1.0);
            let mut want_out = vec![0.0; n * nf];
            tri.forward(bytemuck::cast_slice(&points), &planes, &mut want_out);
            let mut want_grad = vec![0.0; planes.len()];
            tri.backward(bytemuck::cast_slice(&points), &g, &mut want_grad);

            let pshape = [scenes, tri.scene_len()];
            let out = host(triplane_forward(
                up(&points, [n, 3], &cube),
                up(&planes, pshape, &cube),
                tri,
                scenes,
            ));
            assert!(worst(&out, &want_out) <= 1e-5, "forward: {}", worst(&out, &want_out));
            for atomics in backward_paths(&cube) {
                let grad = host(triplane_backward_with(
                    up(&points, [n, 3], &cube),
                    up(&g, [n, nf], &cube),
                    tri,
                    scenes,
                    Some(atomics),
                ));
                assert!(
                    atomics || grad == want_grad,
                    "backward on the host: the CPU kernel's bits"
                );
                assert!(
                    worst(&grad, &want_grad) <= 1e-5,
                    "backward (atomics {atomics}): {}",
                    worst(&grad, &want_grad)
                );
            }
            let (out, grad) = autodiff(
                |p, pl| lookup(p, pl, tri),
                &device,
                (&points, [n, 3]),
                (&planes, pshape),
                (&g, [n, nf]),
            );
            assert!(worst(&out, &want_out) <= 1e-5 && worst(&grad, &want_grad) <= 1e-5);
        }
    }
}
