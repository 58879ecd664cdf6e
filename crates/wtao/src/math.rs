//! The small linear-algebra helpers that several stages share (one of each).

use faer::linalg::matmul::matmul;
use faer::{Accum, ColMut, ColRef, MatRef, Par};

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
