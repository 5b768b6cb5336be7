//! The window negative log-likelihood (paper eqs. 5–6, SPEC §3).
//!
//! NLL(p) = Σ_k ½ rₖᵀ Sₖ⁻¹ rₖ + ½ ln det Sₖ + (r/2) ln 2π over the window's measurements, where
//! rₖ and Sₖ are the innovations and their covariances of a Kalman filter run with the candidate
//! p from a window prior. The filter may start before the window (a lead-in, for the `refilter`
//! prior); only the innovations from `nll_from` on enter the sum.

use nalgebra::{DMatrix, DVector};

use crate::discretize::{dt_key, Discrete, Discretizer, Hold};
use crate::filter::{self, FilterError, Gaussian};
use crate::model::{Model, SystemMatrices};

/// The samples a window filter runs over, as flat slices (sample-major).
#[derive(Debug, Clone, Copy)]
pub struct Span<'a> {
    /// Sample times t₀ < t₁ < …, seconds.
    pub t: &'a [f64],
    /// Inputs in force at each sample time (held until the next sample), len·m.
    pub u: &'a [f64],
    /// Measurements, len·r.
    pub y: &'a [f64],
    /// Index of the first sample whose innovation enters the NLL (0 = all).
    pub nll_from: usize,
}

impl Span<'_> {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.t.len()
    }
    /// Whether the span has no samples.
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }
}

/// The state the window filter starts from.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowPrior {
    /// The Gaussian the filter starts from.
    pub state: Gaussian,
    /// `None`: `state` is already the predicted prior of the span's first sample (no time update
    /// before it). `Some((t, u))`: `state` is a filtered estimate at time `t`, predicted to the
    /// first sample with the candidate p and the input `u` in force at `t`.
    pub predict_from: Option<(f64, DVector<f64>)>,
}

impl WindowPrior {
    /// The model's (x0, P0) as the predicted prior of the stream's first sample.
    pub fn initial(model: &Model) -> Self {
        WindowPrior {
            state: Gaussian::new(model.x0.clone(), model.p0.clone()),
            predict_from: None,
        }
    }
}

/// Everything the filter produced over a span, for the smoother and the published state.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trace {
    /// Predicted estimates x⁻ₖ, P⁻ₖ.
    pub predicted: Vec<Gaussian>,
    /// Filtered estimates xₖ, Pₖ.
    pub filtered: Vec<Gaussian>,
    /// The transition Φ used to predict sample k from k − 1 (index 0: from the prior).
    pub phi: Vec<nalgebra::DMatrix<f64>>,
}

/// Evaluates window NLLs of one model; owns the discretisation cache and scratch space.
#[derive(Debug, Clone)]
pub struct WindowLikelihood {
    discretizer: Discretizer,
    sys: SystemMatrices,
    scratch: Vec<f64>,
    /// Discretisations at the current candidate p, one per distinct dt of the span: the first
    /// `used` entries (the storage of the others is kept for the next pass).
    steps: Vec<(i64, Discrete)>,
    /// How many entries of `steps` (and of `dsteps`, after a gradient pass) the pass uses.
    used: usize,
    /// ∂(A, B, G, C, D, R)/∂pᵢ at the current candidate p.
    dsys: Vec<SystemMatrices>,
    /// ∂(Φ, Γ, Qd)/∂pᵢ per distinct dt, parallel to `steps`.
    dsteps: Vec<Vec<Discrete>>,
    /// No derivatives, parallel to `steps`: what a value-only pass hands the kernel.
    no_dsteps: Vec<Vec<Discrete>>,
    /// Sensitivities ∂x/∂pᵢ and ∂P/∂pᵢ of the filter's state.
    dx: Vec<DVector<f64>>,
    dp: Vec<DMatrix<f64>>,
    /// How the input moves between samples.
    hold: Hold,
    /// Use the heap-matrix path even where a stack-sized kernel exists (tests, benchmarks).
    heap_only: bool,
}

impl WindowLikelihood {
    /// A likelihood evaluator for `model`.
    pub fn new(model: &Model) -> Self {
        WindowLikelihood {
            discretizer: Discretizer::new(!model.dependence().a),
            sys: model.matrices(&model.initial()),
            scratch: Vec::new(),
            steps: Vec::new(),
            used: 0,
            dsys: vec![],
            dsteps: vec![],
            no_dsteps: vec![],
            dx: vec![],
            dp: vec![],
            hold: Hold::Zoh,
            heap_only: false,
        }
    }

    /// The same evaluator, always on the heap-matrix path (to test and time the static kernel
    /// against it).
    pub fn heap_only(mut self) -> Self {
        self.heap_only = true;
        self
    }

    /// The same evaluator with input hold `hold`.
    pub fn with_hold(mut self, hold: Hold) -> Self {
        self.hold = hold;
        self
    }

    /// Whether [`WindowLikelihood::nll_grad`] is exact for `model` (symbolic derivatives of the
    /// model and a parameter-free A); otherwise callers use difference gradients.
    pub fn has_exact_gradient(model: &Model) -> bool {
        model.has_derivatives() && !model.dependence().a
    }

    /// The window NLL and its gradient by p (in `grad`), by forward sensitivities of the filter:
    /// one pass carries ∂x/∂pᵢ and ∂P/∂pᵢ through every predict and update.
    ///
    /// With `fisher`, also accumulates the window's expected (Fisher) information at p,
    /// I_ij = Σ_k ∂rₖᵀ S⁻¹ ∂rₖ (i, j) + ½ tr(S⁻¹ ∂Sᵢ S⁻¹ ∂Sⱼ) over the NLL's samples, whose
    /// inverse is the Cramér–Rao bound of the window.
    ///
    /// Requires [`WindowLikelihood::has_exact_gradient`].
    pub fn nll_grad(
        &mut self,
        model: &Model,
        p: &[f64],
        prior: &WindowPrior,
        span: Span<'_>,
        grad: &mut [f64],
        mut fisher: Option<&mut DMatrix<f64>>,
    ) -> Result<f64, FilterError> {
        if let Some(f) = fisher.as_deref_mut() {
            *f = DMatrix::zeros(p.len(), p.len());
        }
        let mut sens: Vec<(DVector<f64>, DMatrix<f64>)> = Vec::new();
        let k = p.len();
        let (n, m, r) = (model.n(), model.m(), model.r());
        model.matrices_into(p, &mut self.scratch, &mut self.sys);
        if self.dsys.len() != k {
            self.dsys = vec![self.sys.clone(); k];
        }
        for i in 0..k {
            model.derivatives_into(p, i, &mut self.scratch, &mut self.dsys[i]);
        }
        self.used = 0;
        if !self.heap_only {
            // Discretise every distinct interval of the span once, then run the stack kernel.
            if let Some((t, _)) = &prior.predict_from {
                if let Some(&t0) = span.t.first() {
                    self.discrete_with_derivatives(dt_key(t0 - t), k);
                }
            }
            for w in span.t.windows(2) {
                self.discrete_with_derivatives(dt_key(w[1] - w[0]), k);
            }
            let pass = crate::kernel::Pass {
                sys: &self.sys,
                dsys: &self.dsys,
                steps: &self.steps[..self.used],
                dsteps: &self.dsteps[..self.used],
                prior,
                span,
                hold: self.hold,
            };
            if let Some(res) =
                crate::kernel::dispatch((n, m, r), &pass, grad, fisher.as_deref_mut(), None)
            {
                return res;
            }
        }
        self.dx = vec![DVector::zeros(n); k];
        self.dp = vec![DMatrix::zeros(n, n); k];
        grad.iter_mut().for_each(|g| *g = 0.0);
        let mut state = prior.state.clone();
        let mut nll = 0.0;
        for step in 0..span.len() {
            let from = if step == 0 {
                prior.predict_from.as_ref().map(|(t, u)| (*t, u.as_slice()))
            } else {
                Some((span.t[step - 1], &span.u[(step - 1) * m..step * m]))
            };
            if let Some((t_prev, u_prev)) = from {
                let key = dt_key(span.t[step] - t_prev);
                let idx = self.discrete_with_derivatives(key, k);
                let d = &self.steps[idx].1;
                let dd = &self.dsteps[idx];
                let uv = DVector::from_column_slice(u_prev);
                let u_next = DVector::from_column_slice(&span.u[step * m..(step + 1) * m]);
                let phi_t = d.phi.transpose();
                for i in 0..k {
                    // ∂x⁻ = ∂Φ x + Φ ∂x + ∂Γ u;  ∂P⁻ = ∂Φ P Φᵀ + Φ ∂P Φᵀ + Φ P ∂Φᵀ + ∂Qd.
                    let mut dxi = &dd[i].phi * &state.x + &d.phi * &self.dx[i];
                    if m > 0 {
                        dxi += &dd[i].gamma * &uv;
                        if self.hold == Hold::Foh {
                            dxi += &dd[i].lambda * (&u_next - &uv);
                        }
                    }
                    let dphi_p_phit = &dd[i].phi * &state.p * &phi_t;
                    let mut dpi = &d.phi * &self.dp[i] * &phi_t
                        + &dphi_p_phit
                        + dphi_p_phit.transpose()
                        + &dd[i].qd;
                    filter::symmetrise(&mut dpi);
                    self.dx[i] = dxi;
                    self.dp[i] = dpi;
                }
                filter::predict_hold(&mut state, d, self.hold, u_prev, u_next.as_slice());
            }
            let y = DVector::from_column_slice(&span.y[step * r..(step + 1) * r]);
            let u = DVector::from_column_slice(&span.u[step * m..(step + 1) * m]);
            let c = &self.sys.c;
            let mut innov = &y - c * &state.x;
            if m > 0 {
                innov -= &self.sys.d * &u;
            }
            let pct = &state.p * c.transpose();
            let s_mat = c * &pct + &self.sys.r;
            let chol = s_mat
                .clone()
                .cholesky()
                .ok_or(FilterError::NotPositiveDefinite)?;
            let s_inv_r = chol.solve(&innov);
            let term = filter::innovation_nll(
                innov.dot(&s_inv_r),
                chol.l_dirty().diagonal().iter().copied(),
                r,
            );
            if !term.is_finite() {
                return Err(FilterError::NonFinite);
            }
            let gain = chol.solve(&pct.transpose()).transpose(); // K = P⁻Cᵀ S⁻¹
            let counts = step >= span.nll_from;
            sens.clear();
            for i in 0..k {
                let ds = &self.dsys[i];
                // ∂r = −∂C x − C ∂x − ∂D u;  ∂S = ∂C P Cᵀ + C ∂P Cᵀ + C P ∂Cᵀ + ∂R.
                let mut dr = -(&ds.c * &state.x) - c * &self.dx[i];
                if m > 0 {
                    dr -= &ds.d * &u;
                }
                let dc_pct = &ds.c * &pct;
                let dsi = &dc_pct + dc_pct.transpose() + c * &self.dp[i] * c.transpose() + &ds.r;
                if counts {
                    // ∂(½ rᵀS⁻¹r + ½ ln det S) = (S⁻¹r)ᵀ∂r − ½ (S⁻¹r)ᵀ ∂S (S⁻¹r) + ½ tr(S⁻¹ ∂S).
                    let tr = chol.solve(&dsi).trace();
                    grad[i] += s_inv_r.dot(&dr) - 0.5 * s_inv_r.dot(&(&dsi * &s_inv_r)) + 0.5 * tr;
                    if fisher.is_some() {
                        sens.push((dr.clone(), dsi.clone()));
                    }
                }
                // ∂K = (∂P Cᵀ + P ∂Cᵀ − K ∂S) S⁻¹.
                let rhs = &self.dp[i] * c.transpose() + &state.p * ds.c.transpose() - &gain * &dsi;
                let dk = chol.solve(&rhs.transpose()).transpose();
                // ∂x⁺ = ∂x + ∂K r + K ∂r;  ∂P⁺ = ∂P − ∂K S Kᵀ − K ∂S Kᵀ − K S ∂Kᵀ.
                self.dx[i] += &dk * &innov + &gain * &dr;
                let dk_s_kt = &dk * &s_mat * gain.transpose();
                let mut dpi =
                    &self.dp[i] - &dk_s_kt - dk_s_kt.transpose() - &gain * &dsi * gain.transpose();
                filter::symmetrise(&mut dpi);
                self.dp[i] = dpi;
            }
            if counts {
                nll += term;
                if let Some(f) = fisher.as_deref_mut() {
                    let s_inv: Vec<(DVector<f64>, DMatrix<f64>)> = sens
                        .iter()
                        .map(|(dr, ds)| (chol.solve(dr), chol.solve(ds)))
                        .collect();
                    for i in 0..k {
                        for j in 0..=i {
                            let v = sens[i].0.dot(&s_inv[j].0)
                                + 0.5 * (&s_inv[i].1 * &s_inv[j].1).trace();
                            f[(i, j)] += v;
                            if i != j {
                                f[(j, i)] += v;
                            }
                        }
                    }
                }
            }
            filter::update(&mut state, &self.sys, y.as_slice(), u.as_slice())?;
        }
        Ok(nll)
    }

    /// Index into `steps`/`dsteps` of the discretisation and its derivatives for `key`.
    fn discrete_with_derivatives(&mut self, key: i64, k: usize) -> usize {
        if let Some(i) = self.find(key) {
            return i;
        }
        let i = self.next_slot(key);
        let (n, m) = (self.sys.a.nrows(), self.sys.b.ncols());
        if self.dsteps.len() <= i {
            self.dsteps.resize(i + 1, Vec::new());
        }
        let dd = &mut self.dsteps[i];
        if dd.len() != k {
            dd.resize(k, Discrete::zeros(n, m));
        }
        for (j, out) in dd.iter_mut().enumerate() {
            self.discretizer
                .derivative_into(&self.sys, &self.dsys[j], key, out);
        }
        i
    }

    /// Index among the used entries of `steps` of the interval `key`.
    fn find(&self, key: i64) -> Option<usize> {
        self.steps[..self.used].iter().position(|(k, _)| *k == key)
    }

    /// Discretises the interval `key` at the current p into the next entry of `steps`, reusing
    /// its storage; returns its index.
    fn next_slot(&mut self, key: i64) -> usize {
        let i = self.used;
        if self.steps.len() == i {
            let (n, m) = (self.sys.a.nrows(), self.sys.b.ncols());
            self.steps.push((key, Discrete::zeros(n, m)));
        }
        let (k, d) = &mut self.steps[i];
        *k = key;
        self.discretizer.discretize_into(&self.sys, key, d);
        self.used += 1;
        i
    }

    /// The model's matrices at the last evaluated p.
    pub fn matrices(&self) -> &SystemMatrices {
        &self.sys
    }

    fn discrete(&mut self, key: i64) -> &Discrete {
        let i = match self.find(key) {
            Some(i) => i,
            None => self.next_slot(key),
        };
        &self.steps[i].1
    }

    /// The window NLL at parameter point `p`; fills `trace` when given.
    ///
    /// Returns an error when the filter meets a non-positive-definite S or a non-finite value:
    /// to the optimiser that is an infeasible point.
    pub fn nll(
        &mut self,
        model: &Model,
        p: &[f64],
        prior: &WindowPrior,
        span: Span<'_>,
        mut trace: Option<&mut Trace>,
    ) -> Result<f64, FilterError> {
        model.matrices_into(p, &mut self.scratch, &mut self.sys);
        self.used = 0;
        let m = model.m();
        let r = model.r();
        if !self.heap_only {
            // The value (and trace) alone: the stack kernel with no parameter sensitivities.
            if let Some((t, _)) = &prior.predict_from {
                if let Some(&t0) = span.t.first() {
                    self.discrete(dt_key(t0 - t));
                }
            }
            for w in span.t.windows(2) {
                self.discrete(dt_key(w[1] - w[0]));
            }
            if self.no_dsteps.len() < self.used {
                self.no_dsteps.resize(self.used, Vec::new());
            }
            let pass = crate::kernel::Pass {
                sys: &self.sys,
                dsys: &[],
                steps: &self.steps[..self.used],
                dsteps: &self.no_dsteps[..self.used],
                prior,
                span,
                hold: self.hold,
            };
            if let Some(res) = crate::kernel::dispatch(
                (model.n(), m, r),
                &pass,
                &mut [],
                None,
                trace.as_deref_mut(),
            ) {
                return res;
            }
        }
        if let Some(tr) = trace.as_deref_mut() {
            tr.predicted.clear();
            tr.filtered.clear();
            tr.phi.clear();
        }
        let mut state = prior.state.clone();
        let mut nll = 0.0;
        for k in 0..span.len() {
            let from = if k == 0 {
                prior.predict_from.as_ref().map(|(t, u)| (*t, u.as_slice()))
            } else {
                Some((span.t[k - 1], &span.u[(k - 1) * m..k * m]))
            };
            if let Some((t_prev, u_prev)) = from {
                let key = dt_key(span.t[k] - t_prev);
                let hold = self.hold;
                let d = self.discrete(key);
                filter::predict_hold(&mut state, d, hold, u_prev, &span.u[k * m..(k + 1) * m]);
                if let Some(tr) = trace.as_deref_mut() {
                    tr.phi.push(d.phi.clone());
                }
            } else if let Some(tr) = trace.as_deref_mut() {
                tr.phi
                    .push(nalgebra::DMatrix::identity(state.x.len(), state.x.len()));
            }
            if let Some(tr) = trace.as_deref_mut() {
                tr.predicted.push(state.clone());
            }
            let term = filter::update(
                &mut state,
                &self.sys,
                &span.y[k * r..(k + 1) * r],
                &span.u[k * m..(k + 1) * m],
            )?;
            if k >= span.nll_from {
                nll += term.nll;
            }
            if let Some(tr) = trace.as_deref_mut() {
                tr.filtered.push(state.clone());
            }
        }
        Ok(nll)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testdata::{case_data, json_matrix};
    use nalgebra::DMatrix;

    #[test]
    fn nll_matches_reference_checkpoints() {
        let model = Model::from_json(crate::testdata::ROBOT, "robot-joint.json").unwrap();
        let refs: serde_json::Value =
            serde_json::from_str(include_str!("../../../tests/data/reference_values.json"))
                .unwrap();
        let mut lik = WindowLikelihood::new(&model);
        let mut worst: f64 = 0.0;
        let mut count = 0;
        for c in refs["nll_checkpoints"].as_array().unwrap() {
            let case = c["case"].as_str().unwrap();
            let data = case_data(case);
            let s = c["window_samples"][0].as_u64().unwrap() as usize;
            let m_end = c["M"].as_u64().unwrap() as usize;
            let pr = &c["prior"];
            let mean = DVector::from_vec(serde_json::from_value(pr["mean"].clone()).unwrap());
            let cov: DMatrix<f64> = json_matrix(&pr["cov"]);
            let prior = match pr["kind"].as_str().unwrap() {
                "predicted_at_first_sample" => WindowPrior {
                    state: Gaussian::new(mean, cov),
                    predict_from: None,
                },
                _ => {
                    let u_prev = pr["u_prev"].as_f64().unwrap();
                    assert_eq!(u_prev, data.u[s - 1]);
                    WindowPrior {
                        state: Gaussian::new(mean, cov),
                        predict_from: Some((data.t[s - 1], DVector::from_element(1, u_prev))),
                    }
                }
            };
            let span = Span {
                t: &data.t[s..=m_end],
                u: &data.u[s..=m_end],
                y: &data.y[2 * s..2 * (m_end + 1)],
                nll_from: 0,
            };
            for pt in c["points"].as_array().unwrap() {
                let p = [pt["theta"].as_f64().unwrap(), pt["sigma"].as_f64().unwrap()];
                let expected = pt["nll_numpy"].as_f64().unwrap();
                let got = lik.nll(&model, &p, &prior, span, None).unwrap();
                let rel = (got - expected).abs() / expected.abs();
                assert!(
                    rel < 1e-9,
                    "case {case} M {m_end} p {p:?}: {got} vs {expected} ({rel:e})"
                );
                worst = worst.max(rel);
                count += 1;
            }
        }
        assert_eq!(count, 48);
        eprintln!("worst relative NLL difference over {count} points: {worst:e}");
    }

    #[test]
    fn gradient_matches_central_differences() {
        let model = Model::from_json(crate::testdata::ROBOT, "robot-joint.json").unwrap();
        assert!(WindowLikelihood::has_exact_gradient(&model));
        let data = case_data("a");
        let mut lik = WindowLikelihood::new(&model);
        for (s, prior_from) in [(0usize, false), (120, true)] {
            let prior = if prior_from {
                WindowPrior {
                    state: Gaussian::new(
                        DVector::from_column_slice(&data.x.as_ref().unwrap()[4 * (s - 1)..4 * s]),
                        DMatrix::identity(4, 4) * 1e-6,
                    ),
                    predict_from: Some((data.t[s - 1], DVector::from_element(1, data.u[s - 1]))),
                }
            } else {
                WindowPrior::initial(&model)
            };
            let e = s + 60;
            let span = Span {
                t: &data.t[s..e],
                u: &data.u[s..e],
                y: &data.y[2 * s..2 * e],
                nll_from: 30,
            };
            for p in [[1.0, 1.0], [1.4, 7.0], [0.3, 0.9]] {
                let mut g = [0.0; 2];
                let f = lik
                    .nll_grad(&model, &p, &prior, span, &mut g, None)
                    .unwrap();
                let f0 = lik.nll(&model, &p, &prior, span, None).unwrap();
                assert!((f - f0).abs() <= 1e-12 * f0.abs(), "value {f} vs {f0}");
                for i in 0..2 {
                    let h = 1e-6 * p[i];
                    let (mut lo, mut hi) = (p, p);
                    lo[i] -= h;
                    hi[i] += h;
                    let fd = (lik.nll(&model, &hi, &prior, span, None).unwrap()
                        - lik.nll(&model, &lo, &prior, span, None).unwrap())
                        / (2.0 * h);
                    assert!(
                        (g[i] - fd).abs() <= 1e-5 * fd.abs().max(1.0),
                        "s {s} p {p:?} dNLL/dp{i}: {} vs {fd}",
                        g[i]
                    );
                }
            }
        }
    }

    #[test]
    fn stack_kernel_equals_the_heap_path() {
        let model = Model::from_json(crate::testdata::ROBOT, "robot-joint.json").unwrap();
        let data = case_data("b");
        for hold in [Hold::Zoh, Hold::Foh] {
            let mut fast = WindowLikelihood::new(&model).with_hold(hold);
            let mut heap = WindowLikelihood::new(&model).with_hold(hold).heap_only();
            let s = 100;
            let prior = WindowPrior {
                state: Gaussian::new(
                    DVector::from_column_slice(&data.x.as_ref().unwrap()[4 * (s - 1)..4 * s]),
                    DMatrix::identity(4, 4) * 1e-6,
                ),
                predict_from: Some((data.t[s - 1], DVector::from_element(1, data.u[s - 1]))),
            };
            let span = Span {
                t: &data.t[s..s + 20],
                u: &data.u[s..s + 20],
                y: &data.y[2 * s..2 * (s + 20)],
                nll_from: 10,
            };
            let v1 = fast.nll(&model, &[0.7, 2.0], &prior, span, None).unwrap();
            let v2 = heap.nll(&model, &[0.7, 2.0], &prior, span, None).unwrap();
            assert!((v1 - v2).abs() <= 1e-12 * v2.abs(), "{v1} vs {v2}");
            let (mut g1, mut g2) = ([0.0; 2], [0.0; 2]);
            let (mut f1, mut f2) = (DMatrix::zeros(2, 2), DMatrix::zeros(2, 2));
            let a = fast
                .nll_grad(&model, &[0.7, 2.0], &prior, span, &mut g1, Some(&mut f1))
                .unwrap();
            let b = heap
                .nll_grad(&model, &[0.7, 2.0], &prior, span, &mut g2, Some(&mut f2))
                .unwrap();
            assert!((a - b).abs() <= 1e-12 * b.abs(), "{a} vs {b}");
            for i in 0..2 {
                assert!(
                    (g1[i] - g2[i]).abs() <= 1e-9 * g2[i].abs().max(1.0),
                    "{g1:?} vs {g2:?}"
                );
            }
            assert!((&f1 - &f2).amax() <= 1e-9 * f2.amax(), "{f1} vs {f2}");
        }
    }

    #[test]
    fn fisher_information_matches_the_closed_form() {
        // y_k = d·u + v_k, v_k ~ N(0, r), no dynamics or process noise: the N innovations are
        // i.i.d. N(0, r) at the truth, so I = diag(N u²/r, N/(2r²)).
        let text = r#"{"name": "gain", "states": ["x"], "inputs": ["u"], "outputs": ["y"],
            "parameters": {"d": {"nominal": 2, "initial": 1}, "r": {"nominal": 0.5, "initial": 1, "positive": true}},
            "A": [[0]], "B": [[0]], "G": [[0]], "C": [[0]], "D": [["d"]], "R": [["r"]],
            "x0": [0], "P0": [[0]]}"#;
        let model = Model::from_json(text, "gain.json").unwrap();
        let n = 25;
        let t: Vec<f64> = (0..n).map(|k| k as f64 * 0.1).collect();
        let u = vec![1.5; n];
        let y: Vec<f64> = (0..n).map(|k| 3.0 + 0.1 * (k as f64).sin()).collect();
        let mut lik = WindowLikelihood::new(&model);
        let prior = WindowPrior::initial(&model);
        let span = Span {
            t: &t,
            u: &u,
            y: &y,
            nll_from: 5,
        };
        let mut info = DMatrix::zeros(2, 2);
        let mut g = [0.0; 2];
        lik.nll_grad(&model, &[2.0, 0.5], &prior, span, &mut g, Some(&mut info))
            .unwrap();
        let used = (n - 5) as f64;
        assert!(
            (info[(0, 0)] - used * 1.5 * 1.5 / 0.5).abs() < 1e-9,
            "{info}"
        );
        assert!((info[(1, 1)] - used / (2.0 * 0.25)).abs() < 1e-9, "{info}");
        assert!(
            info[(0, 1)].abs() < 1e-12 && info[(1, 0)].abs() < 1e-12,
            "{info}"
        );
    }

    #[test]
    fn lead_in_samples_do_not_enter_the_nll() {
        let model = Model::from_json(crate::testdata::ROBOT, "robot-joint.json").unwrap();
        let data = case_data("a");
        let mut lik = WindowLikelihood::new(&model);
        let prior = WindowPrior::initial(&model);
        let p = [1.0, 1.0];
        let span = |from| Span {
            t: &data.t[..20],
            u: &data.u[..20],
            y: &data.y[..40],
            nll_from: from,
        };
        let mut trace = Trace::default();
        let all = lik
            .nll(&model, &p, &prior, span(0), Some(&mut trace))
            .unwrap();
        let tail = lik.nll(&model, &p, &prior, span(10), None).unwrap();
        // Recompute the tail from the filtered state at sample 9: it must be the same sum.
        let prior9 = WindowPrior {
            state: trace.filtered[9].clone(),
            predict_from: Some((data.t[9], DVector::from_element(1, data.u[9]))),
        };
        let rest = Span {
            t: &data.t[10..20],
            u: &data.u[10..20],
            y: &data.y[20..40],
            nll_from: 0,
        };
        let direct = lik.nll(&model, &p, &prior9, rest, None).unwrap();
        assert!(
            (tail - direct).abs() < 1e-12 * direct.abs(),
            "{tail} vs {direct}"
        );
        assert!(
            (all - tail).abs() > 1.0,
            "the lead-in's terms are left out: {all} vs {tail}"
        );
        assert_eq!(trace.filtered.len(), 20);
    }
}
