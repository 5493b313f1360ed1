//! Where pwfc writes, and how: the one rule for every file it creates.
//!
//! - **Only into a trusted directory**: owned by this user or root, and not
//!   writable by every user (a world-writable directory such as /tmp lets
//!   another local user plant a link where pwfc is about to write). A
//!   directory given through a symbolic link is trusted only if the link too
//!   belongs to this user or root. [`trusted_dir`] checks it.
//! - **New files only, never through a link**: [`create_new`] opens with
//!   `O_CREAT | O_EXCL | O_NOFOLLOW`, so a file or link someone planted there
//!   is an error, not a target. A file that replaces another is written new
//!   beside it and renamed over it ([`replace`]): a rename replaces a link
//!   itself, never what it points to.
//! - **One writer per directory** where two would interleave: [`lock_dir`].
//!
//! Output paths are also checked before a long run (a training, an
//! experiment, a benchmark), so one that cannot be written fails at once
//! with its name instead of after the run, with its results lost.

use anyhow::{bail, Context};
use std::fs::File;
use std::os::unix::fs::{MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

fn euid() -> u32 {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() }
}

/// `dir` may be written in: a directory (not a file), owned by this user or
/// root, not writable by every user; a symbolic link to it must itself be
/// this user's or root's. `what` names it in the error (`--out`, …).
pub fn trusted_dir(dir: &Path, what: &str) -> anyhow::Result<()> {
    let dir = if dir.as_os_str().is_empty() {
        Path::new(".")
    } else {
        dir
    };
    let me = euid();
    let link = std::fs::symlink_metadata(dir)
        .with_context(|| format!("{what}: cannot inspect {}", dir.display()))?;
    if link.file_type().is_symlink() && link.uid() != me && link.uid() != 0 {
        bail!(
            "{what}: {} is a symbolic link that belongs to uid {}, not to this user (uid {me}): another user could point it anywhere; give the real directory",
            dir.display(),
            link.uid()
        );
    }
    let meta = std::fs::metadata(dir)
        .with_context(|| format!("{what}: cannot inspect {}", dir.display()))?;
    if !meta.is_dir() {
        bail!("{what}: {} is not a directory", dir.display());
    }
    if meta.uid() != me && meta.uid() != 0 {
        bail!(
            "{what}: the directory {} belongs to uid {}, not to this user (uid {me}) or root: pwfc writes only into directories another user cannot prepare; choose a directory of your own",
            dir.display(),
            meta.uid()
        );
    }
    let mode = meta.permissions().mode();
    if mode & 0o002 != 0 {
        bail!(
            "{what}: the directory {} is writable by every user (mode {:o}): another user could plant a link where pwfc writes; choose a directory of your own (e.g. a new one inside it)",
            dir.display(),
            mode & 0o7777
        );
    }
    Ok(())
}

/// The directory a file is written in (`.` for a bare name).
pub fn parent_of(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// Create `path` as a new file (mode 0644 before the umask): an error if
/// anything, a link included, is there already.
pub fn create_new(path: &Path) -> anyhow::Result<File> {
    std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC)
        .mode(0o644)
        .open(path)
        .with_context(|| {
            if std::fs::symlink_metadata(path).is_ok() {
                format!(
                    "cannot create {}: something is there already (pwfc never writes over a file or through a link it did not make)",
                    path.display()
                )
            } else {
                format!("cannot create {}", path.display())
            }
        })
}

/// A temporary name beside `path` for writing it new: `.NAME.tmp.PID`.
pub fn temporary_beside(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map_or_else(|| "file".into(), |n| n.to_string_lossy().into_owned());
    parent_of(path).join(format!(".{name}.tmp.{}", std::process::id()))
}

/// Write `path` whole or not at all: `bytes` into a new temporary file
/// beside it ([`create_new`]), synced, then renamed over `path`. A stale
/// temporary of this process's name (a crash) is removed first.
pub fn replace(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    write_with(path, |w| Ok(w.write_all(bytes)?))
}

/// [`replace`], streaming: `write` fills a buffered new temporary beside
/// `path`, which is synced and renamed over it only if `write` succeeds
/// (otherwise removed): a report or CSV is there whole or not at all.
pub fn write_with(
    path: &Path,
    write: impl FnOnce(&mut dyn std::io::Write) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let tmp = temporary_beside(path);
    let _ = remove_own(&tmp);
    let written = (|| -> anyhow::Result<()> {
        let mut w = std::io::BufWriter::new(create_new(&tmp)?);
        write(&mut w).with_context(|| format!("cannot write {}", tmp.display()))?;
        let f = w
            .into_inner()
            .map_err(|e| e.into_error())
            .with_context(|| format!("cannot write {}", tmp.display()))?;
        f.sync_all()
            .with_context(|| format!("cannot write {}", tmp.display()))?;
        Ok(())
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path).with_context(|| {
        let _ = std::fs::remove_file(&tmp);
        format!("cannot rename {} to {}", tmp.display(), path.display())
    })
}

/// Rewrite `path`, a regular file this process wrote, in place: `bytes`
/// then spaces to its present length, synced. It needs no new block, so it
/// works on a full disk where [`replace`] cannot; `bytes` must fit in the
/// file (give it room when it is first written). Never through a link.
pub fn overwrite_in_place(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    use std::io::Write;
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC)
        .open(path)
        .with_context(|| format!("cannot open {} to rewrite it", path.display()))?;
    let meta = f
        .metadata()
        .with_context(|| format!("cannot inspect {}", path.display()))?;
    if !meta.is_file() || meta.uid() != euid() {
        bail!("{} is not a regular file of this user's", path.display());
    }
    let room = meta.len() as usize;
    if bytes.len() > room {
        bail!(
            "{} has room for {room} bytes in place, not {}",
            path.display(),
            bytes.len()
        );
    }
    let mut whole = bytes.to_vec();
    if room > bytes.len() {
        whole.resize(room - 1, b' ');
        whole.push(b'\n');
    }
    f.write_all(&whole)
        .and_then(|()| f.sync_all())
        .with_context(|| format!("cannot rewrite {} in place", path.display()))
}

/// Remove `path` if it is a plain file or a link (never a directory);
/// Ok(false) when there was nothing.
pub fn remove_own(path: &Path) -> anyhow::Result<bool> {
    match std::fs::symlink_metadata(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(false),
        Err(e) => Err(e).with_context(|| format!("cannot inspect {}", path.display())),
        Ok(m) if m.is_dir() => bail!("{} is a directory", path.display()),
        Ok(_) => std::fs::remove_file(path)
            .map(|()| true)
            .with_context(|| format!("cannot remove {}", path.display())),
    }
}

/// An exclusive lock on a directory, held while the value lives: one
/// recorder (or one writer of any kind) at a time.
pub struct DirLock {
    _file: File,
}

/// Lock `dir` for one writer: `DIR/.pwfc.lock` (flock, released when the
/// process ends however it ends). A second writer is refused at once with
/// the holder's pid.
pub fn lock_dir(dir: &Path, what: &str) -> anyhow::Result<DirLock> {
    use std::io::{Read, Seek, Write};
    use std::os::fd::AsRawFd;
    let path = dir.join(".pwfc.lock");
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC)
        .mode(0o644)
        .open(&path)
        .with_context(|| format!("{what}: cannot open the lock {}", path.display()))?;
    if !file.metadata()?.is_file() {
        bail!("{what}: {} is not a plain file", path.display());
    }
    // SAFETY: flock on a descriptor this function owns.
    if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        let mut holder = String::new();
        let _ = file.read_to_string(&mut holder);
        bail!(
            "{what}: {} is in use by another writer (pid {}): give each recorder a directory of its own",
            dir.display(),
            holder.trim().parse::<u32>().map_or("unknown".into(), |p| p.to_string())
        );
    }
    file.set_len(0)?;
    file.rewind()?;
    write!(file, "{}", std::process::id())?;
    Ok(DirLock { _file: file })
}

/// Create and remove a file in `dir`: the one sure test that it is writable
/// (permission bits say nothing for root, or on a read-only mount).
fn probe(dir: &Path) -> anyhow::Result<()> {
    let probe = dir.join(format!(".pwfc-write-check.{}", std::process::id()));
    let _ = remove_own(&probe);
    create_new(&probe).with_context(|| format!("cannot write in {}", dir.display()))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// An output directory: created if missing (mode 0755 before the umask),
/// trusted ([`trusted_dir`]) and writable.
pub fn directory(dir: &Path, what: &str) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("{what} {}: cannot create the directory", dir.display()))?;
    trusted_dir(dir, what)?;
    probe(dir).with_context(|| format!("{what} {}", dir.display()))
}

/// An output file (or the prefix of several): its directory exists, is
/// trusted and writable, and the path is not a directory. Nothing is
/// created or truncated: an old file stays until the run replaces it.
pub fn file(path: &Path, what: &str) -> anyhow::Result<()> {
    if path.is_dir() {
        bail!("{what} {} is a directory: give a file name", path.display());
    }
    let parent = parent_of(path);
    if !parent.is_dir() {
        bail!(
            "{what} {}: the directory {} does not exist",
            path.display(),
            parent.display()
        );
    }
    trusted_dir(parent, what)?;
    probe(parent).with_context(|| format!("{what} {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A planted link is never written through: creating a new file where
    /// one is refuses, and a replacement renames over the link itself.
    #[test]
    fn planted_links_are_refused_or_replaced_never_followed() {
        let dir = tempfile::tempdir().unwrap();
        let victim = dir.path().join("victim");
        std::fs::write(&victim, "precious").unwrap();
        let planted = dir.path().join("out.json");
        std::os::unix::fs::symlink(&victim, &planted).unwrap();
        let err = create_new(&planted).unwrap_err();
        assert!(
            format!("{err:#}").contains("something is there already"),
            "{err:#}"
        );
        // A dangling link is refused too (it would create its target).
        let dangling = dir.path().join("pol.fits");
        std::os::unix::fs::symlink(dir.path().join("elsewhere"), &dangling).unwrap();
        assert!(create_new(&dangling).is_err());
        assert!(!dir.path().join("elsewhere").exists());
        // replace() writes a new file and renames it over the link.
        replace(&planted, b"{}").unwrap();
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
        assert_eq!(std::fs::read_to_string(&planted).unwrap(), "{}");
        assert!(!std::fs::symlink_metadata(&planted)
            .unwrap()
            .file_type()
            .is_symlink());
        // The temporary name planted beforehand is this process's own name:
        // it is removed, not followed.
        let tmp = temporary_beside(&planted);
        std::os::unix::fs::symlink(&victim, &tmp).unwrap();
        replace(&planted, b"[]").unwrap();
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
    }

    /// A world-writable directory (as /tmp) is not trusted; one's own is.
    #[test]
    fn only_a_directory_nobody_else_can_write_is_trusted() {
        let dir = tempfile::tempdir().unwrap();
        trusted_dir(dir.path(), "--out").unwrap();
        std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o1777)).unwrap();
        let err = trusted_dir(dir.path(), "--out").unwrap_err();
        assert!(format!("{err}").contains("writable by every user"), "{err}");
        let f = dir.path().join("f");
        std::fs::write(&f, "").unwrap();
        assert!(trusted_dir(&f, "--out").is_err());
    }

    /// One writer per directory: a second lock is refused with the holder's pid.
    #[test]
    fn a_directory_takes_one_writer() {
        let dir = tempfile::tempdir().unwrap();
        let held = lock_dir(dir.path(), "record").unwrap();
        // flock locks belong to the open file: a second open in this process conflicts too.
        let err = lock_dir(dir.path(), "record")
            .err()
            .expect("a second writer is refused");
        assert!(
            format!("{err}").contains(&format!("pid {}", std::process::id())),
            "{err}"
        );
        drop(held);
        lock_dir(dir.path(), "record").unwrap();
    }

    /// An in-place rewrite keeps the file's length (spaces, then a newline),
    /// never follows a link and refuses what does not fit.
    #[test]
    fn an_in_place_rewrite_fits_in_the_room_it_was_given() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("recording.json");
        let mut first = b"{\"ended\": \"not yet\"}\n".to_vec();
        first.resize(first.len() + 100, b' ');
        replace(&path, &first).unwrap();
        overwrite_in_place(&path, b"{\"ended\": \"an error\"}\n").unwrap();
        let back = std::fs::read(&path).unwrap();
        assert_eq!(back.len(), first.len());
        let v: serde_json::Value = serde_json::from_slice(&back).unwrap();
        assert_eq!(v["ended"], "an error");
        assert!(overwrite_in_place(&path, &vec![b' '; first.len() + 1]).is_err());
        let victim = dir.path().join("victim");
        std::fs::write(&victim, "precious").unwrap();
        let planted = dir.path().join("planted.json");
        std::os::unix::fs::symlink(&victim, &planted).unwrap();
        assert!(overwrite_in_place(&planted, b"{}").is_err());
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
    }
}
