//! A safetensors checkpoint read into memory: header parsing with precise
//! errors, and typed access to each tensor's bytes.
//!
//! The file is read, not memory-mapped: a mapping turns a concurrent
//! truncation of the file (another process rewriting the checkpoint) into a
//! SIGBUS in the middle of loading, which no error path can catch; a read
//! sees the bytes the file held when it was read, or an I/O error.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use half::{bf16, f16};
use safetensors::tensor::{Metadata, TensorInfo};
use safetensors::{Dtype, SafeTensors};

use crate::bounded::{open_regular, read_file_bounded};
use crate::config::MAX_PARAMETERS;
use crate::error::LoadError;

/// Largest checkpoint file read: [`MAX_PARAMETERS`] F32 values (2 GiB)
/// plus 128 MiB for the header (safetensors caps it at 100 MB).
pub const MAX_CHECKPOINT_BYTES: u64 = MAX_PARAMETERS as u64 * 4 + (128 << 20);

/// The element types the engine accepts for weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DType {
    /// IEEE single precision.
    F32,
    /// IEEE half precision.
    F16,
    /// bfloat16.
    BF16,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::F32 => 4,
            DType::F16 | DType::BF16 => 2,
        }
    }

    fn from_safetensors(dtype: Dtype) -> Option<Self> {
        match dtype {
            Dtype::F32 => Some(DType::F32),
            Dtype::F16 => Some(DType::F16),
            Dtype::BF16 => Some(DType::BF16),
            _ => None,
        }
    }

    /// The matching safetensors dtype (used when writing checkpoints).
    pub fn to_safetensors(self) -> Dtype {
        match self {
            DType::F32 => Dtype::F32,
            DType::F16 => Dtype::F16,
            DType::BF16 => Dtype::BF16,
        }
    }
}

impl std::fmt::Display for DType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            DType::F32 => "F32",
            DType::F16 => "F16",
            DType::BF16 => "BF16",
        })
    }
}

/// One tensor as stored in the file: dtype, shape and a view of its bytes.
#[derive(Debug, Clone, Copy)]
pub struct RawTensor<'a> {
    /// The stored dtype (any safetensors dtype).
    pub dtype: Dtype,
    /// The stored shape.
    pub shape: &'a [usize],
    /// The little-endian element bytes, straight from the file's contents.
    pub bytes: &'a [u8],
}

/// An opened, header-validated safetensors file.
pub struct Checkpoint {
    path: PathBuf,
    bytes: Vec<u8>,
    data_start: usize,
    metadata: Metadata,
}

impl std::fmt::Debug for Checkpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Checkpoint")
            .field("path", &self.path)
            .field("bytes", &self.bytes.len())
            .finish()
    }
}

impl Checkpoint {
    /// Read `path` (a regular file of at most [`MAX_CHECKPOINT_BYTES`];
    /// anything else is refused before a byte is read) and validate its
    /// safetensors header.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, LoadError> {
        let path = path.as_ref().to_path_buf();
        let file = open_regular(&path, "checkpoint")?;
        let bytes = read_file_bounded(&path, file, MAX_CHECKPOINT_BYTES, "checkpoint")?;
        Self::from_bytes(path, bytes)
    }

    /// Validate safetensors `bytes` held in memory; `name` stands in for the
    /// path in errors.
    pub fn from_bytes(name: impl Into<PathBuf>, bytes: Vec<u8>) -> Result<Self, LoadError> {
        let path = name.into();
        let (data_start, metadata) = parse_header(&path, &bytes)?;
        Ok(Self {
            path,
            bytes,
            data_start,
            metadata,
        })
    }

    /// The file this checkpoint was read from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Size of the file in bytes.
    pub fn file_len(&self) -> usize {
        self.bytes.len()
    }

    /// The `__metadata__` string map, if the file has one.
    pub fn metadata(&self) -> Option<&HashMap<String, String>> {
        self.metadata.metadata().as_ref()
    }

    /// Names of every tensor in the file, sorted.
    pub fn names(&self) -> Vec<String> {
        let mut names: Vec<String> = self.metadata.tensors().into_keys().collect();
        names.sort();
        names
    }

    /// The raw tensor `name`, if present.
    pub fn raw(&self, name: &str) -> Option<RawTensor<'_>> {
        let info: &TensorInfo = self.metadata.info(name)?;
        let (start, end) = info.data_offsets;
        Some(RawTensor {
            dtype: info.dtype,
            shape: &info.shape,
            bytes: &self.bytes[self.data_start + start..self.data_start + end],
        })
    }

    /// Decode tensor `name` to F32, checking that its dtype is usable.
    /// Returns the values and the stored dtype.
    pub fn read_f32(&self, name: &str) -> Result<Option<(Vec<f32>, DType)>, LoadError> {
        let Some(raw) = self.raw(name) else {
            return Ok(None);
        };
        let dtype =
            DType::from_safetensors(raw.dtype).ok_or_else(|| LoadError::UnsupportedDtype {
                path: self.path.clone(),
                key: name.to_string(),
                expected: "F32, F16 or BF16".into(),
                actual: format!("{:?}", raw.dtype),
            })?;
        Ok(Some((decode_f32(dtype, raw.bytes), dtype)))
    }
}

/// Widen little-endian F32/F16/BF16 bytes to F32 values.
pub fn decode_f32(dtype: DType, bytes: &[u8]) -> Vec<f32> {
    match dtype {
        DType::F32 => bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
        DType::F16 => bytes
            .chunks_exact(2)
            .map(|b| f16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        DType::BF16 => bytes
            .chunks_exact(2)
            .map(|b| bf16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
    }
}

/// Validate the 8-byte length, the JSON header and the data extent, with
/// errors that say which of them is wrong; then let `safetensors` check the
/// rest (offsets, dtypes, overlaps).
fn parse_header(path: &Path, bytes: &[u8]) -> Result<(usize, Metadata), LoadError> {
    let not_st = |reason: String| LoadError::NotSafetensors {
        path: path.to_path_buf(),
        reason,
    };
    let file_len = bytes.len() as u64;
    let Some(len_bytes) = bytes.get(..8) else {
        return Err(not_st(format!(
            "the file is {file_len} bytes, shorter than the 8-byte header length"
        )));
    };
    let header_len = u64::from_le_bytes(len_bytes.try_into().expect("8 bytes"));
    if header_len > file_len - 8 {
        return Err(LoadError::HeaderBeyondFile {
            path: path.to_path_buf(),
            header_len,
            file_len,
        });
    }
    let header = &bytes[8..8 + header_len as usize];
    let json: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(header)
        .map_err(|e| not_st(format!("the header is not a JSON object: {e}")))?;
    let declared = json
        .iter()
        .filter(|(k, _)| k.as_str() != "__metadata__")
        .filter_map(|(_, v)| v.get("data_offsets")?.get(1)?.as_u64())
        .max()
        .unwrap_or(0);
    let available = file_len - 8 - header_len;
    if declared > available {
        return Err(LoadError::Truncated {
            path: path.to_path_buf(),
            reason: format!(
                "the header declares {declared} bytes of tensor data, the file holds {available}"
            ),
        });
    }
    let (n, metadata) = SafeTensors::read_metadata(bytes).map_err(|e| not_st(e.to_string()))?;
    Ok((8 + n, metadata))
}
