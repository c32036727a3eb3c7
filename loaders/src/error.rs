//! The loaders' error type.

use std::path::PathBuf;

/// Everything that can go wrong while reading a checkpoint, a frame or a CSV.
/// Every variant names the file; tensor errors name the key.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The file could not be opened or mapped.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The bytes are not a safetensors file at all.
    #[error("{path}: not a safetensors file: {reason}")]
    NotSafetensors { path: PathBuf, reason: String },
    /// The 8-byte header length points past the end of the file.
    #[error("{path}: header length {header_len} bytes is beyond the file ({file_len} bytes)")]
    HeaderBeyondFile {
        path: PathBuf,
        header_len: u64,
        file_len: u64,
    },
    /// The header declares tensor data that the file does not contain.
    #[error("{path}: truncated file: {reason}")]
    Truncated { path: PathBuf, reason: String },
    /// A `__metadata__` key is absent.
    #[error("{path}: metadata: missing key `{key}` (the checkpoint contract needs it)")]
    MissingMetadata { path: PathBuf, key: String },
    /// A `__metadata__` value is malformed or out of range.
    #[error("{path}: metadata `{key}`: expected {expected}, found {actual:?}")]
    BadMetadata {
        path: PathBuf,
        key: String,
        expected: String,
        actual: String,
    },
    /// A tensor the model needs is absent.
    #[error("{path}: missing tensor `{key}` (expected shape {expected:?})")]
    MissingTensor {
        path: PathBuf,
        key: String,
        expected: Vec<usize>,
    },
    /// A tensor the model does not know (other than `*num_batches_tracked`).
    #[error(
        "{path}: unknown tensor `{key}` (shape {shape:?}); not part of the checkpoint contract"
    )]
    UnknownTensor {
        path: PathBuf,
        key: String,
        shape: Vec<usize>,
    },
    /// A tensor whose shape disagrees with the metadata.
    #[error("{path}: tensor `{key}`: expected shape {expected:?}, found {actual:?}")]
    ShapeMismatch {
        path: PathBuf,
        key: String,
        expected: Vec<usize>,
        actual: Vec<usize>,
    },
    /// A tensor stored in a dtype the engine cannot use.
    #[error("{path}: tensor `{key}`: unsupported dtype {actual} (expected {expected})")]
    UnsupportedDtype {
        path: PathBuf,
        key: String,
        expected: String,
        actual: String,
    },
    /// A NaN or infinity in a weight.
    #[error("{path}: tensor `{key}`: non-finite value {value} at flat index {index}")]
    NonFinite {
        path: PathBuf,
        key: String,
        index: usize,
        value: f32,
    },
    /// A normalisation `std` that is zero or negative.
    #[error("{path}: tensor `{key}`: std must be positive, found {value} at index {index}")]
    NonPositiveStd {
        path: PathBuf,
        key: String,
        index: usize,
        value: f32,
    },
    /// An image that cannot be decoded.
    #[error("{path}: cannot read image: {reason}")]
    Image { path: PathBuf, reason: String },
    /// A CSV whose contents do not fit what was asked for.
    #[error("{path}: {reason}")]
    Csv { path: PathBuf, reason: String },
    /// A checkpoint could not be written.
    #[error("{path}: cannot write checkpoint: {reason}")]
    Write { path: PathBuf, reason: String },
}
