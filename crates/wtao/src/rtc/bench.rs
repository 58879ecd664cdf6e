//! Latency, jitter and bandwidth of the real-time step on synthetic slopes (`wtao bench rtc`).
//!
//! [`run`] builds a [`RtController::synthetic`] of the given shape ([`run_controller`] takes any
//! controller, e.g. one read from a design file), steps it over N frames of
//! synthetic slopes (a fixed set of 64 vectors, cycled), times every step, and in the same run
//! measures the machine's read bandwidth with a STREAM-like read of the **same number of bytes on
//! the same threads** ([`read_bandwidth`]), alternating the two in two rounds so both see the same
//! machine state. The achieved bandwidth is the stored matrix's bytes over the median step time;
//! the ratio of the two says how close the step is to the memory limit.

use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::Serialize;

use super::kernel::{LINE, Line, Precision, read_sum};
use super::pool::{Job, Pool};
use super::{RtController, RtOptions, Shape, Strokes};
use crate::control::law::Gains;
use crate::io::telemetry::{
    FLAG_REJECTED, RecordLayout, Telemetry, TelemetrySink, TelemetrySummary,
};
use crate::{Error, Result};

/// A small, fast, seeded generator for synthetic matrices and slopes (not for physics).
pub(crate) struct SplitMix(pub(crate) u64);

impl SplitMix {
    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [−1, 1).
    pub(crate) fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }
}

/// What to benchmark.
#[derive(Clone, Debug, PartialEq)]
pub struct BenchConfig {
    /// The controller's sizes ([`Shape::shaneao`], [`Shape::elt_like`], …).
    pub shape: Shape,
    /// Timed frames (after a warm-up of min(N/10, 200) frames).
    pub frames: usize,
    /// Threads for the product and for the bandwidth read.
    pub threads: usize,
    /// Storage of the stacked matrix.
    pub precision: Precision,
    /// Seed of the synthetic matrix and slopes.
    pub seed: u64,
    /// Workers' spin time before they park.
    pub spin: Duration,
    /// Telemetry ring capacity in records, when a sink is given to [`run`].
    pub telemetry_capacity: usize,
}

/// Bytes the telemetry ring of [`BenchConfig::new`] may hold (its capacity is at most 4096 records).
pub const TELEMETRY_RING_BYTES: usize = 64 << 20;

impl BenchConfig {
    /// `frames` frames of `shape` on one thread, f32, seed 1, 1 ms spin, and a telemetry ring of
    /// 4096 records or what fits in [`TELEMETRY_RING_BYTES`] (at least 64 records), whichever is
    /// fewer.
    pub fn new(shape: Shape, frames: usize) -> Self {
        let record = 16 + 4 * (shape.slopes + shape.tweeter_actuators + shape.woofer_actuators);
        BenchConfig {
            shape,
            frames,
            threads: 1,
            precision: Precision::F32,
            seed: 1,
            spin: Duration::from_millis(1),
            telemetry_capacity: (TELEMETRY_RING_BYTES / record).clamp(64, 4096),
        }
    }
}

/// A latency distribution in microseconds.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct LatencyStats {
    /// Median.
    pub median_us: f64,
    /// 99th percentile.
    pub p99_us: f64,
    /// 99.9th percentile.
    pub p999_us: f64,
    /// Maximum.
    pub max_us: f64,
    /// Mean.
    pub mean_us: f64,
}

impl LatencyStats {
    /// The distribution of `ns` (nanoseconds; sorted in place). All zeros for an empty slice.
    pub fn from_ns(ns: &mut [u64]) -> LatencyStats {
        if ns.is_empty() {
            return LatencyStats {
                median_us: 0.0,
                p99_us: 0.0,
                p999_us: 0.0,
                max_us: 0.0,
                mean_us: 0.0,
            };
        }
        ns.sort_unstable();
        let q = |p: f64| ns[((ns.len() - 1) as f64 * p).round() as usize] as f64 * 1e-3;
        LatencyStats {
            median_us: q(0.5),
            p99_us: q(0.99),
            p999_us: q(0.999),
            max_us: ns[ns.len() - 1] as f64 * 1e-3,
            mean_us: ns.iter().sum::<u64>() as f64 / ns.len() as f64 * 1e-3,
        }
    }
}

/// The outcome of [`run`].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BenchReport {
    /// Slopes per frame.
    pub slopes: usize,
    /// Tweeter actuators.
    pub tweeter_actuators: usize,
    /// Woofer actuators.
    pub woofer_actuators: usize,
    /// Woofer modes.
    pub woofer_modes: usize,
    /// Timed frames.
    pub frames: usize,
    /// Threads of the product and of the bandwidth read.
    pub threads: usize,
    /// Matrix storage: "f32", "f16", "i16" or "bf16".
    pub precision: &'static str,
    /// Instruction set of the kernel.
    pub isa: &'static str,
    /// Bytes of the stored stacked matrix read per step.
    pub matrix_bytes: usize,
    /// The step's latency.
    #[serde(flatten)]
    pub latency: LatencyStats,
    /// Matrix bytes / median step time, in GB/s (10⁹ bytes per second).
    pub achieved_gbps: f64,
    /// Median bandwidth of a STREAM-like read of the same bytes on the same threads, in GB/s.
    pub memory_bandwidth_gbps: f64,
    /// achieved_gbps / memory_bandwidth_gbps.
    pub bandwidth_ratio: f64,
    /// Frames the controller rejected (non-finite slopes or result): commands held.
    pub rejected: u64,
    /// Tweeter actuator-frames clipped to stroke over the timed and warm-up frames.
    pub tweeter_clipped: u64,
    /// Woofer actuator-frames clipped to stroke.
    pub woofer_clipped: u64,
    /// Telemetry counts, when a sink was given.
    pub telemetry: Option<TelemetryCounts>,
    /// Every timed step's latency in µs, in frame order (for a histogram).
    #[serde(skip)]
    pub latencies_us: Vec<f64>,
}

/// Telemetry counts of a benchmark run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct TelemetryCounts {
    /// Records offered.
    pub recorded: u64,
    /// Records written by the sink.
    pub written: u64,
    /// Records dropped because the writer fell behind.
    pub dropped: u64,
}

impl From<TelemetrySummary> for TelemetryCounts {
    fn from(s: TelemetrySummary) -> Self {
        TelemetryCounts {
            recorded: s.recorded,
            written: s.written,
            dropped: s.dropped,
        }
    }
}

/// Runs the benchmark; with a `sink`, every frame is also recorded to telemetry (its time is not
/// part of the step's latency, which is what telemetry must not change).
pub fn run(cfg: &BenchConfig, sink: Option<Box<dyn TelemetrySink>>) -> Result<BenchReport> {
    if cfg.frames == 0 {
        return Err(Error::invalid("frames", 0, "must be at least 1"));
    }
    let gains = Gains::paper(0.82, 0.99, 0.4);
    let strokes = Strokes::uniform(cfg.shape, 10.0, 10.0);
    let mut options = RtOptions::new(0.82, 0);
    options.threads = cfg.threads;
    options.precision = cfg.precision;
    options.spin = cfg.spin;
    let rt = RtController::synthetic(cfg.shape, gains, strokes, options, cfg.seed)?;
    run_controller(rt, cfg, sink)
}

/// Runs the benchmark on a controller built by the caller (its shape, threads and precision are
/// the controller's; `cfg`'s are not used), with the slopes, frames, seed and telemetry of `cfg`.
pub fn run_controller(
    mut rt: RtController,
    cfg: &BenchConfig,
    sink: Option<Box<dyn TelemetrySink>>,
) -> Result<BenchReport> {
    if cfg.frames == 0 {
        return Err(Error::invalid("frames", 0, "must be at least 1"));
    }
    let shape = rt.shape();
    let threads = rt.threads();
    let mut rng = SplitMix(cfg.seed ^ 0x5EED);
    let slopes: Vec<Vec<f32>> = (0..64)
        .map(|_| {
            (0..shape.slopes)
                .map(|_| 0.1 * rng.uniform() as f32)
                .collect()
        })
        .collect();
    let mut telemetry = match sink {
        Some(s) => Some(Telemetry::start(
            RecordLayout {
                slopes: shape.slopes,
                tweeter: shape.tweeter_actuators,
                woofer: shape.woofer_actuators,
            },
            cfg.telemetry_capacity,
            s,
        )?),
        None => None,
    };
    let bytes = rt.matrix().bytes();
    let bw_reps = (cfg.frames / 4).clamp(5, 2000);
    let warmup = (cfg.frames / 10).min(200);
    let mut ns = Vec::with_capacity(cfg.frames);
    let mut bw = Vec::with_capacity(2 * bw_reps);
    let mut reader = StreamRead::new(bytes, threads, cfg.spin)?;
    let mut frame = 0u64;
    for round in 0..2 {
        bw.extend(reader.passes(bw_reps)?);
        let n = if round == 0 {
            cfg.frames / 2 + warmup
        } else {
            cfg.frames - cfg.frames / 2
        };
        for i in 0..n {
            let s = &slopes[frame as usize % slopes.len()];
            let t0 = Instant::now();
            rt.step(s)?;
            let dt = t0.elapsed().as_nanos() as u64;
            if round == 1 || i >= warmup {
                ns.push(dt);
            }
            if let Some(tel) = telemetry.as_mut() {
                let flags = if rt.counters().last_rejected {
                    FLAG_REJECTED
                } else {
                    0
                };
                let latency = dt.min(u64::from(u32::MAX)) as u32;
                tel.record(frame, latency, flags, s, rt.tweeter(), rt.woofer())?;
            }
            frame += 1;
        }
    }
    let latencies_us = ns.iter().map(|&x| x as f64 * 1e-3).collect();
    let latency = LatencyStats::from_ns(&mut ns);
    bw.sort_by(f64::total_cmp);
    let memory_bandwidth_gbps = bw[bw.len() / 2];
    let achieved_gbps = bytes as f64 / (latency.median_us * 1e3);
    let telemetry = match telemetry {
        Some(t) => Some(t.finish()?.into()),
        None => None,
    };
    Ok(BenchReport {
        slopes: shape.slopes,
        tweeter_actuators: shape.tweeter_actuators,
        woofer_actuators: shape.woofer_actuators,
        woofer_modes: shape.woofer_modes,
        frames: cfg.frames,
        threads: rt.threads(),
        precision: rt.matrix().precision().name(),
        isa: rt.matrix().isa().name(),
        matrix_bytes: bytes,
        latency,
        achieved_gbps,
        memory_bandwidth_gbps,
        bandwidth_ratio: achieved_gbps / memory_bandwidth_gbps,
        rejected: rt.counters().rejected,
        tweeter_clipped: rt.counters().tweeter_clipped,
        woofer_clipped: rt.counters().woofer_clipped,
        telemetry,
        latencies_us,
    })
}

/// Median read bandwidth in GB/s of `reps` STREAM-like passes over `bytes` bytes split over
/// `threads` threads kept alive between passes (the same mechanism as the step's).
pub fn read_bandwidth(bytes: usize, threads: usize, reps: usize) -> Result<f64> {
    let mut r = StreamRead::new(bytes, threads, Duration::from_millis(1))?;
    let mut v = r.passes(reps.max(1))?;
    v.sort_by(f64::total_cmp);
    Ok(v[v.len() / 2])
}

/// A STREAM-like read: a buffer of `bytes` bytes summed by block 0 on the caller's thread and
/// the other blocks on workers kept alive between passes, as the step's product is split.
pub struct StreamRead {
    lines: std::sync::Arc<Vec<Line<f32>>>,
    blocks: Vec<(usize, usize)>,
    pool: Option<Pool>,
    bytes: usize,
}

impl StreamRead {
    /// A buffer of at least `bytes` bytes (whole 128-byte lines) split over `threads` threads
    /// (1 to 64), workers spinning for `spin` between passes before they park.
    pub fn new(bytes: usize, threads: usize, spin: Duration) -> Result<StreamRead> {
        if !(1..=64).contains(&threads) {
            return Err(Error::invalid("threads", threads, "must be in [1, 64]"));
        }
        let n = bytes.div_ceil(4 * LINE).max(1);
        let lines = std::sync::Arc::new(
            (0..n)
                .map(|i| Line([(i % 7) as f32 * 0.125; LINE]))
                .collect::<Vec<_>>(),
        );
        let blocks: Vec<(usize, usize)> = (0..threads)
            .map(|b| (n * b / threads, n * (b + 1) / threads))
            .collect();
        let pool = if threads > 1 {
            let (l, bl) = (lines.clone(), blocks.clone());
            let job: Arc<Job> = Arc::new(move |w, _x, out| {
                let (s, e) = bl[w];
                out[0] = read_sum(&l[s..e]);
            });
            Some(Pool::new(1, &vec![1; threads - 1], spin, job)?)
        } else {
            None
        };
        Ok(StreamRead {
            lines,
            blocks,
            pool,
            bytes: n * 4 * LINE,
        })
    }

    /// Bytes read per pass.
    pub fn bytes(&self) -> usize {
        self.bytes
    }

    /// One pass over the whole buffer; returns block 0's sum (so the read is not optimised away).
    pub fn pass(&mut self) -> Result<f32> {
        let (s0, e0) = self.blocks[0];
        let mut sum = 0.0f32;
        match self.pool.as_mut() {
            None => sum = read_sum(&self.lines[s0..e0]),
            Some(p) => p.run(|_| sum = read_sum(&self.lines[s0..e0]))?,
        }
        Ok(sum)
    }

    /// GB/s of each of `reps` passes.
    pub fn passes(&mut self, reps: usize) -> Result<Vec<f64>> {
        let mut out = Vec::with_capacity(reps);
        for _ in 0..reps {
            let t0 = Instant::now();
            std::hint::black_box(self.pass()?);
            out.push(self.bytes as f64 / t0.elapsed().as_nanos().max(1) as f64);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rtc_bench_reports_a_consistent_distribution() {
        let shape = Shape {
            slopes: 50,
            tweeter_actuators: 30,
            woofer_actuators: 6,
            woofer_modes: 4,
        };
        let r = run(&BenchConfig::new(shape, 300), None).unwrap();
        let l = r.latency;
        assert!(
            l.median_us > 0.0
                && l.median_us <= l.p99_us
                && l.p99_us <= l.p999_us
                && l.p999_us <= l.max_us
        );
        assert_eq!(r.latencies_us.len(), 300);
        assert!(r.achieved_gbps > 0.0 && r.memory_bandwidth_gbps > 0.0);
        assert_eq!(r.matrix_bytes, 40 * 64 * 4);
        let json = serde_json::to_string(&r).unwrap();
        for key in [
            "median_us",
            "p99_us",
            "p999_us",
            "max_us",
            "achieved_gbps",
            "memory_bandwidth_gbps",
        ] {
            assert!(json.contains(key), "{json}");
        }
        assert!(run(&BenchConfig::new(shape, 0), None).is_err());
    }

    #[test]
    fn rtc_latency_quantiles_of_a_known_list() {
        let mut ns: Vec<u64> = (1..=1000).rev().map(|i| i * 1000).collect();
        let l = LatencyStats::from_ns(&mut ns);
        assert_eq!((l.median_us, l.max_us), (501.0, 1000.0));
        assert_eq!(l.p999_us, 999.0);
    }
}
