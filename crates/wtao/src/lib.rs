//! wtao: woofer-tweeter adaptive-optics control (Gavel & Norton, SPIE 2014).
//!
//! The library holds all physics, control and analysis; the `wtao` binary only parses, prints and
//! plots. Modules follow the pipeline of a woofer-tweeter system:
//!
//! - [`atmosphere`]: von Kármán phase screens (FFT with subharmonics, infinite frozen-flow strips)
//!   and layered turbulence sampled on the pupil;
//! - [`pupil`]: the sampled aperture, with integrals over it as weighted sums;
//! - [`mirror`]: actuator layouts, influence functions (sparse), stroke; the reflection factor 2;
//! - [`sensor`]: the geometric Shack-Hartmann as a sparse gradient operator;
//! - [`calibration`]: interaction matrices by push-pull pokes;
//! - [`zernike`], [`modes`]: modal bases (natural, Zernike, Karhunen–Loève), cross-fits, Gram–Schmidt;
//! - [`reconstructor`]: H† = (Q + HᵀPH)⁻¹HᵀP with least squares, TSVD, Tikhonov, MAP, penalties;
//! - [`design`]: the whole pipeline from a system description to the controller's matrices;
//! - [`control`]: the control law (integrators with leak and gain, the low-pass crossover);
//! - [`plant`]: the woofer's lag and the loop delay;
//! - [`stability`]: the closed-loop matrix T, its eigenvalues and their controllability;
//! - [`stability_map`]: the controllable spectral radius over a grid of two loop parameters;
//! - [`psf`]: long-exposure images by FFT, Strehl ratios and widths;
//! - [`simulation`]: the closed loop through turbulence, with the strategies compared and their metrics;
//! - [`response`]: step responses and frequency responses of a shared mode;
//! - [`config`], [`presets`]: the TOML system description, validated on load, and the built-in presets;
//! - [`fits`]: design files, measured influence cubes and interaction matrices in FITS;
//! - [`rtc`]: the real-time f32 controller (one stacked product per frame, guards, threads);
//! - [`telemetry`]: a bounded ring of every frame, drained to a file by its own thread;
//! - [`output`]: files written atomically.

pub mod atmosphere;
pub mod calibration;
pub mod config;
pub mod control;
pub mod design;
pub mod error;
pub mod fits;
pub mod mirror;
pub mod modes;
pub mod output;
pub mod plant;
pub mod presets;
pub mod psf;
pub mod pupil;
pub mod reconstructor;
pub mod response;
pub mod rtc;
pub mod sensor;
pub mod simulation;
pub mod stability;
pub mod stability_map;
pub mod telemetry;
pub mod zernike;

pub use error::{Error, Result};

/// Makes faer's decompositions run single-threaded (its default uses every core). Parallelism in
/// wtao is explicit and coarse: rayon over independent runs or grid points, never nested inside.
pub fn use_sequential_linear_algebra() {
    faer::set_global_parallelism(faer::Par::Seq);
}
