//! Files in and out.
//!
//! - [`aot`]: ESO AOT telemetry files (aotpy reads them);
//! - [`fits`]: design files, measured influence cubes and interaction matrices in FITS;
//! - [`telemetry`]: a bounded ring of every frame, drained to a file by its own thread;
//! - [`output`]: files written atomically;
//! - [`stream`]: ImageStreamIO 2.00 shared-memory streams, the camera and mirror links of a bench.

pub mod aot;
pub mod fits;
mod mapping_guard;
pub mod output;
pub mod same_file;
pub mod stream;
pub mod telemetry;
