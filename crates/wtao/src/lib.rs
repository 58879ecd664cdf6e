//! wtao: woofer-tweeter adaptive-optics control (Gavel & Norton, SPIE 2014).
//!
//! The library holds all physics, control and analysis; the `wtao` binary only parses, prints and
//! plots. Its folders follow the block diagram of a woofer-tweeter system, light first:
//!
//! - [`atmosphere`]: von Kármán phase screens and frozen-flow layers sampled on the pupil;
//! - [`optics`]: the pupil, the two deformable mirrors (influence, stroke), the science PSF;
//! - [`modes`]: modal bases (natural, Zernike, Karhunen–Loève), cross-fits, Gram–Schmidt
//!   (eqs. A, M, C, CrossFit);
//! - [`sensing`]: the Shack-Hartmann (geometric and diffractive), calibration of H, the
//!   reconstructor H† (eq. H);
//! - [`design`]: the whole pipeline from a system description to the controller's matrices;
//! - [`control`]: the law (eqs. filterState2, wooferState, tweeterState), the plant, closed-loop
//!   stability (eq. overlapDynamics), responses and stability maps;
//! - [`rtc`]: the law in f32 as the real-time controller (one stacked product per frame, guards);
//! - [`live`]: the real-time controller on a bench, through ImageStreamIO streams (`wtao run`, `wtao ctl`);
//! - [`simulation`]: the closed loop through turbulence, its metrics and its report;
//! - [`config`]: the TOML system description, validated on load, and the built-in presets;
//! - [`io`]: FITS files, telemetry, atomic output, shared-memory streams;
//! - [`math`]: the small linear-algebra helpers the others share;
//! - [`simd`]: the instruction sets of the vectorised paths, a token only detection creates.
//!
//! Every `unsafe` block says why it is sound (`// SAFETY:`), which clippy enforces here.

#![deny(clippy::undocumented_unsafe_blocks)]

pub mod atmosphere;
pub mod calibrate;
pub mod config;
pub mod control;
pub mod design;
pub mod error;
pub mod identify;
pub mod io;
pub mod live;
pub mod math;
pub mod modes;
pub mod optics;
pub mod rtc;
pub mod sensing;
pub mod simd;
pub mod simulation;
mod spectrum;

pub use error::{Error, Result};

/// Sets the threads that wtao's large dense products and decompositions (the design, the
/// closed-loop spectrum) may use: the caller decides, once (1: sequential; faer's default is every
/// core). Each large product still runs on one thread below a size where splitting pays
/// ([`math::par_above`]); per-frame work (simulation, real time) never uses this: it takes its
/// threads from its own options.
pub fn set_threads(threads: usize) {
    faer::set_global_parallelism(if threads > 1 {
        faer::Par::rayon(threads)
    } else {
        faer::Par::Seq
    });
}
