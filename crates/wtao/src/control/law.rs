//! The woofer-tweeter control law of Gavel & Norton (2014), eqs. filterState2, wooferState and
//! tweeterState, with the leaky integrator γ and the feedback gain g of their stability section:
//!
//! ```text
//! c_k    = H_t† s_k                                  tweeter-mode reconstruction
//! u_k    = M_w C_wt c_k                              projection on the woofer modes (eq. CrossFit)
//! a_t,k  = γ_t a_t,k-1 − g_t A_t c_k − A_t M_t C_wtᵀ v_k-1
//! a_w,k  = γ_w a_w,k-1 − g_w A_w u_k
//! v_k    = α v_k-1 − (1−α) g_t u_k                    the low-pass crossover
//! ```
//!
//! With γ_t = γ_w = γ and g_t = g_w = g this is exactly the paper's law. The leak and the gain may
//! differ per mirror (ShaneAO's operating notes use a tweeter bleed of 0.900 and a woofer bleed of
//! 0.995 at gain 0.3). **The crossover filter's input is scaled by the tweeter's gain g_t**, not the
//! woofer's: the filter state v is what the tweeter hands over, and with γ_t = 1 this keeps the
//! invariant v_k = (1−α) c_t∈w,k at every frame, so that a shared mode bleeds off the tweeter
//! completely at steady state whatever g_w is. (Scaling it by g_w instead would leave the fraction
//! (g_t − g_w)/g_w of a static shared mode on the tweeter.) The woofer's gain only sets how fast the
//! woofer integrates.
//!
//! **Strategies.** [`Strategy`] names the ways of sharing the reconstructed modes between the two
//! mirrors that the closed-loop simulation compares; all are this law with blocks switched off:
//!
//! ```text
//! woofer-tweeter  the law above
//! tweeter-only    u_k = 0: the woofer stays flat, the tweeter takes every mode
//! naive-split     no hand-over (K = 0): both mirrors integrate the shared modes
//! static-split    no hand-over, and the tweeter's reconstructor loses the shared modes:
//!                 a_t,k = γ_t a_t,k-1 − g_t A_t (I − M_t C_wtᵀ M_w C_wt) c_k
//! open-loop       no correction: both mirrors stay flat
//! ```
//!
//! **One law.** [`FoldedLaw`] folds these equations and the strategy into one stacked product,
//! once. The f32 [`crate::rtc::RtController`] applies it in simulation and in real time, with the
//! stroke clip (anti-windup) and the guards; the f64 [`Controller`] applies it without them, as
//! the reference oracle of the tests and in the one-mode analyses.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};

use crate::control::ranges::{ALPHA, GAIN, LEAK};
use crate::{Error, Result};

/// The scalar parameters of the control law.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Gains {
    /// Crossover low-pass pole α, in [0, 1). Its time constant is T / ln(1/α).
    pub alpha: f64,
    /// Tweeter integrator leak γ_t, in [0, 1] (1 = pure integrator).
    pub gamma_tweeter: f64,
    /// Woofer integrator leak γ_w, in [0, 1].
    pub gamma_woofer: f64,
    /// Tweeter feedback gain g_t, in [0, 4]; also scales the crossover filter's input.
    pub gain_tweeter: f64,
    /// Woofer feedback gain g_w, in [0, 4].
    pub gain_woofer: f64,
}

impl Gains {
    /// The paper's law: one leak γ and one gain g for both mirrors.
    pub fn paper(alpha: f64, gamma: f64, gain: f64) -> Self {
        Gains {
            alpha,
            gamma_tweeter: gamma,
            gamma_woofer: gamma,
            gain_tweeter: gain,
            gain_woofer: gain,
        }
    }

    /// Checks every parameter's range; the error names the parameter, its value and the range.
    pub fn validate(&self) -> Result<()> {
        ALPHA.check("alpha", self.alpha)?;
        LEAK.check("gamma", self.gamma_tweeter)?;
        LEAK.check("gamma-woofer", self.gamma_woofer)?;
        GAIN.check("gain", self.gain_tweeter)?;
        GAIN.check("gain-woofer", self.gain_woofer)?;
        Ok(())
    }
}

/// Per-mode gains: the diagonals G_t (one gain per tweeter mode) and G_w (one per woofer mode)
/// that take the place of the scalar gains g_t and g_w in the law (Gendron & Léna 1994's modal
/// gains, as SPHERE's SAXO runs them):
///
/// ```text
/// a_t,k = γ_t a_t,k-1 − A_t G_t c_k − A_t M_t C_wtᵀ v_k-1
/// a_w,k = γ_w a_w,k-1 − A_w G_w u_k
/// v_k   = α v_k-1 − (1−α) M_w C_wt G_t c_k
/// ```
///
/// With G_t = g_t I and G_w = g_w I this is the law of the [module documentation](self); the
/// crossover's input is the woofer-mode projection of the tweeter's gain-weighted update, so a
/// shared mode still bleeds off the tweeter completely at steady state. `None` where a law takes
/// `Option<&ModalGains>` is the scalar law.
#[derive(Clone, Debug, PartialEq)]
pub struct ModalGains {
    /// G_t: one gain per tweeter mode (n_t), each in [0, 4].
    pub tweeter: Vec<f64>,
    /// G_w: one gain per woofer mode (n_w), each in [0, 4].
    pub woofer: Vec<f64>,
}

impl ModalGains {
    /// Checks the lengths against `d` (n_t and n_w) and every gain's range; the error names the
    /// mode.
    pub fn validate(&self, d: Dims) -> Result<()> {
        for (what, gains, n) in [
            ("tweeter", &self.tweeter, d.tweeter_modes),
            ("woofer", &self.woofer, d.woofer_modes),
        ] {
            if gains.len() != n {
                return Err(Error::shape(
                    format!("per-mode gains of the {what}"),
                    format!("{n} gains (one per {what} mode)"),
                    gains.len(),
                ));
            }
            for (i, &g) in gains.iter().enumerate() {
                GAIN.check(&format!("{what} mode {i}'s gain"), g)?;
            }
        }
        Ok(())
    }

    /// The smallest and largest gain of the tweeter's modes, then of the woofer's.
    pub fn ranges(&self) -> [[f64; 2]; 2] {
        let range = |v: &[f64]| {
            let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
            [lo, v.iter().copied().fold(f64::NEG_INFINITY, f64::max)]
        };
        [range(&self.tweeter), range(&self.woofer)]
    }

    /// Their ranges in words: "tweeter 0.145 to 0.425, woofer 0.240 to 0.420".
    pub fn describe(&self) -> String {
        let [[t0, t1], [w0, w1]] = self.ranges();
        format!("tweeter {t0:.3} to {t1:.3}, woofer {w0:.3} to {w1:.3}")
    }

    /// The tweeter's gains times `tweeter` and the woofer's times `woofer` (a common gain change
    /// that keeps the modal shape, as `wtao ctl gain` makes one).
    pub fn scaled(&self, tweeter: f64, woofer: f64) -> ModalGains {
        ModalGains {
            tweeter: self.tweeter.iter().map(|g| g * tweeter).collect(),
            woofer: self.woofer.iter().map(|g| g * woofer).collect(),
        }
    }
}

/// The law's three input blocks with the gains applied, as every consumer of the law (the
/// folded product, the closed-loop state spaces, the Krylov operator) builds them: each block
/// times its scale is G_t H_t† (tweeter modes × slopes), G_w M_w C_wt H_t† and M_w C_wt G_t H_t†
/// (woofer modes × slopes). For the scalar law the blocks are H_t† (borrowed: the largest matrix
/// of a design is not copied) and M_w C_wt H_t†, and the scales g_t, g_w and g_t, so that the
/// products are those, operation for operation, of the law before per-mode gains.
pub(crate) struct InputBlocks<'a> {
    /// H_t† or G_t H_t†.
    pub recon: std::borrow::Cow<'a, Mat<f64>>,
    /// g_t, or 1 for G_t H_t†.
    pub recon_scale: f64,
    /// M_w C_wt H_t† or G_w M_w C_wt H_t†.
    pub woofer: Mat<f64>,
    /// g_w, or 1.
    pub woofer_scale: f64,
    /// M_w C_wt H_t† or M_w C_wt G_t H_t†.
    pub filter: Mat<f64>,
    /// g_t, or 1.
    pub filter_scale: f64,
}

impl<'a> InputBlocks<'a> {
    /// The blocks of `m` with the scalar `gains` or, when given (and checked against `m`'s
    /// sizes), the per-mode gains `modal`.
    pub fn new(m: &'a Matrices, gains: &Gains, modal: Option<&ModalGains>) -> Result<Self> {
        use std::borrow::Cow;
        let Some(modal) = modal else {
            let proj = &m.m_w * &m.c_wt * &m.recon; // M_w C_wt H_t†
            return Ok(InputBlocks {
                recon: Cow::Borrowed(&m.recon),
                recon_scale: gains.gain_tweeter,
                woofer: proj.clone(),
                woofer_scale: gains.gain_woofer,
                filter: proj,
                filter_scale: gains.gain_tweeter,
            });
        };
        modal.validate(m.dims()?)?;
        let psi = &m.m_w * &m.c_wt;
        let mut recon = m.recon.clone();
        for (i, &g) in modal.tweeter.iter().enumerate() {
            recon.row_mut(i).iter_mut().for_each(|x| *x *= g);
        }
        let mut woofer = &psi * &m.recon;
        for (j, &g) in modal.woofer.iter().enumerate() {
            woofer.row_mut(j).iter_mut().for_each(|x| *x *= g);
        }
        Ok(InputBlocks {
            filter: &psi * &recon,
            filter_scale: 1.0,
            recon: Cow::Owned(recon),
            recon_scale: 1.0,
            woofer,
            woofer_scale: 1.0,
        })
    }
}

/// The matrices of a designed woofer-tweeter system, with the paper's shapes.
///
/// n_s slopes, n_t tweeter modes, n_w woofer modes, n_at tweeter and n_aw woofer actuators.
#[derive(Clone, Debug)]
pub struct Matrices {
    /// A_t: tweeter actuators × tweeter modes (eq. A: a = A c).
    pub a_t: Mat<f64>,
    /// A_w: woofer actuators × woofer modes.
    pub a_w: Mat<f64>,
    /// H_t: slopes × tweeter modes (the interaction matrix).
    pub h_t: Mat<f64>,
    /// H_w: slopes × woofer modes.
    pub h_w: Mat<f64>,
    /// H_t†: tweeter modes × slopes (the reconstructor, eq. H).
    pub recon: Mat<f64>,
    /// M_t = [∫ b_ti b_tj]⁻¹: tweeter modes × tweeter modes (eq. M).
    pub m_t: Mat<f64>,
    /// M_w = [∫ b_wi b_wj]⁻¹: woofer modes × woofer modes.
    pub m_w: Mat<f64>,
    /// C_wt = [∫ b_wi b_tj]: woofer modes × tweeter modes (eq. C).
    pub c_wt: Mat<f64>,
}

/// The sizes of a [`Matrices`] set, read off and cross-checked by [`Matrices::dims`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    /// Number of slopes n_s.
    pub slopes: usize,
    /// Number of tweeter modes n_t.
    pub tweeter_modes: usize,
    /// Number of woofer modes n_w.
    pub woofer_modes: usize,
    /// Number of tweeter actuators.
    pub tweeter_actuators: usize,
    /// Number of woofer actuators.
    pub woofer_actuators: usize,
}

impl Matrices {
    /// A one-mode system with every matrix 1×1 and equal to one: the paper's shared mode
    /// (eq. overlapDynamics) when the woofer's modes are an orthonormal subset of the tweeter's.
    pub fn shared_mode() -> Self {
        let one = || Mat::from_fn(1, 1, |_, _| 1.0);
        Matrices {
            a_t: one(),
            a_w: one(),
            h_t: one(),
            h_w: one(),
            recon: one(),
            m_t: one(),
            m_w: one(),
            c_wt: one(),
        }
    }

    /// A one-mode tweeter system with no woofer mode: the paper's isolated tweeter mode.
    pub fn isolated_mode() -> Self {
        let one = || Mat::from_fn(1, 1, |_, _| 1.0);
        Matrices {
            a_t: one(),
            a_w: Mat::zeros(0, 0),
            h_t: one(),
            h_w: Mat::zeros(1, 0),
            recon: one(),
            m_t: one(),
            m_w: Mat::zeros(0, 0),
            c_wt: Mat::zeros(0, 1),
        }
    }

    /// Reads the sizes off the matrices and checks that every pair fits; the error names the matrix
    /// and the mismatched shape.
    pub fn dims(&self) -> Result<Dims> {
        let d = Dims {
            slopes: self.recon.ncols(),
            tweeter_modes: self.recon.nrows(),
            woofer_modes: self.m_w.nrows(),
            tweeter_actuators: self.a_t.nrows(),
            woofer_actuators: self.a_w.nrows(),
        };
        let checks = [
            (
                "A_t (tweeter actuators × tweeter modes)",
                &self.a_t,
                d.tweeter_actuators,
                d.tweeter_modes,
            ),
            (
                "A_w (woofer actuators × woofer modes)",
                &self.a_w,
                d.woofer_actuators,
                d.woofer_modes,
            ),
            (
                "H_t (slopes × tweeter modes)",
                &self.h_t,
                d.slopes,
                d.tweeter_modes,
            ),
            (
                "H_w (slopes × woofer modes)",
                &self.h_w,
                d.slopes,
                d.woofer_modes,
            ),
            (
                "M_t (tweeter modes × tweeter modes)",
                &self.m_t,
                d.tweeter_modes,
                d.tweeter_modes,
            ),
            (
                "M_w (woofer modes × woofer modes)",
                &self.m_w,
                d.woofer_modes,
                d.woofer_modes,
            ),
            (
                "C_wt (woofer modes × tweeter modes)",
                &self.c_wt,
                d.woofer_modes,
                d.tweeter_modes,
            ),
        ];
        for (what, m, rows, cols) in checks {
            if m.nrows() != rows || m.ncols() != cols {
                return Err(Error::shape(
                    format!(
                        "{what}, given H_t† of {}×{} and M_w of {}×{}",
                        d.tweeter_modes, d.slopes, d.woofer_modes, d.woofer_modes
                    ),
                    format!("{rows}×{cols}"),
                    format!("{}×{}", m.nrows(), m.ncols()),
                ));
            }
        }
        let finite = [
            &self.a_t,
            &self.a_w,
            &self.h_t,
            &self.h_w,
            &self.recon,
            &self.m_t,
            &self.m_w,
            &self.c_wt,
        ]
        .iter()
        .all(|m| m.col_iter().all(|c| c.iter().all(|x| x.is_finite())));
        if !finite {
            return Err(Error::Numerical(
                "a design matrix holds NaN or infinite entries".into(),
            ));
        }
        Ok(d)
    }
}

/// How the reconstructed modes are shared between the two mirrors; see the
/// [module documentation](self).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Strategy {
    /// The paper's law: woofer integrator, tweeter integrator and the low-pass hand-over.
    #[default]
    WooferTweeter,
    /// One mirror: the tweeter takes every mode (with its own stroke), the woofer stays flat.
    TweeterOnly,
    /// Both mirrors integrate the shared modes, with no hand-over (shows the fighting mode).
    NaiveSplit,
    /// The shared modes go to the woofer only and the rest to the tweeter, with no hand-over.
    StaticSplit,
    /// No correction: both mirrors stay flat (the uncorrected reference of a comparison).
    OpenLoop,
}

impl Strategy {
    /// Every strategy, in the order of the comparison table.
    pub const ALL: [Strategy; 5] = [
        Strategy::WooferTweeter,
        Strategy::TweeterOnly,
        Strategy::NaiveSplit,
        Strategy::StaticSplit,
        Strategy::OpenLoop,
    ];

    /// The name used on the command line and in TOML.
    pub fn name(&self) -> &'static str {
        match self {
            Strategy::WooferTweeter => "woofer-tweeter",
            Strategy::TweeterOnly => "tweeter-only",
            Strategy::NaiveSplit => "naive-split",
            Strategy::StaticSplit => "static-split",
            Strategy::OpenLoop => "open-loop",
        }
    }

    /// The names of [`Strategy::ALL`], comma-separated (for error messages and help).
    pub fn names() -> String {
        Strategy::ALL.map(|s| s.name()).join(", ")
    }

    /// The strategy called `name`; `key` names the flag or TOML key in the error.
    pub fn parse(key: &str, name: &str) -> Result<Strategy> {
        Strategy::ALL
            .into_iter()
            .find(|s| s.name() == name)
            .ok_or_else(|| {
                Error::invalid(
                    key,
                    format!("\"{name}\""),
                    format!("must be one of {}", Strategy::names()),
                )
            })
    }

    /// The strategies `name` stands for: one, or every one for `"all"`.
    pub fn parse_choice(key: &str, name: &str) -> Result<Vec<Strategy>> {
        if name == "all" {
            return Ok(Strategy::ALL.to_vec());
        }
        Strategy::parse(key, name).map(|s| vec![s]).map_err(|_| {
            Error::invalid(
                key,
                format!("\"{name}\""),
                format!("must be one of {}, or all", Strategy::names()),
            )
        })
    }
}

impl std::fmt::Display for Strategy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The law of one strategy folded into one product per frame. Every right-hand side of the
/// [module documentation](self)'s equations is linear in x_k = [s_k; v_k-1], so a frame is
///
/// ```text
/// z_k = λ ∘ z_k-1 − S x_k,     z = [a_t; a_w; v],   λ = [γ_t …; γ_w …; α …]
///
///       ┌ g_t A_t H_t†               A_t M_t C_wtᵀ ┐   tweeter actuators
///   S = │ g_w A_w M_w C_wt H_t†      0             │   woofer actuators
///       └ (1−α) g_t M_w C_wt H_t†    0             ┘   woofer modes
///            n_s columns (slopes)     n_w columns (v_k-1)
/// ```
///
/// with the blocks of the [`Strategy`] switched off: tweeter-only zeroes every woofer row and
/// the hand-back A_t M_t C_wtᵀ; naive-split zeroes the hand-back; static-split zeroes it and
/// replaces A_t H_t† by A_t (I − M_t C_wtᵀ M_w C_wt) H_t†; open loop zeroes S. Per-mode gains
/// ([`ModalGains`]) replace g_t H_t† by G_t H_t† and g_w M_w C_wt H_t† by G_w M_w C_wt H_t†. This is the one
/// place the law is written: the f64 [`Controller`] and the f32 [`crate::rtc::RtController`]
/// (what simulation and real time run) both apply it.
#[derive(Clone, Debug)]
pub struct FoldedLaw {
    dims: Dims,
    gains: Gains,
    modal: Option<ModalGains>,
    strategy: Strategy,
    stacked: Mat<f64>,
    leak: Vec<f64>,
}

impl FoldedLaw {
    /// Folds `m` for `strategy` with `gains`; the products run on `par` (faer's parallelism:
    /// the caller decides; A_t H_t† is the large one). Shapes and gains are checked here, once.
    pub fn new(m: &Matrices, gains: Gains, strategy: Strategy, par: Par) -> Result<FoldedLaw> {
        Self::with_modal_gains(m, gains, None, strategy, par)
    }

    /// [`FoldedLaw::new`] with per-mode gains ([`ModalGains`]) in place of g_t and g_w where
    /// given: S's blocks become A_t G_t H_t†, A_w G_w M_w C_wt H_t† and (1−α) M_w C_wt G_t H_t†.
    pub fn with_modal_gains(
        m: &Matrices,
        gains: Gains,
        modal: Option<&ModalGains>,
        strategy: Strategy,
        par: Par,
    ) -> Result<FoldedLaw> {
        gains.validate()?;
        let d = m.dims()?;
        let (nat, naw, nw, ns) = (
            d.tweeter_actuators,
            d.woofer_actuators,
            d.woofer_modes,
            d.slopes,
        );
        let input = InputBlocks::new(m, &gains, modal)?;
        let mut stacked = Mat::zeros(nat + naw + nw, ns + nw);
        let alpha = gains.alpha;
        if strategy != Strategy::OpenLoop {
            // A_t G_t H_t†
            matmul(
                stacked.as_mut().submatrix_mut(0, 0, nat, ns),
                Accum::Replace,
                m.a_t.as_ref(),
                input.recon.as_ref().as_ref(),
                input.recon_scale,
                par,
            );
        }
        if matches!(
            strategy,
            Strategy::WooferTweeter | Strategy::NaiveSplit | Strategy::StaticSplit
        ) {
            let k = &m.a_t * &m.m_t * m.c_wt.transpose(); // A_t M_t C_wtᵀ
            let rows = stacked.as_mut().submatrix_mut(nat, 0, naw + nw, ns);
            let (woofer, mut filter) = rows.split_at_row_mut(naw);
            matmul(
                woofer,
                Accum::Replace,
                m.a_w.as_ref(),
                input.woofer.as_ref(),
                input.woofer_scale,
                par,
            );
            filter.copy_from(&input.filter * ((1.0 - alpha) * input.filter_scale));
            match strategy {
                Strategy::WooferTweeter => {
                    stacked.as_mut().submatrix_mut(0, ns, nat, nw).copy_from(&k)
                }
                // A_t (I − M_t C_wtᵀ M_w C_wt) G_t H_t† = A_t G_t H_t† − K M_w C_wt G_t H_t†
                Strategy::StaticSplit => matmul(
                    stacked.as_mut().submatrix_mut(0, 0, nat, ns),
                    Accum::Add,
                    k.as_ref(),
                    input.filter.as_ref(),
                    -input.filter_scale,
                    par,
                ),
                _ => {}
            }
        }
        let leak = std::iter::repeat_n(gains.gamma_tweeter, nat)
            .chain(std::iter::repeat_n(gains.gamma_woofer, naw))
            .chain(std::iter::repeat_n(alpha, nw))
            .collect();
        Ok(FoldedLaw {
            dims: d,
            gains,
            modal: modal.cloned(),
            strategy,
            stacked,
            leak,
        })
    }

    /// The stacked matrix S: (tweeter actuators + woofer actuators + woofer modes) × (slopes +
    /// woofer modes).
    pub fn stacked(&self) -> MatRef<'_, f64> {
        self.stacked.as_ref()
    }

    /// λ per row of S: γ_t per tweeter actuator, γ_w per woofer actuator, α per woofer mode.
    pub fn leak(&self) -> &[f64] {
        &self.leak
    }

    /// The sizes of the matrices folded.
    pub fn dims(&self) -> Dims {
        self.dims
    }

    /// The gains folded in.
    pub fn gains(&self) -> Gains {
        self.gains
    }

    /// The per-mode gains folded in, if any (else the scalar gains of [`Self::gains`]).
    pub fn modal_gains(&self) -> Option<&ModalGains> {
        self.modal.as_ref()
    }

    /// The strategy folded in.
    pub fn strategy(&self) -> Strategy {
        self.strategy
    }
}

/// The commands of one frame, borrowed from the controller.
#[derive(Clone, Copy, Debug)]
pub struct Commands<'a> {
    /// Tweeter actuator commands a_t,k (surface metres).
    pub tweeter: &'a [f64],
    /// Woofer actuator commands a_w,k (surface metres).
    pub woofer: &'a [f64],
}

/// The [`FoldedLaw`] applied in f64, one slope vector per [`step`](Controller::step), with no
/// stroke limit: the **reference oracle** that the f32 real-time controller is tested against,
/// and the controller of the one-mode analyses ([`crate::control::response`]). Simulation and
/// real time run [`crate::rtc::RtController`]. `step` allocates nothing.
#[derive(Clone, Debug)]
pub struct Controller {
    law: FoldedLaw,
    /// x_k = [s_k; v_k-1].
    x: Vec<f64>,
    /// S x_k.
    y: Vec<f64>,
    /// z_k = [a_t; a_w; v].
    state: Vec<f64>,
}

impl Controller {
    /// The paper's law ([`Strategy::WooferTweeter`]), at rest.
    pub fn new(m: &Matrices, gains: Gains) -> Result<Self> {
        Self::with_strategy(m, gains, Strategy::WooferTweeter)
    }

    /// The law with the blocks of `strategy` switched off, at rest (folded on one thread).
    pub fn with_strategy(m: &Matrices, gains: Gains, strategy: Strategy) -> Result<Self> {
        Ok(Self::from_law(FoldedLaw::new(
            m,
            gains,
            strategy,
            Par::Seq,
        )?))
    }

    /// The controller of an already folded law, at rest.
    pub fn from_law(law: FoldedLaw) -> Self {
        let (rows, cols) = (law.stacked.nrows(), law.stacked.ncols());
        Controller {
            law,
            x: vec![0.0; cols],
            y: vec![0.0; rows],
            state: vec![0.0; rows],
        }
    }

    /// One frame of the law: takes the slopes s_k, updates the state, returns the new commands.
    /// A slope vector of the wrong length is refused (the state is left unchanged).
    pub fn step(&mut self, slopes: &[f64]) -> Result<Commands<'_>> {
        let Dims {
            slopes: ns,
            tweeter_actuators: nat,
            woofer_actuators: naw,
            ..
        } = self.law.dims;
        if slopes.len() != ns {
            return Err(Error::shape(
                "slope vector given to Controller::step",
                ns,
                slopes.len(),
            ));
        }
        self.x[..ns].copy_from_slice(slopes);
        self.x[ns..].copy_from_slice(&self.state[nat + naw..]);
        crate::math::mat_vec(&mut self.y, self.law.stacked(), &self.x, 1.0, false);
        for ((z, y), l) in self.state.iter_mut().zip(&self.y).zip(&self.law.leak) {
            *z = l * *z - y;
        }
        Ok(Commands {
            tweeter: self.tweeter(),
            woofer: self.woofer(),
        })
    }

    /// Returns to rest: all integrators and the crossover filter at zero.
    pub fn reset(&mut self) {
        self.state.fill(0.0);
    }

    /// The folded law this controller applies.
    pub fn law(&self) -> &FoldedLaw {
        &self.law
    }

    /// The gains this controller runs with.
    pub fn gains(&self) -> Gains {
        self.law.gains
    }

    /// The number of slopes `step` expects.
    pub fn slopes(&self) -> usize {
        self.law.dims.slopes
    }

    /// The current tweeter commands a_t,k.
    pub fn tweeter(&self) -> &[f64] {
        &self.state[..self.law.dims.tweeter_actuators]
    }

    /// The current woofer commands a_w,k.
    pub fn woofer(&self) -> &[f64] {
        let nat = self.law.dims.tweeter_actuators;
        &self.state[nat..nat + self.law.dims.woofer_actuators]
    }

    /// The crossover filter state v_k (woofer modes).
    pub fn filter(&self) -> &[f64] {
        let d = self.law.dims;
        &self.state[d.tweeter_actuators + d.woofer_actuators..]
    }
}

/// The woofer's lag coefficient β = exp(−T/τ) for a time constant τ and a frame rate 1/T
/// (eq. wooferLag: τ = T / ln β⁻¹). A 5 ms woofer at 1 kHz gives β = e^−0.2 ≈ 0.819.
pub fn beta_from_time_constant(time_constant_s: f64, rate_hz: f64) -> Result<f64> {
    if !(time_constant_s.is_finite() && time_constant_s > 0.0) {
        return Err(Error::invalid(
            "time constant (s)",
            time_constant_s,
            "must be finite and > 0",
        ));
    }
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(Error::invalid(
            "rate (Hz)",
            rate_hz,
            "must be finite and > 0",
        ));
    }
    Ok((-1.0 / (rate_hz * time_constant_s)).exp())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random(rows: usize, cols: usize, seed: u64) -> Mat<f64> {
        let mut state = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        Mat::from_fn(rows, cols, |_, _| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        })
    }

    fn system(ns: usize, nt: usize, nw: usize, nat: usize, naw: usize) -> Matrices {
        Matrices {
            a_t: random(nat, nt, 1),
            a_w: random(naw, nw, 2),
            h_t: random(ns, nt, 3),
            h_w: random(ns, nw, 4),
            recon: random(nt, ns, 5),
            m_t: random(nt, nt, 6),
            m_w: random(nw, nw, 7),
            c_wt: random(nw, nt, 8),
        }
    }

    /// The law written out with plain loops over the unfolded matrices, each strategy as the
    /// module documentation words it: the obviously-correct reference.
    fn reference_step(
        m: &Matrices,
        g: Gains,
        strategy: Strategy,
        at: &mut [f64],
        aw: &mut [f64],
        v: &mut [f64],
        s: &[f64],
    ) {
        if strategy == Strategy::OpenLoop {
            return;
        }
        let mv = |a: &Mat<f64>, x: &[f64]| -> Vec<f64> {
            (0..a.nrows())
                .map(|i| (0..a.ncols()).map(|j| a[(i, j)] * x[j]).sum())
                .collect()
        };
        let mut c = mv(&m.recon, s);
        let mut u = mv(&m.m_w, &mv(&m.c_wt, &c));
        if strategy == Strategy::TweeterOnly {
            u.fill(0.0);
        }
        if strategy == Strategy::StaticSplit {
            // c − M_t C_wtᵀ M_w C_wt c
            let shared = mv(&m.m_t, &mv(&m.c_wt.transpose().to_owned(), &u));
            c.iter_mut().zip(&shared).for_each(|(c, s)| *c -= s);
        }
        let hand_back = strategy == Strategy::WooferTweeter;
        let ct_from_v = mv(&m.m_t, &mv(&m.c_wt.transpose().to_owned(), v));
        let at_c = mv(&m.a_t, &c);
        let at_v = mv(&m.a_t, &ct_from_v);
        for i in 0..at.len() {
            let back = if hand_back { at_v[i] } else { 0.0 };
            at[i] = g.gamma_tweeter * at[i] - g.gain_tweeter * at_c[i] - back;
        }
        let aw_u = mv(&m.a_w, &u);
        for i in 0..aw.len() {
            aw[i] = g.gamma_woofer * aw[i] - g.gain_woofer * aw_u[i];
        }
        for i in 0..v.len() {
            v[i] = g.alpha * v[i] - (1.0 - g.alpha) * g.gain_tweeter * u[i];
        }
    }

    /// The controller's tweeter, woofer and filter state against the reference's, to 1e-12.
    fn assert_state(c: &Controller, [at, aw, v]: [&[f64]; 3], what: &str) {
        let pairs = c.tweeter().iter().zip(at);
        for (x, y) in pairs
            .chain(c.woofer().iter().zip(aw))
            .chain(c.filter().iter().zip(v))
        {
            assert!(
                (x - y).abs() < 1e-12 * (1.0 + y.abs()),
                "{what}: {x} vs {y}"
            );
        }
    }

    /// The tests' leaks and gains: every one different.
    fn test_gains() -> Gains {
        Gains {
            alpha: 0.8,
            gamma_tweeter: 0.97,
            gamma_woofer: 0.995,
            gain_tweeter: 0.4,
            gain_woofer: 0.3,
        }
    }

    #[test]
    fn folded_law_matches_the_paper_equations_term_by_term_for_every_strategy() {
        let m = system(12, 6, 3, 9, 5);
        let gains = test_gains();
        for strategy in Strategy::ALL {
            let mut c = Controller::with_strategy(&m, gains, strategy).unwrap();
            let (mut at, mut aw, mut v) = (vec![0.0; 9], vec![0.0; 5], vec![0.0; 3]);
            for k in 0..50 {
                let s: Vec<f64> = random(12, 1, 100 + k).col(0).iter().copied().collect();
                c.step(&s).unwrap();
                reference_step(&m, gains, strategy, &mut at, &mut aw, &mut v, &s);
                assert_state(&c, [&at, &aw, &v], &format!("{strategy}, frame {k}"));
            }
            if strategy == Strategy::OpenLoop {
                assert!(c.tweeter().iter().chain(c.woofer()).all(|&x| x == 0.0));
            }
            c.reset();
            assert!(
                c.tweeter()
                    .iter()
                    .chain(c.woofer())
                    .chain(c.filter())
                    .all(|&x| x == 0.0)
            );
        }
    }

    /// The per-mode law of [`ModalGains`]' documentation with plain loops (woofer-tweeter).
    fn reference_step_modal(
        m: &Matrices,
        g: Gains,
        modal: &ModalGains,
        [at, aw, v]: [&mut [f64]; 3],
        s: &[f64],
    ) {
        let mv = |a: &Mat<f64>, x: &[f64]| -> Vec<f64> {
            (0..a.nrows())
                .map(|i| (0..a.ncols()).map(|j| a[(i, j)] * x[j]).sum())
                .collect()
        };
        let c = mv(&m.recon, s);
        let gc: Vec<f64> = c.iter().zip(&modal.tweeter).map(|(c, g)| c * g).collect();
        let u = mv(&m.m_w, &mv(&m.c_wt, &c));
        let gu: Vec<f64> = u.iter().zip(&modal.woofer).map(|(u, g)| u * g).collect();
        let filter_in = mv(&m.m_w, &mv(&m.c_wt, &gc));
        let back = mv(&m.a_t, &mv(&m.m_t, &mv(&m.c_wt.transpose().to_owned(), v)));
        let at_c = mv(&m.a_t, &gc);
        for i in 0..at.len() {
            at[i] = g.gamma_tweeter * at[i] - at_c[i] - back[i];
        }
        let aw_u = mv(&m.a_w, &gu);
        for i in 0..aw.len() {
            aw[i] = g.gamma_woofer * aw[i] - aw_u[i];
        }
        for i in 0..v.len() {
            v[i] = g.alpha * v[i] - (1.0 - g.alpha) * filter_in[i];
        }
    }

    #[test]
    fn per_mode_gains_fold_into_the_equations_and_uniform_ones_are_the_scalar_law() {
        let m = system(12, 6, 3, 9, 5);
        let gains = test_gains();
        let modal = ModalGains {
            tweeter: vec![0.5, 0.1, 0.4, 0.0, 0.9, 0.25],
            woofer: vec![0.2, 0.35, 0.05],
        };
        let law =
            FoldedLaw::with_modal_gains(&m, gains, Some(&modal), Strategy::WooferTweeter, Par::Seq)
                .unwrap();
        assert_eq!(law.modal_gains(), Some(&modal));
        assert_eq!(modal.ranges(), [[0.0, 0.9], [0.05, 0.35]]);
        assert_eq!(
            modal.describe(),
            "tweeter 0.000 to 0.900, woofer 0.050 to 0.350"
        );
        let mut c = Controller::from_law(law);
        let (mut at, mut aw, mut v) = (vec![0.0; 9], vec![0.0; 5], vec![0.0; 3]);
        for k in 0..50 {
            let s: Vec<f64> = random(12, 1, 300 + k).col(0).iter().copied().collect();
            c.step(&s).unwrap();
            reference_step_modal(&m, gains, &modal, [&mut at, &mut aw, &mut v], &s);
            assert_state(&c, [&at, &aw, &v], &format!("frame {k}"));
        }
        // G_t = g_t I, G_w = g_w I: the scalar law's matrix, for every strategy.
        let uniform = ModalGains {
            tweeter: vec![gains.gain_tweeter; 6],
            woofer: vec![gains.gain_woofer; 3],
        };
        for strategy in Strategy::ALL {
            let a = FoldedLaw::new(&m, gains, strategy, Par::Seq).unwrap();
            let b =
                FoldedLaw::with_modal_gains(&m, gains, Some(&uniform), strategy, Par::Seq).unwrap();
            let d = (a.stacked() - b.stacked()).norm_max();
            assert!(
                d < 1e-14 * (1.0 + a.stacked().norm_max()),
                "{strategy}: {d}"
            );
        }
    }

    #[test]
    fn per_mode_gains_of_the_wrong_length_or_range_are_named() {
        let m = system(12, 6, 3, 9, 5);
        let g = Gains::paper(0.8, 1.0, 0.5);
        let short = ModalGains {
            tweeter: vec![0.5; 5],
            woofer: vec![0.5; 3],
        };
        let e = FoldedLaw::with_modal_gains(&m, g, Some(&short), Strategy::WooferTweeter, Par::Seq)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("tweeter") && e.contains("6 gains") && e.contains('5'),
            "{e}"
        );
        let wild = ModalGains {
            tweeter: vec![0.5; 6],
            woofer: vec![0.5, f64::NAN, 0.5],
        };
        let e = FoldedLaw::with_modal_gains(&m, g, Some(&wild), Strategy::WooferTweeter, Par::Seq)
            .unwrap_err()
            .to_string();
        assert!(e.contains("woofer mode 1"), "{e}");
    }

    #[test]
    fn every_strategy_name_parses_back_and_all_means_each() {
        for s in Strategy::ALL {
            assert_eq!(Strategy::parse("--strategy", s.name()).unwrap(), s);
        }
        assert_eq!(
            Strategy::parse_choice("--strategy", "all").unwrap(),
            Strategy::ALL
        );
        let e = Strategy::parse_choice("--strategy", "both")
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("--strategy = \"both\"") && e.ends_with("or all"),
            "{e}"
        );
    }

    #[test]
    fn mismatched_shapes_are_named() {
        let mut m = system(12, 6, 3, 9, 5);
        m.c_wt = random(3, 5, 9);
        let e = Controller::new(&m, Gains::paper(0.8, 1.0, 0.5))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("C_wt") && e.contains("3×6") && e.contains("3×5"),
            "{e}"
        );
        let mut m = system(12, 6, 3, 9, 5);
        m.a_w = random(5, 4, 9);
        let e = Controller::new(&m, Gains::paper(0.8, 1.0, 0.5))
            .unwrap_err()
            .to_string();
        assert!(e.contains("A_w"), "{e}");
    }

    #[test]
    fn wrong_slope_length_is_an_error_not_a_panic() {
        let mut c = Controller::new(&system(12, 6, 3, 9, 5), Gains::paper(0.8, 1.0, 0.5)).unwrap();
        let e = c.step(&[0.0; 11]).unwrap_err().to_string();
        assert!(e.contains("12") && e.contains("11"), "{e}");
        assert!(c.tweeter().iter().all(|&x| x == 0.0));
    }

    #[test]
    fn gains_out_of_range_are_refused_by_name() {
        for (g, name) in [
            (Gains::paper(1.0, 1.0, 0.5), "alpha"),
            (Gains::paper(f64::NAN, 1.0, 0.5), "alpha"),
            (Gains::paper(0.5, 1.1, 0.5), "gamma"),
            (Gains::paper(0.5, 1.0, -0.1), "gain"),
        ] {
            let e = g.validate().unwrap_err().to_string();
            assert!(e.starts_with(name), "{e}");
        }
    }

    #[test]
    fn five_ms_woofer_at_one_khz_is_the_papers_beta() {
        let b = beta_from_time_constant(0.005, 1000.0).unwrap();
        assert!((b - (-0.2f64).exp()).abs() < 1e-15);
        assert!((b - 0.82).abs() < 0.005);
        assert!(beta_from_time_constant(0.0, 1000.0).is_err());
        assert!(beta_from_time_constant(0.005, -1.0).is_err());
    }
}
