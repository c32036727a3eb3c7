//! Opening and reading input files safely: only regular files are opened
//! for reading (a FIFO, a device, a directory or a kernel pseudo-file such
//! as `/proc/self/mem` is refused before any byte is read, and a FIFO
//! cannot block the open), and a whole file is read with a size limit, so
//! that no input (a huge file, `/dev/zero`) can exhaust memory.

use std::fs::{File, FileType};
use std::io::Read;
use std::path::Path;

use crate::error::LoadError;

/// What kind of non-regular file `ft` is, as the error message says it.
fn kind_of(ft: &FileType) -> &'static str {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if ft.is_fifo() {
            return "a named pipe (FIFO)";
        }
        if ft.is_char_device() {
            return "a character device";
        }
        if ft.is_block_device() {
            return "a block device";
        }
        if ft.is_socket() {
            return "a socket";
        }
    }
    if ft.is_dir() {
        "a directory"
    } else if ft.is_symlink() {
        "a symbolic link"
    } else {
        "not a regular file"
    }
}

/// The kernel pseudo-file system `file` lives on, if it is one whose
/// "regular" files are generated on read (their length is not their
/// content, and some block or never end): procfs, sysfs, debugfs, tracefs,
/// securityfs, configfs, cgroupfs, efivarfs.
#[cfg(target_os = "linux")]
fn pseudo_fs(file: &File) -> Option<&'static str> {
    use std::os::fd::AsRawFd;
    let mut st = std::mem::MaybeUninit::<libc::statfs>::zeroed();
    // SAFETY: `file` is an open descriptor and `st` is writable statfs
    // storage; fstatfs writes it in full on success.
    if unsafe { libc::fstatfs(file.as_raw_fd(), st.as_mut_ptr()) } != 0 {
        return None;
    }
    // SAFETY: initialised by the successful call above.
    let magic = unsafe { st.assume_init() }.f_type as u64;
    Some(match magic {
        0x9fa0 => "/proc",
        0x6265_6572 => "/sys",
        0x6462_6720 => "debugfs",
        0x7472_6163 => "tracefs",
        0x7363_6673 => "securityfs",
        0x6265_6570 => "configfs",
        0x0027_e0eb | 0x6367_7270 => "cgroupfs",
        0xde5e_81e4 => "efivarfs",
        _ => return None,
    })
}

#[cfg(not(target_os = "linux"))]
fn pseudo_fs(_file: &File) -> Option<&'static str> {
    None
}

/// Open `path` (`what` it is, e.g. "checkpoint", "image file") for reading
/// if, and only if, it is a regular file on an ordinary file system.
///
/// The path is checked before it is opened (so opening a device has no
/// side effect), opened without blocking (`O_NONBLOCK`: a FIFO swapped in
/// meanwhile cannot hang the open) and without becoming a controlling
/// terminal, and checked again on the open descriptor (so a swap between
/// the two cannot slip through). Anything else is a
/// [`LoadError::NotRegular`] naming the kind of file.
pub fn open_regular(path: &Path, what: &'static str) -> Result<File, LoadError> {
    let io = |error| LoadError::Io {
        path: path.to_path_buf(),
        error,
    };
    let refuse = |kind: &'static str| LoadError::NotRegular {
        path: path.to_path_buf(),
        what,
        kind,
    };
    let before = std::fs::metadata(path).map_err(io)?;
    if !before.is_file() {
        return Err(refuse(kind_of(&before.file_type())));
    }
    let mut options = std::fs::OpenOptions::new();
    options.read(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        options.custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY);
    }
    let file = options.open(path).map_err(io)?;
    let meta = file.metadata().map_err(io)?;
    if !meta.is_file() {
        return Err(refuse(kind_of(&meta.file_type())));
    }
    if let Some(fs) = pseudo_fs(&file) {
        return Err(LoadError::NotRegular {
            path: path.to_path_buf(),
            what,
            kind: match fs {
                "/proc" => "a /proc pseudo-file",
                "/sys" => "a /sys pseudo-file",
                _ => "a kernel pseudo-file",
            },
        });
    }
    Ok(file)
}

/// Read all of `file` (the open `path`) into memory if it holds at most
/// `limit` bytes: the buffer is reserved fallibly from the file's length
/// (an allocation failure is an error, not an abort), and a file that grows
/// past the limit while it is read is refused too.
pub fn read_file_bounded(
    path: &Path,
    file: File,
    limit: u64,
    what: &'static str,
) -> Result<Vec<u8>, LoadError> {
    let io = |error| LoadError::Io {
        path: path.to_path_buf(),
        error,
    };
    let too_big = || LoadError::FileTooLarge {
        path: path.to_path_buf(),
        what,
        limit,
    };
    let len = file.metadata().map_err(io)?.len();
    if len > limit {
        return Err(too_big());
    }
    let mut bytes = Vec::new();
    let reserve = usize::try_from(len).map_err(|_| too_big())?;
    bytes
        .try_reserve_exact(reserve)
        .map_err(|_| LoadError::OutOfMemory {
            path: path.to_path_buf(),
            what,
            bytes: len,
        })?;
    file.take(limit.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(io)?;
    if bytes.len() as u64 > limit {
        return Err(too_big());
    }
    Ok(bytes)
}

/// Read all of `path` if it is a regular file (see [`open_regular`]) of at
/// most `limit` bytes. A longer file is a [`LoadError::FileTooLarge`]
/// naming the file, `what` it is and the limit.
pub fn read_bounded(path: &Path, limit: u64, what: &'static str) -> Result<Vec<u8>, LoadError> {
    let file = open_regular(path, what)?;
    read_file_bounded(path, file, limit, what)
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
    fn a_device_is_refused_before_reading() {
        let err = read_bounded(Path::new("/dev/zero"), 1 << 20, "CSV file")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("/dev/zero") && err.contains("a character device"),
            "{err}"
        );
    }

    #[test]
    fn a_directory_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let err = read_bounded(dir.path(), 1 << 20, "image file")
            .unwrap_err()
            .to_string();
        assert!(err.contains("image file is a directory"), "{err}");
    }

    #[cfg(unix)]
    #[test]
    fn a_fifo_is_refused_without_blocking() {
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("pipe");
        let c = std::ffi::CString::new(fifo.as_os_str().as_encoded_bytes()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let err = read_bounded(&fifo, 1 << 20, "checkpoint")
            .unwrap_err()
            .to_string();
        assert!(err.contains("a named pipe (FIFO)"), "{err}");
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn proc_files_are_refused() {
        for p in [
            "/proc/self/status",
            "/proc/self/mem",
            "/sys/kernel/mm/transparent_hugepage/enabled",
        ] {
            let p = Path::new(p);
            if !p.exists() {
                continue;
            }
            let err = read_bounded(p, 1 << 20, "CSV file")
                .unwrap_err()
                .to_string();
            assert!(err.contains("pseudo-file"), "{err}");
        }
    }
}
