//! A synthetic camera for timing a live loop: frames of small random slopes written to a WFS
//! stream at a fixed rate, so that `wtao run` can be timed at rates no simulation reaches.
//! The slopes (uniform in ±`amplitude` radians, fresh each frame) keep the controller's
//! integrators small, so the step does its full work without clipping.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crate::io::stream::{Datatype, Stream};
use crate::{Error, Result};

/// What a synthetic camera did.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct CameraReport {
    /// Frames written.
    pub written: u64,
    /// Ticks missed by more than half a period (the camera skipped to the next tick).
    pub late: u64,
    /// Wall time, seconds.
    pub seconds: f64,
}

/// Sleeps until shortly before `t`, then spins to it (the tick of a frame clock).
pub fn spin_until(t: Instant) {
    let now = Instant::now();
    if t > now + Duration::from_micros(200) {
        std::thread::sleep(t - now - Duration::from_micros(150));
    }
    while Instant::now() < t {
        std::hint::spin_loop();
    }
}

/// Writes `frames` frames of `slopes` random slopes to the float32 stream `name` in `dir`
/// (created `[slopes, 1]` if absent) at `rate_hz`, from frame 0 at the call, until `stop`.
pub fn run(
    dir: &Path,
    name: &str,
    slopes: usize,
    rate_hz: f64,
    frames: u64,
    amplitude: f32,
    stop: &AtomicBool,
) -> Result<CameraReport> {
    if !(rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= 1e5) {
        return Err(Error::invalid(
            "--rate",
            rate_hz,
            "must be in (0, 100000] Hz",
        ));
    }
    let mut s = Stream::open_or_create(dir, name, &[slopes, 1], Datatype::F32)?;
    let mut frame = vec![0f32; slopes];
    let mut rng = crate::rtc::bench::SplitMix(7);
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    let start = Instant::now();
    let (mut late, mut written, mut k) = (0, 0, 0u64);
    while written < frames && !stop.load(Ordering::Relaxed) {
        let mut tick = start + period.mul_f64(k as f64);
        // A camera keeps its cadence: a frame more than half a period late is not made up for,
        // the next one comes at the next tick.
        let now = Instant::now();
        if now > tick + period / 2 {
            late += 1;
            k = (now - start).div_duration_f64(period).ceil() as u64;
            tick = start + period.mul_f64(k as f64);
        }
        k += 1;
        for v in frame.iter_mut() {
            *v = amplitude * rng.uniform() as f32;
        }
        spin_until(tick);
        s.write(&frame)?;
        written += 1;
    }
    Ok(CameraReport {
        written,
        late,
        seconds: start.elapsed().as_secs_f64(),
    })
}
