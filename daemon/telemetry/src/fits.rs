//! FITS binary tables that grow a batch of rows at a time and stay readable
//! while they grow, through the fitsio crate (cfitsio, bundled).
//!
//! A [`TableFile`] is one file: an empty primary HDU and one BINTABLE
//! extension, one row per frame. Rows wait in memory until [`TableFile::flush`]
//! writes them and has cfitsio write its buffers and the header (NAXIS2 and
//! every keyword set since), so a process killed between flushes leaves a
//! file whose header describes every row up to the last flush.
//!
//! Keywords that change while the file grows (DATE-END, the frame range,
//! gaps) must exist before the first row: [`TableFile::create`] writes them,
//! [`TableFile::set`] rewrites them in place, so the header never grows and
//! the rows behind it never move.

use anyhow::anyhow;
use fitsio::hdu::FitsHdu;
use fitsio::tables::{ColumnDataType, ColumnDescription};
use fitsio::FitsFile;
use std::ffi::CString;
use std::path::{Path, PathBuf};

/// A header value.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    Str(String),
    Int(i64),
    Float(f64),
    Bool(bool),
}

impl From<&str> for Value {
    fn from(s: &str) -> Value {
        Value::Str(s.to_string())
    }
}
impl From<String> for Value {
    fn from(s: String) -> Value {
        Value::Str(s)
    }
}
impl From<i64> for Value {
    fn from(v: i64) -> Value {
        Value::Int(v)
    }
}
impl From<u64> for Value {
    fn from(v: u64) -> Value {
        Value::Int(v as i64)
    }
}
impl From<f64> for Value {
    fn from(v: f64) -> Value {
        Value::Float(v)
    }
}
impl From<bool> for Value {
    fn from(v: bool) -> Value {
        Value::Bool(v)
    }
}

/// One header card: keyword (longer than 8 characters: cfitsio writes it
/// as a HIERARCH card), value and comment.
#[derive(Clone, Debug)]
pub struct Card {
    pub key: String,
    pub value: Value,
    pub comment: String,
}

impl Card {
    pub fn new(key: &str, value: impl Into<Value>, comment: &str) -> Card {
        Card {
            key: key.to_string(),
            value: value.into(),
            comment: comment.to_string(),
        }
    }
}

/// How a column is stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// 64-bit integer (TFORM K): frame counters, timestamps, ids.
    I64,
    /// 32-bit integer (TFORM J): counts and flags.
    I32,
    /// 32-bit float (TFORM E).
    F32,
    /// Unsigned 16-bit integer (TFORM I with TZERO = 32768): camera pixels.
    U16,
}

/// One column: name (TTYPE), storage, values per row, unit (TUNIT, "" for none).
#[derive(Clone, Debug)]
pub struct Column {
    pub name: &'static str,
    pub kind: Kind,
    pub repeat: usize,
    pub unit: &'static str,
}

/// The unit a field's name gives: `_nm` nm, `_ns` ns, `_px` pixel,
/// `_nm_per_m` nm/m, `_s` s, none otherwise.
pub fn unit_of(name: &str) -> &'static str {
    if name.ends_with("_nm_per_m") {
        "nm/m"
    } else if name.ends_with("_nm") {
        "nm"
    } else if name.ends_with("_ns") {
        "ns"
    } else if name.ends_with("_px") {
        "pixel"
    } else if name.ends_with("_s") {
        "s"
    } else if name.ends_with("_adu") {
        "adu"
    } else {
        ""
    }
}

/// Rows waiting to be written, column by column.
#[derive(Default)]
pub struct Columns {
    bufs: Vec<Buf>,
    rows: usize,
}

enum Buf {
    I64(Vec<i64>),
    I32(Vec<i32>),
    F32(Vec<f32>),
    U16(Vec<u16>),
}

/// A value that fills one column of a row.
pub trait Field {
    const KIND: Kind;
    const REPEAT: usize;
    fn push_to(&self, buf: &mut Columns, column: usize);
}

impl Columns {
    fn new(columns: &[Column]) -> Columns {
        Columns {
            bufs: columns
                .iter()
                .map(|c| match c.kind {
                    Kind::I64 => Buf::I64(Vec::new()),
                    Kind::I32 => Buf::I32(Vec::new()),
                    Kind::F32 => Buf::F32(Vec::new()),
                    Kind::U16 => Buf::U16(Vec::new()),
                })
                .collect(),
            rows: 0,
        }
    }

    pub fn push_i64(&mut self, column: usize, v: i64) {
        match &mut self.bufs[column] {
            Buf::I64(b) => b.push(v),
            _ => unreachable!("column {column} is not 64-bit integer"),
        }
    }

    pub fn push_i32(&mut self, column: usize, v: i32) {
        match &mut self.bufs[column] {
            Buf::I32(b) => b.push(v),
            _ => unreachable!("column {column} is not 32-bit integer"),
        }
    }

    pub fn push_f32(&mut self, column: usize, v: &[f32]) {
        match &mut self.bufs[column] {
            Buf::F32(b) => b.extend_from_slice(v),
            _ => unreachable!("column {column} is not float"),
        }
    }

    pub fn push_u16(&mut self, column: usize, v: &[u16]) {
        match &mut self.bufs[column] {
            Buf::U16(b) => b.extend_from_slice(v),
            _ => unreachable!("column {column} is not unsigned 16-bit"),
        }
    }

    /// Forget the rows, keep the memory.
    fn clear(&mut self) {
        for b in &mut self.bufs {
            match b {
                Buf::I64(v) => v.clear(),
                Buf::I32(v) => v.clear(),
                Buf::F32(v) => v.clear(),
                Buf::U16(v) => v.clear(),
            }
        }
        self.rows = 0;
    }

    /// The row is complete (every column was pushed once).
    pub fn end_row(&mut self) {
        self.rows += 1;
    }
}

impl Field for u64 {
    const KIND: Kind = Kind::I64;
    const REPEAT: usize = 1;
    fn push_to(&self, b: &mut Columns, c: usize) {
        // Frame counters and nanosecond timestamps stay below 2⁶³.
        b.push_i64(c, *self as i64)
    }
}
impl Field for u32 {
    const KIND: Kind = Kind::I32;
    const REPEAT: usize = 1;
    fn push_to(&self, b: &mut Columns, c: usize) {
        // Counts and flags: far below 2³¹.
        b.push_i32(c, *self as i32)
    }
}
impl Field for f32 {
    const KIND: Kind = Kind::F32;
    const REPEAT: usize = 1;
    fn push_to(&self, b: &mut Columns, c: usize) {
        b.push_f32(c, std::slice::from_ref(self))
    }
}
impl<const N: usize> Field for [u16; N] {
    const KIND: Kind = Kind::U16;
    const REPEAT: usize = N;
    fn push_to(&self, b: &mut Columns, c: usize) {
        b.push_u16(c, self)
    }
}
impl<const N: usize> Field for [f32; N] {
    const KIND: Kind = Kind::F32;
    const REPEAT: usize = N;
    fn push_to(&self, b: &mut Columns, c: usize) {
        b.push_f32(c, self)
    }
}

/// A row a [`TableFile`] stores: how it fills the columns.
pub trait Row {
    /// Push this row's fields into columns `first`, `first + 1`, …;
    /// returns the next column.
    fn push_fields(&self, to: &mut Columns, first: usize) -> usize;
}

/// A row whose type fixes its columns.
pub trait FixedRow: Row {
    fn columns() -> Vec<Column>;
}

/// One growing FITS table file.
pub struct TableFile {
    /// None after a write failed: cfitsio's buffers may then hold rows for
    /// blocks it could not write, and flushing them again (closing
    /// included) can land them over the header. The file is left as the
    /// last good flush wrote it.
    file: Option<FitsFile>,
    hdu: FitsHdu,
    path: PathBuf,
    pending: Columns,
    columns: Vec<Column>,
    written: usize,
    /// Scratch for the encoded rows.
    bytes: Vec<u8>,
}

pub(crate) fn cfitsio_error(path: &Path, what: &str, status: i32) -> anyhow::Error {
    let mut text = [0 as std::os::raw::c_char; 31];
    // SAFETY: ffgerr writes at most 30 characters and a NUL into `text`.
    unsafe { fitsio::sys::ffgerr(status, text.as_mut_ptr()) };
    // SAFETY: NUL-terminated by ffgerr (the array started zeroed).
    let msg = unsafe { std::ffi::CStr::from_ptr(text.as_ptr()) }.to_string_lossy();
    anyhow!(
        "{}: {what}: cfitsio status {status} ({msg}){}",
        path.display(),
        if status == 106 || status == 112 {
            ": is the disk full or the directory unwritable?"
        } else {
            ""
        }
    )
}

impl TableFile {
    /// Create `path` (it must not exist) with the table `extname` of
    /// `columns`; `primary` go into the primary header, `header` into the
    /// table's (including every keyword [`TableFile::set`] will change).
    pub fn create(
        path: &Path,
        extname: &str,
        columns: Vec<Column>,
        primary: &[Card],
        header: &[Card],
    ) -> anyhow::Result<TableFile> {
        // Not exists(), which follows links: a dangling link planted here
        // would have cfitsio create its target.
        if std::fs::symlink_metadata(path).is_ok() {
            return Err(anyhow!(
                "{} exists: record into a new directory, or remove it",
                path.display()
            ));
        }
        let mut file = FitsFile::create(path)
            .open()
            .map_err(|e| anyhow!("cannot create {}: {e}", path.display()))?;
        let descriptions = descriptions(&columns)?;
        // The new file's current HDU is its (empty) primary.
        for card in primary {
            set_card(&mut file, path, card)?;
        }
        let hdu = file
            .create_table(extname, &descriptions)
            .map_err(|e| anyhow!("cannot write {}: {e}", path.display()))?;
        let mut t = TableFile {
            pending: Columns::new(&columns),
            file: Some(file),
            hdu,
            path: path.to_path_buf(),
            columns,
            written: 0,
            bytes: Vec::new(),
        };
        for (i, c) in t.columns.clone().iter().enumerate() {
            if !c.unit.is_empty() {
                t.set(&[Card::new(&format!("TUNIT{}", i + 1), c.unit, "")])?;
            }
        }
        t.set(header)?;
        t.flush()?;
        Ok(t)
    }

    /// A write failed: the file holds what the last good flush wrote.
    pub fn failed(&self) -> bool {
        self.file.is_none()
    }

    pub fn push<R: Row>(&mut self, row: &R) {
        let end = row.push_fields(&mut self.pending, 0);
        debug_assert_eq!(end, self.columns.len(), "a row of the wrong columns");
        self.pending.end_row();
    }

    /// Run `op` on the open file; after a failure, drop the handle
    /// without closing it (see [`TableFile::file`]).
    fn guarded<T>(
        &mut self,
        op: impl FnOnce(&mut FitsFile, &mut FitsHdu, &Path) -> anyhow::Result<T>,
    ) -> anyhow::Result<T> {
        let Some(file) = self.file.as_mut() else {
            return Err(anyhow!(
                "{}: not written to since an earlier write failed",
                self.path.display()
            ));
        };
        let result = op(file, &mut self.hdu, &self.path);
        if result.is_err() {
            // Closing would flush cfitsio's buffers once more: leak the
            // handle instead (the process ends soon after such an error).
            std::mem::forget(self.file.take());
        }
        result
    }

    /// Write or rewrite keywords of the table's header (in place where they exist).
    pub fn set(&mut self, cards: &[Card]) -> anyhow::Result<()> {
        self.guarded(|file, _, path| {
            for card in cards {
                set_card(file, path, card)?;
            }
            Ok(())
        })
    }

    /// Write the waiting rows and have cfitsio write everything to the file.
    pub fn flush(&mut self) -> anyhow::Result<()> {
        let (start, rows) = (self.written, self.pending.rows);
        // The rows as FITS stores them (big-endian, columns in TFORM order),
        // written in one piece: column by column, cfitsio would read back
        // and rewrite every block of the batch once per column.
        let mut bytes = std::mem::take(&mut self.bytes);
        bytes.clear();
        encode_rows(&self.columns, &self.pending, &mut bytes);
        let result = self.guarded(|file, _, path| {
            let mut status = 0;
            // SAFETY: the fitsfile pointer is the open file this struct
            // owns; `bytes` holds `bytes.len()` bytes.
            unsafe {
                if !bytes.is_empty() {
                    fitsio::sys::ffptbb(
                        file.as_raw(),
                        start as i64 + 1,
                        1,
                        bytes.len() as i64,
                        bytes.as_mut_ptr(),
                        &mut status,
                    );
                    if status != 0 {
                        return Err(cfitsio_error(path, "cannot write rows", status));
                    }
                }
                fitsio::sys::ffflus(file.as_raw(), &mut status)
            };
            if status != 0 {
                return Err(cfitsio_error(path, "cannot flush", status));
            }
            Ok(())
        });
        self.bytes = bytes;
        self.pending.clear();
        if result.is_ok() {
            self.written += rows;
        }
        result
    }

    /// Append a small table after the growing one (written once, when
    /// the file is finished: nothing may be pushed to this one afterwards).
    pub fn append_table<R: FixedRow>(
        mut self,
        extname: &str,
        rows: &[R],
        header: &[Card],
    ) -> anyhow::Result<TableFile> {
        self.flush()?;
        let columns = R::columns();
        let descriptions = descriptions(&columns)?;
        self.guarded(|file, hdu, path| {
            *hdu = file
                .create_table(extname, &descriptions)
                .map_err(|e| anyhow!("cannot write {}: {e}", path.display()))?;
            Ok(())
        })?;
        self.pending = Columns::new(&columns);
        self.columns = columns;
        self.written = 0;
        for r in rows {
            self.push(r);
        }
        self.set(header)?;
        self.flush()?;
        Ok(self)
    }

    /// Write what waits and close the file.
    pub fn finish(mut self) -> anyhow::Result<()> {
        self.flush()
    }
}

/// `pending`'s rows as a FITS binary table stores them: each row its
/// columns in order, big-endian; unsigned 16-bit as signed minus 32768
/// (the TZERO cfitsio gives such a column).
fn encode_rows(columns: &[Column], pending: &Columns, out: &mut Vec<u8>) {
    for r in 0..pending.rows {
        for (c, buf) in columns.iter().zip(&pending.bufs) {
            let span = r * c.repeat..(r + 1) * c.repeat;
            match buf {
                Buf::I64(v) => v[span]
                    .iter()
                    .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
                Buf::I32(v) => v[span]
                    .iter()
                    .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
                Buf::F32(v) => v[span]
                    .iter()
                    .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
                Buf::U16(v) => v[span].iter().for_each(|&x| {
                    out.extend_from_slice(&((x as i32 - 32768) as i16).to_be_bytes())
                }),
            }
        }
    }
}

fn descriptions(
    columns: &[Column],
) -> anyhow::Result<Vec<fitsio::tables::ConcreteColumnDescription>> {
    columns
        .iter()
        .map(|c| {
            ColumnDescription::new(c.name)
                .with_type(match c.kind {
                    Kind::I64 => ColumnDataType::LongLong,
                    Kind::I32 => ColumnDataType::Int,
                    Kind::F32 => ColumnDataType::Float,
                    Kind::U16 => ColumnDataType::UnsignedShort,
                })
                .that_repeats(c.repeat)
                .create()
                .map_err(|e| anyhow!("column {}: {e}", c.name))
        })
        .collect()
}

fn set_card(file: &mut FitsFile, path: &Path, card: &Card) -> anyhow::Result<()> {
    let c = |s: &str| CString::new(s).map_err(|_| anyhow!("a NUL in FITS keyword text {s:?}"));
    let key = c(&card.key)?;
    let comment = c(&card.comment)?;
    let mut status = 0;
    // SAFETY: the pointers are NUL-terminated strings alive for the call;
    // the fitsfile is open; cfitsio copies what it keeps.
    unsafe {
        let f = file.as_raw();
        match &card.value {
            Value::Str(s) => {
                let v = c(s)?;
                fitsio::sys::ffukys(f, key.as_ptr(), v.as_ptr(), comment.as_ptr(), &mut status);
            }
            Value::Int(v) => {
                fitsio::sys::ffukyj(f, key.as_ptr(), *v, comment.as_ptr(), &mut status);
            }
            Value::Float(v) => {
                fitsio::sys::ffukyd(f, key.as_ptr(), *v, -15, comment.as_ptr(), &mut status);
            }
            Value::Bool(v) => {
                fitsio::sys::ffukyl(f, key.as_ptr(), *v as i32, comment.as_ptr(), &mut status);
            }
        }
    }
    if status != 0 {
        return Err(cfitsio_error(
            path,
            &format!("cannot write keyword {}", card.key),
            status,
        ));
    }
    Ok(())
}

/// Open `path` at table `extname`, with errors that name the file: a
/// regular file only ([`crate::inputs::open_regular`]).
fn open_table(path: &Path, extname: &str) -> anyhow::Result<(FitsFile, FitsHdu)> {
    crate::inputs::regular_len(path)?;
    let mut f =
        FitsFile::open(path).map_err(|e| anyhow!("cannot open {} as FITS: {e}", path.display()))?;
    let hdu = f
        .hdu(extname)
        .map_err(|e| anyhow!("{}: no table {extname}: {e}", path.display()))?;
    match &hdu.info {
        fitsio::hdu::HduInfo::TableInfo { .. } => Ok((f, hdu)),
        _ => Err(anyhow!(
            "{}: {extname} is not a binary table",
            path.display()
        )),
    }
}

fn column_repeat(hdu: &FitsHdu, path: &Path, name: &str) -> anyhow::Result<(usize, usize)> {
    let fitsio::hdu::HduInfo::TableInfo {
        column_descriptions,
        num_rows,
    } = &hdu.info
    else {
        unreachable!("checked by open_table")
    };
    let c = column_descriptions
        .iter()
        .find(|c| c.name == name)
        .ok_or_else(|| anyhow!("{}: no column {name}", path.display()))?;
    // The header's row count against what the file can hold (a value is at
    // least a byte): a forged NAXIS2 must not size an allocation.
    let len = crate::inputs::regular_len(path)?;
    if num_rows
        .checked_mul(c.data_type.repeat.max(1))
        .is_none_or(|values| values as u64 > len)
    {
        return Err(anyhow!(
            "{}: table claims {num_rows} rows of {} values in a file of {len} bytes (a damaged or forged header)",
            path.display(),
            c.data_type.repeat
        ));
    }
    Ok((*num_rows, c.data_type.repeat))
}

/// An integer keyword of table `extname`.
pub fn read_i64_key(path: &Path, extname: &str, key: &str) -> anyhow::Result<i64> {
    let (mut f, hdu) = open_table(path, extname)?;
    hdu.read_key::<i64>(&mut f, key)
        .map_err(|e| anyhow!("{}: no keyword {key} in {extname}: {e}", path.display()))
}

/// A 64-bit integer column, one value per row.
pub fn read_i64_column(path: &Path, extname: &str, name: &str) -> anyhow::Result<Vec<i64>> {
    let (mut f, hdu) = open_table(path, extname)?;
    let (rows, repeat) = column_repeat(&hdu, path, name)?;
    if repeat != 1 {
        return Err(anyhow!(
            "{}: column {name} holds {repeat} values a row, not 1",
            path.display()
        ));
    }
    hdu.read_col_range(&mut f, name, &(0..rows))
        .map_err(|e| anyhow!("{}: cannot read column {name}: {e}", path.display()))
}

/// A float column, rows × repeat values, and its repeat.
pub fn read_f32_column(
    path: &Path,
    extname: &str,
    name: &str,
) -> anyhow::Result<(Vec<f32>, usize)> {
    read_f32_rows(path, extname, name, None)
}

/// Rows `rows` (all: None) of a float column, and its repeat.
pub fn read_f32_rows(
    path: &Path,
    extname: &str,
    name: &str,
    rows: Option<std::ops::Range<usize>>,
) -> anyhow::Result<(Vec<f32>, usize)> {
    let (mut f, hdu) = open_table(path, extname)?;
    let (n, repeat) = column_repeat(&hdu, path, name)?;
    let range = rows.unwrap_or(0..n);
    if range.end > n {
        return Err(anyhow!("{}: rows {range:?} of {n}", path.display()));
    }
    let v: Vec<f32> = hdu
        .read_col_range(&mut f, name, &range)
        .map_err(|e| anyhow!("{}: cannot read column {name}: {e}", path.display()))?;
    Ok((v, repeat))
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Pixels {
        frame_counter: u64,
        pixels_adu: [u16; 4],
    }

    impl FixedRow for Pixels {
        fn columns() -> Vec<Column> {
            vec![
                Column {
                    name: "frame_counter",
                    kind: u64::KIND,
                    repeat: 1,
                    unit: "",
                },
                Column {
                    name: "pixels_adu",
                    kind: <[u16; 4]>::KIND,
                    repeat: 4,
                    unit: unit_of("pixels_adu"),
                },
            ]
        }
    }

    impl Row for Pixels {
        fn push_fields(&self, to: &mut Columns, first: usize) -> usize {
            self.frame_counter.push_to(to, first);
            self.pixels_adu.push_to(to, first + 1);
            first + 2
        }
    }

    /// Unsigned 16-bit pixels survive the trip through TFORM I and TZERO
    /// (the whole 0..65535 range), across flushes.
    #[test]
    fn camera_pixels_round_trip_as_unsigned_16_bit() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("camera.fits");
        let mut t = TableFile::create(&path, "CAMERA", Pixels::columns(), &[], &[]).unwrap();
        let rows = [[0u16, 1, 32767, 32768], [65535, 16383, 408, 2]];
        for (k, p) in rows.iter().enumerate() {
            t.push(&Pixels {
                frame_counter: k as u64,
                pixels_adu: *p,
            });
            t.flush().unwrap();
        }
        t.finish().unwrap();
        let mut f = FitsFile::open(&path).unwrap();
        let hdu = f.hdu("CAMERA").unwrap();
        let back: Vec<u16> = hdu.read_col_range(&mut f, "pixels_adu", &(0..2)).unwrap();
        assert_eq!(back, rows.concat());
        let text = String::from_utf8_lossy(&std::fs::read(&path).unwrap()).into_owned();
        assert!(text.contains("TUNIT2  = 'adu"));
    }
}
