//! The calibration as a sequence of phases, one camera frame at a time: what the mirrors hold
//! during each, which frames are kept, and what they add up to. It knows nothing of streams:
//! [`Calibrator::on_frame`] takes one frame's slopes and says what both mirrors hold next,
//! whoever carries them (the stream loop of [`super::run`], or a simulation in a test).
//!
//! **Settling.** Unless the caller gives it, each mirror's settling time is measured first by a
//! test poke: both mirrors flat for [`PROBE_FRAMES`] frames, then the mirror's first pattern at
//! the poke amplitude for as many (the tweeter's, then again flat, the woofer's). With b the
//! mean slopes of the last quarter of the flat phase and r the mean of the last quarter of the
//! poke minus b, frame j of the poke projects on the final response as
//! p_j = ⟨s_j − b, r⟩ / ⟨r, r⟩. The latency is the first frame with p_j ≥ ½; the settling
//! time the first frame from which every p_l stays within [`SETTLE_TOLERANCE`] of 1 (or four
//! times the projection's own spread over the last quarter, if larger), and the frames
//! skipped after each change are that plus [`SETTLE_MARGIN`]. A mirror that lags (the
//! woofer's β) settles later than it starts to respond.
//!
//! **Measurement.** Then: the reference (both mirrors flat, [`Calibrator::reference_frames`]
//! frames kept after the settling), and for each mirror and pattern k, +a P_k then −a P_k, each
//! held for the settling time (the longer of the two mirrors' when both change) plus N kept
//! frames. Each phase's kept frames give their mean and their spread about it (Welford); the
//! spreads of every phase, pooled, give each slope's noise.

use faer::Mat;

use super::patterns::Patterns;
use crate::{Error, Result};

/// Frames of each test-poke phase.
pub const PROBE_FRAMES: usize = 200;

/// How close to its final response a test poke must stay to count as settled.
pub const SETTLE_TOLERANCE: f64 = 1e-3;

/// Frames skipped beyond the settling a test poke measured: a free-running bench whose
/// controller answers late now and then applies a command one frame later than it did during
/// the test poke (at 1 kHz on a loaded 2-core machine, 479 of 4841 frames were missed and a
/// tweeter settled in 0 frames gave H_T 14% off without this frame).
pub const SETTLE_MARGIN: usize = 1;

/// What a phase does.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    /// Both mirrors flat, every frame kept as a series (before a test poke).
    Flat,
    /// A test poke of mirror m, every frame kept as a series.
    Probe(usize),
    /// Both mirrors flat: the reference slopes.
    Reference,
    /// Pattern k of mirror m at ±a.
    Poke {
        mirror: usize,
        pattern: usize,
        sign: f64,
    },
}

#[derive(Clone, Copy, Debug)]
struct Phase {
    kind: Kind,
    /// Frames skipped after the change.
    skip: usize,
    /// Frames kept after them.
    keep: usize,
}

/// One mirror's part.
#[derive(Debug)]
pub(crate) struct MirrorPlan {
    pub patterns: Patterns,
    /// The test poke's pattern, entries in [−1, 1]: the first mode, which the sensor sees
    /// (a Hadamard basis starts with piston, which it does not).
    pub probe: Vec<f64>,
    /// Poke amplitude, surface metres.
    pub amplitude: f64,
    pub actuators: usize,
}

/// How a test poke came out, per mirror.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Probe {
    /// Frames from the command to the first frame with half the response.
    pub latency_frames: usize,
    /// Frames from the command until the response stays within the tolerance.
    pub settle_frames: usize,
    /// The tolerance it settled to (relative).
    pub tolerance: f64,
}

/// The state of a calibration; see the [module documentation](self).
#[derive(Debug)]
pub(crate) struct Calibrator {
    mirrors: [MirrorPlan; 2],
    slopes: usize,
    frames_per_poke: usize,
    reference_frames: usize,
    settle: Option<[usize; 2]>,
    probes: Option<[Probe; 2]>,
    phases: Vec<Phase>,
    current: usize,
    in_phase: usize,
    measuring: bool,
    commands: [Vec<f32>; 2],
    /// The current phase: every frame (flat and probe phases), or the running mean and
    /// squared deviations of the kept frames.
    series: Vec<Vec<f64>>,
    mean: Vec<f64>,
    m2: Vec<f64>,
    kept: usize,
    /// The last flat series (the baseline of the next test poke).
    flat: Vec<Vec<f64>>,
    /// The mean of the last + phase.
    plus: Vec<f64>,
    /// Responses R per mirror (slopes × patterns).
    pub(crate) responses: [Mat<f64>; 2],
    pub(crate) reference: Vec<f64>,
    pooled_m2: Vec<f64>,
    pooled_dof: usize,
    frames: u64,
}

impl Calibrator {
    /// A calibration of `slopes` slopes with `mirrors` (tweeter, woofer), `frames_per_poke`
    /// frames kept per sign, and the settling time of each mirror if known (else measured).
    pub(crate) fn new(
        mirrors: [MirrorPlan; 2],
        slopes: usize,
        frames_per_poke: usize,
        settle: Option<[usize; 2]>,
    ) -> Result<Calibrator> {
        if frames_per_poke == 0 {
            return Err(Error::invalid("--frames-per-poke", 0, "must be >= 1"));
        }
        let responses = [0, 1].map(|m| Mat::zeros(slopes, mirrors[m].patterns.count()));
        let commands = [0, 1].map(|m| vec![0.0; mirrors[m].actuators]);
        let mut c = Calibrator {
            mirrors,
            slopes,
            frames_per_poke,
            reference_frames: (4 * frames_per_poke).max(20),
            settle,
            probes: None,
            phases: Vec::new(),
            current: 0,
            in_phase: 0,
            measuring: false,
            commands,
            series: Vec::new(),
            mean: vec![0.0; slopes],
            m2: vec![0.0; slopes],
            kept: 0,
            flat: Vec::new(),
            plus: vec![0.0; slopes],
            responses,
            reference: vec![0.0; slopes],
            pooled_m2: vec![0.0; slopes],
            pooled_dof: 0,
            frames: 0,
        };
        match settle {
            Some(s) => c.measure_with(s),
            None => {
                let n = PROBE_FRAMES;
                c.phases = [Kind::Flat, Kind::Probe(0), Kind::Flat, Kind::Probe(1)]
                    .map(|kind| Phase {
                        kind,
                        skip: 0,
                        keep: n,
                    })
                    .to_vec();
            }
        }
        c.set_commands();
        Ok(c)
    }

    /// Frames of the reference phase kept.
    pub(crate) fn reference_frames(&self) -> usize {
        self.reference_frames
    }

    /// Frames taken so far.
    pub(crate) fn frames(&self) -> u64 {
        self.frames
    }

    /// Frames the whole calibration takes, once the settling times are known.
    pub(crate) fn total_frames(&self) -> Option<u64> {
        self.measuring.then(|| {
            self.frames - self.frames_in_phases_done()
                + self
                    .phases
                    .iter()
                    .map(|p| (p.skip + p.keep) as u64)
                    .sum::<u64>()
        })
    }

    fn frames_in_phases_done(&self) -> u64 {
        self.phases[..self.current.min(self.phases.len())]
            .iter()
            .map(|p| (p.skip + p.keep) as u64)
            .sum::<u64>()
            + self.in_phase as u64
    }

    /// The settling time of each mirror (known once measuring).
    pub(crate) fn settle(&self) -> Option<[usize; 2]> {
        self.settle
    }

    /// The test pokes, if settling was measured.
    pub(crate) fn probes(&self) -> Option<[Probe; 2]> {
        self.probes
    }

    /// Whether the calibration is over.
    pub(crate) fn done(&self) -> bool {
        self.measuring && self.current >= self.phases.len()
    }

    /// What both mirrors hold now (surface metres, actuator order): tweeter, woofer.
    pub(crate) fn commands(&self) -> [&[f32]; 2] {
        [&self.commands[0], &self.commands[1]]
    }

    /// Takes one frame's slopes (measured while the mirrors held [`Calibrator::commands`]
    /// since the last call) and moves on; true when the calibration is over (the mirrors then
    /// hold flat).
    pub(crate) fn on_frame(&mut self, slopes: &[f32]) -> Result<bool> {
        if slopes.len() != self.slopes {
            return Err(Error::shape(
                "calibration frame slopes",
                self.slopes,
                slopes.len(),
            ));
        }
        if self.done() {
            return Ok(true);
        }
        self.frames += 1;
        let phase = self.phases[self.current];
        let j = self.in_phase;
        self.in_phase += 1;
        match phase.kind {
            Kind::Flat | Kind::Probe(_) => {
                self.series
                    .push(slopes.iter().map(|&s| f64::from(s)).collect());
            }
            _ if j >= phase.skip => {
                // Welford's running mean and squared deviations.
                self.kept += 1;
                let n = self.kept as f64;
                for ((m, q), &s) in self.mean.iter_mut().zip(&mut self.m2).zip(slopes) {
                    let x = f64::from(s);
                    let d = x - *m;
                    *m += d / n;
                    *q += d * (x - *m);
                }
            }
            _ => {}
        }
        if self.in_phase == phase.skip + phase.keep {
            self.end_phase(phase.kind)?;
            self.current += 1;
            self.in_phase = 0;
            if !self.measuring && self.current == self.phases.len() {
                let settle = self.settle_from_probes()?;
                self.measure_with(settle);
            }
            self.set_commands();
        }
        Ok(self.done())
    }

    fn end_phase(&mut self, kind: Kind) -> Result<()> {
        match kind {
            Kind::Flat => self.flat = std::mem::take(&mut self.series),
            Kind::Probe(m) => {
                let series = std::mem::take(&mut self.series);
                let probe = probe(&self.flat, &series).ok_or_else(|| {
                    Error::invalid(
                        "test poke",
                        format!("the {}'s first pattern", ["tweeter", "woofer"][m]),
                        format!(
                            "gave no response above the noise, or one that did not settle \
                             within {PROBE_FRAMES} frames: check the mirror streams, raise \
                             --amplitude, or give --settle"
                        ),
                    )
                })?;
                let mut probes = self.probes.unwrap_or([probe; 2]);
                probes[m] = probe;
                self.probes = Some(probes);
            }
            Kind::Reference | Kind::Poke { .. } => {
                for (p, q) in self.pooled_m2.iter_mut().zip(&self.m2) {
                    *p += q;
                }
                self.pooled_dof += self.kept.saturating_sub(1);
                match kind {
                    Kind::Reference => self.reference.copy_from_slice(&self.mean),
                    Kind::Poke {
                        mirror,
                        pattern,
                        sign,
                    } => {
                        if sign > 0.0 {
                            self.plus.copy_from_slice(&self.mean);
                        } else {
                            let two_a = 2.0 * self.mirrors[mirror].amplitude;
                            let mut col = self.responses[mirror].col_mut(pattern);
                            for (i, (p, m)) in self.plus.iter().zip(&self.mean).enumerate() {
                                col[i] = (p - m) / two_a;
                            }
                        }
                    }
                    _ => {}
                }
                self.mean.fill(0.0);
                self.m2.fill(0.0);
                self.kept = 0;
            }
        }
        Ok(())
    }

    fn settle_from_probes(&self) -> Result<[usize; 2]> {
        let p = self
            .probes
            .ok_or_else(|| Error::Numerical("no test poke".into()))?;
        Ok([p[0].settle_frames, p[1].settle_frames].map(|f| f + SETTLE_MARGIN))
    }

    /// The measurement's phases, with the settling times `settle`.
    fn measure_with(&mut self, settle: [usize; 2]) {
        self.settle = Some(settle);
        self.measuring = true;
        self.current = 0;
        self.in_phase = 0;
        let both = settle[0].max(settle[1]);
        let mut phases = vec![Phase {
            kind: Kind::Reference,
            skip: both,
            keep: self.reference_frames,
        }];
        let mut previous: Option<usize> = None;
        for (m, &own) in settle.iter().enumerate() {
            for k in 0..self.mirrors[m].patterns.count() {
                for sign in [1.0, -1.0] {
                    // After flat or the same mirror only this mirror changes; after the other
                    // mirror both do.
                    let skip = match previous {
                        Some(p) if p != m => both,
                        _ => own,
                    };
                    phases.push(Phase {
                        kind: Kind::Poke {
                            mirror: m,
                            pattern: k,
                            sign,
                        },
                        skip,
                        keep: self.frames_per_poke,
                    });
                    previous = Some(m);
                }
            }
        }
        self.phases = phases;
    }

    fn set_commands(&mut self) {
        self.commands.iter_mut().for_each(|c| c.fill(0.0));
        let Some(phase) = self.phases.get(self.current) else {
            return;
        };
        let (m, k, scale) = match phase.kind {
            Kind::Probe(m) => {
                let a = self.mirrors[m].amplitude;
                for (c, &p) in self.commands[m].iter_mut().zip(&self.mirrors[m].probe) {
                    *c = (a * p) as f32;
                }
                return;
            }
            Kind::Poke {
                mirror,
                pattern,
                sign,
            } => (mirror, pattern, sign * self.mirrors[mirror].amplitude),
            Kind::Flat | Kind::Reference => return,
        };
        self.mirrors[m]
            .patterns
            .fill(k, scale, &mut self.commands[m]);
    }

    /// Each slope's noise in one frame: its spread about each phase's mean, pooled over every
    /// kept phase.
    pub(crate) fn noise(&self) -> Vec<f64> {
        let dof = self.pooled_dof.max(1) as f64;
        self.pooled_m2.iter().map(|q| (q / dof).sqrt()).collect()
    }

    /// The mirrors' plans.
    pub(crate) fn mirrors(&self) -> &[MirrorPlan; 2] {
        &self.mirrors
    }

    /// Frames kept per sign of each pattern.
    pub(crate) fn frames_per_poke(&self) -> usize {
        self.frames_per_poke
    }
}

/// The first column of `a` scaled to a largest entry of 1: the test poke's pattern.
pub(crate) fn first_mode(a: faer::MatRef<'_, f64>) -> Vec<f64> {
    let col: Vec<f64> = a.col(0).iter().copied().collect();
    let peak = col.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    col.iter()
        .map(|v| if peak > 0.0 { v / peak } else { 0.0 })
        .collect()
}

/// The latency and settling of one test poke from the flat series before it and its own;
/// `None` if the response is not above the noise or never settles; see the
/// [module documentation](self).
fn probe(flat: &[Vec<f64>], poke: &[Vec<f64>]) -> Option<Probe> {
    let tail = |s: &[Vec<f64>]| -> Vec<f64> {
        let from = s.len() - s.len() / 4;
        let n = (s.len() - from) as f64;
        let mut m = vec![0.0; s.first().map_or(0, Vec::len)];
        for f in &s[from..] {
            for (a, b) in m.iter_mut().zip(f) {
                *a += b / n;
            }
        }
        m
    };
    if flat.len() < 4 || poke.len() < 4 {
        return None;
    }
    let base = tail(flat);
    let r: Vec<f64> = tail(poke).iter().zip(&base).map(|(p, b)| p - b).collect();
    let rr: f64 = r.iter().map(|v| v * v).sum();
    if !(rr > 0.0 && rr.is_finite()) {
        return None;
    }
    let p: Vec<f64> = poke
        .iter()
        .map(|s| {
            s.iter()
                .zip(&base)
                .zip(&r)
                .map(|((s, b), r)| (s - b) * r)
                .sum::<f64>()
                / rr
        })
        .collect();
    let last = &p[p.len() - p.len() / 4..];
    let mean = last.iter().sum::<f64>() / last.len() as f64;
    let spread = (last.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / last.len() as f64).sqrt();
    if spread > 0.1 {
        return None;
    }
    let tolerance = SETTLE_TOLERANCE.max(4.0 * spread);
    let settle = (0..p.len())
        .rev()
        .take_while(|&j| (p[j] - 1.0).abs() <= tolerance)
        .last()?;
    if settle > p.len() / 2 {
        return None;
    }
    let latency = p.iter().position(|&v| v >= 0.5)?;
    Some(Probe {
        latency_frames: latency,
        settle_frames: settle,
        tolerance,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::patterns::Basis;

    /// A bench in a few lines: s = H_t a_t + H_w ā_w (the woofer lagging by β), the commands
    /// of frame k applied from frame k+1+delay.
    struct Toy {
        h: [Mat<f64>; 2],
        beta: f64,
        queue: Vec<[Vec<f64>; 2]>,
        woofer: Vec<f64>,
    }

    impl Toy {
        fn frame(&mut self, out: &mut [f32]) {
            let applied = self.queue.remove(0);
            for (w, &c) in self.woofer.iter_mut().zip(&applied[1]) {
                *w = self.beta * *w + (1.0 - self.beta) * c;
            }
            for (s, o) in out.iter_mut().enumerate() {
                let t: f64 = (0..applied[0].len())
                    .map(|i| self.h[0][(s, i)] * applied[0][i])
                    .sum();
                let w: f64 = (0..self.woofer.len())
                    .map(|i| self.h[1][(s, i)] * self.woofer[i])
                    .sum();
                *o = (t + w + 1e-3) as f32; // a static reference
            }
        }
    }

    #[test]
    fn a_lagging_delayed_toy_bench_is_measured_with_its_settling() {
        let h = [
            Mat::from_fn(10, 6, |s, i| ((s * 5 + i) as f64 * 0.3).sin()),
            Mat::from_fn(10, 3, |s, i| ((s * 2 + i * 7) as f64 * 0.5).cos()),
        ];
        let a = [
            Mat::from_fn(6, 4, |i, j| {
                ((i + 2 * j) as f64).sin() + if i == j { 2.0 } else { 0.0 }
            }),
            Mat::from_fn(3, 2, |i, j| if i == j { 1.0 } else { 0.3 }),
        ];
        let plan = |m: usize| MirrorPlan {
            patterns: Patterns::new(Basis::Hadamard, a[m].as_ref()).unwrap(),
            probe: first_mode(a[m].as_ref()),
            amplitude: 1e-2,
            actuators: a[m].nrows(),
        };
        let mut c = Calibrator::new([plan(0), plan(1)], 10, 2, None).unwrap();
        let delay = 1;
        let mut toy = Toy {
            h: h.clone(),
            beta: 0.8,
            queue: vec![[vec![0.0; 6], vec![0.0; 3]]; delay + 1],
            woofer: vec![0.0; 3],
        };
        let mut s = vec![0f32; 10];
        let mut guard = 0;
        loop {
            toy.frame(&mut s);
            let done = c.on_frame(&s).unwrap();
            let [t, w] = c.commands();
            toy.queue.push([
                t.iter().map(|&v| f64::from(v)).collect(),
                w.iter().map(|&v| f64::from(v)).collect(),
            ]);
            guard += 1;
            assert!(guard < 100_000);
            if done {
                break;
            }
        }
        let p = c.probes().unwrap();
        assert_eq!(p[0].latency_frames, delay);
        assert_eq!(p[0].settle_frames, delay);
        // 0.8^(j+1) <= 1e-3 from j = 30 on, after the delay.
        assert_eq!(p[1].settle_frames, delay + 30, "{p:?}");
        assert_eq!(c.total_frames(), Some(c.frames()));
        assert_eq!(c.settle(), Some([delay + 1, delay + 31]), "the margin");
        for (m, want) in h.iter().enumerate() {
            let act = c.mirrors()[m]
                .patterns
                .actuator_responses(c.responses[m].as_ref())
                .unwrap();
            let err = (&act - want).norm_l2() / want.norm_l2();
            // f32 slopes of a 1e-2 poke over a 1e-3 reference; the woofer settled to 1e-3.
            assert!(err < 2e-3, "mirror {m}: {err}");
        }
        // The woofer's last test poke has decayed to its settling tolerance.
        assert!(
            c.reference.iter().all(|&r| (r - 1e-3).abs() < 5e-5),
            "{:?}",
            c.reference
        );
        assert!(c.commands().iter().all(|c| c.iter().all(|&v| v == 0.0)));
    }
}
