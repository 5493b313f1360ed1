//! POL sequences on disk, as training records: a `pol.npy` or `pol.fits`
//! that `pwfcd record` wrote (their gap-free segments, oldest first), or
//! a plain .npy of shape (frames, actuators).

use crate::fits;
use crate::npy::{read_npy, write_npy};
use crate::rows::ValuesRow;
use anyhow::{bail, Context};
use rtc::filter::PolRecord;
use std::path::Path;

/// A `pol.npy` this recorder wrote, as training records of `actuators`:
/// its gap-free segments, oldest first.
pub fn read_pol_recording(
    bytes: &[u8],
    path: &Path,
    actuators: usize,
) -> anyhow::Result<Vec<rtc::filter::PolRecord>> {
    let not_npy = || format!("{}: not a readable .npy file", path.display());
    let rows: Vec<ValuesRow> = npyz::NpyFile::new(bytes)
        .with_context(not_npy)?
        .into_vec()
        .with_context(|| {
            format!(
                "{}: not a pwfcd POL recording (fields frame_counter, …, values_nm[actuators])",
                path.display()
            )
        })?;
    if let Some(r) = rows.first() {
        check_width(path, r.values.len(), actuators)?;
    }
    let counters: Vec<u64> = rows.iter().map(|r| r.head.frame_counter).collect();
    let values: Vec<f32> = rows.iter().flat_map(|r| r.values.iter().copied()).collect();
    pol_segments(&counters, &values, actuators, path)
}

fn check_width(path: &Path, found: usize, actuators: usize) -> anyhow::Result<()> {
    if found != actuators {
        anyhow::bail!(
            "{}: values_nm holds {found} values a frame, but this geometry has {actuators} actuators (recorded with another sim.geometry?)",
            path.display()
        );
    }
    Ok(())
}

/// A `pol.fits` this recorder wrote (table POL), as training records of
/// `actuators`: its gap-free segments, oldest first.
pub fn read_pol_fits(path: &Path, actuators: usize) -> anyhow::Result<Vec<rtc::filter::PolRecord>> {
    let counters = fits::read_i64_column(path, "POL", "frame_counter")?;
    let (values, repeat) = fits::read_f32_column(path, "POL", "values_nm")?;
    check_width(path, repeat, actuators)?;
    if let Some(c) = counters.iter().find(|&&c| c < 0) {
        anyhow::bail!("{}: frame counter {c} is negative", path.display());
    }
    let counters: Vec<u64> = counters.iter().map(|&c| c as u64).collect();
    pol_segments(&counters, &values, actuators, path)
}

/// The largest POL file read whole (a day at 1 kHz of 349 actuators is
/// 120 GB; a training window is well under this).
const MAX_POL_BYTES: u64 = 64 << 30;

/// A recording's frames as contiguous segments (one row of `values`, of
/// `width`, per counter, in order; a new segment at each gap in the
/// counters): training adds over them, so a lost frame costs the samples
/// that cross it.
fn pol_segments(
    counters: &[u64],
    values: &[f32],
    width: usize,
    path: &Path,
) -> anyhow::Result<Vec<rtc::filter::PolRecord>> {
    let mut segments: Vec<rtc::filter::PolRecord> = Vec::new();
    for (i, (&k, row)) in counters
        .iter()
        .zip(values.chunks_exact(width.max(1)))
        .enumerate()
    {
        if row.iter().any(|v| !v.is_finite()) {
            anyhow::bail!("{}: frame {k} holds non-finite values", path.display());
        }
        if i == 0 || k != counters[i - 1] + 1 {
            segments.push(rtc::filter::PolRecord::new(width, k, 0));
        }
        segments
            .last_mut()
            .expect("a segment was started")
            .push(row);
    }
    if segments.len() > 1 {
        tracing::info!(
            file = %path.display(),
            frames = counters.len(),
            segments = segments.len(),
            "the recording has gaps: training adds over its gap-free segments"
        );
    }
    Ok(segments)
}

/// A POL sequence from an .npy of shape (frames, actuators) (one segment),
/// or a `pol.npy` or `pol.fits` that `pwfcd record` wrote (its gap-free
/// segments, oldest first).
pub fn load_pol(path: &Path, actuators: usize) -> anyhow::Result<Vec<PolRecord>> {
    let mut magic = [0u8; 9];
    let fits = std::io::Read::read_exact(&mut crate::inputs::open_regular(path)?, &mut magic)
        .is_ok()
        && &magic == b"SIMPLE  =";
    if fits {
        return read_pol_fits(path, actuators);
    }
    let bytes = crate::inputs::read_regular(path, MAX_POL_BYTES)?;
    let npy = npyz::NpyFile::new(&bytes[..])
        .with_context(|| format!("{} is not an .npy file", path.display()))?;
    if matches!(npy.dtype(), npyz::DType::Record(_)) {
        return read_pol_recording(&bytes, path, actuators);
    }
    let (shape, data) = read_npy(path, MAX_POL_BYTES)?;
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
    Ok(vec![PolRecord {
        actuators,
        first_frame: 0,
        data,
    }])
}

pub fn save_pol(record: &PolRecord, path: &Path) -> anyhow::Result<()> {
    write_npy(
        path,
        &[record.frames() as u64, record.actuators as u64],
        &record.data,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::fits::Card;
    use crate::rows::{wide_dtype, writer, ValuesHead, Wide, Writer};
    use protocol::services::TelemetryHeader;
    use protocol::N_ACTUATORS;

    fn values_row(h: &TelemetryHeader, values_nm: &[f32]) -> ValuesRow {
        Wide {
            head: ValuesHead::from(h),
            values: values_nm.to_vec(),
        }
    }

    fn pol_writer(path: &Path, width: usize) -> Writer<ValuesRow> {
        writer::<ValuesRow>(path, &wide_dtype::<ValuesHead>("values_nm", width)).unwrap()
    }

    /// A recording with gaps reads back as its gap-free segments, in order,
    /// at Keck-II's width and HAKA's; numpy sees the values as one field
    /// of the geometry's width; a loader for another geometry refuses it.
    #[test]
    fn a_pol_recording_reads_back_as_its_segments() {
        for m in [N_ACTUATORS, 2724] {
            let path =
                std::env::temp_dir().join(format!("pwfc-pol-{m}-{}.npy", std::process::id()));
            let mut w = pol_writer(&path, m);
            let counters: Vec<u64> = (100..110).chain(200..230).chain(300..305).collect();
            for &k in &counters {
                let header = TelemetryHeader {
                    frame_counter: k,
                    ..Default::default()
                };
                w.push(&values_row(&header, &vec![k as f32; m])).unwrap();
            }
            w.finish().unwrap();
            let bytes = std::fs::read(&path).unwrap();
            let npy_header = String::from_utf8_lossy(&bytes[..256]).into_owned();
            assert!(
                npy_header.contains(&format!("('values_nm', '<f4', ({m},))")),
                "{npy_header}"
            );
            let segments = read_pol_recording(&bytes, &path, m).unwrap();
            std::fs::remove_file(&path).unwrap();
            let spans: Vec<(u64, usize)> = segments
                .iter()
                .map(|r| (r.first_frame, r.frames()))
                .collect();
            assert_eq!(spans, vec![(100, 10), (200, 30), (300, 5)]);
            for r in &segments {
                assert_eq!(r.actuators, m);
                for i in 0..r.frames() {
                    assert_eq!(r.data[i * m], (r.first_frame + i as u64) as f32);
                }
            }
            // The plain-array loader takes the same file through its dtype check.
            let path2 =
                std::env::temp_dir().join(format!("pwfc-pol2-{m}-{}.npy", std::process::id()));
            std::fs::write(&path2, &bytes).unwrap();
            let via_loader = load_pol(&path2, m).unwrap();
            let other = load_pol(&path2, m + 1).unwrap_err();
            std::fs::remove_file(&path2).unwrap();
            assert_eq!(
                via_loader.iter().map(|r| r.frames()).collect::<Vec<_>>(),
                vec![10, 30, 5]
            );
            assert!(
                format!("{other:#}").contains(&format!(
                    "holds {m} values a frame, but this geometry has {}",
                    m + 1
                )),
                "{other:#}"
            );
        }
    }

    /// The same POL rows (frame counters `counters`, values `value(k, a)`)
    /// as DIR/pol.fits and DIR/pol.npy; the FITS file is flushed every 7
    /// rows, so its rows must continue where they stopped.
    fn write_pol_pair(
        dir: &Path,
        counters: &[u64],
        value: impl Fn(u64, usize) -> f32,
    ) -> (std::path::PathBuf, std::path::PathBuf) {
        let (fits_path, npy_path) = (dir.join("pol.fits"), dir.join("pol.npy"));
        let mut t = fits::TableFile::create(
            &fits_path,
            "POL",
            ValuesRow::columns("values_nm", N_ACTUATORS),
            &[Card::new("ORIGIN", "pwfc", "")],
            &[Card::new("NFRAMES", 0i64, "frames")],
        )
        .unwrap();
        let mut w = pol_writer(&npy_path, N_ACTUATORS);
        for (n, &k) in counters.iter().enumerate() {
            let header = TelemetryHeader {
                frame_counter: k,
                ..Default::default()
            };
            let values: Vec<f32> = (0..N_ACTUATORS).map(|a| value(k, a)).collect();
            let row = values_row(&header, &values);
            t.push(&row);
            w.push(&row).unwrap();
            if n % 7 == 0 {
                t.flush().unwrap();
            }
        }
        t.set(&[Card::new("NFRAMES", counters.len() as u64, "frames")])
            .unwrap();
        t.finish().unwrap();
        w.finish().unwrap();
        (fits_path, npy_path)
    }

    /// Property: a POL recording (FITS table or numpy structured array)
    /// damaged anywhere reads as an error naming the file or as whole
    /// frames, never a panic (200 damaged files of each).
    #[test]
    fn damaged_pol_recordings_never_panic() {
        let dir = tempfile::tempdir().unwrap();
        let counters: Vec<u64> = (0..12).collect();
        let (fits_path, npy_path) = write_pol_pair(dir.path(), &counters, |k, _| k as f32);
        use pwfc_e2e_tests::damage::{assert_read, damage, Rng};
        let mut rng = Rng::new(0x6a09_e667_f3bc_c908);
        for (original, ext) in [(&fits_path, "fits"), (&npy_path, "npy")] {
            let bytes = std::fs::read(original).unwrap();
            for case in 0..200 {
                let mut b = bytes.clone();
                // Headers first half the time: that is where sizes and shapes are read.
                let reach = if rng.below(2) == 0 { 2880 } else { usize::MAX };
                damage(&mut b, reach, &[], &mut rng);
                let p = dir.path().join(format!("d{case}.{ext}"));
                std::fs::write(&p, &b).unwrap();
                assert_read(
                    &format!("{ext} case {case}"),
                    &format!("d{case}"),
                    || {
                        if ext == "fits" {
                            read_pol_fits(&p, N_ACTUATORS)
                        } else {
                            read_pol_recording(&b, &p, N_ACTUATORS)
                        }
                    },
                    |segments| {
                        for r in segments {
                            assert_eq!(r.data.len(), r.frames() * N_ACTUATORS)
                        }
                    },
                );
            }
        }
    }

    /// The FITS table reads back as the numpy file does: the same segments,
    /// the same values, the header keywords in place.
    #[test]
    fn a_fits_pol_recording_reads_back_as_the_numpy_one() {
        let dir = tempfile::tempdir().unwrap();
        let counters: Vec<u64> = (100..110).chain(200..230).chain(300..305).collect();
        let (fits_path, npy_path) = write_pol_pair(dir.path(), &counters, |k, a| {
            (k as f32) * 0.5 + a as f32 * 1e-3
        });
        let from_fits = read_pol_fits(&fits_path, N_ACTUATORS).unwrap();
        let from_npy =
            read_pol_recording(&std::fs::read(&npy_path).unwrap(), &npy_path, N_ACTUATORS).unwrap();
        assert_eq!(from_fits.len(), 3);
        assert_eq!((from_fits[1].first_frame, from_fits[1].frames()), (200, 30));
        for (f, n) in from_fits.iter().zip(&from_npy) {
            assert_eq!((f.first_frame, &f.data), (n.first_frame, &n.data));
        }
        assert_eq!(from_fits[1].data[N_ACTUATORS + 2], 201.0 * 0.5 + 2e-3);
        let all = fits::read_i64_column(&fits_path, "POL", "frame_counter").unwrap();
        assert_eq!(all, counters.iter().map(|&c| c as i64).collect::<Vec<_>>());
        // Keyword rewritten in place, not appended.
        let text = String::from_utf8_lossy(&std::fs::read(&fits_path).unwrap()).into_owned();
        assert_eq!(text.matches("NFRAMES =").count(), 1);
        assert!(text.contains(&format!("NFRAMES = {:>20}", counters.len())));
        // Not a POL table: a clear error.
        let e = fits::read_i64_column(&fits_path, "GAPS", "frame_counter").unwrap_err();
        assert!(format!("{e:#}").contains("no table GAPS"), "{e:#}");
    }

    /// A plain .npy of shape (frames, actuators), as `pwfcd train --save-pol` writes it.
    mod plain_npy {
        use super::super::*;

        /// Property: a damaged POL recording (.npy) read for training gives an
        /// error naming it or whole frames of 349; never a panic.
        #[test]
        fn damaged_pol_recordings_never_panic() {
            use pwfc_e2e_tests::damage::{assert_read, damage, Rng};
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("pol.npy");
            let mut rec = PolRecord::new(protocol::N_ACTUATORS, 0, 20);
            for k in 0..20 {
                rec.push(&[k as f32; protocol::N_ACTUATORS]);
            }
            save_pol(&rec, &path).unwrap();
            let original = std::fs::read(&path).unwrap();
            let mut rng = Rng::new(0x2545_f491_4f6c_dd1d);
            for case in 0..300 {
                let mut b = original.clone();
                damage(&mut b, usize::MAX, &[], &mut rng);
                let p = dir.path().join(format!("p{case}.npy"));
                std::fs::write(&p, &b).unwrap();
                assert_read(
                    &format!("case {case}"),
                    &format!("p{case}"),
                    || load_pol(&p, protocol::N_ACTUATORS),
                    |segments| {
                        for r in segments {
                            assert_eq!(
                                r.data.len(),
                                r.frames() * protocol::N_ACTUATORS,
                                "case {case}"
                            )
                        }
                    },
                );
            }
        }
    }
}
