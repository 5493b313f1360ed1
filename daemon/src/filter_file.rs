//! Filters on disk, for numpy and astropy users: `PREFIX.npy` holds F as
//! float32 of shape (M, n·M) in C order (ŷ = F @ h + b, h newest frame
//! first), `PREFIX.bias.npy` the bias b (M,), and `PREFIX.json` the metadata
//! (id, build time, n, l, α, τ, validation score, the frames it was trained on).
//!
//! ```python
//! import numpy as np, json
//! F = np.load("filter.npy"); b = np.load("filter.bias.npy"); meta = json.load(open("filter.json"))
//! ```

use anyhow::{bail, Context};
use npyz::WriterBuilder;
use rtc::filter::{Filter, FilterMeta, PolRecord};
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

fn write_npy(path: &Path, shape: &[u64], data: &[f32]) -> anyhow::Result<()> {
    let file = std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?,
    );
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(shape)
        .writer(file)
        .begin_nd()?;
    w.extend(data.iter().copied())?;
    w.finish()?;
    Ok(())
}

pub fn save(filter: &Filter, prefix: &Path) -> anyhow::Result<()> {
    let m = filter.meta.actuators as u64;
    let n = filter.meta.history as u64;
    write_npy(&with_suffix(prefix, ".npy"), &[m, m * n], &filter.matrix)?;
    write_npy(&with_suffix(prefix, ".bias.npy"), &[m], &filter.bias)?;
    std::fs::write(
        with_suffix(prefix, ".json"),
        serde_json::to_string_pretty(&filter.meta)?,
    )?;
    Ok(())
}

/// Read a float array (f4 or f8) and its shape.
pub fn read_npy(path: &Path) -> anyhow::Result<(Vec<u64>, Vec<f32>)> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let npy = npyz::NpyFile::new(&bytes[..])
        .with_context(|| format!("{} is not an .npy file", path.display()))?;
    let shape = npy.shape().to_vec();
    let descr = npy
        .dtype()
        .descr()
        .trim_matches(|c| c == '\'' || c == '"')
        .to_string();
    let data: Vec<f32> = match descr.as_str() {
        "<f4" => npy.into_vec::<f32>()?,
        "<f8" => npy
            .into_vec::<f64>()?
            .into_iter()
            .map(|v| v as f32)
            .collect(),
        other => bail!(
            "{}: dtype {other} is not float32 or float64",
            path.display()
        ),
    };
    Ok((shape, data))
}

pub fn load(path: &Path) -> anyhow::Result<Filter> {
    let prefix = prefix_of(path);
    let json_path = with_suffix(&prefix, ".json");
    let meta: FilterMeta = serde_json::from_str(
        &std::fs::read_to_string(&json_path)
            .with_context(|| format!("cannot read the filter metadata {}", json_path.display()))?,
    )
    .with_context(|| {
        format!(
            "{} is not filter metadata written by pwfcd train",
            json_path.display()
        )
    })?;
    let (shape, matrix) = read_npy(&with_suffix(&prefix, ".npy"))?;
    let (m, n) = (meta.actuators as u64, meta.history as u64);
    if shape != [m, m * n] {
        bail!(
            "{}.npy has shape {shape:?}; its metadata says ({m}, {})",
            prefix.display(),
            m * n
        );
    }
    let (bshape, bias) = read_npy(&with_suffix(&prefix, ".bias.npy"))?;
    if bshape != [m] {
        bail!(
            "{}.bias.npy has shape {bshape:?}, expected ({m},)",
            prefix.display()
        );
    }
    if matrix.iter().chain(&bias).any(|v| !v.is_finite()) {
        bail!("{}: the filter holds non-finite values", prefix.display());
    }
    // Whether it may go live is the caller's to decide, by the one rule
    // (rtc::filter::accept): on live POL in the service, on the validation
    // recorded in the file where there is nothing else.
    Ok(Filter {
        meta,
        matrix,
        bias,
        head_reconstructor: Vec::new(),
    })
}

/// A POL sequence from an .npy of shape (frames, actuators), or a
/// `pol.npy` that `pwfcd record` wrote.
pub fn load_pol(path: &Path, actuators: usize) -> anyhow::Result<PolRecord> {
    let mut magic = [0u8; 9];
    let fits = std::io::Read::read_exact(
        &mut File::open(path).with_context(|| format!("cannot read {}", path.display()))?,
        &mut magic,
    )
    .is_ok()
        && &magic == b"SIMPLE  =";
    if fits {
        return crate::record::read_pol_fits(path);
    }
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let npy = npyz::NpyFile::new(&bytes[..])
        .with_context(|| format!("{} is not an .npy file", path.display()))?;
    if matches!(npy.dtype(), npyz::DType::Record(_)) {
        return crate::record::read_pol_recording(&bytes, path);
    }
    let (shape, data) = read_npy(path)?;
    if shape.len() != 2 || shape[1] != actuators as u64 {
        bail!(
            "{}: POL must have shape (frames, {actuators}), found {shape:?}",
            path.display()
        );
    }
    if data.iter().any(|v| !v.is_finite()) {
        bail!(
            "{}: the POL sequence holds non-finite values",
            path.display()
        );
    }
    Ok(PolRecord {
        actuators,
        first_frame: 0,
        data,
    })
}

pub fn save_pol(record: &PolRecord, path: &Path) -> anyhow::Result<()> {
    write_npy(
        path,
        &[record.frames() as u64, record.actuators as u64],
        &record.data,
    )
}
