//! What is poked, and how the responses become interaction matrices.
//!
//! A mirror's patterns are the columns of P (actuators × patterns, entries in [−1, 1]); pattern
//! k is applied as ±a P_k and its response r_k = (s̄₊ − s̄₋) / (2a) is H_act P_k, so that the
//! responses R = H_act P give
//!
//! ```text
//! H_act = R P⁺,        H = H_act A = R W,   W = P⁺ A   (patterns × modes)
//! ```
//!
//! - **modes**: P_j = A_j / max|A_j| (each mode scaled so its largest actuator moves by a), so
//!   P⁺ A = diag(max|A_j|) and H_j = max|A_j| r_j;
//! - **zonal**: P = I, one actuator at a time: H_act = R;
//! - **Hadamard** (Kasper et al. 2004): P = the first n rows of the Sylvester–Hadamard matrix of
//!   order N = 2^⌈log₂ n⌉, P_ik = (−1)^popcount(i & k), N patterns poking every actuator at
//!   once. Its rows are orthogonal, P Pᵀ = N I, so P⁺ = Pᵀ / N and H_act = R Pᵀ / N.
//!
//! With σ_i the noise of slope i in one frame and N frames per sign, each response carries
//! var(r_ik) = σ_i² / (2 N a²), so mode j's SNR, ‖H_j‖ over the RMS of its noise, is
//! ‖H_j‖ a √(2N) / (‖W_j‖ ‖σ‖).

use faer::{Mat, MatRef};

use crate::design::median_and_max;

use crate::{Error, Result};

/// Which patterns a calibration pokes; see the [module documentation](self).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Basis {
    /// The columns of the design's A_T and A_W: H directly, with every mode's SNR.
    Modes,
    /// One actuator at a time: the actuator responses too.
    Zonal,
    /// Hadamard patterns of every actuator at once, inverted afterwards.
    Hadamard,
}

impl Basis {
    /// `modes`, `zonal` or `hadamard`; `flag` names the option in errors.
    pub fn parse(text: &str, flag: &str) -> Result<Basis> {
        match text {
            "modes" => Ok(Basis::Modes),
            "zonal" => Ok(Basis::Zonal),
            "hadamard" => Ok(Basis::Hadamard),
            _ => Err(Error::invalid(
                flag,
                text,
                "must be modes, zonal or hadamard",
            )),
        }
    }

    /// The name as the flag takes it.
    pub fn name(self) -> &'static str {
        match self {
            Basis::Modes => "modes",
            Basis::Zonal => "zonal",
            Basis::Hadamard => "hadamard",
        }
    }
}

/// One mirror's patterns P.
#[derive(Clone, Debug)]
pub(crate) struct Patterns {
    basis: Basis,
    actuators: usize,
    /// Modes: the scaled columns A_j / max|A_j|, and the scales max|A_j|.
    modal: Option<(Mat<f64>, Vec<f64>)>,
    count: usize,
}

impl Patterns {
    /// The patterns of `basis` for a mirror whose modes are the columns of `a`.
    pub(crate) fn new(basis: Basis, a: MatRef<'_, f64>) -> Result<Patterns> {
        let n = a.nrows();
        let (modal, count) = match basis {
            Basis::Modes => {
                let mut p = a.to_owned();
                let mut peaks = Vec::with_capacity(a.ncols());
                for j in 0..a.ncols() {
                    let peak = p.col(j).iter().fold(0.0f64, |m, x| m.max(x.abs()));
                    if !(peak > 0.0 && peak.is_finite()) {
                        return Err(Error::Numerical(format!(
                            "mode {j} of A has no finite non-zero command to poke"
                        )));
                    }
                    p.col_mut(j).iter_mut().for_each(|x| *x /= peak);
                    peaks.push(peak);
                }
                let count = a.ncols();
                (Some((p, peaks)), count)
            }
            Basis::Zonal => (None, n),
            Basis::Hadamard => (None, n.next_power_of_two()),
        };
        Ok(Patterns {
            basis,
            actuators: n,
            modal,
            count,
        })
    }

    /// Number of patterns.
    pub(crate) fn count(&self) -> usize {
        self.count
    }

    /// Pattern k × `scale` into `out` (one entry per actuator).
    pub(crate) fn fill(&self, k: usize, scale: f64, out: &mut [f32]) {
        match (&self.modal, self.basis) {
            (Some((p, _)), _) => {
                for (o, &v) in out.iter_mut().zip(p.col(k).iter()) {
                    *o = (scale * v) as f32;
                }
            }
            (None, Basis::Zonal) => {
                out.fill(0.0);
                out[k] = scale as f32;
            }
            (None, _) => {
                for (i, o) in out.iter_mut().enumerate() {
                    *o = (scale * hadamard(i, k)) as f32;
                }
            }
        }
    }

    /// The actuator responses H_act = R P⁺ (slopes × actuators), for zonal and Hadamard pokes.
    pub(crate) fn actuator_responses(&self, r: MatRef<'_, f64>) -> Option<Mat<f64>> {
        match self.basis {
            Basis::Modes => None,
            Basis::Zonal => Some(r.to_owned()),
            Basis::Hadamard => {
                let n = self.count as f64;
                Some(Mat::from_fn(r.nrows(), self.actuators, |s, i| {
                    (0..self.count)
                        .map(|k| r[(s, k)] * hadamard(i, k))
                        .sum::<f64>()
                        / n
                }))
            }
        }
    }

    /// W = P⁺ A (patterns × modes): H = R W.
    pub(crate) fn mode_weights(&self, a: MatRef<'_, f64>) -> Mat<f64> {
        match (&self.modal, self.basis) {
            (Some((_, peaks)), _) => Mat::from_fn(peaks.len(), peaks.len(), |k, j| {
                if k == j { peaks[j] } else { 0.0 }
            }),
            (None, Basis::Zonal) => a.to_owned(),
            (None, _) => {
                let n = self.count as f64;
                Mat::from_fn(self.count, a.ncols(), |k, j| {
                    (0..self.actuators)
                        .map(|i| hadamard(i, k) * a[(i, j)])
                        .sum::<f64>()
                        / n
                })
            }
        }
    }
}

/// Entry (i, k) of the Sylvester–Hadamard matrix: (−1)^popcount(i & k).
fn hadamard(i: usize, k: usize) -> f64 {
    if (i & k).count_ones().is_multiple_of(2) {
        1.0
    } else {
        -1.0
    }
}

/// Mode j's SNR for responses of amplitude `a`, `frames` frames per sign, per-slope noise
/// `sigma`: ‖H_j‖ a √(2N) / (‖W_j‖ ‖σ‖) (infinite without noise); see the
/// [module documentation](self).
pub(crate) fn mode_snr(
    h: MatRef<'_, f64>,
    w: MatRef<'_, f64>,
    a: f64,
    frames: usize,
    sigma: &[f64],
) -> Vec<f64> {
    let noise = sigma.iter().map(|s| s * s).sum::<f64>().sqrt();
    (0..h.ncols())
        .map(|j| {
            let signal = h.col(j).norm_l2() * a * (2.0 * frames as f64).sqrt();
            signal / (w.col(j).norm_l2() * noise)
        })
        .collect()
}

/// The median of `v` (its upper middle value for an even count; 0 when empty).
fn median(v: &[f64]) -> f64 {
    median_and_max(v).0
}

/// An actuator whose response is below a fraction of the median.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct DeadActuator {
    /// Its index.
    pub actuator: usize,
    /// Its response relative to the median (see [`dead_actuators`]).
    pub relative_response: f64,
}

/// The actuators whose response is below `fraction` of the median. Each actuator's response
/// ‖H_act e_i‖ is taken relative to what the model predicts for it, ‖H A⁺ e_i‖ (the design's
/// modal H and A: the actuator's poke projected on the controlled modes), so that actuators at
/// the pupil's edge, which the pupil only partly sees, are judged against their own model; the
/// ratios are normalised by their median. Actuators the model does not see (predicted response
/// below 1e-3 of the median predicted) are not judged.
pub(crate) fn dead_actuators(
    h_act: MatRef<'_, f64>,
    h_model: MatRef<'_, f64>,
    a: MatRef<'_, f64>,
    fraction: f64,
) -> Result<Vec<DeadActuator>> {
    let a_pinv = crate::modes::left_inverse(a)?;
    let predicted_map = h_model * &a_pinv; // slopes × actuators
    let predicted: Vec<f64> = (0..h_act.ncols())
        .map(|i| predicted_map.col(i).norm_l2())
        .collect();
    let median_predicted = median(&predicted);
    let judged: Vec<usize> = (0..h_act.ncols())
        .filter(|&i| predicted[i] > 1e-3 * median_predicted)
        .collect();
    let ratio: Vec<f64> = judged
        .iter()
        .map(|&i| h_act.col(i).norm_l2() / predicted[i])
        .collect();
    let median_ratio = median(&ratio);
    Ok(judged
        .iter()
        .zip(&ratio)
        .filter(|&(_, r)| *r < fraction * median_ratio)
        .map(|(&i, r)| DeadActuator {
            actuator: i,
            relative_response: r / median_ratio,
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A random-looking H_act (slopes × actuators) and A (actuators × modes).
    fn system(slopes: usize, actuators: usize, modes: usize) -> (Mat<f64>, Mat<f64>) {
        let h = Mat::from_fn(slopes, actuators, |s, i| {
            ((s * 7 + i * 13) as f64 * 0.37).sin()
        });
        let a = Mat::from_fn(actuators, modes, |i, j| {
            ((i * 3 + j * 11) as f64 * 0.71).cos()
        });
        (h, a)
    }

    /// Every basis's patterns, measured exactly (R = H_act P), give back H = H_act A, and the
    /// zonal and Hadamard ones H_act itself.
    #[test]
    fn each_basis_inverts_its_patterns_to_the_interaction_matrix() {
        let (h_act, a) = system(14, 11, 5);
        let want = &h_act * &a;
        for basis in [Basis::Modes, Basis::Zonal, Basis::Hadamard] {
            let p = Patterns::new(basis, a.as_ref()).unwrap();
            let mut cols = Mat::zeros(11, p.count());
            let mut buf = vec![0f32; 11];
            for k in 0..p.count() {
                p.fill(k, 1.0, &mut buf);
                for i in 0..11 {
                    cols[(i, k)] = f64::from(buf[i]);
                }
            }
            if basis == Basis::Hadamard {
                assert_eq!(p.count(), 16);
                assert!(buf.iter().all(|v| v.abs() == 1.0));
            }
            // Patterns within [-1, 1], one entry at ±1 at least.
            assert!(cols.col(0).iter().all(|v| v.abs() <= 1.0 + 1e-6));
            let r = &h_act * &cols;
            let h = &r * p.mode_weights(a.as_ref());
            let err = (&h - &want).norm_l2() / want.norm_l2();
            assert!(err < 1e-6, "{basis:?}: {err}");
            match p.actuator_responses(r.as_ref()) {
                Some(act) => assert!((&act - &h_act).norm_l2() < 1e-6 * h_act.norm_l2()),
                None => assert_eq!(basis, Basis::Modes),
            }
        }
    }

    #[test]
    fn a_silent_actuator_is_found_and_the_others_are_not() {
        let (mut h_act, _) = system(40, 12, 8);
        let a = Mat::from_fn(12, 8, |i, j| {
            if i == j {
                1.0
            } else {
                0.1 * ((i + j) as f64).sin()
            }
        });
        let h_model = &h_act * &a;
        h_act.col_mut(3).fill(0.0);
        h_act.col_mut(7).iter_mut().for_each(|v| *v *= 0.05);
        let dead = dead_actuators(h_act.as_ref(), h_model.as_ref(), a.as_ref(), 0.25).unwrap();
        let found: Vec<usize> = dead.iter().map(|d| d.actuator).collect();
        assert_eq!(found, vec![3, 7]);
        assert!(dead[0].relative_response < 1e-12);
    }

    #[test]
    fn the_snr_scales_with_the_root_of_the_frames() {
        let (h_act, a) = system(20, 6, 3);
        let h = &h_act * &a;
        let p = Patterns::new(Basis::Modes, a.as_ref()).unwrap();
        let w = p.mode_weights(a.as_ref());
        let sigma = vec![1e-3; 20];
        let one = mode_snr(h.as_ref(), w.as_ref(), 1e-7, 1, &sigma);
        let four = mode_snr(h.as_ref(), w.as_ref(), 1e-7, 4, &sigma);
        assert!((four[0] / one[0] - 2.0).abs() < 1e-12);
        assert!(mode_snr(h.as_ref(), w.as_ref(), 1e-7, 1, &[0.0; 20])[0].is_infinite());
        assert!(
            Basis::parse("fourier", "--basis")
                .unwrap_err()
                .to_string()
                .contains("modes, zonal or hadamard")
        );
    }
}
