//! Model adequacy at p̂: does the model, at the window's own estimate, explain the window's data?
//!
//! Under the model, the window filter's standardised innovations εₖ = Lₖ⁻¹ rₖ (Sₖ = Lₖ Lₖᵀ, one
//! per sample, r components) are independent standard normal vectors. Two tests look at the N
//! samples of a window at p̂, each at its own level `alpha_model`:
//!
//! - **NIS** (normalised innovation squared): Σₖ ‖εₖ‖² against χ² with N·r degrees of freedom,
//!   two-sided (too large: the data vary more than the model says; too small: less). The
//!   degrees of freedom are N·r, not N·r − k for the k fitted parameters: measured on healthy
//!   windows of the robot joint at p̂ (`tests::nis_at_the_estimate_is_chi_square_n_r`), the NIS
//!   has the mean N·r and a spread at most χ²'s, so N·r keeps each tail at or below α.
//! - **Whiteness** per output: the Ljung–Box portmanteau statistic of that output's component
//!   of εₖ, Q = n(n+2) Σ_{h=1}^{H} ρ̂ₕ² / (n − h), against χ²_H. The autocorrelations ρ̂ₕ are taken
//!   about the model's mean 0 (not the sample mean: a bias in the innovations is a misfit too).
//!   The lags: H = 2 at every N ≥ 3 (1 at N = 2). Two is the most lags whose χ²_H tail holds at
//!   α = 1e-3 on windows this short: on white noise (200 000 series each) the rejection rate
//!   at α = 1e-3 is 0.97 α (N = 10), 1.21 α (N = 30), 1.09 α (N = 50), 1.18 α (N = 100) with
//!   two lags, but 1.4–1.9 α with three and 4.0 α with the common ⌊N/5⌋ = 6 at N = 30: the
//!   statistic's tail is heavier than χ²'s, the more so the more lags. Two lags see the
//!   correlations that a misfit of the model's dynamics leaves at the sampling rate (a mode
//!   aliased to a period of a few samples, a lag in a sensor). The component of output j is the
//!   innovation of that output given the outputs before it (the Cholesky order of the outputs).
//!
//! The window is `adequate` when no test rejects. A model that is wrong in a way that a change of
//! its parameters absorbs (a constant in B that the fitted θ scales) stays adequate: these tests
//! see only what p̂ cannot explain.

use statrs::distribution::{ChiSquared, ContinuousCDF};

/// Default level of each adequacy test.
pub const DEFAULT_ALPHA_MODEL: f64 = 1e-3;

/// The Ljung–Box lags H of a window of 3 or more samples (see the module docs).
pub const LAGS: usize = 2;

/// One test's outcome.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TestResult {
    /// The statistic.
    pub statistic: f64,
    /// Its χ² degrees of freedom (the lags H for Ljung–Box).
    pub dof: usize,
    /// The p-value.
    pub p_value: f64,
    /// Whether it rejects the model at the level it was run at.
    pub rejects: bool,
}

/// The adequacy of a window's model at p̂.
#[derive(Debug, Clone, PartialEq)]
pub struct Adequacy {
    /// The level of each test.
    pub alpha: f64,
    /// The normalised innovation squared against χ²_{N·r}.
    pub nis: TestResult,
    /// Ljung–Box whiteness, one per output in the model's order.
    pub whiteness: Vec<TestResult>,
    /// No test rejects.
    pub adequate: bool,
}

impl Adequacy {
    /// Tests the standardised innovations `e` of a window (sample-major, `r` per sample) at
    /// level `alpha`. `None` when there is no whole sample.
    // Out of line so that a profile attributes the step's parts (scripts/callgrind-parts.py).
    #[inline(never)]
    pub fn assess(e: &[f64], r: usize, alpha: f64) -> Option<Adequacy> {
        if r == 0 || e.len() < r {
            return None;
        }
        let n = e.len() / r;
        let e = &e[..n * r];
        let nis = nis_test(e, n * r, alpha);
        let whiteness: Vec<TestResult> = (0..r)
            .map(|j| ljung_box(e.iter().skip(j).step_by(r).copied(), n, alpha))
            .collect();
        let adequate = !nis.rejects && whiteness.iter().all(|w| !w.rejects);
        Some(Adequacy {
            alpha,
            nis,
            whiteness,
            adequate,
        })
    }
}

impl Adequacy {
    /// Calls `f` with each test's name (`nis`, `ljung_box.<output index>`) and result: the
    /// names under which a learnt baseline keeps their healthy levels.
    pub fn each(&self, mut f: impl FnMut(&str, &TestResult)) {
        f("nis", &self.nis);
        for (j, w) in self.whiteness.iter().enumerate() {
            f(&format!("ljung_box.{j}"), w);
        }
    }

    /// [`Adequacy::each`] with mutable results; `adequate` is recomputed afterwards.
    pub fn each_mut(&mut self, mut f: impl FnMut(&str, &mut TestResult)) {
        f("nis", &mut self.nis);
        for (j, w) in self.whiteness.iter_mut().enumerate() {
            f(&format!("ljung_box.{j}"), w);
        }
        self.adequate = !self.nis.rejects && self.whiteness.iter().all(|w| !w.rejects);
    }
}

/// The Ljung–Box lags for a series of n values: [`LAGS`], below n (0 when n < 2: no lag to
/// test).
pub fn ljung_box_lags(n: usize) -> usize {
    LAGS.min(n.saturating_sub(1))
}

/// Upper tail P(χ²_dof > x) (1 for dof 0).
pub fn chi2_sf(x: f64, dof: usize) -> f64 {
    match ChiSquared::new(dof as f64) {
        Ok(c) if dof > 0 => c.sf(x.max(0.0)),
        _ => 1.0,
    }
}

/// The NIS test of `e` (all components of the window's standardised innovations, `dof` of them)
/// against χ²_dof, two-sided at `alpha`.
pub fn nis_test(e: &[f64], dof: usize, alpha: f64) -> TestResult {
    let statistic: f64 = e.iter().map(|v| v * v).sum();
    let p_value = match ChiSquared::new(dof as f64) {
        Ok(c) if dof > 0 => (2.0 * c.cdf(statistic).min(c.sf(statistic))).min(1.0),
        _ => 1.0,
    };
    TestResult {
        statistic,
        dof,
        p_value,
        rejects: p_value < alpha,
    }
}

/// The Ljung–Box test of the `n` values of `series` (mean 0 under the model) with
/// [`ljung_box_lags`]`(n)` lags, at `alpha`.
pub fn ljung_box(series: impl Iterator<Item = f64>, n: usize, alpha: f64) -> TestResult {
    let x: Vec<f64> = series.take(n).collect();
    let n = x.len();
    let lags = ljung_box_lags(n);
    let c0: f64 = x.iter().map(|v| v * v).sum();
    let statistic = if lags == 0 || c0 <= 0.0 {
        0.0
    } else {
        let nf = n as f64;
        (1..=lags)
            .map(|h| {
                let rho = x[h..].iter().zip(&x).map(|(a, b)| a * b).sum::<f64>() / c0;
                rho * rho / (nf - h as f64)
            })
            .sum::<f64>()
            * nf
            * (nf + 2.0)
    };
    let p_value = chi2_sf(statistic, lags);
    TestResult {
        statistic,
        dof: lags,
        p_value,
        rejects: p_value < alpha,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::Xoshiro256PlusPlus;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    #[test]
    fn chi_square_tails_match_their_closed_forms() {
        // χ²₂: P(X > x) = e^{−x/2}; χ²₄: e^{−x/2} (1 + x/2).
        for x in [0.5, 2.0, 9.21, 13.8155] {
            assert!((chi2_sf(x, 2) - (-x / 2.0).exp()).abs() < 1e-12, "{x}");
            let four = (-x / 2.0).exp() * (1.0 + x / 2.0);
            assert!((chi2_sf(x, 4) - four).abs() < 1e-12, "{x}");
        }
        assert_eq!(chi2_sf(5.0, 0), 1.0);
    }

    #[test]
    fn the_lag_rule_at_short_and_long_windows() {
        let lags: Vec<usize> = [0, 1, 2, 4, 5, 10, 30, 49, 50, 100, 1000]
            .iter()
            .map(|&n| ljung_box_lags(n))
            .collect();
        assert_eq!(lags, [0, 0, 1, 2, 2, 2, 2, 2, 2, 2, 2]);
    }

    #[test]
    fn ljung_box_by_hand() {
        // e = 1 0 −1 0 1 0 −1 0 1 0 (n = 10, H = 2): Σe² = 5, lag 1 products all 0, lag 2: −4
        // → ρ̂₁ = 0, ρ̂₂ = −0.8, Q = 10·12·(0.64/8) = 9.6, p = e^{−4.8} (χ²₂).
        let e = [1.0, 0.0, -1.0, 0.0, 1.0, 0.0, -1.0, 0.0, 1.0, 0.0];
        let t = ljung_box(e.iter().copied(), 10, 1e-3);
        assert!((t.statistic - 9.6).abs() < 1e-12, "{t:?}");
        assert_eq!(t.dof, 2);
        assert!((t.p_value - (-4.8f64).exp()).abs() < 1e-12);
        assert!(!t.rejects);
        assert!(ljung_box(e.iter().copied(), 10, 0.01).rejects);
        // About 0, not the sample mean: a constant series is maximally autocorrelated.
        let c = ljung_box(std::iter::repeat(0.3), 10, 1e-3);
        let by_hand = 10.0 * 12.0 * ((0.9f64).powi(2) / 9.0 + (0.8f64).powi(2) / 8.0);
        assert!((c.statistic - by_hand).abs() < 1e-12, "{c:?}");
        // A zero series has no autocorrelation to test.
        assert_eq!(ljung_box(std::iter::repeat(0.0), 10, 1e-3).p_value, 1.0);
    }

    #[test]
    fn nis_by_hand_and_both_tails() {
        // Two samples of two outputs: Σε² = 1 + 4 + 0 + 1 = 6 against χ²₄:
        // P(X ≤ 6) = 1 − e^{−3}·4 = 0.80085, two-sided p = 2·(1 − 0.80085) = 0.39830.
        let e = [1.0, 2.0, 0.0, -1.0];
        let a = Adequacy::assess(&e, 2, 0.05).unwrap();
        assert_eq!((a.nis.statistic, a.nis.dof), (6.0, 4));
        assert!((a.nis.p_value - 2.0 * 4.0 * (-3.0f64).exp()).abs() < 1e-12);
        // n = 2: one lag per output; output 0 = (1, 0): ρ̂₁ = 0.
        assert_eq!(a.whiteness[0].dof, 1);
        assert_eq!(a.whiteness[0].statistic, 0.0);
        assert!(a.adequate);
        // Too small is rejected as well as too large.
        let tiny = nis_test(&[1e-3; 20], 20, 1e-3);
        assert!(tiny.rejects && tiny.p_value < 1e-30, "{tiny:?}");
        let big = nis_test(&[3.0; 20], 20, 1e-3);
        assert!(big.rejects && !Adequacy::assess(&[3.0; 20], 2, 1e-3).unwrap().adequate);
        assert!(Adequacy::assess(&[1.0], 2, 1e-3).is_none());
    }

    /// Rejection rate of each test on white standard normal innovations, N = 10 and 30, r = 2,
    /// 40 000 windows each: the NIS within 4 binomial standard deviations of α at α = 0.05, 0.01
    /// and 1e-3; Ljung–Box (two lags) never above α + 4 sd (measured 0.75–1.12 α at 1e-3: at
    /// N = 10 the statistic is bounded, its tail lighter than χ²'s).
    #[test]
    fn the_tests_are_calibrated_on_white_noise() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(14);
        let windows = 40_000;
        let mut rates = vec![];
        for n in [10usize, 30] {
            let mut e = vec![0.0; 2 * n];
            let alphas = [0.05, 0.01, 1e-3];
            let (mut nis, mut lb) = ([0usize; 3], [0usize; 3]);
            for _ in 0..windows {
                for v in e.iter_mut() {
                    *v = StandardNormal.sample(&mut rng);
                }
                let a = Adequacy::assess(&e, 2, 1.0).unwrap();
                for (i, &alpha) in alphas.iter().enumerate() {
                    nis[i] += (a.nis.p_value < alpha) as usize;
                    lb[i] += (a.whiteness[0].p_value < alpha) as usize;
                }
            }
            for (i, &alpha) in alphas.iter().enumerate() {
                let sd = (alpha * (1.0 - alpha) / windows as f64).sqrt();
                let (rn, rl) = (
                    nis[i] as f64 / windows as f64,
                    lb[i] as f64 / windows as f64,
                );
                eprintln!("N = {n}, α = {alpha}: NIS {rn:.5}, Ljung–Box {rl:.5}");
                rates.push((n, alpha, sd, rn, rl));
            }
        }
        for (n, alpha, sd, rn, rl) in rates {
            assert!((rn - alpha).abs() < 4.0 * sd, "NIS N {n} α {alpha}: {rn}");
            assert!(rl < alpha + 4.0 * sd, "LB N {n} α {alpha}: {rl}");
        }
    }
}
