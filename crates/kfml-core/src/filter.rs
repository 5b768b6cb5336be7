//! The Kalman filter's predict and update steps (paper eqs. 3–4) on a state-and-covariance value.
//!
//! The update factors the innovation covariance S = C P⁻ Cᵀ + R by Cholesky (never inverts it)
//! and uses the Joseph form P = (I − K C) P⁻ (I − K C)ᵀ + K R Kᵀ, symmetrised, so P stays
//! symmetric and positive semi-definite even when K is computed with rounding error.

use nalgebra::{DMatrix, DVector};

use crate::discretize::Discrete;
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
        self.p.diagonal().iter().copied().collect()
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
/// the Cholesky factor L of S (ln det S = 2 ln Π Lᵢᵢ); shared by every filter pass. One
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

/// Time update: x⁻ = Φ x + Γ u, P⁻ = Φ P Φᵀ + Qd (symmetrised), in place.
pub fn predict(state: &mut Gaussian, d: &Discrete, u: &[f64]) {
    let mut x = &d.phi * &state.x;
    if !u.is_empty() {
        x.gemv(1.0, &d.gamma, &DVector::from_column_slice(u), 1.0);
    }
    state.x = x;
    let mut p = &d.phi * &state.p * d.phi.transpose() + &d.qd;
    symmetrise(&mut p);
    state.p = p;
}

/// Time update with a first-order hold: x⁻ = Φ x + Γ u_prev + Λ (u_next − u_prev).
pub fn predict_foh(state: &mut Gaussian, d: &Discrete, u_prev: &[f64], u_next: &[f64]) {
    predict(state, d, u_prev);
    if !u_prev.is_empty() {
        let du = DVector::from_column_slice(u_next) - DVector::from_column_slice(u_prev);
        state.x.gemv(1.0, &d.lambda, &du, 1.0);
    }
}

/// Time update under the given input hold; `u_next` is the input at the step's end.
pub fn predict_hold(
    state: &mut Gaussian,
    d: &Discrete,
    hold: crate::discretize::Hold,
    u_prev: &[f64],
    u_next: &[f64],
) {
    match hold {
        crate::discretize::Hold::Zoh => predict(state, d, u_prev),
        crate::discretize::Hold::Foh => predict_foh(state, d, u_prev, u_next),
    }
}

/// Measurement update with y = C x + D u + v, v ~ N(0, R), in place; returns the NLL term.
pub fn update(
    state: &mut Gaussian,
    sys: &SystemMatrices,
    y: &[f64],
    u: &[f64],
) -> Result<UpdateTerm, FilterError> {
    let r_dim = y.len();
    // Innovation r = y − C x⁻ − D u.
    let mut innovation = DVector::from_column_slice(y) - &sys.c * &state.x;
    if !u.is_empty() {
        innovation.gemv(-1.0, &sys.d, &DVector::from_column_slice(u), 1.0);
    }
    if !innovation.iter().all(|v| v.is_finite()) {
        return Err(FilterError::NonFinite);
    }
    let pct = &state.p * sys.c.transpose(); // P⁻ Cᵀ, n×r
    let s = &sys.c * &pct + &sys.r;
    let chol = s
        .clone()
        .cholesky()
        .ok_or(FilterError::NotPositiveDefinite)?;
    let s_inv_r = chol.solve(&innovation);
    let nll = innovation_nll(
        innovation.dot(&s_inv_r),
        chol.l_dirty().diagonal().iter().copied(),
        r_dim,
    );
    if !nll.is_finite() {
        return Err(FilterError::NonFinite);
    }
    // K = P⁻ Cᵀ S⁻¹, from Kᵀ = S⁻¹ (C P⁻).
    let k = chol.solve(&pct.transpose()).transpose();
    state.x += &k * innovation;
    let n = state.x.len();
    let ikc = DMatrix::identity(n, n) - &k * &sys.c;
    let mut p = &ikc * &state.p * ikc.transpose() + &k * &sys.r * k.transpose();
    symmetrise(&mut p);
    state.p = p;
    Ok(UpdateTerm { nll })
}

/// Replaces P by (P + Pᵀ)/2.
pub fn symmetrise(p: &mut DMatrix<f64>) {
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
