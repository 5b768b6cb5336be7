//! The Rauch–Tung–Striebel smoother over a window (paper eq. 7).
//!
//! From the filter's trace (predicted and filtered estimates, and the Φ of each step):
//! Lₖ = Pₖ Φₖ₊₁ᵀ (P⁻ₖ₊₁)⁻¹, x̂ₖ|M = x̂ₖ + Lₖ (x̂ₖ₊₁|M − x̂⁻ₖ₊₁),
//! Pₖ|M = Pₖ + Lₖ (Pₖ₊₁|M − P⁻ₖ₊₁) Lₖᵀ, backwards from the newest sample M.

use nalgebra::allocator::Allocator;
use nalgebra::{Const, DMatrix, DVector, DefaultAllocator, Dim, Dyn, OMatrix, OVector};

use crate::filter::{symmetrise, Gaussian};
use crate::pass::Trace;

/// Smoothed estimates of the trace's samples `from..` (all of them for `from = 0`).
///
/// P⁻ is factored by Cholesky; where it is not positive definite the smoother falls back to
/// the filtered estimate at that sample (and so on backwards from it). The recursion is written
/// once over nalgebra's dimension types: on stack matrices for small state dimensions, on heap
/// matrices otherwise.
pub fn rts(trace: &Trace, from: usize) -> Vec<Gaussian> {
    let mut out: Vec<Gaussian> = trace.filtered.get(from..).unwrap_or_default().to_vec();
    backward(trace, from, true, &mut |i, x, p| {
        let g = &mut out[i];
        g.x.as_mut_slice().copy_from_slice(x);
        if let Some(p) = p {
            g.p.as_mut_slice().copy_from_slice(p);
        }
    });
    out
}

/// The smoothed means alone of the trace's samples `from..`, in one flat buffer (sample after
/// sample, n numbers each): the mean recursion needs the gains but not the smoothed
/// covariances, so these are skipped; the means are those of [`rts`], bit for bit. What an
/// estimate publishes (`smoothed.x`, [`crate::wire::Rows`] of n).
// Out of line so that a profile attributes the step's parts (scripts/callgrind-parts.py).
#[inline(never)]
pub fn rts_means(trace: &Trace, from: usize) -> Vec<f64> {
    let filtered = trace.filtered.get(from..).unwrap_or_default();
    let n = filtered.first().map_or(0, |g| g.x.len());
    let mut out = Vec::with_capacity(filtered.len() * n);
    for g in filtered {
        out.extend_from_slice(g.x.as_slice());
    }
    backward(trace, from, false, &mut |i, x, _| {
        out[i * n..(i + 1) * n].copy_from_slice(x)
    });
    out
}

/// What [`backward`] hands on: sample index from `from`, smoothed x, smoothed P (column-major).
type Visit<'a> = dyn FnMut(usize, &[f64], Option<&[f64]>) + 'a;

/// [`rts_in`] on stack matrices for state dimensions up to 6, on heap matrices above.
fn backward(trace: &Trace, from: usize, covariances: bool, visit: &mut Visit<'_>) {
    match trace.filtered.first().map_or(0, |g| g.x.len()) {
        1 => rts_in(trace, from, Const::<1>, covariances, visit),
        2 => rts_in(trace, from, Const::<2>, covariances, visit),
        3 => rts_in(trace, from, Const::<3>, covariances, visit),
        4 => rts_in(trace, from, Const::<4>, covariances, visit),
        5 => rts_in(trace, from, Const::<5>, covariances, visit),
        6 => rts_in(trace, from, Const::<6>, covariances, visit),
        n => rts_in(trace, from, Dyn(n), covariances, visit),
    }
}

/// The backward recursion from the newest sample; `visit(i, x, P)` receives the smoothed
/// estimate of sample `from + i` wherever it differs from the filtered one (P only with
/// `covariances`).
fn rts_in<D: Dim>(trace: &Trace, from: usize, n: D, covariances: bool, visit: &mut Visit<'_>)
where
    DefaultAllocator: Allocator<D, D> + Allocator<D>,
{
    let len = trace.filtered.len();
    if len == 0 || from >= len {
        return;
    }
    let mat = |m: &DMatrix<f64>| OMatrix::<f64, D, D>::from_fn_generic(n, n, |i, j| m[(i, j)]);
    let vec = |v: &DVector<f64>| OVector::<f64, D>::from_fn_generic(n, Const::<1>, |i, _| v[i]);
    // Backwards from the newest sample, whose smoothed estimate is the filtered one.
    let last = &trace.filtered[len - 1];
    let mut xs = vec(&last.x);
    let mut ps = covariances.then(|| mat(&last.p));
    for k in (from..len - 1).rev() {
        let filt = &trace.filtered[k];
        let pred = &trace.predicted[k + 1];
        let (fx, fp) = (vec(&filt.x), mat(&filt.p));
        // Lᵀ = (P⁻ₖ₊₁)⁻¹ Φ Pₖ, P⁻ symmetric.
        let Some(chol) = mat(&pred.p).cholesky() else {
            // No gain at this sample: the filtered estimate stands (and seeds the next one).
            xs = fx;
            ps = covariances.then_some(fp);
            continue;
        };
        let phi = mat(&trace.phi[k + 1]);
        // The mean as Pₖ Φᵀ ((P⁻)⁻¹ (x̂ₖ₊₁|M − x̂⁻ₖ₊₁)): one solve for a vector, not for Φ Pₖ.
        let x = &fx + &fp * (phi.transpose() * chol.solve(&(&xs - vec(&pred.x))));
        let p = ps.as_ref().map(|ps| {
            let l = chol.solve(&(&phi * &fp)).transpose();
            let mut p = &fp + &l * (ps - mat(&pred.p)) * l.transpose();
            symmetrise(&mut p);
            p
        });
        visit(k - from, x.as_slice(), p.as_ref().map(|p| p.as_slice()));
        xs = x;
        ps = p;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::likelihood::{Span, WindowLikelihood, WindowPrior};
    use crate::testdata::{case_data, robot};
    use nalgebra::{DMatrix, DVector};

    /// The smoother equals the exact Gaussian conditional of a scalar random walk observed in
    /// noise, computed by solving the joint normal equations.
    #[test]
    fn scalar_random_walk_matches_batch_solution() {
        let text = r#"{"name": "rw", "states": ["x"], "outputs": ["y"],
            "parameters": {"q": {"nominal": 1, "initial": 1, "positive": true}},
            "A": [[0]], "G": [["sqrt(q)"]], "C": [[1]], "R": [[0.5]], "x0": [0], "P0": [[2]]}"#;
        let model = crate::model::Model::from_json(text, "rw.json").unwrap();
        let t = [0.0, 1.0, 2.0, 3.0, 4.0];
        let y = [0.3, -0.2, 0.9, 1.4, 0.8];
        let mut lik = WindowLikelihood::new(&model);
        let prior = WindowPrior::initial(&model);
        let mut trace = Trace::default();
        let span = Span {
            t: &t,
            u: &[],
            y: &y,
            nll_from: 0,
        };
        lik.nll(&model, &[1.0], &prior, span, Some(&mut trace))
            .unwrap();
        let sm = rts(&trace, 0);
        // Joint prior covariance of x_0..x_4: Cov(x_i, x_j) = P0 + q·min(i, j) with dt = 1.
        let n = t.len();
        let k = DMatrix::from_fn(n, n, |i, j| 2.0 + i.min(j) as f64);
        let s = &k + DMatrix::identity(n, n) * 0.5;
        let gain = &k * s.clone().try_inverse().unwrap();
        let mean = &gain * DVector::from_column_slice(&y);
        let cov = &k - &gain * &k;
        for i in 0..n {
            assert!((sm[i].x[0] - mean[i]).abs() < 1e-12, "x {i}");
            assert!((sm[i].p[(0, 0)] - cov[(i, i)]).abs() < 1e-12, "P {i}");
        }
    }

    /// The filter's trace over the first 60 samples of case a at `p`, from (x0, P0).
    fn robot_trace(p: &[f64]) -> Trace {
        let model = robot();
        let data = case_data("a");
        let mut lik = WindowLikelihood::new(&model);
        let mut trace = Trace::default();
        let span = Span {
            t: &data.t[..60],
            u: &data.u[..60],
            y: &data.y[..120],
            nll_from: 0,
        };
        lik.nll(
            &model,
            p,
            &WindowPrior::initial(&model),
            span,
            Some(&mut trace),
        )
        .unwrap();
        trace
    }

    #[test]
    fn the_means_alone_equal_the_full_smoother_bit_for_bit() {
        let trace = robot_trace(&[1.2, 3.0]);
        for from in [0, 30, 59] {
            let full = rts(&trace, from);
            let means = rts_means(&trace, from);
            assert_eq!(means.len(), (60 - from) * 4);
            for (g, m) in full.iter().zip(means.chunks_exact(4)) {
                assert_eq!(g.x.as_slice(), m);
            }
        }
        assert!(rts_means(&trace, 60).is_empty());
    }

    #[test]
    fn smoothing_the_robot_window_reduces_the_error_of_the_flexible_states() {
        let data = case_data("a");
        let trace = robot_trace(&[1.0, 1.0]);
        let sm = rts(&trace, 30);
        assert_eq!(sm.len(), 30);
        let x = data.x.as_ref().unwrap();
        let (mut e_f, mut e_s) = (0.0, 0.0);
        for (i, s) in sm.iter().enumerate() {
            let k = 30 + i;
            e_f += (trace.filtered[k].x[2] - x[4 * k + 2]).powi(2);
            e_s += (s.x[2] - x[4 * k + 2]).powi(2);
            assert!(s.p[(2, 2)] <= trace.filtered[k].p[(2, 2)] * (1.0 + 1e-9));
        }
        assert!(e_s < e_f, "smoothed {e_s} vs filtered {e_f}");
        assert_eq!(sm.last().unwrap(), trace.filtered.last().unwrap());
    }
}
