//! How pwfc reads a file it is given (a filter, a POL recording, a
//! recording to turn into AOT): a regular file only, opened without
//! blocking (a FIFO or a device such as /dev/zero is refused, not read
//! until memory runs out), and no larger than the caller's limit, checked
//! against its length before anything is allocated.

use anyhow::{bail, Context};
use std::io::Read;
use std::os::unix::fs::OpenOptionsExt;
use std::path::Path;

/// The length of `path`, a regular file (links followed); an error naming
/// it otherwise.
pub fn regular_len(path: &Path) -> anyhow::Result<u64> {
    let f = open_regular(path)?;
    Ok(f.metadata()?.len())
}

/// Open `path` for reading as a regular file: without blocking on a FIFO,
/// and refused if it is anything else.
pub fn open_regular(path: &Path) -> anyhow::Result<std::fs::File> {
    let f = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK | libc::O_CLOEXEC)
        .open(path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let meta = f
        .metadata()
        .with_context(|| format!("cannot inspect {}", path.display()))?;
    if !meta.is_file() {
        bail!(
            "{} is not a regular file (a FIFO, a device or a directory): give the file itself",
            path.display()
        );
    }
    Ok(f)
}

/// The whole of `path`, a regular file of at most `max_bytes`.
pub fn read_regular(path: &Path, max_bytes: u64) -> anyhow::Result<Vec<u8>> {
    let mut f = open_regular(path)?;
    let len = f.metadata()?.len();
    if len > max_bytes {
        bail!(
            "{} is {len} bytes, more than the {max_bytes} this file can hold: not the file expected, or a damaged one",
            path.display()
        );
    }
    let mut bytes = Vec::with_capacity(len as usize);
    f.by_ref()
        .take(max_bytes + 1)
        .read_to_end(&mut bytes)
        .with_context(|| format!("cannot read {}", path.display()))?;
    if bytes.len() as u64 > max_bytes {
        bail!(
            "{} grew beyond {max_bytes} bytes while it was read",
            path.display()
        );
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A device, a FIFO and a directory are refused at once; a file over its
    /// limit is refused before it is read.
    #[test]
    fn only_regular_files_within_their_limit_are_read() {
        let e = read_regular(Path::new("/dev/zero"), 1 << 20).unwrap_err();
        assert!(format!("{e:#}").contains("not a regular file"), "{e:#}");
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("f.json");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: mkfifo on a path in our own temporary directory.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let t0 = std::time::Instant::now();
        assert!(read_regular(&fifo, 1 << 20).is_err());
        assert!(
            t0.elapsed() < std::time::Duration::from_secs(1),
            "a FIFO must not block"
        );
        assert!(read_regular(dir.path(), 1 << 20).is_err());
        let big = dir.path().join("big");
        std::fs::write(&big, vec![0u8; 1000]).unwrap();
        let e = read_regular(&big, 999).unwrap_err();
        assert!(format!("{e:#}").contains("more than the 999"), "{e:#}");
        assert_eq!(read_regular(&big, 1000).unwrap().len(), 1000);
        // Through a link to /dev/zero: still refused.
        let link = dir.path().join("filter.npy");
        std::os::unix::fs::symlink("/dev/zero", &link).unwrap();
        assert!(read_regular(&link, 1 << 20).is_err());
    }
}
