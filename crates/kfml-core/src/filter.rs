//! The Kalman filter's step (paper eqs. 3–4): the time update and the measurement update, written
//! once over nalgebra's dimension types, and on a heap [`Gaussian`] for callers that hold one.
//!
//! The update factors the innovation covariance S = C P⁻ Cᵀ + R by Cholesky (S⁻¹, where a form
//! needs it, comes from the factor) and uses the Joseph form P = (I − K C) P⁻ (I − K C)ᵀ + K R Kᵀ, symmetrised, so
//! P stays symmetric and positive semi-definite even when K is computed with rounding error.
//!
//! The step's equations are evaluated in one of two arithmetic [`Form`]s, which differ in rounding
//! only: [`Fast`], the window pass's ([`crate::pass`]: S⁻¹ formed once from the factor, which
//! the sensitivities need anyway, the factored Joseph product of [`crate::kernel`], fused
//! multiply-adds where the CPU has them), and [`Reference`], what the running filter has always
//! computed (solves with the factor, the textbook Joseph product, nalgebra's products), kept for
//! [`predict`] and [`update`] because the running filter's state is published and enters every
//! window prior.

use nalgebra::allocator::Allocator;
use nalgebra::{Cholesky, DMatrix, DVector, DefaultAllocator, Dim, OMatrix, OVector};

use crate::discretize::{Discrete, Hold};
use crate::kernel;
use crate::model::SystemMatrices;

/// ln(2π).
pub const LN_2PI: f64 = 1.837_877_066_409_345_5;

/// A Gaussian state estimate: mean and covariance travel together.
#[derive(Debug, Clone, PartialEq)]
pub struct Gaussian {
    /// Mean, n.
    pub x: DVector<f64>,
    /// Covariance, n×n.
    pub p: DMatrix<f64>,
}

impl Gaussian {
    /// A Gaussian with the given mean and covariance.
    pub fn new(x: DVector<f64>, p: DMatrix<f64>) -> Self {
        Gaussian { x, p }
    }

    /// The marginal variances (diagonal of P).
    pub fn variances(&self) -> Vec<f64> {
        (0..self.p.nrows()).map(|i| self.p[(i, i)]).collect()
    }
}

/// Why an update step could not be made.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FilterError {
    /// The innovation covariance S is not positive definite (or not finite).
    #[error("innovation covariance S is not positive definite")]
    NotPositiveDefinite,
    /// A non-finite value appeared in the state, the covariance or the innovation.
    #[error("non-finite value in the filter")]
    NonFinite,
}

/// The result of one measurement update.
#[derive(Debug, Clone, PartialEq)]
pub struct UpdateTerm {
    /// This sample's contribution to the negative log-likelihood:
    /// ½ rᵀ S⁻¹ r + ½ ln det S + (r/2) ln 2π.
    pub nll: f64,
}

/// One sample's NLL term ½ rᵀS⁻¹r + ½ ln det S + (r/2) ln 2π, from rᵀS⁻¹r and the diagonal of
/// the Cholesky factor L of S (ln det S = 2 ln Π Lᵢᵢ); [`measure`]'s, in both forms. One
/// logarithm of the product (the fit's passes take one per sample), the sum of the logarithms
/// where the product would leave the normal range.
pub fn innovation_nll(mahalanobis: f64, l_diagonal: impl Iterator<Item = f64>, r: usize) -> f64 {
    let mut product = 1.0;
    let mut half_ln_det = 0.0;
    for l in l_diagonal {
        let next = product * l;
        if next.is_normal() {
            product = next;
        } else {
            half_ln_det += product.ln();
            product = l;
        }
    }
    half_ln_det += product.ln();
    0.5 * mahalanobis + half_ln_det + 0.5 * r as f64 * LN_2PI
}

/// The arithmetic a step's equations are evaluated in. Both forms compute the same quantities;
/// they differ in rounding only (see the module documentation).
pub trait Form {
    /// How the form keeps the Cholesky factor of S: nalgebra's `Cholesky` where it solves with
    /// it, the factored matrix (lower triangle; the upper keeps S) where it inverts.
    type Factor<R: Dim>
    where
        DefaultAllocator: Allocator<R, R>;

    /// How the form keeps S⁻¹: the matrix where it forms it, nothing where it solves with the
    /// Cholesky factor instead.
    type Inverse<R: Dim>
    where
        DefaultAllocator: Allocator<R, R>;

    /// The product a · b.
    fn mul<R1: Dim, C1: Dim, C2: Dim>(
        a: &OMatrix<f64, R1, C1>,
        b: &OMatrix<f64, C1, C2>,
    ) -> OMatrix<f64, R1, C2>
    where
        DefaultAllocator: Allocator<R1, C1> + Allocator<C1, C2> + Allocator<R1, C2>;

    /// y + a b (an input's term added to a mean).
    fn add_mul<R1: Dim, C1: Dim>(
        y: OVector<f64, R1>,
        a: &OMatrix<f64, R1, C1>,
        b: &OVector<f64, C1>,
    ) -> OVector<f64, R1>
    where
        DefaultAllocator: Allocator<R1, C1> + Allocator<C1> + Allocator<R1>;

    /// y − a b (the feedthrough's term taken from an innovation).
    fn sub_mul<R1: Dim, C1: Dim>(
        y: OVector<f64, R1>,
        a: &OMatrix<f64, R1, C1>,
        b: &OVector<f64, C1>,
    ) -> OVector<f64, R1>
    where
        DefaultAllocator: Allocator<R1, C1> + Allocator<C1> + Allocator<R1>;

    /// Φ P Φᵀ; `p_phit` is P Φᵀ where the caller has it already (the sensitivity pass shares
    /// it), which the fast form starts from.
    fn propagate<N: Dim>(
        phi: &OMatrix<f64, N, N>,
        phi_t: &OMatrix<f64, N, N>,
        p: &OMatrix<f64, N, N>,
        p_phit: Option<&OMatrix<f64, N, N>>,
    ) -> OMatrix<f64, N, N>
    where
        DefaultAllocator: Allocator<N, N>;

    /// The Cholesky factor of S, `None` where S is not positive definite.
    fn factor<R: Dim>(s: OMatrix<f64, R, R>) -> Option<Self::Factor<R>>
    where
        DefaultAllocator: Allocator<R, R>;

    /// The factor's lower triangle L (S = L Lᵀ); entries above the diagonal are not L's.
    fn lower<R: Dim>(chol: &Self::Factor<R>) -> &OMatrix<f64, R, R>
    where
        DefaultAllocator: Allocator<R, R>;

    /// (S⁻¹ as the form keeps it, S⁻¹ r, the gain K = P Cᵀ S⁻¹) from the Cholesky factor of S.
    fn apply_inverse<N: Dim, R: Dim>(
        chol: &Self::Factor<R>,
        r: &OVector<f64, R>,
        pct: &OMatrix<f64, N, R>,
    ) -> Inverted<Self, N, R>
    where
        DefaultAllocator: Allocator<R, R> + Allocator<R> + Allocator<N, R> + Allocator<R, N>;

    /// The Joseph-form covariance (I − K C) P (I − K C)ᵀ + K R Kᵀ, before symmetrising.
    fn joseph<N: Dim, M: Dim, R: Dim>(
        p: &OMatrix<f64, N, N>,
        inn: &Innovation<N, R, Self>,
        h: &Observation<'_, N, M, R>,
    ) -> OMatrix<f64, N, N>
    where
        Self: Sized,
        DefaultAllocator: FilterAlloc<N, M, R>;
}

/// What [`Form::apply_inverse`] returns: S⁻¹ as the form keeps it, S⁻¹ r and the gain.
pub type Inverted<F, N, R> = (<F as Form>::Inverse<R>, OVector<f64, R>, OMatrix<f64, N, R>);

/// The running filter's arithmetic: Cholesky solves for S⁻¹ r and K, the textbook Joseph
/// product, P⁻ = (Φ P) Φᵀ + Qd, nalgebra's products and `gemv` accumulations.
#[derive(Debug, Clone, Copy)]
pub struct Reference;

/// The window pass's arithmetic: S⁻¹ formed once from the factor and multiplied by, the factored
/// Joseph product, P⁻ = Φ (P Φᵀ) + Qd, the products of [`crate::kernel`] (fused multiply-adds
/// with `FMA`).
#[derive(Debug, Clone, Copy)]
pub struct Fast<const FMA: bool>;

impl Form for Reference {
    type Factor<R: Dim>
        = Cholesky<f64, R>
    where
        DefaultAllocator: Allocator<R, R>;

    type Inverse<R: Dim>
        = ()
    where
        DefaultAllocator: Allocator<R, R>;

    fn mul<R1: Dim, C1: Dim, C2: Dim>(
        a: &OMatrix<f64, R1, C1>,
        b: &OMatrix<f64, C1, C2>,
    ) -> OMatrix<f64, R1, C2>
    where
        DefaultAllocator: Allocator<R1, C1> + Allocator<C1, C2> + Allocator<R1, C2>,
    {
        a * b
    }

    fn add_mul<R1: Dim, C1: Dim>(
        mut y: OVector<f64, R1>,
        a: &OMatrix<f64, R1, C1>,
        b: &OVector<f64, C1>,
    ) -> OVector<f64, R1>
    where
        DefaultAllocator: Allocator<R1, C1> + Allocator<C1> + Allocator<R1>,
    {
        if a.ncols() > 0 {
            y.gemv(1.0, a, b, 1.0);
        }
        y
    }

    fn sub_mul<R1: Dim, C1: Dim>(
        mut y: OVector<f64, R1>,
        a: &OMatrix<f64, R1, C1>,
        b: &OVector<f64, C1>,
    ) -> OVector<f64, R1>
    where
        DefaultAllocator: Allocator<R1, C1> + Allocator<C1> + Allocator<R1>,
    {
        if a.ncols() > 0 {
            y.gemv(-1.0, a, b, 1.0);
        }
        y
    }

    fn propagate<N: Dim>(
        phi: &OMatrix<f64, N, N>,
        phi_t: &OMatrix<f64, N, N>,
        p: &OMatrix<f64, N, N>,
        _p_phit: Option<&OMatrix<f64, N, N>>,
    ) -> OMatrix<f64, N, N>
    where
        DefaultAllocator: Allocator<N, N>,
    {
        phi * p * phi_t
    }

    fn factor<R: Dim>(s: OMatrix<f64, R, R>) -> Option<Cholesky<f64, R>>
    where
        DefaultAllocator: Allocator<R, R>,
    {
        s.cholesky()
    }

    fn lower<R: Dim>(chol: &Cholesky<f64, R>) -> &OMatrix<f64, R, R>
    where
        DefaultAllocator: Allocator<R, R>,
    {
        chol.l_dirty()
    }

    fn apply_inverse<N: Dim, R: Dim>(
        chol: &Cholesky<f64, R>,
        r: &OVector<f64, R>,
        pct: &OMatrix<f64, N, R>,
    ) -> ((), OVector<f64, R>, OMatrix<f64, N, R>)
    where
        DefaultAllocator: Allocator<R, R> + Allocator<R> + Allocator<N, R> + Allocator<R, N>,
    {
        // K = P⁻ Cᵀ S⁻¹, from Kᵀ = S⁻¹ (C P⁻).
        ((), chol.solve(r), chol.solve(&pct.transpose()).transpose())
    }

    fn joseph<N: Dim, M: Dim, R: Dim>(
        p: &OMatrix<f64, N, N>,
        inn: &Innovation<N, R, Self>,
        h: &Observation<'_, N, M, R>,
    ) -> OMatrix<f64, N, N>
    where
        DefaultAllocator: FilterAlloc<N, M, R>,
    {
        let n = p.shape_generic().0;
        let ikc = OMatrix::<f64, N, N>::identity_generic(n, n) - &inn.gain * h.c;
        &ikc * p * ikc.transpose() + &inn.gain * h.noise * inn.gain.transpose()
    }
}

impl<const FMA: bool> Form for Fast<FMA> {
    type Factor<R: Dim>
        = OMatrix<f64, R, R>
    where
        DefaultAllocator: Allocator<R, R>;

    type Inverse<R: Dim>
        = OMatrix<f64, R, R>
    where
        DefaultAllocator: Allocator<R, R>;

    #[inline(always)]
    fn mul<R1: Dim, C1: Dim, C2: Dim>(
        a: &OMatrix<f64, R1, C1>,
        b: &OMatrix<f64, C1, C2>,
    ) -> OMatrix<f64, R1, C2>
    where
        DefaultAllocator: Allocator<R1, C1> + Allocator<C1, C2> + Allocator<R1, C2>,
    {
        kernel::mul::<FMA, _, _, _>(a, b)
    }

    #[inline(always)]
    fn add_mul<R1: Dim, C1: Dim>(
        y: OVector<f64, R1>,
        a: &OMatrix<f64, R1, C1>,
        b: &OVector<f64, C1>,
    ) -> OVector<f64, R1>
    where
        DefaultAllocator: Allocator<R1, C1> + Allocator<C1> + Allocator<R1>,
    {
        y + Self::mul(a, b)
    }

    #[inline(always)]
    fn sub_mul<R1: Dim, C1: Dim>(
        y: OVector<f64, R1>,
        a: &OMatrix<f64, R1, C1>,
        b: &OVector<f64, C1>,
    ) -> OVector<f64, R1>
    where
        DefaultAllocator: Allocator<R1, C1> + Allocator<C1> + Allocator<R1>,
    {
        y - Self::mul(a, b)
    }

    #[inline(always)]
    fn propagate<N: Dim>(
        phi: &OMatrix<f64, N, N>,
        phi_t: &OMatrix<f64, N, N>,
        p: &OMatrix<f64, N, N>,
        p_phit: Option<&OMatrix<f64, N, N>>,
    ) -> OMatrix<f64, N, N>
    where
        DefaultAllocator: Allocator<N, N>,
    {
        match p_phit {
            Some(p_phit) => Self::mul(phi, p_phit),
            None => Self::mul(phi, &Self::mul(p, phi_t)),
        }
    }

    #[inline(always)]
    fn factor<R: Dim>(s: OMatrix<f64, R, R>) -> Option<OMatrix<f64, R, R>>
    where
        DefaultAllocator: Allocator<R, R>,
    {
        kernel::cholesky(s)
    }

    #[inline(always)]
    fn lower<R: Dim>(chol: &OMatrix<f64, R, R>) -> &OMatrix<f64, R, R>
    where
        DefaultAllocator: Allocator<R, R>,
    {
        chol
    }

    #[inline(always)]
    fn apply_inverse<N: Dim, R: Dim>(
        chol: &OMatrix<f64, R, R>,
        r: &OVector<f64, R>,
        pct: &OMatrix<f64, N, R>,
    ) -> (OMatrix<f64, R, R>, OVector<f64, R>, OMatrix<f64, N, R>)
    where
        DefaultAllocator: Allocator<R, R> + Allocator<R> + Allocator<N, R> + Allocator<R, N>,
    {
        // S⁻¹ once (R × R): every solve of the pass becomes a small product.
        let s_inv = kernel::spd_inverse(chol);
        let s_inv_r = Self::mul(&s_inv, r);
        let gain = Self::mul(pct, &s_inv);
        (s_inv, s_inv_r, gain)
    }

    #[inline(always)]
    fn joseph<N: Dim, M: Dim, R: Dim>(
        p: &OMatrix<f64, N, N>,
        inn: &Innovation<N, R, Self>,
        h: &Observation<'_, N, M, R>,
    ) -> OMatrix<f64, N, N>
    where
        DefaultAllocator: FilterAlloc<N, M, R>,
    {
        kernel::joseph::<FMA, _, _>(p, &inn.pct, h.ct, h.noise, &inn.gain)
    }
}

/// The storage a step with n states, m inputs and r outputs needs (every matrix and vector
/// shape of the filter and its sensitivities), as one bound.
pub trait FilterAlloc<N: Dim, M: Dim, R: Dim>:
    Allocator<N, N>
    + Allocator<N>
    + Allocator<N, M>
    + Allocator<N, R>
    + Allocator<R, N>
    + Allocator<R, M>
    + Allocator<R, R>
    + Allocator<R>
    + Allocator<M>
{
}

impl<N: Dim, M: Dim, R: Dim, A> FilterAlloc<N, M, R> for A where
    A: Allocator<N, N>
        + Allocator<N>
        + Allocator<N, M>
        + Allocator<N, R>
        + Allocator<R, N>
        + Allocator<R, M>
        + Allocator<R, R>
        + Allocator<R>
        + Allocator<M>
{
}

/// One sampling interval's transition: Φ (and Φᵀ), Γ, Λ (first-order hold) and Qd.
#[derive(Debug, Clone, Copy)]
pub struct Transition<'a, N: Dim, M: Dim>
where
    DefaultAllocator: Allocator<N, N> + Allocator<N, M>,
{
    /// Φ.
    pub phi: &'a OMatrix<f64, N, N>,
    /// Φᵀ.
    pub phi_t: &'a OMatrix<f64, N, N>,
    /// Γ.
    pub gamma: &'a OMatrix<f64, N, M>,
    /// Λ.
    pub lambda: &'a OMatrix<f64, N, M>,
    /// Qd.
    pub qd: &'a OMatrix<f64, N, N>,
}

/// The measurement model y = C x + D u + v, v ~ N(0, R) (and Cᵀ).
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a, N: Dim, M: Dim, R: Dim>
where
    DefaultAllocator: Allocator<R, N> + Allocator<N, R> + Allocator<R, M> + Allocator<R, R>,
{
    /// C.
    pub c: &'a OMatrix<f64, R, N>,
    /// Cᵀ.
    pub ct: &'a OMatrix<f64, N, R>,
    /// D.
    pub d: &'a OMatrix<f64, R, M>,
    /// R.
    pub noise: &'a OMatrix<f64, R, R>,
}

/// One measurement as the update met it: the innovation, the factor of its covariance and what
/// the update (and a sensitivity pass) goes on with.
pub struct Innovation<N: Dim, R: Dim, F: Form>
where
    DefaultAllocator: Allocator<R> + Allocator<N, R> + Allocator<R, R>,
{
    /// The innovation r = y − C x⁻ − D u.
    pub r: OVector<f64, R>,
    /// P⁻ Cᵀ.
    pub pct: OMatrix<f64, N, R>,
    /// The Cholesky factor of S = C P⁻ Cᵀ + R, as the form keeps it ([`Form::lower`] reads L).
    pub chol: F::Factor<R>,
    /// S⁻¹ where the form forms it.
    pub s_inv: F::Inverse<R>,
    /// S⁻¹ r.
    pub s_inv_r: OVector<f64, R>,
    /// The gain K = P⁻ Cᵀ S⁻¹.
    pub gain: OMatrix<f64, N, R>,
    /// This sample's NLL term ½ rᵀ S⁻¹ r + ½ ln det S + (r/2) ln 2π.
    pub nll: f64,
}

/// Time update x⁻ = Φ x + Γ u (+ Λ (u_next − u) under a first-order hold, `du` = u_next − u),
/// P⁻ = Φ P Φᵀ + Qd symmetrised, in place; `p_phit` as in [`Form::propagate`].
#[inline(always)]
pub fn time_update<F: Form, N: Dim, M: Dim>(
    x: &mut OVector<f64, N>,
    p: &mut OMatrix<f64, N, N>,
    t: &Transition<'_, N, M>,
    u: &OVector<f64, M>,
    du: Option<&OVector<f64, M>>,
    p_phit: Option<&OMatrix<f64, N, N>>,
) where
    DefaultAllocator: Allocator<N, N> + Allocator<N> + Allocator<N, M> + Allocator<M>,
{
    let mut mean = F::add_mul(F::mul(t.phi, x), t.gamma, u);
    if let Some(du) = du {
        mean = F::add_mul(mean, t.lambda, du);
    }
    let mut cov = F::propagate(t.phi, t.phi_t, p, p_phit) + t.qd;
    symmetrise(&mut cov);
    *x = mean;
    *p = cov;
}

/// The first half of the measurement update: the innovation of y (input u) against the
/// prediction (x⁻, P⁻), the Cholesky factor of its covariance, the gain and the NLL term.
#[inline(always)]
pub fn measure<F: Form, N: Dim, M: Dim, R: Dim>(
    x: &OVector<f64, N>,
    p: &OMatrix<f64, N, N>,
    h: &Observation<'_, N, M, R>,
    y: OVector<f64, R>,
    u: &OVector<f64, M>,
) -> Result<Innovation<N, R, F>, FilterError>
where
    DefaultAllocator: FilterAlloc<N, M, R>,
{
    let r = F::sub_mul(y - F::mul(h.c, x), h.d, u);
    let pct = F::mul(p, h.ct);
    let s = F::mul(h.c, &pct) + h.noise;
    let chol = F::factor(s).ok_or(FilterError::NotPositiveDefinite)?;
    let (s_inv, s_inv_r, gain) = F::apply_inverse(&chol, &r, &pct);
    // A non-finite innovation makes rᵀ S⁻¹ r, and so the term, non-finite.
    let nll = innovation_nll(
        r.dot(&s_inv_r),
        F::lower(&chol).diagonal().iter().copied(),
        r.len(),
    );
    if !nll.is_finite() {
        return Err(FilterError::NonFinite);
    }
    Ok(Innovation {
        r,
        pct,
        chol,
        s_inv,
        s_inv_r,
        gain,
        nll,
    })
}

/// The second half of the measurement update, in place: x = x⁻ + K r and P by the Joseph form,
/// symmetrised.
#[inline(always)]
pub fn correct<F: Form, N: Dim, M: Dim, R: Dim>(
    x: &mut OVector<f64, N>,
    p: &mut OMatrix<f64, N, N>,
    inn: &Innovation<N, R, F>,
    h: &Observation<'_, N, M, R>,
) where
    DefaultAllocator: FilterAlloc<N, M, R>,
{
    *x += F::mul(&inn.gain, &inn.r);
    let mut cov = F::joseph(p, inn, h);
    symmetrise(&mut cov);
    *p = cov;
}

/// Time update: x⁻ = Φ x + Γ u, P⁻ = Φ P Φᵀ + Qd (symmetrised), in place.
pub fn predict(state: &mut Gaussian, d: &Discrete, u: &[f64]) {
    predict_hold(state, d, Hold::Zoh, u, u);
}

/// Time update with a first-order hold: x⁻ = Φ x + Γ u_prev + Λ (u_next − u_prev).
pub fn predict_foh(state: &mut Gaussian, d: &Discrete, u_prev: &[f64], u_next: &[f64]) {
    predict_hold(state, d, Hold::Foh, u_prev, u_next);
}

/// Time update under the given input hold; `u_next` is the input at the step's end. The
/// [`Reference`] form of [`time_update`].
pub fn predict_hold(
    state: &mut Gaussian,
    d: &Discrete,
    hold: Hold,
    u_prev: &[f64],
    u_next: &[f64],
) {
    let u = DVector::from_column_slice(u_prev);
    let du = (hold == Hold::Foh).then(|| DVector::from_column_slice(u_next) - &u);
    let phi_t = d.phi.transpose();
    let t = Transition {
        phi: &d.phi,
        phi_t: &phi_t,
        gamma: &d.gamma,
        lambda: &d.lambda,
        qd: &d.qd,
    };
    time_update::<Reference, _, _>(&mut state.x, &mut state.p, &t, &u, du.as_ref(), None);
}

/// Measurement update with y = C x + D u + v, v ~ N(0, R), in place; returns the NLL term. The
/// [`Reference`] form of [`measure`] and [`correct`].
pub fn update(
    state: &mut Gaussian,
    sys: &SystemMatrices,
    y: &[f64],
    u: &[f64],
) -> Result<UpdateTerm, FilterError> {
    let ct = sys.c.transpose();
    let h = Observation {
        c: &sys.c,
        ct: &ct,
        d: &sys.d,
        noise: &sys.r,
    };
    let inn = measure::<Reference, _, _, _>(
        &state.x,
        &state.p,
        &h,
        DVector::from_column_slice(y),
        &DVector::from_column_slice(u),
    )?;
    correct(&mut state.x, &mut state.p, &inn, &h);
    Ok(UpdateTerm { nll: inn.nll })
}

/// Replaces P by (P + Pᵀ)/2.
#[inline(always)]
pub fn symmetrise<N: Dim>(p: &mut OMatrix<f64, N, N>)
where
    DefaultAllocator: Allocator<N, N>,
{
    let n = p.nrows();
    for i in 0..n {
        for j in 0..i {
            let v = 0.5 * (p[(i, j)] + p[(j, i)]);
            p[(i, j)] = v;
            p[(j, i)] = v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn innovation_nll_takes_ln_det_from_the_cholesky_diagonal() {
        // ½ m + Σ ln Lᵢᵢ + (r/2) ln 2π, also where the product of the diagonal under- or
        // overflows.
        for diag in [
            vec![2.0, 3.0],
            vec![1e-200, 1e-200, 3.0],
            vec![1e200, 1e200, 1e-300],
            vec![5e-324, 0.5],
        ] {
            let sum: f64 = diag.iter().map(|l: &f64| l.ln()).sum();
            let want = 0.5 * 1.5 + sum + 0.5 * diag.len() as f64 * LN_2PI;
            let got = innovation_nll(1.5, diag.iter().copied(), diag.len());
            assert!(
                (got - want).abs() <= 1e-14 * want.abs(),
                "{diag:?}: {got} vs {want}"
            );
        }
        assert!(innovation_nll(1.0, [1.0, -1.0].into_iter(), 2).is_nan());
        assert_eq!(
            innovation_nll(1.0, [1.0, 0.0].into_iter(), 2),
            f64::NEG_INFINITY
        );
    }

    fn scalar_sys(r: f64) -> SystemMatrices {
        SystemMatrices {
            a: DMatrix::from_element(1, 1, -1.0),
            b: DMatrix::zeros(1, 0),
            g: DMatrix::from_element(1, 1, 1.0),
            c: DMatrix::from_element(1, 1, 1.0),
            d: DMatrix::zeros(1, 0),
            r: DMatrix::from_element(1, 1, r),
        }
    }

    #[test]
    fn scalar_update_matches_closed_form() {
        let (p, r, x, y) = (2.0, 0.5, 1.0, 3.0);
        let mut g = Gaussian::new(DVector::from_element(1, x), DMatrix::from_element(1, 1, p));
        let term = update(&mut g, &scalar_sys(r), &[y], &[]).unwrap();
        let s = p + r;
        let k = p / s;
        assert!((g.x[0] - (x + k * (y - x))).abs() < 1e-15);
        assert!((g.p[(0, 0)] - (1.0 - k) * p).abs() < 1e-15);
        let nll = 0.5 * (y - x).powi(2) / s + 0.5 * s.ln() + 0.5 * LN_2PI;
        assert!((term.nll - nll).abs() < 1e-15);
    }

    #[test]
    fn joseph_update_keeps_covariance_symmetric_positive() {
        let sys = SystemMatrices {
            a: DMatrix::zeros(3, 3),
            b: DMatrix::zeros(3, 0),
            g: DMatrix::zeros(3, 1),
            c: DMatrix::from_row_slice(2, 3, &[1.0, 0.0, 1.0, 0.0, 260.6, 0.0]),
            d: DMatrix::zeros(2, 0),
            r: DMatrix::from_diagonal_element(2, 2, 1e-12),
        };
        let p =
            DMatrix::from_row_slice(3, 3, &[1e-4, 1e-6, 0.0, 1e-6, 1e-4, 2e-6, 0.0, 2e-6, 1e-4]);
        let mut g = Gaussian::new(DVector::zeros(3), p);
        for _ in 0..50 {
            update(&mut g, &sys, &[1e-3, 2e-3], &[]).unwrap();
        }
        assert_eq!(g.p, g.p.transpose());
        let eig = g.p.clone().symmetric_eigen().eigenvalues;
        assert!(eig.iter().all(|&v| v > -1e-18), "{eig}");
    }

    #[test]
    fn non_positive_s_is_reported() {
        let mut g = Gaussian::new(DVector::zeros(1), DMatrix::from_element(1, 1, 0.0));
        let e = update(&mut g, &scalar_sys(0.0), &[1.0], &[]).unwrap_err();
        assert_eq!(e, FilterError::NotPositiveDefinite);
        let mut g = Gaussian::new(DVector::zeros(1), DMatrix::from_element(1, 1, 1.0));
        assert_eq!(
            update(&mut g, &scalar_sys(1.0), &[f64::NAN], &[]).unwrap_err(),
            FilterError::NonFinite
        );
    }
}
