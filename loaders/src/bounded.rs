//! Reading a whole file with a size limit, so that no input (a huge file, a
//! device such as `/dev/zero`, a pipe) can exhaust memory.

use std::io::Read;
use std::path::Path;

use crate::error::LoadError;

/// Read all of `path` if it holds at most `limit` bytes. A longer file, or
/// an endless one such as `/dev/zero`, is a [`LoadError::FileTooLarge`]
/// naming the file, `what` it is and the limit: a regular file is refused
/// from its length, anything else after reading at most `limit + 1` bytes.
pub fn read_bounded(path: &Path, limit: u64, what: &'static str) -> Result<Vec<u8>, LoadError> {
    let io = |error| LoadError::Io {
        path: path.to_path_buf(),
        error,
    };
    let too_big = || LoadError::FileTooLarge {
        path: path.to_path_buf(),
        what,
        limit,
    };
    let file = std::fs::File::open(path).map_err(io)?;
    if let Ok(meta) = file.metadata()
        && meta.is_file()
        && meta.len() > limit
    {
        return Err(too_big());
    }
    let mut bytes = Vec::new();
    file.take(limit.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(io)?;
    if bytes.len() as u64 > limit {
        return Err(too_big());
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limit_is_inclusive() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f");
        std::fs::write(&p, b"12345").unwrap();
        assert_eq!(read_bounded(&p, 5, "file").unwrap(), b"12345");
        let err = read_bounded(&p, 4, "file").unwrap_err().to_string();
        assert!(err.contains("limit of 4 bytes"), "{err}");
    }

    #[cfg(unix)]
    #[test]
    fn an_endless_device_stops_at_the_limit() {
        let err = read_bounded(Path::new("/dev/zero"), 1 << 20, "CSV file")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("/dev/zero") && err.contains("1048576"),
            "{err}"
        );
    }
}
