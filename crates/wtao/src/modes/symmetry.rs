//! Natural modes by the mirror symmetries of the pupil and the mirror.
//!
//! When the pupil (points and weights, spiders included) and the influence functions are
//! symmetric under the reflection x → −x (or y → −y) about the pupil centre, the reflection
//! permutes the lit actuators, `σ`, and `M = Rᵀ W R` is invariant under it:
//! `M[σi, σj] = M[i, j]`. The reflections found generate a group of order 2 or 4 whose characters
//! (even or odd under each reflection) split actuator space into orthogonal classes that `M` maps
//! into themselves. In the symmetry-adapted basis, one vector `Σ_g χ(g) e_g(i)` (normalised) per
//! orbit `{g(i)}` and class, `M` is block diagonal: with both reflections, four blocks of about
//! n/4, a sixteenth of the dense eigendecomposition's work. An orbit smaller than the group (an
//! actuator on an axis) has no vector in the classes odd under its stabiliser, so the classes'
//! dimensions still add up to n.
//!
//! The symmetry is found from the data, never assumed: each lit actuator's centroid on the pupil
//! (`Σ w r² x / Σ w r²`) is reflected and matched to the nearest centroid, and the candidate
//! permutation is kept only if it is an involution other than the identity and `M` is invariant
//! under it to [`INVARIANCE`] of its largest diagonal entry (two reflections must also commute).
//! Otherwise that reflection is not used; with neither, [`detect`] gives `None` and the caller
//! takes the dense path.

use super::{Influence, eigen_descending, largest_entry_positive};
use crate::Result;
use faer::{Mat, MatRef};
use std::collections::HashMap;

/// `M[σi, σj]` must equal `M[i, j]` to this fraction of `M`'s largest diagonal entry.
pub(super) const INVARIANCE: f64 = 1e-12;
/// Two centroids closer than this fraction of the pupil's half-width are the same place.
const SAME_PLACE: f64 = 1e-6;

/// The reflections of the lit actuators (as permutations of indices into the lit list) that
/// leave `M` invariant: one or two commuting involutions.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Reflections(Vec<Vec<usize>>);

/// The reflections x → −x and y → −y of the lit actuators `lit` that leave `m` (the full
/// actuators × actuators `Rᵀ W R`) invariant, or `None` when neither does (or `r` is not sparse,
/// or `points` do not match it). `w` are the pupil weights, `points` the pupil points (x, y)
/// relative to the pupil centre.
pub(super) fn detect(
    r: &impl Influence,
    w: &[f64],
    points: &[(f64, f64)],
    m: MatRef<'_, f64>,
    lit: &[usize],
) -> Option<Reflections> {
    if points.len() != r.n_points() || w.len() != r.n_points() || lit.len() < 2 {
        return None;
    }
    let rs = r.to_sparse()?;
    let mut centroids = Vec::with_capacity(lit.len());
    for &j in lit {
        let (mut s, mut sx, mut sy) = (0.0, 0.0, 0.0);
        for (p, &v) in rs.row_idx_of_col(j).zip(rs.val_of_col(j)) {
            let e = w[p] * v * v;
            s += e;
            sx += e * points[p].0;
            sy += e * points[p].1;
        }
        if s.is_nan() || s <= 0.0 {
            return None;
        }
        centroids.push((sx / s, sy / s));
    }
    let half_width = points
        .iter()
        .fold(0.0f64, |a, &(x, y)| a.max(x.abs()).max(y.abs()));
    let tol = SAME_PLACE * half_width;
    if !(tol > 0.0 && tol.is_finite()) {
        return None;
    }
    // Centroids by cell of side `tol`: a match lies in the target's cell or a neighbour.
    let cell = |(x, y): (f64, f64)| ((x / tol).floor() as i64, (y / tol).floor() as i64);
    let mut cells: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
    for (a, &c) in centroids.iter().enumerate() {
        cells.entry(cell(c)).or_default().push(a);
    }
    let nearest = |t: (f64, f64)| -> Option<usize> {
        let (cx, cy) = cell(t);
        let mut best: Option<(f64, usize)> = None;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for &b in cells.get(&(cx + dx, cy + dy)).into_iter().flatten() {
                    let d = (centroids[b].0 - t.0).hypot(centroids[b].1 - t.1);
                    if d <= tol && best.is_none_or(|(bd, _)| d < bd) {
                        best = Some((d, b));
                    }
                }
            }
        }
        best.map(|(_, b)| b)
    };
    let reflection = |flip: fn((f64, f64)) -> (f64, f64)| -> Option<Vec<usize>> {
        let s: Vec<usize> = centroids
            .iter()
            .map(|&c| nearest(flip(c)))
            .collect::<Option<_>>()?;
        let involution = (0..s.len()).all(|a| s[s[a]] == a);
        let identity = (0..s.len()).all(|a| s[a] == a);
        (involution && !identity && invariant(m, lit, &s)).then_some(s)
    };
    let sx = reflection(|(x, y)| (-x, y));
    let sy = reflection(|(x, y)| (x, -y));
    let found = match (sx, sy) {
        (Some(a), Some(b)) if (0..a.len()).all(|i| a[b[i]] == b[a[i]]) => vec![a, b],
        (Some(a), _) => vec![a],
        (None, Some(b)) => vec![b],
        (None, None) => return None,
    };
    Some(Reflections(found))
}

/// Whether `M[σa, σb] = M[a, b]` over the lit actuators (indices into `lit`), to [`INVARIANCE`].
fn invariant(m: MatRef<'_, f64>, lit: &[usize], s: &[usize]) -> bool {
    let scale = lit.iter().map(|&i| m[(i, i)]).fold(0.0, f64::max);
    let tol = INVARIANCE * scale;
    (0..lit.len()).all(|b| {
        let (col, col_s) = (m.col(lit[b]), m.col(lit[s[b]]));
        (b..lit.len()).all(|a| (col_s[lit[s[a]]] - col[lit[a]]).abs() <= tol)
    })
}

/// One symmetry class's basis: per orbit, the representative (the orbit's smallest index) and
/// the unit vector's entries (index into `lit`, value), the representative's first.
type ClassBasis = Vec<(usize, Vec<(usize, f64)>)>;

impl Reflections {
    /// The group the reflections generate: each element's character mask (bit k set when
    /// reflection k is a factor) and its permutation.
    fn group(&self) -> Vec<(usize, Vec<usize>)> {
        let n = self.0[0].len();
        let mut g = vec![(0, (0..n).collect::<Vec<_>>())];
        for (k, s) in self.0.iter().enumerate() {
            let next: Vec<_> = g
                .iter()
                .map(|(mask, p)| (mask | 1 << k, p.iter().map(|&i| s[i]).collect()))
                .collect();
            g.extend(next);
        }
        g
    }

    /// The symmetry-adapted basis, one [`ClassBasis`] per class (bit k of the class index set:
    /// odd under reflection k).
    fn classes(&self) -> Vec<ClassBasis> {
        let group = self.group();
        let n = group[0].1.len();
        (0..group.len())
            .map(|class| {
                let mut basis = ClassBasis::new();
                for a in 0..n {
                    if group.iter().any(|(_, p)| p[a] < a) {
                        continue; // not the orbit's representative
                    }
                    let mut v: Vec<(usize, f64)> = Vec::with_capacity(group.len());
                    for (mask, p) in &group {
                        let chi = if (mask & class).count_ones() % 2 == 0 {
                            1.0
                        } else {
                            -1.0
                        };
                        match v.iter_mut().find(|(i, _)| *i == p[a]) {
                            Some(e) => e.1 += chi,
                            None => v.push((p[a], chi)),
                        }
                    }
                    // Integer sums: an odd character on the stabiliser cancels exactly.
                    v.retain(|&(_, c)| c != 0.0);
                    if v.is_empty() {
                        continue;
                    }
                    let norm = v.iter().map(|&(_, c)| c * c).sum::<f64>().sqrt();
                    v.iter_mut().for_each(|e| e.1 /= norm);
                    basis.push((a, v));
                }
                basis
            })
            .collect()
    }

    /// The eigenpairs of `m` restricted to the lit actuators `lit`, as the dense
    /// `eigen_descending` of that restriction gives them (eigenvalues decreasing, each vector's
    /// largest-magnitude entry positive), from one eigendecomposition per symmetry class.
    /// Inside a degenerate eigenspace the vectors may differ from the dense solver's.
    pub(super) fn eigen_descending(
        &self,
        m: MatRef<'_, f64>,
        lit: &[usize],
    ) -> Result<(Vec<f64>, Mat<f64>)> {
        let classes = self.classes();
        let solve = |basis: &ClassBasis| -> Result<(Vec<f64>, Mat<f64>)> {
            // M maps the class into itself and the basis vectors have disjoint supports, so
            // (M v_j)[rep_i] = B_ij v_i[rep_i]: the block from ≤ |group| columns of M per j.
            let block = Mat::from_fn(basis.len(), basis.len(), |i, j| {
                let (rep, ref vi) = basis[i];
                let mv: f64 = basis[j]
                    .1
                    .iter()
                    .map(|&(q, c)| c * m[(lit[rep], lit[q])])
                    .sum();
                mv / vi[0].1
            });
            eigen_descending(block.as_ref())
        };
        let blocks: Vec<(Vec<f64>, Mat<f64>)> = classes.iter().map(solve).collect::<Result<_>>()?;
        let mut order: Vec<(f64, usize, usize)> = blocks
            .iter()
            .enumerate()
            .flat_map(|(c, (vals, _))| vals.iter().enumerate().map(move |(k, &l)| (l, c, k)))
            .collect();
        order.sort_by(|a, b| b.0.total_cmp(&a.0));
        let n = lit.len();
        let mut vecs = Mat::<f64>::zeros(n, n);
        for (col, &(_, c, k)) in order.iter().enumerate() {
            let y = blocks[c].1.col(k);
            for (i, (_, v)) in classes[c].iter().enumerate() {
                for &(q, coef) in v {
                    vecs[(q, col)] = coef * y[i];
                }
            }
        }
        largest_entry_positive(&mut vecs);
        Ok((order.iter().map(|o| o.0).collect(), vecs))
    }
}

#[cfg(test)]
mod tests {
    use super::super::normalised_weights;
    use super::*;
    use crate::optics::mirror::{self, DEFAULT_CUTOFF, Layout, Mirror, Stroke};
    use crate::optics::pupil::{Pupil, Spiders};
    use faer::sparse::{SparseColMat, Triplet};

    /// A `grid`² pupil 4 m across, obstruction 0.2, with `spiders` (width 0.15 m) at `angle_deg`.
    fn pupil(grid: usize, spiders: usize, angle_deg: f64) -> Pupil {
        let s = Spiders {
            count: spiders,
            width: 0.15,
            angle: angle_deg.to_radians(),
        };
        Pupil::new(grid, 4.0, 0.2, (spiders > 0).then_some(s)).unwrap()
    }

    /// A square mirror of `n` × `n` Gaussian actuators (coupling 0.3) at pitch 4 m / (n − 1).
    fn mirror(p: &Pupil, n: usize) -> SparseColMat<usize, f64> {
        let shape = mirror::Influence::Gaussian {
            coupling: 0.3,
            cutoff: DEFAULT_CUTOFF,
        };
        let pitch = 4.0 / (n as f64 - 1.0);
        let m = Mirror::new(
            p,
            &Layout::Square { n },
            pitch,
            shape,
            &Stroke::Uniform(1e-6),
        );
        m.unwrap().opd_influence().clone()
    }

    /// Gaussian influences (coupling 0.3 at `pitch`) of actuators at `centres` on `points`.
    fn shifted(
        points: &[(f64, f64)],
        centres: &[(f64, f64)],
        pitch: f64,
    ) -> SparseColMat<usize, f64> {
        let mut t = Vec::new();
        for (j, &(ax, ay)) in centres.iter().enumerate() {
            for (i, &(x, y)) in points.iter().enumerate() {
                let v = 2.0
                    * (0.3f64.ln() * ((x - ax).powi(2) + (y - ay).powi(2)) / pitch.powi(2)).exp();
                if v > 2e-4 {
                    t.push(Triplet::new(i, j, v));
                }
            }
        }
        SparseColMat::try_new_from_triplets(points.len(), centres.len(), &t).unwrap()
    }

    fn points(p: &Pupil) -> Vec<(f64, f64)> {
        p.positions().iter().map(|q| (q[0], q[1])).collect()
    }

    /// `(M, lit, the reflections found)` for influence `r` on pupil `p`.
    fn setup(
        p: &Pupil,
        r: &SparseColMat<usize, f64>,
    ) -> (Mat<f64>, Vec<usize>, Option<Reflections>) {
        let w = normalised_weights(p.weights(), p.n_valid()).unwrap();
        let m = r.as_ref().weighted_gram(&w);
        let lit: Vec<usize> = (0..m.nrows()).filter(|&i| m[(i, i)] > 0.0).collect();
        let found = detect(&r.as_ref(), &w, &points(p), m.as_ref(), &lit);
        (m, lit, found)
    }

    /// The block eigenpairs against the dense ones of the lit restriction of `m`: eigenvalues
    /// to 1e-10 of the largest; every pair an eigenpair of `M` to 1e-12; the vectors
    /// orthonormal; the projector onto each well-separated eigenspace (degenerate ones as one)
    /// equal to 1e-8 (one of them degenerate when `degenerate_too`); each vector's largest entry
    /// positive.
    fn assert_same_eigenpairs(
        m: &Mat<f64>,
        lit: &[usize],
        refl: &Reflections,
        degenerate_too: bool,
    ) {
        let n = lit.len();
        let m_lit = Mat::from_fn(n, n, |i, j| m[(lit[i], lit[j])]);
        let (dv, dvec) = super::super::eigen_descending(m_lit.as_ref()).unwrap();
        let (bv, bvec) = refl.eigen_descending(m.as_ref(), lit).unwrap();
        let top = dv[0];
        for k in 0..n {
            assert!(
                (dv[k] - bv[k]).abs() <= 1e-10 * top,
                "eigenvalue {k}: {} vs {}",
                dv[k],
                bv[k]
            );
        }
        let resid = &m_lit * &bvec
            - &bvec * faer::Mat::from_fn(n, n, |i, j| if i == j { bv[i] } else { 0.0 });
        assert!(
            resid.norm_max() <= 1e-12 * top,
            "M V - V Λ: {:e}",
            resid.norm_max()
        );
        let gram = bvec.transpose() * &bvec - Mat::<f64>::identity(n, n);
        assert!(gram.norm_max() < 1e-12, "Vᵀ V - I: {:e}", gram.norm_max());
        for k in 0..n {
            let col = bvec.col(k);
            let big = (0..n).fold(0, |b, i| if col[i].abs() > col[b].abs() { i } else { b });
            assert!(col[big] > 0.0, "vector {k}'s sign");
        }
        // Clusters of eigenvalues closer than 1e-8 λ₁ are one (degenerate) eigenspace; compared
        // where it stands 1e-6 λ₁ clear of its neighbours and above the numerically null ones.
        let (mut start, mut compared, mut degenerate) = (0, 0, 0);
        while start < n {
            let mut end = start + 1;
            while end < n && dv[end - 1] - dv[end] < 1e-8 * top {
                end += 1;
            }
            let clear = (start == 0 || dv[start - 1] - dv[start] > 1e-6 * top)
                && (end == n || dv[end - 1] - dv[end] > 1e-6 * top);
            if clear && dv[end - 1] > 1e-8 * top {
                let pd =
                    dvec.subcols(start, end - start) * dvec.subcols(start, end - start).transpose();
                let pb =
                    bvec.subcols(start, end - start) * bvec.subcols(start, end - start).transpose();
                let e = (&pd - &pb).norm_max();
                assert!(
                    e < 1e-8,
                    "eigenspace {start}..{end}: projectors differ by {e:e}"
                );
                compared += 1;
                degenerate += usize::from(end - start > 1);
            }
            start = end;
        }
        assert!(
            compared > n / 2,
            "only {compared} of {n} eigenspaces compared"
        );
        assert!(
            !degenerate_too || degenerate > 0,
            "no degenerate eigenspace (tip/tilt) compared"
        );
    }

    #[test]
    fn blocks_give_the_dense_eigenpairs_on_a_symmetric_pupil_with_spiders() {
        // Odd grid: the centre actuator is its own image (orbit 1), the axes' actuators orbits of
        // 2; even grid: orbits of 4 only. Four spiders on the axes, six at 0°: both symmetric.
        for (n, spiders) in [(9, 4), (8, 6), (9, 6)] {
            let p = pupil(40, spiders, 0.0);
            let r = mirror(&p, n);
            let (m, lit, found) = setup(&p, &r);
            let refl = found
                .unwrap_or_else(|| panic!("{n}² actuators, {spiders} spiders: no symmetry found"));
            assert_eq!(
                refl.0.len(),
                2,
                "{n}² actuators, {spiders} spiders: both reflections"
            );
            let dims: Vec<usize> = refl.classes().iter().map(Vec::len).collect();
            assert_eq!(dims.iter().sum::<usize>(), lit.len());
            assert!(
                dims.iter().all(|&d| d > 0 && d < lit.len() / 2),
                "class sizes {dims:?}"
            );
            // Four vanes on the axes keep the square's 90° symmetry: tip and tilt degenerate.
            assert_same_eigenpairs(&m, &lit, &refl, spiders == 4);
        }
    }

    #[test]
    fn one_reflection_is_used_when_only_one_holds() {
        // Three vanes at 90°, 210°, 330°: symmetric under x → −x only.
        let p = pupil(40, 3, 90.0);
        let r = mirror(&p, 9);
        let (m, lit, found) = setup(&p, &r);
        let refl = found.expect("the x reflection");
        assert_eq!(refl.0.len(), 1);
        let s = &refl.0[0];
        // The x reflection: actuator (i, j) of the 9 × 9 lattice goes to (8 − i, j).
        for (a, &j) in lit.iter().enumerate() {
            assert_eq!(lit[s[a]], (j / 9) * 9 + 8 - j % 9);
        }
        assert_same_eigenpairs(&m, &lit, &refl, false);
        // An actuator grid shifted along x on a symmetric pupil: only y → −y remains.
        let p = pupil(40, 4, 0.0);
        let pitch = 0.5;
        let grid = |dx: f64, dy: f64| -> Vec<(f64, f64)> {
            (0..81)
                .map(|k| {
                    (
                        (k % 9) as f64 * pitch - 2.0 + dx,
                        (k / 9) as f64 * pitch - 2.0 + dy,
                    )
                })
                .collect()
        };
        let r = shifted(&points(&p), &grid(0.1, 0.0), pitch);
        let (m, lit, found) = setup(&p, &r);
        let refl = found.expect("the y reflection");
        assert_eq!(refl.0.len(), 1);
        assert_same_eigenpairs(&m, &lit, &refl, false);
        // Shifted along both: nothing.
        let r = shifted(&points(&p), &grid(0.1, 0.07), pitch);
        assert!(
            setup(&p, &r).2.is_none(),
            "a grid shifted along x and y has no symmetry"
        );
    }

    #[test]
    fn asymmetric_pupils_fall_back_to_the_dense_path() {
        // Spiders at an odd angle: neither reflection maps the pupil onto itself.
        let p = pupil(40, 4, 10.0);
        let r = mirror(&p, 9);
        assert!(setup(&p, &r).2.is_none(), "spiders at 10°");
        // A single vane along +x: symmetric under y → −y only, found as such.
        let p = pupil(40, 1, 0.0);
        let (_, _, found) = setup(&p, &mirror(&p, 9));
        assert_eq!(found.map(|f| f.0.len()), Some(1));
        // Weights perturbed at one point (a dust speck): M is no longer invariant, nothing found.
        let p = pupil(40, 4, 0.0);
        let r = mirror(&p, 9);
        let mut w = normalised_weights(p.weights(), p.n_valid()).unwrap();
        let k = p.n_valid() / 3;
        w[k] *= 1.0 + 1e-6;
        let m = r.as_ref().weighted_gram(&w);
        let lit: Vec<usize> = (0..m.nrows()).filter(|&i| m[(i, i)] > 0.0).collect();
        assert!(
            detect(&r.as_ref(), &w, &points(&p), m.as_ref(), &lit).is_none(),
            "dust speck"
        );
        // And the public entry point then equals the dense one exactly.
        let wp = p.weights().to_vec();
        let mut speck = wp.clone();
        speck[k] *= 1.0 + 1e-6;
        let dense = super::super::natural_modes(&r.as_ref(), &speck, super::super::Truncation::All)
            .unwrap();
        let sym = super::super::natural_modes_symmetric(
            &r.as_ref(),
            &speck,
            &points(&p),
            super::super::Truncation::All,
        )
        .unwrap();
        assert_eq!(dense.values(), sym.values());
        assert_eq!(dense.a(), sym.a());
    }

    /// The public entry point on a symmetric system: the same spectrum and, mode by mode over the
    /// well-separated eigenvalues, the same modes (up to degenerate rotations) as the dense path.
    #[test]
    fn natural_modes_symmetric_equals_natural_modes() {
        let p = pupil(40, 6, 0.0);
        let r = mirror(&p, 9);
        let t = super::super::Truncation::All;
        let dense = super::super::natural_modes(&r.as_ref(), p.weights(), t).unwrap();
        let sym = super::super::natural_modes_symmetric(&r.as_ref(), p.weights(), &points(&p), t)
            .unwrap();
        assert_eq!(dense.n_modes(), sym.n_modes());
        let top = dense.values()[0];
        for (a, b) in dense.values().iter().zip(sym.values()) {
            assert!((a - b).abs() <= 1e-10 * top);
        }
        // Piston (mode 0) is non-degenerate: the same commands to rounding.
        let d = (dense.a().col(0) - sym.a().col(0)).norm_max();
        assert!(
            d <= 1e-9 * dense.a().col(0).norm_max(),
            "piston commands differ by {d:e}"
        );
    }
}
