//! Whether burn's CUDA backend can run here, asked before it is used: the backend loads the
//! CUDA driver and NVRTC (which compiles its kernels) at run time and panics where either is
//! missing or no device answers. [`probe`] asks the same libraries the same way (through
//! cudarc, burn's own binding, with burn's features) and says which part is missing.

/// Why `--device cuda` cannot run on this machine.
#[derive(Debug, Clone, thiserror::Error)]
pub enum CudaError {
    #[error(
        "the CUDA driver library (libcuda.so) does not load: an NVIDIA GPU and its driver are needed \
         (--device wgpu takes any Vulkan, Metal or DX12 adapter; --device cpu none)"
    )]
    NoDriver,
    #[error(
        "NVRTC (libnvrtc.so), which burn's CUDA backend compiles its kernels with, does not load: \
         install the CUDA toolkit's NVRTC or put its folder on LD_LIBRARY_PATH"
    )]
    NoNvrtc,
    #[error("the CUDA driver does not start: {0}")]
    Driver(String),
    #[error("the CUDA driver sees no device")]
    NoDevice,
}

/// The name of CUDA device 0 (the one `--device cuda` uses; `CUDA_VISIBLE_DEVICES` picks it),
/// or why there is none.
pub fn probe() -> Result<String, CudaError> {
    // SAFETY: both only try to open the libraries (libloading), and call nothing in them.
    if !unsafe { cudarc::driver::sys::is_culib_present() } {
        return Err(CudaError::NoDriver);
    }
    if !unsafe { cudarc::nvrtc::sys::is_culib_present() } {
        return Err(CudaError::NoNvrtc);
    }
    use cudarc::driver::result;
    let driver = |e: cudarc::driver::DriverError| CudaError::Driver(e.to_string());
    result::init().map_err(driver)?;
    if result::device::get_count().map_err(driver)? < 1 {
        return Err(CudaError::NoDevice);
    }
    let dev = result::device::get(0).map_err(driver)?;
    result::device::get_name(dev).map_err(driver)
}
