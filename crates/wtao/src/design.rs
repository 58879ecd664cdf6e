//! From a system description to a checked controller: the design pipeline of DESIGN.md.
//!
//! ```text
//! SystemConfig -> pupil -> mirrors (layout, influence, stroke) -> mode spaces (natural / Zernike /
//! KL, Gram–Schmidt, cross-fits M_w, M_t, C_wt) -> sensor -> H_t, H_w (push-pull or measured)
//! -> H_t† (eq. H) -> control::Matrices -> closed-loop T and its eigenvalues
//! ```
//!
//! With `modes.gram_schmidt = true` (the presets) the tweeter basis is built, as DESIGN.md found
//! necessary, from the woofer's modes fitted by the tweeter followed by the tweeter's natural
//! modes, so that C_wt = [I 0] and M_w = M_t = I (the paper's assumptions); otherwise the two
//! bases are used as configured and the cross-fit matrices come from pupil integrals.

use std::path::Path;
use std::time::Instant;

use faer::Mat;
use faer::sparse::SparseColMatRef;

use crate::atmosphere::VonKarman;
use crate::config::SystemConfig;
use crate::control::krylov::{
    ClosedLoop, KrylovOptions, KrylovSpectrum, LoopOperator, SpectrumMethod,
};
use crate::control::law::{FoldedLaw, InputBlocks, Matrices, ModalGains, Strategy};
use crate::control::stability::{
    Eigenvalue, LoopParams, ModalStability, ParametersReport, Spectrum, StabilityReport, StateSpace,
};
use crate::io::design_file::{self, DesignParts, MirrorPart};
use crate::io::fits;
use crate::modes::{self, CrossFit, ModeBasis, Truncation};
use crate::modes::{Basis, BasisConfig};
use crate::optics::mirror::{self, ActuatorGrid, Mirror, Stroke};
use crate::optics::mirror::{InfluenceConfig, MirrorConfig};
use crate::optics::pupil::{Pupil, Spiders};
use crate::rtc::{RtController, RtOptions, Strokes};
use crate::sensing::calibration::{self, PushPull};
use crate::sensing::calibration::{CalibrationConfig, Poke};
use crate::sensing::reconstructor::ReconstructorKind;
use crate::sensing::reconstructor::{self, ActuatorPenalty, Diagnostics, Method};
use crate::sensing::shack_hartmann::ShackHartmann;
use crate::{Error, Result};

/// Largest influence cube written to a design file, in values (2²⁵ values = 256 MiB of f64).
pub const MAX_INFLUENCE_CUBE: usize = 1 << 25;

/// A mirror's mode space (for the tweeter: what fits the woofer's modes and supplies the
/// Gram–Schmidt candidates; for the woofer: its modes) keeps the natural modes whose eigenvalue is
/// at least this fraction of the first.
/// Weaker ones are actuator patterns the pupil barely sees (actuators outside or at its edge): a
/// unit-RMS mode costs 1/√λ of command norm, so fitting with them buys a slightly smaller fit
/// error with hundreds of times the stroke. On the shaneao preset the full space (down to 1e-12)
/// gave woofer fit errors 0.016 median / 0.024 max but tweeter modes needing up to 3.8 mm of
/// surface per metre RMS, which saturated the MEMS in closed loop (406 nm residual); at 1e-2 the
/// fit errors are 0.023 / 0.058, the largest command per unit mode 8.7, and the loop reaches
/// 81 nm without clipping. On the elt-like preset the woofer's full space held modes needing
/// 3.6·10⁵ m of surface per metre of mode, which saturated the woofer and made the loop diverge.
pub const MODE_SPACE_THRESHOLD: f64 = 1e-2;

/// The natural modes of influence matrix `r` above [`MODE_SPACE_THRESHOLD`], at least `needed` of
/// them (when the mirror has that many); `points` are the pupil's, for the symmetry search.
fn mode_space(
    r: &SparseColMatRef<'_, usize, f64>,
    pupil: &Pupil,
    points: &[(f64, f64)],
    needed: usize,
) -> Result<ModeBasis> {
    let full = modes::natural_modes_symmetric(r, pupil.weights(), points, Truncation::All)?;
    let lambda = full.values();
    let above = lambda
        .iter()
        .take_while(|&&l| l >= MODE_SPACE_THRESHOLD * lambda[0])
        .count();
    full.truncated(Truncation::Count(above.max(needed).min(full.n_modes())))
}

/// A woofer mode whose relative tweeter fit error exceeds this is reported as poorly fitted.
pub const FIT_WARNING: f64 = 0.1;

/// A woofer mode whose [`sensed_errors`] entry exceeds this is reported as seen unlike its
/// tweeter fit (shaneao's worst is 0.06).
pub const SENSED_WARNING: f64 = 0.2;

/// The median and the largest value of `v` (0, 0 when empty).
pub fn median_and_max(v: &[f64]) -> (f64, f64) {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let median = if s.is_empty() { 0.0 } else { s[s.len() / 2] };
    (median, s.last().copied().unwrap_or(0.0))
}

/// The index and value of the largest entry of `v` ((0, 0) when empty).
pub fn worst(v: &[f64]) -> (usize, f64) {
    v.iter()
        .copied()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap_or((0, 0.0))
}

/// A built system: optics, modes, matrices and the loop parameters, with the diagnostics.
#[derive(Debug)]
pub struct Design {
    /// The description it was built from.
    pub config: SystemConfig,
    /// The sampled pupil.
    pub pupil: Pupil,
    /// The tweeter.
    pub tweeter: Mirror,
    /// The woofer.
    pub woofer: Mirror,
    /// The Shack-Hartmann sensor.
    pub sensor: ShackHartmann,
    /// The tweeter's mode basis (A_t and the modes on the pupil).
    pub tweeter_modes: ModeBasis,
    /// The woofer's mode basis (A_w).
    pub woofer_modes: ModeBasis,
    /// The controller's matrices (A_t, A_w, H_t, H_w, H_t†, M_t, M_w, C_wt).
    pub matrices: Matrices,
    /// The loop parameters (gains, β, delay, rate).
    pub params: LoopParams,
    /// Per-mode gains in place of `params`' scalar gains (`[control] modal_gains`), if any.
    pub modal_gains: Option<ModalGains>,
    /// Diagnostics of what was built.
    pub report: Report,
}

/// What a user checks before trusting a design.
#[derive(Clone, Debug)]
pub struct Report {
    /// Valid subapertures and slopes.
    pub valid_subapertures: usize,
    /// Number of slopes n_s.
    pub slopes: usize,
    /// Tweeter actuators reaching the pupil, of all.
    pub tweeter_actuators_illuminated: usize,
    /// Woofer actuators reaching the pupil, of all.
    pub woofer_actuators_illuminated: usize,
    /// The design cross-fit (C_wt, M_w, M_t as used by the controller).
    pub cross_fit: CrossFit,
    /// Per woofer mode: relative RMS residual of its best fit by the tweeter.
    pub woofer_fit_errors: Vec<f64>,
    /// Per woofer mode: how differently the sensor sees it from its tweeter fit, through the
    /// reconstructor (see [`sensed_errors`]).
    pub woofer_sensed_errors: Vec<f64>,
    /// Petal pistons the tweeter's own modes leave out (0 without Gram–Schmidt or spiders, or
    /// with `modes.exclude_petals = false`).
    pub petals_excluded: usize,
    /// Tweeter → woofer → tweeter identity error on the overlap, as built by the hardware.
    pub overlap_error: f64,
    /// Largest |C_wt − [I 0]| when Gram–Schmidt was used.
    pub c_wt_identity_error: Option<f64>,
    /// Reconstructor diagnostics (condition numbers, noise propagation).
    pub reconstructor: Diagnostics,
    /// Condition number of H_w.
    pub condition_h_w: f64,
    /// Seconds spent building.
    pub build_seconds: f64,
    /// Seconds spent in each stage of the build, in order (names as in [`Design::build`]).
    pub stage_seconds: Vec<(&'static str, f64)>,
}

/// What `wtao design` prints, as data ([`Design::summary`]; Python's `Design.report`).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Summary {
    /// The system's one-line description.
    pub description: String,
    /// Pupil points across, diameter and central obstruction (m), illuminated points.
    pub pupil_grid: usize,
    /// Telescope diameter, m.
    pub diameter_m: f64,
    /// Central obstruction, m.
    pub obstruction_m: f64,
    /// Illuminated pupil points.
    pub pupil_points: usize,
    /// Subapertures across the sensor.
    pub subapertures_across: usize,
    /// Valid subapertures (illuminated fraction at least `valid_fraction`).
    pub valid_subapertures: usize,
    /// The illuminated-fraction threshold of a valid subaperture.
    pub valid_fraction: f64,
    /// Slopes (2 × valid subapertures).
    pub slopes: usize,
    /// The tweeter's actuators and modes.
    pub tweeter: MirrorSummary,
    /// The woofer's actuators and modes.
    pub woofer: MirrorSummary,
    /// Petal pistons the tweeter's own modes leave out.
    pub petals_excluded: usize,
    /// Median and largest relative RMS error of the woofer modes' tweeter fits.
    pub woofer_fit_error: [f64; 2],
    /// Median and largest sensed error of the woofer modes against their fits, and the worst mode.
    pub woofer_sensed_error: [f64; 2],
    /// The woofer mode the sensor sees least like its fit.
    pub woofer_sensed_worst_mode: usize,
    /// Largest |C_wt − [I 0]| with Gram–Schmidt.
    pub c_wt_identity_error: Option<f64>,
    /// The overlap identity's error as built.
    pub overlap_error: f64,
    /// Condition number of H_t.
    pub condition_h_t: f64,
    /// Condition number of H_w.
    pub condition_h_w: f64,
    /// The reconstructor's kind (TOML spelling).
    pub reconstructor: String,
    /// Condition number of the system the reconstructor solves.
    pub condition_system: f64,
    /// trace(H†H†ᵀ), (m RMS per rad)².
    pub noise_propagation: f64,
    /// The loop parameters.
    pub parameters: ParametersReport,
    /// The full closed loop's verdict, when analysed.
    pub closed_loop: Option<ClosedLoopSummary>,
    /// The design's warnings ([`Design::warnings`]).
    pub warnings: Vec<String>,
    /// Seconds the build took, in all and per stage.
    pub build_seconds: f64,
    /// (stage, seconds), in build order.
    pub stage_seconds: Vec<(String, f64)>,
}

/// One mirror's sizes in a [`Summary`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct MirrorSummary {
    /// Actuators.
    pub actuators: usize,
    /// Actuators reaching the pupil.
    pub illuminated_actuators: usize,
    /// Modes controlled.
    pub modes: usize,
}

/// The full closed loop's spectrum in a [`Summary`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct ClosedLoopSummary {
    /// States of T.
    pub states: usize,
    /// `"dense"` or `"krylov"` ([`ClosedLoop::method`]).
    pub method: &'static str,
    /// Krylov dimension reached, for Krylov.
    pub krylov_dim: Option<usize>,
    /// Largest Ritz residual of the reported eigenvalues, for Krylov.
    pub max_ritz_residual: Option<f64>,
    /// Largest |λ| (dense only: Krylov sees only the controllable part).
    pub spectral_radius: Option<f64>,
    /// Largest controllable |λ|.
    pub controllable_spectral_radius: f64,
    /// Every controllable eigenvalue inside the unit circle.
    pub stable: bool,
}

/// Wall-clock times of the stages of a build.
struct Stages {
    last: Instant,
    done: Vec<(&'static str, f64)>,
}

impl Stages {
    fn new() -> Self {
        Stages {
            last: Instant::now(),
            done: vec![],
        }
    }
    fn mark(&mut self, name: &'static str) {
        let now = Instant::now();
        let dt = (now - self.last).as_secs_f64();
        self.last = now;
        self.done.push((name, dt));
    }
}

impl Design {
    /// Builds the design from a validated configuration (whose file paths
    /// [`SystemConfig::load`] has already resolved against the configuration's folder).
    pub fn build(config: &SystemConfig) -> Result<Design> {
        let start = Instant::now();
        let mut stages = Stages::new();
        let cfg = config;
        let pupil = Pupil::new(
            cfg.pupil.grid,
            cfg.telescope.diameter_m,
            cfg.telescope.obstruction_m / cfg.telescope.diameter_m,
            cfg.telescope.spiders.as_ref().map(|s| Spiders {
                count: s.count as usize,
                width: s.width_m,
                angle: s.angle_deg.to_radians(),
            }),
        )?;
        let tweeter = build_mirror(&cfg.tweeter, &pupil, "tweeter")?;
        let woofer = build_mirror(&cfg.woofer, &pupil, "woofer")?;
        let sensor = ShackHartmann::new(
            &pupil,
            cfg.sensor.subapertures_across,
            cfg.sensor.valid_fraction,
        )?;
        let points: Vec<(f64, f64)> = pupil.positions().iter().map(|p| (p[0], p[1])).collect();
        let turbulence = turbulence(cfg)?;
        stages.mark("pupil, mirrors, sensor");

        let r_t = tweeter.opd_influence().as_ref();
        let r_w = woofer.opd_influence().as_ref();
        // Each mirror's space keeps its natural modes above MODE_SPACE_THRESHOLD, but never fewer
        // than its basis is asked for.
        let needed_t = match cfg.modes.tweeter.truncation() {
            Some(Truncation::Count(n)) => n,
            _ => cfg.default_tweeter_modes(sensor.n_slopes()),
        }
        .max(r_w.ncols());
        let t_space = mode_space(&r_t, &pupil, &points, needed_t)?;
        stages.mark("tweeter natural modes");
        let needed_w = match cfg.modes.woofer.truncation() {
            Some(Truncation::Count(n)) => n + 1, // piston is dropped afterwards
            _ => 0,
        };
        let w_space = mode_space(&r_w, &pupil, &points, needed_w)?;
        let n_t_default = cfg
            .default_tweeter_modes(sensor.n_slopes())
            .min(t_space.n_modes());
        // Piston is invisible to a Shack-Hartmann sensor: no basis controls it.
        let woofer_basis = without_piston(select_basis(
            &cfg.modes.woofer,
            &w_space,
            &points,
            &pupil,
            turbulence.as_ref(),
            w_space.n_modes(),
            "modes.woofer",
        )?)?;
        let piston = Mat::<f64>::from_fn(pupil.n_valid(), 1, |_, _| 1.0);
        stages.mark("woofer natural modes");

        let (
            tweeter_modes,
            woofer_modes,
            cross_fit,
            woofer_fit_errors,
            overlap_error,
            c_wt_identity_error,
        ) = if cfg.modes.gram_schmidt {
            let petals = if cfg.modes.exclude_petals {
                pupil.petals()
            } else {
                Vec::new()
            };
            let petals = Mat::<f64>::from_fn(pupil.n_valid(), petals.len(), |i, k| petals[k][i]);
            // The Gram–Schmidt leaves out piston and the petals, directions of the tweeter's space.
            let explicit = match cfg.modes.tweeter.truncation() {
                Some(Truncation::Count(n)) => Some(n),
                _ => None,
            };
            let n_t = explicit.unwrap_or_else(|| {
                n_t_default
                    .min(t_space.n_modes().saturating_sub(1 + petals.ncols()))
                    .max(woofer_basis.n_modes())
            });
            // The order in which the tweeter's own modes join the woofer's: its natural modes,
            // or its KL modes (spatial-frequency order, which keeps waffle-like natural modes of
            // narrow influence functions, invisible to the sensor, out of the truncated basis).
            let kl;
            let candidates = match cfg.modes.tweeter.basis {
                Basis::Natural => &t_space,
                Basis::Kl => {
                    let turb = turbulence.as_ref().ok_or_else(|| {
                        Error::invalid("modes.tweeter.basis", "kl", "needs an [atmosphere] table")
                    })?;
                    kl = modes::kl_modes(&t_space, &points, turb, Truncation::All)?;
                    &kl
                }
                Basis::Zernike => {
                    return Err(Error::invalid(
                        "modes.tweeter.basis",
                        "zernike",
                        "with gram_schmidt = true the tweeter basis must be natural or kl \
                         (Zernikes are not orthonormal on an annular pupil)",
                    ));
                }
            };
            let shared = modes::shared_modes_excluding(
                &woofer_basis,
                &w_space,
                candidates,
                n_t,
                Some(piston.as_ref()),
                (petals.ncols() > 0).then_some(petals.as_ref()),
            )
            .map_err(|e| match (explicit, e) {
                (Some(n), Error::InvalidParameter { name, allowed, .. }) if name == "n_tweeter" => {
                    Error::invalid("modes.tweeter.count", n, allowed)
                }
                (_, e) => e,
            })?;
            let ident = identity_error(&shared.cross.c_wt);
            (
                shared.tweeter,
                shared.woofer,
                shared.cross,
                shared.tweeter_fit_errors,
                shared.as_built.overlap_error,
                Some(ident),
            )
        } else {
            let t = without_piston(select_basis(
                &cfg.modes.tweeter,
                &t_space,
                &points,
                &pupil,
                turbulence.as_ref(),
                n_t_default + 1,
                "modes.tweeter",
            )?)?;
            let cross = modes::cross_fit(&woofer_basis, &t)?;
            let (errors, overlap) = (cross.fit_errors.clone(), cross.overlap_error);
            (t, woofer_basis, cross, errors, overlap, None)
        };
        drop(t_space);
        stages.mark("shared modes and cross-fits");

        let (h_t, h_w) = interaction_matrices(
            cfg,
            &tweeter,
            &woofer,
            &sensor,
            &tweeter_modes,
            &woofer_modes,
        )?;
        stages.mark("interaction matrices");
        let recon = build_reconstructor(
            cfg,
            &h_t,
            &tweeter_modes,
            &tweeter,
            &points,
            turbulence.as_ref(),
        )?;
        let condition_h_w = condition_number(&h_w)?;
        let woofer_sensed_errors = sensed_errors(recon.matrix(), &h_w, &h_t, &cross_fit);
        stages.mark("reconstructor");
        let matrices = Matrices {
            a_t: tweeter_modes.a().to_owned(),
            a_w: woofer_modes.a().to_owned(),
            h_t,
            h_w,
            recon: recon.matrix().to_owned(),
            m_t: cross_fit.m_t.clone(),
            m_w: cross_fit.m_w.clone(),
            c_wt: cross_fit.c_wt.clone(),
        };
        matrices.dims()?;
        let params = cfg.control_params();
        params.validate()?;
        let modal_gains = cfg
            .control
            .modal_gains
            .as_deref()
            .map(|path| read_modal_gains(path, matrices.dims()?))
            .transpose()?;
        let report = Report {
            valid_subapertures: sensor.valid_subapertures().len(),
            slopes: sensor.n_slopes(),
            tweeter_actuators_illuminated: tweeter.illuminated_actuators().len(),
            woofer_actuators_illuminated: woofer.illuminated_actuators().len(),
            cross_fit,
            woofer_fit_errors,
            woofer_sensed_errors,
            petals_excluded: if cfg.modes.gram_schmidt && cfg.modes.exclude_petals {
                pupil.petal_count()
            } else {
                0
            },
            overlap_error,
            c_wt_identity_error,
            reconstructor: recon.diagnostics().clone(),
            condition_h_w,
            build_seconds: start.elapsed().as_secs_f64(),
            stage_seconds: stages.done,
        };
        Ok(Design {
            config: cfg.clone(),
            pupil,
            tweeter,
            woofer,
            sensor,
            tweeter_modes,
            woofer_modes,
            matrices,
            params,
            modal_gains,
            report,
        })
    }

    /// What a user must be warned of before trusting this design: woofer modes the tweeter fits
    /// poorly (the paper's key assumption fails for them, [`FIT_WARNING`]) and woofer modes the
    /// sensor sees unlike their tweeter fit ([`SENSED_WARNING`]), with the spider petals' part in
    /// it when they are among the tweeter's modes.
    pub fn warnings(&self) -> Vec<String> {
        let r = &self.report;
        let mut out = vec![];
        let poor: Vec<String> = r
            .woofer_fit_errors
            .iter()
            .enumerate()
            .filter(|(_, e)| **e > FIT_WARNING)
            .map(|(i, e)| format!("{i} ({e:.3})"))
            .collect();
        if !poor.is_empty() {
            out.push(format!(
                "{} woofer mode(s) are fitted by the tweeter with a relative error above \
                 {FIT_WARNING}: {}; the paper's key assumption (the tweeter can produce the \
                 woofer's modes) does not hold for them",
                poor.len(),
                poor.join(", ")
            ));
        }
        let unlike = r
            .woofer_sensed_errors
            .iter()
            .filter(|e| **e > SENSED_WARNING)
            .count();
        if unlike > 0 {
            let (mode, max) = worst(&r.woofer_sensed_errors);
            let hint = if self.pupil.petal_count() == r.petals_excluded {
                ""
            } else {
                "; the spider vanes' petal pistons are among the tweeter's modes, which \
                 modes.exclude_petals = true (with modes.gram_schmidt) leaves out"
            };
            out.push(format!(
                "the sensor sees {unlike} woofer mode(s) unlike their tweeter fit (relative error \
                 above {SENSED_WARNING}, worst {max:.2} for mode {mode}): the slopes of their \
                 tweeter-fit residual reconstruct to other tweeter modes, so the loop hands them \
                 between the mirrors imperfectly{hint}"
            ));
        }
        out
    }

    /// The eigenvalues of the full closed-loop matrix T over [a_t, a_w, v, ā_w (, delay)], each
    /// marked controllable or not, computed exactly from a smaller matrix.
    ///
    /// The states a_t = A_t c_t, a_w = A_w c_w, ā_w = A_w c̄_w (with v and the delay line) form
    /// a T-invariant subspace that contains the input's range, so T is block triangular in
    /// [that subspace, its complement]. On the subspace T is the modal closed loop, the same
    /// [`StateSpace`] with A_t = I and A_w = I (A† A = I: every design basis has full column
    /// rank), analysed as usual. On the complement (actuator patterns outside the span of A,
    /// which A† maps to zero, so the sensor never sees them) T acts as γ_t on the tweeter's,
    /// and as [[γ_w, 0], [1 − β, β]] on the woofer's (a_w, ā_w) pairs: eigenvalues γ_t
    /// (n_at − n_t times), γ_w and β (n_aw − n_w times each), all uncontrollable. This gives
    /// the spectrum of the full T (same count, same values to rounding) at the cost of a
    /// (n_t + 3 n_w)-state problem instead of an (n_at + 2 n_aw + n_w)-state one; see
    /// [`Design::actuator_space_spectrum`] for the direct computation.
    ///
    /// When the paper's assumptions hold to [`DECOUPLED_TOL`] (no extra delay, H_t† H_t = I and
    /// M_w C_wt = [I 0] on the tweeter modes beyond the woofer's, as Gram–Schmidt with a
    /// least-squares reconstructor gives), those isolated tweeter modes drive nothing else: T is
    /// block triangular with the (4 n_w)-state shared system on top and (γ_t − g_t) I below,
    /// whose eigenvalues are controllable (their left eigenvectors meet the input through
    /// −g_t H_t†'s rows). Only the shared block is then analysed, which is what makes the
    /// ELT-size design affordable (a 1200-state instead of a 5532-state eigenproblem and
    /// staircase). Otherwise the modal closed loop is analysed whole.
    pub fn spectrum(&self) -> Result<Spectrum> {
        self.spectrum_split(isolated_modes_split(
            &self.matrices,
            &self.params,
            self.modal_gains.as_ref(),
        )?)
    }

    /// [`Design::spectrum`] with the isolated modes split off or not.
    fn spectrum_split(&self, split: bool) -> Result<Spectrum> {
        let d = self.matrices.dims()?;
        let (mut spectrum, _) = modal_spectrum(
            &self.matrices,
            &self.params,
            self.modal_gains.as_ref(),
            split,
        )?;
        let g = &self.params.gains;
        let null = |value: f64, count: usize| {
            std::iter::repeat_n(
                Eigenvalue {
                    value: faer::c64::new(value, 0.0),
                    controllable: false,
                },
                count,
            )
        };
        let extra_w = d.woofer_actuators - d.woofer_modes;
        spectrum
            .eigenvalues
            .extend(null(g.gamma_tweeter, d.tweeter_actuators - d.tweeter_modes));
        spectrum.eigenvalues.extend(null(g.gamma_woofer, extra_w));
        spectrum.eigenvalues.extend(null(self.params.beta, extra_w));
        spectrum.eigenvalues.sort_by(|a, b| {
            b.value
                .norm()
                .total_cmp(&a.value.norm())
                .then(b.value.im.total_cmp(&a.value.im))
        });
        Ok(spectrum)
    }

    /// The same spectrum as [`Design::spectrum`], computed directly on the full actuator-space
    /// T (dense, (n_at + 2 n_aw + n_w + d n_s)² entries: affordable only for small systems).
    pub fn actuator_space_spectrum(&self) -> Result<Spectrum> {
        StateSpace::with_modal_gains(&self.matrices, &self.params, self.modal_gains.as_ref())?
            .spectrum()
    }

    /// States of the full closed-loop T over [a_t, a_w, v, ā_w (, delay)]: n_at + 2 n_aw + n_w + d n_s.
    pub fn full_states(&self) -> Result<usize> {
        let d = self.matrices.dims()?;
        Ok(d.tweeter_actuators
            + 2 * d.woofer_actuators
            + d.woofer_modes
            + self.params.delay * d.slopes)
    }

    /// The largest controllable eigenvalues of the full T by block Arnoldi on the modal closed
    /// loop's action ([`LoopOperator::modal`]; the actuator null spaces are uncontrollable).
    pub fn krylov_spectrum(&self, opts: &KrylovOptions) -> Result<KrylovSpectrum> {
        LoopOperator::modal_with(&self.matrices, &self.params, self.modal_gains.as_ref())?
            .spectrum(opts)
    }

    /// The full T analysed by `method`: [`SpectrumMethod::Auto`] is dense when the dense eigenproblem
    /// (the shared block when the isolated modes split off, else the whole modal T) has at most
    /// [`crate::control::krylov::KRYLOV_ABOVE_STATES`] states, Krylov otherwise.
    pub fn closed_loop(&self, method: SpectrumMethod, opts: &KrylovOptions) -> Result<ClosedLoop> {
        opts.validate()?;
        let d = self.matrices.dims()?;
        let (nt, nw) = (d.tweeter_modes, d.woofer_modes);
        let modal = nt + 3 * nw + self.params.delay * d.slopes;
        // The split check is a product of H_t† with H_t's isolated columns: done once.
        let mut split = None;
        let dense = match method {
            SpectrumMethod::Dense => true,
            SpectrumMethod::Krylov => false,
            SpectrumMethod::Auto if !method.uses_krylov(modal) => true,
            SpectrumMethod::Auto => {
                let s =
                    isolated_modes_split(&self.matrices, &self.params, self.modal_gains.as_ref())?;
                split = Some(s);
                s && !method.uses_krylov(4 * nw)
            }
        };
        if !dense {
            return Ok(ClosedLoop::Krylov(self.krylov_spectrum(opts)?));
        }
        let split = match split {
            Some(s) => s,
            None => isolated_modes_split(&self.matrices, &self.params, self.modal_gains.as_ref())?,
        };
        Ok(ClosedLoop::Dense(self.spectrum_split(split)?))
    }

    /// What `wtao design` prints, with the full closed loop when it was analysed.
    pub fn summary(&self, closed_loop: Option<&ClosedLoop>) -> Summary {
        let (c, r, m) = (&self.config, &self.report, &self.matrices);
        let (fit_med, fit_max) = median_and_max(&r.woofer_fit_errors);
        let (sensed_med, sensed_max) = median_and_max(&r.woofer_sensed_errors);
        let mirror = |mirror: &Mirror, illuminated, modes| MirrorSummary {
            actuators: mirror.n_actuators(),
            illuminated_actuators: illuminated,
            modes,
        };
        Summary {
            description: c.description.clone(),
            pupil_grid: c.pupil.grid,
            diameter_m: c.telescope.diameter_m,
            obstruction_m: c.telescope.obstruction_m,
            pupil_points: self.pupil.n_valid(),
            subapertures_across: c.sensor.subapertures_across,
            valid_subapertures: r.valid_subapertures,
            valid_fraction: c.sensor.valid_fraction,
            slopes: r.slopes,
            tweeter: mirror(
                &self.tweeter,
                r.tweeter_actuators_illuminated,
                m.a_t.ncols(),
            ),
            woofer: mirror(&self.woofer, r.woofer_actuators_illuminated, m.a_w.ncols()),
            petals_excluded: r.petals_excluded,
            woofer_fit_error: [fit_med, fit_max],
            woofer_sensed_error: [sensed_med, sensed_max],
            woofer_sensed_worst_mode: worst(&r.woofer_sensed_errors).0,
            c_wt_identity_error: r.c_wt_identity_error,
            overlap_error: r.overlap_error,
            condition_h_t: r.reconstructor.condition_h,
            condition_h_w: r.condition_h_w,
            reconstructor: c.reconstructor.kind.name().to_string(),
            condition_system: r.reconstructor.condition_system,
            noise_propagation: r.reconstructor.noise_propagation,
            parameters: ParametersReport::new(&self.params),
            closed_loop: closed_loop.map(|s| ClosedLoopSummary {
                states: self.full_states().unwrap_or_default(),
                method: s.method(),
                krylov_dim: match s {
                    ClosedLoop::Krylov(k) => Some(k.dim),
                    ClosedLoop::Dense(_) => None,
                },
                max_ritz_residual: match s {
                    ClosedLoop::Krylov(k) => Some(k.max_residual()),
                    ClosedLoop::Dense(_) => None,
                },
                spectral_radius: s.spectral_radius(),
                controllable_spectral_radius: s.controllable_spectral_radius(),
                stable: s.stable(),
            }),
            warnings: self.warnings(),
            build_seconds: r.build_seconds,
            stage_seconds: r
                .stage_seconds
                .iter()
                .map(|&(name, s)| (name.to_string(), s))
                .collect(),
        }
    }

    /// What `wtao stability --config/--preset … --json` prints: the modal verdict of the loop
    /// parameters, and the full closed loop of this design by [`SpectrumMethod::Auto`] (which decides
    /// `stable`); `system` names it.
    pub fn stability_report(&self, system: &str) -> Result<StabilityReport> {
        let full = self.closed_loop(SpectrumMethod::Auto, &KrylovOptions::default())?;
        self.stability_report_of(system, &full)
    }

    /// [`Design::stability_report`] for a closed loop already analysed: `full` for the dense
    /// method, `krylov` for the Krylov one, and `method` names which ran.
    pub fn stability_report_of(&self, system: &str, full: &ClosedLoop) -> Result<StabilityReport> {
        let period = self.params.period_s();
        let mut report = ModalStability::new(&self.params)?.report();
        report.system = Some(system.to_string());
        report.method = Some(full.method().to_string());
        report.full_states = Some(self.full_states()?);
        match full {
            ClosedLoop::Dense(s) => report.full = Some(s.report(period)),
            ClosedLoop::Krylov(k) => report.krylov = Some(k.report(period)),
        }
        report.stable = full.stable();
        Ok(report)
    }

    /// The real-time controller of this design for `strategy`: its gains, the mirrors' strokes,
    /// its β and delay (the law folded on `par`); what simulation and Python's `Controller` run.
    pub fn rt_controller(
        &self,
        strategy: Strategy,
        par: faer::Par,
        precision: crate::rtc::kernel::Precision,
    ) -> Result<RtController> {
        let p = &self.params;
        let law = FoldedLaw::with_modal_gains(
            &self.matrices,
            p.gains,
            self.modal_gains.as_ref(),
            strategy,
            par,
        )?;
        let strokes = Strokes {
            tweeter: self.tweeter.stroke().to_vec(),
            woofer: self.woofer.stroke().to_vec(),
        };
        let mut options = RtOptions::new(p.beta, p.delay);
        options.precision = precision;
        RtController::from_law(&law, strokes, options)
    }

    /// Writes the design file: one named image HDU per matrix, the pupil mask, the influence
    /// cubes (surface per unit command, when no larger than [`MAX_INFLUENCE_CUBE`] values) and the
    /// loop parameters as header keys. Returns the names of HDUs left out, with why.
    pub fn write_fits(&self, path: &Path) -> Result<Vec<String>> {
        let mut skipped = vec![];
        let infl_t = influence_cube(&self.tweeter, &self.pupil, "INFL_T", &mut skipped)?;
        let infl_w = influence_cube(&self.woofer, &self.pupil, "INFL_W", &mut skipped)?;
        let grids = [
            ActuatorGrid::of(&self.tweeter),
            ActuatorGrid::of(&self.woofer),
        ];
        // The sensor's camera: what a live loop needs to turn camera frames into slopes. A
        // camera the TOML asks for must fit; the default one (no [sensor.lenslets]) is left out
        // of the file, with why, where it does not fit the pupil's sampling (elt-like).
        let camera = match crate::live::pixels::Camera::of(self) {
            Ok(c) => Some(c.tables()),
            Err(e) if self.config.sensor.lenslets.is_none() => {
                skipped.push(format!(
                    "WFS_SUBAPS, WFS_CALIB: the default camera does not fit this system ({e}); \
                     give [sensor.lenslets] for `wtao run --input pixels` and `wtao display`"
                ));
                None
            }
            Err(e) => return Err(e),
        };
        // The real-time controller clips each mirror to one stroke: the smallest of its
        // actuators' (they are all equal unless the TOML gives them one by one).
        let part = |grid, mirror: &Mirror, influence| MirrorPart {
            grid,
            stroke_m: min_stroke(mirror.stroke()),
            influence,
        };
        let mask = self.pupil.mask();
        design_file::write(
            path,
            &DesignParts {
                params: &self.params,
                matrices: &self.matrices,
                grid: self.pupil.grid_size(),
                pupil: &mask,
                diameter_m: self.config.telescope.diameter_m,
                tweeter: part(&grids[0], &self.tweeter, infl_t.as_deref()),
                woofer: part(&grids[1], &self.woofer, infl_w.as_deref()),
                camera: camera.as_ref(),
                modal_gains: self.modal_gains.as_ref(),
            },
        )?;
        Ok(skipped)
    }
}

fn min_stroke(stroke: &[f64]) -> f64 {
    stroke.iter().copied().fold(f64::INFINITY, f64::min)
}

/// Largest coupling (relative to 1) between the isolated tweeter modes and the rest that
/// [`Design::spectrum`] treats as zero when it splits them off.
pub const DECOUPLED_TOL: f64 = 1e-9;

/// The spectrum of the modal closed loop, and whether the isolated tweeter modes were split
/// off (see [`Design::spectrum`]).
fn modal_spectrum(
    m: &Matrices,
    p: &LoopParams,
    modal: Option<&ModalGains>,
    split: bool,
) -> Result<(Spectrum, bool)> {
    let d = m.dims()?;
    let (nt, nw) = (d.tweeter_modes, d.woofer_modes);
    if split {
        // The shared block: the states of the first n_w tweeter modes and the woofer's, built
        // alone (the whole modal F, G and C are about 1 GB at ELT size).
        let ss = modal_state_space(m, p, modal, nw)?;
        let t11 = &ss.f + &ss.g * &ss.c;
        let mut s = Spectrum::analyse(t11.as_ref(), ss.g.as_ref())?;
        let lambda = faer::c64::new(p.gains.gamma_tweeter - p.gains.gain_tweeter, 0.0);
        if s.eigenvalues
            .iter()
            .all(|e| (e.value - lambda).norm() > 1e-6)
        {
            s.eigenvalues.extend(std::iter::repeat_n(
                Eigenvalue {
                    value: lambda,
                    controllable: true,
                },
                nt - nw,
            ));
            return Ok((s, true));
        }
    }
    Ok((modal_state_space(m, p, modal, nt)?.spectrum()?, false))
}

/// Whether [`Design::spectrum`] splits the isolated tweeter modes off: no extra delay, more
/// tweeter modes than woofer modes, and [`isolated_modes_decouple`].
fn isolated_modes_split(m: &Matrices, p: &LoopParams, modal: Option<&ModalGains>) -> Result<bool> {
    let d = m.dims()?;
    // The isolated modes' eigenvalue γ_t − g_t is one scalar gain's.
    Ok(modal.is_none()
        && p.delay == 0
        && d.tweeter_modes > d.woofer_modes
        && isolated_modes_decouple(m, d.woofer_modes)?)
}

/// Whether H_t† H_t = I and M_w C_wt = 0 hold to [`DECOUPLED_TOL`] on the tweeter modes
/// `n_w..` (the columns through which they would reach the shared system).
fn isolated_modes_decouple(m: &Matrices, nw: usize) -> Result<bool> {
    let nt = m.h_t.ncols();
    let p = &m.m_w * &m.c_wt;
    if (nw..nt).any(|j| (0..nw).any(|i| p[(i, j)].abs() > DECOUPLED_TOL)) {
        return Ok(false);
    }
    let mut x = Mat::<f64>::zeros(nt, nt - nw);
    let work = (nt * (nt - nw)) as f64 * m.h_t.nrows() as f64;
    faer::linalg::matmul::matmul(
        x.as_mut(),
        faer::Accum::Replace,
        m.recon.as_ref(),
        m.h_t.subcols(nw, nt - nw),
        1.0,
        crate::math::par_above(work, 2e9),
    );
    for j in 0..nt - nw {
        x[(nw + j, j)] -= 1.0;
    }
    Ok(x.norm_max() <= DECOUPLED_TOL)
}

/// The closed loop over [c_t, c_w, v, c̄_w (, delay)]: [`StateSpace::new`] with A_t = I and
/// A_w = I, built without forming those identities' products and pseudo-inverses; with only
/// the first `tweeter` tweeter modes' states (all of them: the whole loop; n_w: the shared
/// block of [`Design::spectrum`]'s split, whose rows and columns are those of the whole loop).
fn modal_state_space(
    m: &Matrices,
    p: &LoopParams,
    modal: Option<&ModalGains>,
    tweeter: usize,
) -> Result<StateSpace> {
    p.validate()?;
    let d = m.dims()?;
    let g = p.gains;
    let (nt, nw, ns) = (tweeter.min(d.tweeter_modes), d.woofer_modes, d.slopes);
    let layout = crate::control::stability::StateLayout::new(nt, nw, nw, p.delay, ns);
    let n = layout.delay.end;
    let (t, w, v, wb) = (0, nt, nt + nw, nt + 2 * nw);
    let input = InputBlocks::new(m, &g, modal)?;
    let k = m.m_t.subrows(0, nt) * m.c_wt.transpose(); // M_t C_wtᵀ
    let (recon, h_t) = (input.recon.subrows(0, nt), m.h_t.subcols(0, nt));
    let mut f = Mat::<f64>::zeros(n, n);
    for i in 0..nt {
        f[(t + i, t + i)] = g.gamma_tweeter;
    }
    for i in 0..nw {
        f[(w + i, w + i)] = g.gamma_woofer;
        f[(wb + i, wb + i)] = p.beta;
        f[(wb + i, w + i)] = 1.0 - p.beta;
        f[(v + i, v + i)] = g.alpha;
    }
    f.submatrix_mut(t, v, nt, nw).copy_from(-&k);
    let mut gm = Mat::<f64>::zeros(n, ns);
    gm.submatrix_mut(t, 0, nt, ns)
        .copy_from(-input.recon_scale * recon);
    gm.submatrix_mut(w, 0, nw, ns)
        .copy_from(-input.woofer_scale * &input.woofer);
    gm.submatrix_mut(v, 0, nw, ns)
        .copy_from(-((1.0 - g.alpha) * input.filter_scale) * &input.filter);
    let mut c = Mat::<f64>::zeros(ns, n);
    if p.delay == 0 {
        c.submatrix_mut(0, t, ns, nt).copy_from(h_t);
        c.submatrix_mut(0, wb, ns, nw).copy_from(&m.h_w);
    } else {
        let p0 = layout.delay.start;
        f.submatrix_mut(p0, t, ns, nt).copy_from(h_t);
        f.submatrix_mut(p0, wb, ns, nw).copy_from(&m.h_w);
        for j in 1..p.delay {
            for i in 0..ns {
                f[(p0 + j * ns + i, p0 + (j - 1) * ns + i)] = 1.0;
            }
        }
        for i in 0..ns {
            c[(i, p0 + (p.delay - 1) * ns + i)] = 1.0;
        }
    }
    Ok(StateSpace {
        f,
        g: gm,
        c,
        layout,
    })
}

/// One of the two mirrors of a system.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Which {
    /// The high-order mirror.
    Tweeter,
    /// The low-order, large-stroke mirror.
    Woofer,
}

/// One mirror's modal basis alone (for `wtao modes`): `basis` with `count` modes (all the mirror
/// supports by default, 21 for Zernikes), on the system's pupil.
pub fn mirror_basis(
    cfg: &SystemConfig,
    which: Which,
    basis: Basis,
    count: Option<usize>,
) -> Result<(Pupil, ModeBasis)> {
    let pupil = Pupil::new(
        cfg.pupil.grid,
        cfg.telescope.diameter_m,
        cfg.telescope.obstruction_m / cfg.telescope.diameter_m,
        None,
    )?;
    let (mc, name) = match which {
        Which::Tweeter => (&cfg.tweeter, "tweeter"),
        Which::Woofer => (&cfg.woofer, "woofer"),
    };
    // No basis of a mirror has more modes than it has actuators: refused before any work.
    if let Some(n) = count.filter(|&n| n > mc.actuator_count()) {
        return Err(Error::invalid(
            "--count",
            n,
            format!(
                "the {name} has {} actuators, so at most that many modes",
                mc.actuator_count()
            ),
        ));
    }
    let mirror = build_mirror(mc, &pupil, name)?;
    let space = modes::natural_modes(
        &mirror.opd_influence().as_ref(),
        pupil.weights(),
        Truncation::All,
    )?;
    let points: Vec<(f64, f64)> = pupil.positions().iter().map(|p| (p[0], p[1])).collect();
    let bc = BasisConfig {
        basis,
        count: Some(count.unwrap_or(if basis == Basis::Zernike {
            21
        } else {
            space.n_modes()
        })),
        threshold: None,
    };
    let turbulence = turbulence(cfg)?;
    let b = select_basis(
        &bc,
        &space,
        &points,
        &pupil,
        turbulence.as_ref(),
        space.n_modes(),
        "--basis",
    )?;
    Ok((pupil, b))
}

/// Writes a basis as a FITS cube (mode, y, x) on the pupil grid, zero outside the pupil.
pub fn write_modes(path: &Path, pupil: &Pupil, basis: &ModeBasis) -> Result<()> {
    let n = pupil.grid_size();
    let mut cube = Mat::<f64>::zeros(n * n, basis.n_modes());
    for (j, col) in basis.modes().col_iter().enumerate() {
        for (&g, &v) in pupil.valid_indices().iter().zip(col.iter()) {
            cube[(g, j)] = v;
        }
    }
    let keys = [fits::Key::int(
        "NMODES",
        basis.n_modes() as i64,
        "number of modes",
    )];
    fits::write_mode_cube(path, cube.as_ref(), n, "m", &keys)
}

/// The per-mode gains of `[control] modal_gains` for a system of `dims`; an error names the key.
fn read_modal_gains(path: &Path, dims: crate::control::law::Dims) -> Result<ModalGains> {
    let key = |e: Error| {
        Error::invalid(
            "control.modal_gains",
            path.display(),
            format!("must be a FITS file of per-mode gains for this system: {e}"),
        )
    };
    let gains = design_file::read_modal_gains(path)
        .map_err(key)?
        .ok_or_else(|| {
            key(Error::invalid(
                "file",
                path.display(),
                "has no GAIN_MODES_T and GAIN_MODES_W",
            ))
        })?;
    gains.validate(dims).map_err(key)?;
    Ok(gains)
}

fn turbulence(cfg: &SystemConfig) -> Result<Option<VonKarman>> {
    cfg.atmosphere
        .as_ref()
        .map(|a| {
            // A finite outer scale keeps piston-like covariances finite; 10 km is Kolmogorov in practice.
            VonKarman::new(a.r0_m, if a.l0_m.is_finite() { a.l0_m } else { 1e4 })
        })
        .transpose()
}

pub(crate) fn influence_cube(
    mirror: &Mirror,
    pupil: &Pupil,
    name: &str,
    skipped: &mut Vec<String>,
) -> Result<Option<Vec<f64>>> {
    let n = pupil.grid_size();
    let size = mirror.n_actuators() * n * n;
    if size > MAX_INFLUENCE_CUBE {
        skipped.push(format!(
            "{name}: {} actuators × {n}² would be {:.1} GiB; rebuild it from the configuration",
            mirror.n_actuators(),
            size as f64 * 8.0 / (1u64 << 30) as f64
        ));
        return Ok(None);
    }
    let r = mirror.opd_influence();
    let mut cube = vec![0.0; size];
    let idx = pupil.valid_indices();
    let (col_ptr, row_idx, vals) = (r.symbolic().col_ptr(), r.symbolic().row_idx(), r.val());
    for j in 0..mirror.n_actuators() {
        for k in col_ptr[j]..col_ptr[j + 1] {
            cube[j * n * n + idx[row_idx[k]]] = vals[k] / mirror::REFLECTION;
        }
    }
    Ok(Some(cube))
}

fn build_mirror(m: &MirrorConfig, pupil: &Pupil, which: &str) -> Result<Mirror> {
    let layout = &m.layout;
    let stroke = Stroke::Uniform(m.stroke_m);
    match &m.influence {
        &InfluenceConfig::Gaussian { coupling } => Mirror::new(
            pupil,
            layout,
            m.pitch_m,
            mirror::Influence::Gaussian {
                coupling,
                cutoff: mirror::DEFAULT_CUTOFF,
            },
            &stroke,
        ),
        InfluenceConfig::Measured { file } => {
            let path = file;
            let n_act = layout.positions(m.pitch_m)?.len();
            let cube =
                fits::read_influence_cube(path, None, n_act, pupil.grid_size()).map_err(|e| {
                    Error::invalid(
                        format!("{which}.influence.file"),
                        path.display(),
                        e.to_string(),
                    )
                })?;
            Mirror::new(
                pupil,
                layout,
                m.pitch_m,
                mirror::Influence::Measured {
                    maps: &cube.data,
                    cutoff: 0.0,
                },
                &stroke,
            )
        }
    }
}

fn select_basis(
    b: &BasisConfig,
    space: &ModeBasis,
    points: &[(f64, f64)],
    pupil: &Pupil,
    turbulence: Option<&VonKarman>,
    default_count: usize,
    key: &str,
) -> Result<ModeBasis> {
    let truncation = match b.truncation() {
        Some(t) => t,
        None => Truncation::Count(default_count.min(space.n_modes())),
    };
    match b.basis {
        Basis::Natural => space.truncated(truncation),
        Basis::Zernike => {
            let n = match truncation {
                Truncation::Count(n) => n,
                _ => {
                    return Err(Error::invalid(
                        format!("{key}.threshold"),
                        "set",
                        "zernike bases take a count, not a threshold",
                    ));
                }
            };
            modes::zernike_modes(space, points, pupil.diameter() / 2.0, n)
        }
        Basis::Kl => {
            let turb = turbulence.ok_or_else(|| {
                Error::invalid(
                    format!("{key}.basis"),
                    "kl",
                    "needs an [atmosphere] table for r0 and L0",
                )
            })?;
            modes::kl_modes(space, points, turb, truncation)
        }
    }
}

fn interaction_matrices(
    cfg: &SystemConfig,
    tweeter: &Mirror,
    woofer: &Mirror,
    sensor: &ShackHartmann,
    t_modes: &ModeBasis,
    w_modes: &ModeBasis,
) -> Result<(Mat<f64>, Mat<f64>)> {
    match &cfg.sensor.calibration {
        CalibrationConfig::Measured { file } => {
            let path = file;
            let h_t = fits::read_interaction_matrix(
                path,
                "H_T",
                Some(sensor.n_slopes()),
                Some(t_modes.n_modes()),
            )?;
            let h_w = fits::read_interaction_matrix(
                path,
                "H_W",
                Some(sensor.n_slopes()),
                Some(w_modes.n_modes()),
            )?;
            Ok((h_t, h_w))
        }
        &CalibrationConfig::PushPull {
            poke,
            amplitude_m,
            noise_rad,
            seed,
        } => {
            let pp = PushPull {
                amplitude: amplitude_m,
                noise_rms: noise_rad,
                seed,
            };
            let poke_h = |mirror: &Mirror,
                          basis: &ModeBasis,
                          seed_offset: u64|
             -> Result<Mat<f64>> {
                let how = PushPull {
                    seed: pp.seed.wrapping_add(seed_offset),
                    ..pp
                };
                match poke {
                    // Modal pokes: scale each mode so its largest actuator command is one poke.
                    Poke::Modes => {
                        let a = basis.a();
                        let mut scaled = a.to_owned();
                        let mut scales = vec![1.0; a.ncols()];
                        for (j, s) in scales.iter_mut().enumerate() {
                            let peak = a.col(j).iter().fold(0.0f64, |m, x| m.max(x.abs()));
                            *s = if peak > 0.0 { 1.0 / peak } else { 1.0 };
                            for i in 0..a.nrows() {
                                scaled[(i, j)] *= *s;
                            }
                        }
                        let mut h = calibration::push_pull_simulated(
                            mirror,
                            sensor,
                            scaled.as_ref(),
                            &how,
                        )?;
                        for (j, s) in scales.iter().enumerate() {
                            for i in 0..h.nrows() {
                                h[(i, j)] *= 1.0 / s;
                            }
                        }
                        Ok(h)
                    }
                    // Zonal pokes, then H = H_zonal A.
                    Poke::Actuators => {
                        let eye = Mat::<f64>::identity(mirror.n_actuators(), mirror.n_actuators());
                        let hz =
                            calibration::push_pull_simulated(mirror, sensor, eye.as_ref(), &how)?;
                        Ok(hz * basis.a())
                    }
                }
            };
            Ok((poke_h(tweeter, t_modes, 0)?, poke_h(woofer, w_modes, 1)?))
        }
    }
}

fn build_reconstructor(
    cfg: &SystemConfig,
    h_t: &Mat<f64>,
    t_modes: &ModeBasis,
    tweeter: &Mirror,
    points: &[(f64, f64)],
    turbulence: Option<&VonKarman>,
) -> Result<reconstructor::Reconstructor> {
    let r = &cfg.reconstructor;
    let (ns, nm) = (h_t.nrows(), h_t.ncols());
    if nm > ns && matches!(r.kind, ReconstructorKind::LeastSquares) {
        return Err(Error::invalid(
            "modes.tweeter.count",
            nm,
            format!(
                "must be at most the sensor's {ns} valid slopes: with more modes than slopes H_t \
                 is rank deficient and a least-squares reconstructor does not exist (or choose \
                 reconstructor.kind = \"tsvd\" or \"tikhonov\")"
            ),
        ));
    }
    let relative = matches!(r.kind, ReconstructorKind::Tikhonov { .. })
        || r.waffle_penalty > 0.0
        || r.piston_penalty > 0.0;
    // λ_max(HᵀH): the configuration's relative weights are in its units (an SVD of H_t, only
    // when a relative weight needs it).
    let scale = if relative {
        let s_max = h_t
            .singular_values()
            .map_err(|e| Error::Numerical(format!("SVD of H_t: {e:?}")))?
            .first()
            .copied()
            .unwrap_or(0.0);
        s_max * s_max
    } else {
        1.0
    };
    let method = match r.kind {
        ReconstructorKind::LeastSquares => Method::LeastSquares,
        ReconstructorKind::Tsvd { threshold } => Method::TruncatedSvd { threshold },
        ReconstructorKind::Tikhonov { lambda } => Method::Tikhonov {
            lambda: lambda * scale,
        },
        ReconstructorKind::Map => {
            let turb = turbulence.ok_or_else(|| {
                Error::invalid("reconstructor.kind", "map", "needs an [atmosphere] table")
            })?;
            Method::MinimumVariance {
                noise_rms: cfg.sensor.slope_noise_rad,
                covariance: modes::modal_covariance(t_modes, points, turb)?,
            }
        }
    };
    let mut penalties = vec![];
    if r.waffle_penalty > 0.0 {
        let pos: Vec<(f64, f64)> = tweeter.positions().iter().map(|p| (p[0], p[1])).collect();
        penalties.push(ActuatorPenalty {
            pattern: reconstructor::waffle_pattern(&pos)?,
            weight: r.waffle_penalty * scale,
        });
    }
    if r.piston_penalty > 0.0 {
        penalties.push(ActuatorPenalty {
            pattern: reconstructor::piston_pattern(tweeter.n_actuators()),
            weight: r.piston_penalty * scale,
        });
    }
    reconstructor::build_with_penalties(h_t.as_ref(), &method, Some(t_modes.a()), &penalties)
}

/// Drops the piston-like modes of a basis: those whose mean over the pupil exceeds half their
/// RMS (a natural basis' first mode, Zernike j = 1).
fn without_piston(basis: ModeBasis) -> Result<ModeBasis> {
    let w = basis.weights();
    let total: f64 = w.iter().sum();
    let keep: Vec<usize> = (0..basis.n_modes())
        .filter(|&j| {
            let col = basis.modes().col(j);
            let mean: f64 = col.iter().zip(w).map(|(b, w)| b * w).sum::<f64>() / total;
            let ms: f64 = col.iter().zip(w).map(|(b, w)| b * b * w).sum::<f64>() / total;
            mean.abs() <= 0.5 * ms.sqrt()
        })
        .collect();
    match keep.as_slice() {
        [] => Err(Error::invalid(
            "modes",
            "piston only",
            "a basis needs at least one mode besides piston",
        )),
        k if k.len() == basis.n_modes() => Ok(basis),
        [first, ..] if keep.iter().enumerate().all(|(i, &j)| j == first + i) => {
            basis.subset(*first, keep.len())
        }
        _ => Err(Error::Numerical(
            "a piston-like mode sits inside the basis, not at its start".into(),
        )),
    }
}

/// Per woofer mode k, how differently the tweeter's reconstructor sees it from its tweeter fit:
///
/// ```text
/// e_k = ‖H_t† (H_w e_k − H_t f_k)‖ / ‖f_k‖,      f_k = M_t C_wtᵀ e_k (e_k itself after Gram–Schmidt),
/// ```
///
/// the tweeter coefficients that the slopes of woofer mode k, less those of its least-squares
/// tweeter fit f_k, reconstruct to. The paper's control law assumes the sensor sees both as the
/// same mode (e = 0). A small surface fit error does not guarantee it: a residual at the scale of
/// the subapertures, or one that projects on modes the sensor barely sees (an ELT's petal modes
/// between spider vanes), changes the reconstruction far more than the surface.
pub fn sensed_errors(
    recon: faer::MatRef<'_, f64>,
    h_w: &Mat<f64>,
    h_t: &Mat<f64>,
    cross: &CrossFit,
) -> Vec<f64> {
    let fit = &cross.m_t * cross.c_wt.transpose();
    let mismatch = recon * (h_w - h_t * &fit);
    (0..h_w.ncols())
        .map(|k| {
            let norm = fit.col(k).norm_l2();
            if norm > 0.0 {
                mismatch.col(k).norm_l2() / norm
            } else {
                f64::INFINITY
            }
        })
        .collect()
}

fn condition_number(h: &Mat<f64>) -> Result<f64> {
    let s = h
        .singular_values()
        .map_err(|e| Error::Numerical(format!("SVD: {e:?}")))?;
    Ok(match (s.first(), s.last()) {
        (Some(&a), Some(&b)) if b > 0.0 => a / b,
        (Some(_), Some(_)) => f64::INFINITY,
        _ => 0.0,
    })
}

fn identity_error(c_wt: &Mat<f64>) -> f64 {
    let mut worst = 0.0f64;
    for j in 0..c_wt.ncols() {
        for i in 0..c_wt.nrows() {
            let want = if i == j { 1.0 } else { 0.0 };
            worst = worst.max((c_wt[(i, j)] - want).abs());
        }
    }
    worst
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SystemConfig;
    use crate::control::stability::StateSpace;

    fn shaneao() -> Design {
        crate::set_threads(1);
        Design::build(&crate::config::presets::get("shaneao").unwrap()).unwrap()
    }

    /// The shaneao preset end to end: the paper's assumptions hold to the fit error, the
    /// reconstructor inverts H_t, and the full T agrees with the modal (shared + isolated) form.
    #[test]
    fn shaneao_design_meets_the_papers_assumptions() {
        let d = shaneao();
        let m = &d.matrices;
        let dims = m.dims().unwrap();
        assert_eq!(dims.slopes, 2 * d.report.valid_subapertures);
        assert_eq!(dims.tweeter_actuators, 1024);
        assert_eq!(dims.woofer_actuators, 52);
        assert_eq!(
            dims.woofer_modes, 31,
            "the woofer's natural modes above MODE_SPACE_THRESHOLD, but piston"
        );
        assert_eq!(dims.tweeter_modes, dims.slopes / 2);
        // C_wt = [I 0] and M = I after Gram–Schmidt.
        assert!(d.report.c_wt_identity_error.unwrap() < 1e-10);
        // The tweeter fits every woofer mode well, and the as-built overlap identity holds to it.
        let worst = d
            .report
            .woofer_fit_errors
            .iter()
            .fold(0.0f64, |a, &b| a.max(b));
        // 0.058 since the tweeter space leaves out its weakest natural modes (MODE_SPACE_THRESHOLD:
        // fitting with them cost hundreds of times the stroke); DESIGN.md's reference loop had 0.053.
        assert!(worst < 0.06, "worst woofer fit error {worst}");
        assert!(d.report.overlap_error < worst);
        // Least squares: H_t† H_t = I (a noise-free combination of modes is recovered exactly).
        let id = &m.recon * &m.h_t;
        for i in 0..id.nrows() {
            for j in 0..id.ncols() {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!(
                    (id[(i, j)] - want).abs() < 1e-8,
                    "H†H[{i},{j}] = {}",
                    id[(i, j)]
                );
            }
        }
        assert!(d.report.reconstructor.condition_h < 100.0);
        // The sensor sees each woofer mode as it sees its tweeter fit: after Gram–Schmidt the
        // reconstructed woofer mode k is e_k, to 0.06 (the fit residual's slopes).
        let seen = &m.recon * &m.h_w;
        for (k, &e) in d.report.woofer_sensed_errors.iter().enumerate() {
            let direct = (0..seen.nrows())
                .map(|i| (seen[(i, k)] - if i == k { 1.0 } else { 0.0 }).powi(2))
                .sum::<f64>()
                .sqrt();
            assert!((e - direct).abs() < 1e-9, "mode {k}: {e} vs {direct}");
            assert!(e < SENSED_WARNING, "mode {k} sensed error {e}");
        }
        // The full closed loop against the modal form of the paper.
        let full = d.spectrum().unwrap();
        let shared = StateSpace::shared_mode(&d.params)
            .unwrap()
            .spectrum()
            .unwrap();
        let iso = StateSpace::isolated_mode(&d.params)
            .unwrap()
            .spectrum()
            .unwrap();
        let modal = shared
            .controllable_spectral_radius()
            .max(iso.controllable_spectral_radius());
        assert!(full.stable());
        assert!(
            (full.controllable_spectral_radius() - modal).abs() < 1e-2,
            "full {} vs modal {modal}",
            full.controllable_spectral_radius()
        );
    }

    /// The spectrum from the modal subspace plus the actuator null spaces is the full T's: same
    /// eigenvalues, same controllable ones (shaneao-8x, with one frame of extra delay so the
    /// delay line is covered too).
    #[test]
    fn spectrum_from_the_modal_subspace_is_the_full_ts() {
        crate::set_threads(1);
        let mut cfg: SystemConfig = crate::config::presets::get("shaneao-8x").unwrap();
        cfg.control.delay_frames = 1;
        cfg.validate("test").unwrap();
        let d = Design::build(&cfg).unwrap();
        assert!(!isolated_modes_split(&d.matrices, &d.params, None).unwrap());
        check_spectra_agree(&d);
        // Without the extra delay the isolated tweeter modes split off; still the full T's.
        let mut d0 = d;
        d0.params.delay = 0;
        assert!(isolated_modes_split(&d0.matrices, &d0.params, None).unwrap());
        check_spectra_agree(&d0);
        assert_eq!(d0.report.stage_seconds.len(), 6);
        // The modal builder is StateSpace::new with A_t = I, A_w = I.
        let d = d0;
        let m = &d.matrices;
        let dims = m.dims().unwrap();
        let eye = Matrices {
            a_t: Mat::identity(dims.tweeter_modes, dims.tweeter_modes),
            a_w: Mat::identity(dims.woofer_modes, dims.woofer_modes),
            ..m.clone()
        };
        let want = StateSpace::new(&eye, &d.params).unwrap();
        let got = modal_state_space(m, &d.params, None, dims.tweeter_modes).unwrap();
        assert_eq!(got.layout, want.layout);
        for (a, b) in [(&got.f, &want.f), (&got.g, &want.g), (&got.c, &want.c)] {
            assert!((a - b).norm_max() < 1e-12 * b.norm_max().max(1.0));
        }
    }

    fn check_spectra_agree(d: &Design) {
        let reduced = d.spectrum().unwrap();
        let full = d.actuator_space_spectrum().unwrap();
        assert_eq!(reduced.eigenvalues.len(), full.eigenvalues.len());
        let count = |s: &Spectrum| s.eigenvalues.iter().filter(|e| e.controllable).count();
        assert_eq!(count(&reduced), count(&full));
        assert!(
            (reduced.controllable_spectral_radius() - full.controllable_spectral_radius()).abs()
                < 1e-9
        );
        assert!((reduced.spectral_radius() - full.spectral_radius()).abs() < 1e-9);
        // Every eigenvalue of one has a partner in the other with the same controllability.
        for e in &reduced.eigenvalues {
            let near = full
                .eigenvalues
                .iter()
                .filter(|f| f.controllable == e.controllable)
                .map(|f| (f.value - e.value).norm())
                .fold(f64::INFINITY, f64::min);
            assert!(near < 1e-6, "{:?} has no partner ({near:e})", e);
        }
    }

    /// Krylov (block Arnoldi on the modal T's action) against the dense full T on a preset at
    /// delays 0, 1 and 2: controllable radius to 1e-6 relative, the same verdict; with an unstable
    /// gain and at γ = 1 (the fighting modes at λ = 1 are uncontrollable, never found).
    fn check_krylov_agrees(preset: &str, cases: &[(usize, f64, f64)]) {
        crate::set_threads(1);
        let mut d = Design::build(&crate::config::presets::get(preset).unwrap()).unwrap();
        for &(delay, gamma, gain) in cases {
            d.params.delay = delay;
            d.params.gains = crate::control::law::Gains::paper(d.params.gains.alpha, gamma, gain);
            let what = format!("{preset}, d {delay}, γ {gamma}, g {gain}");
            let dense = d.spectrum().unwrap();
            let k = d.krylov_spectrum(&KrylovOptions::default()).unwrap();
            let (rd, rk) = (
                dense.controllable_spectral_radius(),
                k.controllable_spectral_radius(),
            );
            assert!(
                (rd - rk).abs() <= 1e-6 * rd,
                "{what}: dense {rd} vs krylov {rk} (m {}, residual {:e})",
                k.dim,
                k.max_residual()
            );
            assert_eq!(dense.stable(), k.stable(), "{what}");
            assert!(k.max_residual() <= 1e-10 * rk, "{what}: {k:?}");
            if gamma == 1.0 {
                assert!(
                    dense.spectral_radius() >= 1.0 - 1e-9,
                    "{what}: fighting mode at 1"
                );
            }
            // Auto is dense at this size and gives the dense answer.
            let auto = d
                .closed_loop(SpectrumMethod::Auto, &KrylovOptions::default())
                .unwrap();
            assert_eq!(auto.method(), "dense", "{what}");
            assert_eq!(auto.controllable_spectral_radius(), rd, "{what}");
        }
    }

    #[test]
    fn krylov_agrees_with_the_dense_full_t_on_shaneao_8x() {
        let mut cases = vec![];
        for delay in 0..=2 {
            cases.extend([(delay, 0.99, 0.4), (delay, 1.0, 0.4), (delay, 0.99, 3.0)]);
        }
        check_krylov_agrees("shaneao-8x", &cases);
    }

    #[test]
    fn krylov_agrees_with_the_dense_full_t_on_shaneao() {
        check_krylov_agrees(
            "shaneao",
            &[
                (0, 0.99, 0.4),
                (0, 0.99, 3.0),
                (1, 0.99, 0.4),
                (1, 1.0, 0.4),
                (2, 0.99, 0.4),
            ],
        );
    }

    /// Three pupil samples per subaperture (elt-like's sampling) leave the default camera's
    /// field of view larger than the sampled spot pattern's period: the design file is still
    /// written, without the camera, and says why.
    #[test]
    fn a_design_whose_default_camera_does_not_fit_is_written_without_it() {
        // The small system with a 16×16 sensor (and a 17×17 tweeter to match).
        let text = crate::simulation::tests::small_toml(1e-5, 0.99)
            .replace(
                "actuators_across = 12\npitch_m = 0.13636",
                "actuators_across = 17\npitch_m = 0.09375",
            )
            .replace("subapertures_across = 8", "subapertures_across = 16");
        assert!(text.contains("subapertures_across = 16") && text.contains("across = 17"));
        let cfg = SystemConfig::from_toml_str(&text, "test").unwrap();
        let d = Design::build(&cfg).unwrap();
        assert!(crate::live::pixels::Camera::of(&d).is_err());
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("design.fits");
        let skipped = d.write_fits(&path).unwrap();
        assert!(
            skipped
                .iter()
                .any(|s| s.starts_with("WFS_SUBAPS, WFS_CALIB") && s.contains("[sensor.lenslets]")),
            "{skipped:?}"
        );
        // The loop's matrices are there; the camera is refused by name.
        assert!(design_file::read(&path, &design_file::DESIGN_HDUS).is_ok());
        let e = crate::live::pixels::Camera::from_design_file(&path).unwrap_err();
        assert!(e.to_string().contains("WFS_SUBAPS"), "{e}");
    }

    #[test]
    fn design_file_round_trips_with_the_papers_shapes() {
        let d = shaneao();
        let dir = std::env::temp_dir().join(format!("wtao-design-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("design.fits");
        let skipped = d.write_fits(&path).unwrap();
        assert!(skipped.is_empty(), "{skipped:?}");
        let c = design_file::read(&path, &design_file::DESIGN_HDUS).unwrap();
        let m = &d.matrices;
        for (name, want) in [
            ("H_T", &m.h_t),
            ("H_W", &m.h_w),
            ("A_T", &m.a_t),
            ("A_W", &m.a_w),
            ("C_WT", &m.c_wt),
            ("RECON", &m.recon),
            ("M_T", &m.m_t),
            ("M_W", &m.m_w),
        ] {
            let got = c.matrix(name).unwrap();
            assert_eq!(
                (got.nrows(), got.ncols()),
                (want.nrows(), want.ncols()),
                "{name}"
            );
            assert!((&got - want).norm_max() == 0.0, "{name} differs");
        }
        assert_eq!(c.image("INFL_T").unwrap().shape, vec![1024, 128, 128]);
        assert_eq!(c.key_f64("ALPHA").unwrap(), 0.82);
        assert_eq!(c.key_f64("GAIN").unwrap(), 0.4);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn leaving_the_petals_out_of_the_tweeter_modes_conditions_a_spidered_pupil() {
        // shaneao behind four 0.2 m vanes (a subaperture is 0.19 m): with the petal pistons in
        // its own modes the tweeter makes patterns the sensor barely sees.
        crate::set_threads(1);
        let build = |exclude: bool| {
            let mut cfg: SystemConfig = crate::config::presets::get("shaneao").unwrap();
            cfg.telescope.spiders = Some(crate::optics::pupil::SpiderConfig {
                count: 4,
                width_m: 0.2,
                angle_deg: 45.0,
            });
            cfg.modes.exclude_petals = exclude;
            cfg.validate("test").unwrap();
            Design::build(&cfg).unwrap()
        };
        let (with, without) = (build(true), build(false));
        assert_eq!(
            (with.report.petals_excluded, without.report.petals_excluded),
            (4, 0)
        );
        let max = |v: &[f64]| v.iter().fold(0.0f64, |a, &b| a.max(b));
        let cond = |d: &Design| d.report.reconstructor.condition_h;
        // Measured: cond 21.3 against 37.3, worst sensed error 0.089 against 0.176.
        assert!(
            cond(&with) < 0.7 * cond(&without),
            "{} vs {}",
            cond(&with),
            cond(&without)
        );
        let (a, b) = (
            max(&with.report.woofer_sensed_errors),
            max(&without.report.woofer_sensed_errors),
        );
        assert!(a < 0.7 * b && a < SENSED_WARNING, "sensed {a} vs {b}");
        // The shared modes are untouched: C_wt = [I 0] still.
        assert!(with.report.c_wt_identity_error.unwrap() < 1e-10);
    }

    #[test]
    fn a_tweeter_that_cannot_fit_the_woofer_is_reported() {
        let mut cfg: SystemConfig = crate::config::presets::get("shaneao").unwrap();
        // A 6×6 tweeter behind an 8×8 woofer: the woofer's finer modes are beyond it.
        cfg.tweeter.layout = mirror::Layout::Square { n: 6 };
        cfg.tweeter.pitch_m = cfg.telescope.diameter_m / 5.0;
        cfg.tweeter.influence = InfluenceConfig::Gaussian { coupling: 0.3 };
        cfg.modes.tweeter.count = Some(30);
        cfg.modes.woofer.count = Some(30);
        cfg.validate("test").unwrap();
        let d = Design::build(&cfg).unwrap();
        let max = |v: &[f64]| v.iter().fold(0.0f64, |a, &b| a.max(b));
        let worst = max(&d.report.woofer_fit_errors);
        assert!(worst > FIT_WARNING, "worst fit error {worst}");
        let seen = max(&d.report.woofer_sensed_errors);
        assert!(seen > SENSED_WARNING, "worst sensed error {seen}");
    }
}
