//! ESO AOT 2.0.0 telemetry: the run's slopes and commands, with the system that made them, in
//! the adaptive-optics field's exchange format (read by aotpy 3.2.1 with no issue at its most
//! pedantic level; the format's rules are in the repository's `shared/AOT.md`).
//!
//! [`AotSink`] is a [`TelemetrySink`]: it takes the same records as `telemetry.fits`, so the two
//! files hold the same slopes and commands. Records are spooled to a temporary file beside the
//! target; `finish` writes the AOT file under a temporary name and renames it into place.
//!
//! What the file holds (one SCAO system, `AO-MODE = 'SCAO'`):
//!
//! - `AOT_TIME`: one row, the frame numbers and their timestamps (Unix s: the run's start plus
//!   frame / rate; a simulation's frames are simulated time from the wall-clock start);
//! - `AOT_ATMOSPHERIC_PARAMETERS`: r0 at 500 nm, seeing, and per layer its weight, altitude, outer
//!   scale, wind speed and direction (images of 1 × layers);
//! - `AOT_TELESCOPES`: the main telescope (diameter, obstruction, the pupil mask);
//! - `AOT_SOURCES`: the natural guide star;
//! - `AOT_WAVEFRONT_SENSORS` (+ `_SHACK_HARTMANN`): the valid subapertures (mask: −1 or the
//!   subaperture's index in slope order) and the slopes of every frame, `SLOPES` (t × 2 × s_v:
//!   all x slopes, then all y slopes, radians);
//! - `AOT_WAVEFRONT_CORRECTORS` (+ `_DM`): the tweeter and the woofer (every actuator is commanded,
//!   so `N_VALID_ACTUATORS` is the actuator count; positions in m on the pupil, stroke, influence
//!   functions (actuator × N × N, surface per unit command) when no larger than
//!   [`MAX_INFLUENCE_CUBE`] values);
//! - `AOT_LOOPS` (+ `_CONTROL`): one 'Control Loop' per mirror, both fed by the sensor (the law
//!   drives both mirrors from the slopes), with the commands of every frame (`TWEETER_COMMANDS`,
//!   `WOOFER_COMMANDS`, t × actuators, surface m), the frame rate, the delay and the time filter;
//! - the empty tables `AOT_ABERRATIONS`, `AOT_DETECTORS`, `AOT_SCORING_CAMERAS` (all columns,
//!   no rows).
//!
//! **Z-convention.** Every transfer function (`TFZ_NUM`/`TFZ_DEN` of a mirror,
//! `TIME_FILTER_NUM`/`_DEN` of a loop) lists its coefficients in increasing powers of z⁻¹:
//! num = [b₀, b₁, …], den = [a₀, a₁, …] mean H(z) = Σ bᵢ z⁻ⁱ / Σ aⱼ z⁻ʲ. A loop's commands are
//! c(z) = H(z) · `CONTROL_MATRIX` · s(z): the control matrix carries the sign of the negative
//! feedback and no gain, the filter's first numerator is the loop gain g and its denominator the
//! leaky integrator [1, −γ], so c_k = γ c_k−1 − g R s_k with R = −`CONTROL_MATRIX` (R = A_t H_t†
//! for the tweeter, A_w M_w C_wt H_t† for the woofer, with the strategy's blocks switched off as in
//! [`crate::control::law::FoldedLaw`]). The tweeter's hand-over term −A_t M_t C_wtᵀ v_k−1 (the
//! crossover filter, eq. tweeterState) couples the two loops and has no place in AOT's per-loop
//! filter; the design file (`wtao design --out`) holds the full law. The tweeter responds at once
//! (TFZ [1]/[1]); the woofer is the lag of eq. wooferLag, ā_w = (1−β) z⁻¹ / (1 − β z⁻¹) a_w.
//! `DELAY` is 1 + d frames (the command computed from frame k's slopes is applied over frame
//! k + 1 + d: mid-integration to mid-application).

use std::fs::File;
use std::io::{self, BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use faer::Par;
use fitsio_pure::header::Card;
use fitsio_pure::value::Value;

use crate::atmosphere::{AtmosphereConfig, REFERENCE_WAVELENGTH};
use crate::control::law::{FoldedLaw, Gains, Strategy};
use crate::design::Design;
pub use crate::design::MAX_INFLUENCE_CUBE;
use crate::io::output::write_atomic;
use crate::io::telemetry::{Record, RecordLayout, TelemetrySink};
use crate::sensing::diffractive::{Centroid, Lenslets};
use crate::{Error, Result};

/// UIDs of the rows the file's references point at.
const TIME: &str = "wtao frames";
const TELESCOPE: &str = "telescope";
const GUIDE_STAR: &str = "guide star";
const SENSOR: &str = "shack-hartmann";

/// One mirror as the AOT file describes it.
#[derive(Clone, Debug)]
struct Dm {
    uid: &'static str,
    positions: Vec<[f64; 2]>,
    stroke_m: f64,
    /// (actuators, N, N) surface per unit command, when small enough.
    influence: Option<Vec<f32>>,
    tfz: (Vec<f64>, Vec<f64>),
    /// (actuators × slopes), row-major: −(the slopes-to-command matrix without gain).
    control_matrix: Vec<f32>,
    gain: f64,
    leak: f64,
    closed: bool,
}

/// The system the telemetry came from, in AOT's terms: built once by [`AotSystem::new`] before
/// the run, written with every frame by [`AotSink`].
#[derive(Clone, Debug)]
pub struct AotSystem {
    name: String,
    rate_hz: f64,
    delay_frames: f64,
    diameter_m: f64,
    obstruction_m: f64,
    grid: usize,
    pupil: Vec<i32>,
    r0_m: f64,
    layers: [Vec<f64>; 5],
    n_sub: usize,
    subaperture_mask: Vec<i32>,
    subaperture_pixels: f64,
    sensor_wavelength_m: f64,
    centroiding: String,
    mirrors: [Dm; 2],
}

impl AotSystem {
    /// The AOT description of `design` run through `atmosphere` with `strategy` (and the
    /// diffractive sensor's camera when the run has one); `name` goes to `SYS-NAME`.
    pub fn new(
        name: &str,
        design: &Design,
        atmosphere: &AtmosphereConfig,
        strategy: Strategy,
        lenslets: Option<&Lenslets>,
    ) -> Result<AotSystem> {
        let m = &design.matrices;
        let d = m.dims()?;
        let p = &design.params;
        let g = p.gains;
        // The law's slope columns at unit gains: the loops' control matrices without their gain.
        let unit = Gains {
            gain_tweeter: 1.0,
            gain_woofer: 1.0,
            ..g
        };
        let law = FoldedLaw::new(m, unit, strategy, Par::Seq)?;
        let s = law.stacked();
        let rows = |r0: usize, n: usize| -> Vec<f32> {
            (r0..r0 + n)
                .flat_map(|i| (0..d.slopes).map(move |j| -s[(i, j)] as f32))
                .collect()
        };
        let n = design.pupil.grid_size();
        let cube = |mirror, name| -> Result<Option<Vec<f32>>> {
            Ok(
                crate::design::influence_cube(mirror, &design.pupil, name, &mut vec![])?
                    .map(|c| c.into_iter().map(|x| x as f32).collect()),
            )
        };
        let closed = strategy != Strategy::OpenLoop;
        let woofer_closed = closed && strategy != Strategy::TweeterOnly;
        let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
        let tweeter = Dm {
            uid: "tweeter",
            positions: design.tweeter.positions().to_vec(),
            stroke_m: min(design.tweeter.stroke()),
            influence: cube(&design.tweeter, "tweeter influence")?,
            tfz: (vec![1.0], vec![1.0]),
            control_matrix: rows(0, d.tweeter_actuators),
            gain: g.gain_tweeter,
            leak: g.gamma_tweeter,
            closed,
        };
        let woofer = Dm {
            uid: "woofer",
            positions: design.woofer.positions().to_vec(),
            stroke_m: min(design.woofer.stroke()),
            influence: cube(&design.woofer, "woofer influence")?,
            tfz: (vec![0.0, 1.0 - p.beta], vec![1.0, -p.beta]),
            control_matrix: rows(d.tweeter_actuators, d.woofer_actuators),
            gain: g.gain_woofer,
            leak: g.gamma_woofer,
            closed: woofer_closed,
        };
        let sensor = &design.sensor;
        let n_sub = sensor.n_sub();
        let mut subaperture_mask = vec![-1; n_sub * n_sub];
        for (k, &i) in sensor.valid_subapertures().iter().enumerate() {
            subaperture_mask[i] = k as i32;
        }
        let l0 = if atmosphere.l0_m.is_finite() {
            atmosphere.l0_m
        } else {
            f64::NAN
        };
        let layers = &atmosphere.layers;
        Ok(AotSystem {
            name: name.to_string(),
            rate_hz: p.rate_hz,
            delay_frames: 1.0 + p.delay as f64,
            diameter_m: design.config.telescope.diameter_m,
            obstruction_m: design.config.telescope.obstruction_m,
            grid: n,
            pupil: design.pupil.mask().iter().map(|&b| i32::from(b)).collect(),
            r0_m: atmosphere.r0_m,
            layers: [
                layers.iter().map(|l| l.weight).collect(),
                layers.iter().map(|l| l.altitude_m).collect(),
                layers.iter().map(|_| l0).collect(),
                layers.iter().map(|l| l.wind_speed_mps).collect(),
                layers
                    .iter()
                    .map(|l| l.direction_deg.to_radians())
                    .collect(),
            ],
            n_sub,
            subaperture_mask,
            subaperture_pixels: match lenslets {
                Some(l) => l.pixels_per_subaperture as f64,
                None => f64::NAN,
            },
            sensor_wavelength_m: lenslets.map_or(f64::NAN, |l| l.wavelength_m),
            centroiding: match lenslets.map(|l| l.centroid) {
                None => "geometric: mean phase gradient over the subaperture".into(),
                Some(Centroid::CenterOfGravity) => "centre of gravity".into(),
                Some(Centroid::Thresholded { fraction }) => {
                    format!("thresholded centre of gravity, {fraction} of the peak")
                }
                Some(Centroid::Weighted { fwhm_pixels }) => {
                    format!("weighted centre of gravity, Gaussian FWHM {fwhm_pixels} pix")
                }
            },
            mirrors: [tweeter, woofer],
        })
    }
}

/// A [`TelemetrySink`] writing an ESO AOT 2.0.0 file; see the [module documentation](self).
#[derive(Debug)]
pub struct AotSink {
    path: PathBuf,
    /// The records until `finish` (an exclusive temporary file, removed when dropped).
    spool_file: Option<crate::io::output::Temp>,
    system: AotSystem,
    spool: Option<BufWriter<File>>,
    layout: RecordLayout,
    rows: usize,
    start: f64,
    scratch: Vec<u8>,
}

impl AotSink {
    /// A sink that will write `path` (its folder must exist) for `system`.
    pub fn new(path: &Path, system: AotSystem) -> Result<AotSink> {
        crate::io::output::check_writable(path, "AOT file")?;
        Ok(AotSink {
            path: path.to_path_buf(),
            spool_file: None,
            system,
            spool: None,
            layout: RecordLayout {
                slopes: 0,
                tweeter: 0,
                woofer: 0,
            },
            rows: 0,
            start: 0.0,
            scratch: Vec::new(),
        })
    }

    fn io(&self, source: io::Error) -> Error {
        Error::Io {
            path: self.path.clone(),
            source,
        }
    }
}

impl TelemetrySink for AotSink {
    fn begin(&mut self, layout: &RecordLayout) -> Result<()> {
        let (ns, nt, nw) = (
            self.system
                .subaperture_mask
                .iter()
                .filter(|&&i| i >= 0)
                .count()
                * 2,
            self.system.mirrors[0].positions.len(),
            self.system.mirrors[1].positions.len(),
        );
        if (layout.slopes, layout.tweeter, layout.woofer) != (ns, nt, nw) {
            return Err(Error::shape(
                "AOT telemetry (slopes, tweeter, woofer) against its system",
                format!("({ns}, {nt}, {nw})"),
                format!("({}, {}, {})", layout.slopes, layout.tweeter, layout.woofer),
            ));
        }
        self.layout = *layout;
        self.start = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        let (spool, f) = crate::io::output::Temp::beside(&self.path, ".spool")?;
        self.spool_file = Some(spool);
        self.spool = Some(BufWriter::with_capacity(1 << 20, f));
        Ok(())
    }

    fn write(&mut self, r: &Record<'_>) -> Result<()> {
        let Some(w) = self.spool.as_mut() else {
            return Err(Error::Thread("AOT sink written before begin".into()));
        };
        let buf = &mut self.scratch;
        buf.clear();
        buf.extend_from_slice(&r.frame.to_ne_bytes());
        for v in [r.slopes, r.tweeter, r.woofer] {
            buf.extend(v.iter().flat_map(|x| x.to_ne_bytes()));
        }
        let res = w.write_all(buf);
        res.map_err(|e| self.io(e))?;
        self.rows += 1;
        Ok(())
    }

    fn finish(&mut self, _dropped: u64) -> Result<()> {
        let Some(w) = self.spool.take() else {
            return Ok(());
        };
        w.into_inner()
            .map_err(|e| self.io(e.into_error()))?
            .sync_all()
            .map_err(|e| self.io(e))?;
        let Some(spool) = self.spool_file.take() else {
            return Ok(());
        };
        // The spool is removed when `spool` is dropped, written or not.
        write_aot(
            &self.path,
            spool.path(),
            &self.system,
            self.layout,
            self.rows,
            self.start,
        )
    }
}

/// A binary-table column of one of AOT's four kinds.
enum Data {
    Str(Vec<String>),
    Int(Vec<i64>),
    Flt(Vec<f64>),
    Lst(Vec<Vec<f64>>),
}

struct Column {
    name: &'static str,
    unit: &'static str,
    data: Data,
}

fn col(name: &'static str, unit: &'static str, data: Data) -> Column {
    Column { name, unit, data }
}

/// A one-row string column (references and names; "" is null).
fn s(name: &'static str, v: &str) -> Column {
    col(name, "", Data::Str(vec![v.to_string()]))
}

fn row_ref(uid: &str) -> String {
    format!("ROWREF<{uid}>")
}

fn img_ref(name: &str) -> String {
    format!("INTREF<{name}>")
}

/// Pixels of an image HDU.
enum Pixels<'a> {
    F32(&'a [f32]),
    F64(Vec<f64>),
    I32(&'a [i32]),
    /// Values streamed from the spool: (offset of the vector in a record, its length).
    Spool(usize, usize),
}

struct Image<'a> {
    name: String,
    shape: Vec<usize>,
    unit: &'static str,
    timed: bool,
    pixels: Pixels<'a>,
}

fn image<'a>(name: &str, shape: &[usize], unit: &'static str, pixels: Pixels<'a>) -> Image<'a> {
    Image {
        name: name.to_string(),
        shape: shape.to_vec(),
        unit,
        timed: false,
        pixels,
    }
}

fn card(k: &str, v: Value) -> io::Result<Card> {
    Card::new(k, v).map_err(|e| io::Error::other(format!("FITS card {k}: {e}")))
}

fn header(cards: &[Card]) -> io::Result<Vec<u8>> {
    fitsio_pure::header::serialize_header(cards).map_err(|e| io::Error::other(e.to_string()))
}

fn pad(w: &mut dyn Write, bytes: usize) -> io::Result<()> {
    let rem = bytes % 2880;
    if rem != 0 {
        w.write_all(&vec![0u8; 2880 - rem])?;
    }
    Ok(())
}

/// A binary table: header, rows, the heap of its variable-length arrays, padding.
fn write_table(w: &mut dyn Write, name: &str, rows: usize, cols: &[Column]) -> io::Result<()> {
    let text = |s: &str| Value::String(s.into());
    let width = |c: &Column| match &c.data {
        Data::Str(v) => v.iter().map(|s| s.len()).max().unwrap_or(0).max(1),
        Data::Int(_) | Data::Flt(_) => 8,
        Data::Lst(_) => 16,
    };
    let row_bytes: usize = cols.iter().map(width).sum();
    let heap: usize = cols
        .iter()
        .map(|c| match &c.data {
            Data::Lst(v) => 8 * v.iter().map(Vec::len).sum::<usize>(),
            _ => 0,
        })
        .sum();
    let mut cards = vec![
        card("XTENSION", text("BINTABLE"))?,
        card("BITPIX", Value::Integer(8))?,
        card("NAXIS", Value::Integer(2))?,
        card("NAXIS1", Value::Integer(row_bytes as i64))?,
        card("NAXIS2", Value::Integer(rows as i64))?,
        card("PCOUNT", Value::Integer(heap as i64))?,
        card("GCOUNT", Value::Integer(1))?,
        card("TFIELDS", Value::Integer(cols.len() as i64))?,
    ];
    for (i, c) in cols.iter().enumerate() {
        let n = i + 1;
        let form = match &c.data {
            Data::Str(_) => format!("{}A", width(c)),
            Data::Int(_) => "1K".into(),
            Data::Flt(_) => "1D".into(),
            Data::Lst(v) => format!("QD({})", v.iter().map(Vec::len).max().unwrap_or(0)),
        };
        cards.push(card(&format!("TTYPE{n}"), text(c.name))?);
        cards.push(card(&format!("TFORM{n}"), text(&form))?);
        if !c.unit.is_empty() {
            cards.push(card(&format!("TUNIT{n}"), text(c.unit))?);
        }
        if matches!(c.data, Data::Int(_)) {
            cards.push(card(&format!("TNULL{n}"), Value::Integer(-32768))?);
        }
    }
    cards.push(card("EXTNAME", text(name))?);
    w.write_all(&header(&cards)?)?;
    let mut offset = 0usize;
    let mut row = Vec::with_capacity(row_bytes);
    for r in 0..rows {
        row.clear();
        for c in cols {
            match &c.data {
                Data::Str(v) => {
                    let mut b = v[r].as_bytes().to_vec();
                    b.resize(width(c), b' ');
                    row.extend_from_slice(&b);
                }
                Data::Int(v) => row.extend_from_slice(&v[r].to_be_bytes()),
                Data::Flt(v) => row.extend_from_slice(&v[r].to_be_bytes()),
                Data::Lst(v) => {
                    let n = v[r].len();
                    row.extend_from_slice(&(n as i64).to_be_bytes());
                    row.extend_from_slice(&(if n > 0 { offset } else { 0 } as i64).to_be_bytes());
                    offset += 8 * n;
                }
            }
        }
        w.write_all(&row)?;
    }
    for r in 0..rows {
        for c in cols {
            if let Data::Lst(v) = &c.data {
                let b: Vec<u8> = v[r].iter().flat_map(|x| x.to_be_bytes()).collect();
                w.write_all(&b)?;
            }
        }
    }
    pad(w, row_bytes * rows + heap)
}

fn write_image(
    w: &mut dyn Write,
    img: &Image<'_>,
    spool: &Path,
    layout: RecordLayout,
    rows: usize,
) -> io::Result<()> {
    let bitpix = match img.pixels {
        Pixels::I32(_) => 32,
        Pixels::F64(_) => -64,
        _ => -32,
    };
    let mut cards = vec![
        card("XTENSION", Value::String("IMAGE".into()))?,
        card("BITPIX", Value::Integer(bitpix))?,
        card("NAXIS", Value::Integer(img.shape.len() as i64))?,
    ];
    for (i, &n) in img.shape.iter().rev().enumerate() {
        cards.push(card(&format!("NAXIS{}", i + 1), Value::Integer(n as i64))?);
    }
    cards.push(card("PCOUNT", Value::Integer(0))?);
    cards.push(card("GCOUNT", Value::Integer(1))?);
    cards.push(card("EXTNAME", Value::String(img.name.clone()))?);
    if !img.unit.is_empty() {
        cards.push(card("BUNIT", Value::String(img.unit.into()))?);
    }
    if img.timed {
        cards.push(card("TIME_UID", Value::String(row_ref(TIME)))?);
    }
    w.write_all(&header(&cards)?)?;
    let bytes = match &img.pixels {
        Pixels::F32(v) => {
            let b: Vec<u8> = v.iter().flat_map(|x| x.to_be_bytes()).collect();
            w.write_all(&b)?;
            b.len()
        }
        Pixels::F64(v) => {
            let b: Vec<u8> = v.iter().flat_map(|x| x.to_be_bytes()).collect();
            w.write_all(&b)?;
            b.len()
        }
        Pixels::I32(v) => {
            let b: Vec<u8> = v.iter().flat_map(|x| x.to_be_bytes()).collect();
            w.write_all(&b)?;
            b.len()
        }
        &Pixels::Spool(at, len) => {
            let mut r = BufReader::with_capacity(1 << 20, File::open(spool)?);
            let mut rec = vec![0u8; 8 + 4 * layout.values()];
            let mut out = Vec::with_capacity(4 * len);
            for _ in 0..rows {
                r.read_exact(&mut rec)?;
                out.clear();
                for b in rec[8 + 4 * at..8 + 4 * (at + len)].chunks_exact(4) {
                    let x = f32::from_ne_bytes(b.try_into().expect("4 bytes"));
                    out.extend_from_slice(&x.to_be_bytes());
                }
                w.write_all(&out)?;
            }
            4 * len * rows
        }
    };
    pad(w, bytes)
}

/// ISO 8601 UTC, no zone, of Unix seconds `t`.
pub(crate) fn iso_utc(t: f64) -> String {
    let secs = t.floor() as i64;
    let micros = ((t - secs as f64) * 1e6).round().min(999_999.0) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}.{micros:06}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// Reads the frame numbers back from the spool.
fn spooled_frames(spool: &Path, layout: RecordLayout, rows: usize) -> io::Result<Vec<f64>> {
    let mut r = BufReader::with_capacity(1 << 20, File::open(spool)?);
    let mut rec = vec![0u8; 8 + 4 * layout.values()];
    (0..rows)
        .map(|_| {
            r.read_exact(&mut rec)?;
            Ok(u64::from_ne_bytes(rec[..8].try_into().expect("8 bytes")) as f64)
        })
        .collect()
}

fn write_aot(
    path: &Path,
    spool: &Path,
    sys: &AotSystem,
    layout: RecordLayout,
    rows: usize,
    start: f64,
) -> Result<()> {
    let frames = spooled_frames(spool, layout, rows).map_err(|source| Error::Io {
        path: spool.to_path_buf(),
        source,
    })?;
    let period = 1.0 / sys.rate_hz;
    let stamps: Vec<f64> = frames.iter().map(|&k| start + k * period).collect();
    let end = start + frames.last().map_or(0.0, |&k| k + 1.0) * period;
    let n_valid = layout.slopes / 2;
    let (t, w) = (&sys.mirrors[0], &sys.mirrors[1]);
    let n = sys.grid;

    // Images, every one referenced from a table below.
    let mut images = vec![
        image("PUPIL", &[n, n], "", Pixels::I32(&sys.pupil)),
        image(
            "SUBAPERTURE_MASK",
            &[sys.n_sub, sys.n_sub],
            "",
            Pixels::I32(&sys.subaperture_mask),
        ),
        Image {
            timed: true,
            ..image(
                "SLOPES",
                &[rows, 2, n_valid],
                "rad",
                Pixels::Spool(0, layout.slopes),
            )
        },
        image(
            "REF_SLOPES",
            &[2, n_valid],
            "rad",
            Pixels::F64(vec![0.0; layout.slopes]),
        ),
    ];
    let layer_names = [
        "LAYERS_REL_WEIGHT",
        "LAYERS_HEIGHT",
        "LAYERS_LO",
        "LAYERS_WIND_SPEED",
        "LAYERS_WIND_DIRECTION",
    ];
    let layer_units = ["", "m", "m", "m/s", "rad"];
    let n_layers = sys.layers[0].len();
    for ((name, unit), v) in layer_names.iter().zip(layer_units).zip(&sys.layers) {
        images.push(image(name, &[1, n_layers], unit, Pixels::F64(v.clone())));
    }
    let spool_at = [
        (layout.slopes, layout.tweeter),
        (layout.slopes + layout.tweeter, layout.woofer),
    ];
    for (dm, (at, len)) in [t, w].into_iter().zip(spool_at) {
        let up = dm.uid.to_ascii_uppercase();
        let na = dm.positions.len();
        images.push(Image {
            timed: true,
            ..image(
                &format!("{up}_COMMANDS"),
                &[rows, na],
                "m",
                Pixels::Spool(at, len),
            )
        });
        images.push(image(
            &format!("{up}_CONTROL_MATRIX"),
            &[na, 2, n_valid],
            "m/rad",
            Pixels::F32(&dm.control_matrix),
        ));
        images.push(image(
            &format!("{up}_FILTER_NUM"),
            &[1, 1],
            "",
            Pixels::F64(vec![dm.gain]),
        ));
        images.push(image(
            &format!("{up}_FILTER_DEN"),
            &[1, 2],
            "",
            Pixels::F64(vec![1.0, -dm.leak]),
        ));
        if let Some(cube) = &dm.influence {
            images.push(image(
                &format!("{up}_INFLUENCE"),
                &[na, n, n],
                "m",
                Pixels::F32(cube),
            ));
        }
    }

    let str_ = |v: Vec<String>| Data::Str(v);
    let flt = |v: Vec<f64>| Data::Flt(v);
    let empty_str = || Data::Str(vec![]);
    let empty_flt = || Data::Flt(vec![]);
    let empty_lst = || Data::Lst(vec![]);
    let nan = f64::NAN;
    let seeing_arcsec = (0.98 * REFERENCE_WAVELENGTH / sys.r0_m).to_degrees() * 3600.0;
    let tables: Vec<(&str, usize, Vec<Column>)> = vec![
        (
            "AOT_TIME",
            1,
            vec![
                s("UID", TIME),
                col("TIMESTAMPS", "s", Data::Lst(vec![stamps])),
                col("FRAME_NUMBERS", "count", Data::Lst(vec![frames])),
            ],
        ),
        (
            "AOT_ATMOSPHERIC_PARAMETERS",
            1,
            vec![
                s("UID", "atmosphere"),
                col("WAVELENGTH", "m", flt(vec![REFERENCE_WAVELENGTH])),
                s("TIME_UID", ""),
                col("R0", "m", Data::Lst(vec![vec![sys.r0_m]])),
                col("SEEING", "arcsec", Data::Lst(vec![vec![seeing_arcsec]])),
                col("TAU0", "s", Data::Lst(vec![vec![]])),
                col("THETA0", "rad", Data::Lst(vec![vec![]])),
                s("LAYERS_REL_WEIGHT", &img_ref("LAYERS_REL_WEIGHT")),
                s("LAYERS_HEIGHT", &img_ref("LAYERS_HEIGHT")),
                s("LAYERS_LO", &img_ref("LAYERS_LO")),
                s("LAYERS_WIND_SPEED", &img_ref("LAYERS_WIND_SPEED")),
                s("LAYERS_WIND_DIRECTION", &img_ref("LAYERS_WIND_DIRECTION")),
                s("TRANSFORMATION_MATRIX", ""),
            ],
        ),
        (
            "AOT_ABERRATIONS",
            0,
            vec![
                col("UID", "", empty_str()),
                col("MODES", "", empty_str()),
                col("COEFFICIENTS", "", empty_str()),
                col("X_OFFSETS", "rad", empty_lst()),
                col("Y_OFFSETS", "rad", empty_lst()),
            ],
        ),
        (
            "AOT_TELESCOPES",
            1,
            vec![
                s("UID", TELESCOPE),
                s("TYPE", "Main Telescope"),
                col("LATITUDE", "deg", flt(vec![nan])),
                col("LONGITUDE", "deg", flt(vec![nan])),
                col("ELEVATION", "deg", flt(vec![nan])),
                col("AZIMUTH", "deg", flt(vec![nan])),
                col("PARALLACTIC", "deg", flt(vec![nan])),
                s("PUPIL_MASK", &img_ref("PUPIL")),
                col("PUPIL_ANGLE", "rad", flt(vec![0.0])),
                col("ENCLOSING_D", "m", flt(vec![sys.diameter_m])),
                col("INSCRIBED_D", "m", flt(vec![sys.diameter_m])),
                col("OBSTRUCTION_D", "m", flt(vec![sys.obstruction_m])),
                s("SEGMENT_TYPE", "Monolithic"),
                col("SEGMENT_SIZE", "m", flt(vec![sys.diameter_m])),
                col("SEGMENTS_X", "m", Data::Lst(vec![vec![]])),
                col("SEGMENTS_Y", "m", Data::Lst(vec![vec![]])),
                s("TRANSFORMATION_MATRIX", ""),
                s("ABERRATION_UID", ""),
            ],
        ),
        (
            "AOT_SOURCES",
            1,
            vec![
                s("UID", GUIDE_STAR),
                s("TYPE", "Natural Guide Star"),
                col("RIGHT_ASCENSION", "deg", flt(vec![nan])),
                col("DECLINATION", "deg", flt(vec![nan])),
                col("ELEVATION_OFFSET", "deg", flt(vec![0.0])),
                col("AZIMUTH_OFFSET", "deg", flt(vec![0.0])),
                col("FWHM", "rad", flt(vec![nan])),
            ],
        ),
        ("AOT_DETECTORS", 0, detector_columns()),
        (
            "AOT_SCORING_CAMERAS",
            0,
            vec![
                col("UID", "", empty_str()),
                col("PUPIL_MASK", "", empty_str()),
                col("WAVELENGTH", "m", empty_flt()),
                col("TRANSFORMATION_MATRIX", "", empty_str()),
                col("DETECTOR_UID", "", empty_str()),
                col("ABERRATION_UID", "", empty_str()),
            ],
        ),
        (
            "AOT_WAVEFRONT_SENSORS",
            1,
            vec![
                s("UID", SENSOR),
                s("TYPE", "Shack-Hartmann"),
                s("SOURCE_UID", &row_ref(GUIDE_STAR)),
                col("DIMENSIONS", "count", Data::Int(vec![2])),
                col(
                    "N_VALID_SUBAPERTURES",
                    "count",
                    Data::Int(vec![n_valid as i64]),
                ),
                s("MEASUREMENTS", &img_ref("SLOPES")),
                s("REF_MEASUREMENTS", &img_ref("REF_SLOPES")),
                s("SUBAPERTURE_MASK", &img_ref("SUBAPERTURE_MASK")),
                col("MASK_X_OFFSETS", "pix", Data::Lst(vec![vec![]])),
                col("MASK_Y_OFFSETS", "pix", Data::Lst(vec![vec![]])),
                col("SUBAPERTURE_SIZE", "pix", flt(vec![sys.subaperture_pixels])),
                s("SUBAPERTURE_INTENSITIES", ""),
                col("WAVELENGTH", "m", flt(vec![sys.sensor_wavelength_m])),
                s("OPTICAL_GAIN", ""),
                s("TRANSFORMATION_MATRIX", ""),
                s("DETECTOR_UID", ""),
                s("ABERRATION_UID", ""),
                s("NCPA_UID", ""),
            ],
        ),
        (
            "AOT_WAVEFRONT_SENSORS_SHACK_HARTMANN",
            1,
            vec![
                s("UID", SENSOR),
                s("CENTROIDING_ALGORITHM", &sys.centroiding),
                s("CENTROID_GAINS", ""),
                s("SPOT_FWHM", ""),
            ],
        ),
        (
            "AOT_WAVEFRONT_CORRECTORS",
            2,
            vec![
                col("UID", "", str_(vec![t.uid.into(), w.uid.into()])),
                col("TYPE", "", str_(vec!["Deformable Mirror".into(); 2])),
                col("TELESCOPE_UID", "", str_(vec![row_ref(TELESCOPE); 2])),
                col(
                    "N_VALID_ACTUATORS",
                    "count",
                    Data::Int(vec![t.positions.len() as i64, w.positions.len() as i64]),
                ),
                col("PUPIL_MASK", "", str_(vec![String::new(); 2])),
                col(
                    "TFZ_NUM",
                    "",
                    Data::Lst(vec![t.tfz.0.clone(), w.tfz.0.clone()]),
                ),
                col(
                    "TFZ_DEN",
                    "",
                    Data::Lst(vec![t.tfz.1.clone(), w.tfz.1.clone()]),
                ),
                col("TRANSFORMATION_MATRIX", "", str_(vec![String::new(); 2])),
                col("ABERRATION_UID", "", str_(vec![String::new(); 2])),
            ],
        ),
        (
            "AOT_WAVEFRONT_CORRECTORS_DM",
            2,
            vec![
                col("UID", "", str_(vec![t.uid.into(), w.uid.into()])),
                col(
                    "ACTUATORS_X",
                    "m",
                    Data::Lst(
                        [t, w]
                            .map(|d| d.positions.iter().map(|p| p[0]).collect())
                            .into(),
                    ),
                ),
                col(
                    "ACTUATORS_Y",
                    "m",
                    Data::Lst(
                        [t, w]
                            .map(|d| d.positions.iter().map(|p| p[1]).collect())
                            .into(),
                    ),
                ),
                col(
                    "INFLUENCE_FUNCTION",
                    "",
                    str_(
                        [t, w]
                            .map(|d| match d.influence {
                                Some(_) => {
                                    img_ref(&format!("{}_INFLUENCE", d.uid.to_ascii_uppercase()))
                                }
                                None => String::new(),
                            })
                            .into(),
                    ),
                ),
                col("STROKE", "m", flt(vec![t.stroke_m, w.stroke_m])),
            ],
        ),
        (
            "AOT_LOOPS",
            2,
            vec![
                col(
                    "UID",
                    "",
                    str_(vec!["tweeter loop".into(), "woofer loop".into()]),
                ),
                col("TYPE", "", str_(vec!["Control Loop".into(); 2])),
                col(
                    "COMMANDED_UID",
                    "",
                    str_(vec![row_ref(t.uid), row_ref(w.uid)]),
                ),
                col("TIME_UID", "", str_(vec![row_ref(TIME); 2])),
                col(
                    "STATUS",
                    "",
                    str_(
                        [t, w]
                            .map(|d| if d.closed { "Closed" } else { "Open" }.into())
                            .into(),
                    ),
                ),
                col(
                    "COMMANDS",
                    "",
                    str_(vec![
                        img_ref("TWEETER_COMMANDS"),
                        img_ref("WOOFER_COMMANDS"),
                    ]),
                ),
                col("REF_COMMANDS", "", str_(vec![String::new(); 2])),
                col("FRAMERATE", "Hz", flt(vec![sys.rate_hz; 2])),
                col("DELAY", "frame", flt(vec![sys.delay_frames; 2])),
                col(
                    "TIME_FILTER_NUM",
                    "",
                    str_(vec![
                        img_ref("TWEETER_FILTER_NUM"),
                        img_ref("WOOFER_FILTER_NUM"),
                    ]),
                ),
                col(
                    "TIME_FILTER_DEN",
                    "",
                    str_(vec![
                        img_ref("TWEETER_FILTER_DEN"),
                        img_ref("WOOFER_FILTER_DEN"),
                    ]),
                ),
            ],
        ),
        (
            "AOT_LOOPS_CONTROL",
            2,
            [
                ("UID", vec!["tweeter loop".into(), "woofer loop".into()]),
                ("INPUT_SENSOR_UID", vec![row_ref(SENSOR); 2]),
                ("MODES", vec![String::new(); 2]),
                ("MODAL_COEFFICIENTS", vec![String::new(); 2]),
                (
                    "CONTROL_MATRIX",
                    vec![
                        img_ref("TWEETER_CONTROL_MATRIX"),
                        img_ref("WOOFER_CONTROL_MATRIX"),
                    ],
                ),
                ("MEASUREMENTS_TO_MODES", vec![String::new(); 2]),
                ("MODES_TO_COMMANDS", vec![String::new(); 2]),
                ("INTERACTION_MATRIX", vec![String::new(); 2]),
                ("COMMANDS_TO_MODES", vec![String::new(); 2]),
                ("MODES_TO_MEASUREMENTS", vec![String::new(); 2]),
                ("RESIDUAL_COMMANDS", vec![String::new(); 2]),
            ]
            .into_iter()
            .map(|(name, v)| col(name, "", Data::Str(v)))
            .collect(),
        ),
    ];

    let primary = [
        card("SIMPLE", Value::Logical(true)),
        card("BITPIX", Value::Integer(8)),
        card("NAXIS", Value::Integer(0)),
        card("EXTEND", Value::Logical(true)),
        card("AOT-VERS", Value::String("2.0.0".into())),
        card("TIMESYS", Value::String("UTC".into())),
        card("AO-MODE", Value::String("SCAO".into())),
        card("DATE-BEG", Value::String(iso_utc(start))),
        card("DATE-END", Value::String(iso_utc(end))),
        card("SYS-NAME", Value::String(ascii(&sys.name))),
    ];
    write_atomic(path, |out| {
        let primary = primary.into_iter().collect::<io::Result<Vec<_>>>()?;
        out.write_all(&header(&primary)?)?;
        for (name, nrows, cols) in &tables {
            write_table(out, name, *nrows, cols)?;
        }
        for img in &images {
            write_image(out, img, spool, layout, rows)?;
        }
        out.flush()
    })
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
        .take(68)
        .collect()
}

/// The 28 columns of `AOT_DETECTORS`, with no rows (the sensor's detector is not described).
fn detector_columns() -> Vec<Column> {
    let str_ = |name| col(name, "", Data::Str(vec![]));
    let flt = |name, unit| col(name, unit, Data::Flt(vec![]));
    let int = |name| col(name, "count", Data::Int(vec![]));
    let lst = |name, unit| col(name, unit, Data::Lst(vec![]));
    vec![
        str_("UID"),
        str_("TYPE"),
        str_("SAMPLING_TECHNIQUE"),
        str_("SHUTTER_TYPE"),
        str_("FLAT_FIELD"),
        flt("READOUT_NOISE", "electron*s^-1*pix^-1"),
        str_("PIXEL_INTENSITIES"),
        flt("FIELD_CENTRE_X", "pix"),
        flt("FIELD_CENTRE_Y", "pix"),
        flt("INTEGRATION_TIME", "s"),
        int("COADDS"),
        str_("DARK"),
        str_("WEIGHT_MAP"),
        flt("QUANTUM_EFFICIENCY", ""),
        flt("PIXEL_SCALE", "rad*pix^-1"),
        int("BINNING"),
        flt("BANDWIDTH", "m"),
        lst("TRANSMISSION_WAVELENGTH", "m"),
        lst("TRANSMISSION", ""),
        str_("SKY_BACKGROUND"),
        flt("GAIN", "electron"),
        flt("EXCESS_NOISE", "electron"),
        str_("FILTER"),
        str_("BAD_PIXEL_MAP"),
        flt("DYNAMIC_RANGE", "dB"),
        flt("READOUT_RATE", "pix*s^-1"),
        flt("FRAME_RATE", "frame*s^-1"),
        str_("TRANSFORMATION_MATRIX"),
    ]
}

#[cfg(test)]
mod tests {
    use std::collections::HashSet;
    use std::sync::atomic::AtomicBool;

    use fitsio_pure::bintable::{BinaryColumnData, read_binary_column, read_binary_column_vla};
    use fitsio_pure::hdu::{Hdu, parse_fits};

    use super::*;
    use crate::config::SystemConfig;
    use crate::simulation::run::{Overrides, Plan, Recording, run};

    fn key<'a>(h: &'a Hdu, k: &str) -> Option<&'a Value> {
        h.cards
            .iter()
            .find(|c| c.keyword_str() == k)
            .and_then(|c| c.value.as_ref())
    }

    fn int(h: &Hdu, k: &str) -> i64 {
        match key(h, k) {
            Some(Value::Integer(n)) => *n,
            other => panic!("{k}: {other:?}"),
        }
    }

    fn text(h: &Hdu, k: &str) -> String {
        match key(h, k) {
            Some(Value::String(s)) => s.trim_end().to_string(),
            _ => String::new(),
        }
    }

    fn f32s(bytes: &[u8], h: &Hdu) -> Vec<f32> {
        bytes[h.data_start..h.data_start + h.data_len]
            .chunks_exact(4)
            .map(|b| f32::from_be_bytes(b.try_into().unwrap()))
            .collect()
    }

    /// The small system's run written as telemetry.fits and AOT: the file's structure is what
    /// aotpy requires (shared/AOT.md) and its slopes and commands are telemetry.fits's.
    #[test]
    fn aot_file_has_every_table_resolves_its_references_and_matches_the_telemetry() {
        let (design, _) = crate::simulation::tests::small(2e-6, 0.99);
        let cfg: SystemConfig = design.config.clone();
        let o = Overrides {
            frames: Some(40),
            ..Default::default()
        };
        let plan = Plan::new(cfg, &o, "test").unwrap();
        let dir = tempfile::tempdir().unwrap();
        let (fits_path, aot_path) = (dir.path().join("t.fits"), dir.path().join("a.fits"));
        let rec = Recording {
            fits: Some(&fits_path),
            aot: Some(&aot_path),
            label: "small",
        };
        run(&plan, &design, 1, &AtomicBool::new(false), &rec, &|_| {}).unwrap();
        let mut want = (vec![], vec![], vec![]);
        crate::io::telemetry::read_fits(&fits_path, |r| {
            want.0.extend_from_slice(r.slopes);
            want.1.extend_from_slice(r.tweeter);
            want.2.extend_from_slice(r.woofer);
        })
        .unwrap();
        let names: HashSet<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 2, "spool or temporary files left: {names:?}");

        let bytes = std::fs::read(&aot_path).unwrap();
        assert_eq!(bytes.len() % 2880, 0);
        let hdus = parse_fits(&bytes).unwrap().hdus;
        let primary = &hdus[0];
        assert_eq!(text(primary, "AOT-VERS"), "2.0.0");
        assert_eq!(text(primary, "TIMESYS"), "UTC");
        assert_eq!(text(primary, "AO-MODE"), "SCAO");
        let ext: Vec<String> = hdus[1..].iter().map(|h| text(h, "EXTNAME")).collect();
        let tables = [
            "AOT_TIME",
            "AOT_ATMOSPHERIC_PARAMETERS",
            "AOT_ABERRATIONS",
            "AOT_TELESCOPES",
            "AOT_SOURCES",
            "AOT_DETECTORS",
            "AOT_SCORING_CAMERAS",
            "AOT_WAVEFRONT_SENSORS",
            "AOT_WAVEFRONT_SENSORS_SHACK_HARTMANN",
            "AOT_WAVEFRONT_CORRECTORS",
            "AOT_WAVEFRONT_CORRECTORS_DM",
            "AOT_LOOPS",
            "AOT_LOOPS_CONTROL",
        ];
        assert_eq!(ext[..tables.len()], tables);

        // Every reference resolves: images by EXTNAME, rows by UID; every image is referenced.
        let images: HashSet<&str> = ext[tables.len()..].iter().map(String::as_str).collect();
        let (mut uids, mut refs) = (HashSet::new(), vec![]);
        for h in &hdus[1..=tables.len()] {
            for i in 0..int(h, "TFIELDS") as usize {
                let form = text(h, &format!("TFORM{}", i + 1));
                if form.starts_with('Q') {
                    let ok = (form.starts_with("QD(") || form.starts_with("QE("))
                        && form.ends_with(')')
                        && form[3..form.len() - 1].parse::<usize>().is_ok();
                    assert!(ok, "{}: TFORM {form}", text(h, "EXTNAME"));
                    continue;
                }
                if let BinaryColumnData::Ascii(v) = read_binary_column(&bytes, h, i).unwrap() {
                    let v: Vec<String> = v.iter().map(|s| s.trim_end().to_string()).collect();
                    if text(h, &format!("TTYPE{}", i + 1)) == "UID" {
                        uids.extend(v.iter().cloned());
                    }
                    refs.extend(v);
                }
            }
        }
        let mut referenced = HashSet::new();
        for r in &refs {
            if let Some(name) = r.strip_prefix("INTREF<").and_then(|s| s.strip_suffix('>')) {
                assert!(images.contains(name), "{r} does not resolve");
                referenced.insert(name);
            } else if let Some(uid) = r.strip_prefix("ROWREF<").and_then(|s| s.strip_suffix('>')) {
                assert!(uids.contains(uid), "{r} does not resolve");
            }
        }
        assert_eq!(referenced, images, "images never referenced");

        let image = |name: &str| &hdus[1 + ext.iter().position(|e| e == name).unwrap()];
        let d = design.matrices.dims().unwrap();
        let slopes = image("SLOPES");
        let shape = [1, 2, 3].map(|i| int(slopes, &format!("NAXIS{i}")) as usize);
        assert_eq!(shape, [d.slopes / 2, 2, 40]);
        assert_eq!(text(slopes, "TIME_UID"), format!("ROWREF<{TIME}>"));
        assert_eq!(f32s(&bytes, slopes), want.0);
        assert_eq!(f32s(&bytes, image("TWEETER_COMMANDS")), want.1);
        assert_eq!(f32s(&bytes, image("WOOFER_COMMANDS")), want.2);
        let time = &hdus[1];
        match read_binary_column_vla(&bytes, time, 2).unwrap() {
            BinaryColumnData::VarDouble(v) => {
                assert_eq!(v, [(0..40).map(f64::from).collect::<Vec<_>>()])
            }
            other => panic!("FRAME_NUMBERS: {other:?}"),
        }
        // The woofer loop's control matrix is −A_w M_w C_wt H_t†, its filter g_w / (1 − γ_w z⁻¹).
        let m = &design.matrices;
        let r = &m.a_w * &m.m_w * &m.c_wt * &m.recon;
        let cm = f32s(&bytes, image("WOOFER_CONTROL_MATRIX"));
        let scale = r.norm_max();
        for i in 0..d.woofer_actuators {
            for j in 0..d.slopes {
                let got = f64::from(cm[i * d.slopes + j]);
                assert!((got + r[(i, j)]).abs() <= 1e-6 * scale, "({i}, {j})");
            }
        }
    }

    #[test]
    fn aot_refuses_several_strategies() {
        let (design, _) = crate::simulation::tests::small(2e-6, 0.99);
        let o = Overrides {
            frames: Some(5),
            strategy: Some("all".into()),
            ..Default::default()
        };
        let plan = Plan::new(design.config.clone(), &o, "test").unwrap();
        let rec = Recording {
            aot: Some(Path::new("x.fits")),
            ..Default::default()
        };
        let e = run(&plan, &design, 1, &AtomicBool::new(false), &rec, &|_| {}).unwrap_err();
        assert!(e.to_string().contains("one strategy"), "{e}");
    }

    #[test]
    fn iso_dates_are_civil_utc() {
        assert_eq!(iso_utc(0.0), "1970-01-01T00:00:00.000000");
        assert_eq!(iso_utc(951_782_400.5), "2000-02-29T00:00:00.500000");
        assert_eq!(iso_utc(1_798_761_599.0), "2026-12-31T23:59:59.000000");
    }
}
