//! Files in and out.
//!
//! - [`aot`]: ESO AOT telemetry files (aotpy reads them);
//! - [`design_file`]: the design file of `wtao design --out`, written and read in one place;
//! - [`fits`]: FITS images and keys; measured influence cubes and interaction matrices;
//! - [`telemetry`]: a bounded ring of every frame, drained to a file by its own thread;
//! - [`output`]: files written atomically;
//! - [`stream`]: ImageStreamIO 2.00 shared-memory streams, the camera and mirror links of a bench.

pub mod aot;
pub mod design_file;
pub mod fits;
mod mapping_guard;
pub mod output;
pub mod same_file;
pub mod stream;
pub mod telemetry;
