//! Runs the real-time step benchmark and prints the report as JSON (what `wtao bench rtc` wraps).
//!
//! `cargo run --release -p wtao --example bench_rtc -- [shaneao|elt-like] [frames] [threads] [f32|f16|i16|bf16] [telemetry-file]`
//! (a telemetry file ending in `.fits` is a FITS binary table, any other a wtao binary file)

use std::path::Path;

use wtao::io::telemetry::{BinarySink, FitsSink, TelemetrySink};
use wtao::rtc::Shape;
use wtao::rtc::bench::{BenchConfig, run};

fn main() -> wtao::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let arg = |i: usize, default: &str| args.get(i).cloned().unwrap_or_else(|| default.into());
    let shape = match arg(0, "shaneao").as_str() {
        "shaneao" => Shape::shaneao(),
        "elt-like" => Shape::elt_like(),
        other => {
            return Err(wtao::Error::invalid(
                "preset",
                other,
                "must be shaneao or elt-like",
            ));
        }
    };
    let frames = arg(1, "10000")
        .parse()
        .map_err(|_| wtao::Error::invalid("frames", arg(1, ""), "must be a count"))?;
    let mut cfg = BenchConfig::new(shape, frames);
    cfg.threads = arg(2, "1")
        .parse()
        .map_err(|_| wtao::Error::invalid("threads", arg(2, ""), "must be a count"))?;
    cfg.precision = arg(3, "f32").parse()?;
    let sink: Option<Box<dyn TelemetrySink>> = match args.get(4) {
        Some(p) if p.ends_with(".fits") => Some(Box::new(FitsSink::new(Path::new(p))?)),
        Some(p) => Some(Box::new(BinarySink::new(Path::new(p))?)),
        None => None,
    };
    let report = run(&cfg, sink)?;
    println!(
        "{}",
        serde_json::to_string(&report).expect("a report serialises")
    );
    Ok(())
}
