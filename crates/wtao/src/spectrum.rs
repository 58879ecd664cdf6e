//! Welch power and cross spectra (Hann window, half-overlapping segments, mean removed per
//! segment; one-sided, without the zero frequency): one estimator for the simulation's
//! shared-mode PSDs, the display's and `wtao identify`'s cross-spectra.

use faer::c64;
use rustfft::FftPlanner;
use rustfft::num_complex::Complex64;

/// Welch segment length for `n` samples: the largest power of two with at least 8 half-overlapping
/// segments, at most 1024 and at least 16 (or `n` itself when shorter).
pub(crate) fn segment(n: usize) -> usize {
    let mut l = 16usize;
    while l * 2 <= 1024 && l * 2 * 9 / 2 <= n {
        l *= 2;
    }
    l.min(n.max(2))
}

/// The frequencies of [`welch_sum`] for `n` samples: k·rate/L for k = 1 … L/2.
pub(crate) fn welch_frequencies(n: usize, rate: f64) -> Vec<f64> {
    Welch::new(n).freqs(rate)
}

/// One-sided Welch PSD summed over the series (each the mean over its segments); units of the
/// series² per Hz. Zeros when the series are shorter than a segment.
pub(crate) fn welch_sum(series: &[Vec<f64>], rate: f64) -> Vec<f64> {
    let n = series.first().map_or(0, Vec::len);
    let w = Welch::new(n);
    let mut acc = vec![c64::new(0.0, 0.0); w.l / 2];
    for x in series {
        let s = w.segments(x);
        w.accumulate(&s, &s, rate, &mut acc);
    }
    acc.into_iter().map(|v| v.re).collect()
}

/// Welch (cross-)spectra: Hann window, half-overlapping segments, mean removed per segment;
/// one-sided, frequencies k·rate/L for k = 1 … L/2.
pub(crate) struct Welch {
    /// Segment length.
    pub l: usize,
    window: Vec<f64>,
    power: f64,
    fft: std::sync::Arc<dyn rustfft::Fft<f64>>,
}

impl Welch {
    /// The estimator for series of `n` samples (segments of [`segment`]`(n)`).
    pub fn new(n: usize) -> Welch {
        let l = segment(n);
        let window: Vec<f64> = (0..l)
            .map(|i| 0.5 - 0.5 * (2.0 * std::f64::consts::PI * i as f64 / l as f64).cos())
            .collect();
        let power = window.iter().map(|w| w * w).sum();
        Welch {
            l,
            window,
            power,
            fft: FftPlanner::new().plan_fft_forward(l),
        }
    }

    /// The frequencies, Hz, at sampling rate `rate`.
    pub fn freqs(&self, rate: f64) -> Vec<f64> {
        (1..=self.l / 2)
            .map(|k| k as f64 * rate / self.l as f64)
            .collect()
    }

    /// The segments' spectra (bins 1 … L/2) of `x`.
    pub fn segments(&self, x: &[f64]) -> Vec<Vec<Complex64>> {
        let l = self.l;
        let mut out = vec![];
        let mut start = 0;
        while start + l <= x.len() {
            let seg = &x[start..start + l];
            let mean = seg.iter().sum::<f64>() / l as f64;
            let mut buf: Vec<Complex64> = seg
                .iter()
                .zip(&self.window)
                .map(|(&v, &w)| Complex64::new((v - mean) * w, 0.0))
                .collect();
            self.fft.process(&mut buf);
            out.push(buf[1..=l / 2].to_vec());
            start += l / 2;
        }
        out
    }

    /// One-sided cross-spectrum density S_ab (conj(A) B) summed into `acc`, from segment spectra.
    pub fn accumulate(
        &self,
        a: &[Vec<Complex64>],
        b: &[Vec<Complex64>],
        rate: f64,
        acc: &mut [c64],
    ) {
        let scale = 1.0 / (rate * self.power * a.len().max(1) as f64);
        let half = self.l / 2;
        for (sa, sb) in a.iter().zip(b) {
            for (k, x) in acc.iter_mut().enumerate() {
                let two = if k + 1 == half { 1.0 } else { 2.0 };
                let v = sa[k].conj() * sb[k] * (two * scale);
                *x += c64::new(v.re, v.im);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn welch_psd_integrates_to_the_variance_and_finds_a_sinusoid() {
        // A sinusoid of amplitude a at 50 Hz sampled at 1 kHz: variance a²/2, peak at 50 Hz.
        let rate = 1000.0;
        let a = 3.0;
        let x: Vec<f64> = (0..8192)
            .map(|k| a * (2.0 * std::f64::consts::PI * 50.0 * k as f64 / rate).sin())
            .collect();
        let f = welch_frequencies(x.len(), rate);
        let p = welch_sum(std::slice::from_ref(&x), rate);
        let df = f[1] - f[0];
        let total: f64 = p.iter().sum::<f64>() * df;
        assert!((total / (a * a / 2.0) - 1.0).abs() < 0.02, "∫PSD = {total}");
        let imax = (0..p.len()).max_by(|&i, &j| p[i].total_cmp(&p[j])).unwrap();
        assert!((f[imax] - 50.0).abs() <= df, "peak at {} Hz", f[imax]);
    }
}
