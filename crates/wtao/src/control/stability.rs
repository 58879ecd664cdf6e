//! Closed-loop stability of the woofer-tweeter loop (paper, section "Stability and performance").
//!
//! The controller ([`crate::control::law`]) and the plant ([`crate::control::plant`]) are written as one
//! discrete state-space system over x = [a_t, a_w, v, ā_w, p_1 … p_d]:
//!
//! ```text
//! x_k = F x_k-1 + G s_k,      s_k = C x_k-1 + w_k,      w_k = −d_k + n_k
//! ```
//!
//! where p_1 … p_d are the delayed slope predictions (p_1,k = H_t A_t† a_t,k-1 + H_w A_w† ā_w,k-1,
//! p_j,k = p_j-1,k-1, s_k = p_d,k-1 + w_k) that exist only when the delay d > 0. The closed-loop
//! matrix is **T = F + G C** (the paper's big block matrix, with its misprinted sign of the
//! A_t M_t C_wtᵀ block corrected) and disturbances and noise all enter through **G**.
//!
//! An eigenvalue is *uncontrollable* when its left eigenvector is orthogonal to G (the
//! Popov–Belevitch–Hautus test): nothing that enters through the sensor can excite it. The
//! woofer-tweeter fighting mode is one: at γ = 1 it is the paper's λ = 1 with right eigenvector
//! ∝ [−1, 1, 0, 1] and left eigenvector ∝ [α−1, 0, 1, 0]; with a common leak γ < 1 it moves to
//! λ = γ (right eigenvector [1, (β−γ)/(1−β), 0, −1], left [α−γ, γ−1, 1, 0]) and stays unexcited;
//! only unequal leaks γ_t ≠ γ_w couple it to the input. The paper argues from the right
//! eigenvector being orthogonal to the input; the correct test is the left one, and here both
//! agree. With α = β the pole at β is double and one copy of it is unreachable as well. The
//! classification is done by the orthogonal staircase
//! (controllability) decomposition, which is robust to repeated and defective eigenvalues: in an
//! orthonormal basis [Q_c Q_u] with Q_c spanning the controllable subspace,
//!
//! ```text
//! T ~ [T_cc T_cu; 0 T_uu],   G ~ [G_c; 0]
//! ```
//!
//! so the eigenvalues of T_uu are exactly those with a left eigenvector [0, w] orthogonal to G.
//!
//! This dense analysis is O(n³) and the reference; for large loops [`crate::control::krylov`]
//! finds the largest controllable eigenvalues by block Arnoldi on T's action, checked against it.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par, c64};

use crate::control::law::{Gains, InputBlocks, Matrices, ModalGains};
use crate::control::ranges::{BETA, RATE_HZ, check_delay};
use crate::{Error, Result};

/// Everything the loop's dynamics depend on besides the matrices.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopParams {
    /// The control law's gains and leaks.
    pub gains: Gains,
    /// The woofer lag β in [0, 1) (eq. wooferLag).
    pub beta: f64,
    /// Extra frames of delay between correction and measurement (0 = the paper's model).
    pub delay: usize,
    /// Frame rate 1/T in Hz.
    pub rate_hz: f64,
}

impl LoopParams {
    /// The paper's Figure 3: α = β = 0.82, γ = 1, g = 1, d = 0, 1 kHz.
    pub fn figure3() -> Self {
        LoopParams {
            gains: Gains::paper(0.82, 1.0, 1.0),
            beta: 0.82,
            delay: 0,
            rate_hz: 1000.0,
        }
    }

    /// Checks every parameter; the error names the parameter, its value and the range.
    pub fn validate(&self) -> Result<()> {
        self.gains.validate()?;
        BETA.check("beta", self.beta)?;
        check_delay("delay", self.delay)?;
        RATE_HZ.check("rate", self.rate_hz)?;
        Ok(())
    }

    /// The frame period T = 1/rate in seconds.
    pub fn period_s(&self) -> f64 {
        1.0 / self.rate_hz
    }
}

/// Where each part of the state lives in x.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StateLayout {
    /// a_t: tweeter actuator commands.
    pub tweeter: std::ops::Range<usize>,
    /// a_w: woofer actuator commands.
    pub woofer: std::ops::Range<usize>,
    /// v: the crossover filter (woofer modes).
    pub filter: std::ops::Range<usize>,
    /// ā_w: the woofer's actual position.
    pub woofer_actual: std::ops::Range<usize>,
    /// p_1 … p_d: the delayed slope predictions (empty when d = 0).
    pub delay: std::ops::Range<usize>,
}

impl StateLayout {
    /// The state [a_t, a_w, v, ā_w, p_1 … p_d] of `tweeter` and `woofer` entries, `filter` crossover
    /// states and `delay` copies of `slopes` slopes.
    pub fn new(
        tweeter: usize,
        woofer: usize,
        filter: usize,
        delay: usize,
        slopes: usize,
    ) -> StateLayout {
        let (t, w, v) = (tweeter, woofer, filter);
        StateLayout {
            tweeter: 0..t,
            woofer: t..t + w,
            filter: t + w..t + w + v,
            woofer_actual: t + w + v..t + 2 * w + v,
            delay: t + 2 * w + v..t + 2 * w + v + delay * slopes,
        }
    }
}

/// A block's size as the unit of its states: `x`, or 1 where `x` is zero or not finite.
pub(crate) fn unit(x: f64) -> f64 {
    if x.is_finite() && x > 0.0 { x } else { 1.0 }
}

/// The loop as a state-space system x_k = F x_k-1 + G s_k, s_k = C x_k-1 + w_k.
#[derive(Clone, Debug)]
pub struct StateSpace {
    /// F: the controller's and plant's own dynamics (n × n).
    pub f: Mat<f64>,
    /// G: how the slopes enter the state (n × n_s).
    pub g: Mat<f64>,
    /// C: the slopes the state produces (n_s × n).
    pub c: Mat<f64>,
    /// The state's layout.
    pub layout: StateLayout,
}

impl StateSpace {
    /// Builds F, G and C from a designed system's matrices (actuator-space form of the paper).
    /// A_t† and A_w† are the least-squares left inverses (AᵀA)⁻¹Aᵀ, computed by SVD.
    pub fn new(m: &Matrices, p: &LoopParams) -> Result<Self> {
        Self::with_modal_gains(m, p, None)
    }

    /// [`StateSpace::new`] with per-mode gains in place of the scalar ones where given (the
    /// input G's blocks of [`InputBlocks`]).
    pub fn with_modal_gains(
        m: &Matrices,
        p: &LoopParams,
        modal: Option<&ModalGains>,
    ) -> Result<Self> {
        p.validate()?;
        let d = m.dims()?;
        let Gains {
            alpha,
            gamma_tweeter,
            gamma_woofer,
            ..
        } = p.gains;
        let (nat, naw, nw, ns) = (
            d.tweeter_actuators,
            d.woofer_actuators,
            d.woofer_modes,
            d.slopes,
        );
        let layout = StateLayout::new(nat, naw, nw, p.delay, ns);
        let n = layout.delay.end;
        let (t, w, v, wb) = (
            layout.tweeter.start,
            layout.woofer.start,
            layout.filter.start,
            layout.woofer_actual.start,
        );

        let input = InputBlocks::new(m, &p.gains, modal)?;
        let r_t = &m.a_t * input.recon.as_ref(); // A_t H_t† or A_t G_t H_t†
        let k = &m.a_t * &m.m_t * m.c_wt.transpose(); // A_t M_t C_wtᵀ
        let a_w_proj = &m.a_w * &input.woofer; // A_w M_w C_wt H_t† or A_w G_w M_w C_wt H_t†
        // Slopes produced by the actuator state: Z = [H_t A_t†, 0, 0, H_w A_w†].
        let z_t = &m.h_t * left_inverse(m.a_t.as_ref(), "A_t")?;
        let z_w = &m.h_w * left_inverse(m.a_w.as_ref(), "A_w")?;

        let mut f = Mat::<f64>::zeros(n, n);
        for i in 0..nat {
            f[(t + i, t + i)] = gamma_tweeter;
        }
        for i in 0..naw {
            f[(w + i, w + i)] = gamma_woofer;
            f[(wb + i, wb + i)] = p.beta;
            f[(wb + i, w + i)] = 1.0 - p.beta;
        }
        for i in 0..nw {
            f[(v + i, v + i)] = alpha;
        }
        f.submatrix_mut(t, v, nat, nw).copy_from(-&k);

        let mut g = Mat::<f64>::zeros(n, ns);
        g.submatrix_mut(t, 0, nat, ns)
            .copy_from(-input.recon_scale * &r_t);
        g.submatrix_mut(w, 0, naw, ns)
            .copy_from(-input.woofer_scale * &a_w_proj);
        g.submatrix_mut(v, 0, nw, ns)
            .copy_from(-((1.0 - alpha) * input.filter_scale) * &input.filter);

        let mut c = Mat::<f64>::zeros(ns, n);
        if p.delay == 0 {
            c.submatrix_mut(0, t, ns, nat).copy_from(&z_t);
            c.submatrix_mut(0, wb, ns, naw).copy_from(&z_w);
        } else {
            let p0 = layout.delay.start;
            f.submatrix_mut(p0, t, ns, nat).copy_from(&z_t);
            f.submatrix_mut(p0, wb, ns, naw).copy_from(&z_w);
            for j in 1..p.delay {
                for i in 0..ns {
                    f[(p0 + j * ns + i, p0 + (j - 1) * ns + i)] = 1.0;
                }
            }
            for i in 0..ns {
                c[(i, p0 + (p.delay - 1) * ns + i)] = 1.0;
            }
        }
        Ok(StateSpace { f, g, c, layout })
    }

    /// The paper's shared mode (eq. overlapDynamics), extended by d delay states: the 1-mode
    /// system in which the woofer's mode is exactly one of the tweeter's.
    pub fn shared_mode(p: &LoopParams) -> Result<Self> {
        Self::new(&Matrices::shared_mode(), p)
    }

    /// The paper's isolated tweeter mode (c_t∉w,k = (γ − g) c_t∉w,k-1), extended by d delay states.
    pub fn isolated_mode(p: &LoopParams) -> Result<Self> {
        Self::new(&Matrices::isolated_mode(), p)
    }

    /// The closed-loop matrix T = F + G C.
    pub fn closed_loop(&self) -> Mat<f64> {
        let mut t = self.f.clone();
        matmul(
            t.as_mut(),
            Accum::Add,
            self.g.as_ref(),
            self.c.as_ref(),
            1.0,
            Par::Seq,
        );
        t
    }

    /// The eigenvalues of T with their controllability from the sensor input G.
    ///
    /// The state mixes three units: actuator commands, mode coefficients (the filter v) and
    /// slopes (the delay line and the input), whose ratios (|A|, |H A†|) are far from one in
    /// physical units. The analysis is done on D⁻¹ T D with input D⁻¹ G u, where D holds each
    /// state's unit: 1 for commands, 1/a for modes (a = max |A_t M_t C_wtᵀ|) and u = max |H A†|
    /// for slopes, so that every block of T and G is of order one. Eigenvalues and controllability
    /// do not depend on units (a similarity); only the rank decisions' tolerance sees them.
    pub fn spectrum(&self) -> Result<Spectrum> {
        let l = &self.layout;
        let block = |m: &Mat<f64>, rows: &std::ops::Range<usize>, cols: &std::ops::Range<usize>| {
            m.submatrix(rows.start, cols.start, rows.len(), cols.len())
                .norm_max()
        };
        let u = unit(if l.delay.is_empty() {
            self.c.norm_max()
        } else {
            block(&self.f, &l.delay, &(0..l.delay.start))
        });
        let a = unit(block(&self.f, &l.tweeter, &l.filter));
        let mut d = vec![1.0; self.f.nrows()];
        d[l.filter.clone()].iter_mut().for_each(|x| *x = 1.0 / a);
        d[l.delay.clone()].iter_mut().for_each(|x| *x = u);
        let t = self.closed_loop();
        let t = Mat::from_fn(t.nrows(), t.ncols(), |i, j| t[(i, j)] * d[j] / d[i]);
        let g = Mat::from_fn(self.g.nrows(), self.g.ncols(), |i, j| {
            self.g[(i, j)] * u / d[i]
        });
        Spectrum::analyse(t.as_ref(), g.as_ref())
    }
}

/// (AᵀA)⁻¹Aᵀ for a full-column-rank A, by SVD; refuses a rank-deficient A.
pub(crate) fn left_inverse(a: MatRef<'_, f64>, name: &str) -> Result<Mat<f64>> {
    if a.ncols() == 0 || a.nrows() == 0 {
        return Ok(Mat::zeros(a.ncols(), a.nrows()));
    }
    let svd = a
        .thin_svd()
        .map_err(|e| Error::Numerical(format!("SVD of {name}: {e:?}")))?;
    let s = svd.S().column_vector();
    let (smax, smin) = (s[0], s[s.nrows() - 1]);
    if a.nrows() < a.ncols() || smin <= 1e-12 * smax {
        return Err(Error::Numerical(format!(
            "{name} ({}×{}) does not have full column rank (singular values {smax:.3e} … {smin:.3e}): \
             its modes are not independent actuator patterns",
            a.nrows(),
            a.ncols()
        )));
    }
    Ok(svd.pseudoinverse())
}

/// One eigenvalue of the closed loop.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Eigenvalue {
    /// λ (complex).
    pub value: c64,
    /// Whether λ can be excited through the input (its left eigenvector is not orthogonal to G).
    pub controllable: bool,
}

/// All eigenvalues of a closed-loop matrix, sorted by decreasing modulus, each marked
/// controllable or not.
#[derive(Clone, Debug, PartialEq)]
pub struct Spectrum {
    /// The eigenvalues, largest |λ| first.
    pub eigenvalues: Vec<Eigenvalue>,
}

/// Distance from the unit circle below which an eigenvalue counts as on it (no decay).
pub const UNIT_CIRCLE_TOL: f64 = 1e-10;

/// Relative tolerance below which a direction counts as not reached from the input: the rank
/// decisions use 1e-9 max(|T|, |G|), so the state must be in commensurate units
/// ([`StateSpace::spectrum`] puts mirror metres and slopes on one scale first).
pub(crate) const CONTROLLABILITY_TOL: f64 = 1e-9;

impl Spectrum {
    /// Eigenvalues of `t` split into the controllable and uncontrollable parts for input `b`
    /// (orthogonal staircase decomposition; see the module documentation).
    pub fn analyse(t: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Result<Spectrum> {
        let n = t.nrows();
        if t.ncols() != n || b.nrows() != n {
            return Err(Error::shape(
                "closed-loop matrix T and input G",
                format!("{n}×{n} and {n}×m"),
                format!(
                    "{}×{} and {}×{}",
                    t.nrows(),
                    t.ncols(),
                    b.nrows(),
                    b.ncols()
                ),
            ));
        }
        let qc = controllable_basis(t, b)?;
        let k = qc.ncols();
        let mut eigenvalues = Vec::with_capacity(n);
        if k > 0 {
            let tcc = qc.transpose() * t * &qc;
            eigenvalues.extend(eigvals(tcc.as_ref())?.into_iter().map(|value| Eigenvalue {
                value,
                controllable: true,
            }));
        }
        if k < n {
            let qu = orthogonal_complement(qc.as_ref(), n);
            let tuu = qu.transpose() * t * &qu;
            eigenvalues.extend(eigvals(tuu.as_ref())?.into_iter().map(|value| Eigenvalue {
                value,
                controllable: false,
            }));
        }
        eigenvalues.sort_by(|a, b| {
            b.value
                .norm()
                .total_cmp(&a.value.norm())
                .then(b.value.im.total_cmp(&a.value.im))
        });
        Ok(Spectrum { eigenvalues })
    }

    /// max |λ| over all eigenvalues (0 for an empty system).
    pub fn spectral_radius(&self) -> f64 {
        self.eigenvalues
            .iter()
            .map(|e| e.value.norm())
            .fold(0.0, f64::max)
    }

    /// max |λ| over the controllable eigenvalues: what decides stability for anything that
    /// enters through the sensor.
    pub fn controllable_spectral_radius(&self) -> f64 {
        self.eigenvalues
            .iter()
            .filter(|e| e.controllable)
            .map(|e| e.value.norm())
            .fold(0.0, f64::max)
    }

    /// True when every controllable eigenvalue is inside the unit circle by more than
    /// [`UNIT_CIRCLE_TOL`] (an eigenvalue that rounding puts at 1 − 1e-16 is on the circle).
    pub fn stable(&self) -> bool {
        is_stable_radius(self.controllable_spectral_radius())
    }

    /// The uncontrollable eigenvalues.
    pub fn uncontrollable(&self) -> impl Iterator<Item = c64> + '_ {
        self.eigenvalues
            .iter()
            .filter(|e| !e.controllable)
            .map(|e| e.value)
    }
}

/// The paper's modal form of a loop (eq. overlapDynamics): the shared-mode system and the
/// isolated tweeter mode, each with the loop's delay states. The loop is stable when both are.
#[derive(Clone, Debug, PartialEq)]
pub struct ModalStability {
    /// The loop analysed.
    pub params: LoopParams,
    /// State [c_t∈w, c_w, v, c̄_w] (+ delay states).
    pub shared: Spectrum,
    /// State [c_t∉w] (+ delay states).
    pub isolated: Spectrum,
}

impl ModalStability {
    /// Both modal spectra of `params`.
    pub fn new(params: &LoopParams) -> Result<ModalStability> {
        Ok(ModalStability {
            params: *params,
            shared: StateSpace::shared_mode(params)?.spectrum()?,
            isolated: StateSpace::isolated_mode(params)?.spectrum()?,
        })
    }

    /// The worse controllable spectral radius of the two modes.
    pub fn controllable_spectral_radius(&self) -> f64 {
        self.shared
            .controllable_spectral_radius()
            .max(self.isolated.controllable_spectral_radius())
    }

    /// Whether every controllable eigenvalue of both modes is inside the unit circle.
    pub fn stable(&self) -> bool {
        self.shared.stable() && self.isolated.stable()
    }

    /// The report of `wtao stability --json`.
    pub fn report(&self) -> StabilityReport {
        let period = self.params.period_s();
        StabilityReport {
            system: None,
            parameters: ParametersReport::new(&self.params),
            method: None,
            full_states: None,
            full: None,
            krylov: None,
            shared: self.shared.report(period),
            isolated: self.isolated.report(period),
            stable: self.stable(),
        }
    }
}

/// `wtao stability --json`: the loop's parameters, its modal spectra, the full T of a designed
/// system when there is one (dense: `full`; Krylov: `krylov`), and the verdict (the full T's when
/// present, else the modal form's).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct StabilityReport {
    /// The system analysed (a file or preset), for a designed system.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub system: Option<String>,
    /// The loop parameters.
    pub parameters: ParametersReport,
    /// How the full T of a designed system was analysed: `"dense"` or `"krylov"`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub method: Option<String>,
    /// States of the full T of a designed system.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub full_states: Option<usize>,
    /// The full closed-loop T of a designed system, analysed densely.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub full: Option<SpectrumReport>,
    /// Its largest controllable eigenvalues by Krylov iteration, when that method ran.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub krylov: Option<crate::control::krylov::KrylovReport>,
    /// The shared-mode system.
    pub shared: SpectrumReport,
    /// The isolated tweeter mode.
    pub isolated: SpectrumReport,
    /// Whether the loop is stable.
    pub stable: bool,
}

impl StabilityReport {
    /// As JSON on one line.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }
}

/// The loop parameters, as named on the command line.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct ParametersReport {
    /// Crossover pole α.
    pub alpha: f64,
    /// Woofer lag β.
    pub beta: f64,
    /// Tweeter leak γ.
    pub gamma: f64,
    /// Woofer leak.
    pub gamma_woofer: f64,
    /// Tweeter gain g.
    pub gain: f64,
    /// Woofer gain.
    pub gain_woofer: f64,
    /// Extra frames of delay.
    pub delay: usize,
    /// Frame rate, Hz.
    pub rate_hz: f64,
}

impl ParametersReport {
    /// The parameters of `p`.
    pub fn new(p: &LoopParams) -> ParametersReport {
        let g = &p.gains;
        ParametersReport {
            alpha: g.alpha,
            beta: p.beta,
            gamma: g.gamma_tweeter,
            gamma_woofer: g.gamma_woofer,
            gain: g.gain_tweeter,
            gain_woofer: g.gain_woofer,
            delay: p.delay,
            rate_hz: p.rate_hz,
        }
    }
}

/// One spectrum: eigenvalues as `[re, im]`, largest |λ| first, which are controllable, the radii
/// and the response times τ_r = −T / ln|λ| (`None` when |λ| ≥ 1).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SpectrumReport {
    /// Eigenvalues as `[re, im]`.
    pub eigenvalues: Vec<[f64; 2]>,
    /// Whether each eigenvalue is controllable from the sensor input.
    pub controllable: Vec<bool>,
    /// The uncontrollable eigenvalues as `[re, im]`.
    pub uncontrollable_eigenvalues: Vec<[f64; 2]>,
    /// max |λ|.
    pub spectral_radius: f64,
    /// max |λ| over the controllable eigenvalues.
    pub controllable_spectral_radius: f64,
    /// Response time of the controllable eigenvalues, s.
    pub response_time_s: Option<f64>,
    /// Response time of all eigenvalues, s.
    pub response_time_all_s: Option<f64>,
}

impl Spectrum {
    /// The report of this spectrum for a loop of frame period `period_s`.
    pub fn report(&self, period_s: f64) -> SpectrumReport {
        let pair = |v: c64| [v.re, v.im];
        SpectrumReport {
            eigenvalues: self.eigenvalues.iter().map(|e| pair(e.value)).collect(),
            controllable: self.eigenvalues.iter().map(|e| e.controllable).collect(),
            uncontrollable_eigenvalues: self.uncontrollable().map(pair).collect(),
            spectral_radius: self.spectral_radius(),
            controllable_spectral_radius: self.controllable_spectral_radius(),
            response_time_s: response_time(self.controllable_spectral_radius(), period_s),
            response_time_all_s: response_time(self.spectral_radius(), period_s),
        }
    }
}

impl std::fmt::Display for LoopParams {
    /// `α = …, β = …, γ = … (woofer …), g = …, d = …, … Hz`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let g = &self.gains;
        let split = |t: f64, w: f64| {
            if t == w {
                format!("{t}")
            } else {
                format!("{t} (woofer {w})")
            }
        };
        write!(
            f,
            "α = {}, β = {}, γ = {}, g = {}, d = {}, {} Hz",
            g.alpha,
            self.beta,
            split(g.gamma_tweeter, g.gamma_woofer),
            split(g.gain_tweeter, g.gain_woofer),
            self.delay,
            self.rate_hz
        )
    }
}

/// True when a spectral radius is inside the unit circle by more than [`UNIT_CIRCLE_TOL`].
pub fn is_stable_radius(radius: f64) -> bool {
    radius < 1.0 - UNIT_CIRCLE_TOL
}

/// The response time τ_r = −T / ln|λ_max| in seconds for a spectral radius `radius` and frame
/// period `period_s`; `None` when the radius is on or outside the unit circle (within
/// [`UNIT_CIRCLE_TOL`]: no decay), 0 when radius = 0.
pub fn response_time(radius: f64, period_s: f64) -> Option<f64> {
    if radius >= 1.0 - UNIT_CIRCLE_TOL {
        None
    } else if radius <= 0.0 {
        Some(0.0)
    } else {
        Some(-period_s / radius.ln())
    }
}

fn eigvals(a: MatRef<'_, f64>) -> Result<Vec<c64>> {
    a.eigenvalues().map_err(|e| {
        Error::Numerical(format!(
            "eigenvalues of a {}×{} matrix: {e:?}",
            a.nrows(),
            a.ncols()
        ))
    })
}

/// Orthonormal basis of the controllable subspace span{B, TB, T²B, …} by block Arnoldi with
/// re-orthogonalisation and SVD rank decisions.
fn controllable_basis(t: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Result<Mat<f64>> {
    let n = t.nrows();
    let mut basis = Mat::<f64>::zeros(n, 0);
    let scale = b.norm_l2().max(t.norm_l2()).max(f64::MIN_POSITIVE);
    let mut block = b.to_owned();
    while basis.ncols() < n && block.ncols() > 0 {
        for _ in 0..2 {
            if basis.ncols() > 0 {
                let coeff = basis.transpose() * &block;
                block -= &basis * coeff;
            }
        }
        let new = range_basis(block.as_ref(), CONTROLLABILITY_TOL * scale)?;
        if new.ncols() == 0 {
            break;
        }
        let mut grown = Mat::<f64>::zeros(n, basis.ncols() + new.ncols());
        grown
            .submatrix_mut(0, 0, n, basis.ncols())
            .copy_from(&basis);
        grown
            .submatrix_mut(0, basis.ncols(), n, new.ncols())
            .copy_from(&new);
        basis = grown;
        block = t * &new;
    }
    Ok(basis)
}

/// Orthonormal basis of the column space of `a`, keeping singular values above `tol`.
fn range_basis(a: MatRef<'_, f64>, tol: f64) -> Result<Mat<f64>> {
    if a.ncols() == 0 || a.nrows() == 0 {
        return Ok(Mat::zeros(a.nrows(), 0));
    }
    let svd = a.thin_svd().map_err(|e| {
        Error::Numerical(format!("SVD in the controllability decomposition: {e:?}"))
    })?;
    let s = svd.S().column_vector();
    let rank = s.iter().take_while(|&&x| x > tol).count();
    Ok(svd.U().subcols(0, rank).to_owned())
}

/// Orthonormal basis of the complement of the orthonormal columns `q` in ℝⁿ.
fn orthogonal_complement(q: MatRef<'_, f64>, n: usize) -> Mat<f64> {
    let full = q.qr().compute_Q();
    full.subcols(q.ncols(), n - q.ncols()).to_owned()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn params(alpha: f64, beta: f64, gamma: f64, gain: f64, delay: usize) -> LoopParams {
        LoopParams {
            gains: Gains::paper(alpha, gamma, gain),
            beta,
            delay,
            rate_hz: 1000.0,
        }
    }

    fn close(a: c64, b: c64, tol: f64) -> bool {
        (a - b).norm() < tol
    }

    #[test]
    fn shared_mode_matrix_is_the_papers_overlap_dynamics() {
        let (a, b, g, k) = (0.7, 0.82, 0.95, 0.6);
        let t = StateSpace::shared_mode(&params(a, b, g, k, 0))
            .unwrap()
            .closed_loop();
        let paper = [
            [g - k, 0.0, -1.0, -k],
            [-k, g, 0.0, -k],
            [-(1.0 - a) * k, 0.0, a, -(1.0 - a) * k],
            [0.0, 1.0 - b, 0.0, b],
        ];
        for (i, row) in paper.iter().enumerate() {
            for (j, &x) in row.iter().enumerate() {
                assert!(
                    (t[(i, j)] - x).abs() < 1e-15,
                    "T[{i},{j}] = {} ≠ {x}",
                    t[(i, j)]
                );
            }
        }
    }

    #[test]
    fn fighting_mode_is_at_one_with_the_papers_eigenvector_and_is_uncontrollable() {
        let alpha = 0.82;
        let p = params(alpha, 0.82, 1.0, 1.0, 0);
        let ss = StateSpace::shared_mode(&p).unwrap();
        let t = ss.closed_loop();
        // Right eigenvector [−1, 1, 0, 1] at λ = 1.
        let x = [-1.0, 1.0, 0.0, 1.0];
        for i in 0..4 {
            let tx: f64 = (0..4).map(|j| t[(i, j)] * x[j]).sum();
            assert!((tx - x[i]).abs() < 1e-14, "row {i}");
        }
        // Left eigenvector [α−1, 0, 1, 0] at λ = 1.
        let w = [alpha - 1.0, 0.0, 1.0, 0.0];
        for j in 0..4 {
            let wt: f64 = (0..4).map(|i| w[i] * t[(i, j)]).sum();
            assert!((wt - w[j]).abs() < 1e-14, "column {j}");
        }
        // The input [g, g, (1−α)g, 0] (= −G) is orthogonal to both: the paper's test and PBH agree.
        let input: Vec<f64> = (0..4).map(|i| -ss.g[(i, 0)]).collect();
        assert_eq!(input, vec![1.0, 1.0, 1.0 - alpha, 0.0]);
        let dot = |a: &[f64]| a.iter().zip(&input).map(|(a, b)| a * b).sum::<f64>();
        assert!(dot(&x).abs() < 1e-15 && dot(&w).abs() < 1e-15);
        // The staircase classifies λ = 1 as uncontrollable. With α = β the pole at 0.82 is double
        // with a two-dimensional eigenspace, so one copy of it cannot be reached from one input either.
        let s = ss.spectrum().unwrap();
        let unc: Vec<c64> = s.uncontrollable().collect();
        assert_same_multiset(unc, vec![c64::new(1.0, 0.0), c64::new(0.82, 0.0)], 1e-9);
        assert!((s.spectral_radius() - 1.0).abs() < 1e-12);
        assert!(s.controllable_spectral_radius() < 1.0);
        assert!(s.stable());
        // With α ≠ β only the fighting mode is uncontrollable.
        let s = StateSpace::shared_mode(&params(0.7, 0.82, 1.0, 1.0, 0))
            .unwrap()
            .spectrum()
            .unwrap();
        let unc: Vec<c64> = s.uncontrollable().collect();
        assert_same_multiset(unc, vec![c64::new(1.0, 0.0)], 1e-9);
    }

    #[test]
    fn with_a_leak_the_fighting_mode_moves_to_gamma_and_stays_unexcited() {
        // Right eigenvector [1, (β−γ)/(1−β), 0, −1], left eigenvector [α−γ, γ−1, 1, 0] at λ = γ:
        // total correction zero, both mirrors leaking together. γ = 1 gives the paper's mode.
        let (a, b, g, k) = (0.7, 0.82, 0.97, 0.6);
        let ss = StateSpace::shared_mode(&params(a, b, g, k, 0)).unwrap();
        let t = ss.closed_loop();
        let x = [1.0, (b - g) / (1.0 - b), 0.0, -1.0];
        let w = [a - g, g - 1.0, 1.0, 0.0];
        for i in 0..4 {
            let tx: f64 = (0..4).map(|j| t[(i, j)] * x[j]).sum();
            let wt: f64 = (0..4).map(|j| w[j] * t[(j, i)]).sum();
            assert!((tx - g * x[i]).abs() < 1e-14 && (wt - g * w[i]).abs() < 1e-14);
        }
        let wg: f64 = (0..4).map(|i| w[i] * ss.g[(i, 0)]).sum();
        assert!(wg.abs() < 1e-15);
        let unc: Vec<c64> = ss.spectrum().unwrap().uncontrollable().collect();
        assert_same_multiset(unc, vec![c64::new(g, 0.0)], 1e-9);
        // Unequal leaks couple it to the input: the mode becomes (weakly) controllable.
        let mut p = params(a, b, 0.9, 0.3, 0);
        p.gains.gamma_woofer = 0.995;
        let s = StateSpace::shared_mode(&p).unwrap().spectrum().unwrap();
        assert_eq!(s.uncontrollable().count(), 0, "{s:?}");
        assert!(s.stable());
    }

    #[test]
    fn eigenvalues_go_to_gamma_alpha_beta_as_gain_goes_to_zero() {
        let (a, b, g) = (0.6, 0.82, 0.97);
        let s = StateSpace::shared_mode(&params(a, b, g, 1e-9, 0))
            .unwrap()
            .spectrum()
            .unwrap();
        let mut got: Vec<f64> = s.eigenvalues.iter().map(|e| e.value.re).collect();
        got.sort_by(f64::total_cmp);
        let mut want = vec![a, b, g, g];
        want.sort_by(f64::total_cmp);
        for (x, y) in got.iter().zip(&want) {
            assert!((x - y).abs() < 1e-6, "{got:?} vs {want:?}");
        }
    }

    #[test]
    fn isolated_mode_is_gamma_minus_gain() {
        let s = StateSpace::isolated_mode(&params(0.82, 0.82, 0.99, 0.4, 0))
            .unwrap()
            .spectrum()
            .unwrap();
        assert_eq!(s.eigenvalues.len(), 1);
        assert!(close(
            s.eigenvalues[0].value,
            c64::new(0.99 - 0.4, 0.0),
            1e-14
        ));
        assert!(s.eigenvalues[0].controllable);
    }

    #[test]
    fn one_frame_of_delay_makes_gain_1_2_unstable() {
        let p = params(0.82, 0.82, 0.99, 1.2, 1);
        let iso = StateSpace::isolated_mode(&p).unwrap().spectrum().unwrap();
        let shared = StateSpace::shared_mode(&p).unwrap().spectrum().unwrap();
        assert!(!iso.stable() || !shared.stable());
        assert!(iso.controllable_spectral_radius() > 1.0);
        // Isolated mode with one delay: x² − (γ)x + g = 0 → |λ|² = g > 1.
        assert!((iso.controllable_spectral_radius() - 1.2f64.sqrt()).abs() < 1e-12);
        let stable = StateSpace::isolated_mode(&params(0.82, 0.82, 0.99, 0.5, 1))
            .unwrap()
            .spectrum()
            .unwrap();
        assert!(stable.stable());
        assert_eq!(
            StateSpace::shared_mode(&p).unwrap().closed_loop().nrows(),
            5
        );
    }

    #[test]
    fn response_time_is_minus_period_over_log_radius() {
        assert!((response_time(0.5, 1e-3).unwrap() - 1e-3 / 2f64.ln()).abs() < 1e-15);
        assert_eq!(response_time(1.0, 1e-3), None);
        assert_eq!(
            response_time(1.0 - 1e-15, 1e-3),
            None,
            "rounding off the unit circle is still on it"
        );
        assert_eq!(response_time(0.0, 1e-3), Some(0.0));
    }

    /// Deterministic pseudo-random matrix for tests.
    fn random(rows: usize, cols: usize, seed: u64) -> Mat<f64> {
        let mut state = seed.wrapping_add(0x9E3779B97F4A7C15);
        Mat::from_fn(rows, cols, |_, _| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        })
    }

    /// A hand-built system whose woofer modes are an orthonormal subset of the tweeter's:
    /// H_t† H_t = I, C_wt = [I 0], M = I, H_w = H_t[:, :n_w].
    pub(crate) fn nested_system(
        ns: usize,
        nt: usize,
        nw: usize,
        nat: usize,
        naw: usize,
    ) -> Matrices {
        let h_t = random(ns, nt, 11);
        let recon = h_t.thin_svd().unwrap().pseudoinverse();
        let h_w = h_t.subcols(0, nw).to_owned();
        let mut c_wt = Mat::zeros(nw, nt);
        for i in 0..nw {
            c_wt[(i, i)] = 1.0;
        }
        Matrices {
            a_t: random(nat, nt, 12),
            a_w: random(naw, nw, 13),
            h_t,
            h_w,
            recon,
            m_t: Mat::identity(nt, nt),
            m_w: Mat::identity(nw, nw),
            c_wt,
        }
    }

    /// Greedy matching of two eigenvalue multisets (each wanted value takes its nearest unused one).
    fn assert_same_multiset(got: Vec<c64>, want: Vec<c64>, tol: f64) {
        assert_eq!(got.len(), want.len(), "got {got:?}\nwant {want:?}");
        let mut left = got.clone();
        for w in &want {
            let (i, d) = left
                .iter()
                .enumerate()
                .map(|(i, g)| (i, (g - w).norm()))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap();
            assert!(
                d < tol,
                "{w} has no match (nearest off by {d:e})\n got {got:?}\nwant {want:?}"
            );
            left.swap_remove(i);
        }
    }

    #[test]
    fn general_t_reproduces_the_shared_and_isolated_blocks() {
        let (ns, nt, nw, nat, naw) = (14, 5, 2, 7, 4);
        let m = nested_system(ns, nt, nw, nat, naw);
        for p in [
            params(0.7, 0.82, 0.99, 0.5, 0),
            params(0.82, 0.82, 0.95, 0.8, 0),
            params(0.6, 0.5, 0.98, 0.3, 1),
        ] {
            let full = StateSpace::new(&m, &p).unwrap().spectrum().unwrap();
            let shared = StateSpace::shared_mode(&p).unwrap().spectrum().unwrap();
            let iso = StateSpace::isolated_mode(&p).unwrap().spectrum().unwrap();
            // Controllable part: n_w copies of the shared block, n_t − n_w of the isolated one
            // (with d > 0 the delay line's slope space adds eigenvalues at 0 for the unreached slopes).
            let mut want: Vec<c64> = vec![];
            for _ in 0..nw {
                want.extend(
                    shared
                        .eigenvalues
                        .iter()
                        .filter(|e| e.controllable)
                        .map(|e| e.value),
                );
            }
            for _ in 0..nt - nw {
                want.extend(
                    iso.eigenvalues
                        .iter()
                        .filter(|e| e.controllable)
                        .map(|e| e.value),
                );
            }
            let got: Vec<c64> = full
                .eigenvalues
                .iter()
                .filter(|e| e.controllable)
                .map(|e| e.value)
                .collect();
            assert_same_multiset(got, want, 1e-8);
            // Uncontrollable part: actuator null spaces decay at γ (integrators) and β (woofer lag).
            let g = p.gains.gamma_tweeter;
            let mut unc: Vec<c64> = vec![c64::new(g, 0.0); (nat - nt) + (naw - nw)];
            for _ in 0..nw {
                unc.extend(shared.uncontrollable());
            }
            unc.extend(vec![c64::new(p.beta, 0.0); naw - nw]);
            unc.extend(vec![c64::new(0.0, 0.0); p.delay * ns - p.delay * nt]);
            let got_unc: Vec<c64> = full.uncontrollable().collect();
            assert_same_multiset(got_unc, unc, 1e-6);
        }
    }

    #[test]
    fn general_t_at_gamma_one_has_n_w_uncontrollable_fighting_modes() {
        let m = nested_system(10, 4, 2, 4, 2);
        let p = params(0.82, 0.82, 1.0, 1.0, 0);
        let s = StateSpace::new(&m, &p).unwrap().spectrum().unwrap();
        let ones = s
            .uncontrollable()
            .filter(|l| close(*l, c64::new(1.0, 0.0), 1e-9))
            .count();
        assert_eq!(ones, 2, "{s:?}");
        assert!(s.stable());
        assert!((s.spectral_radius() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn rank_deficient_mode_matrix_is_refused() {
        let mut m = nested_system(10, 4, 2, 4, 2);
        let col0 = m.a_t.col(0).to_owned();
        m.a_t.col_mut(1).copy_from(&col0);
        let e = StateSpace::new(&m, &LoopParams::figure3())
            .unwrap_err()
            .to_string();
        assert!(e.contains("A_t") && e.contains("full column rank"), "{e}");
    }

    #[test]
    fn the_verdict_and_radius_do_not_depend_on_units() {
        // One shared mode in unit matrices, and the same loop in other units: mode coefficients
        // in nm (A × 1e-9 on both mirrors: metres of command per nm), slopes in arcsec (H × 206265
        // per m of mode, so H × 2.06e-4 per nm), and commands in µm with slopes of 1e7 per unit.
        let unit = Matrices::shared_mode();
        let units = |a: f64, h: f64| {
            let mut m = Matrices::shared_mode();
            m.a_t = &unit.a_t * a;
            m.a_w = &unit.a_w * a;
            m.h_t = &unit.h_t * h;
            m.h_w = &unit.h_w * h;
            m.recon = &unit.recon * (1.0 / h);
            m
        };
        for physical in [
            units(1e-9, 206265.0 * 1e-9),
            units(1e6, 1e7),
            units(1e-7, 1e5),
        ] {
            for delay in 0..=2 {
                for gain in [0.4, 0.9, 1.6] {
                    let mut p = LoopParams::figure3();
                    p.delay = delay;
                    p.gains.gain_tweeter = gain;
                    p.gains.gain_woofer = gain;
                    p.gains.gamma_tweeter = 0.99;
                    p.gains.gamma_woofer = 0.99;
                    let a = StateSpace::new(&unit, &p).unwrap().spectrum().unwrap();
                    let b = StateSpace::new(&physical, &p).unwrap().spectrum().unwrap();
                    let (ra, rb) = (
                        a.controllable_spectral_radius(),
                        b.controllable_spectral_radius(),
                    );
                    assert!(
                        (ra - rb).abs() < 1e-9 * ra.max(1.0),
                        "delay {delay}, g {gain}: {ra} vs {rb}"
                    );
                    assert!(
                        ra > 0.5,
                        "delay {delay}, g {gain}: the input reaches the loop ({ra})"
                    );
                    assert_eq!(a.stable(), b.stable(), "delay {delay}, g {gain}");
                    let controllable =
                        |s: &Spectrum| s.eigenvalues.iter().filter(|e| e.controllable).count();
                    assert_eq!(
                        controllable(&a),
                        controllable(&b),
                        "delay {delay}, g {gain}"
                    );
                }
            }
        }
    }
}
