//! The system description: one TOML file (or built-in preset) describes a whole woofer-tweeter AO system.
//!
//! The schema mirrors the design pipeline of Gavel & Norton (2014): telescope and pupil sampling, the two
//! deformable mirrors (layout, influence functions, stroke, the woofer's lag `β = exp(−T/τ)` of eq.
//! wooferLag), the mode spaces of each mirror, the Shack-Hartmann sensor and its calibration, the
//! reconstructor of eq. H (`H† = (Q + HᵀPH)⁻¹HᵀP`), the controller gains of the stability section, and the
//! atmosphere for simulation.
//!
//! Units are SI throughout and every dimensional key carries its unit in its name (`_m`, `_s`, `_hz`,
//! `_deg`, `_rad`, `_mps`). Mirror strokes are surface metres (±, from the flat), as commanded.
//!
//! Every key is checked on load. A bad, missing or unknown key gives [`Error::Config`] naming the file, the
//! dotted key, the value and what is allowed; sizes that do not fit together (a mirror that does not cover
//! the pupil, a woofer with more modes than actuators, ...) are refused with the numbers.
//!
//! ```
//! use wtao::config::SystemConfig;
//!
//! let text = r#"
//! [telescope]
//! diameter_m = 3.0
//! obstruction_m = 0.8
//! [pupil]
//! grid = 64
//! [tweeter]
//! layout = "square"
//! actuators_across = 17
//! pitch_m = 0.1875
//! stroke_m = 1.75e-6
//! influence = { kind = "gaussian", coupling = 0.15 }
//! [woofer]
//! layout = "square"
//! actuators_across = 5
//! pitch_m = 0.75
//! stroke_m = 1.0e-5
//! time_constant_s = 0.005
//! influence = { kind = "gaussian", coupling = 0.25 }
//! [sensor]
//! subapertures_across = 16
//! [control]
//! gamma = 0.99
//! gain = 0.4
//! rate_hz = 1000.0
//! "#;
//! let cfg = SystemConfig::from_toml_str(text, "example.toml").unwrap();
//! let p = cfg.control_params();
//! assert!((p.beta - (-0.2f64).exp()).abs() < 1e-12); // β = exp(−T/τ), T = 1 ms, τ = 5 ms
//! assert_eq!(p.gains.alpha, p.beta); // α defaults to β, as the paper suggests
//! assert_eq!(cfg.woofer.actuator_count(), 25);
//! ```

pub mod presets;

use std::ops::Range;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use toml::de::{DeTable, DeValue};

use crate::atmosphere::AtmosphereConfig;
use crate::control::config::ControlConfig;
use crate::control::stability::LoopParams;
use crate::modes::ModesConfig;
use crate::optics::mirror::{InfluenceConfig, MirrorConfig};
use crate::optics::pupil::{PupilConfig, TelescopeConfig};
use crate::sensing::calibration::CalibrationConfig;
use crate::sensing::reconstructor::ReconstructorConfig;
use crate::sensing::shack_hartmann::SensorConfig;
use crate::{Error, Result};

/// A whole system: telescope, pupil sampling, the two mirrors, mode spaces, sensor, reconstructor, control
/// and (optionally) the atmosphere.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SystemConfig {
    /// One line saying what this system is (shown by `wtao presets`). Default: empty.
    #[serde(default)]
    pub description: String,
    /// The telescope aperture.
    pub telescope: TelescopeConfig,
    /// How finely the pupil is sampled.
    pub pupil: PupilConfig,
    /// The high-order, small-stroke mirror (MEMS in ShaneAO).
    pub tweeter: MirrorConfig,
    /// The low-order, large-stroke, slow mirror (ALPAO in ShaneAO).
    pub woofer: MirrorConfig,
    /// The mode spaces of the two mirrors. Default: natural modes on both, see [`ModesConfig`].
    #[serde(default)]
    pub modes: ModesConfig,
    /// The Shack-Hartmann wavefront sensor and its calibration.
    pub sensor: SensorConfig,
    /// The reconstructor `H†` of eq. H. Default: least squares, no penalties.
    #[serde(default)]
    pub reconstructor: ReconstructorConfig,
    /// The controller's filter, leak and gain.
    pub control: ControlConfig,
    /// The turbulence (needed by KL modes, the MAP reconstructor and simulations). Default: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub atmosphere: Option<AtmosphereConfig>,
    /// How `wtao simulate` runs the closed loop. Default: see [`SimulationConfig`].
    #[serde(default)]
    pub simulation: SimulationConfig,
}

/// `[simulation]`: the closed-loop run of `wtao simulate` (each can be overridden by a flag).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimulationConfig {
    /// Frames to run (1 to 10⁷). Default 5000.
    #[serde(default = "default_frames")]
    pub frames: usize,
    /// Frames left out of the statistics while the loop closes (< frames). Default 200.
    #[serde(default = "default_settle")]
    pub settle_frames: usize,
    /// `"woofer-tweeter"`, `"tweeter-only"`, `"naive-split"`, `"static-split"` or `"open-loop"`.
    /// Default `"woofer-tweeter"`.
    #[serde(default = "default_strategy")]
    pub strategy: String,
    /// Wavelength of the science image (Strehl, PSF), m, in (0, 10⁻⁴]. Default 1.65e-6 (H band).
    #[serde(default = "default_science")]
    pub science_wavelength_m: f64,
    /// Add every n-th settled frame to the long-exposure PSF (≥ 1). Default 5.
    #[serde(default = "default_psf_every")]
    pub psf_every: usize,
    /// Seed of the slope noise. Default 1.
    #[serde(default = "one")]
    pub seed: u64,
}

impl Default for SimulationConfig {
    fn default() -> Self {
        SimulationConfig {
            frames: default_frames(),
            settle_frames: default_settle(),
            strategy: default_strategy(),
            science_wavelength_m: default_science(),
            psf_every: default_psf_every(),
            seed: 1,
        }
    }
}

fn default_frames() -> usize {
    5000
}

fn default_settle() -> usize {
    200
}

fn default_strategy() -> String {
    "woofer-tweeter".into()
}

fn default_science() -> f64 {
    1.65e-6
}

fn default_psf_every() -> usize {
    5
}

fn one() -> u64 {
    1
}

/// The strategies `[simulation].strategy` and `--strategy` accept.
pub const STRATEGIES: [&str; 5] = [
    "woofer-tweeter",
    "tweeter-only",
    "naive-split",
    "static-split",
    "open-loop",
];

impl SystemConfig {
    /// Parses and validates a TOML system description. `source_name` (a file name or preset name) is
    /// used in error messages; relative FITS paths are taken from the working folder.
    pub fn from_toml_str(text: &str, source_name: &str) -> Result<Self> {
        Self::parse(text, source_name, None)
    }

    /// Reads, parses and validates a TOML file. Relative FITS paths in it are taken from its folder.
    pub fn load(path: &Path) -> Result<Self> {
        let text = read_text(path, "config")?;
        let base = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        Self::parse(&text, &path.display().to_string(), Some(&base))
    }

    /// The configuration as TOML (every default written out except unset optional keys); parsing it back
    /// gives an equal configuration.
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string(self)
            .map_err(|e| Error::invalid("configuration", "(serialisation)", e.to_string()))
    }

    fn parse(text: &str, file: &str, base: Option<&Path>) -> Result<Self> {
        let mut cfg: SystemConfig = toml::from_str(text).map_err(|e| toml_error(text, file, &e))?;
        if let Some(base) = base {
            cfg.rebase_paths(base);
        }
        cfg.validate(file)?;
        Ok(cfg)
    }

    fn rebase_paths(&mut self, base: &Path) {
        let rebase = |path: &mut PathBuf| {
            if path.is_relative() {
                *path = base.join(&*path);
            }
        };
        for m in [&mut self.tweeter, &mut self.woofer] {
            if let InfluenceConfig::Measured { file } = &mut m.influence {
                rebase(file);
            }
        }
        if let CalibrationConfig::Measured { file } = &mut self.sensor.calibration {
            rebase(file);
        }
        if let Some(file) = &mut self.control.modal_gains {
            rebase(file);
        }
    }

    /// Checks every key and every size relation; `file` names the source in errors. Called by the loaders.
    pub fn validate(&self, file: &str) -> Result<()> {
        let v = Check { file };
        self.telescope.validate(&v)?;
        self.pupil.validate(&v)?;
        let (d, grid) = (self.telescope.diameter_m, self.pupil.grid);
        self.tweeter.validate(&v, "tweeter", d, grid)?;
        self.woofer.validate(&v, "woofer", d, grid)?;
        let s = &self.sensor;
        s.validate(&v, grid)?;
        s.calibration.validate(
            &v,
            [self.tweeter.stroke_m, self.woofer.stroke_m],
            [self.modes.tweeter.count, self.modes.woofer.count],
        )?;
        self.modes.validate(
            &v,
            [self.tweeter.actuator_count(), self.woofer.actuator_count()],
            s.subapertures_across,
            self.atmosphere.is_some(),
        )?;
        self.reconstructor
            .validate(&v, self.atmosphere.is_some(), s.slope_noise_rad)?;
        self.control.validate(&v)?;
        if let Some(l) = &s.lenslets {
            l.validate(&v)?;
        }
        let sim = &self.simulation;
        v.int_range("simulation.frames", sim.frames, 1, 10_000_000)?;
        if sim.settle_frames >= sim.frames {
            return Err(v.err(
                "simulation.settle_frames",
                sim.settle_frames,
                format!("must be smaller than simulation.frames = {}", sim.frames),
            ));
        }
        if !STRATEGIES.contains(&sim.strategy.as_str()) {
            return Err(v.err(
                "simulation.strategy",
                format!("\"{}\"", sim.strategy),
                format!("must be one of {}", STRATEGIES.join(", ")),
            ));
        }
        if !(sim.science_wavelength_m > 0.0 && sim.science_wavelength_m <= 1e-4) {
            return Err(v.err(
                "simulation.science_wavelength_m",
                sim.science_wavelength_m,
                "must be in (0, 1e-4] metres",
            ));
        }
        v.int_range("simulation.psf_every", sim.psf_every, 1, 1_000_000)?;
        if let Some(a) = &self.atmosphere {
            a.validate(&v)?;
        }
        Ok(())
    }

    /// The loop parameters with defaults resolved ([`ControlConfig::loop_params`] with the woofer's
    /// time constant): β = exp(−T/τ_woofer) unless given, α = β unless given, woofer leak and gain =
    /// the tweeter's unless given.
    pub fn control_params(&self) -> LoopParams {
        self.control.loop_params(self.woofer.time_constant_s)
    }

    /// The default tweeter mode count for a sensor with `valid_slopes` slopes: half of them (at least 1),
    /// capped at the tweeter's actuator count.
    pub fn default_tweeter_modes(&self, valid_slopes: usize) -> usize {
        (valid_slopes / 2).clamp(1, self.tweeter.actuator_count())
    }
}

/// The most bytes a system description may have (the largest preset has 5 kB).
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// Reads a text input named by `flag`: missing, too large (beyond [`MAX_CONFIG_BYTES`]) or not
/// UTF-8 (with the line, column and byte of the first bad byte) are input errors naming it.
pub(crate) fn read_text(path: &Path, flag: &str) -> Result<String> {
    let refuse = |why: String| Error::invalid(flag, path.display(), why);
    let meta = std::fs::metadata(path).map_err(|e| refuse(format!("cannot be read: {e}")))?;
    if !meta.is_file() {
        return Err(refuse("is not a regular file".into()));
    }
    if meta.len() > MAX_CONFIG_BYTES {
        return Err(refuse(format!(
            "is {} bytes; a system description is at most {MAX_CONFIG_BYTES}",
            meta.len()
        )));
    }
    let bytes = std::fs::read(path).map_err(|e| refuse(format!("cannot be read: {e}")))?;
    String::from_utf8(bytes).map_err(|e| {
        let at = e.utf8_error().valid_up_to();
        let good = &e.as_bytes()[..at];
        let line = good.iter().filter(|&&b| b == b'\n').count() + 1;
        let column = at - good.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1) + 1;
        refuse(format!(
            "is not UTF-8 text: byte {at} (line {line}, column {column}) is 0x{:02x}",
            e.as_bytes()[at]
        ))
    })
}

/// Marks a serde error raised for one key of the table being read (see [`keyed_error`]).
const KEYED: char = '\u{1e}';

/// The message of a serde error about `key` of the table being read (its value and what is
/// allowed); [`toml_error`] turns it into [`Error::Config`] naming the dotted key.
pub(crate) fn keyed_error(
    key: &str,
    value: impl std::fmt::Display,
    allowed: impl std::fmt::Display,
) -> String {
    format!("{KEYED}{key}{KEYED}{value}{KEYED}{allowed}")
}

/// `a × b × c`.
pub(crate) fn shape_text(shape: &[usize]) -> String {
    shape
        .iter()
        .map(|n| n.to_string())
        .collect::<Vec<_>>()
        .join(" × ")
}

/// Builds [`Error::Config`] for one file.
pub(crate) struct Check<'a> {
    pub(crate) file: &'a str,
}

impl Check<'_> {
    pub(crate) fn err(
        &self,
        key: &str,
        value: impl std::fmt::Display,
        allowed: impl Into<String>,
    ) -> Error {
        Error::Config {
            file: self.file.to_string(),
            key: key.to_string(),
            value: value.to_string(),
            allowed: allowed.into(),
        }
    }

    pub(crate) fn finite(&self, key: &str, x: f64) -> Result<()> {
        if x.is_finite() {
            Ok(())
        } else {
            Err(self.err(key, x, "must be a finite number"))
        }
    }

    pub(crate) fn positive(&self, key: &str, x: f64) -> Result<()> {
        if x > 0.0 && x.is_finite() {
            Ok(())
        } else {
            Err(self.err(key, x, "must be a finite number > 0"))
        }
    }

    pub(crate) fn at_least(&self, key: &str, x: f64, min: f64) -> Result<()> {
        if x >= min && x.is_finite() {
            Ok(())
        } else {
            Err(self.err(key, x, format!("must be a finite number ≥ {min}")))
        }
    }

    /// `x` in [lo, hi], with `unit` in the message.
    pub(crate) fn within(&self, key: &str, x: f64, (lo, hi): (f64, f64), unit: &str) -> Result<()> {
        if x >= lo && x <= hi {
            Ok(())
        } else {
            Err(self.err(key, x, format!("must be from {lo} to {hi} {unit}")))
        }
    }

    pub(crate) fn int_range(&self, key: &str, n: usize, lo: usize, hi: usize) -> Result<()> {
        if (lo..=hi).contains(&n) {
            Ok(())
        } else {
            Err(self.err(key, n, format!("must be an integer in [{lo}, {hi}]")))
        }
    }
}

/// Turns a toml/serde error into [`Error::Config`] with the dotted key found from the error's span.
fn toml_error(text: &str, file: &str, e: &toml::de::Error) -> Error {
    let message = e.message().trim().to_string();
    let span = e.span();
    let (mut key, value) = match (&span, DeTable::parse(text)) {
        (Some(span), Ok(doc)) => locate(doc.get_ref(), span.clone(), text),
        _ => (String::new(), String::new()),
    };
    // An error of a table's conversion (see `keyed_error`) is reported on its table: name the key.
    if let Some(at) = message.find(KEYED) {
        let mut parts = message[at + KEYED.len_utf8()..].splitn(3, KEYED);
        let (field, value, allowed) = (
            parts.next().unwrap_or_default(),
            parts.next().unwrap_or_default(),
            parts.next().unwrap_or_default(),
        );
        return Error::Config {
            file: file.to_string(),
            key: if key.is_empty() {
                field.to_string()
            } else {
                format!("{key}.{field}")
            },
            value: value.to_string(),
            allowed: allowed.to_string(),
        };
    }
    // A missing field is reported on its table: name the field itself.
    if let Some(field) = backticked(&message, "missing field `") {
        key = if key.is_empty() {
            field
        } else {
            format!("{key}.{field}")
        };
        return Error::Config {
            file: file.to_string(),
            key,
            value: "(missing)".into(),
            allowed: message,
        };
    }
    // An unknown field inside a tagged enum is reported on its table: name the field itself.
    if let Some(field) = backticked(&message, "unknown field `")
        && !key.is_empty()
        && key.rsplit('.').next() != Some(field.as_str())
    {
        key = format!("{key}.{field}");
    }
    if key.is_empty() {
        key = match &span {
            Some(s) => line_col(text, s.start),
            None => "(document)".to_string(),
        };
    }
    let value = if value.is_empty() {
        span.map(|s| snippet(text, s)).unwrap_or_default()
    } else {
        value
    };
    let allowed = if message.starts_with("unknown field") {
        format!("unknown key: {message}")
    } else {
        message
    };
    Error::Config {
        file: file.to_string(),
        key,
        value,
        allowed,
    }
}

fn backticked(message: &str, prefix: &str) -> Option<String> {
    let rest = &message[message.find(prefix)? + prefix.len()..];
    Some(rest[..rest.find('`')?].to_string())
}

fn line_col(text: &str, at: usize) -> String {
    let before = &text[..at.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
    format!("line {line}, column {col}")
}

fn snippet(text: &str, span: Range<usize>) -> String {
    let s = text.get(span).unwrap_or("").trim();
    let first = s.lines().next().unwrap_or("");
    if first.len() > 60 {
        format!(
            "{}…",
            &first[..first.char_indices().take(60).last().map_or(0, |(i, _)| i)]
        )
    } else {
        first.to_string()
    }
}

/// The dotted key of the most specific key or value whose span contains `span.start`, and the value text.
fn locate(doc: &DeTable<'_>, span: Range<usize>, text: &str) -> (String, String) {
    let mut best: Option<(usize, String, String)> = None;
    let mut consider = |path: &str, k: Range<usize>, v: Range<usize>, is_leaf: bool| {
        let hit = k.contains(&span.start) || v.contains(&span.start) || (v == span) || (k == span);
        if !hit {
            return;
        }
        // Prefer the narrowest enclosing entry; leaves beat tables of the same width.
        let width = (v.end.max(k.end) - v.start.min(k.start)) * 2 + usize::from(!is_leaf);
        if best.as_ref().is_none_or(|(w, _, _)| width < *w) {
            let value = if is_leaf {
                snippet(text, v)
            } else {
                String::new()
            };
            best = Some((width, path.to_string(), value));
        }
    };
    walk_table(doc, "", &mut consider);
    best.map(|(_, k, v)| (k, v)).unwrap_or_default()
}

/// Called with (dotted path, key span, value span, is a leaf) for every entry.
type Visit<'f> = dyn FnMut(&str, Range<usize>, Range<usize>, bool) + 'f;

fn walk_table(t: &DeTable<'_>, prefix: &str, f: &mut Visit<'_>) {
    for (k, v) in t.iter() {
        let path = if prefix.is_empty() {
            k.get_ref().to_string()
        } else {
            format!("{prefix}.{}", k.get_ref())
        };
        walk_value(v.get_ref(), &path, k.span(), v.span(), f);
    }
}

fn walk_value(
    v: &DeValue<'_>,
    path: &str,
    kspan: Range<usize>,
    vspan: Range<usize>,
    f: &mut Visit<'_>,
) {
    match v {
        DeValue::Table(t) => {
            f(path, kspan, vspan, false);
            walk_table(t, path, f);
        }
        DeValue::Array(a) => {
            f(path, kspan.clone(), vspan, false);
            for (i, item) in a.iter().enumerate() {
                let p = format!("{path}[{i}]");
                walk_value(item.get_ref(), &p, item.span(), item.span(), f);
            }
        }
        _ => f(path, kspan, vspan, true),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::modes::Truncation;
    use crate::sensing::calibration::Poke;
    use crate::sensing::reconstructor::ReconstructorKind;

    const GOOD: &str = r#"
description = "test system"
[telescope]
diameter_m = 3.0
obstruction_m = 0.8
spiders = { count = 4, width_m = 0.02, angle_deg = 45.0 }
[pupil]
grid = 64
[tweeter]
layout = "square"
actuators_across = 17
pitch_m = 0.1875
stroke_m = 1.75e-6
[tweeter.influence]
kind = "gaussian"
coupling = 0.15
[woofer]
layout = "square-minus-corners"
actuators_across = 8
removed_per_corner = 3
pitch_m = 0.5
stroke_m = 1.0e-5
time_constant_s = 0.005
[woofer.influence]
kind = "gaussian"
coupling = 0.25
[modes.tweeter]
basis = "natural"
count = 200
[modes.woofer]
basis = "zernike"
count = 12
[sensor]
subapertures_across = 16
valid_fraction = 0.5
slope_noise_rad = 1e-7
[reconstructor]
kind = "tsvd"
threshold = 1e-3
[control]
gamma = 0.99
gain = 0.4
rate_hz = 1000.0
[atmosphere]
r0_m = 0.12
l0_m = 30.0
[[atmosphere.layers]]
weight = 0.6
wind_speed_mps = 10.0
[[atmosphere.layers]]
weight = 0.4
altitude_m = 5000.0
wind_speed_mps = 20.0
direction_deg = 90.0
"#;

    fn parse(text: &str) -> Result<SystemConfig> {
        SystemConfig::from_toml_str(text, "test.toml")
    }

    /// Replaces the first occurrence of `from` (which must exist) in the good file.
    fn with(from: &str, to: &str) -> String {
        assert!(GOOD.contains(from), "{from}");
        GOOD.replacen(from, to, 1)
    }

    fn config_err(text: &str) -> (String, String, String, String) {
        match parse(text) {
            Err(Error::Config {
                file,
                key,
                value,
                allowed,
            }) => (file, key, value, allowed),
            other => panic!("expected a config error, got {other:?}"),
        }
    }

    #[test]
    fn good_file_parses_with_defaults_resolved() {
        let cfg = parse(GOOD).unwrap();
        assert_eq!(cfg.description, "test system");
        assert_eq!(cfg.woofer.actuator_count(), 52);
        assert_eq!(cfg.tweeter.actuator_count(), 289);
        let p = cfg.control_params();
        assert!((p.beta - (-0.2f64).exp()).abs() < 1e-15);
        assert!((p.beta - 0.8187).abs() < 1e-4, "the paper's β ≈ 0.82");
        assert_eq!(p.gains.alpha, p.beta);
        assert_eq!((p.gains.gamma_woofer, p.gains.gain_woofer), (0.99, 0.4));
        assert_eq!(p.period_s(), 1e-3);
        assert_eq!(
            cfg.reconstructor.kind,
            ReconstructorKind::Tsvd { threshold: 1e-3 }
        );
        assert_eq!(
            cfg.sensor.calibration,
            CalibrationConfig::PushPull {
                poke: Poke::Modes,
                amplitude_m: 1e-7,
                noise_rad: 0.0,
                seed: 1
            }
        );
        assert_eq!(
            cfg.tweeter.influence,
            InfluenceConfig::Gaussian { coupling: 0.15 }
        );
        assert_eq!(cfg.modes.tweeter.truncation(), Some(Truncation::Count(200)));
        assert!(cfg.modes.gram_schmidt);
        assert_eq!(
            cfg.atmosphere.as_ref().unwrap().layers[1].altitude_m,
            5000.0
        );
        assert_eq!(cfg.default_tweeter_modes(288), 144);
    }

    #[test]
    fn serialised_config_parses_back_equal() {
        let cfg = parse(GOOD).unwrap();
        let text = cfg.to_toml().unwrap();
        assert_eq!(parse(&text).unwrap(), cfg, "{text}");
    }

    #[test]
    fn unknown_key_is_refused_naming_key_and_file() {
        let (file, key, _, allowed) = config_err(&with(
            "diameter_m = 3.0",
            "diamter_m = 3.0\ndiameter_m = 3.0",
        ));
        assert_eq!(file, "test.toml");
        assert_eq!(key, "telescope.diamter_m");
        assert!(allowed.contains("unknown key"), "{allowed}");
        assert!(
            allowed.contains("diameter_m"),
            "lists the allowed keys: {allowed}"
        );
        let e = parse(&with("coupling = 0.25", "coupling = 0.25\ncoupling_x = 1"))
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("test.toml: woofer.influence.coupling_x"),
            "{e}"
        );
        let (_, key, _, _) = config_err(&with(
            "[[atmosphere.layers]]\nweight = 0.4",
            "[[atmosphere.layers]]\nweight = 0.4\nspeed = 3",
        ));
        assert_eq!(key, "atmosphere.layers[1].speed");
        let (_, key, _, _) = config_err(&format!("{GOOD}\n[simulaton]\nframes = 3\n"));
        assert_eq!(key, "simulaton");
        let (_, key, _, _) = config_err(&with("count = 4,", "count = 4, colour = 1,"));
        assert_eq!(key, "telescope.spiders.colour", "inside an inline table");
    }

    #[test]
    fn wrong_type_names_key_and_value() {
        let (_, key, value, allowed) = config_err(&with("grid = 64", "grid = \"sixty-four\""));
        assert_eq!(key, "pupil.grid");
        assert!(value.contains("sixty-four"), "{value}");
        assert!(allowed.contains("invalid type"), "{allowed}");
        let (_, key, _, allowed) =
            config_err(&with("layout = \"square\"", "layout = \"hexagonal\""));
        assert_eq!(key, "tweeter.layout");
        assert!(
            allowed.contains("square-minus-corners"),
            "lists the layouts: {allowed}"
        );
        let (_, key, value, _) =
            config_err(&with("wind_speed_mps = 10.0", "wind_speed_mps = \"fast\""));
        assert_eq!(
            (key.as_str(), value.as_str()),
            ("atmosphere.layers[0].wind_speed_mps", "\"fast\"")
        );
        let (_, key, _, allowed) = config_err(&with("grid = 64", "grid = -64"));
        assert_eq!(key, "pupil.grid");
        assert!(allowed.contains("-64"), "{allowed}");
    }

    #[test]
    fn missing_key_is_named() {
        let (_, key, value, _) = config_err(&with("gain = 0.4\n", ""));
        assert_eq!(key, "control.gain");
        assert_eq!(value, "(missing)");
        let (_, key, _, _) = config_err(&with("pitch_m = 0.5\n", ""));
        assert_eq!(key, "woofer.pitch_m");
        let section =
            "[sensor]\nsubapertures_across = 16\nvalid_fraction = 0.5\nslope_noise_rad = 1e-7\n";
        let (_, key, _, _) = config_err(&with(section, ""));
        assert_eq!(key, "sensor", "a missing section");
    }

    #[test]
    fn syntax_error_gives_line_and_column() {
        let (_, key, _, _) = config_err("[telescope]\ndiameter_m = = 3\n");
        assert!(key.contains("line 2"), "{key}");
    }

    #[test]
    fn out_of_range_values_are_refused_with_the_rule() {
        for (from, to, key, rule) in [
            (
                "diameter_m = 3.0",
                "diameter_m = -3.0",
                "telescope.diameter_m",
                "> 0",
            ),
            (
                "diameter_m = 3.0",
                "diameter_m = nan",
                "telescope.diameter_m",
                "> 0",
            ),
            ("grid = 64", "grid = 4", "pupil.grid", "[8, 2048]"),
            (
                "coupling = 0.15",
                "coupling = 1.5",
                "tweeter.influence.coupling",
                "(0, 1)",
            ),
            (
                "valid_fraction = 0.5",
                "valid_fraction = 0.0",
                "sensor.valid_fraction",
                "(0, 1]",
            ),
            ("gamma = 0.99", "gamma = 1.2", "control.gamma", "[0, 1]"),
            ("gain = 0.4", "gain = 4.5", "control.gain", "[0, 4]"),
            (
                "gain = 0.4",
                "gain = 0.4\ndelay_frames = 80",
                "control.delay_frames",
                "[0, 64]",
            ),
            (
                "rate_hz = 1000.0",
                "rate_hz = 0.0",
                "control.rate_hz",
                "> 0",
            ),
            (
                "weight = 0.6",
                "weight = 0.7",
                "atmosphere.layers",
                "sum to 1",
            ),
            (
                "threshold = 1e-3",
                "threshold = 2.0",
                "reconstructor.threshold",
                "(0, 1)",
            ),
            (
                "removed_per_corner = 3",
                "removed_per_corner = 2",
                "woofer.removed_per_corner",
                "triangular",
            ),
            (
                "r0_m = 0.12",
                "r0_m = 0.0",
                "atmosphere.r0_m",
                "from 0.001 to 1000",
            ),
        ] {
            let (_, k, _, allowed) = config_err(&with(from, to));
            assert_eq!(k, key, "{to}");
            assert!(allowed.contains(rule), "{to}: {allowed}");
        }
    }

    #[test]
    fn mismatched_sizes_are_refused_with_the_numbers() {
        // An obstruction as large as the telescope.
        let e = parse(&with("obstruction_m = 0.8", "obstruction_m = 3.0"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("telescope.obstruction_m = 3") && e.contains("diameter_m = 3 m"),
            "{e}"
        );
        // A tweeter that does not cover the pupil: 17 × 0.15 = 2.55 m < 3 m.
        let e = parse(&with("pitch_m = 0.1875", "pitch_m = 0.15"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("tweeter.pitch_m = 0.15")
                && e.contains("2.5500 m")
                && e.contains("0.176471"),
            "{e}"
        );
        // A woofer whose corner cuts leave the pupil uncovered.
        let e = parse(&with("pitch_m = 0.5", "pitch_m = 0.35"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("woofer.pitch_m = 0.35") && e.contains("2.8000 m"),
            "{e}"
        );
        // A woofer with more modes than actuators.
        let e = parse(&with("count = 12", "count = 60"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("modes.woofer.count = 60") && e.contains("52 actuators"),
            "{e}"
        );
        // A woofer with more modes than the tweeter.
        let e = parse(&with("count = 200", "count = 10"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("modes.woofer.count = 12") && e.contains("modes.tweeter.count = 10"),
            "{e}"
        );
        // Too coarse a pupil grid for the sensor.
        let e = parse(&with("grid = 64", "grid = 24"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("pupil.grid = 24") && e.contains("1.50 points per subaperture"),
            "{e}"
        );
        // A poke larger than the tweeter's stroke.
        let e = parse(&with(
            "[sensor]",
            "[sensor.calibration]\namplitude_m = 5e-6\n[sensor]",
        ))
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("sensor.calibration.amplitude_m = 0.000005")
                && e.contains("tweeter.stroke_m = 0.00000175"),
            "{e}"
        );
    }

    #[test]
    fn keys_for_the_wrong_kind_are_refused() {
        let e = parse(&with("threshold = 1e-3", "threshold = 1e-3\nlambda = 0.1"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("reconstructor.lambda") && e.contains("tikhonov"),
            "{e}"
        );
        let e = parse(&with(
            "kind = \"tsvd\"\nthreshold = 1e-3",
            "kind = \"tikhonov\"",
        ))
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("reconstructor.lambda") && e.contains("required"),
            "{e}"
        );
        let e = parse(&with("removed_per_corner = 3\n", ""))
            .unwrap_err()
            .to_string();
        assert!(e.contains("woofer.removed_per_corner = 0"), "{e}");
        let e = parse(&with(
            "layout = \"square\"",
            "layout = \"square\"\nremoved_per_corner = 1",
        ))
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("tweeter.removed_per_corner") && e.contains("only applies"),
            "{e}"
        );
        let e = parse(&with(
            "basis = \"zernike\"\ncount = 12",
            "basis = \"zernike\"\nthreshold = 0.01",
        ))
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("modes.woofer.threshold") && e.contains("Zernike"),
            "{e}"
        );
        let e = parse(&with(
            "kind = \"gaussian\"\ncoupling = 0.15",
            "kind = \"measured\"\nfile = \"/no/such/cube.fits\"",
        ))
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("tweeter.influence.file = /no/such/cube.fits") && e.contains("no such file"),
            "{e}"
        );
    }

    #[test]
    fn map_and_kl_need_an_atmosphere() {
        let no_atm = GOOD.split("[atmosphere]").next().unwrap().to_string();
        parse(&no_atm).unwrap();
        let e = SystemConfig::from_toml_str(
            &no_atm.replace("basis = \"zernike\"", "basis = \"kl\""),
            "x",
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("modes.woofer.basis") && e.contains("[atmosphere]"),
            "{e}"
        );
        let map = no_atm.replace("kind = \"tsvd\"\nthreshold = 1e-3", "kind = \"map\"");
        let e = SystemConfig::from_toml_str(&map, "x")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("reconstructor.kind") && e.contains("[atmosphere]"),
            "{e}"
        );
        let cfg = parse(&with("kind = \"tsvd\"\nthreshold = 1e-3", "kind = \"map\"")).unwrap();
        assert_eq!(cfg.reconstructor.kind, ReconstructorKind::Map);
        let a = cfg.atmosphere.as_ref().unwrap();
        assert_eq!(
            (cfg.sensor.slope_noise_rad, a.r0_m, a.l0_m),
            (1e-7, 0.12, 30.0)
        );
    }

    #[test]
    fn kind_only_keys_are_enum_variants() {
        use crate::sensing::diffractive::Centroid;
        let lens = |keys: &str| {
            with(
                "[control]",
                &format!("[sensor.lenslets]\n{keys}\n[control]"),
            )
        };
        let cfg = parse(&lens("centroid = \"weighted\"")).unwrap();
        let l = cfg.sensor.lenslets.as_ref().unwrap();
        assert_eq!(l.centroid, Centroid::Weighted { fwhm_pixels: 4.0 });
        assert_eq!(parse(&cfg.to_toml().unwrap()).unwrap(), cfg);
        let cfg = parse(&lens(
            "centroid = \"thresholded\"\ncentroid_parameter = 0.2",
        ))
        .unwrap();
        let l = cfg.sensor.lenslets.as_ref().unwrap();
        assert_eq!(l.centroid, Centroid::Thresholded { fraction: 0.2 });
        let (_, key, value, allowed) = config_err(&lens("centroid = \"median\""));
        assert_eq!(
            (key.as_str(), value.as_str()),
            ("sensor.lenslets.centroid", "\"median\"")
        );
        assert!(allowed.contains("cog, thresholded, weighted"), "{allowed}");
        let (_, key, _, allowed) = config_err(&lens("centroid_parameter = 2.0"));
        assert_eq!(key, "sensor.lenslets.centroid_parameter");
        assert!(allowed.contains("only applies"), "{allowed}");
        let (_, key, value, _) = config_err(&with("coupling = 0.15\n", ""));
        assert_eq!(
            (key.as_str(), value.as_str()),
            ("tweeter.influence.coupling", "(missing)")
        );
        let (_, key, _, allowed) = config_err(&with("kind = \"tsvd\"", "kind = \"svd\""));
        assert_eq!(key, "reconstructor.kind");
        assert!(
            allowed.contains("least-squares, tsvd, tikhonov, map"),
            "{allowed}"
        );
        let cal = "[sensor.calibration]\nkind = \"measured\"\n[sensor]";
        let (_, key, value, _) = config_err(&with("[sensor]", cal));
        assert_eq!(
            (key.as_str(), value.as_str()),
            ("sensor.calibration.file", "(missing)")
        );
        let v = Check { file: "default" };
        AtmosphereConfig::default().validate(&v).unwrap();
    }

    #[test]
    fn measured_files_are_checked_against_the_system() {
        use crate::io::fits::{self, Hdu};
        let dir = tempfile::tempdir().unwrap();
        let cube = dir.path().join("cube.fits");
        let data = vec![0.0; 289 * 64 * 64];
        fits::write(
            &cube,
            &[],
            &[Hdu::array("INFL", &[289, 64, 64], &data, "m/m").unwrap()],
        )
        .unwrap();
        let measured = format!("kind = \"measured\"\nfile = \"{}\"", cube.display());
        let text = with("kind = \"gaussian\"\ncoupling = 0.15", &measured);
        parse(&text).unwrap();
        // The woofer has 52 actuators, not 289.
        let text = with("kind = \"gaussian\"\ncoupling = 0.25", &measured);
        let e = parse(&text).unwrap_err().to_string();
        assert!(
            e.contains("woofer.influence.file")
                && e.contains("289 × 64 × 64")
                && e.contains("52 × 64 × 64"),
            "{e}"
        );
        // A bench interaction-matrix file: H_T 400 × 200, H_W 400 × 12 fits; a wrong count does not.
        let h = dir.path().join("h.fits");
        let (ht, hw) = (
            faer::Mat::<f64>::zeros(400, 200),
            faer::Mat::<f64>::zeros(400, 12),
        );
        fits::write(
            &h,
            &[],
            &[
                Hdu::matrix("H_T", ht.as_ref(), ""),
                Hdu::matrix("H_W", hw.as_ref(), ""),
            ],
        )
        .unwrap();
        let cal = format!(
            "[sensor.calibration]\nkind = \"measured\"\nfile = \"{}\"\n[sensor]",
            h.display()
        );
        parse(&with("[sensor]", &cal)).unwrap();
        let e = parse(&with("[sensor]", &cal).replace("count = 12", "count = 10"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("sensor.calibration.file")
                && e.contains("400 × 12")
                && e.contains("modes.woofer.count = 10"),
            "{e}"
        );
        let with_poke = cal.replace(
            "kind = \"measured\"",
            "kind = \"measured\"\npoke = \"modes\"",
        );
        let e = parse(&with("[sensor]", &with_poke))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("sensor.calibration.poke") && e.contains("push-pull"),
            "{e}"
        );
    }

    #[test]
    fn load_names_the_file_and_rebases_relative_paths() {
        let dir = tempfile::tempdir().unwrap();
        let grid = vec![0.0; 289 * 64 * 64];
        crate::io::fits::write(
            &dir.path().join("cube.fits"),
            &[],
            &[crate::io::fits::Hdu::array("INFL", &[289, 64, 64], &grid, "m/m").unwrap()],
        )
        .unwrap();
        let text = with(
            "kind = \"gaussian\"\ncoupling = 0.15",
            "kind = \"measured\"\nfile = \"cube.fits\"",
        );
        let path = dir.path().join("sys.toml");
        std::fs::write(&path, &text).unwrap();
        let cfg = SystemConfig::load(&path).unwrap();
        assert_eq!(
            cfg.tweeter.influence,
            InfluenceConfig::Measured {
                file: dir.path().join("cube.fits")
            }
        );
        std::fs::write(&path, with("gain = 0.4", "gain = -1.0")).unwrap();
        let e = SystemConfig::load(&path).unwrap_err().to_string();
        assert!(
            e.starts_with(&format!("{}: control.gain = -1", path.display())),
            "{e}"
        );
        // A missing file is the input's fault: named, and an input error (exit 2).
        let e = SystemConfig::load(&dir.path().join("none.toml")).unwrap_err();
        assert!(matches!(e, Error::InvalidParameter { .. }), "{e}");
        assert!(e.to_string().contains("none.toml"), "{e}");
    }
}
