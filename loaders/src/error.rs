//! The loaders' error type.

use std::path::PathBuf;

/// Everything that can go wrong while reading a checkpoint, a frame or a CSV.
/// Every variant names the file; tensor errors name the key.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The file could not be opened, read or mapped. The I/O error is shown
    /// in the message and deliberately not exposed as the error's `source()`,
    /// so a printed error chain names it once.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the operating system said.
        error: std::io::Error,
    },
    /// A file larger than the limit for its kind (read no further).
    #[error("{path}: {what} larger than the limit of {limit} bytes")]
    FileTooLarge {
        /// The file.
        path: PathBuf,
        /// What kind of file it is ("CSV file", "image file").
        what: &'static str,
        /// The limit in bytes.
        limit: u64,
    },
    /// The path is not a regular file (a FIFO, a device, a directory, a
    /// socket, a `/proc` or `/sys` pseudo-file): refused before any read.
    #[error("{path}: the {what} is {kind}, not a regular file (refused before reading)")]
    NotRegular {
        /// The file.
        path: PathBuf,
        /// What it was to be ("checkpoint", "image file", "CSV file").
        what: &'static str,
        /// What it is ("a named pipe (FIFO)", "a directory", ...).
        kind: &'static str,
    },
    /// The memory to hold the file could not be allocated.
    #[error("{path}: cannot allocate {bytes} bytes to read the {what}")]
    OutOfMemory {
        /// The file.
        path: PathBuf,
        /// What kind of file it is.
        what: &'static str,
        /// The bytes asked for.
        bytes: u64,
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
    /// A size in the metadata (or one derived from it) is out of its
    /// documented range; the message names the key, the value and the limit.
    #[error("{path}: metadata: {error}")]
    Config {
        /// The checkpoint.
        path: PathBuf,
        /// Which size is out of range.
        error: ConfigError,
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
    /// A BatchNorm `running_var` below zero (a variance cannot be; the
    /// folded scale `1/sqrt(var + eps)` would be NaN or infinite).
    #[error(
        "{path}: tensor `{key}`: running_var must not be negative (a variance), found {value} at index {index}"
    )]
    NegativeVariance {
        /// The checkpoint.
        path: PathBuf,
        /// The tensor key.
        key: String,
        /// The flat index of the first negative value.
        index: usize,
        /// The value.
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
    /// A `*.num_batches_tracked` key that is not an integer scalar at a
    /// BatchNorm layer of the contract.
    #[error("{path}: tensor `{key}`: {reason}")]
    BadCounter {
        /// The checkpoint.
        path: PathBuf,
        /// The tensor key.
        key: String,
        /// What is wrong with it.
        reason: String,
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

/// A model size out of its documented range (see the limits in
/// [`crate::config`]), or a derived size that overflows or exceeds a limit.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConfigError {
    /// A metadata size key outside its allowed range.
    #[error("`{key}` = {value} is out of range: expected {min}..={max} ({why})")]
    OutOfRange {
        /// The metadata key.
        key: &'static str,
        /// Its value.
        value: usize,
        /// Smallest allowed value.
        min: usize,
        /// Largest allowed value.
        max: usize,
        /// Where the limit comes from.
        why: &'static str,
    },
    /// A size derived from the metadata does not fit in `usize`.
    #[error("{what} overflows ({inputs})")]
    Overflow {
        /// The derived size.
        what: &'static str,
        /// The keys and values it is computed from.
        inputs: String,
    },
    /// A derived size above its documented limit.
    #[error("{what} = {value} exceeds the limit of {limit} ({inputs})")]
    TooLarge {
        /// The derived size.
        what: &'static str,
        /// Its value.
        value: usize,
        /// The limit.
        limit: usize,
        /// The keys and values it is computed from.
        inputs: String,
    },
}

/// A [`crate::ModelWeights`] whose tensors disagree with the model plan of
/// its own configuration (weights built or edited in code rather than
/// loaded, which checks every shape): an executor refuses them before
/// packing anything.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("tensor `{tensor}`: the plan needs {expected}, the weights hold {actual}")]
pub struct WeightsMismatch {
    /// The checkpoint key of the tensor (or the part) that disagrees.
    pub tensor: String,
    /// What the plan needs (a shape, a length or a count).
    pub expected: String,
    /// What the weights hold.
    pub actual: String,
}

/// An error and its `source()` chain on one line, `error: cause: cause`,
/// each cause once (the `Display` impls of the workspace leave their source
/// out). The one joiner: the CLI's `error:` line, the control loop's logs
/// and the C ABI's last-error message all read it.
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        out.push_str(": ");
        out.push_str(&c.to_string());
        cur = c.source();
    }
    out
}

/// `text` on one line whatever it holds: control characters (newline,
/// carriage return, tab, escape, delete, the C1 range) and the Unicode line
/// separators and bidirectional overrides are written as escapes (`\n`,
/// `\r`, `\t`, `\x1b`, `\u{202e}`), so a path or a tensor key can
/// neither split an error message into two lines (forging a second
/// `error: ...` line) nor send raw terminal sequences. Everything else is
/// kept as it is.
pub fn escape_controls(text: &str) -> String {
    use std::fmt::Write;
    let risky = |c: char| {
        c.is_control()
            || matches!(c, '\u{2028}' | '\u{2029}' | '\u{202a}'..='\u{202e}' | '\u{2066}'..='\u{2069}')
    };
    if !text.chars().any(risky) {
        return text.to_string();
    }
    let mut out = String::with_capacity(text.len() + 8);
    for c in text.chars() {
        match c {
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            '\t' => out.push_str("\\t"),
            c if risky(c) && (c as u32) < 0x80 => {
                let _ = write!(out, "\\x{:02x}", c as u32);
            }
            c if risky(c) => {
                let _ = write!(out, "\\u{{{:x}}}", c as u32);
            }
            c => out.push(c),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::{error_chain, escape_controls};

    #[derive(Debug)]
    struct Layer(&'static str, Option<Box<Layer>>);

    impl std::fmt::Display for Layer {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str(self.0)
        }
    }

    impl std::error::Error for Layer {
        fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
            self.1.as_deref().map(|l| l as _)
        }
    }

    #[test]
    fn the_chain_is_every_cause_once_joined_by_colons() {
        let leaf = Layer("no such file", None);
        assert_eq!(error_chain(&leaf), "no such file");
        let top = Layer(
            "cannot load model",
            Some(Box::new(Layer(
                "cannot open a.safetensors",
                Some(Box::new(leaf)),
            ))),
        );
        assert_eq!(
            error_chain(&top),
            "cannot load model: cannot open a.safetensors: no such file"
        );
    }

    #[test]
    fn control_characters_are_escaped() {
        assert_eq!(escape_controls("plain /tmp/a b.png"), "plain /tmp/a b.png");
        assert_eq!(
            escape_controls("a\nerror: forged\r\t\x1b[31m\x7f\u{9b}\u{202e}é"),
            "a\\nerror: forged\\r\\t\\x1b[31m\\x7f\\u{9b}\\u{202e}é"
        );
        assert!(!escape_controls("x\ny").contains('\n'));
    }
}
