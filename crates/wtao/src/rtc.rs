//! The real-time controller: the law of [`crate::control::law`] in f32, folded into one stacked
//! matrix-vector product per frame, with guards that keep bad frames off the mirrors.
//!
//! The law (eqs. filterState2, wooferState, tweeterState, with per-mirror leak γ and gain g; the
//! crossover's input scaled by g_t, see [`crate::control::law`]):
//!
//! ```text
//! a_t,k = γ_t a_t,k-1 − g_t A_t H_t† s_k − A_t M_t C_wtᵀ v_k-1
//! a_w,k = γ_w a_w,k-1 − g_w A_w M_w C_wt H_t† s_k
//! v_k   = α v_k-1     − (1−α) g_t M_w C_wt H_t† s_k
//! ```
//!
//! **How it is folded.** Every right-hand side is linear in x_k = [s_k; v_k-1], so the three
//! lines are one product y_k = S x_k with the stacked matrix (built once in f64, stored in f32 or
//! bf16)
//!
//! ```text
//!       ┌ g_t A_t H_t†               A_t M_t C_wtᵀ ┐   tweeter actuators
//!   S = │ g_w A_w M_w C_wt H_t†      0             │   woofer actuators
//!       └ (1−α) g_t M_w C_wt H_t†    0             ┘   woofer modes
//!            n_s columns (slopes)     n_w columns (v_k-1)
//! ```
//!
//! followed by one element-wise pass z = λ ∘ z − y over the stacked state z = [a_t; a_w; v] with
//! λ = [γ_t …; γ_w …; α …]. The matrix is read once per frame, by the kernel of [`kernel`]; for
//! large systems its rows are split over threads kept alive between frames.
//!
//! **Guards**, all in passes the step makes anyway:
//! - slopes are copied into x_k while |s| ≤ [`MAX_SLOPE`] is tested: a frame with a NaN, an
//!   infinite or an absurd (1e30) slope is *rejected*: the state and commands are held,
//!   [`Counters::rejected`] is raised, and the matrix is not read at all;
//! - a frame whose finite slopes still give a non-finite state (overflow) is rejected the same way;
//! - after the leak, actuator commands are clipped to ±stroke *in the integrator state itself*
//!   (anti-windup: the state never runs past what the mirror can do), and the clipped actuators
//!   are counted per mirror; the crossover state v is not clipped;
//! - at construction, the closed loop with the plant's woofer lag β and delay d
//!   ([`crate::control::stability::StateSpace`]) must have every controllable eigenvalue inside the unit
//!   circle, unless the caller forces it; the outcome is kept in [`RtController::stability`].
//!
//! `step` allocates nothing and takes no lock when single-threaded.
//!
//! A controller is built from [`Matrices`] ([`RtController::new`]), from a design file written by
//! `wtao design --out` ([`RtDesign::read`], [`RtController::from_design_file`]), or on a random
//! matrix of a given [`Shape`] for benchmarks ([`RtController::synthetic`], [`bench`](mod@bench)).

pub mod bench;
pub mod kernel;
mod pool;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use crate::control::law::{FoldedLaw, Gains, Matrices, ModalGains, Strategy};
use crate::control::stability::{LoopParams, StateSpace, is_stable_radius};
use crate::optics::mirror::ActuatorGrid;
use crate::{Error, Result};
use kernel::{PackedMatrix, Precision};
use pool::{Job, Pool};

/// Stroke limits per actuator: commands are clipped to ±stroke (surface metres).
#[derive(Clone, Debug, PartialEq)]
pub struct Strokes {
    /// Per tweeter actuator (surface metres, ±), e.g. 1.75e-6 for ShaneAO's MEMS.
    pub tweeter: Vec<f64>,
    /// Per woofer actuator (surface metres, ±).
    pub woofer: Vec<f64>,
}

impl Strokes {
    /// The same stroke on every actuator of each mirror of `shape`.
    pub fn uniform(shape: Shape, tweeter: f64, woofer: f64) -> Strokes {
        Strokes {
            tweeter: vec![tweeter; shape.tweeter_actuators],
            woofer: vec![woofer; shape.woofer_actuators],
        }
    }
}

/// What to do with the closed-loop stability analysis at construction.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum StabilityCheck {
    /// Analyse; refuse a design with a controllable eigenvalue on or outside the unit circle.
    #[default]
    Require,
    /// Analyse, and start even if unstable ([`Stability::ForcedUnstable`] then says so).
    Force,
    /// Do not analyse (too large to analyse, or a synthetic benchmark): [`Stability::Unchecked`].
    Skip,
}

/// The outcome of the stability check, kept in the controller so its user can report it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Stability {
    /// Every controllable eigenvalue is inside the unit circle; the largest modulus.
    Stable {
        /// The controllable spectral radius.
        radius: f64,
    },
    /// The design is unstable and the caller forced it to start.
    ForcedUnstable {
        /// The controllable spectral radius (≥ 1 − [`crate::control::stability::UNIT_CIRCLE_TOL`]).
        radius: f64,
    },
    /// Not analysed (the caller skipped it, or the matrices are synthetic).
    Unchecked,
}

impl Stability {
    /// True unless the analysis proved the loop stable.
    pub fn is_forced(&self) -> bool {
        !matches!(self, Stability::Stable { .. })
    }
}

/// Options of the real-time controller besides the matrices, gains and strokes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RtOptions {
    /// The woofer lag β in [0, 1) used by the stability check (eq. wooferLag).
    pub beta: f64,
    /// Extra frames of loop delay d used by the stability check.
    pub delay: usize,
    /// Whether to check closed-loop stability at construction.
    pub stability: StabilityCheck,
    /// Threads for the product (1 = the caller's only; the others are spawned once, here).
    pub threads: usize,
    /// Storage of the stacked matrix (accumulation is f32 either way).
    pub precision: Precision,
    /// How long a worker spins after a frame before it parks (wake-up from a park costs tens of µs).
    pub spin: Duration,
}

impl RtOptions {
    /// Single-threaded f32, stability required, for a plant of woofer lag `beta` and `delay`
    /// extra frames; workers (if `threads` is raised) spin 1 ms before parking.
    pub fn new(beta: f64, delay: usize) -> Self {
        RtOptions {
            beta,
            delay,
            stability: StabilityCheck::Require,
            threads: 1,
            precision: Precision::F32,
            spin: Duration::from_millis(1),
        }
    }
}

/// The sizes of a real-time controller.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shape {
    /// Slopes n_s per frame.
    pub slopes: usize,
    /// Tweeter actuators.
    pub tweeter_actuators: usize,
    /// Woofer actuators.
    pub woofer_actuators: usize,
    /// Woofer modes n_w (the crossover state).
    pub woofer_modes: usize,
}

impl Shape {
    /// ShaneAO: 288 slopes, 1024 tweeter and 52 woofer actuators, 52 woofer modes.
    pub fn shaneao() -> Shape {
        Shape {
            slopes: 288,
            tweeter_actuators: 1024,
            woofer_actuators: 52,
            woofer_modes: 52,
        }
    }

    /// An extremely large telescope: 9000 slopes, 5000 tweeter and 400 woofer actuators,
    /// 400 woofer modes.
    pub fn elt_like() -> Shape {
        Shape {
            slopes: 9000,
            tweeter_actuators: 5000,
            woofer_actuators: 400,
            woofer_modes: 400,
        }
    }

    /// The real-time sizes of a designed system.
    pub fn of(d: crate::control::law::Dims) -> Shape {
        Shape {
            slopes: d.slopes,
            tweeter_actuators: d.tweeter_actuators,
            woofer_actuators: d.woofer_actuators,
            woofer_modes: d.woofer_modes,
        }
    }

    /// Rows of the stacked matrix: tweeter actuators + woofer actuators + woofer modes.
    pub fn rows(&self) -> usize {
        self.tweeter_actuators + self.woofer_actuators + self.woofer_modes
    }

    /// Columns of the stacked matrix: slopes + woofer modes.
    pub fn cols(&self) -> usize {
        self.slopes + self.woofer_modes
    }
}

/// Running counts kept by the controller.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    /// Frames given to `step` with the right length (rejected ones included).
    pub frames: u64,
    /// Frames rejected (a NaN, infinite or beyond-[`MAX_SLOPE`] slope, or a non-finite result):
    /// commands held.
    pub rejected: u64,
    /// Tweeter actuator-frames clipped to stroke, in total.
    pub tweeter_clipped: u64,
    /// Woofer actuator-frames clipped to stroke, in total.
    pub woofer_clipped: u64,
    /// Tweeter actuators clipped in the last accepted frame.
    pub last_tweeter_clipped: u32,
    /// Woofer actuators clipped in the last accepted frame.
    pub last_woofer_clipped: u32,
    /// Whether the last frame was rejected.
    pub last_rejected: bool,
}

enum Exec {
    /// The product on the caller's thread; `x` is the padded input [s; v; 0…].
    Single { x: Vec<f32> },
    /// Rows split over `pool` (block 0 on the caller); `blocks[b]` is block b's row range.
    Threads {
        pool: Pool,
        blocks: Vec<(usize, usize)>,
    },
}

/// The real-time woofer-tweeter controller; see the [module documentation](self).
pub struct RtController {
    shape: Shape,
    matrix: Arc<PackedMatrix>,
    exec: Exec,
    /// λ per stacked row (γ_t, γ_w, α).
    leak: Vec<f32>,
    /// Stroke per actuator row (tweeter then woofer).
    limit: Vec<f32>,
    /// y = S x, padded rows.
    y: Vec<f32>,
    /// z = [a_t; a_w; v].
    state: Vec<f32>,
    counters: Counters,
    stability: Stability,
    gains: Gains,
    /// The per-mode gains folded in, if any.
    modal_gains: Option<ModalGains>,
    strokes: Strokes,
}

impl std::fmt::Debug for RtController {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RtController")
            .field("shape", &self.shape)
            .field("precision", &self.matrix.precision())
            .field("isa", &self.matrix.isa())
            .field("threads", &self.threads())
            .field("stability", &self.stability)
            .field("counters", &self.counters)
            .finish()
    }
}

impl RtController {
    /// Folds a design into the stacked matrix (in f64, then rounded to the storage precision),
    /// checks the closed loop's stability as `options` asks, spawns the workers, and starts at rest.
    ///
    /// Errors: gains, strokes, options or matrix shapes out of range (named); a design whose closed
    /// loop has a controllable eigenvalue on or outside the unit circle, unless forced.
    pub fn new(
        m: &Matrices,
        gains: Gains,
        strokes: Strokes,
        options: RtOptions,
    ) -> Result<RtController> {
        Self::with_modal_gains(m, gains, None, strokes, options)
    }

    /// [`RtController::new`] with per-mode gains in place of the scalar ones where given
    /// ([`ModalGains`]: the fold and the stability check both run them).
    pub fn with_modal_gains(
        m: &Matrices,
        gains: Gains,
        modal: Option<&ModalGains>,
        strokes: Strokes,
        options: RtOptions,
    ) -> Result<RtController> {
        gains.validate()?;
        let dims = m.dims()?;
        if let Some(g) = modal {
            g.validate(dims)?;
        }
        check_options(&strokes, &options)?;
        let stability = match options.stability {
            StabilityCheck::Skip => Stability::Unchecked,
            check => {
                let params = LoopParams {
                    gains,
                    beta: options.beta,
                    delay: options.delay,
                    // Stability of the sampled loop does not depend on the frame rate.
                    rate_hz: 1.0,
                };
                let radius = StateSpace::with_modal_gains(m, &params, modal)?
                    .spectrum()?
                    .controllable_spectral_radius();
                if is_stable_radius(radius) {
                    Stability::Stable { radius }
                } else if check == StabilityCheck::Force {
                    Stability::ForcedUnstable { radius }
                } else {
                    return Err(Error::invalid(
                        "closed-loop spectral radius",
                        format!("{radius:.6}"),
                        format!(
                            "must be below 1: a controllable eigenvalue is on or outside the unit \
                             circle (β = {}, delay = {}); force the start to run it anyway",
                            options.beta, options.delay
                        ),
                    ));
                }
            }
        };
        // The fold (A_t H_t†: tens of seconds at ELT size) on the caller's threads (crate::set_threads).
        let law = FoldedLaw::with_modal_gains(
            m,
            gains,
            modal,
            Strategy::WooferTweeter,
            faer::get_global_parallelism(),
        )?;
        Self::from_folded(&law, strokes, options, stability)
    }

    /// The controller of a folded law (any [`Strategy`]), without a stability analysis
    /// ([`Stability::Unchecked`]): for callers that have analysed the loop themselves or mean to
    /// run it either way, as the closed-loop simulation does. `options.stability` is not used.
    pub fn from_law(law: &FoldedLaw, strokes: Strokes, options: RtOptions) -> Result<RtController> {
        check_options(&strokes, &options)?;
        Self::from_folded(law, strokes, options, Stability::Unchecked)
    }

    fn from_folded(
        law: &FoldedLaw,
        strokes: Strokes,
        options: RtOptions,
        stability: Stability,
    ) -> Result<RtController> {
        let shape = Shape::of(law.dims());
        let stacked = law.stacked();
        let matrix = pack_stacked(&shape, options.precision, |i, j| stacked[(i, j)])?;
        let mut c = Self::from_packed(shape, matrix, law.gains(), strokes, options, stability)?;
        c.modal_gains = law.modal_gains().cloned();
        Ok(c)
    }

    /// A controller on a random stacked matrix of `shape` (entries uniform, scaled so y has the
    /// slopes' magnitude), for benchmarks: the step does exactly the work of a designed one.
    /// [`Stability::Unchecked`] whatever `options.stability` says.
    pub fn synthetic(
        shape: Shape,
        gains: Gains,
        strokes: Strokes,
        options: RtOptions,
        seed: u64,
    ) -> Result<RtController> {
        gains.validate()?;
        check_options(&strokes, &options)?;
        let mut rng = bench::SplitMix(seed);
        let scale = 2.0 / (shape.cols().max(1) as f64).sqrt();
        let (nat, naw, ns) = (
            shape.tweeter_actuators,
            shape.woofer_actuators,
            shape.slopes,
        );
        let matrix = pack_stacked(&shape, options.precision, |i, j| {
            if j >= ns && i >= nat {
                0.0 // only the tweeter rows see v_k-1
            } else {
                let g = if i < nat {
                    gains.gain_tweeter
                } else if i < nat + naw {
                    gains.gain_woofer
                } else {
                    (1.0 - gains.alpha) * gains.gain_tweeter
                };
                g * scale * rng.uniform()
            }
        })?;
        Self::from_packed(shape, matrix, gains, strokes, options, Stability::Unchecked)
    }

    fn from_packed(
        shape: Shape,
        matrix: PackedMatrix,
        gains: Gains,
        strokes: Strokes,
        options: RtOptions,
        stability: Stability,
    ) -> Result<RtController> {
        let (nat, naw, nw) = (
            shape.tweeter_actuators,
            shape.woofer_actuators,
            shape.woofer_modes,
        );
        let matrix = Arc::new(matrix);
        let pr = matrix.padded_rows();
        let threads = options.threads;
        let exec = if threads == 1 {
            Exec::Single {
                x: vec![0.0; matrix.stride()],
            }
        } else {
            let blocks: Vec<(usize, usize)> = (0..threads)
                .map(|b| (split(pr, threads, b), split(pr, threads, b + 1)))
                .collect();
            let job_blocks = blocks.clone();
            let job_matrix = matrix.clone();
            let job: Arc<Job> = Arc::new(move |w, x, out| {
                let (s, e) = job_blocks[w];
                // Shapes are fixed at construction: this cannot fail.
                let _ = job_matrix.mul_rows(s, e, x, out);
            });
            let lens: Vec<usize> = blocks[1..].iter().map(|(s, e)| e - s).collect();
            Exec::Threads {
                pool: Pool::new(matrix.stride(), &lens, options.spin, job)?,
                blocks,
            }
        };
        if strokes.tweeter.len() != nat || strokes.woofer.len() != naw {
            return Err(Error::shape(
                "strokes (tweeter, woofer actuators) given to RtController",
                format!("{nat}, {naw}"),
                format!("{}, {}", strokes.tweeter.len(), strokes.woofer.len()),
            ));
        }
        let leak: Vec<f32> = std::iter::repeat_n(gains.gamma_tweeter as f32, nat)
            .chain(std::iter::repeat_n(gains.gamma_woofer as f32, naw))
            .chain(std::iter::repeat_n(gains.alpha as f32, nw))
            .collect();
        let limit: Vec<f32> = strokes
            .tweeter
            .iter()
            .chain(&strokes.woofer)
            .map(|&s| s as f32)
            .collect();
        Ok(RtController {
            shape,
            exec,
            leak,
            limit,
            y: vec![0.0; pr],
            state: vec![0.0; shape.rows()],
            matrix,
            counters: Counters::default(),
            stability,
            gains,
            modal_gains: None,
            strokes,
        })
    }

    /// One frame: takes the slopes s_k, returns the new (tweeter, woofer) commands (surface
    /// metres). A rejected frame (see the [module documentation](self)) returns the held commands
    /// and raises [`Counters::rejected`]. Slopes of the wrong length are an error (state untouched).
    pub fn step(&mut self, slopes: &[f32]) -> Result<(&[f32], &[f32])> {
        let Shape {
            slopes: ns,
            tweeter_actuators: nat,
            woofer_actuators: naw,
            ..
        } = self.shape;
        if slopes.len() != ns {
            return Err(Error::shape(
                "slope vector given to RtController::step",
                ns,
                slopes.len(),
            ));
        }
        self.counters.frames += 1;
        let v = &self.state[nat + naw..];
        let v_start = self.matrix.cols() - v.len();
        let finite = match &mut self.exec {
            Exec::Single { x } => load(x, slopes, v, v_start),
            Exec::Threads { pool, .. } => load(&mut pool.input_mut(), slopes, v, v_start),
        };
        if finite {
            match &mut self.exec {
                Exec::Single { x } => self.matrix.mul_vec(x, &mut self.y)?,
                Exec::Threads { pool, blocks } => {
                    let (s0, e0) = blocks[0];
                    let (matrix, y) = (&self.matrix, &mut self.y);
                    let mut res = Ok(());
                    pool.run(|x| res = matrix.mul_rows(s0, e0, x, &mut y[s0..e0]))?;
                    res?;
                    for (w, &(s, e)) in blocks.iter().enumerate().skip(1) {
                        pool.with_output(w, |o| y[s..e].copy_from_slice(o));
                    }
                }
            }
        }
        if !(finite && self.integrate()) {
            self.counters.rejected += 1;
            self.counters.last_rejected = true;
        }
        Ok((&self.state[..nat], &self.state[nat..nat + naw]))
    }

    /// z = λ ∘ z − y, accepted only if every entry is finite, then clipped (actuators only).
    /// Returns false (state untouched) for a non-finite result.
    fn integrate(&mut self) -> bool {
        let rows = self.state.len();
        let isa = self.matrix.isa();
        let y = &mut self.y[..rows];
        if !kernel::leak_pass(isa, y, &self.state, &self.leak) {
            return false;
        }
        let nat = self.shape.tweeter_actuators;
        let na = nat + self.shape.woofer_actuators;
        let ct = kernel::clip_pass(isa, &mut self.state[..nat], &y[..nat], &self.limit[..nat]);
        let cw = kernel::clip_pass(
            isa,
            &mut self.state[nat..na],
            &y[nat..na],
            &self.limit[nat..na],
        );
        self.state[na..].copy_from_slice(&y[na..]);
        let c = &mut self.counters;
        c.last_rejected = false;
        c.last_tweeter_clipped = ct;
        c.last_woofer_clipped = cw;
        c.tweeter_clipped += u64::from(ct);
        c.woofer_clipped += u64::from(cw);
        true
    }

    /// Takes over `other`'s state and counters (same shape): a re-tuned controller (new gains
    /// or leaks) continues the loop where the old one was, without a bump.
    pub fn continue_from(&mut self, other: &RtController) -> Result<()> {
        if other.shape != self.shape {
            return Err(Error::shape(
                "controller continued from another",
                format!("{:?}", self.shape),
                format!("{:?}", other.shape),
            ));
        }
        self.state.copy_from_slice(&other.state);
        self.counters = other.counters;
        Ok(())
    }

    /// Returns to rest (integrators and crossover at zero); the counters are kept.
    pub fn reset(&mut self) {
        self.state.fill(0.0);
    }

    /// The sizes.
    pub fn shape(&self) -> Shape {
        self.shape
    }

    /// The running counts (frames, rejected frames, clipped actuators per mirror).
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The outcome of the stability check at construction (forced or not).
    pub fn stability(&self) -> Stability {
        self.stability
    }

    /// The gains folded into the matrix.
    pub fn gains(&self) -> Gains {
        self.gains
    }

    /// The per-mode gains this controller runs in place of [`Self::gains`]' g_t and g_w, if any.
    pub fn modal_gains(&self) -> Option<&ModalGains> {
        self.modal_gains.as_ref()
    }

    /// The stroke limits.
    pub fn strokes(&self) -> &Strokes {
        &self.strokes
    }

    /// The stacked matrix S as stored (see the [module documentation](self)).
    pub fn matrix(&self) -> &PackedMatrix {
        &self.matrix
    }

    /// Threads the product runs on (the caller's included).
    pub fn threads(&self) -> usize {
        match &self.exec {
            Exec::Single { .. } => 1,
            Exec::Threads { pool, .. } => pool.threads(),
        }
    }

    /// The current tweeter commands a_t,k.
    pub fn tweeter(&self) -> &[f32] {
        &self.state[..self.shape.tweeter_actuators]
    }

    /// The current woofer commands a_w,k.
    pub fn woofer(&self) -> &[f32] {
        let nat = self.shape.tweeter_actuators;
        &self.state[nat..nat + self.shape.woofer_actuators]
    }

    /// The crossover filter state v_k (woofer modes).
    pub fn filter(&self) -> &[f32] {
        &self.state[self.shape.tweeter_actuators + self.shape.woofer_actuators..]
    }
}

/// A design file (`wtao design --out`) read for the real-time controller
/// ([`crate::io::design_file::read_control`]): its matrices, the gains and the plant's β and delay,
/// and the strokes and actuator maps where the file has them.
///
/// ```no_run
/// use wtao::rtc::{RtController, RtDesign};
///
/// let design = RtDesign::read("design.fits".as_ref())?;
/// let mut options = design.options(); // β and delay of the file; 1 thread, f32
/// options.threads = 2;
/// let strokes = design.strokes.clone().expect("the file carries STROKE_T and STROKE_W");
/// let mut rt = RtController::from_design(&design, strokes, options)?;
/// let (tweeter, woofer) = rt.step(&vec![0.0; rt.shape().slopes])?;
/// # Ok::<(), wtao::Error>(())
/// ```
#[derive(Clone, Debug)]
pub struct RtDesign {
    /// The file read.
    pub path: PathBuf,
    /// The controller's matrices.
    pub matrices: Matrices,
    /// Gains and leaks of the law.
    pub gains: Gains,
    /// The woofer lag β of the stability check.
    pub beta: f64,
    /// Extra frames of delay of the stability check.
    pub delay: usize,
    /// Frame rate (Hz), if the header has `RATE`.
    pub rate_hz: Option<f64>,
    /// Strokes, if the header has both `STROKE_T` and `STROKE_W`.
    pub strokes: Option<Strokes>,
    /// The mirrors' actuator lattices (`ACTMAP_T`, `ACTMAP_W`), if the file has them.
    pub grids: Option<[ActuatorGrid; 2]>,
    /// Per-mode gains in place of `gains`' g_t and g_w, if the file has them.
    pub modal_gains: Option<ModalGains>,
}

impl RtDesign {
    /// Reads `path`. Refuses a missing file (I/O error naming it), a truncated or unreadable one
    /// (naming the HDU that is cut and its shape), a missing HDU or header key (named), matrices
    /// whose shapes disagree (naming both HDUs and their shapes), and gains out of range.
    pub fn read(path: &Path) -> Result<RtDesign> {
        let part = crate::io::design_file::read_control(path)?;
        let shape = Shape::of(part.matrices.dims()?);
        Ok(RtDesign {
            path: path.to_path_buf(),
            strokes: part
                .strokes_m
                .map(|[tweeter, woofer]| Strokes::uniform(shape, tweeter, woofer)),
            matrices: part.matrices,
            gains: part.gains,
            beta: part.beta,
            delay: part.delay,
            rate_hz: part.rate_hz,
            grids: part.grids,
            modal_gains: part.modal_gains,
        })
    }

    /// Options for this design's plant (β and delay of the file): one thread, f32, stability
    /// required.
    pub fn options(&self) -> RtOptions {
        RtOptions::new(self.beta, self.delay)
    }
}

impl RtController {
    /// The controller of a design read by [`RtDesign::read`], with its gains; see [`Self::new`].
    pub fn from_design(
        design: &RtDesign,
        strokes: Strokes,
        options: RtOptions,
    ) -> Result<RtController> {
        RtController::with_modal_gains(
            &design.matrices,
            design.gains,
            design.modal_gains.as_ref(),
            strokes,
            options,
        )
    }

    /// Reads a design file and builds its controller: single-threaded f32, stability required
    /// with the file's β and delay, strokes from the file's `STROKE_T` / `STROKE_W` unless
    /// `strokes` is given (an error naming the keys if neither).
    pub fn from_design_file(path: &Path, strokes: Option<Strokes>) -> Result<RtController> {
        let design = RtDesign::read(path)?;
        let strokes = strokes
            .or_else(|| design.strokes.clone())
            .ok_or_else(|| Error::Fits {
                path: path.to_path_buf(),
                hdu: "PRIMARY".into(),
                problem: "no header keys STROKE_T and STROKE_W (surface m); give the strokes"
                    .into(),
            })?;
        RtController::from_design(&design, strokes, design.options())
    }
}

fn check_options(strokes: &Strokes, options: &RtOptions) -> Result<()> {
    let tweeter = strokes.tweeter.iter().map(|&s| ("tweeter stroke", s));
    let woofer = strokes.woofer.iter().map(|&s| ("woofer stroke", s));
    for (name, s) in tweeter.chain(woofer) {
        if !(s > 0.0 && (s as f32).is_finite()) {
            return Err(Error::invalid(
                name,
                s,
                "must be > 0 and finite (surface metres, ±)",
            ));
        }
    }
    crate::control::ranges::BETA.check("beta", options.beta)?;
    if !(1..=64).contains(&options.threads) {
        return Err(Error::invalid(
            "threads",
            options.threads,
            "must be in [1, 64]",
        ));
    }
    Ok(())
}

/// Start row of block b of `parts` over `rows` (a multiple of 4), in multiples of 4.
fn split(rows: usize, parts: usize, b: usize) -> usize {
    (rows / 4 * b / parts) * 4
}

/// The largest |slope| a frame may hold, in the design's slope units (radians for wtao's own,
/// pixels for some benches): beyond it a frame is a fault (a corrupt or uninitialised buffer,
/// 1e30) and is rejected like a NaN.
pub const MAX_SLOPE: f32 = 1e3;

/// x = [s, 0…, v, 0…] with v from column `v_start` (the gap stays zero), and whether every
/// slope is usable (not NaN, within ±[`MAX_SLOPE`], which also excludes ±inf), in one pass.
fn load(x: &mut [f32], s: &[f32], v: &[f32], v_start: usize) -> bool {
    let mut bad = 0u32;
    for (xi, &si) in x[..s.len()].iter_mut().zip(s) {
        *xi = si;
        bad |= u32::from(si.is_nan() | (si.abs() > MAX_SLOPE));
    }
    x[v_start..v_start + v.len()].copy_from_slice(v);
    bad == 0
}

/// The stacked matrix packed for the kernel, `f(i, j)` over `shape`'s columns [slopes, v]. With
/// i16 storage v starts on a fresh [`kernel::LINE`] of x, after zero columns: x is quantized per
/// line, and the slopes and the woofer-mode state, of different magnitudes, never share one.
fn pack_stacked(
    shape: &Shape,
    precision: Precision,
    mut f: impl FnMut(usize, usize) -> f64,
) -> Result<PackedMatrix> {
    let ns = shape.slopes;
    let v_start = if precision == Precision::I16 {
        ns.next_multiple_of(kernel::LINE)
    } else {
        ns
    };
    let cols = v_start + shape.cols() - ns;
    PackedMatrix::from_fn(shape.rows(), cols, precision, |i, j| {
        if j < ns {
            f(i, j)
        } else if j < v_start {
            0.0
        } else {
            f(i, j - v_start + ns)
        }
    })
}

#[cfg(test)]
mod tests;
