//! The small linear-algebra helpers that several stages share (one of each).

use faer::linalg::matmul::matmul;
use faer::{Accum, ColMut, ColRef, MatRef, Par};

use crate::{Error, Result};

/// The parallelism for a dense product or decomposition of `work` multiply-adds: the caller's
/// ([`crate::set_threads`]) above `threshold`, one thread below it (where waking threads costs
/// more than it saves).
pub fn par_above(work: f64, threshold: f64) -> Par {
    if work > threshold {
        faer::get_global_parallelism()
    } else {
        Par::Seq
    }
}

/// y = β y + α M x (β = 0 replaces y), allocation-free, on the caller's thread.
pub fn mat_vec(y: &mut [f64], m: MatRef<'_, f64>, x: &[f64], alpha: f64, accumulate: bool) {
    matmul(
        ColMut::from_slice_mut(y).as_mat_mut(),
        if accumulate {
            Accum::Add
        } else {
            Accum::Replace
        },
        m,
        ColRef::from_slice(x).as_mat(),
        alpha,
        Par::Seq,
    );
}

/// The regular grid that points lie on along one coordinate: its spacing (the smallest gap
/// between distinct values; 1 when all are equal), its origin and each point's index. A
/// non-finite coordinate, or a point off the grid, is an error naming `name` (and the point).
pub fn grid_indices(
    points: &[(f64, f64)],
    coord: impl Fn(&(f64, f64)) -> f64,
    name: &str,
) -> Result<(f64, f64, Vec<usize>)> {
    let mut v: Vec<f64> = points.iter().map(&coord).collect();
    if v.is_empty() || v.iter().any(|x| !x.is_finite()) {
        return Err(Error::invalid(
            name,
            "empty or non-finite coordinates",
            "must be finite",
        ));
    }
    v.sort_by(f64::total_cmp);
    let (lo, hi) = (v[0], v[v.len() - 1]);
    let tol = 1e-9 * (hi - lo).max(f64::MIN_POSITIVE);
    let step = v
        .windows(2)
        .map(|p| p[1] - p[0])
        .filter(|d| *d > tol)
        .fold(f64::INFINITY, f64::min);
    let step = if step.is_finite() { step } else { 1.0 };
    let idx = points
        .iter()
        .map(|p| {
            let f = (coord(p) - lo) / step;
            if (f - f.round()).abs() > 1e-6 {
                Err(Error::invalid(
                    name,
                    format!("({}, {})", p.0, p.1),
                    format!("must lie on a regular grid (spacing {step} m)"),
                ))
            } else {
                Ok(f.round() as usize)
            }
        })
        .collect::<Result<Vec<_>>>()?;
    Ok((step, lo, idx))
}
