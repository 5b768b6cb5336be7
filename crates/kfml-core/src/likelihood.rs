//! The window negative log-likelihood (paper eqs. 5–6, SPEC §3).
//!
//! NLL(p) = Σ_k ½ rₖᵀ Sₖ⁻¹ rₖ + ½ ln det Sₖ + (r/2) ln 2π over the window's measurements, where
//! rₖ and Sₖ are the innovations and their covariances of a Kalman filter run with the candidate
//! p from a window prior. The filter may start before the window (a lead-in, for the `refilter`
//! prior); only the innovations from `nll_from` on enter the sum.
//!
//! [`WindowLikelihood`] holds the model's matrices, their derivatives and the discretisations at
//! the candidate p; the filter pass itself is [`crate::pass`].

use nalgebra::DMatrix;

use crate::discretize::{dt_key, Discrete, Discretizer, Hold};
use crate::filter::FilterError;
use crate::model::{Model, SystemMatrices};
use crate::pass::{self, Outputs, Pass};

pub use crate::pass::{Observed, Span, Trace, WindowPrior};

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
    /// How the input moves between samples.
    hold: Hold,
    /// Run the pass on heap matrices even where a stack-sized instantiation exists (tests,
    /// benchmarks).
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
            hold: Hold::Zoh,
            heap_only: false,
        }
    }

    /// The same evaluator, always on the heap-matrix (`Dyn`) instantiation of the pass (to test
    /// and time the stack-sized one against it).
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
        fisher: Option<&mut DMatrix<f64>>,
    ) -> Result<f64, FilterError> {
        self.nll_grad_of(model, p, None, prior, span, grad, fisher)
    }

    /// [`WindowLikelihood::nll_grad`] by the parameters `of` alone (indices into p; `None`: all
    /// of them): `grad` has one entry per index and the Fisher information is |of|×|of|. The
    /// pass carries only their sensitivities, so a subset costs less.
    #[allow(clippy::too_many_arguments)]
    pub fn nll_grad_of(
        &mut self,
        model: &Model,
        p: &[f64],
        of: Option<&[usize]>,
        prior: &WindowPrior,
        span: Span<'_>,
        grad: &mut [f64],
        fisher: Option<&mut DMatrix<f64>>,
    ) -> Result<f64, FilterError> {
        let k = of.map_or(p.len(), <[usize]>::len);
        model.matrices_into(p, &mut self.scratch, &mut self.sys);
        if self.dsys.len() != k {
            self.dsys = vec![self.sys.clone(); k];
        }
        for i in 0..k {
            let which = of.map_or(i, |o| o[i]);
            model.derivatives_into(p, which, &mut self.scratch, &mut self.dsys[i]);
        }
        self.discretise_span(prior, span, k);
        let pass = Pass {
            sys: &self.sys,
            dsys: &self.dsys,
            steps: &self.steps[..self.used],
            dsteps: &self.dsteps[..self.used],
            prior,
            span,
            hold: self.hold,
        };
        let out = Outputs {
            grad,
            fisher,
            ..Outputs::default()
        };
        pass::run(&pass, out, self.heap_only)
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

    /// Discretises every distinct sampling interval of the span (and the prior's time update to
    /// its first sample) once at the current p, into the first entries of `steps`; with `k > 0`
    /// also their derivatives by the `k` parameters of `dsys`, into `dsteps`.
    fn discretise_span(&mut self, prior: &WindowPrior, span: Span<'_>, k: usize) {
        self.used = 0;
        let lead = prior
            .predict_from
            .as_ref()
            .zip(span.t.first())
            .map(|((t, _), &t0)| t0 - t);
        let intervals = span.t.windows(2).map(|w| w[1] - w[0]);
        for dt in lead.into_iter().chain(intervals) {
            let key = dt_key(dt);
            if k > 0 {
                self.discrete_with_derivatives(key, k);
            } else if self.find(key).is_none() {
                self.next_slot(key);
            }
        }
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
        trace: Option<&mut Trace>,
    ) -> Result<f64, FilterError> {
        self.value(model, p, prior, span, trace, None)
    }

    /// [`WindowLikelihood::nll`], also handing every sample's innovation and the Cholesky
    /// factor of its covariance to `observe` (in sample order, each after its update
    /// succeeded), e.g. for standardised innovations ([`Observed::standardised`]).
    pub fn nll_observed<'a>(
        &mut self,
        model: &Model,
        p: &[f64],
        prior: &WindowPrior,
        span: Span<'_>,
        trace: Option<&'a mut Trace>,
        observe: &'a mut dyn FnMut(&Observed<'_>),
    ) -> Result<f64, FilterError> {
        self.value(model, p, prior, span, trace, Some(observe))
    }

    /// The value-only pass (no sensitivities).
    fn value<'a>(
        &mut self,
        model: &Model,
        p: &[f64],
        prior: &WindowPrior,
        span: Span<'_>,
        trace: Option<&'a mut Trace>,
        observe: Option<&'a mut dyn FnMut(&Observed<'_>)>,
    ) -> Result<f64, FilterError> {
        model.matrices_into(p, &mut self.scratch, &mut self.sys);
        self.discretise_span(prior, span, 0);
        let pass = Pass {
            sys: &self.sys,
            dsys: &[],
            steps: &self.steps[..self.used],
            dsteps: &[],
            prior,
            span,
            hold: self.hold,
        };
        let out = Outputs {
            trace,
            observe,
            ..Outputs::default()
        };
        pass::run(&pass, out, self.heap_only)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::filter::Gaussian;
    use crate::testdata::{case_data, json_matrix};
    use nalgebra::{DMatrix, DVector};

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

    /// The heap (`Dyn`) instantiation of the pass against the stack one the robot joint runs:
    /// value, gradient, Fisher information and trace, cases a and b, both holds, from (x0, P0)
    /// and from a filtered prior. They run the same operations in the same order, so they agree
    /// bit for bit (the issue asks 1e-9 relative).
    #[test]
    fn the_heap_instantiation_equals_the_stack_one() {
        let model = Model::from_json(crate::testdata::ROBOT, "robot-joint.json").unwrap();
        for (case, hold) in [("a", Hold::Zoh), ("a", Hold::Foh), ("b", Hold::Foh)] {
            let data = case_data(case);
            let mut fast = WindowLikelihood::new(&model).with_hold(hold);
            let mut heap = WindowLikelihood::new(&model).with_hold(hold).heap_only();
            for s in [0, 100] {
                let prior = if s == 0 {
                    WindowPrior::initial(&model)
                } else {
                    WindowPrior {
                        state: Gaussian::new(
                            DVector::from_column_slice(
                                &data.x.as_ref().unwrap()[4 * (s - 1)..4 * s],
                            ),
                            DMatrix::identity(4, 4) * 1e-6,
                        ),
                        predict_from: Some((
                            data.t[s - 1],
                            DVector::from_element(1, data.u[s - 1]),
                        )),
                    }
                };
                let span = Span {
                    t: &data.t[s..s + 40],
                    u: &data.u[s..s + 40],
                    y: &data.y[2 * s..2 * (s + 40)],
                    nll_from: 10,
                };
                for p in [[0.7, 2.0], [1.0, 1.0]] {
                    let (mut t1, mut t2) = (Trace::default(), Trace::default());
                    let v1 = fast.nll(&model, &p, &prior, span, Some(&mut t1)).unwrap();
                    let v2 = heap.nll(&model, &p, &prior, span, Some(&mut t2)).unwrap();
                    assert_eq!(v1, v2, "case {case} {hold:?} s {s} p {p:?}");
                    assert_eq!(t1, t2, "case {case} {hold:?} s {s} p {p:?}");
                    let (mut g1, mut g2) = ([0.0; 2], [0.0; 2]);
                    let (mut f1, mut f2) = (DMatrix::zeros(2, 2), DMatrix::zeros(2, 2));
                    let a = fast
                        .nll_grad(&model, &p, &prior, span, &mut g1, Some(&mut f1))
                        .unwrap();
                    let b = heap
                        .nll_grad(&model, &p, &prior, span, &mut g2, Some(&mut f2))
                        .unwrap();
                    assert_eq!((a, g1), (b, g2), "case {case} {hold:?} s {s} p {p:?}");
                    assert_eq!(f1, f2, "case {case} {hold:?} s {s} p {p:?}");
                    assert_eq!(a, v1);
                }
            }
        }
    }

    /// The observer sees every sample once, in order, with the innovation and factor whose terms
    /// sum to the NLL; the standardised innovations reproduce ½ rᵀ S⁻¹ r, and the heap
    /// instantiation hands over the same values.
    #[test]
    fn the_observer_sees_every_innovation_and_its_factor() {
        let model = Model::from_json(crate::testdata::ROBOT, "robot-joint.json").unwrap();
        let data = case_data("a");
        let span = Span {
            t: &data.t[..30],
            u: &data.u[..30],
            y: &data.y[..60],
            nll_from: 5,
        };
        let prior = WindowPrior::initial(&model);
        let mut runs = Vec::new();
        for heap_only in [false, true] {
            let mut lik = WindowLikelihood::new(&model);
            if heap_only {
                lik = lik.heap_only();
            }
            let mut seen = Vec::new();
            let mut observe = |o: &Observed<'_>| {
                seen.push((
                    o.sample,
                    o.in_nll,
                    o.innovation.to_vec(),
                    o.factor.to_vec(),
                    o.nll,
                ));
                let e = o.standardised();
                let half_mahalanobis = 0.5 * e.iter().map(|v| v * v).sum::<f64>();
                let half_ln_det = o.factor[0].ln() + o.factor[3].ln();
                let term = half_mahalanobis + half_ln_det + crate::filter::LN_2PI;
                assert!(
                    (term - o.nll).abs() <= 1e-12 * o.nll.abs(),
                    "{term} vs {}",
                    o.nll
                );
                assert_eq!(o.factor[2], 0.0, "zero above the diagonal");
            };
            let nll = lik
                .nll_observed(&model, &[1.0, 1.0], &prior, span, None, &mut observe)
                .unwrap();
            assert_eq!(
                nll,
                lik.nll(&model, &[1.0, 1.0], &prior, span, None).unwrap()
            );
            assert_eq!(seen.len(), 30);
            let mut sum = 0.0;
            for (k, (sample, in_nll, r, l, term)) in seen.iter().enumerate() {
                assert_eq!((*sample, *in_nll), (k, k >= 5));
                assert_eq!((r.len(), l.len()), (2, 4));
                if *in_nll {
                    sum += term;
                }
            }
            assert_eq!(sum, nll);
            runs.push(seen);
        }
        assert_eq!(runs[0], runs[1]);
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
