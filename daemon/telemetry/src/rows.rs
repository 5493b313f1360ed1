//! The row types of every recorded service, defined once for both formats
//! (`telemetry_row!`): a numpy structured array (npyz) and a FITS binary
//! table (columns named as the fields, units from the names). A service
//! whose samples carry a geometry-wide slice is a [`Wide`] row: its fixed
//! fields, then one column as wide as the slice.

use crate::fits;
use anyhow::Context;
use protocol::services::TelemetryHeader;
use protocol::FRAME_PIXELS;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

/// Defines a row type once for both formats: the numpy structured array
/// (npyz) and the FITS table (columns named as the fields, units from the
/// names: [`crate::fits::unit_of`]).
macro_rules! telemetry_row {
    ($(#[$m:meta])* $v:vis struct $name:ident { $($fv:vis $field:ident : $ty:ty,)* }) => {
        $(#[$m])*
        #[derive(npyz::Serialize, npyz::Deserialize, npyz::AutoSerialize, Clone, Copy)]
        pub struct $name { $(pub $field: $ty,)* }

        impl crate::fits::FixedRow for $name {
            fn columns() -> Vec<crate::fits::Column> {
                use crate::fits::Field;
                vec![$(crate::fits::Column {
                    name: stringify!($field),
                    kind: <$ty as Field>::KIND,
                    repeat: <$ty as Field>::REPEAT,
                    unit: crate::fits::unit_of(stringify!($field)),
                },)*]
            }
        }

        impl crate::fits::Row for $name {
            fn push_fields(&self, to: &mut crate::fits::Columns, first: usize) -> usize {
                use crate::fits::Field;
                let mut column = first;
                $(self.$field.push_to(to, column); column += 1;)*
                column
            }
        }
    };
}

/// A row of the fixed fields `R` and, last, one column of f32 as wide as
/// the service's slices (the geometry's actuators or slopes), in both
/// formats: a field `(name, '<f4', (width,))` of the numpy structured
/// array, a column of `width` E values of the FITS table.
#[derive(Clone, Debug, PartialEq)]
pub struct Wide<R> {
    pub head: R,
    pub values: Vec<f32>,
}

impl<R: fits::FixedRow> Wide<R> {
    /// The FITS columns: R's, then `name` of `width`.
    pub fn columns(name: &'static str, width: usize) -> Vec<fits::Column> {
        let mut c = R::columns();
        c.push(fits::Column {
            name,
            kind: fits::Kind::F32,
            repeat: width,
            unit: fits::unit_of(name),
        });
        c
    }
}

impl<R: fits::Row> fits::Row for Wide<R> {
    fn push_fields(&self, to: &mut fits::Columns, first: usize) -> usize {
        let column = self.head.push_fields(to, first);
        to.push_f32(column, &self.values);
        column + 1
    }
}

/// The numpy dtype of `Wide<R>` with its values field `name` of `width`.
pub fn wide_dtype<R: npyz::AutoSerialize>(name: &str, width: usize) -> npyz::DType {
    use npyz::AutoSerialize;
    let npyz::DType::Record(mut fields) = R::default_dtype() else {
        unreachable!("telemetry rows are records")
    };
    fields.push(npyz::Field {
        name: name.to_string(),
        dtype: npyz::DType::Array(width as u64, Box::new(f32::default_dtype())),
    });
    npyz::DType::Record(fields)
}

/// A record dtype split into its first fields and its last, an array of
/// that many elements of the last's type.
pub fn split_wide(
    dtype: &npyz::DType,
) -> Result<(npyz::DType, u64, &npyz::DType), npyz::DTypeError> {
    let bad =
        || npyz::DTypeError::custom("not a telemetry row: a record whose last field is an array");
    let npyz::DType::Record(fields) = dtype else {
        return Err(bad());
    };
    let (last, head) = fields.split_last().ok_or_else(bad)?;
    let npyz::DType::Array(width, inner) = &last.dtype else {
        return Err(bad());
    };
    Ok((npyz::DType::Record(head.to_vec()), *width, inner))
}

pub struct WideWriter<W> {
    head: W,
    values: <f32 as npyz::Serialize>::TypeWriter,
    width: usize,
}

impl<W: npyz::TypeWrite> npyz::TypeWrite for WideWriter<W>
where
    W::Value: Sized,
{
    type Value = Wide<W::Value>;

    fn write_one<T: std::io::Write>(&self, mut to: T, row: &Self::Value) -> std::io::Result<()> {
        if row.values.len() != self.width {
            return Err(std::io::Error::other(format!(
                "a row of {} values in a file of {}",
                row.values.len(),
                self.width
            )));
        }
        self.head.write_one(&mut to, &row.head)?;
        for v in &row.values {
            self.values.write_one(&mut to, v)?;
        }
        Ok(())
    }
}

impl<R: npyz::Serialize> npyz::Serialize for Wide<R> {
    type TypeWriter = WideWriter<R::TypeWriter>;

    fn writer(dtype: &npyz::DType) -> Result<Self::TypeWriter, npyz::DTypeError> {
        let (head, width, inner) = split_wide(dtype)?;
        Ok(WideWriter {
            head: R::writer(&head)?,
            values: f32::writer(inner)?,
            width: width as usize,
        })
    }
}

pub struct WideReader<T> {
    head: T,
    values: <f32 as npyz::Deserialize>::TypeReader,
    width: usize,
}

impl<T: npyz::TypeRead> npyz::TypeRead for WideReader<T> {
    type Value = Wide<T::Value>;

    fn read_one<I: std::io::Read>(&self, mut from: I) -> std::io::Result<Self::Value> {
        let head = self.head.read_one(&mut from)?;
        let values = (0..self.width)
            .map(|_| self.values.read_one(&mut from))
            .collect::<std::io::Result<Vec<f32>>>()?;
        Ok(Wide { head, values })
    }
}

impl<R: npyz::Deserialize> npyz::Deserialize for Wide<R> {
    type TypeReader = WideReader<R::TypeReader>;

    fn reader(dtype: &npyz::DType) -> Result<Self::TypeReader, npyz::DTypeError> {
        let (head, width, inner) = split_wide(dtype)?;
        Ok(WideReader {
            head: R::reader(&head)?,
            values: f32::reader(inner)?,
            width: width as usize,
        })
    }
}

telemetry_row! {
    /// The fixed fields of a POL or residual row (the values follow: `values_nm`).
    pub struct ValuesHead {
        frame_counter: u64,
        timestamp_ns: u64,
        filter_id: u64,
        mode: u32,
        mix: f32,
    }
}

/// One POL or residual frame as a row.
pub type ValuesRow = Wide<ValuesHead>;

impl From<&TelemetryHeader> for ValuesHead {
    fn from(h: &TelemetryHeader) -> ValuesHead {
        ValuesHead {
            frame_counter: h.frame_counter,
            timestamp_ns: h.timestamp_ns,
            filter_id: h.filter_id,
            mode: h.mode,
            mix: h.mix,
        }
    }
}

telemetry_row! {
    /// The fixed fields of a slopes row (`values_px` follows: x of every
    /// valid subaperture, then y; `count` of them, all of the row).
    struct SlopesHead {
        frame_counter: u64,
        timestamp_ns: u64,
        filter_id: u64,
        mode: u32,
        mix: f32,
        count: u32,
    }
}

telemetry_row! {
    /// One raw camera frame, row-major and packed: the first width × height
    /// of `pixels_adu` (`pixels_adu[:h*w].reshape(h, w)`; 240 × 240, all of
    /// them, for the OCAM2k). A camera of more than 57 600 pixels has its
    /// first 57 600 recorded (the rows' size is fixed).
    struct CameraRow {
        frame_counter: u64,
        timestamp_ns: u64,
        width: u32,
        height: u32,
        pixels_adu: [u16; FRAME_PIXELS],
    }
}

impl CameraRow {
    /// The row of a frame: its own pixels, packed, the rest zero.
    pub fn of(f: &protocol::CameraFrame) -> CameraRow {
        let mut pixels_adu = [0; FRAME_PIXELS];
        let image = f.image();
        let n = image.len().min(FRAME_PIXELS);
        pixels_adu[..n].copy_from_slice(&image[..n]);
        CameraRow {
            frame_counter: f.frame_counter,
            timestamp_ns: f.timestamp_ns,
            width: f.width,
            height: f.height,
            pixels_adu,
        }
    }
}

telemetry_row! {
    /// The fixed fields of a command row (`actuators_nm` follows).
    struct CommandHead {
        frame_counter: u64,
        timestamp_ns: u64,
        tip_tilt_nm_per_m: [f32; 2],
    }
}

telemetry_row! {
    struct MetricsRow {
        frame_counter: u64,
        timestamp_ns: u64,
        filter_id: u64,
        mode: u32,
        mix: f32,
        residual_rms_nm: f32,
        clipped_actuators: u32,
        dark_subapertures: u32,
        compute_latency_ns: u64,
        wake_delay_ns: u64,
        deadline_missed: u32,
        has_truth: u32,
        true_residual_rms_nm: f32,
        true_residual_rms_no_tt_nm: f32,
        open_loop_rms_nm: f32,
        open_loop_rms_no_tt_nm: f32,
        strehl_k: f32,
        frames_lost_before: u64,
        compute_cpu_ns: u64,
        settings_generation: u64,
        loop_gain: f32,
        loop_leak: f32,
        wfs_noise_nm: f32,
    }
}

pub type Writer<R> = npyz::NpyWriter<R, BufWriter<File>>;

pub fn writer<R: npyz::Serialize>(path: &Path, dtype: &npyz::DType) -> anyhow::Result<Writer<R>> {
    use npyz::WriterBuilder;
    let file = plumbing::outputs::create_new(path)?;
    npyz::WriteOptions::new()
        .dtype(dtype.clone())
        .writer(BufWriter::new(file))
        .begin_1d()
        .with_context(|| format!("cannot write {}", path.display()))
}

telemetry_row! {
    /// Where a filter came into service in a file: FITS table FILTERS.
    struct FilterChange {
        frame_counter: u64,
        filter_id: u64,
    }
}

telemetry_row! {
    /// Frames missing from a file after a frame: FITS table GAPS.
    struct Gap {
        after_frame: u64,
        missing_frames: u64,
    }
}
