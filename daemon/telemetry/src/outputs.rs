//! Output paths checked before a long run (a training, an experiment, a
//! benchmark), so one that cannot be written fails at once with its name
//! instead of after the run, with its results lost.

use anyhow::{bail, Context};
use std::path::Path;

/// Create and remove a file in `dir`: the one sure test that it is writable
/// (permission bits say nothing for root, or on a read-only mount).
fn probe(dir: &Path) -> anyhow::Result<()> {
    let probe = dir.join(format!(".pwfc-write-check.{}", std::process::id()));
    std::fs::File::create(&probe).with_context(|| format!("cannot write in {}", dir.display()))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// An output directory: created if missing, and writable.
pub fn directory(dir: &Path, what: &str) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("{what} {}: cannot create the directory", dir.display()))?;
    probe(dir).with_context(|| format!("{what} {}", dir.display()))
}

/// An output file (or the prefix of several): its directory exists and is
/// writable, and the path is not a directory. Nothing is created or
/// truncated: an old file stays until the run replaces it.
pub fn file(path: &Path, what: &str) -> anyhow::Result<()> {
    if path.is_dir() {
        bail!("{what} {} is a directory: give a file name", path.display());
    }
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    if !parent.is_dir() {
        bail!(
            "{what} {}: the directory {} does not exist",
            path.display(),
            parent.display()
        );
    }
    probe(parent).with_context(|| format!("{what} {}", path.display()))
}
