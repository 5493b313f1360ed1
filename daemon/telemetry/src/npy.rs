//! Plain float arrays in .npy files, as numpy writes and reads them.

use anyhow::{bail, Context};
use npyz::WriterBuilder;
use std::path::Path;

/// Write `data` (C order) as a float32 array of `shape`.
pub fn write_npy(path: &Path, shape: &[u64], data: &[f32]) -> anyhow::Result<()> {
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

/// Read a float array (f4 or f8) and its shape, in C order whatever order
/// the file was written in.
pub fn read_npy(path: &Path) -> anyhow::Result<(Vec<u64>, Vec<f32>)> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let npy = npyz::NpyFile::new(&bytes[..])
        .with_context(|| format!("{} is not an .npy file", path.display()))?;
    let shape = npy.shape().to_vec();
    let fortran = npy.order() == npyz::Order::Fortran;
    if fortran && shape.len() > 2 {
        bail!(
            "{}: a Fortran-ordered array of {} dimensions; save it in C order (numpy.ascontiguousarray)",
            path.display(),
            shape.len()
        );
    }
    let descr = npy
        .dtype()
        .descr()
        .trim_matches(|c| c == '\'' || c == '"')
        .to_string();
    let damaged = || {
        format!(
            "{}: the data are shorter than its header's shape {shape:?} (a truncated or damaged file)",
            path.display()
        )
    };
    let data: Vec<f32> = match descr.as_str() {
        "<f4" => npy.into_vec::<f32>().with_context(damaged)?,
        "<f8" => npy
            .into_vec::<f64>()
            .with_context(damaged)?
            .into_iter()
            .map(|v| v as f32)
            .collect(),
        other => bail!(
            "{}: dtype {other} is not float32 or float64",
            path.display()
        ),
    };
    if fortran && shape.len() == 2 {
        // Column-major (rows, cols): element (i, j) at j·rows + i.
        let (rows, cols) = (shape[0] as usize, shape[1] as usize);
        let mut c = vec![0.0f32; data.len()];
        for j in 0..cols {
            for i in 0..rows {
                c[i * cols + j] = data[j * rows + i];
            }
        }
        return Ok((shape, c));
    }
    Ok((shape, data))
}
