//! Plain float arrays in .npy files, as numpy writes and reads them.

use anyhow::{bail, Context};
use npyz::WriterBuilder;
use std::path::Path;

/// Write `data` (C order) as a float32 array of `shape` into a new file
/// (never over one, never through a link: [`plumbing::outputs::create_new`]).
pub fn write_npy(path: &Path, shape: &[u64], data: &[f32]) -> anyhow::Result<()> {
    let file = std::io::BufWriter::new(plumbing::outputs::create_new(path)?);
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
/// the file was written in: a regular file of at most `max_bytes`
/// ([`crate::inputs::read_regular`]), whose shape's element count fits the
/// data it holds.
pub fn read_npy(path: &Path, max_bytes: u64) -> anyhow::Result<(Vec<u64>, Vec<f32>)> {
    let bytes = crate::inputs::read_regular(path, max_bytes)?;
    let npy = npyz::NpyFile::new(&bytes[..])
        .with_context(|| format!("{} is not an .npy file", path.display()))?;
    let shape = npy.shape().to_vec();
    shape
        .iter()
        .try_fold(1u64, |n, &d| n.checked_mul(d))
        .filter(|&n| n <= bytes.len() as u64)
        .ok_or_else(|| {
            anyhow::anyhow!(
                "{}: its header's shape {shape:?} holds more values than the file's {} bytes (a damaged or forged file)",
                path.display(),
                bytes.len()
            )
        })?;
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A header whose shape's element count wraps around u64, or exceeds
    /// the file, is an error naming the file, never a panic or an allocation.
    #[test]
    fn a_forged_shape_is_refused_before_anything_is_allocated() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pol.npy");
        for (shape, order) in [
            ("(4611686018427387904, 4)", "True"),
            ("(1000000000, 349)", "False"),
        ] {
            let header =
                format!("{{'descr': '<f4', 'fortran_order': {order}, 'shape': {shape}, }}");
            let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
            let pad = 64 - (10 + header.len() + 1) % 64;
            let h = format!("{header}{}\n", " ".repeat(pad));
            bytes.extend_from_slice(&(h.len() as u16).to_le_bytes());
            bytes.extend_from_slice(h.as_bytes());
            bytes.extend_from_slice(&[0u8; 64]);
            std::fs::write(&path, &bytes).unwrap();
            let e = read_npy(&path, 1 << 20).unwrap_err();
            assert!(format!("{e:#}").contains("pol.npy"), "{e:#}");
        }
    }
}
