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
//! assert_eq!(p.alpha, p.beta); // α defaults to β, as the paper suggests
//! assert_eq!(cfg.woofer.actuator_count(), 25);
//! ```

pub mod presets;

use std::ops::Range;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use toml::de::{DeTable, DeValue};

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

/// The strategies `[simulation].strategy` and `--strategy` accept.
pub const STRATEGIES: [&str; 5] = [
    "woofer-tweeter",
    "tweeter-only",
    "naive-split",
    "static-split",
    "open-loop",
];

/// `[telescope]`: the aperture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TelescopeConfig {
    /// Primary mirror diameter D, m. Required, > 0.
    pub diameter_m: f64,
    /// Central obstruction diameter, m; 0 for none. Default 0; must be < `diameter_m`.
    #[serde(default)]
    pub obstruction_m: f64,
    /// Spider vanes holding the secondary. Default: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spiders: Option<SpiderConfig>,
}

/// `[telescope.spiders]`: straight vanes through the centre.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpiderConfig {
    /// Number of vanes, evenly spaced in angle (1 to 16).
    pub count: u32,
    /// Width of each vane, m (> 0, less than the diameter).
    pub width_m: f64,
    /// Angle of the first vane from the +x axis, degrees. Default 0.
    #[serde(default)]
    pub angle_deg: f64,
}

/// `[pupil]`: the square grid of N × N points over the aperture on which all pupil integrals are sums.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PupilConfig {
    /// Points across the diameter D (8 to 2048; at least 2 per subaperture).
    pub grid: usize,
}

/// Actuator layouts of a deformable mirror (TOML strings `"square"`, `"square-minus-corners"`,
/// `"circular"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Layout {
    /// A full n × n grid.
    Square,
    /// An n × n grid with a triangle of `removed_per_corner` actuators cut from each corner (ALPAO DM52:
    /// 8 × 8 minus 3 per corner = 52).
    SquareMinusCorners,
    /// The actuators of the n × n grid whose centres lie within (n/2)·pitch of the centre.
    Circular,
}

impl std::fmt::Display for Layout {
    /// The TOML spelling.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Layout::Square => "square",
            Layout::SquareMinusCorners => "square-minus-corners",
            Layout::Circular => "circular",
        })
    }
}

/// `[tweeter]` and `[woofer]`: a deformable mirror as seen from the pupil.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MirrorConfig {
    /// Actuator layout.
    pub layout: Layout,
    /// Actuators across the grid, n (2 to 256).
    pub actuators_across: usize,
    /// Actuators cut from each corner for `square-minus-corners`: a triangular number 1, 3, 6, 10, ...
    /// (so each cut is a symmetric staircase). Default 0; only allowed with that layout.
    #[serde(default)]
    pub removed_per_corner: usize,
    /// Actuator pitch projected on the primary mirror, m (> 0). The actuators, each covering one pitch,
    /// must cover the pupil: n × pitch ≥ D for a square grid.
    pub pitch_m: f64,
    /// Stroke limit of each actuator, surface metres, ± from flat (> 0).
    pub stroke_m: f64,
    /// First-order response time τ of the mirror, s (≥ 0); gives β = exp(−T/τ) of eq. wooferLag.
    /// Default 0 (instantaneous, as the paper assumes for the tweeter).
    #[serde(default)]
    pub time_constant_s: f64,
    /// Influence functions.
    pub influence: InfluenceConfig,
}

/// How a mirror's influence functions are modelled (TOML `kind = "gaussian"` or `"measured"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InfluenceKind {
    /// Gaussian `exp(ln(coupling)·(r/pitch)²)`: height `coupling` at one pitch from the actuator.
    Gaussian,
    /// Measured influence functions from a FITS cube (n_act × N × N, see [`crate::io::fits`]).
    Measured,
}

/// `[tweeter.influence]` / `[woofer.influence]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InfluenceConfig {
    /// Gaussian or measured.
    pub kind: InfluenceKind,
    /// Gaussian only: the influence function's height at one pitch, relative to its peak, in (0, 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub coupling: Option<f64>,
    /// Measured only: the FITS cube (n_act × N × N, on the pupil grid). A relative path is taken from the
    /// folder of the TOML file ([`SystemConfig::load`]) or the working folder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file: Option<PathBuf>,
}

/// A validated influence-function model, from [`InfluenceConfig::model`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Influence<'a> {
    /// Gaussian with this coupling at one pitch.
    Gaussian {
        /// Height at one pitch relative to the peak, in (0, 1).
        coupling: f64,
    },
    /// Measured, in this FITS file.
    Measured {
        /// The FITS cube.
        file: &'a Path,
    },
}

/// Modal bases (TOML `"natural"`, `"zernike"`, `"kl"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Basis {
    /// Eigenvectors of M_ij = ∫ r_i r_j over the pupil, by decreasing eigenvalue (the paper's choice).
    #[default]
    Natural,
    /// Zernike polynomials, Noll order and normalisation (unit RMS on the full disk).
    Zernike,
    /// Karhunen–Loève modes of Kolmogorov turbulence on the mirror's space (needs `[atmosphere]`).
    Kl,
}

/// `[modes]`: the mode spaces of the two mirrors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModesConfig {
    /// The tweeter's basis. Default: natural modes, about half as many as valid slopes.
    #[serde(default)]
    pub tweeter: BasisConfig,
    /// The woofer's basis. Default: natural modes, as many as the woofer has actuators.
    #[serde(default)]
    pub woofer: BasisConfig,
    /// Make the woofer's modes an orthonormal subset of the tweeter's by Gram–Schmidt of [the woofer modes
    /// fitted by the tweeter, then the tweeter's own modes], so that C_wt = [I 0]. Default true.
    #[serde(default = "yes")]
    pub gram_schmidt: bool,
    /// With Gram–Schmidt and two or more spider vanes: the tweeter's own modes leave out the
    /// petal pistons (the segments between the vanes), which the sensor cannot see, so that the
    /// reconstructor does not turn slope residuals into them. Default true.
    #[serde(default = "yes")]
    pub exclude_petals: bool,
}

fn yes() -> bool {
    true
}

impl Default for ModesConfig {
    fn default() -> Self {
        ModesConfig {
            tweeter: BasisConfig::default(),
            woofer: BasisConfig::default(),
            gram_schmidt: true,
            exclude_petals: true,
        }
    }
}

/// `[modes.tweeter]` / `[modes.woofer]`: a basis and its truncation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct BasisConfig {
    /// Which basis. Default natural.
    #[serde(default = "natural")]
    pub basis: Basis,
    /// Keep the first `count` modes (≥ 1, at most the mirror's actuators). Default: see [`ModesConfig`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub count: Option<usize>,
    /// Or keep the modes whose eigenvalue is at least `threshold` × the largest, in (0, 1); natural and KL
    /// only, and not together with `count`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub threshold: Option<f64>,
}

fn natural() -> Basis {
    Basis::Natural
}

/// How a basis is truncated, from [`BasisConfig::truncation`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Truncation {
    /// The first n modes.
    Count(usize),
    /// Modes with eigenvalue ≥ this fraction of the largest.
    Threshold(f64),
    /// The default: about half the valid slopes (tweeter) or all actuators (woofer), see
    /// [`SystemConfig::default_tweeter_modes`].
    Default,
}

/// `[sensor]`: a geometric Shack-Hartmann sensor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// Subapertures across D (2 to 512).
    pub subapertures_across: usize,
    /// A subaperture is valid when at least this fraction of it is illuminated, in (0, 1]. Default 0.5.
    #[serde(default = "half")]
    pub valid_fraction: f64,
    /// Additive slope noise, RMS per slope, rad of wavefront tilt (m/m). Default 0.
    #[serde(default)]
    pub slope_noise_rad: f64,
    /// How the interaction matrices are obtained. Default: push-pull of each mode, see
    /// [`CalibrationConfig`].
    #[serde(default)]
    pub calibration: CalibrationConfig,
    /// The lenslet camera of a diffractive sensor for `wtao simulate` (spots, photon and read
    /// noise, centroiding). Default: none, the simulation uses the geometric sensor (the design
    /// always calibrates with the geometric one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lenslets: Option<LensletsConfig>,
}

/// `[sensor.lenslets]`: the diffractive Shack-Hartmann's camera and guide star.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LensletsConfig {
    /// Sensing wavelength, m. Default 0.7e-6 (R band).
    #[serde(default = "default_wfs_wavelength")]
    pub wavelength_m: f64,
    /// Detector pixels across a subaperture (2 to 64). Default 8.
    #[serde(default = "default_pixels")]
    pub pixels_per_subaperture: usize,
    /// Detector pixel on the sky, arcsec. Default: Nyquist for the spot, λ/(2d).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pixel_scale_arcsec: Option<f64>,
    /// Guide-star magnitude in the R band (Bessell zero point). Default: none, noise-free spots.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub magnitude: Option<f64>,
    /// Sensor pass band, m. Default 0.3e-6.
    #[serde(default = "default_bandwidth")]
    pub bandwidth_m: f64,
    /// End-to-end throughput (optics × quantum efficiency), in (0, 1]. Default 0.3.
    #[serde(default = "default_throughput")]
    pub throughput: f64,
    /// Read noise, electrons RMS per pixel (≥ 0). Default 3.
    #[serde(default = "default_read_noise")]
    pub read_noise_electrons: f64,
    /// `"cog"`, `"thresholded"` or `"weighted"`. Default `"cog"`.
    #[serde(default = "default_centroid")]
    pub centroid: String,
    /// Threshold as a fraction of the peak (thresholded, default 0.1) or weighting FWHM in pixels
    /// (weighted, default 4).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub centroid_parameter: Option<f64>,
}

impl Default for LensletsConfig {
    fn default() -> Self {
        LensletsConfig {
            wavelength_m: default_wfs_wavelength(),
            pixels_per_subaperture: default_pixels(),
            pixel_scale_arcsec: None,
            magnitude: None,
            bandwidth_m: default_bandwidth(),
            throughput: default_throughput(),
            read_noise_electrons: default_read_noise(),
            centroid: default_centroid(),
            centroid_parameter: None,
        }
    }
}

fn default_wfs_wavelength() -> f64 {
    0.7e-6
}

fn default_pixels() -> usize {
    8
}

fn default_bandwidth() -> f64 {
    0.3e-6
}

fn default_throughput() -> f64 {
    0.3
}

fn default_read_noise() -> f64 {
    3.0
}

fn default_centroid() -> String {
    "cog".into()
}

fn half() -> f64 {
    0.5
}

/// How the interaction matrices are obtained (TOML `"push-pull"` or `"measured"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum CalibrationKind {
    /// Poke each mode (or actuator) by ± amplitude through the sensor model.
    #[default]
    PushPull,
    /// Load H_T and H_W (slopes × modes) from a FITS file measured on a bench.
    Measured,
}

/// What a push-pull calibration pokes (TOML `"modes"` or `"actuators"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Poke {
    /// Each mode in turn (gives H directly).
    #[default]
    Modes,
    /// Each actuator in turn (H = H_act · A).
    Actuators,
}

/// `[sensor.calibration]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct CalibrationConfig {
    /// Push-pull (default) or measured.
    #[serde(default)]
    pub kind: CalibrationKind,
    /// Push-pull only: poke modes (default) or actuators.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub poke: Option<Poke>,
    /// Push-pull only: poke amplitude, surface m (> 0, within both strokes). Default 1e-7.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub amplitude_m: Option<f64>,
    /// Push-pull only: slope noise during calibration, RMS rad (≥ 0). Default 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_rad: Option<f64>,
    /// Push-pull only: seed of the calibration noise. Default 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Measured only: FITS file with image HDUs `H_T` and `H_W` (slopes × modes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file: Option<PathBuf>,
}

/// A validated calibration method, from [`CalibrationConfig::method`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Calibration<'a> {
    /// Push-pull through the sensor model.
    PushPull {
        /// What is poked.
        poke: Poke,
        /// Poke amplitude, surface m.
        amplitude_m: f64,
        /// Calibration slope noise, RMS rad.
        noise_rad: f64,
        /// Seed of that noise.
        seed: u64,
    },
    /// Measured matrices in this FITS file.
    Measured {
        /// File with HDUs `H_T` and `H_W`.
        file: &'a Path,
    },
}

/// Reconstructor variants of eq. H (TOML `"least-squares"`, `"tsvd"`, `"tikhonov"`, `"map"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum ReconstructorKind {
    /// P = I, Q = 0.
    #[default]
    LeastSquares,
    /// Truncated SVD: singular values below `threshold` × the largest are dropped.
    Tsvd,
    /// Q = λ·λ_max(HᵀH)·I.
    Tikhonov,
    /// Minimum variance / MAP: P = (σ² I)⁻¹ from `sensor.slope_noise_rad`, Q = Kolmogorov covariance⁻¹ of
    /// the modes at the atmosphere's r0.
    Map,
}

/// `[reconstructor]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct ReconstructorConfig {
    /// Which variant. Default least squares.
    #[serde(default)]
    pub kind: ReconstructorKind,
    /// TSVD only (required there): relative singular-value cut-off, in (0, 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub threshold: Option<f64>,
    /// Tikhonov only (required there): λ relative to the largest eigenvalue of HᵀH, > 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lambda: Option<f64>,
    /// Actuator penalty on the waffle pattern, relative to λ_max(HᵀH), ≥ 0. Default 0.
    #[serde(default)]
    pub waffle_penalty: f64,
    /// Actuator penalty on piston, relative to λ_max(HᵀH), ≥ 0. Default 0.
    #[serde(default)]
    pub piston_penalty: f64,
}

/// A validated reconstructor choice, from [`SystemConfig::reconstructor_method`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reconstructor {
    /// P = I, Q = 0.
    LeastSquares,
    /// Truncated SVD with this relative threshold.
    Tsvd {
        /// Relative singular-value cut-off.
        threshold: f64,
    },
    /// Q = λ·λ_max(HᵀH)·I.
    Tikhonov {
        /// Relative weight.
        lambda: f64,
    },
    /// MAP with this slope noise and turbulence.
    Map {
        /// Slope noise RMS, rad.
        noise_rad: f64,
        /// Fried parameter at 500 nm, m.
        r0_m: f64,
        /// Outer scale, m (∞ for Kolmogorov).
        l0_m: f64,
    },
}

/// `[control]`: the controller of eqs. filterState2, wooferState, tweeterState with the leak γ and gain g
/// of the stability section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlConfig {
    /// Crossover low-pass pole α, in [0, 1). Default: β (the paper matches α to the woofer).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alpha: Option<f64>,
    /// Woofer lag β, in [0, 1). Default exp(−T/τ) from `woofer.time_constant_s` and `rate_hz`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub beta: Option<f64>,
    /// Integrator leak γ (of the tweeter, and of the woofer unless `gamma_woofer`), in [0, 1] (`control::ranges::LEAK`).
    pub gamma: f64,
    /// Loop gain g (of the tweeter, and of the woofer unless `gain_woofer`), in [0, 4] (`control::ranges::GAIN`; stability is the closed-loop analysis's answer).
    pub gain: f64,
    /// Woofer integrator leak, in [0, 1]. Default `gamma`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gamma_woofer: Option<f64>,
    /// Woofer loop gain, in [0, 4]. Default `gain`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain_woofer: Option<f64>,
    /// Frames of delay beyond the paper's one (0 to 64, `control::ranges::MAX_DELAY`). Default 0.
    #[serde(default)]
    pub delay_frames: u32,
    /// Frame rate 1/T, Hz (> 0).
    pub rate_hz: f64,
}

/// The controller parameters with every default resolved, from [`SystemConfig::control_params`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlParams {
    /// Crossover pole α.
    pub alpha: f64,
    /// Woofer lag β.
    pub beta: f64,
    /// Tweeter leak γ.
    pub gamma: f64,
    /// Tweeter gain g.
    pub gain: f64,
    /// Woofer leak.
    pub gamma_woofer: f64,
    /// Woofer gain.
    pub gain_woofer: f64,
    /// Extra frames of delay.
    pub delay_frames: u32,
    /// Frame rate, Hz.
    pub rate_hz: f64,
    /// Frame period T = 1/rate, s.
    pub period_s: f64,
}

/// `[atmosphere]`: frozen-flow turbulence layers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AtmosphereConfig {
    /// Fried parameter at 500 nm, m (> 0).
    pub r0_m: f64,
    /// Outer scale L0, m (> 0; `inf` for pure Kolmogorov). Default inf.
    #[serde(default = "infinite")]
    pub l0_m: f64,
    /// Seed of the phase screens. Default 1.
    #[serde(default = "one")]
    pub seed: u64,
    /// The layers (at least one); their weights sum to 1.
    pub layers: Vec<LayerConfig>,
}

fn infinite() -> f64 {
    f64::INFINITY
}

fn one() -> u64 {
    1
}

/// `[[atmosphere.layers]]`: one turbulent layer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LayerConfig {
    /// Fraction of the total Cn² in this layer, in (0, 1]; the layers' weights sum to 1.
    pub weight: f64,
    /// Altitude, m (≥ 0). Default 0.
    #[serde(default)]
    pub altitude_m: f64,
    /// Wind speed, m/s (≥ 0).
    pub wind_speed_mps: f64,
    /// Wind direction from +x, degrees. Default 0.
    #[serde(default)]
    pub direction_deg: f64,
}

impl SystemConfig {
    /// Parses and validates a TOML system description. `source_name` (a file name or preset name) is
    /// used in error messages; relative FITS paths are taken from the working folder.
    pub fn from_toml_str(text: &str, source_name: &str) -> Result<Self> {
        Self::parse(text, source_name, None)
    }

    /// Reads, parses and validates a TOML file. Relative FITS paths in it are taken from its folder.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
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
        let rebase = |p: &mut Option<PathBuf>| {
            if let Some(path) = p.as_mut()
                && path.is_relative()
            {
                *path = base.join(&*path);
            }
        };
        rebase(&mut self.tweeter.influence.file);
        rebase(&mut self.woofer.influence.file);
        rebase(&mut self.sensor.calibration.file);
    }

    /// Checks every key and every size relation; `file` names the source in errors. Called by the loaders.
    pub fn validate(&self, file: &str) -> Result<()> {
        let v = Check { file };
        let t = &self.telescope;
        v.positive("telescope.diameter_m", t.diameter_m)?;
        v.at_least("telescope.obstruction_m", t.obstruction_m, 0.0)?;
        if t.obstruction_m >= t.diameter_m {
            return Err(v.err(
                "telescope.obstruction_m",
                t.obstruction_m,
                format!(
                    "must be smaller than telescope.diameter_m = {} m",
                    t.diameter_m
                ),
            ));
        }
        if let Some(s) = &t.spiders {
            v.int_range("telescope.spiders.count", s.count as usize, 1, 16)?;
            v.positive("telescope.spiders.width_m", s.width_m)?;
            if s.width_m >= t.diameter_m {
                return Err(v.err(
                    "telescope.spiders.width_m",
                    s.width_m,
                    format!(
                        "must be smaller than telescope.diameter_m = {} m",
                        t.diameter_m
                    ),
                ));
            }
            v.finite("telescope.spiders.angle_deg", s.angle_deg)?;
        }

        v.int_range("pupil.grid", self.pupil.grid, 8, 2048)?;

        self.validate_mirror(&v, "tweeter", &self.tweeter)?;
        self.validate_mirror(&v, "woofer", &self.woofer)?;

        let s = &self.sensor;
        v.int_range("sensor.subapertures_across", s.subapertures_across, 2, 512)?;
        if self.pupil.grid < 2 * s.subapertures_across {
            return Err(v.err(
                "pupil.grid",
                self.pupil.grid,
                format!(
                    "gives {:.2} points per subaperture with sensor.subapertures_across = {}; at least 2 are \
                     needed (pupil.grid ≥ {})",
                    self.pupil.grid as f64 / s.subapertures_across as f64,
                    s.subapertures_across,
                    2 * s.subapertures_across
                ),
            ));
        }
        if !(s.valid_fraction > 0.0 && s.valid_fraction <= 1.0) {
            return Err(v.err(
                "sensor.valid_fraction",
                s.valid_fraction,
                "must be in (0, 1]",
            ));
        }
        v.at_least("sensor.slope_noise_rad", s.slope_noise_rad, 0.0)?;
        self.validate_calibration(&v)?;

        self.validate_modes(&v)?;
        self.validate_reconstructor(&v)?;
        self.validate_control(&v)?;
        if let Some(l) = &self.sensor.lenslets {
            v.positive("sensor.lenslets.wavelength_m", l.wavelength_m)?;
            v.int_range(
                "sensor.lenslets.pixels_per_subaperture",
                l.pixels_per_subaperture,
                2,
                64,
            )?;
            if let Some(p) = l.pixel_scale_arcsec {
                v.positive("sensor.lenslets.pixel_scale_arcsec", p)?;
            }
            if let Some(m) = l.magnitude {
                v.finite("sensor.lenslets.magnitude", m)?;
            }
            v.positive("sensor.lenslets.bandwidth_m", l.bandwidth_m)?;
            if !(l.throughput > 0.0 && l.throughput <= 1.0) {
                return Err(v.err(
                    "sensor.lenslets.throughput",
                    l.throughput,
                    "must be in (0, 1]",
                ));
            }
            v.at_least(
                "sensor.lenslets.read_noise_electrons",
                l.read_noise_electrons,
                0.0,
            )?;
            if !["cog", "thresholded", "weighted"].contains(&l.centroid.as_str()) {
                return Err(v.err(
                    "sensor.lenslets.centroid",
                    format!("\"{}\"", l.centroid),
                    "must be one of cog, thresholded, weighted",
                ));
            }
            if let Some(p) = l.centroid_parameter {
                v.positive("sensor.lenslets.centroid_parameter", p)?;
            }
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
            validate_atmosphere(&v, a)?;
        }
        Ok(())
    }

    fn validate_mirror(&self, v: &Check, name: &str, m: &MirrorConfig) -> Result<()> {
        let key = |k: &str| format!("{name}.{k}");
        v.int_range(&key("actuators_across"), m.actuators_across, 2, 256)?;
        v.positive(&key("pitch_m"), m.pitch_m)?;
        v.positive(&key("stroke_m"), m.stroke_m)?;
        v.at_least(&key("time_constant_s"), m.time_constant_s, 0.0)?;
        let n = m.actuators_across;
        match m.layout {
            Layout::SquareMinusCorners => {
                let k = m.removed_per_corner;
                let Some(side) = triangular_side(k) else {
                    return Err(v.err(
                        &key("removed_per_corner"),
                        k,
                        "must be a triangular number 1, 3, 6, 10, ... (a symmetric staircase cut)",
                    ));
                };
                if side == 0 || 2 * side > n {
                    return Err(v.err(
                        &key("removed_per_corner"),
                        k,
                        format!(
                            "must be at least 1 and the cuts must not meet: a staircase of {side} rows fits \
                             only up to {} rows on a grid {n} across",
                            n / 2
                        ),
                    ));
                }
            }
            _ if m.removed_per_corner != 0 => {
                return Err(v.err(
                    &key("removed_per_corner"),
                    m.removed_per_corner,
                    format!(
                        "only applies to layout = \"square-minus-corners\" (this mirror is \"{}\")",
                        m.layout
                    ),
                ));
            }
            _ => {}
        }
        let covered = m.covered_diameter_m();
        let d = self.telescope.diameter_m;
        if covered < d * (1.0 - 1e-9) {
            return Err(v.err(
                &key("pitch_m"),
                m.pitch_m,
                format!(
                    "the {} actuators ({n} across, {}) cover a disk of only {covered:.4} m, less than \
                     telescope.diameter_m = {d} m; pitch_m must be at least {:.6} m",
                    m.actuator_count(),
                    m.layout,
                    m.pitch_m * d / covered
                ),
            ));
        }
        let inf = &m.influence;
        match inf.kind {
            InfluenceKind::Gaussian => {
                let Some(c) = inf.coupling else {
                    return Err(v.err(
                        &key("influence.coupling"),
                        "(missing)",
                        "required for kind = \"gaussian\": the height at one pitch, in (0, 1)",
                    ));
                };
                if !(c > 0.0 && c < 1.0) {
                    return Err(v.err(&key("influence.coupling"), c, "must be in (0, 1)"));
                }
                if let Some(f) = &inf.file {
                    return Err(v.err(
                        &key("influence.file"),
                        f.display(),
                        "only applies to kind = \"measured\"",
                    ));
                }
            }
            InfluenceKind::Measured => {
                let Some(f) = &inf.file else {
                    return Err(v.err(
                        &key("influence.file"),
                        "(missing)",
                        "required for kind = \"measured\": a FITS cube n_act × N × N",
                    ));
                };
                if !f.is_file() {
                    return Err(v.err(&key("influence.file"), f.display(), "no such file"));
                }
                let want = [m.actuator_count(), self.pupil.grid, self.pupil.grid];
                check_cube(v, &key("influence.file"), f, want, name)?;
                if let Some(c) = inf.coupling {
                    return Err(v.err(
                        &key("influence.coupling"),
                        c,
                        "only applies to kind = \"gaussian\"",
                    ));
                }
            }
        }
        Ok(())
    }

    fn validate_calibration(&self, v: &Check) -> Result<()> {
        let c = &self.sensor.calibration;
        match c.kind {
            CalibrationKind::PushPull => {
                if let Some(f) = &c.file {
                    return Err(v.err(
                        "sensor.calibration.file",
                        f.display(),
                        "only applies to kind = \"measured\"",
                    ));
                }
                if let Some(a) = c.amplitude_m {
                    v.positive("sensor.calibration.amplitude_m", a)?;
                }
                let a = c.amplitude_m.unwrap_or(DEFAULT_POKE_M);
                let limit = self.tweeter.stroke_m.min(self.woofer.stroke_m);
                if a > limit {
                    return Err(v.err(
                        "sensor.calibration.amplitude_m",
                        a,
                        format!(
                            "must be within both strokes (tweeter.stroke_m = {}, woofer.stroke_m = {})",
                            self.tweeter.stroke_m, self.woofer.stroke_m
                        ),
                    ));
                }
                if let Some(n) = c.noise_rad {
                    v.at_least("sensor.calibration.noise_rad", n, 0.0)?;
                }
            }
            CalibrationKind::Measured => {
                let Some(f) = &c.file else {
                    return Err(v.err(
                        "sensor.calibration.file",
                        "(missing)",
                        "required for kind = \"measured\": a FITS file with HDUs H_T and H_W",
                    ));
                };
                if !f.is_file() {
                    return Err(v.err("sensor.calibration.file", f.display(), "no such file"));
                }
                check_interaction_file(v, f, &self.modes)?;
                for (k, set) in [
                    ("poke", c.poke.is_some()),
                    ("amplitude_m", c.amplitude_m.is_some()),
                    ("noise_rad", c.noise_rad.is_some()),
                    ("seed", c.seed.is_some()),
                ] {
                    if set {
                        return Err(v.err(
                            &format!("sensor.calibration.{k}"),
                            "(set)",
                            "only applies to kind = \"push-pull\"",
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    fn validate_modes(&self, v: &Check) -> Result<()> {
        let max_slopes = 2 * self.sensor.subapertures_across * self.sensor.subapertures_across;
        for (name, b, mirror) in [
            ("tweeter", &self.modes.tweeter, &self.tweeter),
            ("woofer", &self.modes.woofer, &self.woofer),
        ] {
            let acts = mirror.actuator_count();
            if b.count.is_some() && b.threshold.is_some() {
                return Err(v.err(
                    &format!("modes.{name}.threshold"),
                    b.threshold.unwrap_or_default(),
                    "give count or threshold, not both",
                ));
            }
            if let Some(n) = b.count {
                if n == 0 || n > acts {
                    return Err(v.err(
                        &format!("modes.{name}.count"),
                        n,
                        format!("must be in [1, {acts}]: the {name} has {acts} actuators, so it cannot have more modes"),
                    ));
                }
                if n > max_slopes {
                    return Err(v.err(
                        &format!("modes.{name}.count"),
                        n,
                        format!(
                            "must not exceed the {max_slopes} slopes of a {0} × {0} sensor",
                            self.sensor.subapertures_across
                        ),
                    ));
                }
            }
            if let Some(t) = b.threshold {
                if b.basis == Basis::Zernike {
                    return Err(v.err(
                        &format!("modes.{name}.threshold"),
                        t,
                        "Zernike modes have no eigenvalues: give count",
                    ));
                }
                if !(t > 0.0 && t < 1.0) {
                    return Err(v.err(&format!("modes.{name}.threshold"), t, "must be in (0, 1)"));
                }
            }
            if b.basis == Basis::Kl && self.atmosphere.is_none() {
                return Err(v.err(
                    &format!("modes.{name}.basis"),
                    "\"kl\"",
                    "KL modes need an [atmosphere] section (r0, L0)",
                ));
            }
        }
        if let (Some(nw), Some(nt)) = (self.modes.woofer.count, self.modes.tweeter.count)
            && nw > nt
        {
            return Err(v.err(
                "modes.woofer.count",
                nw,
                format!("must not exceed modes.tweeter.count = {nt}: the woofer's modes must be a subset of the tweeter's"),
            ));
        }
        Ok(())
    }

    fn validate_reconstructor(&self, v: &Check) -> Result<()> {
        let r = &self.reconstructor;
        let only = |k: &str, kind: &str| {
            v.err(
                &format!("reconstructor.{k}"),
                "(set)",
                format!("only applies to kind = \"{kind}\""),
            )
        };
        match r.kind {
            ReconstructorKind::Tsvd => {
                let Some(t) = r.threshold else {
                    return Err(v.err(
                        "reconstructor.threshold",
                        "(missing)",
                        "required for kind = \"tsvd\": relative cut-off in (0, 1)",
                    ));
                };
                if !(t > 0.0 && t < 1.0) {
                    return Err(v.err("reconstructor.threshold", t, "must be in (0, 1)"));
                }
            }
            _ if r.threshold.is_some() => return Err(only("threshold", "tsvd")),
            _ => {}
        }
        match r.kind {
            ReconstructorKind::Tikhonov => {
                let Some(l) = r.lambda else {
                    return Err(v.err(
                        "reconstructor.lambda",
                        "(missing)",
                        "required for kind = \"tikhonov\": relative weight > 0",
                    ));
                };
                v.positive("reconstructor.lambda", l)?;
            }
            _ if r.lambda.is_some() => return Err(only("lambda", "tikhonov")),
            _ => {}
        }
        if r.kind == ReconstructorKind::Map {
            if self.atmosphere.is_none() {
                return Err(v.err("reconstructor.kind", "\"map\"", "the MAP reconstructor needs an [atmosphere] section (r0 for the mode covariance)"));
            }
            if self.sensor.slope_noise_rad <= 0.0 {
                return Err(v.err(
                    "sensor.slope_noise_rad",
                    self.sensor.slope_noise_rad,
                    "must be > 0 for reconstructor.kind = \"map\" (P is the inverse noise covariance)",
                ));
            }
        }
        v.at_least("reconstructor.waffle_penalty", r.waffle_penalty, 0.0)?;
        v.at_least("reconstructor.piston_penalty", r.piston_penalty, 0.0)?;
        Ok(())
    }

    fn validate_control(&self, v: &Check) -> Result<()> {
        let c = &self.control;
        use crate::control::ranges::{ALPHA, BETA, GAIN, LEAK, MAX_DELAY, RATE_HZ, Range};
        let within = |k: &str, x: f64, r: Range| {
            if r.contains(x) {
                Ok(())
            } else {
                Err(v.err(k, x, r.allowed()))
            }
        };
        within("control.rate_hz", c.rate_hz, RATE_HZ)?;
        if let Some(a) = c.alpha {
            within("control.alpha", a, ALPHA)?;
        }
        if let Some(b) = c.beta {
            within("control.beta", b, BETA)?;
        }
        within("control.gamma", c.gamma, LEAK)?;
        within("control.gain", c.gain, GAIN)?;
        if let Some(g) = c.gamma_woofer {
            within("control.gamma_woofer", g, LEAK)?;
        }
        if let Some(g) = c.gain_woofer {
            within("control.gain_woofer", g, GAIN)?;
        }
        v.int_range(
            "control.delay_frames",
            c.delay_frames as usize,
            0,
            MAX_DELAY,
        )?;
        Ok(())
    }

    /// The controller parameters with defaults resolved: β = exp(−T/τ_woofer) unless given (0 when τ = 0),
    /// α = β unless given, woofer leak and gain = the tweeter's unless given.
    pub fn control_params(&self) -> ControlParams {
        let c = &self.control;
        let period_s = 1.0 / c.rate_hz;
        let tau = self.woofer.time_constant_s;
        let beta = c.beta.unwrap_or(if tau > 0.0 {
            (-period_s / tau).exp()
        } else {
            0.0
        });
        ControlParams {
            alpha: c.alpha.unwrap_or(beta),
            beta,
            gamma: c.gamma,
            gain: c.gain,
            gamma_woofer: c.gamma_woofer.unwrap_or(c.gamma),
            gain_woofer: c.gain_woofer.unwrap_or(c.gain),
            delay_frames: c.delay_frames,
            rate_hz: c.rate_hz,
            period_s,
        }
    }

    /// The validated reconstructor choice with its parameters.
    pub fn reconstructor_method(&self) -> Reconstructor {
        let r = &self.reconstructor;
        match r.kind {
            ReconstructorKind::LeastSquares => Reconstructor::LeastSquares,
            ReconstructorKind::Tsvd => Reconstructor::Tsvd {
                threshold: r.threshold.unwrap_or(f64::NAN),
            },
            ReconstructorKind::Tikhonov => Reconstructor::Tikhonov {
                lambda: r.lambda.unwrap_or(f64::NAN),
            },
            ReconstructorKind::Map => {
                let (r0_m, l0_m) = self
                    .atmosphere
                    .as_ref()
                    .map_or((f64::NAN, f64::NAN), |a| (a.r0_m, a.l0_m));
                Reconstructor::Map {
                    noise_rad: self.sensor.slope_noise_rad,
                    r0_m,
                    l0_m,
                }
            }
        }
    }

    /// The default tweeter mode count for a sensor with `valid_slopes` slopes: half of them (at least 1),
    /// capped at the tweeter's actuator count.
    pub fn default_tweeter_modes(&self, valid_slopes: usize) -> usize {
        (valid_slopes / 2).clamp(1, self.tweeter.actuator_count())
    }
}

/// Default push-pull poke amplitude, surface m.
pub const DEFAULT_POKE_M: f64 = 1e-7;

impl CalibrationConfig {
    /// The validated calibration method with its defaults resolved.
    pub fn method(&self) -> Calibration<'_> {
        match (&self.kind, &self.file) {
            (CalibrationKind::Measured, Some(file)) => Calibration::Measured { file },
            _ => Calibration::PushPull {
                poke: self.poke.unwrap_or_default(),
                amplitude_m: self.amplitude_m.unwrap_or(DEFAULT_POKE_M),
                noise_rad: self.noise_rad.unwrap_or(0.0),
                seed: self.seed.unwrap_or(1),
            },
        }
    }
}

impl InfluenceConfig {
    /// The validated influence model (call on a validated configuration).
    pub fn model(&self) -> Influence<'_> {
        match (&self.kind, &self.file) {
            (InfluenceKind::Measured, Some(file)) => Influence::Measured { file },
            _ => Influence::Gaussian {
                coupling: self.coupling.unwrap_or(f64::NAN),
            },
        }
    }
}

impl BasisConfig {
    /// How this basis is truncated.
    pub fn truncation(&self) -> Truncation {
        match (self.count, self.threshold) {
            (Some(n), _) => Truncation::Count(n),
            (None, Some(t)) => Truncation::Threshold(t),
            (None, None) => Truncation::Default,
        }
    }
}

impl MirrorConfig {
    /// Actuator centres on the pupil, metres from the pupil centre, `[x, y]`. Order: the n × n grid
    /// row by row (y slowest, x fastest, both increasing), skipping actuators the layout removes. This is
    /// the actuator order of influence matrices and measured cubes.
    pub fn actuator_positions(&self) -> Vec<[f64; 2]> {
        let n = self.actuators_across;
        let c = (n as f64 - 1.0) / 2.0;
        let side = triangular_side(self.removed_per_corner).unwrap_or(0);
        let mut out = Vec::with_capacity(n * n);
        for j in 0..n {
            for i in 0..n {
                let keep = match self.layout {
                    Layout::Square => true,
                    Layout::SquareMinusCorners => {
                        let (a, b) = (i.min(n - 1 - i), j.min(n - 1 - j));
                        a + b >= side
                    }
                    Layout::Circular => {
                        let (x, y) = (i as f64 - c, j as f64 - c);
                        (x * x + y * y).sqrt() <= n as f64 / 2.0 + 1e-9
                    }
                };
                if keep {
                    out.push([(i as f64 - c) * self.pitch_m, (j as f64 - c) * self.pitch_m]);
                }
            }
        }
        out
    }

    /// Number of actuators the layout keeps.
    pub fn actuator_count(&self) -> usize {
        self.actuator_positions().len()
    }

    /// Diameter of the largest centred disk the actuators cover, m: the disk inscribed in the convex hull
    /// of the actuator centres, grown by half a pitch (each actuator covers one pitch). n × pitch for a
    /// square grid.
    pub fn covered_diameter_m(&self) -> f64 {
        let hull = convex_hull(self.actuator_positions());
        if hull.len() < 3 {
            return 0.0;
        }
        let mut r = f64::INFINITY;
        for k in 0..hull.len() {
            let (p, q) = (hull[k], hull[(k + 1) % hull.len()]);
            let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
            let len = (dx * dx + dy * dy).sqrt();
            // Distance from the origin to the edge's line.
            r = r.min((p[0] * dy - p[1] * dx).abs() / len);
        }
        2.0 * (r + self.pitch_m / 2.0)
    }
}

/// The side t of a staircase of k = t(t+1)/2 actuators, if k is triangular.
fn triangular_side(k: usize) -> Option<usize> {
    let mut t = 0;
    while t * (t + 1) / 2 < k {
        t += 1;
    }
    (t * (t + 1) / 2 == k).then_some(t)
}

/// Andrew's monotone chain; counter-clockwise, no collinear points.
fn convex_hull(mut pts: Vec<[f64; 2]>) -> Vec<[f64; 2]> {
    pts.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| {
        (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    };
    let mut hull: Vec<[f64; 2]> = Vec::with_capacity(2 * pts.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &[f64; 2]>> = if pass == 0 {
            Box::new(pts.iter())
        } else {
            Box::new(pts.iter().rev())
        };
        for &p in iter {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 1e-12
            {
                hull.pop();
            }
            hull.push(p);
        }
        hull.pop();
    }
    hull
}

fn shape_text(shape: &[usize]) -> String {
    shape
        .iter()
        .map(|n| n.to_string())
        .collect::<Vec<_>>()
        .join(" × ")
}

/// A measured influence cube must hold actuators × grid × grid (read from its headers only).
fn check_cube(v: &Check, key: &str, f: &Path, want: [usize; 3], mirror: &str) -> Result<()> {
    let shapes = crate::io::fits::image_shapes(f)
        .map_err(|e| v.err(key, f.display(), format!("cannot be read: {e}")))?;
    match shapes.iter().find(|(_, s)| s.len() == 3) {
        Some((_, s)) if s[..] == want => Ok(()),
        Some((hdu, s)) => Err(v.err(
            key,
            f.display(),
            format!(
                "its cube {hdu} is {}; the {mirror} needs {} ({mirror} actuators × pupil.grid × \
                 pupil.grid)",
                shape_text(s),
                shape_text(&want)
            ),
        )),
        None => Err(v.err(
            key,
            f.display(),
            "holds no 3-D image HDU (actuators × N × N)",
        )),
    }
}

/// A measured calibration file must hold 2-D `H_T` and `H_W` with as many slopes each, and as many
/// columns as the configured mode counts (where given).
fn check_interaction_file(v: &Check, f: &Path, modes: &ModesConfig) -> Result<()> {
    let key = "sensor.calibration.file";
    let shapes = crate::io::fits::image_shapes(f)
        .map_err(|e| v.err(key, f.display(), format!("cannot be read: {e}")))?;
    let mut rows = None;
    for (hdu, count) in [("H_T", modes.tweeter.count), ("H_W", modes.woofer.count)] {
        let Some((_, s)) = shapes.iter().find(|(n, _)| n.eq_ignore_ascii_case(hdu)) else {
            return Err(v.err(
                key,
                f.display(),
                format!("has no HDU {hdu} (slopes × modes)"),
            ));
        };
        let &[r, c] = &s[..] else {
            return Err(v.err(
                key,
                f.display(),
                format!("HDU {hdu} is {}, not slopes × modes", shape_text(s)),
            ));
        };
        if let Some(n) = count
            && n != c
        {
            let mirror = if hdu == "H_T" { "tweeter" } else { "woofer" };
            return Err(v.err(
                key,
                f.display(),
                format!("HDU {hdu} is {r} × {c}: {c} modes, but modes.{mirror}.count = {n}"),
            ));
        }
        match rows {
            Some(r0) if r0 != r => {
                return Err(v.err(
                    key,
                    f.display(),
                    format!("H_T has {r0} slopes but H_W has {r}: they must be measured on the same sensor"),
                ));
            }
            _ => rows = Some(r),
        }
    }
    Ok(())
}

fn validate_atmosphere(v: &Check, a: &AtmosphereConfig) -> Result<()> {
    v.positive("atmosphere.r0_m", a.r0_m)?;
    if a.l0_m.is_nan() || a.l0_m <= 0.0 {
        return Err(v.err(
            "atmosphere.l0_m",
            a.l0_m,
            "must be > 0 (inf for pure Kolmogorov)",
        ));
    }
    if a.layers.is_empty() {
        return Err(v.err(
            "atmosphere.layers",
            "[]",
            "give at least one [[atmosphere.layers]]",
        ));
    }
    let mut sum = 0.0;
    for (i, l) in a.layers.iter().enumerate() {
        let key = |k: &str| format!("atmosphere.layers[{i}].{k}");
        if !(l.weight > 0.0 && l.weight <= 1.0) {
            return Err(v.err(&key("weight"), l.weight, "must be in (0, 1]"));
        }
        sum += l.weight;
        v.at_least(&key("altitude_m"), l.altitude_m, 0.0)?;
        v.at_least(&key("wind_speed_mps"), l.wind_speed_mps, 0.0)?;
        v.finite(&key("direction_deg"), l.direction_deg)?;
    }
    if (sum - 1.0).abs() > 1e-3 {
        return Err(v.err(
            "atmosphere.layers",
            format!("weights summing to {sum}"),
            "the layers' weights must sum to 1",
        ));
    }
    Ok(())
}

/// Builds [`Error::Config`] for one file.
struct Check<'a> {
    file: &'a str,
}

impl Check<'_> {
    fn err(&self, key: &str, value: impl std::fmt::Display, allowed: impl Into<String>) -> Error {
        Error::Config {
            file: self.file.to_string(),
            key: key.to_string(),
            value: value.to_string(),
            allowed: allowed.into(),
        }
    }

    fn finite(&self, key: &str, x: f64) -> Result<()> {
        if x.is_finite() {
            Ok(())
        } else {
            Err(self.err(key, x, "must be a finite number"))
        }
    }

    fn positive(&self, key: &str, x: f64) -> Result<()> {
        if x > 0.0 && x.is_finite() {
            Ok(())
        } else {
            Err(self.err(key, x, "must be a finite number > 0"))
        }
    }

    fn at_least(&self, key: &str, x: f64, min: f64) -> Result<()> {
        if x >= min && x.is_finite() {
            Ok(())
        } else {
            Err(self.err(key, x, format!("must be a finite number ≥ {min}")))
        }
    }

    fn int_range(&self, key: &str, n: usize, lo: usize, hi: usize) -> Result<()> {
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
        assert_eq!(p.alpha, p.beta);
        assert_eq!((p.gamma_woofer, p.gain_woofer), (0.99, 0.4));
        assert_eq!(p.period_s, 1e-3);
        assert_eq!(
            cfg.reconstructor_method(),
            Reconstructor::Tsvd { threshold: 1e-3 }
        );
        assert_eq!(
            cfg.sensor.calibration.method(),
            Calibration::PushPull {
                poke: Poke::Modes,
                amplitude_m: 1e-7,
                noise_rad: 0.0,
                seed: 1
            }
        );
        assert_eq!(
            cfg.tweeter.influence.model(),
            Influence::Gaussian { coupling: 0.15 }
        );
        assert_eq!(cfg.modes.tweeter.truncation(), Truncation::Count(200));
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
            ("r0_m = 0.12", "r0_m = 0.0", "atmosphere.r0_m", "> 0"),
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
        assert_eq!(
            cfg.reconstructor_method(),
            Reconstructor::Map {
                noise_rad: 1e-7,
                r0_m: 0.12,
                l0_m: 30.0
            }
        );
    }

    #[test]
    fn layouts_count_and_cover_as_documented() {
        let m = |layout, n, k| MirrorConfig {
            layout,
            actuators_across: n,
            removed_per_corner: k,
            pitch_m: 1.0,
            stroke_m: 1.0,
            time_constant_s: 0.0,
            influence: InfluenceConfig {
                kind: InfluenceKind::Gaussian,
                coupling: Some(0.2),
                file: None,
            },
        };
        assert_eq!(m(Layout::Square, 32, 0).actuator_count(), 1024);
        assert_eq!(m(Layout::SquareMinusCorners, 8, 3).actuator_count(), 52);
        assert_eq!(m(Layout::SquareMinusCorners, 8, 1).actuator_count(), 60);
        assert_eq!(m(Layout::Circular, 8, 0).actuator_count(), 52);
        assert!((m(Layout::Square, 32, 0).covered_diameter_m() - 32.0).abs() < 1e-12);
        // 8 × 8 minus 3 per corner: the cut's edge x + y = 5 pitches lies 5/√2 from the centre, farther
        // than the 3.5 pitches of the sides, so the sides limit: 2 (3.5 + 0.5) = 8.
        assert!((m(Layout::SquareMinusCorners, 8, 3).covered_diameter_m() - 8.0).abs() < 1e-12);
        // 8 × 8 minus 6 per corner: the cut edge x + y = 4 lies 4/√2 = 2.83 from the centre.
        let d = m(Layout::SquareMinusCorners, 8, 6).covered_diameter_m();
        assert!((d - 2.0 * (4.0 / 2f64.sqrt() + 0.5)).abs() < 1e-12, "{d}");
        let pos = m(Layout::Square, 3, 0).actuator_positions();
        assert_eq!(pos[0], [-1.0, -1.0]);
        assert_eq!(pos[1], [0.0, -1.0], "x fastest");
        assert_eq!(triangular_side(6), Some(3));
        assert_eq!(triangular_side(5), None);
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
            cfg.tweeter.influence.model(),
            Influence::Measured {
                file: &dir.path().join("cube.fits")
            }
        );
        std::fs::write(&path, with("gain = 0.4", "gain = -1.0")).unwrap();
        let e = SystemConfig::load(&path).unwrap_err().to_string();
        assert!(
            e.starts_with(&format!("{}: control.gain = -1", path.display())),
            "{e}"
        );
        let e = SystemConfig::load(&dir.path().join("none.toml")).unwrap_err();
        assert!(matches!(e, Error::Io { .. }), "{e}");
    }
}
