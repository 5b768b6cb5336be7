//! The window negative log-likelihood (paper eqs. 5–6, SPEC §3).
//!
//! NLL(p) = Σ_k ½ rₖᵀ Sₖ⁻¹ rₖ + ½ ln det Sₖ + (r/2) ln 2π over the window's measurements, where
//! rₖ and Sₖ are the innovations and their covariances of a Kalman filter run with the candidate
//! p from a window prior. The filter may start before the window (a lead-in, for the `refilter`
//! prior); only the innovations from `nll_from` on enter the sum.

use nalgebra::DVector;

use crate::discretize::{dt_key, Discrete, Discretizer};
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
    /// Discretisations at the current candidate p, one per distinct dt of the span.
    steps: Vec<(i64, Discrete)>,
}

impl WindowLikelihood {
    /// A likelihood evaluator for `model`.
    pub fn new(model: &Model) -> Self {
        WindowLikelihood {
            discretizer: Discretizer::new(!model.dependence().a),
            sys: model.matrices(&model.initial()),
            scratch: Vec::new(),
            steps: Vec::new(),
        }
    }

    /// The model's matrices at the last evaluated p.
    pub fn matrices(&self) -> &SystemMatrices {
        &self.sys
    }

    fn discrete(&mut self, key: i64) -> &Discrete {
        if let Some(i) = self.steps.iter().position(|(k, _)| *k == key) {
            return &self.steps[i].1;
        }
        let mut d = Discrete::zeros(self.sys.a.nrows(), self.sys.b.ncols());
        self.discretizer.discretize_into(&self.sys, key, &mut d);
        self.steps.push((key, d));
        &self.steps.last().expect("just pushed").1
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
        self.steps.clear();
        let m = model.m();
        let r = model.r();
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
                let d = self.discrete(key);
                filter::predict(&mut state, d, u_prev);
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
            serde_json::from_str(include_str!("../tests/data/reference_values.json")).unwrap();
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
    fn lead_in_samples_do_not_enter_the_nll() {
        let model = Model::from_json(crate::testdata::ROBOT, "robot-joint.json").unwrap();
        let data = case_data("a");
        let mut lik = WindowLikelihood::new(&model);
        let prior = WindowPrior {
            state: Gaussian::new(model.x0.clone(), model.p0.clone()),
            predict_from: None,
        };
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
        assert!(all < tail || all > tail);
        assert_eq!(trace.filtered.len(), 20);
    }
}
