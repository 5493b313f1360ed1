//! The Adaptive Optics Telemetry (AOT) file of a recording, version 2.0.0
//! as the aotpy package reads it: the primary header (AOT-VERS, TIMESYS,
//! AO-MODE = SCAO), the AOT_* tables (empty where nothing applies), the
//! telescope, the natural guide star, the Shack-Hartmann sensor with its
//! measurements (the recorded slopes), the DM, the control loop with its
//! commands, frame rate and delay, and the time table of the frames both
//! hold.
//!
//! Written through cfitsio (fitsio::sys: the tables have variable-length
//! columns, which the fitsio crate's safe API does not write). cfitsio
//! writes their TFORM as '1QD(n)', which aotpy rejects: [`write()`] rewrites
//! each as 'QD(n)' (the same column: a repeat of 1 is the default) once
//! cfitsio has closed the file.

use anyhow::anyhow;
use fitsio::sys::fitsfile;
use std::ffi::CString;
use std::os::raw::c_char;
use std::path::Path;

/// How a column is stored (TFORM).
#[derive(Clone, Copy)]
enum Form {
    /// Text, as wide as its longest value.
    Str,
    /// f64.
    D,
    /// f32.
    E,
    /// i64.
    K,
    /// A variable-length f64 array ('QD').
    QD,
    /// A variable-length f32 array ('QE').
    QE,
}

/// One cell of a row.
#[derive(Clone, Debug)]
enum Cell {
    Str(String),
    F64(f64),
    F32(f32),
    I64(i64),
    F64s(Vec<f64>),
}

fn s(v: &str) -> Cell {
    Cell::Str(v.to_string())
}

const NAN32: Cell = Cell::F32(f32::NAN);
const NONE: Cell = Cell::Str(String::new());

fn empty() -> Cell {
    Cell::F64s(Vec::new())
}

/// A reference to a row of another table.
fn row_ref(uid: &str) -> Cell {
    Cell::Str(row_ref_text(uid))
}

fn row_ref_text(uid: &str) -> String {
    format!("ROWREF<{uid}>")
}

/// A reference to an image extension of this file.
fn image_ref(name: &str) -> Cell {
    Cell::Str(format!("INTREF<{name}>"))
}

/// A column: name, form, unit.
type Column = (&'static str, Form, &'static str);

/// The AOT tables, their columns in the standard's order.
const TABLES: &[(&str, &[Column])] = &[
    (
        "AOT_TIME",
        &[
            ("UID", Form::Str, ""),
            ("TIMESTAMPS", Form::QD, "s"),
            ("FRAME_NUMBERS", Form::QD, "count"),
        ],
    ),
    (
        "AOT_ATMOSPHERIC_PARAMETERS",
        &[
            ("UID", Form::Str, ""),
            ("WAVELENGTH", Form::D, "m"),
            ("TIME_UID", Form::Str, ""),
            ("R0", Form::QE, "m"),
            ("SEEING", Form::QE, "arcsec"),
            ("TAU0", Form::QE, "s"),
            ("THETA0", Form::QE, "rad"),
            ("LAYERS_REL_WEIGHT", Form::Str, ""),
            ("LAYERS_HEIGHT", Form::Str, ""),
            ("LAYERS_LO", Form::Str, ""),
            ("LAYERS_WIND_SPEED", Form::Str, ""),
            ("LAYERS_WIND_DIRECTION", Form::Str, ""),
            ("TRANSFORMATION_MATRIX", Form::Str, ""),
        ],
    ),
    (
        "AOT_ABERRATIONS",
        &[
            ("UID", Form::Str, ""),
            ("MODES", Form::Str, ""),
            ("COEFFICIENTS", Form::Str, ""),
            ("X_OFFSETS", Form::QE, "rad"),
            ("Y_OFFSETS", Form::QE, "rad"),
        ],
    ),
    (
        "AOT_TELESCOPES",
        &[
            ("UID", Form::Str, ""),
            ("TYPE", Form::Str, ""),
            ("LATITUDE", Form::E, "deg"),
            ("LONGITUDE", Form::E, "deg"),
            ("ELEVATION", Form::E, "deg"),
            ("AZIMUTH", Form::E, "deg"),
            ("PARALLACTIC", Form::E, "deg"),
            ("PUPIL_MASK", Form::Str, ""),
            ("PUPIL_ANGLE", Form::E, "rad"),
            ("ENCLOSING_D", Form::D, "m"),
            ("INSCRIBED_D", Form::D, "m"),
            ("OBSTRUCTION_D", Form::D, "m"),
            ("SEGMENT_TYPE", Form::Str, ""),
            ("SEGMENT_SIZE", Form::E, "m"),
            ("SEGMENTS_X", Form::QD, "m"),
            ("SEGMENTS_Y", Form::QD, "m"),
            ("TRANSFORMATION_MATRIX", Form::Str, ""),
            ("ABERRATION_UID", Form::Str, ""),
        ],
    ),
    (
        "AOT_SOURCES",
        &[
            ("UID", Form::Str, ""),
            ("TYPE", Form::Str, ""),
            ("RIGHT_ASCENSION", Form::E, "deg"),
            ("DECLINATION", Form::E, "deg"),
            ("ELEVATION_OFFSET", Form::E, "deg"),
            ("AZIMUTH_OFFSET", Form::E, "deg"),
            ("FWHM", Form::E, "rad"),
        ],
    ),
    (
        "AOT_DETECTORS",
        &[
            ("UID", Form::Str, ""),
            ("TYPE", Form::Str, ""),
            ("SAMPLING_TECHNIQUE", Form::Str, ""),
            ("SHUTTER_TYPE", Form::Str, ""),
            ("FLAT_FIELD", Form::Str, ""),
            ("READOUT_NOISE", Form::D, "electron*s^-1*pix^-1"),
            ("PIXEL_INTENSITIES", Form::Str, ""),
            ("FIELD_CENTRE_X", Form::D, "pix"),
            ("FIELD_CENTRE_Y", Form::D, "pix"),
            ("INTEGRATION_TIME", Form::D, "s"),
            ("COADDS", Form::K, "count"),
            ("DARK", Form::Str, ""),
            ("WEIGHT_MAP", Form::Str, ""),
            ("QUANTUM_EFFICIENCY", Form::D, ""),
            ("PIXEL_SCALE", Form::D, "rad*pix^-1"),
            ("BINNING", Form::K, "count"),
            ("BANDWIDTH", Form::D, "m"),
            ("TRANSMISSION_WAVELENGTH", Form::QE, "m"),
            ("TRANSMISSION", Form::QE, ""),
            ("SKY_BACKGROUND", Form::Str, ""),
            ("GAIN", Form::D, "electron"),
            ("EXCESS_NOISE", Form::D, "electron"),
            ("FILTER", Form::Str, ""),
            ("BAD_PIXEL_MAP", Form::Str, ""),
            ("DYNAMIC_RANGE", Form::D, "dB"),
            ("READOUT_RATE", Form::D, "pix*s^-1"),
            ("FRAME_RATE", Form::D, "frame*s^-1"),
            ("TRANSFORMATION_MATRIX", Form::Str, ""),
        ],
    ),
    (
        "AOT_SCORING_CAMERAS",
        &[
            ("UID", Form::Str, ""),
            ("PUPIL_MASK", Form::Str, ""),
            ("WAVELENGTH", Form::D, "m"),
            ("TRANSFORMATION_MATRIX", Form::Str, ""),
            ("DETECTOR_UID", Form::Str, ""),
            ("ABERRATION_UID", Form::Str, ""),
        ],
    ),
    (
        "AOT_WAVEFRONT_SENSORS",
        &[
            ("UID", Form::Str, ""),
            ("TYPE", Form::Str, ""),
            ("SOURCE_UID", Form::Str, ""),
            ("DIMENSIONS", Form::K, "count"),
            ("N_VALID_SUBAPERTURES", Form::K, "count"),
            ("MEASUREMENTS", Form::Str, ""),
            ("REF_MEASUREMENTS", Form::Str, ""),
            ("SUBAPERTURE_MASK", Form::Str, ""),
            ("MASK_X_OFFSETS", Form::QD, "pix"),
            ("MASK_Y_OFFSETS", Form::QD, "pix"),
            ("SUBAPERTURE_SIZE", Form::E, "pix"),
            ("SUBAPERTURE_INTENSITIES", Form::Str, ""),
            ("WAVELENGTH", Form::E, "m"),
            ("OPTICAL_GAIN", Form::Str, ""),
            ("TRANSFORMATION_MATRIX", Form::Str, ""),
            ("DETECTOR_UID", Form::Str, ""),
            ("ABERRATION_UID", Form::Str, ""),
            ("NCPA_UID", Form::Str, ""),
        ],
    ),
    (
        "AOT_WAVEFRONT_SENSORS_SHACK_HARTMANN",
        &[
            ("UID", Form::Str, ""),
            ("CENTROIDING_ALGORITHM", Form::Str, ""),
            ("CENTROID_GAINS", Form::Str, ""),
            ("SPOT_FWHM", Form::Str, ""),
        ],
    ),
    (
        "AOT_WAVEFRONT_CORRECTORS",
        &[
            ("UID", Form::Str, ""),
            ("TYPE", Form::Str, ""),
            ("TELESCOPE_UID", Form::Str, ""),
            ("N_VALID_ACTUATORS", Form::K, "count"),
            ("PUPIL_MASK", Form::Str, ""),
            ("TFZ_NUM", Form::QD, ""),
            ("TFZ_DEN", Form::QD, ""),
            ("TRANSFORMATION_MATRIX", Form::Str, ""),
            ("ABERRATION_UID", Form::Str, ""),
        ],
    ),
    (
        "AOT_WAVEFRONT_CORRECTORS_DM",
        &[
            ("UID", Form::Str, ""),
            ("ACTUATORS_X", Form::QD, "m"),
            ("ACTUATORS_Y", Form::QD, "m"),
            ("INFLUENCE_FUNCTION", Form::Str, ""),
            ("STROKE", Form::E, "m"),
        ],
    ),
    (
        "AOT_LOOPS",
        &[
            ("UID", Form::Str, ""),
            ("TYPE", Form::Str, ""),
            ("COMMANDED_UID", Form::Str, ""),
            ("TIME_UID", Form::Str, ""),
            ("STATUS", Form::Str, ""),
            ("COMMANDS", Form::Str, ""),
            ("REF_COMMANDS", Form::Str, ""),
            ("FRAMERATE", Form::D, "Hz"),
            ("DELAY", Form::D, "frame"),
            ("TIME_FILTER_NUM", Form::Str, ""),
            ("TIME_FILTER_DEN", Form::Str, ""),
        ],
    ),
    (
        "AOT_LOOPS_CONTROL",
        &[
            ("UID", Form::Str, ""),
            ("INPUT_SENSOR_UID", Form::Str, ""),
            ("MODES", Form::Str, ""),
            ("MODAL_COEFFICIENTS", Form::Str, ""),
            ("CONTROL_MATRIX", Form::Str, ""),
            ("MEASUREMENTS_TO_MODES", Form::Str, ""),
            ("MODES_TO_COMMANDS", Form::Str, ""),
            ("INTERACTION_MATRIX", Form::Str, ""),
            ("COMMANDS_TO_MODES", Form::Str, ""),
            ("MODES_TO_MEASUREMENTS", Form::Str, ""),
            ("RESIDUAL_COMMANDS", Form::Str, ""),
        ],
    ),
];

/// What an AOT file of a pwfc recording describes.
pub struct AotSystem {
    /// UTC, FITS format (YYYY-MM-DDThh:mm:ss.sss).
    pub date_beg: String,
    pub date_end: String,
    pub frame_rate_hz: f64,
    pub latency_frames: f64,
    pub telescope_diameter_m: f64,
    pub obstruction_m: f64,
    pub dm_stroke_m: f64,
    pub actuators: usize,
    pub subapertures: usize,
    /// The frames that both slopes and commands hold, in order.
    pub frame_numbers: Vec<u64>,
    /// UNIX seconds of each of those frames.
    pub timestamps_s: Vec<f64>,
    /// frames × (x of every subaperture, then y), pixels.
    pub slopes_px: Vec<f32>,
    /// frames × actuators, nm.
    pub commands_nm: Vec<f32>,
}

/// cfitsio with error checks that name the file.
struct Raw<'a> {
    f: *mut fitsfile,
    path: &'a Path,
}

impl Raw<'_> {
    fn check(&self, status: i32, what: &str) -> anyhow::Result<()> {
        if status == 0 {
            Ok(())
        } else {
            Err(crate::fits::cfitsio_error(self.path, what, status))
        }
    }

    fn key_str(&self, key: &str, value: &str, comment: &str) -> anyhow::Result<()> {
        let (k, v, c) = (cstr(key)?, cstr(value)?, cstr(comment)?);
        let mut status = 0;
        // SAFETY: open file; NUL-terminated strings alive for the call.
        unsafe { fitsio::sys::ffukys(self.f, k.as_ptr(), v.as_ptr(), c.as_ptr(), &mut status) };
        self.check(status, &format!("keyword {key}"))
    }

    fn table(&self, extname: &str, columns: &[Column], rows: &[Vec<Cell>]) -> anyhow::Result<()> {
        let width = |c: usize| {
            rows.iter()
                .map(|r| match &r[c] {
                    Cell::Str(s) => s.len(),
                    _ => 0,
                })
                .max()
                .unwrap_or(8)
                .max(1)
        };
        let mut ttype = Vec::new();
        let mut tform = Vec::new();
        let mut tunit = Vec::new();
        for (i, (name, form, unit)) in columns.iter().enumerate() {
            ttype.push(cstr(name)?);
            tform.push(cstr(&match form {
                Form::Str => format!("{}A", width(i)),
                Form::D => "1D".into(),
                Form::E => "1E".into(),
                Form::K => "1K".into(),
                Form::QD => "1QD".into(),
                Form::QE => "1QE".into(),
            })?);
            tunit.push(cstr(unit)?);
        }
        let ptrs = |v: &[CString]| {
            v.iter()
                .map(|s| s.as_ptr() as *mut c_char)
                .collect::<Vec<_>>()
        };
        let (mut pt, mut pf, mut pu) = (ptrs(&ttype), ptrs(&tform), ptrs(&tunit));
        let ext = cstr(extname)?;
        let mut status = 0;
        // SAFETY: arrays of `columns.len()` NUL-terminated strings, alive for the call.
        unsafe {
            fitsio::sys::ffcrtb(
                self.f,
                2, // BINARY_TBL
                0,
                columns.len() as i32,
                pt.as_mut_ptr(),
                pf.as_mut_ptr(),
                pu.as_mut_ptr(),
                ext.as_ptr(),
                &mut status,
            )
        };
        self.check(status, &format!("table {extname}"))?;
        for (r, row) in rows.iter().enumerate() {
            assert_eq!(
                row.len(),
                columns.len(),
                "{extname}: a row of {} cells",
                row.len()
            );
            let (col_row, elem) = ((r + 1) as i64, 1);
            for (c, cell) in row.iter().enumerate() {
                let col = (c + 1) as i32;
                // SAFETY: open file, current HDU this table; each pointer is
                // valid for the number of elements passed.
                unsafe {
                    match cell {
                        Cell::Str(v) => {
                            let v = cstr(v)?;
                            let mut p = [v.as_ptr() as *mut c_char];
                            fitsio::sys::ffpcls(
                                self.f,
                                col,
                                col_row,
                                elem,
                                1,
                                p.as_mut_ptr(),
                                &mut status,
                            );
                        }
                        Cell::F64(v) => {
                            let mut v = *v;
                            fitsio::sys::ffpcld(self.f, col, col_row, elem, 1, &mut v, &mut status);
                        }
                        Cell::F32(v) => {
                            let mut v = *v;
                            fitsio::sys::ffpcle(self.f, col, col_row, elem, 1, &mut v, &mut status);
                        }
                        Cell::I64(v) => {
                            let mut v = *v;
                            fitsio::sys::ffpcljj(
                                self.f,
                                col,
                                col_row,
                                elem,
                                1,
                                &mut v,
                                &mut status,
                            );
                        }
                        Cell::F64s(v) if v.is_empty() => {}
                        Cell::F64s(v) => {
                            let mut v = v.clone();
                            fitsio::sys::ffpcld(
                                self.f,
                                col,
                                col_row,
                                elem,
                                v.len() as i64,
                                v.as_mut_ptr(),
                                &mut status,
                            );
                        }
                    }
                }
                self.check(status, &format!("{extname} column {}", columns[c].0))?;
            }
        }
        Ok(())
    }

    /// A float image extension `name`, axes fastest first (FITS order).
    fn image(
        &self,
        name: &str,
        axes: &[usize],
        data: &[f32],
        cards: &[(&str, &str)],
    ) -> anyhow::Result<()> {
        assert_eq!(axes.iter().product::<usize>(), data.len());
        let mut naxes: Vec<std::os::raw::c_long> = axes.iter().map(|&a| a as _).collect();
        let mut status = 0;
        // SAFETY: open file; `naxes` holds `axes.len()` lengths; `data` their product.
        unsafe {
            fitsio::sys::ffcrim(
                self.f,
                -32,
                naxes.len() as i32,
                naxes.as_mut_ptr(),
                &mut status,
            );
            if status == 0 && !data.is_empty() {
                fitsio::sys::ffppre(
                    self.f,
                    0,
                    1,
                    data.len() as i64,
                    data.as_ptr() as *mut f32,
                    &mut status,
                );
            }
        }
        self.check(status, &format!("image {name}"))?;
        self.key_str("EXTNAME", name, "extension name")?;
        for (k, v) in cards {
            self.key_str(k, v, "")?;
        }
        Ok(())
    }
}

fn cstr(s: &str) -> anyhow::Result<CString> {
    CString::new(s).map_err(|_| anyhow!("a NUL in FITS text {s:?}"))
}

const LOOP_TIME: &str = "Loop time";
const TELESCOPE: &str = "Keck II";
const NGS: &str = "NGS";
const WFS: &str = "SHWFS";
const DM: &str = "Xinetics DM";
const LOOP: &str = "HO loop";
const MEASUREMENTS: &str = "SHWFS MEASUREMENTS";
const COMMANDS: &str = "DM COMMANDS";

/// Write `path` (which must not exist) for `sys`.
pub fn write(path: &Path, sys: &AotSystem) -> anyhow::Result<()> {
    let frames = sys.frame_numbers.len();
    assert_eq!(sys.timestamps_s.len(), frames);
    assert_eq!(sys.slopes_px.len(), frames * 2 * sys.subapertures);
    assert_eq!(sys.commands_nm.len(), frames * sys.actuators);
    // Not exists(), which follows links: a dangling link planted here
    // would have cfitsio create its target.
    if std::fs::symlink_metadata(path).is_ok() {
        return Err(anyhow!("{} exists", path.display()));
    }
    {
        let mut file = fitsio::FitsFile::create(path)
            .open()
            .map_err(|e| anyhow!("cannot create {}: {e}", path.display()))?;
        // SAFETY: the handle stays open (owned by `file`) while `raw` is used.
        let raw = Raw {
            f: unsafe { file.as_raw() },
            path,
        };
        raw.key_str(
            "AOT-VERS",
            "2.0.0",
            "Adaptive Optics Telemetry standard version",
        )?;
        raw.key_str("TIMESYS", "UTC", "")?;
        raw.key_str("AO-MODE", "SCAO", "")?;
        raw.key_str("DATE-BEG", &sys.date_beg, "first frame (UTC)")?;
        raw.key_str("DATE-END", &sys.date_end, "last frame (UTC)")?;
        raw.key_str("SYS-NAME", "Keck II AO (pwfc)", "")?;
        raw.key_str("ORIGIN", "pwfc", "")?;
        raw.key_str("PWFCVERS", env!("CARGO_PKG_VERSION"), "")?;
        let has_time = frames > 0;
        for (name, columns) in TABLES {
            let rows: Vec<Vec<Cell>> = match *name {
                "AOT_TIME" if has_time => vec![vec![
                    s(LOOP_TIME),
                    Cell::F64s(sys.timestamps_s.clone()),
                    Cell::F64s(sys.frame_numbers.iter().map(|&n| n as f64).collect()),
                ]],
                "AOT_TELESCOPES" => vec![vec![
                    s(TELESCOPE),
                    s("Main Telescope"),
                    NAN32,
                    NAN32,
                    NAN32,
                    NAN32,
                    NAN32,
                    NONE,
                    NAN32,
                    Cell::F64(sys.telescope_diameter_m),
                    Cell::F64(f64::NAN),
                    Cell::F64(sys.obstruction_m),
                    s("Monolithic"),
                    NAN32,
                    empty(),
                    empty(),
                    NONE,
                    NONE,
                ]],
                "AOT_SOURCES" => vec![vec![
                    s(NGS),
                    s("Natural Guide Star"),
                    NAN32,
                    NAN32,
                    NAN32,
                    NAN32,
                    NAN32,
                ]],
                "AOT_WAVEFRONT_SENSORS" => vec![vec![
                    s(WFS),
                    s("Shack-Hartmann"),
                    row_ref(NGS),
                    Cell::I64(2),
                    Cell::I64(sys.subapertures as i64),
                    if has_time {
                        image_ref(MEASUREMENTS)
                    } else {
                        NONE
                    },
                    NONE,
                    NONE,
                    empty(),
                    empty(),
                    Cell::F32(4.0),
                    NONE,
                    NAN32,
                    NONE,
                    NONE,
                    NONE,
                    NONE,
                    NONE,
                ]],
                "AOT_WAVEFRONT_SENSORS_SHACK_HARTMANN" => {
                    vec![vec![s(WFS), s("thresholded centre of gravity"), NONE, NONE]]
                }
                "AOT_WAVEFRONT_CORRECTORS" => vec![vec![
                    s(DM),
                    s("Deformable Mirror"),
                    row_ref(TELESCOPE),
                    Cell::I64(sys.actuators as i64),
                    NONE,
                    empty(),
                    empty(),
                    NONE,
                    NONE,
                ]],
                "AOT_WAVEFRONT_CORRECTORS_DM" => vec![vec![
                    s(DM),
                    empty(),
                    empty(),
                    NONE,
                    Cell::F32(sys.dm_stroke_m as f32),
                ]],
                "AOT_LOOPS" => vec![vec![
                    s(LOOP),
                    s("Control Loop"),
                    row_ref(DM),
                    if has_time { row_ref(LOOP_TIME) } else { NONE },
                    s("Closed"),
                    if has_time { image_ref(COMMANDS) } else { NONE },
                    NONE,
                    Cell::F64(sys.frame_rate_hz),
                    Cell::F64(sys.latency_frames),
                    NONE,
                    NONE,
                ]],
                "AOT_LOOPS_CONTROL" => vec![vec![
                    s(LOOP),
                    row_ref(WFS),
                    NONE,
                    NONE,
                    NONE,
                    NONE,
                    NONE,
                    NONE,
                    NONE,
                    NONE,
                    NONE,
                ]],
                _ => Vec::new(),
            };
            raw.table(name, columns, &rows)?;
        }
        if has_time {
            let time = row_ref_text(LOOP_TIME);
            raw.image(
                MEASUREMENTS,
                &[sys.subapertures, 2, frames],
                &sys.slopes_px,
                &[("TIME_UID", &time), ("BUNIT", "pix")],
            )?;
            raw.image(
                COMMANDS,
                &[sys.actuators, frames],
                &sys.commands_nm,
                &[("TIME_UID", &time), ("BUNIT", "nm")],
            )?;
        }
        drop(file);
    }
    fix_variable_length_forms(path)
}

/// Rewrite cfitsio's '1QD(n)' / '1QE(n)' TFORMs as 'QD(n)' / 'QE(n)', and
/// those of columns without arrays as 'QD(0)' (aotpy's parser takes no
/// repeat count on variable-length columns, and reads an empty one only
/// with its maximum).
fn fix_variable_length_forms(path: &Path) -> anyhow::Result<()> {
    let mut file = fitsio::FitsFile::edit(path)
        .map_err(|e| anyhow!("cannot reopen {}: {e}", path.display()))?;
    // SAFETY: the handle stays open (owned by `file`) while `raw` is used.
    let raw = Raw {
        f: unsafe { file.as_raw() },
        path,
    };
    let mut status = 0;
    let mut hdus = 0;
    // SAFETY: open file; out-pointers valid.
    unsafe { fitsio::sys::ffthdu(raw.f, &mut hdus, &mut status) };
    raw.check(status, "count HDUs")?;
    for hdu in 2..=hdus {
        let mut kind = 0;
        // SAFETY: as above.
        unsafe { fitsio::sys::ffmahd(raw.f, hdu, &mut kind, &mut status) };
        raw.check(status, "move to an HDU")?;
        if kind != 2 {
            continue; // not a binary table
        }
        let mut ncols = 0;
        // SAFETY: as above.
        unsafe { fitsio::sys::ffgncl(raw.f, &mut ncols, &mut status) };
        raw.check(status, "count columns")?;
        for c in 1..=ncols {
            let key = cstr(&format!("TFORM{c}"))?;
            let mut value = [0 as c_char; 72];
            // SAFETY: ffgkys writes at most 68 characters and a NUL.
            unsafe {
                fitsio::sys::ffgkys(
                    raw.f,
                    key.as_ptr(),
                    value.as_mut_ptr(),
                    std::ptr::null_mut(),
                    &mut status,
                )
            };
            raw.check(status, "read a TFORM")?;
            // SAFETY: NUL-terminated by ffgkys.
            let form = unsafe { std::ffi::CStr::from_ptr(value.as_ptr()) }
                .to_string_lossy()
                .trim()
                .to_string();
            if let Some(rest) = form.strip_prefix("1Q") {
                // A column cfitsio wrote no array to has no maximum: (0).
                let max = if rest.contains('(') { "" } else { "(0)" };
                let fixed = cstr(&format!("Q{rest}{max}"))?;
                // SAFETY: as above; NUL-terminated strings.
                unsafe {
                    fitsio::sys::ffmkys(
                        raw.f,
                        key.as_ptr(),
                        fixed.as_ptr(),
                        std::ptr::null(),
                        &mut status,
                    )
                };
                raw.check(status, "rewrite a TFORM")?;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(frames: usize) -> AotSystem {
        let (subapertures, actuators) = (4, 3);
        AotSystem {
            date_beg: "2026-12-16T20:00:00.000".into(),
            date_end: "2026-12-16T20:00:01.000".into(),
            frame_rate_hz: 1000.0,
            latency_frames: 2.0,
            telescope_diameter_m: 10.95,
            obstruction_m: 2.6,
            dm_stroke_m: 4e-6,
            actuators,
            subapertures,
            frame_numbers: (100..100 + frames as u64).collect(),
            timestamps_s: (0..frames).map(|i| 1.8e9 + i as f64 * 1e-3).collect(),
            slopes_px: (0..frames * 2 * subapertures).map(|i| i as f32).collect(),
            commands_nm: (0..frames * actuators).map(|i| -(i as f32)).collect(),
        }
    }

    /// The file has the AOT tables, images in numpy order (frames, 2, N),
    /// and every variable-length TFORM without cfitsio's repeat count.
    #[test]
    fn writes_the_aot_tables_and_images_aotpy_expects() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("aot.fits");
        write(&path, &small(3)).unwrap();
        let text = String::from_utf8_lossy(&std::fs::read(&path).unwrap()).into_owned();
        for (name, _) in TABLES {
            assert!(text.contains(&format!("EXTNAME = '{name}")), "{name}");
        }
        assert!(!text.contains("'1QD"), "a '1QD' TFORM is left");
        assert!(text.contains("'QD(3)   '"));
        assert!(
            text.contains("'QD(0)   '"),
            "an empty variable-length column without (0)"
        );
        assert!(text.contains("AOT-VERS= '2.0.0   '"));
        let mut f = fitsio::FitsFile::open(&path).unwrap();
        let hdu = f.hdu(MEASUREMENTS).unwrap();
        let v: Vec<f32> = hdu.read_image(&mut f).unwrap();
        assert_eq!(v, small(3).slopes_px);
        match hdu.info {
            fitsio::hdu::HduInfo::ImageInfo { shape, .. } => assert_eq!(shape, vec![3, 2, 4]),
            _ => panic!("not an image"),
        }
        // No frames: the tables, no images, no dangling references.
        let path = dir.path().join("empty.fits");
        write(&path, &small(0)).unwrap();
        let text = String::from_utf8_lossy(&std::fs::read(&path).unwrap()).into_owned();
        assert!(!text.contains("INTREF<"));
    }
}
