//! The engine's error type.

/// What can go wrong while preparing or running the decoder.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// A caller's input whose size disagrees with the model configuration.
    #[error("input `{name}`: expected {expected} values, got {actual}")]
    InputShape {
        name: &'static str,
        expected: usize,
        actual: usize,
    },
    /// An op or a planned step called with operands of the wrong size (a
    /// buffer, a weight or a map that disagrees with the model plan). Both
    /// executors report the same mistake with this variant: it is a bug in
    /// the caller or inconsistent weights, never bad user input (that is
    /// [`EngineError::InputShape`]).
    #[error("{op}: {operand}: expected {expected}, got {actual}")]
    Shape {
        /// The op or step, e.g. `conv2d`, `mamba`, `backbone`.
        op: &'static str,
        /// The operand or size that disagrees, e.g. `input values`.
        operand: &'static str,
        /// The size it needs (`usize::MAX` where that size overflows).
        expected: usize,
        /// The size it has.
        actual: usize,
    },
    /// Weights that disagree with the model plan of their configuration
    /// (assembled in code rather than loaded): refused before packing.
    #[error("weights disagree with the model plan: {0}")]
    Weights(#[from] autograsp_loaders::WeightsMismatch),
    /// A configuration outside the loaders' limits (one not read from a
    /// checkpoint, which validates it): no plan exists for it.
    #[error("model configuration: {0}")]
    Config(#[from] autograsp_loaders::ConfigError),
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

impl EngineError {
    /// [`EngineError::Shape`] for `op`'s `operand`.
    pub fn shape(op: &'static str, operand: &'static str, expected: usize, actual: usize) -> Self {
        Self::Shape {
            op,
            operand,
            expected,
            actual,
        }
    }
}
