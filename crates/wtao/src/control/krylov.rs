//! The controllable spectrum of the closed loop by block Arnoldi on T's action (issue 14).
//!
//! [`crate::control::stability`] forms T = F + G C densely and decomposes it: O(n³) work, minutes
//! at ELT size. Here T is only *applied*, through the factors of `StateSpace::new`:
//!
//! ```text
//! s = C x = Z_t x_t + Z_w x_w̄          (d = 0; s = p_d when d > 0)
//! (T x)_t = γ_t x_t − K x_v − g_t R_t s
//! (T x)_w = γ_w x_w − g_w R_w s
//! (T x)_v = α x_v − (1 − α) g_t P s
//! (T x)_w̄ = (1 − β) x_w + β x_w̄
//! (T x)_p1 = Z_t x_t + Z_w x_w̄,  (T x)_pj = x_p(j−1)
//! ```
//!
//! with Z_t = H_t A_t†, Z_w = H_w A_w†, R_t = A_t H_t†, P = M_w C_wt H_t†, R_w = A_w P and
//! K = A_t M_t C_wtᵀ (the modal form has A_t = A_w = I, as [`crate::design::Design::spectrum`]).
//!
//! The controllable subspace is span{G, T G, T² G, …}, so a block Arnoldi process started from
//! G̃ S (S a fixed-seed random n_s × b block) never leaves it: its Ritz values are eigenvalues
//! of T restricted to a subspace of the controllable one, and its largest-modulus Ritz values
//! converge to the largest controllable eigenvalues. The uncontrollable fighting mode (λ = γ) is
//! never reached, as in the dense staircase. Every controllable eigenvalue has a left
//! eigenvector w with wᵀ G ≠ 0, hence wᵀ G S ≠ 0 for a random S: the block start reaches it.
//! The basis is kept orthonormal by classical Gram–Schmidt twice, and a new block's rank is
//! decided by SVD with the dense staircase's tolerance, in the same balanced units D as
//! `StateSpace::spectrum` (T̃ = D⁻¹ T D, G̃ = D⁻¹ G u). A block of rank zero means the Krylov
//! space is T-invariant: it is then the whole reachable subspace and the Ritz values are exact.
//!
//! Rounding breaks that invariance by ~1e-16 per step, and an uncontrollable eigenvalue at or
//! above the controllable radius (the fighting modes at λ = γ ≥ it) keeps what it receives while
//! the reachable components decay: near invariance Arnoldi's normalisation amplifies it into a
//! spurious Ritz value (seen on shaneao: 0.99 instead of 0.838). So every block is also made
//! orthogonal (twice) to the known left-uncontrollable directions D W: the fighting modes' left
//! eigenvectors when γ_t = γ_w (Wᵀ G = 0, Wᵀ T = γ Wᵀ; [`LoopOperator::known_uncontrollable`])
//! and, in actuator space, the actuator null spaces. In exact arithmetic the Krylov space is
//! orthogonal to them already, so this changes nothing but the rounding.
//!
//! Short of invariance the iteration stops when the top [`KrylovOptions::nev`] Ritz pairs (θ, Q y) have
//! residuals ‖T̃ Q y − θ Q y‖ = ‖B_m y_m‖ ≤ tol |θ_1|, B_m being the last block's coupling to the
//! next, and fails (an error, never a guess) when that has not happened at
//! [`KrylovOptions::max_dim`].

use std::borrow::Cow;

use faer::linalg::matmul::matmul;
use faer::reborrow::ReborrowMut;
use faer::{Accum, Mat, MatMut, MatRef, c64};

use crate::control::law::{Gains, InputBlocks, Matrices, ModalGains};
use crate::control::stability::{
    CONTROLLABILITY_TOL, LoopParams, Spectrum, StateLayout, is_stable_radius, left_inverse,
    response_time, unit,
};
use crate::{Error, Result};

/// Settings of the block Arnoldi iteration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KrylovOptions {
    /// Width b of the start block G̃ S.
    pub block: usize,
    /// Largest Krylov dimension m before the iteration gives up.
    pub max_dim: usize,
    /// Number of largest-modulus Ritz values that must converge.
    pub nev: usize,
    /// Ritz residual tolerance, relative to the largest |θ|.
    pub tol: f64,
    /// Seed of the random start block S.
    pub seed: u64,
}

impl Default for KrylovOptions {
    fn default() -> Self {
        KrylovOptions {
            block: 8,
            max_dim: 2000,
            nev: 8,
            tol: 1e-10,
            seed: 1,
        }
    }
}

impl KrylovOptions {
    /// Checks the settings; the error names the flag.
    pub fn validate(&self) -> Result<()> {
        if self.block == 0 {
            return Err(Error::invalid("--krylov-block", self.block, "must be ≥ 1"));
        }
        if self.max_dim < self.block {
            return Err(Error::invalid(
                "--krylov-dim",
                self.max_dim,
                format!("must be ≥ the block width {}", self.block),
            ));
        }
        if self.nev == 0 {
            return Err(Error::invalid("--krylov-nev", self.nev, "must be ≥ 1"));
        }
        if !(self.tol.is_finite() && self.tol > 0.0 && self.tol < 1.0) {
            return Err(Error::invalid(
                "--krylov-tol",
                self.tol,
                "must be in (0, 1)",
            ));
        }
        Ok(())
    }
}

/// The largest controllable eigenvalues of a closed loop found by [`LoopOperator::spectrum`].
#[derive(Clone, Debug, PartialEq)]
pub struct KrylovSpectrum {
    /// The top Ritz values, largest |θ| first (at most `nev`).
    pub eigenvalues: Vec<c64>,
    /// Their residuals ‖T̃ Q y − θ Q y‖ (‖Q y‖ = 1, balanced units).
    pub residuals: Vec<f64>,
    /// States of the operator iterated on.
    pub states: usize,
    /// Krylov dimension m reached.
    pub dim: usize,
    /// Width of the start block.
    pub block: usize,
    /// Columns multiplied by T̃.
    pub matvecs: usize,
    /// Whether the Krylov space became T-invariant (then every Ritz value is exact).
    pub exhausted: bool,
    /// At each convergence check: (dimension, largest |θ|, largest residual of the top values).
    pub history: Vec<(usize, f64, f64)>,
}

impl KrylovSpectrum {
    /// max |θ|: the controllable spectral radius.
    pub fn controllable_spectral_radius(&self) -> f64 {
        self.eigenvalues
            .iter()
            .map(|v| v.norm())
            .fold(0.0, f64::max)
    }

    /// The largest Ritz residual among the reported values.
    pub fn max_residual(&self) -> f64 {
        self.residuals.iter().copied().fold(0.0, f64::max)
    }

    /// Whether the controllable radius is inside the unit circle ([`is_stable_radius`]).
    pub fn stable(&self) -> bool {
        is_stable_radius(self.controllable_spectral_radius())
    }
}

/// T's action x ↦ F x + G (C x) in factored form (module documentation), with its units D.
#[derive(Clone, Debug)]
pub struct LoopOperator<'a> {
    layout: StateLayout,
    gains: Gains,
    beta: f64,
    delay: usize,
    slopes: usize,
    /// Z_t = H_t A_t† (slopes × tweeter states).
    z_t: Cow<'a, Mat<f64>>,
    /// Z_w = H_w A_w† (slopes × woofer states).
    z_w: Cow<'a, Mat<f64>>,
    /// R_t = A_t H_t† (tweeter states × slopes; A_t G_t H_t† with per-mode gains).
    r_t: Cow<'a, Mat<f64>>,
    /// R_w = A_w M_w C_wt H_t† (woofer states × slopes; A_w G_w M_w C_wt H_t†).
    r_w: Mat<f64>,
    /// P = M_w C_wt H_t† (woofer modes × slopes; M_w C_wt G_t H_t†).
    p: Mat<f64>,
    /// The gains R_t, R_w and P are scaled by: g_t, g_w, g_t (1 with per-mode gains: see
    /// [`InputBlocks`]).
    scales: [f64; 3],
    /// K = A_t M_t C_wtᵀ (tweeter states × woofer modes).
    k: Mat<f64>,
    /// Known left-uncontrollable directions (n × k, physical units): the fighting modes' left
    /// eigenvectors when γ_t = γ_w, and in actuator space the actuator null spaces.
    fighting: Option<Mat<f64>>,
    /// Unit of the filter states (1/a, a = max |K|).
    unit_v: f64,
    /// Unit of the slopes (u = max |Z|).
    unit_s: f64,
}

/// y = α a b (Replace) or y += α a b (Add), in parallel above 10⁸ multiply-adds.
fn mm(y: MatMut<'_, f64>, accum: Accum, a: MatRef<'_, f64>, b: MatRef<'_, f64>, alpha: f64) {
    let work = (a.nrows() * a.ncols() * b.ncols()) as f64;
    matmul(y, accum, a, b, alpha, crate::math::par_above(work, 1e8));
}

impl<'a> LoopOperator<'a> {
    /// T over x = [a_t, a_w, v, ā_w, p_1 … p_d] in actuator space: [`StateSpace::new`]'s T.
    ///
    /// [`StateSpace::new`]: crate::control::stability::StateSpace::new
    pub fn actuator_space(m: &'a Matrices, p: &LoopParams) -> Result<Self> {
        Self::actuator_space_with(m, p, None)
    }

    /// [`LoopOperator::actuator_space`] with per-mode gains where given.
    pub fn actuator_space_with(
        m: &'a Matrices,
        p: &LoopParams,
        modal: Option<&ModalGains>,
    ) -> Result<Self> {
        p.validate()?;
        let d = m.dims()?;
        let input = InputBlocks::new(m, &p.gains, modal)?;
        let pinv_t = left_inverse(m.a_t.as_ref(), "A_t")?;
        let pinv_w = left_inverse(m.a_w.as_ref(), "A_w")?;
        let z_t = &m.h_t * &pinv_t;
        let z_w = &m.h_w * &pinv_w;
        // The fighting modes' left vectors are derived for scalar gains.
        let fighting = match modal {
            None => fighting_left_vectors(m, p, Some((pinv_t.as_ref(), pinv_w.as_ref())))?,
            Some(_) => None,
        };
        // The actuator null spaces (patterns outside A's range: decay at γ_t, γ_w and β):
        // [M, 0, 0, 0], [0, N, 0, 0] and [0, 0, 0, N] with M, N spanning null(A_tᵀ), null(A_wᵀ)
        // are left-invariant and orthogonal to G.
        let (nat, naw, nw) = (d.tweeter_actuators, d.woofer_actuators, d.woofer_modes);
        let null_t = orthogonal_complement(m.a_t.as_ref());
        let null_w = orthogonal_complement(m.a_w.as_ref());
        let (kf, kt, kw) = (
            fighting.as_ref().map_or(0, |w| w.ncols()),
            null_t.ncols(),
            null_w.ncols(),
        );
        let mut known = Mat::<f64>::zeros(nat + 2 * naw + nw, kf + kt + 2 * kw);
        if let Some(w) = &fighting {
            known.subcols_mut(0, kf).copy_from(w);
        }
        known.submatrix_mut(0, kf, nat, kt).copy_from(&null_t);
        known
            .submatrix_mut(nat, kf + kt, naw, kw)
            .copy_from(&null_w);
        known
            .submatrix_mut(nat + naw + nw, kf + kt + kw, naw, kw)
            .copy_from(&null_w);
        let fighting = (known.ncols() > 0).then_some(known);
        let scales = [input.recon_scale, input.woofer_scale, input.filter_scale];
        Ok(Self::from_blocks(
            p,
            fighting,
            d.slopes,
            (d.tweeter_actuators, d.woofer_actuators, d.woofer_modes),
            [
                Cow::Owned(z_t),
                Cow::Owned(z_w),
                Cow::Owned(&m.a_t * input.recon.as_ref()),
            ],
            (&m.a_w * &input.woofer, input.filter, scales),
            &m.a_t * &m.m_t * m.c_wt.transpose(),
        ))
    }

    /// T over x = [c_t, c_w, v, c̄_w, p_1 … p_d] in mode space (A_t = A_w = I), which holds the
    /// input's range and so the whole controllable part of the actuator-space T.
    pub fn modal(m: &'a Matrices, p: &LoopParams) -> Result<Self> {
        Self::modal_with(m, p, None)
    }

    /// [`LoopOperator::modal`] with per-mode gains where given.
    pub fn modal_with(m: &'a Matrices, p: &LoopParams, modal: Option<&ModalGains>) -> Result<Self> {
        p.validate()?;
        let d = m.dims()?;
        let input = InputBlocks::new(m, &p.gains, modal)?;
        let fighting = match modal {
            None => fighting_left_vectors(m, p, None)?,
            Some(_) => None,
        };
        let scales = [input.recon_scale, input.woofer_scale, input.filter_scale];
        Ok(Self::from_blocks(
            p,
            fighting,
            d.slopes,
            (d.tweeter_modes, d.woofer_modes, d.woofer_modes),
            [Cow::Borrowed(&m.h_t), Cow::Borrowed(&m.h_w), input.recon],
            (input.woofer, input.filter, scales),
            &m.m_t * m.c_wt.transpose(),
        ))
    }

    #[allow(clippy::too_many_arguments)]
    fn from_blocks(
        p: &LoopParams,
        fighting: Option<Mat<f64>>,
        slopes: usize,
        (nat, naw, nw): (usize, usize, usize),
        [z_t, z_w, r_t]: [Cow<'a, Mat<f64>>; 3],
        (r_w, proj, scales): (Mat<f64>, Mat<f64>, [f64; 3]),
        k: Mat<f64>,
    ) -> Self {
        let layout = StateLayout::new(nat, naw, nw, p.delay, slopes);
        // The units of StateSpace::spectrum: a = max |A_t M_t C_wtᵀ|, u = max |H A†|.
        let unit_v = 1.0 / unit(k.norm_max());
        let unit_s = unit(z_t.norm_max().max(z_w.norm_max()));
        LoopOperator {
            layout: layout.clone(),
            gains: p.gains,
            beta: p.beta,
            delay: p.delay,
            slopes,
            z_t,
            z_w,
            r_t,
            r_w,
            p: proj,
            scales,
            k,
            fighting: fighting.map(|w| {
                let mut full = Mat::<f64>::zeros(layout.delay.end, w.ncols());
                full.subrows_mut(0, w.nrows()).copy_from(&w);
                full
            }),
            unit_v,
            unit_s,
        }
    }

    /// Number of states n.
    pub fn states(&self) -> usize {
        self.layout.delay.end
    }

    /// The state's layout.
    pub fn layout(&self) -> &StateLayout {
        &self.layout
    }

    /// Known left-uncontrollable directions W (n × k, physical units): Wᵀ G = 0 and Wᵀ T = Λ Wᵀ
    /// with span W left-invariant. The fighting modes' left eigenvectors at λ = γ when γ_t = γ_w
    /// ([`fighting_left_vectors`]); in actuator space also the actuator null spaces.
    pub fn known_uncontrollable(&self) -> Option<&Mat<f64>> {
        self.fighting.as_ref()
    }

    /// Orthonormal basis of D W (balanced units): directions no Krylov vector may have.
    fn deflation(&self) -> Option<Mat<f64>> {
        let w = self.fighting.as_ref()?;
        let dw = Mat::from_fn(w.nrows(), w.ncols(), |i, j| w[(i, j)] * self.unit(i));
        let (q, _) = orthonormal_block(dw.as_ref(), 1e-12 * dw.norm_l2()).ok()?;
        Some(q)
    }

    /// Each state's unit D (1 for commands, 1/a for the filter, u for slopes).
    fn unit(&self, i: usize) -> f64 {
        if self.layout.filter.contains(&i) {
            self.unit_v
        } else if self.layout.delay.contains(&i) {
            self.unit_s
        } else {
            1.0
        }
    }

    /// Y = T X in physical units (X and Y n × r).
    pub fn apply(&self, x: MatRef<'_, f64>, mut y: MatMut<'_, f64>) {
        let l = &self.layout;
        let r = x.ncols();
        let g = &self.gains;
        let rows = |range: &std::ops::Range<usize>| x.subrows(range.start, range.len());
        let (xt, xw, xv, xb) = (
            rows(&l.tweeter),
            rows(&l.woofer),
            rows(&l.filter),
            rows(&l.woofer_actual),
        );
        let s_own;
        let s: MatRef<'_, f64> = if self.delay == 0 {
            let mut s = Mat::<f64>::zeros(self.slopes, r);
            mm(s.as_mut(), Accum::Replace, (*self.z_t).as_ref(), xt, 1.0);
            mm(s.as_mut(), Accum::Add, (*self.z_w).as_ref(), xb, 1.0);
            s_own = s;
            s_own.as_ref()
        } else {
            x.subrows(l.delay.start + (self.delay - 1) * self.slopes, self.slopes)
        };
        {
            let mut yt = y.rb_mut().subrows_mut(l.tweeter.start, l.tweeter.len());
            yt.copy_from(xt);
            yt *= faer::Scale(g.gamma_tweeter);
            mm(yt.rb_mut(), Accum::Add, self.k.as_ref(), xv, -1.0);
            mm(yt, Accum::Add, (*self.r_t).as_ref(), s, -self.scales[0]);
        }
        {
            let mut yw = y.rb_mut().subrows_mut(l.woofer.start, l.woofer.len());
            yw.copy_from(xw);
            yw *= faer::Scale(g.gamma_woofer);
            mm(yw, Accum::Add, self.r_w.as_ref(), s, -self.scales[1]);
        }
        {
            let mut yv = y.rb_mut().subrows_mut(l.filter.start, l.filter.len());
            yv.copy_from(xv);
            yv *= faer::Scale(g.alpha);
            mm(
                yv,
                Accum::Add,
                self.p.as_ref(),
                s,
                -(1.0 - g.alpha) * self.scales[2],
            );
        }
        {
            let mut yb = y
                .rb_mut()
                .subrows_mut(l.woofer_actual.start, l.woofer_actual.len());
            for j in 0..r {
                for i in 0..yb.nrows() {
                    yb[(i, j)] = (1.0 - self.beta) * xw[(i, j)] + self.beta * xb[(i, j)];
                }
            }
        }
        if self.delay > 0 {
            let ns = self.slopes;
            let p0 = l.delay.start;
            let mut y1 = y.rb_mut().subrows_mut(p0, ns);
            mm(y1.rb_mut(), Accum::Replace, (*self.z_t).as_ref(), xt, 1.0);
            mm(y1, Accum::Add, (*self.z_w).as_ref(), xb, 1.0);
            for j in 1..self.delay {
                y.rb_mut()
                    .subrows_mut(p0 + j * ns, ns)
                    .copy_from(x.subrows(p0 + (j - 1) * ns, ns));
            }
        }
    }

    /// Ỹ = T̃ X̃ = D⁻¹ T D X̃ (balanced units).
    fn apply_balanced(&self, x: MatRef<'_, f64>) -> Mat<f64> {
        let n = self.states();
        let xd = Mat::from_fn(n, x.ncols(), |i, j| x[(i, j)] * self.unit(i));
        let mut y = Mat::<f64>::zeros(n, x.ncols());
        self.apply(xd.as_ref(), y.as_mut());
        for i in self.layout.filter.clone().chain(self.layout.delay.clone()) {
            let u = 1.0 / self.unit(i);
            for j in 0..y.ncols() {
                y[(i, j)] *= u;
            }
        }
        y
    }

    /// G̃ S = D⁻¹ G u S: the balanced input applied to slopes S (n_s × r).
    fn input_balanced(&self, s: MatRef<'_, f64>) -> Mat<f64> {
        let l = &self.layout;
        let g = &self.gains;
        let u = self.unit_s;
        let mut y = Mat::<f64>::zeros(self.states(), s.ncols());
        mm(
            y.rb_mut().subrows_mut(l.tweeter.start, l.tweeter.len()),
            Accum::Replace,
            (*self.r_t).as_ref(),
            s,
            -self.scales[0] * u,
        );
        mm(
            y.rb_mut().subrows_mut(l.woofer.start, l.woofer.len()),
            Accum::Replace,
            self.r_w.as_ref(),
            s,
            -self.scales[1] * u,
        );
        mm(
            y.rb_mut().subrows_mut(l.filter.start, l.filter.len()),
            Accum::Replace,
            self.p.as_ref(),
            s,
            -(1.0 - g.alpha) * self.scales[2] * u / self.unit_v,
        );
        y
    }

    /// ‖G̃‖_F from the blocks' norms.
    fn input_norm(&self) -> f64 {
        let g = &self.gains;
        let u = self.unit_s;
        let [st, sw, sv] = self.scales;
        let t = st * u * self.r_t.norm_l2();
        let w = sw * u * self.r_w.norm_l2();
        let v = (1.0 - g.alpha) * sv * u / self.unit_v * self.p.norm_l2();
        (t * t + w * w + v * v).sqrt()
    }

    /// The largest controllable eigenvalues by block Arnoldi (module documentation).
    pub fn spectrum(&self, opts: &KrylovOptions) -> Result<KrylovSpectrum> {
        opts.validate()?;
        let n = self.states();
        let b = opts.block.min(self.slopes.max(1));
        let max_dim = opts.max_dim.min(n);
        let mut out = KrylovSpectrum {
            eigenvalues: vec![],
            residuals: vec![],
            states: n,
            dim: 0,
            block: b,
            matvecs: 0,
            exhausted: true,
            history: vec![],
        };
        if n == 0 || self.slopes == 0 {
            return Ok(out);
        }
        let deflation = self.deflation();
        let deflate = |w: &mut Mat<f64>| {
            if let Some(u) = &deflation {
                for _ in 0..2 {
                    let c = u.transpose() * &*w;
                    mm(w.as_mut(), Accum::Add, u.as_ref(), c.as_ref(), -1.0);
                }
            }
        };
        let mut start = self.input_balanced(random(self.slopes, b, opts.seed).as_ref());
        deflate(&mut start);
        let mut scale = self.input_norm().max(f64::MIN_POSITIVE);
        // Q: n × (max_dim + b) orthonormal columns; h: their T̃ images' coefficients.
        let cap = max_dim + b;
        let mut q = Mat::<f64>::zeros(n, cap);
        let mut h = Mat::<f64>::zeros(cap, cap);
        let (first, _) = orthonormal_block(start.as_ref(), CONTROLLABILITY_TOL * scale)?;
        let mut m = first.ncols();
        q.subcols_mut(0, m).copy_from(&first);
        // The current block: columns c0..m whose images are not yet computed.
        let mut c0 = 0;
        let mut next_check = (2 * opts.nev + b).max(4 * b);
        loop {
            let r = m - c0;
            let mut w = self.apply_balanced(q.subcols(c0, r));
            out.matvecs += r;
            // Rounding leaves components along the uncontrollable fighting modes that Arnoldi
            // would amplify as the space nears invariance: removed (exact arithmetic has none).
            deflate(&mut w);
            let basis = q.subcols(0, m);
            for _ in 0..2 {
                let coeff = basis.transpose() * &w;
                mm(w.as_mut(), Accum::Add, basis, coeff.as_ref(), -1.0);
                let mut hb = h.submatrix_mut(0, c0, m, r);
                hb += &coeff;
            }
            scale = scale.max(h.submatrix(0, 0, m, m).norm_l2());
            let room = cap - m;
            let (new, coupling) = orthonormal_block(w.as_ref(), CONTROLLABILITY_TOL * scale)?;
            let r_new = new.ncols().min(room);
            q.subcols_mut(m, r_new).copy_from(new.subcols(0, r_new));
            h.submatrix_mut(m, c0, r_new, r)
                .copy_from(coupling.subrows(0, r_new));
            let done = m; // columns with images: T̃ Q_done = Q_(done + r_new) H
            let exhausted = new.ncols() == 0;
            let last = exhausted || done + r_new > max_dim;
            if last || done >= next_check {
                let ritz = ritz_pairs(
                    h.submatrix(0, 0, done, done),
                    h.submatrix(done, 0, r_new, done),
                    opts.nev,
                )?;
                out.history.push((
                    done,
                    ritz.first().map_or(0.0, |p| p.0.norm()),
                    ritz.iter().map(|p| p.1).fold(0.0, f64::max),
                ));
                let converged = exhausted || {
                    let top = ritz.first().map_or(0.0, |p| p.0.norm());
                    let tol = opts.tol * top.max(f64::MIN_POSITIVE);
                    ritz.iter().all(|p| p.1 <= tol)
                };
                if converged || last {
                    out.eigenvalues = ritz.iter().map(|p| p.0).collect();
                    out.residuals = ritz.iter().map(|p| p.1).collect();
                    out.dim = done;
                    out.exhausted = exhausted;
                    if !converged {
                        return Err(Error::Numerical(format!(
                            "the Krylov iteration on the {n}-state closed loop did not converge in \
                             {done} dimensions: largest Ritz residual {:.2e} against {:.2e} \
                             (raise --krylov-dim or use --method dense)",
                            out.max_residual(),
                            opts.tol * out.controllable_spectral_radius()
                        )));
                    }
                    return Ok(out);
                }
                // Checks 20% apart: an eigenproblem of the m × m projection each.
                next_check = (done * 6 / 5).max(done + 4 * b);
            }
            c0 = m;
            m += r_new;
        }
    }
}

/// Left eigenvectors W (rows over [a_t, a_w, v, ā_w], n_w columns) of the fighting modes at
/// λ = γ when γ_t = γ_w (else `None`): for each q, w_v = q, y = −(α − γ) Ω⁻¹ q,
/// w_w = (g_t / g_w) A_w†ᵀ (y − (1 − α) q), w_t = −A_t†ᵀ Ψᵀ y, w_w̄ = 0, with Ψ = M_w C_wt and
/// Ω = C_wt M_t Ψᵀ; then Wᵀ G = 0 and Wᵀ T = γ Wᵀ. `pinv` holds (A_t†, A_w†) in actuator space
/// (`None`: the modal form, A = I).
fn fighting_left_vectors(
    m: &Matrices,
    p: &LoopParams,
    pinv: Option<(MatRef<'_, f64>, MatRef<'_, f64>)>,
) -> Result<Option<Mat<f64>>> {
    use faer::linalg::solvers::DenseSolveCore;
    let g = &p.gains;
    let nw = m.c_wt.nrows();
    if g.gamma_tweeter != g.gamma_woofer || g.gain_woofer == 0.0 || nw == 0 {
        return Ok(None);
    }
    let gamma = g.gamma_tweeter;
    let psi = &m.m_w * &m.c_wt; // n_w × n_t
    let omega = &m.c_wt * &m.m_t * psi.transpose();
    let omega_inv = omega.partial_piv_lu().inverse();
    if !omega_inv.norm_max().is_finite() {
        return Ok(None);
    }
    let y = -(g.alpha - gamma) * &omega_inv;
    let z = &y - (1.0 - g.alpha) * Mat::<f64>::identity(nw, nw);
    let (w_t, w_w) = match pinv {
        None => (
            -(psi.transpose() * &y),
            (g.gain_tweeter / g.gain_woofer) * &z,
        ),
        Some((pt, pw)) => (
            -(pt.transpose() * (psi.transpose() * &y)),
            (g.gain_tweeter / g.gain_woofer) * (pw.transpose() * &z),
        ),
    };
    let (nat, naw) = (w_t.nrows(), w_w.nrows());
    let mut w = Mat::<f64>::zeros(nat + 2 * naw + nw, nw);
    w.subrows_mut(0, nat).copy_from(&w_t);
    w.subrows_mut(nat, naw).copy_from(&w_w);
    w.subrows_mut(nat + naw, nw)
        .copy_from(Mat::<f64>::identity(nw, nw));
    Ok(Some(w))
}

/// Orthonormal basis of the complement of the range of a full-column-rank `a`.
fn orthogonal_complement(a: MatRef<'_, f64>) -> Mat<f64> {
    let (r, k) = (a.nrows(), a.ncols());
    if k == 0 {
        return Mat::identity(r, r);
    }
    let q = a.qr().compute_Q();
    q.subcols(k, r - k).to_owned()
}

/// Orthonormal basis U_r of the range of `w` (singular values above `tol`) and its coefficients
/// Σ_r V_rᵀ, so that w ≈ U_r Σ_r V_rᵀ.
fn orthonormal_block(w: MatRef<'_, f64>, tol: f64) -> Result<(Mat<f64>, Mat<f64>)> {
    let svd = w
        .thin_svd()
        .map_err(|e| Error::Numerical(format!("SVD of a Krylov block: {e:?}")))?;
    let s = svd.S().column_vector();
    let rank = s.iter().take_while(|&&x| x > tol).count();
    let u = svd.U().subcols(0, rank).to_owned();
    let v = svd.V();
    let coupling = Mat::from_fn(rank, w.ncols(), |i, j| s[i] * v[(j, i)]);
    Ok((u, coupling))
}

/// The `nev` largest-modulus eigenvalues θ of `h` (largest first, then by decreasing Im) with
/// their Ritz residuals ‖`b` y‖ for unit eigenvectors y.
fn ritz_pairs(h: MatRef<'_, f64>, b: MatRef<'_, f64>, nev: usize) -> Result<Vec<(c64, f64)>> {
    let m = h.nrows();
    if m == 0 {
        return Ok(vec![]);
    }
    let evd = h.eigen().map_err(|e| {
        Error::Numerical(format!(
            "eigenvalues of the {m}×{m} Krylov projection: {e:?}"
        ))
    })?;
    let (s, u) = (evd.S().column_vector(), evd.U());
    let mut order: Vec<usize> = (0..m).collect();
    order.sort_by(|&i, &j| {
        s[j].norm()
            .total_cmp(&s[i].norm())
            .then(s[j].im.total_cmp(&s[i].im))
    });
    Ok(order
        .into_iter()
        .take(nev)
        .map(|i| {
            let y = u.col(i);
            let ny = (0..m).map(|k| y[k].norm_sqr()).sum::<f64>().sqrt();
            let res = (0..b.nrows())
                .map(|r| {
                    (0..m)
                        .filter(|&k| b[(r, k)] != 0.0)
                        .fold(c64::new(0.0, 0.0), |acc, k| acc + y[k] * b[(r, k)])
                        .norm_sqr()
                })
                .sum::<f64>()
                .sqrt();
            (s[i], res / ny.max(f64::MIN_POSITIVE))
        })
        .collect())
}

/// Fixed-seed uniform(−½, ½) matrix (xorshift64).
fn random(rows: usize, cols: usize, seed: u64) -> Mat<f64> {
    let mut state = seed.wrapping_mul(0x2545F4914F6CDD1D) ^ 0x9E3779B97F4A7C15;
    Mat::from_fn(rows, cols, |_, _| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    })
}

/// How a closed loop's spectrum is computed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum SpectrumMethod {
    /// The dense staircase and eigenvalues ([`Spectrum::analyse`]): every eigenvalue, the
    /// reference.
    Dense,
    /// Block Arnoldi on T's action ([`LoopOperator::spectrum`]): the largest controllable ones.
    Krylov,
    /// Dense up to [`KRYLOV_ABOVE_STATES`] states of the dense eigenproblem, Krylov above.
    #[default]
    Auto,
}

/// States of the dense eigenproblem above which [`SpectrumMethod::Auto`] uses Krylov.
pub const KRYLOV_ABOVE_STATES: usize = 3000;

impl SpectrumMethod {
    /// Whether a loop whose dense eigenproblem has `dense_states` states is iterated on.
    pub fn uses_krylov(self, dense_states: usize) -> bool {
        match self {
            SpectrumMethod::Dense => false,
            SpectrumMethod::Krylov => true,
            SpectrumMethod::Auto => dense_states > KRYLOV_ABOVE_STATES,
        }
    }
}

/// A closed loop analysed by either method.
#[derive(Clone, Debug, PartialEq)]
pub enum ClosedLoop {
    /// Every eigenvalue with its controllability.
    Dense(Spectrum),
    /// The largest controllable eigenvalues.
    Krylov(KrylovSpectrum),
}

impl ClosedLoop {
    /// `"dense"` or `"krylov"`.
    pub fn method(&self) -> &'static str {
        match self {
            ClosedLoop::Dense(_) => "dense",
            ClosedLoop::Krylov(_) => "krylov",
        }
    }

    /// max |λ| over the controllable eigenvalues.
    pub fn controllable_spectral_radius(&self) -> f64 {
        match self {
            ClosedLoop::Dense(s) => s.controllable_spectral_radius(),
            ClosedLoop::Krylov(k) => k.controllable_spectral_radius(),
        }
    }

    /// max |λ| over all eigenvalues: known only to the dense method.
    pub fn spectral_radius(&self) -> Option<f64> {
        match self {
            ClosedLoop::Dense(s) => Some(s.spectral_radius()),
            ClosedLoop::Krylov(_) => None,
        }
    }

    /// Whether every controllable eigenvalue is inside the unit circle.
    pub fn stable(&self) -> bool {
        is_stable_radius(self.controllable_spectral_radius())
    }
}

/// The Krylov part of `wtao stability --json`: the top Ritz values and how far the iteration went.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct KrylovReport {
    /// States of the operator iterated on (the modal closed loop).
    pub states: usize,
    /// Krylov dimension m.
    pub subspace_dim: usize,
    /// Width of the start block G̃ S.
    pub block: usize,
    /// Columns multiplied by T̃.
    pub matvecs: usize,
    /// Whether the Krylov space became T-invariant (every Ritz value exact).
    pub exhausted: bool,
    /// Largest Ritz residual ‖T̃ Q y − θ Q y‖ of the reported values (balanced units).
    pub max_ritz_residual: f64,
    /// The top Ritz values as `[re, im]`, largest |θ| first.
    pub eigenvalues: Vec<[f64; 2]>,
    /// Their residuals.
    pub ritz_residuals: Vec<f64>,
    /// max |θ|.
    pub controllable_spectral_radius: f64,
    /// Response time −T / ln max |θ|, s (`None` when ≥ 1).
    pub response_time_s: Option<f64>,
}

impl KrylovSpectrum {
    /// The report of this result for a loop of frame period `period_s`.
    pub fn report(&self, period_s: f64) -> KrylovReport {
        KrylovReport {
            states: self.states,
            subspace_dim: self.dim,
            block: self.block,
            matvecs: self.matvecs,
            exhausted: self.exhausted,
            max_ritz_residual: self.max_residual(),
            eigenvalues: self.eigenvalues.iter().map(|v| [v.re, v.im]).collect(),
            ritz_residuals: self.residuals.clone(),
            controllable_spectral_radius: self.controllable_spectral_radius(),
            response_time_s: response_time(self.controllable_spectral_radius(), period_s),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::stability::StateSpace;
    use crate::control::stability::tests::nested_system;

    fn params(alpha: f64, gamma: f64, gain: f64, delay: usize) -> LoopParams {
        LoopParams {
            gains: Gains::paper(alpha, gamma, gain),
            beta: 0.82,
            delay,
            rate_hz: 1000.0,
        }
    }

    #[test]
    fn the_operator_is_the_dense_closed_loop() {
        let m = nested_system(14, 5, 2, 7, 4);
        for delay in 0..=2 {
            let mut p = params(0.7, 0.97, 0.6, delay);
            p.gains.gamma_woofer = 0.9;
            p.gains.gain_woofer = 0.4;
            let t = StateSpace::new(&m, &p).unwrap().closed_loop();
            let op = LoopOperator::actuator_space(&m, &p).unwrap();
            let n = op.states();
            assert_eq!(n, t.nrows());
            let x = random(n, 3, 5);
            let mut y = Mat::<f64>::zeros(n, 3);
            op.apply(x.as_ref(), y.as_mut());
            let err = (&y - &t * &x).norm_max();
            assert!(err < 1e-12, "delay {delay}: {err:e}");
        }
    }

    #[test]
    fn per_mode_gains_give_the_same_loop_in_every_form() {
        let m = nested_system(14, 5, 2, 7, 4);
        let modal = ModalGains {
            tweeter: vec![0.6, 0.2, 0.45, 0.05, 0.3],
            woofer: vec![0.35, 0.15],
        };
        for delay in 0..=1 {
            let mut p = params(0.7, 0.97, 0.6, delay);
            p.gains.gamma_woofer = 0.9;
            let dense = StateSpace::with_modal_gains(&m, &p, Some(&modal)).unwrap();
            let t = dense.closed_loop();
            let op = LoopOperator::actuator_space_with(&m, &p, Some(&modal)).unwrap();
            let x = random(op.states(), 3, 7);
            let mut y = Mat::<f64>::zeros(op.states(), 3);
            op.apply(x.as_ref(), y.as_mut());
            assert!((&y - &t * &x).norm_max() < 1e-12, "delay {delay}");
            // The per-mode loop differs from the scalar one, and Krylov in actuator and mode
            // space finds the dense radius.
            let spectrum = dense.spectrum().unwrap();
            let scalar = StateSpace::new(&m, &p).unwrap().spectrum().unwrap();
            let (r, r0) = (
                spectrum.controllable_spectral_radius(),
                scalar.controllable_spectral_radius(),
            );
            assert!((r - r0).abs() > 1e-6, "delay {delay}: {r} vs scalar {r0}");
            let opts = KrylovOptions::default();
            for op in [
                LoopOperator::actuator_space_with(&m, &p, Some(&modal)).unwrap(),
                LoopOperator::modal_with(&m, &p, Some(&modal)).unwrap(),
            ] {
                assert_agrees(&spectrum, &op.spectrum(&opts).unwrap(), "per-mode gains");
            }
        }
    }

    /// Krylov against the dense staircase: radius to 1e-6 relative and the same verdict.
    fn assert_agrees(dense: &Spectrum, k: &KrylovSpectrum, what: &str) {
        let (rd, rk) = (
            dense.controllable_spectral_radius(),
            k.controllable_spectral_radius(),
        );
        assert!(
            (rd - rk).abs() <= 1e-6 * rd.max(f64::MIN_POSITIVE),
            "{what}: dense {rd} vs krylov {rk} ({k:?})"
        );
        assert_eq!(dense.stable(), k.stable(), "{what}: {rd} vs {rk}");
    }

    #[test]
    fn krylov_agrees_with_the_dense_staircase_on_a_small_system() {
        let m = nested_system(14, 5, 2, 7, 4);
        for delay in 0..=2 {
            // Stable, the fighting mode at λ = 1 (uncontrollable), unstable, leaky (λ = γ).
            for (alpha, gamma, gain) in [(0.7, 0.99, 0.5), (0.82, 1.0, 0.4), (0.7, 0.99, 3.0)] {
                let p = params(alpha, gamma, gain, delay);
                let dense = StateSpace::new(&m, &p).unwrap().spectrum().unwrap();
                let k = LoopOperator::actuator_space(&m, &p)
                    .unwrap()
                    .spectrum(&KrylovOptions::default())
                    .unwrap();
                assert_agrees(&dense, &k, &format!("d {delay}, γ {gamma}, g {gain}"));
                assert!(k.exhausted, "a 14-slope system is exhausted");
            }
        }
        // At γ = 1 the spectral radius is the fighting mode's 1, the controllable one below it.
        let p = params(0.82, 1.0, 0.4, 0);
        let dense = StateSpace::new(&m, &p).unwrap().spectrum().unwrap();
        assert!((dense.spectral_radius() - 1.0).abs() < 1e-9);
        let k = LoopOperator::actuator_space(&m, &p)
            .unwrap()
            .spectrum(&KrylovOptions::default())
            .unwrap();
        assert!(k.stable() && k.controllable_spectral_radius() < 0.99);
    }

    /// A system without the paper's structure: random H_t, H_w, C_wt and SPD M_t, M_w.
    fn unstructured_system() -> Matrices {
        let (ns, nt, nw, nat, naw) = (16, 6, 3, 8, 5);
        let h_t = random(ns, nt, 21);
        let spd = |n: usize, seed: u64| {
            let x = random(n, n, seed);
            &x * x.transpose() + Mat::<f64>::identity(n, n)
        };
        Matrices {
            a_t: random(nat, nt, 22),
            a_w: random(naw, nw, 23),
            recon: h_t.thin_svd().unwrap().pseudoinverse(),
            h_t,
            h_w: random(ns, nw, 24),
            m_t: spd(nt, 25),
            m_w: spd(nw, 26),
            c_wt: random(nw, nt, 27),
        }
    }

    #[test]
    fn the_known_uncontrollable_directions_are_left_invariant_and_orthogonal_to_g() {
        let m = unstructured_system();
        for delay in 0..=2 {
            let mut p = params(0.7, 0.97, 0.6, delay);
            p.gains.gain_woofer = 0.3;
            let ss = StateSpace::new(&m, &p).unwrap();
            let t = ss.closed_loop();
            for op in [
                LoopOperator::actuator_space(&m, &p).unwrap(),
                LoopOperator::modal(&m, &p).unwrap(),
            ] {
                let w = op.known_uncontrollable().unwrap().clone();
                let n = op.states();
                let (t, g) = if n == t.nrows() {
                    (t.clone(), ss.g.clone())
                } else {
                    let mut mm = m.clone();
                    mm.a_t = Mat::identity(m.h_t.ncols(), m.h_t.ncols());
                    mm.a_w = Mat::identity(m.h_w.ncols(), m.h_w.ncols());
                    let s = StateSpace::new(&mm, &p).unwrap();
                    (s.closed_loop(), s.g)
                };
                assert!((w.transpose() * &g).norm_max() < 1e-12, "d {delay}");
                // Wᵀ T stays in span Wᵀ; the first n_w columns are eigenvectors at γ.
                let wt = t.transpose() * &w;
                let q = w.thin_svd().unwrap().U().to_owned();
                let off = &wt - &q * (q.transpose() * &wt);
                assert!(off.norm_max() < 1e-10, "d {delay}: {:e}", off.norm_max());
                let nw = m.c_wt.nrows();
                let fight = wt.subcols(0, nw) - 0.97 * w.subcols(0, nw);
                assert!(
                    fight.norm_max() < 1e-10,
                    "d {delay}: {:e}",
                    fight.norm_max()
                );
            }
            // Unequal leaks couple the fighting modes to the input: not deflated.
            p.gains.gamma_woofer = 0.95;
            assert!(
                LoopOperator::modal(&m, &p)
                    .unwrap()
                    .known_uncontrollable()
                    .is_none()
            );
        }
    }

    #[test]
    fn krylov_agrees_with_the_dense_staircase_without_the_papers_structure() {
        let m = unstructured_system();
        for delay in 0..=2 {
            for (gamma, gamma_w, gain) in [(0.99, 0.99, 0.5), (1.0, 1.0, 0.3), (0.98, 0.9, 0.5)] {
                let mut p = params(0.7, gamma, gain, delay);
                p.gains.gamma_woofer = gamma_w;
                let dense = StateSpace::new(&m, &p).unwrap().spectrum().unwrap();
                for op in [
                    LoopOperator::actuator_space(&m, &p).unwrap(),
                    LoopOperator::modal(&m, &p).unwrap(),
                ] {
                    let k = op.spectrum(&KrylovOptions::default()).unwrap();
                    assert_agrees(&dense, &k, &format!("d {delay}, γ {gamma}/{gamma_w}"));
                }
            }
        }
    }

    #[test]
    fn a_krylov_space_too_small_is_an_error_naming_the_flag() {
        let m = nested_system(14, 5, 2, 7, 4);
        let p = params(0.7, 0.99, 0.5, 1);
        let opts = KrylovOptions {
            block: 1,
            max_dim: 2,
            ..KrylovOptions::default()
        };
        let e = LoopOperator::actuator_space(&m, &p)
            .unwrap()
            .spectrum(&opts)
            .unwrap_err()
            .to_string();
        assert!(e.contains("--krylov-dim"), "{e}");
        let bad = KrylovOptions {
            max_dim: 0,
            ..KrylovOptions::default()
        };
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("--krylov-dim")
        );
    }
}
