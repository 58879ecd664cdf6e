//! Files in and out.
//!
//! - [`fits`]: design files, measured influence cubes and interaction matrices in FITS;
//! - [`telemetry`]: a bounded ring of every frame, drained to a file by its own thread;
//! - [`output`]: files written atomically.

pub mod fits;
pub mod output;
pub mod telemetry;
