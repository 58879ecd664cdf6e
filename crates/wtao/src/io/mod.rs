//! Files in and out.
//!
//! - [`aot`]: ESO AOT telemetry files (aotpy reads them);
//! - [`fits`]: design files, measured influence cubes and interaction matrices in FITS;
//! - [`telemetry`]: a bounded ring of every frame, drained to a file by its own thread;
//! - [`output`]: files written atomically.

pub mod aot;
pub mod fits;
pub mod output;
pub mod telemetry;
