//! FITS files: named f64 image HDUs and header keys; measured influence cubes and interaction
//! matrices, mode cubes.
//!
//! A written file is an empty primary HDU (with `EXTEND`, `NEXTEND` and any header keys) followed by one
//! named f64 image HDU per array (`EXTNAME`, `BUNIT` and a `COMMENT` saying what it is). Arrays are in
//! numpy order: a matrix of rows × cols is stored with `NAXIS1 = cols` (FITS's fastest axis), so astropy's
//! `hdul["H_T"].data` has `shape == (rows, cols)` and `data[i, j] == M[(i, j)]`; a cube (k, y, x) has
//! `NAXIS1 = x`, `NAXIS2 = y`, `NAXIS3 = k`. Every write goes through [`crate::io::output::write_atomic`]: a
//! temporary file renamed into place, so an interrupted write never leaves a file that looks whole.
//!
//! The design file's HDUs and keys are [`crate::io::design_file`]'s; this module knows FITS only.
//!
//! ```
//! use faer::Mat;
//! use wtao::io::fits::{self, Hdu, Key};
//!
//! let dir = tempfile::tempdir().unwrap();
//! let path = dir.path().join("m.fits");
//! let m = Mat::from_fn(2, 3, |i, j| (10 * i + j) as f64);
//! fits::write(&path, &[Key::float("ALPHA", 0.82, "crossover pole")], &[Hdu::matrix("H_T", m.as_ref(), "rad/m")])
//!     .unwrap();
//! let back = fits::read(&path).unwrap();
//! assert_eq!(back.matrix("H_T").unwrap(), m);
//! assert_eq!(back.key_f64("ALPHA").unwrap(), 0.82);
//! ```

use std::collections::HashMap;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

use faer::{Mat, MatRef};
use fitsio_pure::compat::FitsFile;
use fitsio_pure::header::Card;
use fitsio_pure::image_writer::ImageWriter;
use fitsio_pure::value::Value;

use crate::{Error, Result};

/// The value of a header key.
#[derive(Debug, Clone, PartialEq)]
pub enum KeyValue {
    /// A real number.
    Float(f64),
    /// An integer.
    Int(i64),
    /// A string (at most 68 characters).
    Str(String),
    /// A logical.
    Bool(bool),
}

/// A header key: name (1 to 8 of `A-Z 0-9 - _`), value and comment.
#[derive(Debug, Clone, PartialEq)]
pub struct Key {
    /// Keyword.
    pub name: String,
    /// Value.
    pub value: KeyValue,
    /// Comment (cut to fit the card).
    pub comment: String,
}

impl Key {
    /// A real-valued key.
    pub fn float(name: &str, value: f64, comment: &str) -> Key {
        Key {
            name: name.into(),
            value: KeyValue::Float(value),
            comment: comment.into(),
        }
    }

    /// An integer key.
    pub fn int(name: &str, value: i64, comment: &str) -> Key {
        Key {
            name: name.into(),
            value: KeyValue::Int(value),
            comment: comment.into(),
        }
    }

    /// A string key.
    pub fn str(name: &str, value: &str, comment: &str) -> Key {
        Key {
            name: name.into(),
            value: KeyValue::Str(value.into()),
            comment: comment.into(),
        }
    }

    /// A logical key.
    pub fn bool(name: &str, value: bool, comment: &str) -> Key {
        Key {
            name: name.into(),
            value: KeyValue::Bool(value),
            comment: comment.into(),
        }
    }

    fn card(&self) -> Result<Card> {
        let value = match &self.value {
            KeyValue::Float(x) => Value::Float(*x),
            KeyValue::Int(n) => Value::Integer(*n),
            KeyValue::Str(s) if s.len() <= 68 && s.is_ascii() => Value::String(s.clone()),
            KeyValue::Str(s) => {
                return Err(Error::invalid(
                    format!("FITS key {}", self.name),
                    s,
                    "a string value must be at most 68 ASCII characters",
                ));
            }
            KeyValue::Bool(b) => Value::Logical(*b),
        };
        if RESERVED.contains(&self.name.as_str()) {
            return Err(Error::invalid(
                "FITS key",
                &self.name,
                "is written by wtao itself",
            ));
        }
        let mut card = Card::new(&self.name, value).map_err(|_| {
            Error::invalid(
                "FITS key",
                &self.name,
                "must be 1 to 8 characters of A-Z, 0-9, - and _",
            )
        })?;
        if !self.comment.is_empty() {
            card.comment = Some(ascii(&self.comment));
        }
        Ok(card)
    }
}

/// Structural keys that wtao writes itself and skips when reading keys back.
const RESERVED: [&str; 12] = [
    "SIMPLE", "BITPIX", "NAXIS", "EXTEND", "NEXTEND", "XTENSION", "PCOUNT", "GCOUNT", "EXTNAME",
    "BUNIT", "BSCALE", "BZERO",
];

/// An array to write as one image HDU: a matrix or an n-dimensional array in numpy (row-major) order.
#[derive(Debug, Clone)]
pub struct Hdu<'a> {
    name: String,
    shape: Vec<usize>,
    data: Source<'a>,
    unit: String,
    comment: String,
    keys: Vec<Key>,
}

#[derive(Debug, Clone)]
enum Source<'a> {
    Matrix(MatRef<'a, f64>),
    Flat(&'a [f64]),
}

impl<'a> Hdu<'a> {
    /// A matrix, stored so that numpy sees `shape == (rows, cols)`. `unit` goes to `BUNIT`.
    pub fn matrix(name: &str, m: MatRef<'a, f64>, unit: &str) -> Hdu<'a> {
        Hdu {
            name: name.into(),
            shape: vec![m.nrows(), m.ncols()],
            data: Source::Matrix(m),
            unit: unit.into(),
            comment: String::new(),
            keys: Vec::new(),
        }
    }

    /// An array of `shape` (numpy order, slowest axis first) whose `data` is row-major (last index
    /// fastest). Refuses a length that is not the product of the shape.
    pub fn array(name: &str, shape: &[usize], data: &'a [f64], unit: &str) -> Result<Hdu<'a>> {
        let n: usize = shape.iter().product();
        if shape.is_empty() || n != data.len() {
            return Err(Error::shape(
                format!("data of HDU {name}"),
                format!("{n} values for shape {shape:?}"),
                data.len(),
            ));
        }
        Ok(Hdu {
            name: name.into(),
            shape: shape.to_vec(),
            data: Source::Flat(data),
            unit: unit.into(),
            comment: String::new(),
            keys: Vec::new(),
        })
    }

    /// An image read back ([`read`]), to write again as it was: name, shape, data, unit and keys.
    pub fn from_image(image: &'a Image) -> Result<Hdu<'a>> {
        let mut h = Hdu::array(
            &image.name,
            &image.shape,
            &image.data,
            image.unit.as_deref().unwrap_or(""),
        )?;
        h.keys.clone_from(&image.keys);
        Ok(h)
    }

    /// Adds a `COMMENT` saying what the array is (and its units, in words).
    pub fn comment(mut self, text: &str) -> Hdu<'a> {
        self.comment = text.into();
        self
    }

    /// Adds a header key to this HDU.
    pub fn key(mut self, key: Key) -> Hdu<'a> {
        self.keys.push(key);
        self
    }

    fn cards(&self) -> Result<Vec<Card>> {
        let name_ok = !self.name.is_empty() && self.name.len() <= 68 && self.name.is_ascii();
        if !name_ok {
            return Err(Error::invalid(
                "HDU name",
                &self.name,
                "must be 1 to 68 ASCII characters",
            ));
        }
        let mut cards = vec![
            card("EXTNAME", Value::String(self.name.clone()), "array name"),
            card(
                "BUNIT",
                Value::String(ascii(&self.unit)),
                "physical unit of the values",
            ),
        ];
        for k in &self.keys {
            cards.push(k.card()?);
        }
        cards.extend(comment_cards(&self.comment));
        Ok(cards)
    }

    fn write_data<W: fitsio_pure::io::Write>(
        &self,
        w: &mut ImageWriter<W>,
    ) -> fitsio_pure::Result<()> {
        match &self.data {
            Source::Matrix(m) => {
                // FITS wants rows one after another; faer stores columns. Gather blocks of rows through a
                // buffer, reading each column's run of the block contiguously.
                let (rows, cols) = (m.nrows(), m.ncols());
                let block = (ROW_BLOCK_VALUES / cols.max(1)).clamp(1, rows.max(1));
                let mut buf = vec![0.0; block * cols];
                for r0 in (0..rows).step_by(block) {
                    let nr = block.min(rows - r0);
                    for j in 0..cols {
                        let col = m.col(j).subrows(r0, nr);
                        match col.try_as_col_major() {
                            Some(c) => {
                                for (i, &x) in c.as_slice().iter().enumerate() {
                                    buf[i * cols + j] = x;
                                }
                            }
                            None => {
                                for i in 0..nr {
                                    buf[i * cols + j] = col[i];
                                }
                            }
                        }
                    }
                    w.write_samples(&buf[..nr * cols])?;
                }
                Ok(())
            }
            Source::Flat(d) => w.write_samples(d),
        }
    }
}

/// Values gathered per write of a matrix (64 rows of 8192 columns; 4 MiB).
const ROW_BLOCK_VALUES: usize = 1 << 19;

fn card(name: &str, value: Value, comment: &str) -> Card {
    let mut c = Card::new(name, value).expect("a fixed valid keyword");
    c.comment = Some(comment.into());
    c
}

fn ascii(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii() && !c.is_ascii_control() {
                c
            } else {
                '?'
            }
        })
        .collect()
}

fn comment_cards(text: &str) -> Vec<Card> {
    let text = ascii(text);
    let mut out = Vec::new();
    let mut line = String::new();
    for word in text.split_whitespace() {
        if !line.is_empty() && line.len() + 1 + word.len() > 70 {
            out.push(std::mem::take(&mut line));
        }
        if !line.is_empty() {
            line.push(' ');
        }
        line.push_str(&word[..word.len().min(70)]);
    }
    if !line.is_empty() {
        out.push(line);
    }
    out.into_iter()
        .map(|l| Card {
            keyword: *b"COMMENT ",
            value: None,
            comment: Some(l),
        })
        .collect()
}

/// Writes `path` (atomically): an empty primary HDU with `primary_keys`, then one f64 image HDU per entry
/// of `hdus`, in order. HDU names must be unique.
pub fn write(path: &Path, primary_keys: &[Key], hdus: &[Hdu<'_>]) -> Result<()> {
    // Check everything before creating anything.
    let mut primary = vec![
        card("EXTEND", Value::Logical(true), "extensions follow"),
        card(
            "NEXTEND",
            Value::Integer(hdus.len() as i64),
            "number of image extensions",
        ),
        card(
            "ORIGIN",
            Value::String("wtao".into()),
            "woofer-tweeter AO design (Gavel & Norton 2014)",
        ),
    ];
    for k in primary_keys {
        if k.name == "ORIGIN" {
            return Err(Error::invalid(
                "FITS key",
                "ORIGIN",
                "is written by wtao itself",
            ));
        }
        primary.push(k.card()?);
    }
    let mut seen = HashMap::new();
    let mut ext = Vec::with_capacity(hdus.len());
    for (i, h) in hdus.iter().enumerate() {
        if let Some(j) = seen.insert(h.name.to_ascii_uppercase(), i) {
            return Err(Error::invalid(
                "HDU name",
                &h.name,
                format!("is used twice (HDUs {} and {})", j + 1, i + 1),
            ));
        }
        ext.push(h.cards()?);
    }
    crate::io::output::write_atomic(path, |w| {
        let io = |e: fitsio_pure::Error| match e {
            fitsio_pure::Error::Io(e) => e,
            other => io::Error::other(other.to_string()),
        };
        let mut sink: &mut dyn Write = w;
        sink = ImageWriter::primary(sink, 8, &[], &primary)
            .and_then(|w| w.finish())
            .map_err(io)?;
        for (h, cards) in hdus.iter().zip(&ext) {
            let naxes: Vec<usize> = h.shape.iter().rev().copied().collect();
            let mut iw = ImageWriter::image_extension(sink, -64, &naxes, cards).map_err(io)?;
            h.write_data(&mut iw).map_err(io)?;
            sink = iw.finish().map_err(io)?;
        }
        sink.flush()
    })
}

/// Writes a cube of modes (mode, y, x) for `wtao modes --out`: column m of `modes` (N² × n_modes) is mode
/// m sampled on the N × N grid row by row (index y·N + x). astropy sees `shape == (n_modes, N, N)`.
pub fn write_mode_cube(
    path: &Path,
    modes: MatRef<'_, f64>,
    grid: usize,
    unit: &str,
    keys: &[Key],
) -> Result<()> {
    if modes.nrows() != grid * grid || grid == 0 {
        return Err(Error::shape(
            "mode cube",
            format!("{0} × {0} = {1} rows", grid, grid * grid),
            format!("{} rows", modes.nrows()),
        ));
    }
    // A transposed view makes the cube a (n_modes × N²) row-major matrix, written row by row.
    let mut hdu = Hdu::matrix("MODES", modes.transpose(), unit)
        .comment("modal basis on the pupil grid: data[mode, y, x]");
    hdu.shape = vec![modes.ncols(), grid, grid];
    write(path, keys, &[hdu])
}

/// An image HDU read back: its name, shape (numpy order), values (row-major), unit and keys.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// `EXTNAME`, or `PRIMARY` for the primary HDU.
    pub name: String,
    /// Axis lengths, slowest first (numpy's `data.shape`).
    pub shape: Vec<usize>,
    /// The values, last axis fastest.
    pub data: Vec<f64>,
    /// `BUNIT`, if any.
    pub unit: Option<String>,
    /// The HDU's other valued keys.
    pub keys: Vec<Key>,
}

impl Image {
    /// The image as a matrix (rows × cols = shape); refuses a non-2-D image.
    pub fn to_mat(&self) -> Result<Mat<f64>> {
        match self.shape[..] {
            [r, c] => Ok(Mat::from_fn(r, c, |i, j| self.data[i * c + j])),
            _ => Err(Error::shape(
                format!("HDU {}", self.name),
                "a 2-D matrix",
                shape_str(&self.shape),
            )),
        }
    }
}

pub(crate) fn shape_str(shape: &[usize]) -> String {
    if shape.is_empty() {
        return "no data".into();
    }
    shape
        .iter()
        .map(|n| n.to_string())
        .collect::<Vec<_>>()
        .join(" × ")
}

/// A FITS file read back: the primary header's keys and every image HDU with data.
#[derive(Debug, Clone)]
pub struct Contents {
    /// The file read.
    pub path: PathBuf,
    /// Valued keys of the primary header (structural keys left out).
    pub primary: Vec<Key>,
    /// Image HDUs with data, in file order.
    pub images: Vec<Image>,
}

impl Contents {
    /// The image HDU named `name` (case-insensitive); an error lists the HDUs the file has.
    pub fn image(&self, name: &str) -> Result<&Image> {
        self.images
            .iter()
            .find(|i| i.name.eq_ignore_ascii_case(name))
            .ok_or_else(|| Error::Fits {
                path: self.path.clone(),
                hdu: name.into(),
                problem: format!("no such HDU; the file has {}", self.listing()),
            })
    }

    /// The image HDU named `name` as a matrix.
    pub fn matrix(&self, name: &str) -> Result<Mat<f64>> {
        self.image(name)?.to_mat()
    }

    fn listing(&self) -> String {
        if self.images.is_empty() {
            return "no image HDUs".into();
        }
        self.images
            .iter()
            .map(|i| format!("{} ({})", i.name, shape_str(&i.shape)))
            .collect::<Vec<_>>()
            .join(", ")
    }

    fn key(&self, name: &str) -> Result<&KeyValue> {
        self.primary
            .iter()
            .find(|k| k.name == name)
            .map(|k| &k.value)
            .ok_or_else(|| Error::Fits {
                path: self.path.clone(),
                hdu: "PRIMARY".into(),
                problem: format!("no header key {name}"),
            })
    }

    /// A real-valued primary key (integers are accepted).
    pub fn key_f64(&self, name: &str) -> Result<f64> {
        match self.key(name)? {
            KeyValue::Float(x) => Ok(*x),
            KeyValue::Int(n) => Ok(*n as f64),
            other => Err(self.wrong_type(name, other, "a number")),
        }
    }

    /// An integer primary key.
    pub fn key_i64(&self, name: &str) -> Result<i64> {
        match self.key(name)? {
            KeyValue::Int(n) => Ok(*n),
            other => Err(self.wrong_type(name, other, "an integer")),
        }
    }

    /// A string primary key.
    pub fn key_str(&self, name: &str) -> Result<&str> {
        match self.key(name)? {
            KeyValue::Str(s) => Ok(s),
            other => Err(self.wrong_type(name, other, "a string")),
        }
    }

    fn wrong_type(&self, name: &str, v: &KeyValue, want: &str) -> Error {
        Error::Fits {
            path: self.path.clone(),
            hdu: "PRIMARY".into(),
            problem: format!("key {name} = {v:?} is not {want}"),
        }
    }
}

fn fits_err(path: &Path, hdu: &str, problem: impl Into<String>) -> Error {
    Error::Fits {
        path: path.to_path_buf(),
        hdu: hdu.into(),
        problem: problem.into(),
    }
}

fn key_of(card: &Card) -> Option<Key> {
    let name = card.keyword_str();
    if RESERVED.contains(&name) || name.starts_with("NAXIS") {
        return None;
    }
    let value = match card.value.as_ref()? {
        Value::Logical(b) => KeyValue::Bool(*b),
        Value::Integer(n) => KeyValue::Int(*n),
        Value::Float(x) => KeyValue::Float(*x),
        Value::String(s) => KeyValue::Str(s.trim_end().to_string()),
        _ => return None,
    };
    Some(Key {
        name: name.to_string(),
        value,
        comment: card.comment.clone().unwrap_or_default().trim().to_string(),
    })
}

/// Opens `path` and checks it is whole: readable, every data unit present, and as many extensions as the
/// primary `NEXTEND` promises (when it has one).
fn open(path: &Path) -> Result<FitsFile> {
    // An input that cannot be read is the input's fault (exit 2), not the run's.
    let meta = std::fs::metadata(path)
        .map_err(|e| fits_err(path, "file", format!("cannot be read: {e}")))?;
    if !meta.is_file() {
        return Err(fits_err(path, "file", "is not a regular file"));
    }
    let f = FitsFile::open(path).map_err(|e| {
        let problem = if meta.len() < 2880 {
            format!(
                "truncated: {} bytes, less than one 2880-byte FITS block",
                meta.len()
            )
        } else if matches!(&e, fitsio_pure::compat::errors::Error::Fits(fe) if fe.status == 107) {
            let mut problem = format!(
                "truncated: a data unit runs past the end of the file ({} bytes)",
                meta.len()
            );
            if let Some(cut) = locate_truncation(path, meta.len()) {
                problem += &format!(": {cut}");
            }
            problem
        } else {
            format!(
                "not a readable FITS file (truncated or corrupt?): {}",
                describe(&e)
            )
        };
        fits_err(path, "file", problem)
    })?;
    let parsed = f
        .parsed()
        .map_err(|e| fits_err(path, "file", describe(&e)))?;
    let hdus = &parsed.hdus;
    if let Some(promised) = hdus[0]
        .cards
        .iter()
        .find(|c| c.keyword_str() == "NEXTEND")
        .and_then(|c| match c.value {
            Some(Value::Integer(n)) => Some(n),
            _ => None,
        })
        && hdus.len() as i64 - 1 != promised
    {
        // A header that does not parse ends the walk as a short file would: tell them apart.
        let problem = match locate_corruption(path) {
            Some(bad) => format!("corrupt: {bad}"),
            None => format!(
                "truncated: the primary header promises {promised} extensions, the file holds {}",
                hdus.len() - 1
            ),
        };
        return Err(fits_err(path, "file", problem));
    }
    Ok(f)
}

/// The first header of the file that does not parse, as "the header of HDU 2 at byte 8640
/// (after RECON): card `NAXIS1  = 'x'` …", or None when every header parses and the file ends
/// after the last data unit.
fn locate_corruption(path: &Path) -> Option<String> {
    let bytes = std::fs::read(path).ok()?;
    let mut r = fitsio_pure::stream::FitsReader::new(io::Cursor::new(&bytes));
    let (mut last, mut end, mut i) = ("the start of the file".to_string(), 0usize, 0usize);
    let error = loop {
        match r.next_hdu() {
            Ok(Some(h)) => {
                last = hdu_name(&h.cards, i);
                end = (h.data_start + h.data_len).div_ceil(2880) * 2880;
                i += 1;
            }
            Ok(None) => break None,
            Err(e) => break Some(e.to_string()),
        }
    };
    if end >= bytes.len() && error.is_none() {
        return None;
    }
    // The mandatory integer cards are where a corrupt header usually shows.
    let header = &bytes[end.min(bytes.len())..];
    let bad = header
        .chunks(80)
        .take_while(|c| !c.starts_with(b"END "))
        .map(String::from_utf8_lossy)
        .find(|card| {
            let key = card.get(..8).unwrap_or("").trim();
            let mandatory = matches!(key, "BITPIX" | "NAXIS" | "PCOUNT" | "GCOUNT")
                || key
                    .strip_prefix("NAXIS")
                    .is_some_and(|n| n.parse::<u32>().is_ok());
            let value = card
                .get(10..)
                .unwrap_or("")
                .split('/')
                .next()
                .unwrap_or("")
                .trim();
            mandatory && value.parse::<i64>().is_err()
        });
    Some(match (bad, error) {
        (Some(card), _) => format!(
            "the header of HDU {i} at byte {end} (after {last}) has the card `{}`, whose value \
             must be an integer",
            card.trim_end()
        ),
        (None, Some(e)) => format!("the header of HDU {i} at byte {end} (after {last}): {e}"),
        // A header cut short is truncation, reported as such by the caller.
        (None, None) => return None,
    })
}

/// Which HDU of a truncated file is cut, read from the headers: "HDU RECON (144 × 288 f64) needs
/// 331776 data bytes, the file holds 1000 of them". None if no data unit is cut (or the file cannot
/// be walked). Only called on the error path: it reads the file through once.
fn locate_truncation(path: &Path, len: u64) -> Option<String> {
    let file = std::fs::File::open(path).ok()?;
    let mut r = fitsio_pure::stream::FitsReader::new(io::BufReader::new(file));
    let mut i = 0usize;
    while let Ok(Some(h)) = r.next_hdu() {
        let end = (h.data_start + h.data_len) as u64;
        if end > len {
            let name = hdu_name(&h.cards, i);
            let shape = match &h.info {
                fitsio_pure::hdu::HduInfo::Primary { naxes, .. }
                | fitsio_pure::hdu::HduInfo::Image { naxes, .. } => {
                    let s: Vec<usize> = naxes.iter().rev().copied().collect();
                    format!(" ({})", shape_str(&s))
                }
                _ => String::new(),
            };
            let have = len.saturating_sub(h.data_start as u64);
            return Some(format!(
                "HDU {name}{shape} needs {} data bytes, the file holds {have} of them",
                h.data_len
            ));
        }
        i += 1;
    }
    None
}

/// An HDU's EXTNAME, or PRIMARY / HDU<i> when it has none.
fn hdu_name(cards: &[fitsio_pure::header::Card], i: usize) -> String {
    cards
        .iter()
        .find(|c| c.keyword_str() == "EXTNAME")
        .and_then(|c| match &c.value {
            Some(Value::String(s)) => Some(s.trim().to_string()),
            _ => None,
        })
        .unwrap_or_else(|| {
            if i == 0 {
                "PRIMARY".into()
            } else {
                format!("HDU{i}")
            }
        })
}

fn describe(e: &fitsio_pure::compat::errors::Error) -> String {
    match e {
        fitsio_pure::compat::errors::Error::Fits(fe) => fe.message.clone(),
        other => other.to_string(),
    }
}

/// Name and shape (numpy order) of every HDU, without reading data.
fn index(path: &Path, f: &FitsFile) -> Result<Vec<(String, Vec<usize>, bool)>> {
    let parsed = f
        .parsed()
        .map_err(|e| fits_err(path, "file", describe(&e)))?;
    Ok(parsed
        .hdus
        .iter()
        .enumerate()
        .map(|(i, h)| {
            let (naxes, is_image) = match &h.info {
                fitsio_pure::hdu::HduInfo::Primary { naxes, .. }
                | fitsio_pure::hdu::HduInfo::Image { naxes, .. } => (naxes.clone(), true),
                _ => (Vec::new(), false),
            };
            let name = hdu_name(&h.cards, i);
            let shape: Vec<usize> = naxes.iter().rev().copied().collect();
            let has_data = is_image && !shape.is_empty() && shape.iter().all(|&n| n > 0);
            (name, shape, has_data)
        })
        .collect())
}

fn load(path: &Path, f: &FitsFile, number: usize, name: &str, shape: &[usize]) -> Result<Image> {
    let hdu = f
        .hdu(number)
        .map_err(|e| fits_err(path, name, describe(&e)))?;
    let data: Vec<f64> = hdu.read_image(f).map_err(|e| {
        fits_err(
            path,
            name,
            format!("cannot read the data: {}", describe(&e)),
        )
    })?;
    if let Some(k) = data.iter().position(|v| !v.is_finite()) {
        let mut at = Vec::with_capacity(shape.len());
        let mut rest = k;
        for &n in shape.iter().rev() {
            at.push(rest % n.max(1));
            rest /= n.max(1);
        }
        at.reverse();
        return Err(fits_err(
            path,
            name,
            format!(
                "value {} at {at:?} (numpy order) is not a finite number; every value must be \
                 (replace a measured map's blanks with 0)",
                data[k]
            ),
        ));
    }
    let expected: usize = shape.iter().product();
    if data.len() != expected {
        return Err(fits_err(
            path,
            name,
            format!(
                "holds {} values, its shape {} needs {expected}",
                data.len(),
                shape_str(shape)
            ),
        ));
    }
    let parsed = f.parsed().map_err(|e| fits_err(path, name, describe(&e)))?;
    let cards = &parsed.hdus[number].cards;
    let unit = cards
        .iter()
        .find(|c| c.keyword_str() == "BUNIT")
        .and_then(|c| match &c.value {
            Some(Value::String(s)) => Some(s.trim_end().to_string()),
            _ => None,
        });
    Ok(Image {
        name: name.into(),
        shape: shape.to_vec(),
        data,
        unit,
        keys: cards.iter().filter_map(key_of).collect(),
    })
}

/// Reads every image HDU with data, and the primary keys. Refuses a missing, truncated or unreadable file.
pub fn read(path: &Path) -> Result<Contents> {
    let f = open(path)?;
    let mut images = Vec::new();
    for (i, (name, shape, has_data)) in index(path, &f)?.into_iter().enumerate() {
        if has_data {
            images.push(load(path, &f, i, &name, &shape)?);
        }
    }
    let parsed = f
        .parsed()
        .map_err(|e| fits_err(path, "file", describe(&e)))?;
    let primary = parsed.hdus[0].cards.iter().filter_map(key_of).collect();
    Ok(Contents {
        path: path.to_path_buf(),
        primary,
        images,
    })
}

/// Reads one named image HDU (case-insensitive) without loading the others.
pub fn read_image(path: &Path, name: &str) -> Result<Image> {
    let f = open(path)?;
    let idx = index(path, &f)?;
    match idx
        .iter()
        .position(|(n, _, data)| *data && n.eq_ignore_ascii_case(name))
    {
        Some(i) => load(path, &f, i, &idx[i].0, &idx[i].1),
        None => Err(fits_err(
            path,
            name,
            format!("no such HDU with data; the file has {}", listing(&idx)),
        )),
    }
}

/// Name and shape (numpy order) of every image HDU with data, read from the headers only.
pub fn image_shapes(path: &Path) -> Result<Vec<(String, Vec<usize>)>> {
    let f = open(path)?;
    Ok(index(path, &f)?
        .into_iter()
        .filter(|(_, _, data)| *data)
        .map(|(n, s, _)| (n, s))
        .collect())
}

fn listing(idx: &[(String, Vec<usize>, bool)]) -> String {
    idx.iter()
        .map(|(n, s, _)| format!("{n} ({})", shape_str(s)))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Reads only the image HDUs in `names` (case-insensitive) and the primary keys, opening the file
/// once (a design file's influence cubes, by far its largest HDUs, are not loaded unless named).
/// Refuses a missing, truncated or unreadable file and a name the file lacks (listing what it has).
pub fn read_hdus(path: &Path, names: &[&str]) -> Result<Contents> {
    let f = open(path)?;
    let idx = index(path, &f)?;
    let mut images = Vec::with_capacity(names.len());
    for name in names {
        let Some(i) = idx
            .iter()
            .position(|(n, _, data)| *data && n.eq_ignore_ascii_case(name))
        else {
            return Err(fits_err(
                path,
                name,
                format!("no such HDU with data; the file has {}", listing(&idx)),
            ));
        };
        images.push(load(path, &f, i, &idx[i].0, &idx[i].1)?);
    }
    let parsed = f
        .parsed()
        .map_err(|e| fits_err(path, "file", describe(&e)))?;
    Ok(Contents {
        path: path.to_path_buf(),
        primary: parsed.hdus[0].cards.iter().filter_map(key_of).collect(),
        images,
    })
}

/// Reads a measured influence-function cube (n_act × N × N, numpy order: `data[k, y, x]` is actuator k's
/// surface per unit command at grid point (x, y)) from the first 3-D image HDU, or the one named `hdu`.
/// Refuses a cube whose actuator count or grid differs from `actuators` / `grid`.
pub fn read_influence_cube(
    path: &Path,
    hdu: Option<&str>,
    actuators: usize,
    grid: usize,
) -> Result<Image> {
    let f = open(path)?;
    let idx = index(path, &f)?;
    let pick = match hdu {
        Some(name) => idx
            .iter()
            .position(|(n, _, d)| *d && n.eq_ignore_ascii_case(name)),
        None => pick_cube(
            idx.iter()
                .map(|(n, s, d)| (n.as_str(), if *d { &s[..] } else { &[][..] })),
            [actuators, grid, grid],
        ),
    };
    let Some(i) = pick else {
        let what = hdu.map_or("a 3-D image HDU".to_string(), |n| {
            format!("an HDU named {n}")
        });
        return Err(fits_err(
            path,
            hdu.unwrap_or("file"),
            format!("no {what} with data; the file has {}", listing(&idx)),
        ));
    };
    let (name, shape, _) = &idx[i];
    if shape[..] != [actuators, grid, grid] {
        return Err(Error::shape(
            format!("{}: influence cube HDU {name}", path.display()),
            format!("{actuators} actuators × {grid} × {grid} grid"),
            shape_str(shape),
        ));
    }
    load(path, &f, i, name, shape)
}

/// Which HDU of a file is a mirror's influence cube of shape `want` when none is named: the
/// first 3-D image of that shape (so a design file's `INFL_T` or `INFL_W`, not its
/// `WFS_CALIB`), else the first 3-D image (whose shape the caller then refuses).
pub fn pick_cube<'a>(
    hdus: impl Iterator<Item = (&'a str, &'a [usize])> + Clone,
    want: [usize; 3],
) -> Option<usize> {
    let mut cubes = hdus.enumerate().filter(|(_, (_, s))| s.len() == 3);
    cubes
        .clone()
        .find(|(_, (_, s))| **s == want)
        .or_else(|| cubes.next())
        .map(|(i, _)| i)
}

/// Reads a measured interaction matrix (slopes × modes) from the HDU named `hdu` (e.g. `H_T`), refusing
/// other shapes than `slopes` × `modes` where those are given.
pub fn read_interaction_matrix(
    path: &Path,
    hdu: &str,
    slopes: Option<usize>,
    modes: Option<usize>,
) -> Result<Mat<f64>> {
    let img = read_image(path, hdu)?;
    let m = img.to_mat()?;
    let ok = slopes.is_none_or(|s| s == m.nrows()) && modes.is_none_or(|n| n == m.ncols());
    if !ok {
        let want = |x: Option<usize>| x.map_or("any".to_string(), |n| n.to_string());
        return Err(Error::shape(
            format!("{}: interaction matrix HDU {}", path.display(), img.name),
            format!("{} slopes × {} modes", want(slopes), want(modes)),
            format!("{} × {}", m.nrows(), m.ncols()),
        ));
    }
    Ok(m)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A small but complete set of design-shaped arrays: n_s = 6, n_t = 4, n_w = 2, n_at = 5,
    /// n_aw = 3, N = 4 (also the design file's tests' sample).
    pub(crate) struct Design {
        pub mats: Vec<(&'static str, Mat<f64>)>,
        pub infl_t: Vec<f64>,
        pub infl_w: Vec<f64>,
        pub pupil: Vec<f64>,
    }

    pub(crate) fn design() -> Design {
        let m = |r, c, s: f64| Mat::from_fn(r, c, |i, j| s + (i * 100 + j) as f64);
        Design {
            mats: vec![
                ("H_T", m(6, 4, 0.5)),
                ("H_W", m(6, 2, 0.25)),
                ("A_T", m(5, 4, 0.0)),
                ("A_W", m(3, 2, 0.0)),
                ("M_T", m(4, 4, 1.0)),
                ("M_W", m(2, 2, 1.0)),
                ("C_WT", m(2, 4, -1.0)),
                ("RECON", m(4, 6, 0.125)),
            ],
            infl_t: (0..5 * 16).map(|k| k as f64 * 1e-3).collect(),
            infl_w: (0..3 * 16).map(|k| -(k as f64)).collect(),
            pupil: (0..16).map(|k| f64::from(k % 3 != 0)).collect(),
        }
    }

    pub(crate) fn hdus(d: &Design) -> Vec<Hdu<'_>> {
        let mut v: Vec<Hdu<'_>> = d
            .mats
            .iter()
            .map(|(n, m)| Hdu::matrix(n, m.as_ref(), "rad/m").comment("test matrix"))
            .collect();
        v.push(Hdu::array("INFL_T", &[5, 4, 4], &d.infl_t, "m/m").unwrap());
        v.push(Hdu::array("INFL_W", &[3, 4, 4], &d.infl_w, "m/m").unwrap());
        v.push(Hdu::array("PUPIL", &[4, 4], &d.pupil, "1").unwrap());
        v
    }

    #[test]
    fn matrix_layout_is_numpy_row_major() {
        // A 2 × 3 matrix: NAXIS1 (fastest) must be the 3 columns, and the first row comes first.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.fits");
        let m = Mat::from_fn(2, 3, |i, j| (10 * i + j) as f64);
        write(&path, &[], &[Hdu::matrix("X", m.as_ref(), "")]).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let header = String::from_utf8_lossy(&bytes[2880..2 * 2880]).to_string();
        let card = |k: &str| {
            header
                .as_bytes()
                .chunks(80)
                .map(|c| String::from_utf8_lossy(c).to_string())
                .find(|c| c.starts_with(k))
                .unwrap()
        };
        assert!(card("NAXIS1 ").contains(" 3"), "{}", card("NAXIS1 "));
        assert!(card("NAXIS2 ").contains(" 2"), "{}", card("NAXIS2 "));
        let data = &bytes[2 * 2880..];
        let val = |k: usize| f64::from_be_bytes(data[8 * k..8 * k + 8].try_into().unwrap());
        assert_eq!([val(0), val(1), val(2), val(3)], [0.0, 1.0, 2.0, 10.0]);
        // A transposed (non-contiguous) view is written by its logical layout too.
        write(&path, &[], &[Hdu::matrix("X", m.transpose(), "")]).unwrap();
        assert_eq!(
            read(&path).unwrap().matrix("X").unwrap(),
            m.transpose().to_owned()
        );
    }

    #[test]
    fn missing_file_is_an_input_error_naming_it() {
        let e = read(Path::new("/no/such/design.fits")).unwrap_err();
        assert!(matches!(e, Error::Fits { .. }), "{e}");
        assert!(e.to_string().contains("/no/such/design.fits"), "{e}");
    }

    #[test]
    fn truncated_files_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("design.fits");
        let d = design();
        write(&path, &[], &hdus(&d)).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let cut = dir.path().join("cut.fits");
        // Cut inside a data unit, at an HDU boundary, and inside the first block.
        for len in [
            bytes.len() - 2880 - 100,
            bytes.len() - 2880,
            bytes.len() - 2 * 2880,
            2000,
        ] {
            std::fs::write(&cut, &bytes[..len]).unwrap();
            let e = read(&cut).unwrap_err().to_string();
            assert!(
                e.contains("cut.fits") && e.contains("truncated"),
                "{len}: {e}"
            );
        }
        // At an HDU boundary: the extension count gives it away.
        std::fs::write(&cut, &bytes[..bytes.len() - 2 * 2880]).unwrap();
        let e = read(&cut).unwrap_err().to_string();
        assert!(e.contains("promises 11 extensions"), "{e}");
    }

    #[test]
    fn measured_inputs_are_read_and_checked() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bench.fits");
        let d = design();
        write(&path, &[], &hdus(&d)).unwrap();
        let cube = read_influence_cube(&path, None, 5, 4).unwrap();
        assert_eq!((cube.name.as_str(), cube.data.len()), ("INFL_T", 80));
        let w = read_influence_cube(&path, Some("INFL_W"), 3, 4).unwrap();
        assert_eq!(w.data, d.infl_w);
        let e = read_influence_cube(&path, None, 1024, 4)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("1024 actuators × 4 × 4") && e.contains("5 × 4 × 4"),
            "{e}"
        );
        let h = read_interaction_matrix(&path, "H_W", Some(6), Some(2)).unwrap();
        assert_eq!(h, d.mats[1].1);
        let e = read_interaction_matrix(&path, "H_W", Some(288), None)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("288 slopes × any modes") && e.contains("6 × 2"),
            "{e}"
        );
    }

    #[test]
    fn mode_cube_is_mode_y_x() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("modes.fits");
        let grid = 3;
        // Mode m at (y, x) = 100 m + 10 y + x, stored as column m, row y·N + x.
        let modes = Mat::from_fn(grid * grid, 2, |p, m| {
            (100 * m + 10 * (p / grid) + p % grid) as f64
        });
        write_mode_cube(
            &path,
            modes.as_ref(),
            grid,
            "m",
            &[Key::str("BASIS", "zernike", "")],
        )
        .unwrap();
        let img = read_image(&path, "MODES").unwrap();
        assert_eq!(img.shape, [2, 3, 3]);
        assert_eq!(
            img.data[9 + 3 + 2],
            112.0,
            "data[1, 1, 2] = mode 1 at y = 1, x = 2"
        );
        let e = write_mode_cube(&path, modes.as_ref(), 4, "m", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("16 rows") && e.contains("9 rows"), "{e}");
    }

    #[test]
    fn bad_keys_and_names_are_refused_before_writing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.fits");
        let m = Mat::<f64>::zeros(1, 1);
        let e = write(&path, &[Key::float("alpha", 1.0, "")], &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("alpha") && e.contains("A-Z"), "{e}");
        let e = write(&path, &[Key::int("NAXIS", 1, "")], &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("NAXIS"), "{e}");
        let e = write(
            &path,
            &[],
            &[
                Hdu::matrix("A", m.as_ref(), ""),
                Hdu::matrix("a", m.as_ref(), ""),
            ],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("used twice"), "{e}");
        let e = Hdu::array("X", &[2, 2], &[1.0; 3], "")
            .unwrap_err()
            .to_string();
        assert!(e.contains("4 values") && e.contains("found 3"), "{e}");
        assert!(!path.exists());
    }

    #[test]
    fn large_matrix_round_trips_in_blocks() {
        // More rows than one gathering block, and a ragged last block.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("big.fits");
        let m = Mat::from_fn(1000, 700, |i, j| (i * 700 + j) as f64 * 0.5);
        write(&path, &[], &[Hdu::matrix("H_T", m.as_ref(), "rad/m")]).unwrap();
        let back = read_image(&path, "H_T").unwrap().to_mat().unwrap();
        assert_eq!(back, m);
        assert_eq!(
            image_shapes(&path).unwrap(),
            [("H_T".to_string(), vec![1000, 700])]
        );
    }
}
