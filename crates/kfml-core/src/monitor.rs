//! One stream's outputs as values: its estimator wrapped with the stream's `seq` numbering
//! (continued across restarts) and the fault decision last reported, so that each accepted
//! measurement gives its [`Estimate`] and, when the decision changed, the [`FaultEvent`] — the
//! payloads of `<prefix>/<stream>/estimate` and `<prefix>/<stream>/fault` and of `kfml fit`.

use std::sync::Arc;

use indexmap::IndexMap;

use crate::baseline::Baseline;
use crate::data::DataSet;
use crate::detect::FaultKind;
use crate::estimator::{Estimator, SampleError};
use crate::model::Model;
use crate::wire::{Estimate, FaultEvent, ParameterDeviation};

/// What one accepted measurement gives.
#[derive(Debug, Clone, PartialEq)]
pub struct Output {
    /// Its estimate, with the stream's `seq` and `input_held` set.
    pub estimate: Estimate,
    /// The fault event, when the decision (active, the deviating set or the kind) changed with it.
    pub fault: Option<FaultEvent>,
    /// The stream's baseline, when it was learnt with this measurement.
    pub baseline: Option<Arc<Baseline>>,
}

/// One stream: its [`Estimator`], the `seq` of its measurements before the estimator's last
/// restart, and the fault decision last reported (a fault event marks a change from it).
#[derive(Debug, Clone)]
pub struct Monitor {
    estimator: Estimator,
    /// Added to the estimator's own count to give `seq` (modulo 2⁶⁴: after
    /// [`Monitor::resume_at`] it may stand for a negative offset).
    seq_base: u64,
    /// The last reported decision: (active, deviating parameters, kind); none at the start.
    decision: (bool, Vec<String>, Option<FaultKind>),
}

impl Monitor {
    /// A new stream monitored by `estimator`.
    pub fn new(estimator: Estimator) -> Monitor {
        Monitor {
            estimator,
            seq_base: 0,
            decision: (false, vec![], None),
        }
    }

    /// The current estimator.
    pub fn estimator(&self) -> &Estimator {
        &self.estimator
    }

    /// The current estimator, to change its baseline ([`Estimator::relearn`],
    /// [`Estimator::use_baseline`]).
    pub fn estimator_mut(&mut self) -> &mut Estimator {
        &mut self.estimator
    }

    /// Number of accepted measurements of the stream, over every restart (the next `seq`).
    pub fn accepted(&self) -> u64 {
        self.seq_base.wrapping_add(self.estimator.accepted())
    }

    /// Makes the next measurement's `seq` be `next` (a takeover continues the previous
    /// owner's numbering, after replaying samples it had already estimated).
    pub fn resume_at(&mut self, next: u64) {
        self.seq_base = next.wrapping_sub(self.estimator.accepted());
    }

    /// Starts the stream over with `fresh` (e.g. its clock went back): `seq` continues, and the
    /// next fault event is a change from the decision last reported.
    pub fn restart(&mut self, fresh: Estimator) {
        self.seq_base = self.accepted();
        self.estimator = fresh;
    }

    /// Takes one measurement (see [`Estimator::step`]); `input_held` says that no fresh input
    /// came with it (the last one was held). A rejected sample changes nothing.
    pub fn step(
        &mut self,
        t: f64,
        u: &[f64],
        y: &[f64],
        fit: bool,
        input_held: bool,
    ) -> Result<Output, SampleError> {
        let mut estimate = self.estimator.step(t, u, y, fit)?;
        estimate.seq = estimate.seq.wrapping_add(self.seq_base);
        estimate.input_held = input_held;
        let fault = self.fault_change(&estimate);
        let baseline = self.estimator.take_learnt();
        Ok(Output {
            estimate,
            fault,
            baseline,
        })
    }

    /// [`Monitor::step`] on sample `k` of a data set (its input is fresh), fitted.
    pub fn step_data(&mut self, data: &DataSet, k: usize) -> Result<Output, SampleError> {
        let (m, r) = (self.estimator.model().m(), self.estimator.model().r());
        self.step(
            data.t[k],
            &data.u[k * m..(k + 1) * m],
            &data.y[k * r..(k + 1) * r],
            true,
            false,
        )
    }

    /// The fault event of `e`, when its decision differs from the one last reported.
    fn fault_change(&mut self, e: &Estimate) -> Option<FaultEvent> {
        let (active, parameters, kind) = &self.decision;
        if *active == e.fault.active && *parameters == e.fault.parameters && *kind == e.fault.kind {
            return None;
        }
        self.decision = (e.fault.active, e.fault.parameters.clone(), e.fault.kind);
        let reference = self.estimator.baseline().map(|b| b.reference());
        Some(fault_event_against(
            self.estimator.model(),
            reference.as_deref(),
            e,
        ))
    }
}

/// The fault event of estimate `e` of `model`: its decision, with each deviating parameter's
/// estimate, nominal value and relative deviation (p̂ − nominal) / |nominal| (p̂ − nominal where
/// the nominal value is 0).
pub fn fault_event(model: &Model, e: &Estimate) -> FaultEvent {
    fault_event_against(model, None, e)
}

/// [`fault_event`] with the deviation taken against `reference` (a learnt baseline's values in
/// the model's parameter order), which the event then carries; against nominal without one.
pub fn fault_event_against(model: &Model, reference: Option<&[f64]>, e: &Estimate) -> FaultEvent {
    let parameters: IndexMap<String, ParameterDeviation> = e
        .fault
        .parameters
        .iter()
        .filter_map(|name| {
            let i = model.parameters.iter().position(|p| &p.name == name)?;
            let p = &model.parameters[i];
            let estimate = *e.parameters.get(name)?;
            let against = reference.and_then(|r| r.get(i).copied());
            let base = against.unwrap_or(p.nominal);
            let deviation = if base != 0.0 {
                (estimate - base) / base.abs()
            } else {
                estimate - base
            };
            Some((
                name.clone(),
                ParameterDeviation {
                    estimate,
                    nominal: p.nominal,
                    deviation,
                    reference: against,
                },
            ))
        })
        .collect();
    FaultEvent {
        stream: e.stream.clone(),
        t: e.t,
        active: e.fault.active,
        parameters,
        kind: e.fault.kind,
        onset: e.fault.onset,
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::estimator::EstimatorConfig;
    use crate::testdata::{case_data, robot};

    fn monitor() -> Monitor {
        Monitor::new(Estimator::new(
            "robot",
            Arc::new(robot()),
            EstimatorConfig::default(),
        ))
    }

    #[test]
    fn a_fault_event_marks_each_change_of_the_decision() {
        // Case a: θ 1 → 1.5 and σ 1 → 10 at t = 10 s.
        let data = case_data("a");
        let mut m = monitor();
        let outs: Vec<Output> = (0..data.len())
            .map(|k| m.step_data(&data, k).unwrap())
            .collect();
        let mut decision = (false, vec![], None);
        for (k, o) in outs.iter().enumerate() {
            let e = &o.estimate;
            assert_eq!((e.seq, e.input_held), (k as u64, false));
            let now = (e.fault.active, e.fault.parameters.clone(), e.fault.kind);
            assert_eq!(o.fault.is_some(), now != decision, "k = {k}");
            // A fault is active exactly when it has a kind; a mismatch names nothing.
            assert_eq!(e.fault.active, e.fault.kind.is_some(), "k = {k}");
            if e.fault.kind == Some(FaultKind::Mismatch) {
                assert!(e.fault.parameters.is_empty(), "k = {k}");
            }
            decision = now;
            if let Some(ev) = &o.fault {
                assert_eq!(
                    (ev.stream.as_str(), ev.t, ev.active, ev.kind),
                    ("robot", e.t, e.fault.active, e.fault.kind)
                );
                let named: Vec<&String> = ev.parameters.keys().collect();
                assert_eq!(named, e.fault.parameters.iter().collect::<Vec<_>>());
                for (name, d) in &ev.parameters {
                    assert_eq!((d.estimate, d.nominal), (e.parameters[name], 1.0));
                    assert_eq!(d.deviation, d.estimate - 1.0);
                }
            }
        }
        // The change-point search: raised at 10.1 s with the change at 10.0 s (the onset) and
        // nothing named yet, σ named at 10.2 s, both by 10.5 s, and never anything else.
        let events: Vec<&FaultEvent> = outs.iter().filter_map(|o| o.fault.as_ref()).collect();
        let named: Vec<(f64, Vec<&str>, Option<f64>)> = events
            .iter()
            .map(|ev| {
                (
                    ev.t,
                    ev.parameters.keys().map(String::as_str).collect(),
                    ev.onset,
                )
            })
            .collect();
        assert_eq!(
            named,
            vec![
                (10.1, vec![], Some(10.0)),
                (10.2, vec!["sigma"], Some(10.0)),
                (10.5, vec!["theta", "sigma"], Some(10.0)),
            ],
            "{events:?}"
        );
        let last = &outs.last().unwrap().estimate.fault;
        assert_eq!((last.since, last.onset), (Some(10.1), Some(10.0)));
        let [lo, hi] = last.onset_interval.unwrap();
        assert!(lo <= 10.0 && 10.0 <= hi && hi - lo <= 0.2, "{lo} {hi}");
    }

    #[test]
    fn resume_at_continues_another_owners_numbering_after_a_replay() {
        let mut m = monitor();
        let model = m.estimator().model().clone();
        let (u, y) = (vec![0.0; model.m()], vec![0.0; model.r()]);
        // Three replayed samples the previous owner had published as seq 40, 41, 42.
        for k in 0..3 {
            m.step(k as f64 * 0.1, &u, &y, false, false).unwrap();
        }
        m.resume_at(43);
        let o = m.step(0.3, &u, &y, false, false).unwrap();
        assert_eq!(o.estimate.seq, 43);
        assert_eq!(m.accepted(), 44);
        // Resuming below the replayed count still numbers from `next`.
        m.resume_at(1);
        assert_eq!(m.step(0.4, &u, &y, false, false).unwrap().estimate.seq, 1);
    }

    #[test]
    fn seq_continues_over_a_restart_and_input_held_is_reported() {
        let data = case_data("a");
        let mut m = monitor();
        for k in 0..5 {
            m.step_data(&data, k).unwrap();
        }
        m.restart(Estimator::new(
            "robot",
            Arc::new(robot()),
            EstimatorConfig::default(),
        ));
        assert_eq!(m.accepted(), 5);
        let o = m.step(0.0, &data.u[..1], &data.y[..2], true, true).unwrap();
        assert_eq!((o.estimate.seq, o.estimate.input_held), (5, true));
        // A rejected sample changes nothing.
        assert!(m.step(0.0, &[], &data.y[..2], true, false).is_err());
        assert_eq!(m.accepted(), 6);
    }

    #[test]
    fn the_deviation_of_a_zero_nominal_is_absolute() {
        let data = case_data("a");
        let mut m = monitor();
        let mut e = m.step_data(&data, 0).unwrap().estimate;
        e.fault.parameters = vec!["theta".into()];
        e.parameters["theta"] = 0.25;
        let mut model = robot();
        model.parameters[0].nominal = 0.0;
        let ev = fault_event(&model, &e);
        assert_eq!(ev.parameters["theta"].deviation, 0.25);
        model.parameters[0].nominal = -2.0;
        let ev = fault_event(&model, &e);
        assert_eq!(ev.parameters["theta"].deviation, 2.25 / 2.0);
    }
}
