//! Wavefront sensing: from the residual wavefront to slopes, and back to modes.
//!
//! - [`shack_hartmann`]: the geometric Shack-Hartmann as a sparse gradient operator;
//! - [`diffractive`]: the same sensor with lenslet spots on a detector, noise and centroiding;
//! - [`calibration`]: interaction matrices H_t, H_w by push-pull pokes, or measured ones;
//! - [`reconstructor`]: H† = (Q + HᵀPH)⁻¹HᵀP (eq. H) with least squares, TSVD, Tikhonov, MAP.

pub mod calibration;
pub mod diffractive;
mod poisson;
pub mod reconstructor;
pub mod shack_hartmann;
