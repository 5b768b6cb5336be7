//! The small dense products of the filter step, as index loops over column-major storage.
//!
//! Written over nalgebra's dimension types: at compile-time sizes (`Const`) the loops unroll and,
//! in the pass's AVX2 variant ([`crate::pass`]), vectorise with each multiply-add fused; at
//! run-time sizes (`Dyn`) the same loops run over heap matrices, in the same order. nalgebra's
//! generic product is an out-of-line call the fit's pass spent a quarter of its instructions in.

use nalgebra::allocator::Allocator;
use nalgebra::{DefaultAllocator, Dim, OMatrix, OVector, U1};

/// A · B, always inlined. Column j is a₀ b₀ⱼ + a₁ b₁ⱼ + … summed over the inner index in order,
/// as in nalgebra's product for small matrices; with `FMA` each step is one fused multiply-add
/// (one rounding instead of two), without it the operations and results are nalgebra's (below
/// its large-matrix threshold), bit for bit.
#[inline(always)]
pub fn mul<const FMA: bool, R1: Dim, C1: Dim, C2: Dim>(
    a: &OMatrix<f64, R1, C1>,
    b: &OMatrix<f64, C1, C2>,
) -> OMatrix<f64, R1, C2>
where
    DefaultAllocator: Allocator<R1, C1> + Allocator<C1, C2> + Allocator<R1, C2>,
{
    let (rows, inner) = a.shape_generic();
    let mut out = OMatrix::<f64, R1, C2>::zeros_generic(rows, b.shape_generic().1);
    let (rows, inner) = (rows.value(), inner.value());
    if rows == 0 || inner == 0 {
        return out;
    }
    // Column-major: a's column k is a[k·rows..(k+1)·rows], b's column j is b[j·inner..].
    let (a, b) = (a.as_slice(), b.as_slice());
    for (out_j, b_j) in out
        .as_mut_slice()
        .chunks_exact_mut(rows)
        .zip(b.chunks_exact(inner))
    {
        let mut columns = a.chunks_exact(rows).zip(b_j);
        if let Some((a_0, b_0j)) = columns.next() {
            for (o, a_i0) in out_j.iter_mut().zip(a_0) {
                *o = a_i0 * b_0j;
            }
        }
        for (a_k, b_kj) in columns {
            for (o, a_ik) in out_j.iter_mut().zip(a_k) {
                *o = if FMA {
                    a_ik.mul_add(*b_kj, *o)
                } else {
                    *o + a_ik * b_kj
                };
            }
        }
    }
    out
}

/// The Cholesky factor of a symmetric S, always inlined: L in the lower triangle (the upper
/// keeps S's entries, which nothing reads), `None` where a pivot is not positive. The same
/// operations in the same order as nalgebra's `Cholesky::new` (column j less each earlier
/// column k times L(j, k), then divided by √pivot), so the same bits; nalgebra's is an
/// out-of-line call the pass's AVX2 variant cannot inline.
#[inline(always)]
pub fn cholesky<R: Dim>(mut s: OMatrix<f64, R, R>) -> Option<OMatrix<f64, R, R>>
where
    DefaultAllocator: Allocator<R, R>,
{
    let n = s.nrows();
    for j in 0..n {
        for k in 0..j {
            let factor = -s[(j, k)];
            for i in j..n {
                // nalgebra's axpy: (a x) c + b y with c = b = 1, i.e. y + a x rounded twice.
                s[(i, j)] += factor * s[(i, k)];
            }
        }
        let pivot = s[(j, j)];
        // NaN fails `>` too, as it fails nalgebra's `try_sqrt`.
        if !(pivot > 0.0) {
            return None;
        }
        let d = pivot.sqrt();
        s[(j, j)] = d;
        for i in j + 1..n {
            s[(i, j)] /= d;
        }
    }
    Some(s)
}

/// S⁻¹ = L⁻ᵀ L⁻¹ from the Cholesky factor L of S (its lower triangle; the upper is not read),
/// inlined: W = L⁻¹ by forward substitution with R reciprocals, then Wᵀ W. nalgebra's
/// `Cholesky::inverse` solves against the identity out of line, with a division per entry; in
/// the daemon under load it took 6 % of the cycles.
#[inline(always)]
pub fn spd_inverse<R: Dim>(l: &OMatrix<f64, R, R>) -> OMatrix<f64, R, R>
where
    DefaultAllocator: Allocator<R, R> + Allocator<R>,
{
    let dim = l.shape_generic().0;
    let n = dim.value();
    let recip = OVector::<f64, R>::from_fn_generic(dim, U1, |i, _| 1.0 / l[(i, i)]);
    let mut w = OMatrix::<f64, R, R>::zeros_generic(dim, dim);
    for j in 0..n {
        w[(j, j)] = recip[j];
        for i in j + 1..n {
            let mut acc = 0.0;
            for k in j..i {
                acc += l[(i, k)] * w[(k, j)];
            }
            w[(i, j)] = -acc * recip[i];
        }
    }
    let mut out = OMatrix::<f64, R, R>::zeros_generic(dim, dim);
    for a in 0..n {
        for b in 0..=a {
            let mut acc = 0.0;
            for k in a..n {
                acc += w[(k, a)] * w[(k, b)];
            }
            out[(a, b)] = acc;
            out[(b, a)] = acc;
        }
    }
    out
}

/// Joseph-form update P⁺ = (I − KC) P (I − KC)ᵀ + K R Kᵀ, factored: with A P = P − K (P Cᵀ)ᵀ
/// it is A P + (K R − A P Cᵀ) Kᵀ — the same expression for any gain K (nothing assumes K
/// optimal), in N × R × N products instead of N × N × N ones. `pct` = P Cᵀ, `ct` = Cᵀ; the
/// result is symmetric up to rounding.
#[inline(always)]
pub fn joseph<const FMA: bool, N: Dim, R: Dim>(
    p: &OMatrix<f64, N, N>,
    pct: &OMatrix<f64, N, R>,
    ct: &OMatrix<f64, N, R>,
    noise: &OMatrix<f64, R, R>,
    gain: &OMatrix<f64, N, R>,
) -> OMatrix<f64, N, N>
where
    DefaultAllocator: Allocator<N, N> + Allocator<N, R> + Allocator<R, N> + Allocator<R, R>,
{
    let ap = p - mul::<FMA, _, _, _>(gain, &pct.transpose());
    let right = mul::<FMA, _, _, _>(gain, noise) - mul::<FMA, _, _, _>(&ap, ct);
    ap + mul::<FMA, _, _, _>(&right, &gain.transpose())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, Dyn, SMatrix};

    /// S S⁻¹ = I for symmetric positive definite S of the kernel's output sizes, and the same
    /// inverse as nalgebra's; the heap instantiation gives the same bits.
    fn check<const R: usize>(s: SMatrix<f64, R, R>) {
        let inv = spd_inverse(s.cholesky().unwrap().l_dirty());
        let eye = s * inv;
        assert!(
            (eye - SMatrix::<f64, R, R>::identity()).amax() < 1e-12,
            "S S⁻¹ = {eye}"
        );
        assert_eq!(inv, inv.transpose());
        let reference = s.try_inverse().unwrap();
        assert!((inv - reference).amax() <= 1e-12 * reference.amax());
        let heap = DMatrix::from_column_slice(R, R, s.as_slice());
        let heap_inv: OMatrix<f64, Dyn, Dyn> = spd_inverse(heap.cholesky().unwrap().l_dirty());
        assert_eq!(heap_inv.as_slice(), inv.as_slice());
    }

    #[test]
    fn products_are_nalgebras_and_fused_ones_round_once() {
        let a = SMatrix::<f64, 4, 3>::from_fn(|i, j| ((i * 3 + j) as f64 * 0.37).sin());
        let b = SMatrix::<f64, 3, 2>::from_fn(|i, j| ((i * 2 + j) as f64 * 0.91).cos());
        assert_eq!(mul::<false, _, _, _>(&a, &b), a * b);
        let fused = mul::<true, _, _, _>(&a, &b);
        assert!((fused - a * b).amax() <= 1e-15);
        // The heap instantiation: the same loops, the same bits.
        let (ha, hb) = (
            DMatrix::from_column_slice(4, 3, a.as_slice()),
            DMatrix::from_column_slice(3, 2, b.as_slice()),
        );
        assert_eq!(mul::<true, _, _, _>(&ha, &hb).as_slice(), fused.as_slice());
        // An empty inner dimension (a model without inputs: Γ u) is the zero matrix.
        let none = mul::<false, _, _, _>(
            &SMatrix::<f64, 4, 0>::zeros(),
            &SMatrix::<f64, 0, 1>::zeros(),
        );
        assert_eq!(none, SMatrix::<f64, 4, 1>::zeros());
    }

    #[test]
    fn the_factored_joseph_update_is_the_joseph_form_for_any_gain() {
        // The robot joint's sizes, P SPD, C and R as in the model; K the optimal gain and two
        // others (the Joseph form's point: it is exact for a suboptimal K too).
        let a = SMatrix::<f64, 4, 4>::from_fn(|i, j| ((i * 4 + j) as f64 * 0.37).sin());
        let p = a * a.transpose() + SMatrix::<f64, 4, 4>::identity() * 0.1;
        let c = SMatrix::<f64, 2, 4>::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.5, 0.0);
        let rm = SMatrix::<f64, 2, 2>::new(1e-2, 1e-4, 1e-4, 4e-2);
        let pct = p * c.transpose();
        let optimal = pct * (c * pct + rm).try_inverse().unwrap();
        let other = SMatrix::<f64, 4, 2>::from_fn(|i, j| 0.1 * (i as f64 - j as f64));
        for gain in [optimal, other, optimal * 1.7] {
            let ikc = SMatrix::<f64, 4, 4>::identity() - gain * c;
            let textbook = ikc * p * ikc.transpose() + gain * rm * gain.transpose();
            for got in [
                joseph::<false, _, _>(&p, &pct, &c.transpose(), &rm, &gain),
                joseph::<true, _, _>(&p, &pct, &c.transpose(), &rm, &gain),
            ] {
                assert!(
                    (got - textbook).amax() <= 1e-14 * textbook.amax(),
                    "{got} vs {textbook}"
                );
            }
        }
    }

    /// The inlined factor is nalgebra's, bit for bit, and refuses what nalgebra refuses.
    fn check_factor<const R: usize>(s: SMatrix<f64, R, R>) {
        let ours = cholesky(s).unwrap().lower_triangle();
        assert_eq!(ours, s.cholesky().unwrap().l());
        let heap = DMatrix::from_column_slice(R, R, s.as_slice());
        let heap_ours = cholesky(heap).unwrap().lower_triangle();
        assert_eq!(heap_ours.as_slice(), ours.as_slice());
    }

    #[test]
    fn the_inlined_cholesky_is_nalgebras() {
        check_factor(SMatrix::<f64, 1, 1>::new(4e-6));
        check_factor(SMatrix::<f64, 2, 2>::new(1.2e-6, 3e-9, 3e-9, 4.5e-3));
        check_factor(SMatrix::<f64, 3, 3>::new(
            4.0, 1.0, 0.5, 1.0, 3.0, -0.2, 0.5, -0.2, 2.0,
        ));
        let a = SMatrix::<f64, 4, 4>::from_fn(|i, j| ((i * 4 + j) as f64 * 0.37).sin());
        check_factor(a * a.transpose() + SMatrix::<f64, 4, 4>::identity() * 0.1);
        // Indefinite, singular and NaN: no factor.
        for bad in [
            SMatrix::<f64, 2, 2>::new(1.0, 2.0, 2.0, 1.0),
            SMatrix::<f64, 2, 2>::new(1.0, 1.0, 1.0, 1.0),
            SMatrix::<f64, 2, 2>::new(f64::NAN, 0.0, 0.0, 1.0),
        ] {
            assert!(cholesky(bad).is_none());
            assert!(bad.cholesky().is_none());
        }
    }

    #[test]
    fn spd_inverse_inverts() {
        check(SMatrix::<f64, 1, 1>::new(4e-6));
        check(SMatrix::<f64, 2, 2>::new(2.0, 0.03, 0.03, 1e-3));
        // The robot joint's S: encoder and tacho variances six orders apart.
        check(SMatrix::<f64, 2, 2>::new(1.2e-6, 3e-9, 3e-9, 4.5e-3));
        check(SMatrix::<f64, 3, 3>::new(
            4.0, 1.0, 0.5, 1.0, 3.0, -0.2, 0.5, -0.2, 2.0,
        ));
    }
}
