//! The small linear-algebra helpers that several stages share (one of each).

use faer::linalg::matmul::matmul;
use faer::{Accum, ColMut, ColRef, MatRef, Par};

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
