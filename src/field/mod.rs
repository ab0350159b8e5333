//! Radiance fields as tensors: the [`Field`] trait that training steps through and rendering
//! evaluates, the multiresolution hash-grid encoding (Instant-NGP's) as a fused CPU kernel with
//! its own backward pass ([`hashgrid`]), the same encoding as burn operations, fused and plain
//! ([`encoding`]), and the NGP model built on it ([`ngp`]); SSDNeRF's triplane lookup the same
//! way ([`triplane`], [`triplane_ops`]), its decoder ([`triplane_field`]) and both fused in one
//! CPU kernel ([`decoder_kernel`]); the fused hash grid and lookup on a GPU, in CubeCL (`cube`,
//! with the `gpu-train` or `gpu-cuda` feature). The one device choice of the program is
//! [`DeviceChoice`].

#[cfg(any(feature = "gpu-train", feature = "gpu-cuda"))]
pub mod cube;
#[cfg(feature = "gpu-cuda")]
pub mod cuda;
pub mod decoder_kernel;
pub mod encoding;
pub mod hashgrid;
pub mod ngp;
pub mod triplane;
pub mod triplane_field;
pub mod triplane_ops;

use burn::tensor::{Device, Tensor, TensorData};

pub use ngp::{sh4, SH_COEFFS};

use crate::render::BatchField;

/// What a field gives at a batch of points.
pub struct FieldOut {
    /// [N, 1] density (≥ 0).
    pub sigma: Tensor<2>,
    /// [N, 3] colour in [0, 1].
    pub rgb: Tensor<2>,
}

/// A radiance field as tensors: NGP implements it, and so will a triplane field.
pub trait Field {
    /// Density and colour at `points` seen along directions encoded as degree-4 SH.
    /// # Shapes
    /// `points`: [N, 3] world; `sh`: [N, 16]; returns σ [N, 1] and RGB [N, 3].
    fn forward(&self, points: Tensor<2>, sh: Tensor<2>) -> FieldOut;
    /// Density alone at `points` [N, 3]: σ [N, 1].
    fn sigma(&self, points: Tensor<2>) -> Tensor<2>;
    /// The device the field's parameters live on.
    fn device(&self) -> Device;
}

/// Where the program's tensors live: burn's CPU backend (`flex`); with the `gpu-train` feature
/// burn's wgpu backend (a GPU through Vulkan, Metal or DX12; the adapter wgpu prefers, or the
/// one `CUBECL_WGPU_DEFAULT_DEVICE` names); with `gpu-cuda` burn's CUDA backend on device 0.
/// The choice is made here and nowhere else.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum DeviceChoice {
    #[default]
    Cpu,
    #[cfg(feature = "gpu-train")]
    Wgpu,
    #[cfg(feature = "gpu-cuda")]
    Cuda,
}

impl DeviceChoice {
    /// The device for inference: rendering, evaluation, occupancy updates.
    pub fn inference(self) -> Device {
        match self {
            DeviceChoice::Cpu => Device::flex(),
            #[cfg(feature = "gpu-train")]
            DeviceChoice::Wgpu => Device::wgpu(burn::tensor::DeviceKind::DefaultDevice),
            #[cfg(feature = "gpu-cuda")]
            DeviceChoice::Cuda => Device::cuda(0),
        }
    }

    /// Its `--device` name, as reports record it.
    pub fn name(self) -> &'static str {
        match self {
            DeviceChoice::Cpu => "cpu",
            #[cfg(feature = "gpu-train")]
            DeviceChoice::Wgpu => "wgpu",
            #[cfg(feature = "gpu-cuda")]
            DeviceChoice::Cuda => "cuda",
        }
    }

    /// The device for training: the inference device with autodiff.
    pub fn training(self) -> Device {
        self.inference().autodiff()
    }
}

/// Whether `device` runs the whole triplane field (lookup and decoder) as one fused kernel: the
/// CPU backend does ([`decoder_kernel`]). The hash grid and the triplane lookup are fused on
/// every device (CubeCL kernels on a GPU, `cube`); on a GPU the decoder's matrix products
/// are burn's own.
pub fn fuses_triplane_field(device: &Device) -> bool {
    *device == Device::flex()
}

/// Any tensor field as a [`BatchField`] for rendering (inference: no autodiff).
pub struct TensorField<'a, F: Field> {
    pub field: &'a F,
}

impl<F: Field> BatchField for TensorField<'_, F> {
    fn density_and_color(&self, points: &[[f32; 3]], dirs: &[[f32; 3]]) -> (Vec<f32>, Vec<[f32; 3]>) {
        let device = self.field.device();
        let out = self
            .field
            .forward(points_tensor(points, &device), sh_tensor(dirs, &device));
        let rgb = to_vec(out.rgb);
        (
            to_vec(out.sigma),
            rgb.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        )
    }
}

/// Degree-4 SH of many directions as a [N, 16] tensor.
pub fn sh_tensor(dirs: &[[f32; 3]], device: &Device) -> Tensor<2> {
    let mut v = Vec::with_capacity(dirs.len() * SH_COEFFS);
    for d in dirs {
        v.extend_from_slice(&sh4(*d));
    }
    Tensor::from_data(TensorData::new(v, [dirs.len(), SH_COEFFS]), device)
}

/// A host [N, 3] point array as a tensor.
pub fn points_tensor(points: &[[f32; 3]], device: &Device) -> Tensor<2> {
    let flat: Vec<f32> = bytemuck::cast_slice(points).to_vec();
    Tensor::from_data(TensorData::new(flat, [points.len(), 3]), device)
}

/// A host array of `shape` values as a tensor.
pub fn tensor2(v: Vec<f32>, shape: [usize; 2], device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// A tensor's f32 values on the host, in row-major order.
pub fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 data")
}
