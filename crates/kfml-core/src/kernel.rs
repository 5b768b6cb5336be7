//! Stack-sized kernel of the sensitivity filter pass (the fit's hot loop) for common model sizes.
//!
//! [`crate::likelihood::WindowLikelihood::nll_grad`] is written over heap matrices (`DMatrix`),
//! whatever the model's dimensions. For the sizes listed in [`dispatch`] the same equations run
//! here on `SMatrix` values whose sizes are compile-time constants: no allocation per sample and
//! unrolled small products. Both paths are tested to agree.

use nalgebra::{DMatrix, SMatrix, SVector};

use crate::discretize::{dt_key, Discrete, Hold};
use crate::filter::{innovation_nll, FilterError, Gaussian};
use crate::likelihood::{Span, Trace, WindowPrior};
use crate::model::SystemMatrices;

/// Most parameters the static kernel handles (more fall back to the heap path).
pub const MAX_PARAMS: usize = 6;

/// One filter pass as given to the kernel: the model at p, its derivatives, the discretised
/// intervals, the prior and the samples.
pub struct Pass<'a> {
    /// A, B, G, C, D, R at p.
    pub sys: &'a SystemMatrices,
    /// Their derivatives by each parameter (empty: the value alone).
    pub dsys: &'a [SystemMatrices],
    /// (cache key, Φ Γ Λ Qd) per distinct sampling interval.
    pub steps: &'a [(i64, Discrete)],
    /// ∂(Φ, Γ, Λ, Qd)/∂pᵢ per interval, parallel to `steps` (inner vectors empty for the value).
    pub dsteps: &'a [Vec<Discrete>],
    /// The window prior.
    pub prior: &'a WindowPrior,
    /// The samples.
    pub span: Span<'a>,
    /// The input hold.
    pub hold: Hold,
}

fn s<const A: usize, const B: usize>(m: &DMatrix<f64>) -> SMatrix<f64, A, B> {
    SMatrix::<f64, A, B>::from_fn(|i, j| m[(i, j)])
}

/// ∂Φ, ∂Γ, ∂Λ, ∂Qd by one parameter.
type StepDerivative<const N: usize, const M: usize> = (
    SMatrix<f64, N, N>,
    SMatrix<f64, N, M>,
    SMatrix<f64, N, M>,
    SMatrix<f64, N, N>,
);

/// Which derivative blocks of one parameter are non-zero anywhere in the pass: a parameter
/// usually enters one or two of the system matrices, and the kernel skips the products of the
/// others.
#[derive(Clone, Copy, Default)]
struct Enters {
    phi: bool,
    gamma: bool,
    lambda: bool,
    qd: bool,
    c: bool,
    d: bool,
    r: bool,
}

impl Enters {
    /// Whether the parameter moves the covariances (through Φ, Qd, C or R). When it does not
    /// (it enters Γ, Λ or D only: an input gain) ∂P stays exactly zero over the pass, the prior
    /// not depending on p, and the kernel skips its ∂P, ∂S and ∂K products — about half of the
    /// per-parameter work.
    fn cov(&self) -> bool {
        self.phi || self.qd || self.c || self.r
    }
}

fn nonzero(m: &DMatrix<f64>) -> bool {
    m.iter().any(|v| *v != 0.0)
}

struct StaticStep<const N: usize, const M: usize> {
    key: i64,
    phi: SMatrix<f64, N, N>,
    gamma: SMatrix<f64, N, M>,
    lambda: SMatrix<f64, N, M>,
    qd: SMatrix<f64, N, N>,
    d: [StepDerivative<N, M>; MAX_PARAMS],
}

fn sym<const N: usize>(p: &mut SMatrix<f64, N, N>) {
    for i in 0..N {
        for j in 0..i {
            let v = 0.5 * (p[(i, j)] + p[(j, i)]);
            p[(i, j)] = v;
            p[(j, i)] = v;
        }
    }
}

/// Copies a stack matrix into a heap one, reusing its storage when the shape matches.
fn store<const A: usize, const B: usize>(dst: &mut DMatrix<f64>, src: &SMatrix<f64, A, B>) {
    if dst.shape() != (A, B) {
        *dst = DMatrix::zeros(A, B);
    }
    // Both column-major and contiguous: one slice copy (nalgebra's `copy_from` goes element by
    // element through strides, 5 % of the daemon's cycles in the window pass's trace).
    dst.as_mut_slice().copy_from_slice(src.as_slice());
}

/// Writes sample `k`'s estimate into `out[k]`, growing `out` by at most one entry.
fn store_gaussian<const N: usize>(
    out: &mut Vec<Gaussian>,
    k: usize,
    x: &SVector<f64, N>,
    p: &SMatrix<f64, N, N>,
) {
    if out.len() <= k {
        out.push(Gaussian::new(
            nalgebra::DVector::zeros(N),
            DMatrix::zeros(N, N),
        ));
    }
    let g = &mut out[k];
    if g.x.len() != N {
        g.x = nalgebra::DVector::zeros(N);
    }
    g.x.as_mut_slice().copy_from_slice(x.as_slice());
    store(&mut g.p, p);
}

/// A · B of stack matrices, always inlined (so that it is vectorised in the AVX2 variant:
/// nalgebra's generic product is an out-of-line call the kernel spent a quarter of its
/// instructions in). Column j is a₀ b₀ⱼ + a₁ b₁ⱼ + … summed over the inner index in order, as in
/// nalgebra's product; with `FMA` each step is one fused multiply-add (one rounding instead of
/// two), without it the operations and results are nalgebra's, bit for bit.
#[inline(always)]
fn mm_with<const FMA: bool, const A: usize, const B: usize, const C: usize>(
    a: &SMatrix<f64, A, B>,
    b: &SMatrix<f64, B, C>,
) -> SMatrix<f64, A, C> {
    // Column-major arrays: a.data.0[k] is column k of a.
    let (a, b) = (&a.data.0, &b.data.0);
    let mut out = [[0.0; A]; C];
    if B == 0 {
        return SMatrix::from_data(nalgebra::ArrayStorage(out));
    }
    for j in 0..C {
        for i in 0..A {
            out[j][i] = a[0][i] * b[j][0];
        }
        for k in 1..B {
            for i in 0..A {
                out[j][i] = if FMA {
                    a[k][i].mul_add(b[j][k], out[j][i])
                } else {
                    out[j][i] + a[k][i] * b[j][k]
                };
            }
        }
    }
    SMatrix::from_data(nalgebra::ArrayStorage(out))
}

/// S⁻¹ = L⁻ᵀ L⁻¹ from the Cholesky factor L of S (its lower triangle; the upper is not read),
/// inlined: W = L⁻¹ by forward substitution with R reciprocals, then Wᵀ W. nalgebra's
/// `Cholesky::inverse` solves against the identity out of line, with a division per entry; in
/// the daemon under load it took 6 % of the cycles.
#[inline(always)]
fn spd_inverse<const R: usize>(l: &SMatrix<f64, R, R>) -> SMatrix<f64, R, R> {
    let mut recip = [0.0; R];
    for (i, r) in recip.iter_mut().enumerate() {
        *r = 1.0 / l[(i, i)];
    }
    let mut w = SMatrix::<f64, R, R>::zeros();
    for j in 0..R {
        w[(j, j)] = recip[j];
        for i in j + 1..R {
            let mut acc = 0.0;
            for k in j..i {
                acc += l[(i, k)] * w[(k, j)];
            }
            w[(i, j)] = -acc * recip[i];
        }
    }
    let mut out = SMatrix::<f64, R, R>::zeros();
    for a in 0..R {
        for b in 0..=a {
            let mut acc = 0.0;
            for k in a..R {
                acc += w[(k, a)] * w[(k, b)];
            }
            out[(a, b)] = acc;
            out[(b, a)] = acc;
        }
    }
    out
}

/// Joseph-form update P⁺ = (I − KC) P (I − KC)ᵀ + K R Kᵀ, as in `filter::update` but factored:
/// with A P = P − K (P Cᵀ)ᵀ it is A P + (K R − A P Cᵀ) Kᵀ — the same expression for any gain K
/// (nothing assumes K optimal), in N × R × N products instead of N × N × N ones. `pct` = P Cᵀ,
/// `ct` = Cᵀ; the result is symmetric up to rounding.
#[inline(always)]
fn joseph<const FMA: bool, const N: usize, const R: usize>(
    p: &SMatrix<f64, N, N>,
    pct: &SMatrix<f64, N, R>,
    ct: &SMatrix<f64, N, R>,
    rm: &SMatrix<f64, R, R>,
    gain: &SMatrix<f64, N, R>,
) -> SMatrix<f64, N, N> {
    let ap = p - mm_with::<FMA, N, R, N>(gain, &pct.transpose());
    ap + mm_with::<FMA, N, R, N>(
        &(mm_with::<FMA, N, R, R>(gain, rm) - mm_with::<FMA, N, N, R>(&ap, ct)),
        &gain.transpose(),
    )
}

/// Records sample `k`'s Φ in the trace (growing it by at most one entry).
fn store_phi<const N: usize>(out: &mut Vec<DMatrix<f64>>, k: usize, phi: &SMatrix<f64, N, N>) {
    if out.len() <= k {
        out.push(DMatrix::zeros(N, N));
    }
    store(&mut out[k], phi);
}

/// The sensitivity pass on stack matrices: NLL, gradient by p, optional Fisher information,
/// and optionally the filter's trace (predicted and filtered estimates and Φ of every sample,
/// written into `trace` reusing its storage).
#[inline(always)]
pub fn nll_grad_static<const FMA: bool, const N: usize, const M: usize, const R: usize>(
    pass: &Pass<'_>,
    grad: &mut [f64],
    mut fisher: Option<&mut DMatrix<f64>>,
    mut trace: Option<&mut Trace>,
) -> Result<f64, FilterError> {
    macro_rules! mm {
        ($a:expr, $b:expr) => {
            mm_with::<FMA, _, _, _>($a, $b)
        };
    }
    let Pass {
        sys,
        dsys,
        prior,
        span,
        hold,
        ..
    } = *pass;
    let k = dsys.len();
    debug_assert!(k <= MAX_PARAMS);
    let zero_step = || {
        (
            SMatrix::zeros(),
            SMatrix::zeros(),
            SMatrix::zeros(),
            SMatrix::zeros(),
        )
    };
    let steps: Vec<StaticStep<N, M>> = pass
        .steps
        .iter()
        .zip(pass.dsteps)
        .map(|((key, d), dd)| {
            let key = *key;
            let mut dv = [zero_step(); MAX_PARAMS];
            for (slot, di) in dv.iter_mut().zip(dd) {
                *slot = (s(&di.phi), s(&di.gamma), s(&di.lambda), s(&di.qd));
            }
            StaticStep {
                key,
                phi: s(&d.phi),
                gamma: s(&d.gamma),
                lambda: s(&d.lambda),
                qd: s(&d.qd),
                d: dv,
            }
        })
        .collect();
    let c: SMatrix<f64, R, N> = s(&sys.c);
    let dm: SMatrix<f64, R, M> = s(&sys.d);
    let rm: SMatrix<f64, R, R> = s(&sys.r);
    let ct = c.transpose();
    let mut enters = [Enters::default(); MAX_PARAMS];
    for (i, e) in enters.iter_mut().enumerate().take(k) {
        for dd in pass.dsteps {
            if let Some(di) = dd.get(i) {
                e.phi |= nonzero(&di.phi);
                e.gamma |= nonzero(&di.gamma);
                e.lambda |= nonzero(&di.lambda);
                e.qd |= nonzero(&di.qd);
            }
        }
        e.c = nonzero(&dsys[i].c);
        e.d = nonzero(&dsys[i].d);
        e.r = nonzero(&dsys[i].r);
    }
    let mut dc = [SMatrix::<f64, R, N>::zeros(); MAX_PARAMS];
    let mut dd = [SMatrix::<f64, R, M>::zeros(); MAX_PARAMS];
    let mut dr_mat = [SMatrix::<f64, R, R>::zeros(); MAX_PARAMS];
    for i in 0..k {
        dc[i] = s(&dsys[i].c);
        dd[i] = s(&dsys[i].d);
        dr_mat[i] = s(&dsys[i].r);
    }
    let mut x: SVector<f64, N> = SVector::from_fn(|i, _| prior.state.x[i]);
    let mut p: SMatrix<f64, N, N> = s(&prior.state.p);
    let mut dx = [SVector::<f64, N>::zeros(); MAX_PARAMS];
    let mut dp = [SMatrix::<f64, N, N>::zeros(); MAX_PARAMS];
    let mut sens_r = [SVector::<f64, R>::zeros(); MAX_PARAMS];
    let mut sens_s = [SMatrix::<f64, R, R>::zeros(); MAX_PARAMS];
    if let Some(f) = fisher.as_deref_mut() {
        *f = DMatrix::zeros(k, k);
    }
    grad.iter_mut().for_each(|g| *g = 0.0);
    let u_at = |idx: usize| SVector::<f64, M>::from_fn(|j, _| span.u[idx * M + j]);
    let mut nll = 0.0;
    for step in 0..span.len() {
        let u_next = u_at(step);
        let from = if step == 0 {
            prior
                .predict_from
                .as_ref()
                .map(|(t, u)| (*t, SVector::<f64, M>::from_fn(|j, _| u[j])))
        } else {
            Some((span.t[step - 1], u_at(step - 1)))
        };
        if let Some((t_prev, u_prev)) = from {
            let key = dt_key(span.t[step] - t_prev);
            let st = steps
                .iter()
                .find(|s| s.key == key)
                .ok_or(FilterError::NonFinite)?;
            let du = u_next - u_prev;
            let phi_t = st.phi.transpose();
            // P Φᵀ is shared by the predicted covariance and every ∂Φ P Φᵀ term.
            let p_phit = mm!(&p, &phi_t);
            for i in 0..k {
                let (dphi, dgamma, dlambda, dqd) = &st.d[i];
                let e = enters[i];
                let mut dxi = mm!(&st.phi, &dx[i]);
                if e.phi {
                    dxi += mm!(dphi, &x);
                }
                if e.gamma {
                    dxi += mm!(dgamma, &u_prev);
                }
                if e.lambda && hold == Hold::Foh {
                    dxi += mm!(dlambda, &du);
                }
                dx[i] = dxi;
                if e.cov() {
                    let mut dpi = mm!(&mm!(&st.phi, &dp[i]), &phi_t);
                    if e.phi {
                        let dphi_p_phit = mm!(dphi, &p_phit);
                        dpi += dphi_p_phit + dphi_p_phit.transpose();
                    }
                    if e.qd {
                        dpi += dqd;
                    }
                    sym(&mut dpi);
                    dp[i] = dpi;
                }
            }
            x = mm!(&st.phi, &x) + mm!(&st.gamma, &u_prev);
            if hold == Hold::Foh {
                x += mm!(&st.lambda, &du);
            }
            p = mm!(&st.phi, &p_phit) + st.qd;
            sym(&mut p);
            if let Some(tr) = trace.as_deref_mut() {
                store_phi(&mut tr.phi, step, &st.phi);
            }
        } else if let Some(tr) = trace.as_deref_mut() {
            store_phi(&mut tr.phi, step, &SMatrix::<f64, N, N>::identity());
        }
        if let Some(tr) = trace.as_deref_mut() {
            store_gaussian(&mut tr.predicted, step, &x, &p);
        }
        let y = SVector::<f64, R>::from_fn(|j, _| span.y[step * R + j]);
        let innov = y - mm!(&c, &x) - mm!(&dm, &u_next);
        let pct = mm!(&p, &ct);
        let s_mat = mm!(&c, &pct) + rm;
        let chol = s_mat.cholesky().ok_or(FilterError::NotPositiveDefinite)?;
        // S⁻¹ once (R × R): every solve of the pass becomes a small product.
        let s_inv = spd_inverse(chol.l_dirty());
        let s_inv_r = mm!(&s_inv, &innov);
        let term = innovation_nll(
            innov.dot(&s_inv_r),
            chol.l_dirty().diagonal().iter().copied(),
            R,
        );
        if !term.is_finite() {
            return Err(FilterError::NonFinite);
        }
        let gain = mm!(&pct, &s_inv);
        let gain_t = gain.transpose();
        let counts = step >= span.nll_from;
        for i in 0..k {
            let e = enters[i];
            let mut dri = -mm!(&c, &dx[i]);
            if e.c {
                dri -= mm!(&dc[i], &x);
            }
            if e.d {
                dri -= mm!(&dd[i], &u_next);
            }
            if !e.cov() {
                // ∂S = 0, ∂K = 0, ∂P stays 0: only the innovation's sensitivity.
                if counts {
                    grad[i] += s_inv_r.dot(&dri);
                    sens_r[i] = dri;
                    sens_s[i] = SMatrix::zeros();
                }
                dx[i] += mm!(&gain, &dri);
                continue;
            }
            let mut rhs = mm!(&dp[i], &ct);
            let mut dsi = mm!(&c, &rhs);
            if e.c {
                let dc_pct = mm!(&dc[i], &pct);
                dsi += dc_pct + dc_pct.transpose();
                rhs += mm!(&p, &dc[i].transpose());
            }
            if e.r {
                dsi += dr_mat[i];
            }
            if counts {
                // tr(S⁻¹ ∂S) for symmetric S⁻¹ and ∂S: the sum of their elementwise product.
                let tr = s_inv.component_mul(&dsi).sum();
                grad[i] += s_inv_r.dot(&dri) - 0.5 * s_inv_r.dot(&mm!(&dsi, &s_inv_r)) + 0.5 * tr;
                sens_r[i] = dri;
                sens_s[i] = dsi;
            }
            let k_ds = mm!(&gain, &dsi);
            rhs -= k_ds;
            let dk = mm!(&rhs, &s_inv);
            dx[i] += mm!(&dk, &innov) + mm!(&gain, &dri);
            // ∂P⁺ = ∂P − ∂K S Kᵀ − K S ∂Kᵀ − K ∂S Kᵀ with ∂K S = rhs: with V = rhs + ½ K ∂S
            // (K ∂S Kᵀ is symmetric) it is ∂P − V Kᵀ − (V Kᵀ)ᵀ, one N × R × N product.
            let v_kt = mm!(&(rhs + k_ds * 0.5), &gain_t);
            let mut dpi = dp[i] - v_kt - v_kt.transpose();
            sym(&mut dpi);
            dp[i] = dpi;
        }
        if counts {
            nll += term;
            if let Some(f) = fisher.as_deref_mut() {
                let mut si_s = [SMatrix::<f64, R, R>::zeros(); MAX_PARAMS];
                for i in 0..k {
                    si_s[i] = mm!(&s_inv, &sens_s[i]);
                }
                for i in 0..k {
                    let si_r = mm!(&s_inv, &sens_r[i]);
                    for j in 0..=i {
                        let v = sens_r[j].dot(&si_r) + 0.5 * mm!(&si_s[i], &si_s[j]).trace();
                        f[(i, j)] += v;
                        if i != j {
                            f[(j, i)] += v;
                        }
                    }
                }
            }
        }
        x += mm!(&gain, &innov);
        p = joseph::<FMA, N, R>(&p, &pct, &ct, &rm, &gain);
        sym(&mut p);
        if let Some(tr) = trace.as_deref_mut() {
            store_gaussian(&mut tr.filtered, step, &x, &p);
        }
    }
    if let Some(tr) = trace {
        let len = span.len();
        tr.predicted.truncate(len);
        tr.filtered.truncate(len);
        tr.phi.truncate(len);
    }
    Ok(nll)
}

/// [`nll_grad_static`] compiled for AVX2 and FMA (4 doubles per instruction in the small
/// products, each multiply-add fused); chosen at run time where the CPU has both. Same
/// operations in the same order; the fused products round once instead of twice, so results
/// differ from the portable variant in the last bits only.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn nll_grad_avx2<const N: usize, const M: usize, const R: usize>(
    pass: &Pass<'_>,
    grad: &mut [f64],
    fisher: Option<&mut DMatrix<f64>>,
    trace: Option<&mut Trace>,
) -> Result<f64, FilterError> {
    nll_grad_static::<true, N, M, R>(pass, grad, fisher, trace)
}

/// [`nll_grad_static`] in the best variant the CPU runs.
fn nll_grad_best<const N: usize, const M: usize, const R: usize>(
    pass: &Pass<'_>,
    grad: &mut [f64],
    fisher: Option<&mut DMatrix<f64>>,
    trace: Option<&mut Trace>,
) -> Result<f64, FilterError> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has AVX2 and FMA, the only requirements of the variant.
        return unsafe { nll_grad_avx2::<N, M, R>(pass, grad, fisher, trace) };
    }
    nll_grad_static::<false, N, M, R>(pass, grad, fisher, trace)
}

/// Runs the static kernel when the model's (n, m, r) is one of the compiled sizes and it has at
/// most [`MAX_PARAMS`] parameters; `None` otherwise (the caller then uses the heap path).
pub fn dispatch(
    (n, m, r): (usize, usize, usize),
    pass: &Pass<'_>,
    grad: &mut [f64],
    fisher: Option<&mut DMatrix<f64>>,
    trace: Option<&mut Trace>,
) -> Option<Result<f64, FilterError>> {
    if pass.dsys.len() > MAX_PARAMS {
        return None;
    }
    macro_rules! sizes {
        ($(($n:literal, $m:literal, $r:literal)),*) => {
            match (n, m, r) {
                $(($n, $m, $r) => Some(nll_grad_best::<$n, $m, $r>(pass, grad, fisher, trace)),)*
                _ => None,
            }
        };
    }
    // The robot joint (4, 1, 2) and small motor, oscillator and scalar models.
    sizes!(
        (4, 1, 2),
        (2, 1, 1),
        (2, 1, 2),
        (3, 1, 1),
        (3, 1, 2),
        (1, 1, 1),
        (1, 0, 1),
        (2, 0, 1)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// S S⁻¹ = I for symmetric positive definite S of the kernel's output sizes, and the same
    /// inverse as nalgebra's.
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
                joseph::<false, 4, 2>(&p, &pct, &c.transpose(), &rm, &gain),
                joseph::<true, 4, 2>(&p, &pct, &c.transpose(), &rm, &gain),
            ] {
                assert!(
                    (got - textbook).amax() <= 1e-14 * textbook.amax(),
                    "{got} vs {textbook}"
                );
            }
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
