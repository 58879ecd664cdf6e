//! The optical train: the sampled pupil, the two deformable mirrors, and the science image.
//!
//! - [`pupil`]: the aperture sampled on a grid, with integrals over it as weighted sums;
//! - [`mirror`]: actuator layouts, sparse influence functions, stroke, the reflection factor 2;
//! - [`misregistration`]: a mirror's shift, rotation and magnification on the pupil, and what a
//!   software bench does differently from its model;
//! - [`psf`]: long-exposure images by FFT, Strehl ratios and widths.

pub mod mirror;
pub mod misregistration;
pub mod psf;
pub mod pupil;
