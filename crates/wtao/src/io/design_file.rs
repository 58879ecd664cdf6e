//! The design file (`wtao design --out`): the one module that writes it and reads it back.
//!
//! A design file is a FITS file ([`crate::io::fits`]: an empty primary HDU with the header keys,
//! then one named f64 image HDU per array, in numpy order). Its HDUs, with the paper's shapes (n_s
//! slopes, n_t / n_w tweeter / woofer modes, n_at / n_aw actuators, N pupil grid, n_sub lenslets
//! across, n_v valid subapertures):
//!
//! | HDU | shape | what | unit |
//! | --- | --- | --- | --- |
//! | `H_T`, `H_W` | n_s × n_t, n_s × n_w | interaction matrices (slopes per unit mode coefficient) | rad/m |
//! | `A_T`, `A_W` | n_at × n_t, n_aw × n_w | mode-to-actuator matrices (eq. A) | m/m |
//! | `M_T`, `M_W` | n_t × n_t, n_w × n_w | inverse mode Gram matrices (eq. M) | 1/m² |
//! | `C_WT` | n_w × n_t | woofer-tweeter mode cross products (eq. C) | m² |
//! | `RECON` | n_t × n_s | the reconstructor H_t† (eq. H) | m/rad |
//! | `PUPIL` | N × N | pupil weights (1 inside, 0 outside) | 1 |
//! | `ACTMAP_T`, `ACTMAP_W` | side × side | actuator index at each lattice site, −1 where none | |
//! | `INFL_T`, `INFL_W` | n_at × N × N, n_aw × N × N | influence functions on the pupil grid (when small enough) | m/m |
//! | `WFS_SUBAPS` | n_sub × n_sub | valid-subaperture index at each lenslet, −1 where none; keys `NPIXSUB`, `CENTROID`, `CENTPAR` | |
//! | `WFS_CALIB` | n_v × 2 × 2 | per valid subaperture, slopes (x, y) = M (centroid x, y in pixels) | rad/pixel |
//! | `GAIN_MODES_T`, `GAIN_MODES_W` | n_t, n_w | per-mode gains the law runs in place of `GAIN`, `GAIN_W` ([`ModalGains`]), when the design has them | |
//!
//! The primary header carries the loop parameters `ALPHA`, `BETA`, `GAMMA`, `GAIN`, `GAMMA_W`,
//! `GAIN_W`, `DELAY`, `RATE` ([`control_keys`]), the strokes `STROKE_T`, `STROKE_W` (surface m, ±),
//! `DIAMETER` and `NSLOPES`; `wtao identify --apply` adds `ID_BETA`, `ID_DELAY`, `ID_G0`.
//!
//! [`write`] writes a design from its parts ([`DesignParts`]); [`read_control`] reads back what a
//! controller needs, [`read_camera`] the camera's tables, [`read_modal_gains`] the per-mode
//! gains of any file that has them, [`write_retuned`] copies a file with new gains. Every reader refuses a missing, truncated or unreadable file, a missing HDU or key, and
//! HDUs whose shapes disagree ([`check_shapes`]), naming the HDUs and their shapes.

use std::collections::HashMap;
use std::path::Path;

use crate::control::law::{Gains, Matrices, ModalGains};
use crate::control::stability::LoopParams;
use crate::io::fits::{self, Contents, Hdu, Image, Key, KeyValue};
use crate::optics::mirror::ActuatorGrid;
use crate::sensing::diffractive::{Centroid, MAX_PIXELS_PER_SUBAPERTURE};
use crate::{Error, Result};

/// The HDUs every design file has (the influence cubes only when small enough: see
/// [`crate::design::MAX_INFLUENCE_CUBE`]).
pub const DESIGN_HDUS: [&str; 11] = [
    "H_T", "H_W", "A_T", "A_W", "M_T", "M_W", "C_WT", "RECON", "INFL_T", "INFL_W", "PUPIL",
];

/// The HDUs the real-time controller reads (its influence cubes are not read).
pub const CONTROLLER_HDUS: [&str; 8] = ["A_T", "A_W", "H_T", "H_W", "RECON", "M_T", "M_W", "C_WT"];

/// The paper's shape of each design HDU, as dimension symbols.
const SHAPES: [(&str, &[&str]); 11] = [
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

/// The loop parameters as primary-header keys: `ALPHA`, `BETA`, `GAMMA`, `GAIN`, `GAMMA_W`,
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

/// Checks that the design HDUs present have the paper's shapes and agree with one another (e.g.
/// `C_WT` is n_w × n_t where `H_W` gives n_w and `H_T` gives n_t); the error names both HDUs and
/// their shapes.
pub fn check_shapes(c: &Contents) -> Result<()> {
    let mut dims: HashMap<&str, (usize, &Image)> = HashMap::new();
    for (name, symbols) in SHAPES {
        let Some(img) = c.images.iter().find(|i| i.name.eq_ignore_ascii_case(name)) else {
            continue;
        };
        if img.shape.len() != symbols.len() {
            return Err(Error::shape(
                format!("{}: HDU {name}", c.path.display()),
                format!("{} axes ({})", symbols.len(), symbols.join(" × ")),
                fits::shape_str(&img.shape),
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
                            fits::shape_str(&other.shape)
                        ),
                        format!("{n} ({name} is {})", fits::shape_str(&img.shape)),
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

/// Reads a whole design file, requires the HDUs in `required` (e.g. [`DESIGN_HDUS`]) and checks
/// the shapes of all design HDUs present ([`check_shapes`]).
pub fn read(path: &Path, required: &[&str]) -> Result<Contents> {
    let c = fits::read(path)?;
    for name in required {
        c.image(name)?;
    }
    check_shapes(&c)?;
    Ok(c)
}

/// Reads only the HDUs in `names` (and the primary keys), leaving the influence cubes unread unless
/// named, and checks their shapes ([`check_shapes`]).
pub fn read_hdus(path: &Path, names: &[&str]) -> Result<Contents> {
    let c = fits::read_hdus(path, names)?;
    check_shapes(&c)?;
    Ok(c)
}

/// A mirror's part of a design: its actuator map, its stroke and (when written) its influence cube.
#[derive(Clone, Copy, Debug)]
pub struct MirrorPart<'a> {
    /// The actuators on their lattice (`ACTMAP_T`/`ACTMAP_W`).
    pub grid: &'a ActuatorGrid,
    /// The stroke the controller clips to (surface m, ±): the smallest actuator's.
    pub stroke_m: f64,
    /// Influence functions, n_act × N × N (actuator, y, x), or `None` when too large to write.
    pub influence: Option<&'a [f64]>,
}

/// The Shack-Hartmann camera's tables: what a live loop needs to turn frames into slopes.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraTables {
    /// Lenslets across n_sub.
    pub lenslets: usize,
    /// Pixels per lenslet side.
    pub pixels: usize,
    /// The centroid estimator.
    pub centroid: Centroid,
    /// Lenslet index (row-major, y outer) of each valid subaperture, in slope order.
    pub valid: Vec<usize>,
    /// Per valid subaperture: slopes (x, y) = M (centroid x, y in pixels).
    pub calibration: Vec<[[f64; 2]; 2]>,
}

/// Everything [`write`] writes.
#[derive(Clone, Copy, Debug)]
pub struct DesignParts<'a> {
    /// The loop parameters (header keys).
    pub params: &'a LoopParams,
    /// The controller's matrices.
    pub matrices: &'a Matrices,
    /// Pupil grid points per side N.
    pub grid: usize,
    /// The pupil mask on the N × N grid, row-major.
    pub pupil: &'a [bool],
    /// Telescope diameter (m).
    pub diameter_m: f64,
    /// The tweeter.
    pub tweeter: MirrorPart<'a>,
    /// The woofer.
    pub woofer: MirrorPart<'a>,
    /// The camera's tables, when the system has a camera.
    pub camera: Option<&'a CameraTables>,
    /// Per-mode gains, when the design runs them.
    pub modal_gains: Option<&'a ModalGains>,
}

/// Writes the design file (atomically, as every [`fits::write`]).
pub fn write(path: &Path, d: &DesignParts<'_>) -> Result<()> {
    let m = d.matrices;
    let n = d.grid;
    let mask: Vec<f64> = d.pupil.iter().map(|&b| f64::from(u8::from(b))).collect();
    let mut hdus = vec![
        Hdu::matrix("H_T", m.h_t.as_ref(), "rad/m")
            .comment("slopes x tweeter modes: slope (rad) per unit mode coefficient (m RMS OPD)"),
        Hdu::matrix("H_W", m.h_w.as_ref(), "rad/m").comment("slopes x woofer modes"),
        Hdu::matrix("A_T", m.a_t.as_ref(), "m/m")
            .comment("tweeter actuators x modes: surface command per unit mode coefficient"),
        Hdu::matrix("A_W", m.a_w.as_ref(), "m/m").comment("woofer actuators x modes"),
        Hdu::matrix("M_T", m.m_t.as_ref(), "").comment("[int b_ti b_tj]^-1 over the pupil (eq. M)"),
        Hdu::matrix("M_W", m.m_w.as_ref(), "").comment("[int b_wi b_wj]^-1 (eq. M)"),
        Hdu::matrix("C_WT", m.c_wt.as_ref(), "")
            .comment("woofer modes x tweeter modes, [int b_wi b_tj] (eq. C)"),
        Hdu::matrix("RECON", m.recon.as_ref(), "m/rad")
            .comment("H_t dagger: tweeter modes x slopes (eq. H)"),
        Hdu::array("PUPIL", &[n, n], &mask, "")?.comment("pupil mask, 1 = illuminated"),
    ];
    let camera = d.camera.map(camera_arrays);
    if let (Some(c), Some((subaps, calib))) = (d.camera, &camera) {
        hdus.extend([
            Hdu::array("WFS_SUBAPS", &[c.lenslets, c.lenslets], subaps, "")?
                .comment("valid subaperture index at each lenslet (y, x), -1 where none")
                .key(Key::int(
                    "NPIXSUB",
                    c.pixels as i64,
                    "camera pixels per subaperture side",
                ))
                .key(Key::str(
                    "CENTROID",
                    centroid_name(c.centroid),
                    "cog, thresholded or weighted",
                ))
                .key(Key::float(
                    "CENTPAR",
                    centroid_parameter(c.centroid),
                    "threshold fraction or weight FWHM (pixels)",
                )),
            Hdu::array("WFS_CALIB", &[c.valid.len(), 2, 2], calib, "rad/pixel")?
                .comment("per valid subaperture: slopes (x, y) = M (centroid x, y in pixels)"),
        ]);
    }
    let maps: Vec<(&str, usize, Vec<f64>)> = [("ACTMAP_T", d.tweeter), ("ACTMAP_W", d.woofer)]
        .into_iter()
        .map(|(name, p)| {
            let sites = p.grid.sites.iter().map(|&k| f64::from(k)).collect();
            (name, p.grid.side, sites)
        })
        .collect();
    for (name, side, sites) in &maps {
        hdus.push(
            Hdu::array(name, &[*side, *side], sites, "")?.comment(
                "actuator at each lattice site (y, x), -1 where none: the 2-D command map",
            ),
        );
    }
    for (name, p, n_act) in [
        ("INFL_T", d.tweeter, m.a_t.nrows()),
        ("INFL_W", d.woofer, m.a_w.nrows()),
    ] {
        if let Some(data) = p.influence {
            hdus.push(
                Hdu::array(name, &[n_act, n, n], data, "m/m")?
                    .comment("surface per unit command (actuator, y, x)"),
            );
        }
    }
    if let Some(g) = d.modal_gains {
        hdus.extend(modal_gain_hdus(g)?);
    }
    let mut keys = control_keys(d.params);
    keys.extend([
        Key::float("DIAMETER", d.diameter_m, "telescope diameter (m)"),
        Key::int(
            "NSLOPES",
            m.recon.ncols() as i64,
            "number of slopes (x then y)",
        ),
        Key::float(
            "STROKE_T",
            d.tweeter.stroke_m,
            "[m] tweeter stroke, surface, +/- (smallest actuator's)",
        ),
        Key::float(
            "STROKE_W",
            d.woofer.stroke_m,
            "[m] woofer stroke, surface, +/- (smallest actuator's)",
        ),
    ]);
    fits::write(path, &keys, &hdus)
}

/// The HDUs of per-mode gains.
fn modal_gain_hdus(g: &ModalGains) -> Result<[Hdu<'_>; 2]> {
    Ok([
        Hdu::array("GAIN_MODES_T", &[g.tweeter.len()], &g.tweeter, "")?
            .comment("loop gain per tweeter mode, in place of GAIN (wtao's per-mode law)"),
        Hdu::array("GAIN_MODES_W", &[g.woofer.len()], &g.woofer, "")?
            .comment("loop gain per woofer mode, in place of GAIN_W"),
    ])
}

/// The per-mode gains of `path` (`GAIN_MODES_T` and `GAIN_MODES_W`), `None` if it has neither;
/// refused if it has one only or they are not 1-D.
pub fn read_modal_gains(path: &Path) -> Result<Option<ModalGains>> {
    let shapes = fits::image_shapes(path)?;
    let has = |name: &str| shapes.iter().any(|(n, _)| n.eq_ignore_ascii_case(name));
    match (has("GAIN_MODES_T"), has("GAIN_MODES_W")) {
        (false, false) => return Ok(None),
        (true, true) => {}
        (t, _) => {
            let missing = if t { "GAIN_MODES_W" } else { "GAIN_MODES_T" };
            return Err(fits_err(
                path,
                missing,
                "per-mode gains need both GAIN_MODES_T and GAIN_MODES_W",
            ));
        }
    }
    let c = fits::read_hdus(path, &["GAIN_MODES_T", "GAIN_MODES_W"])?;
    let vector = |name: &str| -> Result<Vec<f64>> {
        let img = c.image(name)?;
        if img.shape.len() != 1 {
            return Err(fits_err(
                path,
                name,
                format!("a 1-D array of gains, not {}", fits::shape_str(&img.shape)),
            ));
        }
        Ok(img.data.clone())
    };
    Ok(Some(ModalGains {
        tweeter: vector("GAIN_MODES_T")?,
        woofer: vector("GAIN_MODES_W")?,
    }))
}

/// `WFS_SUBAPS` (the valid index at each lenslet, −1 elsewhere) and `WFS_CALIB` (n_v × 2 × 2,
/// row-major) of a camera.
fn camera_arrays(c: &CameraTables) -> (Vec<f64>, Vec<f64>) {
    let mut subaps = vec![-1.0; c.lenslets * c.lenslets];
    for (j, &k) in c.valid.iter().enumerate() {
        subaps[k] = j as f64;
    }
    let calib = c.calibration.iter().flatten().flatten().copied().collect();
    (subaps, calib)
}

fn centroid_name(c: Centroid) -> &'static str {
    match c {
        Centroid::CenterOfGravity => "cog",
        Centroid::Thresholded { .. } => "thresholded",
        Centroid::Weighted { .. } => "weighted",
    }
}

fn centroid_parameter(c: Centroid) -> f64 {
    match c {
        Centroid::CenterOfGravity => 0.0,
        Centroid::Thresholded { fraction } => fraction,
        Centroid::Weighted { fwhm_pixels } => fwhm_pixels,
    }
}

/// What a controller reads from a design file: the matrices of [`CONTROLLER_HDUS`], the loop
/// parameters, and the strokes and actuator maps where the file has them.
#[derive(Clone, Debug)]
pub struct ControlPart {
    /// The controller's matrices.
    pub matrices: Matrices,
    /// Gains and leaks of the law (`ALPHA`, `GAMMA`, `GAIN`, `GAMMA_W`, `GAIN_W`).
    pub gains: Gains,
    /// The woofer lag β (`BETA`).
    pub beta: f64,
    /// Extra frames of delay (`DELAY`).
    pub delay: usize,
    /// Frame rate (Hz), if the header has `RATE`.
    pub rate_hz: Option<f64>,
    /// Tweeter and woofer strokes (surface m, ±), if the header has both `STROKE_T` and `STROKE_W`.
    pub strokes_m: Option<[f64; 2]>,
    /// The mirrors' actuator lattices (`ACTMAP_T`, `ACTMAP_W`), if the file has them.
    pub grids: Option<[ActuatorGrid; 2]>,
    /// Per-mode gains (`GAIN_MODES_T`, `GAIN_MODES_W`), if the file has them: checked against
    /// the matrices' mode counts and the gains' range.
    pub modal_gains: Option<ModalGains>,
}

/// Reads the controller's part of `path`; refuses (naming the HDU or key) what
/// [the module](self) says, gains, β and delay out of range, and strokes that are not strokes.
pub fn read_control(path: &Path) -> Result<ControlPart> {
    let c = read_hdus(path, &CONTROLLER_HDUS)?;
    let m = |name: &str| c.matrix(name);
    let matrices = Matrices {
        a_t: m("A_T")?,
        a_w: m("A_W")?,
        h_t: m("H_T")?,
        h_w: m("H_W")?,
        recon: m("RECON")?,
        m_t: m("M_T")?,
        m_w: m("M_W")?,
        c_wt: m("C_WT")?,
    };
    // read_hdus has checked every HDU's shape against the others (naming both); the law's own
    // check cannot fail after it, but costs nothing.
    let dims = matrices.dims()?;
    let header = |e: Error| fits_err(path, "PRIMARY", e.to_string());
    let key = |name: &str| c.key_f64(name);
    let gains = Gains {
        alpha: key("ALPHA")?,
        gamma_tweeter: key("GAMMA")?,
        gamma_woofer: key("GAMMA_W")?,
        gain_tweeter: key("GAIN")?,
        gain_woofer: key("GAIN_W")?,
    };
    gains.validate().map_err(header)?;
    let beta = key("BETA")?;
    crate::control::ranges::BETA
        .check("BETA", beta)
        .map_err(header)?;
    let delay = c.key_i64("DELAY")?;
    if delay < 0 {
        return Err(header(Error::invalid(
            "DELAY",
            delay,
            "must be an integer in [0, 64]",
        )));
    }
    crate::control::ranges::check_delay("DELAY", delay as usize).map_err(header)?;
    let strokes_m = match (stroke(&c, "STROKE_T")?, stroke(&c, "STROKE_W")?) {
        (Some(tweeter), Some(woofer)) => Some([tweeter, woofer]),
        (None, None) => None,
        (t, _) => {
            return Err(header(Error::invalid(
                if t.is_some() { "STROKE_W" } else { "STROKE_T" },
                "(absent)",
                "the file gives one mirror's stroke: give both STROKE_T and STROKE_W",
            )));
        }
    };
    let modal_gains = read_modal_gains(path)?;
    if let Some(g) = &modal_gains {
        g.validate(dims)
            .map_err(|e| fits_err(path, "GAIN_MODES_T", e.to_string()))?;
    }
    Ok(ControlPart {
        modal_gains,
        matrices,
        gains,
        beta,
        delay: delay as usize,
        rate_hz: c.key_f64("RATE").ok(),
        strokes_m,
        grids: read_grids(path, [dims.tweeter_actuators, dims.woofer_actuators])?,
    })
}

/// A stroke key: absent is `None`; present, it must be > 0 and finite in f32.
fn stroke(c: &Contents, k: &str) -> Result<Option<f64>> {
    if c.primary
        .iter()
        .all(|key| !key.name.eq_ignore_ascii_case(k))
    {
        return Ok(None);
    }
    let x = c.key_f64(k)?;
    if x > 0.0 && (x as f32).is_finite() {
        Ok(Some(x))
    } else {
        Err(fits_err(
            &c.path,
            "PRIMARY",
            Error::invalid(k, x, "must be a stroke > 0 (surface m, ±)").to_string(),
        ))
    }
}

/// `ACTMAP_T` and `ACTMAP_W` for mirrors of `actuators` actuators, or `None` if the file lacks them.
fn read_grids(path: &Path, actuators: [usize; 2]) -> Result<Option<[ActuatorGrid; 2]>> {
    let Ok(maps) = read_hdus(path, &["ACTMAP_T", "ACTMAP_W"]) else {
        return Ok(None);
    };
    let grid = |name: &str, actuators: usize| -> Result<ActuatorGrid> {
        let image = maps.image(name)?;
        let side = image.shape.first().copied().unwrap_or(0);
        let sites = image.data.iter().map(|&v| v as i32).collect();
        ActuatorGrid::from_sites(side, sites, actuators, name)
            .map_err(|e| fits_err(path, name, e.to_string()))
    };
    Ok(Some([
        grid("ACTMAP_T", actuators[0])?,
        grid("ACTMAP_W", actuators[1])?,
    ]))
}

/// The camera's tables (`WFS_SUBAPS` with its keys `NPIXSUB`, `CENTROID`, `CENTPAR`, and
/// `WFS_CALIB`); refused, naming the HDU, if the file lacks them or they do not describe one camera.
pub fn read_camera(path: &Path) -> Result<CameraTables> {
    let c = read_hdus(path, &["WFS_SUBAPS", "WFS_CALIB"])?;
    let bad = |hdu: &str, problem: String| fits_err(path, hdu, problem);
    let subaps = c.image("WFS_SUBAPS")?;
    let key = |name: &str| {
        subaps
            .keys
            .iter()
            .find(|k| k.name == name)
            .map(|k| k.value.clone())
            .ok_or_else(|| bad("WFS_SUBAPS", format!("no key {name}")))
    };
    let number = |name: &str| -> Result<f64> {
        match key(name)? {
            KeyValue::Float(v) => Ok(v),
            KeyValue::Int(v) => Ok(v as f64),
            other => Err(bad(
                "WFS_SUBAPS",
                format!("{name} = {other:?} is not a number"),
            )),
        }
    };
    let pixels = number("NPIXSUB")? as usize;
    let parameter = number("CENTPAR")?;
    let centroid = match key("CENTROID")? {
        KeyValue::Str(s) if s == "cog" => Centroid::CenterOfGravity,
        KeyValue::Str(s) if s == "thresholded" => Centroid::Thresholded {
            fraction: parameter,
        },
        KeyValue::Str(s) if s == "weighted" => Centroid::Weighted {
            fwhm_pixels: parameter,
        },
        other => {
            return Err(bad(
                "WFS_SUBAPS",
                format!("CENTROID = {other:?}: must be cog, thresholded or weighted"),
            ));
        }
    };
    let lenslets = subaps.shape.first().copied().unwrap_or(0);
    let mut valid: Vec<(usize, usize)> = subaps
        .data
        .iter()
        .enumerate()
        .filter(|(_, v)| **v >= 0.0)
        .map(|(k, &v)| (v as usize, k))
        .collect();
    valid.sort();
    let calib = c.image("WFS_CALIB")?;
    if subaps.shape != [lenslets, lenslets]
        || !(1..=MAX_PIXELS_PER_SUBAPERTURE).contains(&pixels)
        || valid.iter().enumerate().any(|(j, &(v, _))| v != j)
        || calib.shape != [valid.len(), 2, 2]
    {
        return Err(bad(
            "WFS_CALIB",
            format!(
                "WFS_SUBAPS {:?} (NPIXSUB {pixels}) and WFS_CALIB {:?} do not describe one \
                 camera: each valid subaperture numbered once, one 2x2 matrix each",
                subaps.shape, calib.shape
            ),
        ));
    }
    Ok(CameraTables {
        lenslets,
        pixels,
        centroid,
        valid: valid.into_iter().map(|(_, k)| k).collect(),
        calibration: calib
            .data
            .chunks_exact(4)
            .map(|m| [[m[0], m[1]], [m[2], m[3]]])
            .collect(),
    })
}

/// What `wtao identify --apply` changes in a design file.
#[derive(Clone, Debug)]
pub struct Retune<'a> {
    /// The new gains (`GAIN`, `GAIN_W`; the leaks and α are kept).
    pub gains: Gains,
    /// The woofer lag identified from telemetry (`ID_BETA`).
    pub identified_beta: f64,
    /// The pure delay identified, frames (`ID_DELAY`).
    pub identified_delay: f64,
    /// The tweeter gain before (`ID_G0`).
    pub gain_before: f64,
    /// The per-mode gains the law is to run (`GAIN_MODES_T`, `GAIN_MODES_W`), or `None` for the
    /// scalar gains alone (any per-mode gains of `src` are then dropped).
    pub modal_gains: Option<&'a ModalGains>,
}

/// Copies the design file `src` to `out` with the gains and notes of `r`: every other key and HDU
/// kept as it was.
pub fn write_retuned(src: &Path, out: &Path, r: &Retune<'_>) -> Result<()> {
    let contents = fits::read(src)?;
    check_shapes(&contents)?;
    let mut keys: Vec<Key> = contents
        .primary
        .iter()
        .filter(|k| !matches!(k.name.as_str(), "ORIGIN" | "GAIN" | "GAIN_W"))
        .cloned()
        .collect();
    keys.extend([
        Key::float(
            "GAIN",
            r.gains.gain_tweeter,
            "tweeter loop gain g (wtao identify)",
        ),
        Key::float(
            "GAIN_W",
            r.gains.gain_woofer,
            "woofer loop gain (wtao identify)",
        ),
        Key::float(
            "ID_BETA",
            r.identified_beta,
            "woofer lag identified from telemetry",
        ),
        Key::float(
            "ID_DELAY",
            r.identified_delay,
            "pure delay identified, frames",
        ),
        Key::float("ID_G0", r.gain_before, "tweeter gain before wtao identify"),
    ]);
    // MODAL_GAINS: the per-mode optima's reference HDU of earlier versions.
    let replaced = ["MODAL_GAINS", "GAIN_MODES_T", "GAIN_MODES_W"];
    let mut hdus: Vec<Hdu<'_>> = contents
        .images
        .iter()
        .filter(|i| !replaced.iter().any(|n| i.name.eq_ignore_ascii_case(n)))
        .map(Hdu::from_image)
        .collect::<Result<_>>()?;
    if let Some(g) = r.modal_gains {
        hdus.extend(modal_gain_hdus(g)?);
    }
    fits::write(out, &keys, &hdus)
}

/// Writes a design file of the given HDUs with the loop parameters of `params` and `extra_keys`:
/// for tests that need a design file this module would not write (a missing or broken HDU).
#[cfg(test)]
pub(crate) fn write_hdus(
    path: &Path,
    params: &LoopParams,
    extra_keys: &[Key],
    hdus: &[Hdu<'_>],
) -> Result<()> {
    let mut keys = control_keys(params);
    keys.extend_from_slice(extra_keys);
    fits::write(path, &keys, hdus)
}

fn fits_err(path: &Path, hdu: &str, problem: impl Into<String>) -> Error {
    Error::Fits {
        path: path.to_path_buf(),
        hdu: hdu.into(),
        problem: problem.into(),
    }
}

#[cfg(test)]
mod tests;
