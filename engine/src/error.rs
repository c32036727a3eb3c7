//! The engine's error type.

/// What can go wrong while preparing or running the decoder.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// An input whose size disagrees with the model configuration.
    #[error("input `{name}`: expected {expected} values, got {actual}")]
    InputShape {
        name: &'static str,
        expected: usize,
        actual: usize,
    },
    /// An input that contains NaN or infinity.
    #[error("input `{name}`: non-finite value at index {index}")]
    NonFiniteInput { name: &'static str, index: usize },
    /// The requested device is not available.
    #[error("{0}")]
    DeviceUnavailable(String),
    /// A GPU failure (validation, device loss, timeout, mapping).
    #[error("gpu: {0}")]
    Gpu(String),
    /// The GPU device was lost (driver reset, removal); rebuild the decoder.
    #[error("gpu device lost: {0}")]
    DeviceLost(String),
    /// A submission did not finish within the poll timeout.
    #[error("gpu: {during} did not finish within {seconds} s (hung or lost device)")]
    GpuTimeout {
        /// What was running.
        during: String,
        /// The timeout.
        seconds: f32,
    },
    /// A WGSL kernel failed to compile or its pipeline failed validation.
    #[error("gpu kernel {kernel}: {message}")]
    Shader {
        /// Kernel file and specialisation.
        kernel: String,
        /// The validation message.
        message: String,
    },
}
