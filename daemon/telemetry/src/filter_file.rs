//! Filters on disk, for numpy and astropy users: `PREFIX.npy` holds F as
//! float32 of shape (M, n·M) in C order (ŷ = F @ h + b, h newest frame
//! first), `PREFIX.bias.npy` the bias b (M,), and `PREFIX.json` the metadata
//! (id, build time, n, l, α, τ, validation score, the frames it was trained on).
//!
//! ```python
//! import numpy as np, json
//! F = np.load("filter.npy"); b = np.load("filter.bias.npy"); meta = json.load(open("filter.json"))
//! ```

use crate::npy::{read_npy, write_npy};
use anyhow::{bail, Context};
use rtc::filter::{Filter, FilterMeta};
use std::fs::File;
use std::path::{Path, PathBuf};

fn with_suffix(prefix: &Path, suffix: &str) -> PathBuf {
    let mut s = prefix.as_os_str().to_owned();
    s.push(suffix);
    PathBuf::from(s)
}

/// The prefix of a path given with or without one of the filter extensions.
pub fn prefix_of(path: &Path) -> PathBuf {
    let s = path.to_string_lossy();
    for ext in [".bias.npy", ".npy", ".json"] {
        if let Some(p) = s.strip_suffix(ext) {
            return PathBuf::from(p);
        }
    }
    path.to_path_buf()
}

/// What PREFIX.json holds: the filter's metadata and a checksum of the
/// matrix and bias it was written with, so a .json beside another write's
/// .npy is found out.
#[derive(serde::Serialize, serde::Deserialize)]
struct FileMeta {
    #[serde(flatten)]
    meta: FilterMeta,
    /// FNV-1a (64-bit) of the matrix's then the bias's f32 bits, in hex.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    data_checksum: Option<String>,
}

fn checksum(matrix: &[f32], bias: &[f32]) -> String {
    let mut h = protocol::Fnv1a64::default();
    for v in matrix.iter().chain(bias) {
        h.update(&v.to_bits().to_le_bytes());
    }
    format!("fnv1a64:{:016x}", h.0)
}

/// Write PREFIX.npy, PREFIX.bias.npy and PREFIX.json. Each is written to a
/// temporary file beside it first and renamed over the old one only when
/// all three are complete, so a failure (disk full, a bad directory) leaves
/// the previous filter as it was; the checksum in the .json ties it to the
/// matrices it was written with.
///
/// The directory must be one another user cannot prepare
/// ([`plumbing::outputs::trusted_dir`]), and the temporaries are new files
/// ([`plumbing::outputs::create_new`]): a link planted at any of the names is
/// refused, never written through.
pub fn save(filter: &Filter, prefix: &Path) -> anyhow::Result<()> {
    plumbing::outputs::trusted_dir(
        plumbing::outputs::parent_of(prefix),
        "the filter's directory",
    )?;
    let m = filter.meta.actuators as u64;
    let n = filter.meta.history as u64;
    let finals = [".npy", ".bias.npy", ".json"].map(|ext| with_suffix(prefix, ext));
    let temps = finals
        .clone()
        .map(|p| with_suffix(&p, &format!(".tmp{}", std::process::id())));
    let written = (|| -> anyhow::Result<()> {
        write_npy(&temps[0], &[m, m * n], &filter.matrix)?;
        write_npy(&temps[1], &[m], &filter.bias)?;
        let file_meta = FileMeta {
            meta: filter.meta.clone(),
            data_checksum: Some(checksum(&filter.matrix, &filter.bias)),
        };
        std::io::Write::write_all(
            &mut plumbing::outputs::create_new(&temps[2])?,
            serde_json::to_string_pretty(&file_meta)?.as_bytes(),
        )
        .with_context(|| format!("cannot write {}", temps[2].display()))?;
        for t in &temps {
            File::open(t)?.sync_all()?;
        }
        Ok(())
    })();
    if let Err(e) = written {
        for t in &temps {
            let _ = std::fs::remove_file(t);
        }
        return Err(e.context(format!(
            "the filter was not saved; {} is unchanged",
            prefix.display()
        )));
    }
    for (t, f) in temps.iter().zip(&finals) {
        std::fs::rename(t, f)
            .with_context(|| format!("cannot rename {} to {}", t.display(), f.display()))?;
    }
    Ok(())
}

/// The largest filter metadata file read (a filter's .json is a few KiB).
const MAX_JSON_BYTES: u64 = 16 << 20;
/// Room for an .npy header beyond its data.
const NPY_HEADER_BYTES: u64 = 64 << 10;

/// A filter `pwfcd train` (or the control socket's `save-filter`) wrote, for
/// a mirror of `actuators`. Every file is read as a regular file within the
/// size its metadata implies ([`crate::inputs`]).
pub fn load(path: &Path, actuators: usize) -> anyhow::Result<Filter> {
    let prefix = prefix_of(path);
    let json_path = with_suffix(&prefix, ".json");
    let FileMeta {
        meta,
        data_checksum,
    } = serde_json::from_slice(
        &crate::inputs::read_regular(&json_path, MAX_JSON_BYTES)
            .with_context(|| format!("cannot read the filter metadata {}", json_path.display()))?,
    )
    .with_context(|| {
        format!(
            "{} is not filter metadata written by pwfcd train",
            json_path.display()
        )
    })?;
    if meta.actuators != actuators {
        bail!(
            "{}: \"actuators\": {} but this system has {actuators} actuators: the filter was built for another mirror",
            json_path.display(),
            meta.actuators,
        );
    }
    if meta.history == 0 || meta.history > config::MAX_HISTORY as usize {
        bail!(
            "{}: \"history\": {} is outside 1..={}: a filter needs at least one frame of history",
            json_path.display(),
            meta.history,
            config::MAX_HISTORY
        );
    }
    let (m, n) = (meta.actuators as u64, meta.history as u64);
    // At most float64 values of the shape the metadata gives, and a header.
    let npy_bytes = |values: u64| values * 8 + NPY_HEADER_BYTES;
    let (shape, matrix) = read_npy(&with_suffix(&prefix, ".npy"), npy_bytes(m * m * n))?;
    if shape != [m, m * n] {
        bail!(
            "{}.npy has shape {shape:?}; its metadata says ({m}, {})",
            prefix.display(),
            m * n
        );
    }
    let (bshape, bias) = read_npy(&with_suffix(&prefix, ".bias.npy"), npy_bytes(m))?;
    if bshape != [m] {
        bail!(
            "{}.bias.npy has shape {bshape:?}, expected ({m},)",
            prefix.display()
        );
    }
    if matrix.iter().chain(&bias).any(|v| !v.is_finite()) {
        bail!("{}: the filter holds non-finite values", prefix.display());
    }
    if let Some(expected) = data_checksum {
        let found = checksum(&matrix, &bias);
        if found != expected {
            bail!(
                "{}: the matrices are not the ones its .json was written with (checksum {found}, the .json says {expected}): the three files come from different saves; save or train the filter again",
                prefix.display()
            );
        }
    }
    // Whether it may go live is the caller's to decide, by the one rule
    // (rtc::filter::accept): on live POL in the service, on the validation
    // recorded in the file where there is nothing else.
    // A file holds the dense matrix: a filter trained in modes loads as
    // that, without its real-time factors.
    Ok(Filter {
        meta,
        matrix,
        bias,
        head_reconstructor: Vec::new(),
        factored: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use npyz::WriterBuilder;

    /// A filter with distinct entries (so a transpose or a mix-up shows).
    fn sample(history: usize) -> Filter {
        let mut f = Filter::persistence(protocol::N_ACTUATORS, history);
        for (i, v) in f.matrix.iter_mut().enumerate() {
            *v += (i % 977) as f32 * 1e-4;
        }
        for (i, b) in f.bias.iter_mut().enumerate() {
            *b = i as f32 * 0.5;
        }
        f.meta.id = 7;
        f
    }

    fn edit_json(prefix: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
        let path = with_suffix(prefix, ".json");
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        edit(&mut v);
        std::fs::write(&path, v.to_string()).unwrap();
    }

    fn load_error(prefix: &Path) -> String {
        match load(prefix, protocol::N_ACTUATORS) {
            Ok(_) => panic!("{} loaded", prefix.display()),
            Err(e) => format!("{e:#}"),
        }
    }

    #[test]
    fn a_saved_filter_loads_back_equal() {
        let dir = tempfile::tempdir().unwrap();
        let prefix = dir.path().join("f");
        let f = sample(3);
        save(&f, &prefix).unwrap();
        let g = load(&prefix, protocol::N_ACTUATORS).unwrap();
        // A mirror of another count (HAKA's) refuses it, saying both counts.
        let e = match load(&prefix, 2724) {
            Ok(_) => panic!("a 349-actuator filter loaded for 2 724 actuators"),
            Err(e) => format!("{e:#}"),
        };
        assert!(
            e.contains("\"actuators\": 349 but this system has 2724 actuators"),
            "{e}"
        );
        // As JSON: NaN ≠ NaN, and JSON has neither (the persistence filter's
        // α = ∞ comes back as NaN: both are null in the file).
        let json = |m: &FilterMeta| serde_json::to_string(m).unwrap();
        assert_eq!(json(&g.meta), json(&f.meta));
        assert!(g.matrix == f.matrix && g.bias == f.bias);
        // No temporary files left behind.
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 3, "{names:?}");
    }

    /// numpy.asfortranarray(F) saved with numpy.save: the same matrix.
    #[test]
    fn a_fortran_ordered_matrix_is_read_as_the_same_matrix() {
        let dir = tempfile::tempdir().unwrap();
        let prefix = dir.path().join("f");
        let f = sample(2);
        save(&f, &prefix).unwrap();
        let (rows, cols) = (f.meta.actuators, f.meta.actuators * 2);
        let mut column_major = vec![0.0f32; rows * cols];
        for i in 0..rows {
            for j in 0..cols {
                column_major[j * rows + i] = f.matrix[i * cols + j];
            }
        }
        let file = std::io::BufWriter::new(File::create(with_suffix(&prefix, ".npy")).unwrap());
        let mut w = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&[rows as u64, cols as u64])
            .order(npyz::Order::Fortran)
            .writer(file)
            .begin_nd()
            .unwrap();
        w.extend(column_major.iter().copied()).unwrap();
        w.finish().unwrap();
        // The checksum still holds: the same values, stored the other way.
        let g = load(&prefix, protocol::N_ACTUATORS).unwrap();
        assert!(g.matrix == f.matrix, "Fortran order read as C order");
    }

    #[test]
    fn bad_metadata_and_damaged_files_are_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let prefix = dir.path().join("f");
        save(&sample(2), &prefix).unwrap();
        edit_json(&prefix, |v| v["history"] = 0.into());
        let e = load_error(&prefix);
        assert!(e.contains("f.json") && e.contains("\"history\": 0"), "{e}");

        save(&sample(2), &prefix).unwrap();
        edit_json(&prefix, |v| v["actuators"] = 10.into());
        let e = load_error(&prefix);
        assert!(e.contains("f.json") && e.contains("349 actuators"), "{e}");

        // Truncated: the name of the file and what is wrong with it.
        save(&sample(2), &prefix).unwrap();
        let npy = with_suffix(&prefix, ".npy");
        let bytes = std::fs::read(&npy).unwrap();
        std::fs::write(&npy, &bytes[..bytes.len() / 2]).unwrap();
        let e = load_error(&prefix);
        assert!(e.contains("f.npy") && e.contains("truncated"), "{e}");

        // A .json beside another save's matrix (same shape, other values).
        save(&sample(2), &prefix).unwrap();
        let other = dir.path().join("g");
        let mut g = sample(2);
        g.matrix[5] += 1.0;
        save(&g, &other).unwrap();
        std::fs::copy(with_suffix(&other, ".npy"), with_suffix(&prefix, ".npy")).unwrap();
        let e = load_error(&prefix);
        assert!(e.contains("different saves"), "{e}");
    }

    /// A save that fails (here: the .json's place is a directory) leaves
    /// the previous filter whole and no temporary files.
    #[test]
    fn a_failed_save_leaves_the_old_filter() {
        let dir = tempfile::tempdir().unwrap();
        let prefix = dir.path().join("f");
        let old = sample(2);
        save(&old, &prefix).unwrap();
        let temp_json = with_suffix(
            &with_suffix(&prefix, ".json"),
            &format!(".tmp{}", std::process::id()),
        );
        std::fs::create_dir(&temp_json).unwrap();
        let mut new = sample(2);
        new.matrix[0] = 42.0;
        let e = save(&new, &prefix).unwrap_err();
        assert!(format!("{e:#}").contains("unchanged"), "{e:#}");
        std::fs::remove_dir(&temp_json).unwrap();
        let back = load(&prefix, protocol::N_ACTUATORS).unwrap();
        assert!(back.matrix == old.matrix, "the old matrix was overwritten");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 3);
    }

    /// Property: a filter whose .npy, .bias.npy or .json is damaged anywhere
    /// loads as an error, or as a filter whose shapes agree; never a panic
    /// (300 damaged files, the damage mostly in the headers).
    #[test]
    fn damaged_filter_files_never_panic() {
        use pwfc_e2e_tests::damage::{assert_read, damage, Rng};
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("good");
        save(&sample(1), &good).unwrap();
        let originals: Vec<(&str, Vec<u8>)> = [".npy", ".bias.npy", ".json"]
            .into_iter()
            .map(|e| (e, std::fs::read(with_suffix(&good, e)).unwrap()))
            .collect();
        let mut rng = Rng::new(0x9e37_79b9_7f4a_7c15);
        for case in 0..300 {
            let prefix = dir.path().join(format!("c{case}"));
            let which = rng.below(3);
            for (i, (ext, bytes)) in originals.iter().enumerate() {
                let mut b = bytes.clone();
                if i == which {
                    // Headers and metadata are where a loader trusts sizes.
                    let head = if *ext == ".json" { b.len() } else { 256 };
                    damage(&mut b, head, &[], &mut rng);
                }
                std::fs::write(with_suffix(&prefix, ext), &b).unwrap();
            }
            assert_read(
                &format!("case {case}"),
                &format!("c{case}"),
                || load(&prefix, protocol::N_ACTUATORS),
                |f| {
                    let (m, n) = (f.meta.actuators, f.meta.history);
                    assert!(
                        n >= 1 && f.matrix.len() == m * m * n && f.bias.len() == m,
                        "case {case}"
                    );
                },
            );
        }
    }

    /// A filter is saved only into a directory another user cannot prepare,
    /// and a link planted at one of its temporary names is refused, never
    /// written through (the victim keeps its contents).
    #[test]
    fn a_filter_is_never_saved_through_a_planted_link() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let victim = dir.path().join("victim");
        std::fs::write(&victim, "precious").unwrap();
        let prefix = dir.path().join("f");
        let planted = with_suffix(
            &with_suffix(&prefix, ".json"),
            &format!(".tmp{}", std::process::id()),
        );
        std::os::unix::fs::symlink(&victim, &planted).unwrap();
        let e = save(&sample(2), &prefix).unwrap_err();
        assert!(
            format!("{e:#}").contains("something is there already"),
            "{e:#}"
        );
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
        let open = dir.path().join("shared");
        std::fs::create_dir(&open).unwrap();
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o1777)).unwrap();
        let e = save(&sample(2), &open.join("f")).unwrap_err();
        assert!(format!("{e:#}").contains("writable by every user"), "{e:#}");
    }
}
