//! FITS files: the design file, measured influence cubes and interaction matrices, mode cubes.
//!
//! A written file is an empty primary HDU (with `EXTEND`, `NEXTEND` and any header keys) followed by one
//! named f64 image HDU per array (`EXTNAME`, `BUNIT` and a `COMMENT` saying what it is). Arrays are in
//! numpy order: a matrix of rows × cols is stored with `NAXIS1 = cols` (FITS's fastest axis), so astropy's
//! `hdul["H_T"].data` has `shape == (rows, cols)` and `data[i, j] == M[(i, j)]`; a cube (k, y, x) has
//! `NAXIS1 = x`, `NAXIS2 = y`, `NAXIS3 = k`. Every write goes through [`crate::io::output::write_atomic`]: a
//! temporary file renamed into place, so an interrupted write never leaves a file that looks whole.
//!
//! The design file's HDUs, with the paper's shapes (n_s slopes, n_t / n_w tweeter / woofer modes,
//! n_at / n_aw actuators, N pupil grid) and the units the design builder should give them:
//!
//! | HDU | shape | what | unit |
//! | --- | --- | --- | --- |
//! | `H_T`, `H_W` | n_s × n_t, n_s × n_w | interaction matrices (slopes per unit mode coefficient) | rad/m |
//! | `A_T`, `A_W` | n_at × n_t, n_aw × n_w | mode-to-actuator matrices (eq. A) | m/m |
//! | `M_T`, `M_W` | n_t × n_t, n_w × n_w | inverse mode Gram matrices (eq. M) | 1/m² |
//! | `C_WT` | n_w × n_t | woofer-tweeter mode cross products (eq. C) | m² |
//! | `RECON` | n_t × n_s | the reconstructor H_t† (eq. H) | m/rad |
//! | `INFL_T`, `INFL_W` | n_at × N × N, n_aw × N × N | influence functions on the pupil grid | m/m |
//! | `PUPIL` | N × N | pupil weights (1 inside, 0 outside) | 1 |
//!
//! The primary header carries the controller parameters `ALPHA`, `BETA`, `GAMMA`, `GAIN`, `GAMMA_W`,
//! `GAIN_W`, `DELAY`, `RATE` ([`control_keys`]). [`read_design`] loads the file back and refuses a
//! missing file, a truncated one, a missing HDU, or HDUs whose shapes disagree, naming the HDUs and shapes;
//! [`read_design_hdus`] does the same for named HDUs only (the real-time controller's,
//! [`crate::rtc::RtDesign`]), leaving the influence cubes unread.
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

use crate::control::stability::LoopParams;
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

/// The controller parameters as primary-header keys: `ALPHA`, `BETA`, `GAMMA`, `GAIN`, `GAMMA_W`,
/// `GAIN_W`, `DELAY`, `RATE`.
pub fn control_keys(p: &LoopParams) -> Vec<Key> {
    let g = &p.gains;
    vec![
        Key::float(
            "ALPHA",
            g.alpha,
            "crossover low-pass pole alpha (filterState2)",
        ),
        Key::float("BETA", p.beta, "woofer lag beta = exp(-T/tau) (wooferLag)"),
        Key::float("GAMMA", g.gamma_tweeter, "tweeter integrator leak gamma"),
        Key::float("GAIN", g.gain_tweeter, "tweeter loop gain g"),
        Key::float("GAMMA_W", g.gamma_woofer, "woofer integrator leak"),
        Key::float("GAIN_W", g.gain_woofer, "woofer loop gain"),
        Key::int(
            "DELAY",
            p.delay as i64,
            "frames of delay beyond the paper's one",
        ),
        Key::float("RATE", p.rate_hz, "frame rate [Hz]"),
    ]
}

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

/// Writes the design file: the controller parameters of `params` (and `extra_keys`) in the primary
/// header, then `hdus` (named as in the module table).
pub fn write_design(
    path: &Path,
    params: &LoopParams,
    extra_keys: &[Key],
    hdus: &[Hdu<'_>],
) -> Result<()> {
    let mut keys = control_keys(params);
    keys.extend_from_slice(extra_keys);
    write(path, &keys, hdus)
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

fn shape_str(shape: &[usize]) -> String {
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

/// The design file's HDU names.
pub const DESIGN_HDUS: [&str; 11] = [
    "H_T", "H_W", "A_T", "A_W", "M_T", "M_W", "C_WT", "RECON", "INFL_T", "INFL_W", "PUPIL",
];

/// The paper's shape of each design HDU, as dimension symbols.
const DESIGN_SHAPES: [(&str, &[&str]); 11] = [
    ("H_T", &["n_s", "n_t"]),
    ("H_W", &["n_s", "n_w"]),
    ("A_T", &["n_at", "n_t"]),
    ("A_W", &["n_aw", "n_w"]),
    ("M_T", &["n_t", "n_t"]),
    ("M_W", &["n_w", "n_w"]),
    ("C_WT", &["n_w", "n_t"]),
    ("RECON", &["n_t", "n_s"]),
    ("INFL_T", &["n_at", "N", "N"]),
    ("INFL_W", &["n_aw", "N", "N"]),
    ("PUPIL", &["N", "N"]),
];

/// Checks that the design HDUs present have the paper's shapes and agree with one another (e.g. `C_WT`
/// is n_w × n_t where `H_W` gives n_w and `H_T` gives n_t); the error names both HDUs and their shapes.
pub fn check_design_shapes(c: &Contents) -> Result<()> {
    let mut dims: HashMap<&str, (usize, &Image)> = HashMap::new();
    for (name, symbols) in DESIGN_SHAPES {
        let Some(img) = c.images.iter().find(|i| i.name.eq_ignore_ascii_case(name)) else {
            continue;
        };
        if img.shape.len() != symbols.len() {
            return Err(Error::shape(
                format!("{}: HDU {name}", c.path.display()),
                format!("{} axes ({})", symbols.len(), symbols.join(" × ")),
                shape_str(&img.shape),
            ));
        }
        for (axis, (&sym, &n)) in symbols.iter().zip(&img.shape).enumerate() {
            match dims.get(sym) {
                Some(&(m, other)) if m != n => {
                    return Err(Error::shape(
                        format!(
                            "{}: HDU {name} axis {axis} ({sym}), against HDU {}",
                            c.path.display(),
                            other.name
                        ),
                        format!(
                            "{sym} = {m} as {} is {}",
                            other.name,
                            shape_str(&other.shape)
                        ),
                        format!("{n} ({name} is {})", shape_str(&img.shape)),
                    ));
                }
                Some(_) => {}
                None => {
                    dims.insert(sym, (n, img));
                }
            }
        }
    }
    Ok(())
}

/// Reads a design file, requires the HDUs in `required` (e.g. [`DESIGN_HDUS`]) and checks that all
/// design HDUs present have consistent shapes.
pub fn read_design(path: &Path, required: &[&str]) -> Result<Contents> {
    let c = read(path)?;
    for name in required {
        c.image(name)?;
    }
    check_design_shapes(&c)?;
    Ok(c)
}

/// Reads only the image HDUs in `names` (case-insensitive) and the primary keys, opening the file
/// once (a design file's influence cubes, by far its largest HDUs, are not loaded unless named).
/// Refuses a missing, truncated or unreadable file, a name the file lacks (listing what it has),
/// and design HDUs whose shapes disagree ([`check_design_shapes`]).
pub fn read_design_hdus(path: &Path, names: &[&str]) -> Result<Contents> {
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
    let c = Contents {
        path: path.to_path_buf(),
        primary: parsed.hdus[0].cards.iter().filter_map(key_of).collect(),
        images,
    };
    check_design_shapes(&c)?;
    Ok(c)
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
mod tests {
    use super::*;

    fn params() -> LoopParams {
        LoopParams {
            gains: crate::control::law::Gains {
                alpha: 0.82,
                gamma_tweeter: 0.99,
                gamma_woofer: 0.995,
                gain_tweeter: 0.4,
                gain_woofer: 0.3,
            },
            beta: (-0.2f64).exp(),
            delay: 1,
            rate_hz: 1000.0,
        }
    }

    /// A small but complete design: n_s = 6, n_t = 4, n_w = 2, n_at = 5, n_aw = 3, N = 4.
    struct Design {
        mats: Vec<(&'static str, Mat<f64>)>,
        infl_t: Vec<f64>,
        infl_w: Vec<f64>,
        pupil: Vec<f64>,
    }

    fn design() -> Design {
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

    fn hdus(d: &Design) -> Vec<Hdu<'_>> {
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
    fn design_round_trips_with_shapes_values_and_keys() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("design.fits");
        let d = design();
        write_design(
            &path,
            &params(),
            &[Key::str("PRESET", "shaneao", "system")],
            &hdus(&d),
        )
        .unwrap();
        let c = read_design(&path, &DESIGN_HDUS).unwrap();
        for (name, m) in &d.mats {
            assert_eq!(&c.matrix(name).unwrap(), m, "{name}");
            assert_eq!(c.image(name).unwrap().unit.as_deref(), Some("rad/m"));
        }
        let infl = c.image("INFL_T").unwrap();
        assert_eq!(infl.shape, [5, 4, 4]);
        assert_eq!(infl.data, d.infl_t);
        assert_eq!(
            c.image("pupil").unwrap().data,
            d.pupil,
            "names are case-insensitive"
        );
        let p = params();
        assert_eq!(c.key_f64("ALPHA").unwrap(), p.gains.alpha);
        assert_eq!(
            c.key_f64("BETA").unwrap(),
            p.beta,
            "floats round-trip exactly"
        );
        assert_eq!(c.key_f64("GAMMA").unwrap(), 0.99);
        assert_eq!(c.key_f64("GAIN").unwrap(), 0.4);
        assert_eq!(c.key_f64("GAIN_W").unwrap(), 0.3);
        assert_eq!(c.key_i64("DELAY").unwrap(), 1);
        assert_eq!(c.key_f64("RATE").unwrap(), 1000.0);
        assert_eq!(c.key_str("PRESET").unwrap(), "shaneao");
        assert_eq!(c.key_str("ORIGIN").unwrap(), "wtao");
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            1,
            "no temporary file left"
        );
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
        write_design(&path, &params(), &[], &hdus(&d)).unwrap();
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
    fn missing_hdu_is_named_with_what_the_file_has() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("design.fits");
        let d = design();
        let mut h = hdus(&d);
        h.retain(|h| h.name != "RECON");
        write_design(&path, &params(), &[], &h).unwrap();
        let e = read_design(&path, &DESIGN_HDUS).unwrap_err().to_string();
        assert!(
            e.contains("RECON: no such HDU") && e.contains("H_T (6 × 4)"),
            "{e}"
        );
        let e = read_image(&path, "RECON").unwrap_err().to_string();
        assert!(e.contains("RECON") && e.contains("C_WT (2 × 4)"), "{e}");
    }

    #[test]
    fn inconsistent_shapes_are_refused_naming_both_hdus() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("design.fits");
        let mut d = design();
        // C_WT with 3 woofer modes where H_W has 2.
        d.mats[6].1 = Mat::zeros(3, 4);
        write_design(&path, &params(), &[], &hdus(&d)).unwrap();
        let e = read_design(&path, &DESIGN_HDUS).unwrap_err().to_string();
        assert!(
            e.contains("C_WT") && e.contains("H_W") && e.contains("6 × 2") && e.contains("3 × 4"),
            "{e}"
        );
        // A 2-D influence matrix where a cube is expected.
        let d = design();
        let mut h = hdus(&d);
        h[8] = Hdu::array("INFL_T", &[5, 16], &d.infl_t, "m/m").unwrap();
        write_design(&path, &params(), &[], &h).unwrap();
        let e = read_design(&path, &[]).unwrap_err().to_string();
        assert!(
            e.contains("INFL_T") && e.contains("3 axes") && e.contains("5 × 16"),
            "{e}"
        );
    }

    #[test]
    fn measured_inputs_are_read_and_checked() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bench.fits");
        let d = design();
        write_design(&path, &params(), &[], &hdus(&d)).unwrap();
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
        let t = std::time::Instant::now();
        write(&path, &[], &[Hdu::matrix("H_T", m.as_ref(), "rad/m")]).unwrap();
        let t_write = t.elapsed();
        let img = read_image(&path, "H_T").unwrap();
        let t_read = t.elapsed() - t_write;
        let back = img.to_mat().unwrap();
        assert!(t.elapsed().as_secs_f64() < 5.0, "{:?}", t.elapsed());
        eprintln!(
            "1000 x 700 f64: write {t_write:?}, read {t_read:?}, to Mat {:?}",
            t.elapsed() - t_write - t_read
        );
        assert_eq!(back, m);
        assert_eq!(
            image_shapes(&path).unwrap(),
            [("H_T".to_string(), vec![1000, 700])]
        );
    }

    /// The sample design file and mode cube of the astropy check
    /// (`crates/wtao/tests/ref/check_fits.py`) read back with this module's reader as that script
    /// expects astropy to read them: every matrix `M[i, j] = s + 100 i + j` with its offset `s`,
    /// the cube `data[mode, y, x] = 100 mode + 10 y + x`. The files go to a temporary folder, or
    /// to `$WTAO_FITS_SAMPLE` for the astropy run: `WTAO_FITS_SAMPLE=/tmp/x cargo test -p wtao
    /// --lib sample_for_astropy` leaves `/tmp/x/design.fits` and `/tmp/x/modes.fits`.
    #[test]
    fn sample_for_astropy_reads_back_as_the_script_expects() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = std::env::var_os("WTAO_FITS_SAMPLE")
            .map_or_else(|| tmp.path().to_path_buf(), PathBuf::from);
        let d = design();
        let design_path = dir.join("design.fits");
        write_design(
            &design_path,
            &params(),
            &[Key::str("PRESET", "test", "system")],
            &hdus(&d),
        )
        .unwrap();
        let grid = 3;
        let modes = Mat::from_fn(grid * grid, 2, |p, m| {
            (100 * m + 10 * (p / grid) + p % grid) as f64
        });
        let modes_path = dir.join("modes.fits");
        write_mode_cube(&modes_path, modes.as_ref(), grid, "m", &[]).unwrap();

        // The offsets of check_fits.py's SAMPLE_OFFSETS.
        let offsets = [
            ("H_T", 0.5),
            ("H_W", 0.25),
            ("A_T", 0.0),
            ("A_W", 0.0),
            ("M_T", 1.0),
            ("M_W", 1.0),
            ("C_WT", -1.0),
            ("RECON", 0.125),
        ];
        let c = read_design(&design_path, &DESIGN_HDUS).unwrap();
        assert_eq!(c.key_str("PRESET").unwrap(), "test");
        for (name, s) in offsets {
            let img = c.image(name).unwrap();
            let [r, cols] = img.shape[..] else {
                panic!("{name}: shape {:?}", img.shape);
            };
            for i in 0..r {
                for j in 0..cols {
                    let want = s + (100 * i + j) as f64;
                    assert_eq!(img.data[i * cols + j], want, "{name}[{i}, {j}]");
                }
            }
        }
        let cube = read_image(&modes_path, "MODES").unwrap();
        assert_eq!(cube.shape, [2, grid, grid]);
        for m in 0..2 {
            for y in 0..grid {
                for x in 0..grid {
                    let want = (100 * m + 10 * y + x) as f64;
                    assert_eq!(
                        cube.data[(m * grid + y) * grid + x],
                        want,
                        "MODES[{m}, {y}, {x}]"
                    );
                }
            }
        }
    }
}
