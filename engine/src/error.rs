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
    /// A step produced NaN or infinity: the weights or inputs are out of
    /// the model's numeric range. `stage` is the first traced stage that
    /// holds one (a [`crate::Trace`] name).
    #[error(
        "non-finite output: stage `{stage}` has a NaN or infinite value at index {index} (weights or inputs out of range)"
    )]
    NonFiniteOutput { stage: &'static str, index: usize },
    /// An executor returned a number of actions other than `chunk × joints`.
    #[error("output `actions`: expected {expected} values, got {actual}")]
    OutputShape { expected: usize, actual: usize },
    /// An engine option outside its range.
    #[error("option `{name}`: {value} is out of range (expected {expected})")]
    InvalidOption {
        name: &'static str,
        value: String,
        expected: String,
    },
    /// The CPU path's worker pool could not be started.
    #[error("cannot start {threads} CPU worker threads: {message}")]
    CpuThreads { threads: usize, message: String },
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
