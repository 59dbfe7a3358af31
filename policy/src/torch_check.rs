//! A check that libtorch is linked and usable: its version, CUDA availability, and a
//! small matrix product computed by libtorch.

use serde::Serialize;

use crate::error::Result;

/// What libtorch reports about itself.
#[derive(Debug, Clone, Serialize)]
pub struct TorchInfo {
    /// Whether CUDA is available.
    pub cuda: bool,
    /// Number of CUDA devices.
    pub cuda_devices: i64,
    /// Whether cuDNN is available.
    pub cudnn: bool,
    /// Threads libtorch uses on the CPU.
    pub cpu_threads: i32,
    /// Result of a 2x2 matrix product computed by libtorch, `[[19, 22], [43, 50]]`.
    pub matmul_check: Vec<f32>,
}

/// Queries libtorch and runs a tiny computation.
pub fn torch_info() -> Result<TorchInfo> {
    let a = tch::Tensor::from_slice(&[1f32, 2.0, 3.0, 4.0]).f_reshape([2, 2])?;
    let b = tch::Tensor::from_slice(&[5f32, 6.0, 7.0, 8.0]).f_reshape([2, 2])?;
    let product = a.f_matmul(&b)?.f_flatten(0, -1)?;
    let matmul_check = Vec::<f32>::try_from(&product)?;
    Ok(TorchInfo {
        cuda: tch::Cuda::is_available(),
        cuda_devices: tch::Cuda::device_count(),
        cudnn: tch::Cuda::cudnn_is_available(),
        cpu_threads: tch::get_num_threads(),
        matmul_check,
    })
}
