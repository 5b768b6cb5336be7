//! Pairing of a stream's inputs with its measurements (SPEC §4), before anything reaches the
//! estimator.
//!
//! Inputs and measurements arrive on different keys, possibly from different processes, so
//! their arrival order says nothing. A measurement at t_k is released to the estimator, with
//! u = the latest input with timestamp ≤ t_k, as soon as the input it needs is known:
//! - [`InputPairing::Current`] (default): an input with timestamp ≥ t_k has arrived, so no
//!   later-arriving input can still be the one in force at t_k. `Estimator::step(t_k, u_k, …)`
//!   keeps u_k for the interval [t_k, t_{k+1}) (and uses it in D u_k), hence this rule;
//! - [`InputPairing::Previous`]: an input with timestamp ≥ t_{k−1} has arrived (SPEC §4
//!   literally: the input over [t_{k−1}, t_k) is known);
//!
//! or, failing that, `input_wait` after the measurement's arrival (wall clock): the last input
//! is then held and the estimate says so (`input_held`). A measurement that carries `"u"`
//! needs nothing and also counts as the input at its t. Models without inputs need none.
//! Measurements are released in order: a waiting measurement holds back later ones.
//!
//! Everything here is validated first; a rejected sample changes nothing.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use crate::config::InputPairing;
use kfml_core::discretize::dt_key;
use kfml_core::estimator::{check_sample, SampleError};
use kfml_core::wire::{InputSample, MeasurementSample};

use super::intake::{Reason, Rejection};

/// A measurement ready for the estimator.
#[derive(Debug, Clone, PartialEq)]
pub struct Ready {
    /// Sample time.
    pub t: f64,
    /// The input in force at t (m).
    pub u: Vec<f64>,
    /// The measurement (r).
    pub y: Vec<f64>,
    /// Whether u was held because the input was not known in time.
    pub held: bool,
}

#[derive(Debug, Clone)]
struct Pending {
    t: f64,
    y: Vec<f64>,
    u: Option<Vec<f64>>,
    /// Time of the previous accepted measurement (for the `previous` rule).
    prev_t: Option<f64>,
    arrived: Instant,
}

/// One stream's pairing state.
#[derive(Debug, Clone)]
pub struct Pairing {
    m: usize,
    r: usize,
    rule: InputPairing,
    wait: Duration,
    /// Known inputs, increasing t; the first is the latest one at or before the last released
    /// measurement (still in force), the rest are newer.
    inputs: VecDeque<(f64, Vec<f64>)>,
    pending: VecDeque<Pending>,
    last_measurement_t: Option<f64>,
}

/// Whether `a` is at or after `b`, to the discretiser's time resolution.
fn at_or_after(a: f64, b: f64) -> bool {
    dt_key(b - a) <= 0
}

/// The counted reason of an estimator-side sample error.
fn rejection(e: SampleError) -> Rejection {
    let reason = match e {
        SampleError::InputDimension { .. } | SampleError::OutputDimension { .. } => {
            Reason::WrongDimension
        }
        SampleError::NonFinite(_) => Reason::NonFinite,
        SampleError::TimeOrder { .. } => Reason::TimeOrder,
    };
    Rejection::new(reason, e.to_string())
}

impl Pairing {
    /// Pairing for a model with `m` inputs and `r` outputs.
    pub fn new(m: usize, r: usize, rule: InputPairing, wait: Duration) -> Pairing {
        Pairing {
            m,
            r,
            rule,
            wait,
            inputs: VecDeque::new(),
            pending: VecDeque::new(),
            last_measurement_t: None,
        }
    }

    /// Measurements accepted and not yet released.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// When the oldest waiting measurement stops waiting for its input.
    pub fn deadline(&self) -> Option<Instant> {
        self.pending.front().map(|p| p.arrived + self.wait)
    }

    /// Time of the newest accepted input.
    pub fn last_input_t(&self) -> Option<f64> {
        self.inputs.back().map(|(t, _)| *t)
    }

    /// Time of the newest accepted measurement.
    pub fn last_measurement_t(&self) -> Option<f64> {
        self.last_measurement_t
    }

    /// Records an input if it is valid (right length, finite, after the last input).
    pub fn accept_input(&mut self, s: InputSample) -> Result<(), Rejection> {
        check_sample(self.m, self.r, self.last_input_t(), s.t, Some(&s.u), None)
            .map_err(rejection)?;
        self.inputs.push_back((s.t, s.u));
        Ok(())
    }

    /// Queues a measurement if it is valid (right lengths, finite, after the last accepted
    /// measurement — the estimator's own rule). `now` is its arrival.
    pub fn accept_measurement(
        &mut self,
        s: MeasurementSample,
        now: Instant,
    ) -> Result<(), Rejection> {
        check_sample(
            self.m,
            self.r,
            self.last_measurement_t,
            s.t,
            s.u.as_deref(),
            Some(&s.y),
        )
        .map_err(rejection)?;
        // A measurement's own u is also the input at its t (when it is the newest input).
        if let Some(u) = &s.u {
            if self
                .last_input_t()
                .is_none_or(|last| dt_key(s.t - last) > 0)
            {
                self.inputs.push_back((s.t, u.clone()));
            }
        }
        self.pending.push_back(Pending {
            t: s.t,
            y: s.y,
            u: s.u,
            prev_t: self.last_measurement_t,
            arrived: now,
        });
        self.last_measurement_t = Some(s.t);
        Ok(())
    }

    /// Whether the input that measurement `p` waits for has arrived.
    fn input_known(&self, p: &Pending) -> bool {
        let Some(last) = self.last_input_t() else {
            return false;
        };
        match self.rule {
            InputPairing::Current => at_or_after(last, p.t),
            InputPairing::Previous => p.prev_t.is_none_or(|prev| at_or_after(last, prev)),
        }
    }

    /// The latest input with timestamp ≤ t, if any; drops the inputs before it.
    fn input_at(&mut self, t: f64) -> Option<Vec<f64>> {
        let idx = self
            .inputs
            .iter()
            .rposition(|(ti, _)| at_or_after(t, *ti))?;
        self.inputs.drain(..idx);
        Some(self.inputs[0].1.clone())
    }

    /// Releases, in order, the waiting measurements whose input is known or whose wait is
    /// over at `now` (all of them with `flush`, e.g. at shutdown).
    pub fn release(&mut self, now: Instant, flush: bool, out: &mut Vec<Ready>) {
        while let Some(p) = self.pending.front() {
            let ready_without_input = self.m == 0 || p.u.is_some();
            let known = ready_without_input || self.input_known(p);
            if !(known || flush || now >= p.arrived + self.wait) {
                break;
            }
            let p = self.pending.pop_front().expect("front exists");
            // Always looked up: it also drops the inputs no later measurement can use.
            let latest = if self.m > 0 { self.input_at(p.t) } else { None };
            let (u, held) = if self.m == 0 {
                (Vec::new(), false)
            } else if let Some(u) = p.u {
                (u, false)
            } else {
                match latest {
                    Some(u) => (u, !known),
                    // No input at or before t at all: zero input, and say so.
                    None => (vec![0.0; self.m], true),
                }
            };
            out.push(Ready {
                t: p.t,
                u,
                y: p.y,
                held,
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn inp(t: f64, u: f64) -> InputSample {
        InputSample { t, u: vec![u] }
    }
    fn meas(t: f64, y: f64) -> MeasurementSample {
        MeasurementSample {
            t,
            y: vec![y],
            u: None,
        }
    }
    fn pairing(rule: InputPairing) -> Pairing {
        Pairing::new(1, 1, rule, Duration::from_millis(100))
    }

    #[test]
    fn in_order_samples_release_at_once_with_the_input_at_t() {
        let mut p = pairing(InputPairing::Current);
        let now = Instant::now();
        let mut out = vec![];
        for k in 0..5 {
            let t = 0.1 * k as f64;
            p.accept_input(inp(t, k as f64)).unwrap();
            p.accept_measurement(meas(t, 10.0 + k as f64), now).unwrap();
            p.release(now, false, &mut out);
        }
        assert_eq!(out.len(), 5);
        for (k, r) in out.iter().enumerate() {
            assert_eq!((r.u[0], r.y[0], r.held), (k as f64, 10.0 + k as f64, false));
        }
        assert!(p.inputs.len() <= 1);
    }

    #[test]
    fn measurement_first_waits_for_its_input() {
        let mut p = pairing(InputPairing::Current);
        let now = Instant::now();
        let mut out = vec![];
        p.accept_input(inp(0.0, 1.0)).unwrap();
        p.accept_measurement(meas(0.1, 5.0), now).unwrap();
        p.release(now, false, &mut out);
        assert!(out.is_empty(), "input at 0.1 not known yet");
        p.accept_input(inp(0.1, 2.0)).unwrap();
        p.release(now, false, &mut out);
        assert_eq!(out[0].u, vec![2.0]);
        assert!(!out[0].held);
    }

    #[test]
    fn previous_rule_needs_only_the_earlier_input() {
        let mut p = pairing(InputPairing::Previous);
        let now = Instant::now();
        let mut out = vec![];
        p.accept_input(inp(0.0, 1.0)).unwrap();
        p.accept_measurement(meas(0.0, 5.0), now).unwrap();
        p.accept_measurement(meas(0.1, 6.0), now).unwrap();
        p.release(now, false, &mut out);
        assert_eq!(out.len(), 2);
        assert_eq!(out[1].u, vec![1.0]);
    }

    #[test]
    fn wait_expires_and_the_last_input_is_held() {
        let mut p = pairing(InputPairing::Current);
        let t0 = Instant::now();
        let mut out = vec![];
        p.accept_input(inp(0.0, 1.0)).unwrap();
        p.accept_measurement(meas(0.1, 5.0), t0).unwrap();
        p.accept_measurement(meas(0.2, 6.0), t0 + Duration::from_millis(50))
            .unwrap();
        p.release(t0 + Duration::from_millis(99), false, &mut out);
        assert!(out.is_empty());
        assert_eq!(p.deadline(), Some(t0 + Duration::from_millis(100)));
        p.release(t0 + Duration::from_millis(100), false, &mut out);
        assert_eq!(out.len(), 1);
        assert!(out[0].held && out[0].u == vec![1.0]);
        p.release(t0 + Duration::from_millis(150), false, &mut out);
        assert_eq!(out.len(), 2);
    }

    #[test]
    fn measurement_with_u_needs_nothing_and_counts_as_input() {
        let mut p = pairing(InputPairing::Current);
        let now = Instant::now();
        let mut out = vec![];
        p.accept_measurement(
            MeasurementSample {
                t: 0.0,
                y: vec![1.0],
                u: Some(vec![3.0]),
            },
            now,
        )
        .unwrap();
        p.accept_measurement(meas(0.0 + 1e-12, 1.0), now)
            .expect_err("same instant");
        p.release(now, false, &mut out);
        assert_eq!(out[0].u, vec![3.0]);
        assert_eq!(
            p.accept_input(inp(0.0, 4.0)).unwrap_err().reason,
            Reason::TimeOrder
        );
    }

    #[test]
    fn no_input_models_release_immediately() {
        let mut p = Pairing::new(0, 1, InputPairing::Current, Duration::from_secs(1));
        let now = Instant::now();
        let mut out = vec![];
        p.accept_measurement(meas(0.0, 1.0), now).unwrap();
        p.release(now, false, &mut out);
        assert_eq!(out.len(), 1);
        assert!(out[0].u.is_empty() && !out[0].held);
    }

    #[test]
    fn rejections_change_nothing() {
        let mut p = pairing(InputPairing::Current);
        let now = Instant::now();
        p.accept_input(inp(1.0, 1.0)).unwrap();
        p.accept_measurement(meas(1.0, 1.0), now).unwrap();
        let before = format!("{p:?}");
        let bad = [
            p.clone().accept_input(inp(0.5, 9.0)).unwrap_err().reason,
            p.clone()
                .accept_input(InputSample { t: 2.0, u: vec![] })
                .unwrap_err()
                .reason,
            p.clone()
                .accept_measurement(meas(1.0, 2.0), now)
                .unwrap_err()
                .reason,
            p.clone()
                .accept_measurement(meas(0.9, 2.0), now)
                .unwrap_err()
                .reason,
            p.clone()
                .accept_measurement(
                    MeasurementSample {
                        t: 2.0,
                        y: vec![1.0, 2.0],
                        u: None,
                    },
                    now,
                )
                .unwrap_err()
                .reason,
            p.clone()
                .accept_measurement(meas(2.0, f64::NAN), now)
                .unwrap_err()
                .reason,
        ];
        assert_eq!(
            bad,
            [
                Reason::TimeOrder,
                Reason::WrongDimension,
                Reason::TimeOrder,
                Reason::TimeOrder,
                Reason::WrongDimension,
                Reason::NonFinite
            ]
        );
        assert!(p.accept_input(inp(0.5, 9.0)).is_err());
        assert_eq!(format!("{p:?}"), before);
    }

    #[test]
    fn no_input_ever_gives_zero_held() {
        let mut p = pairing(InputPairing::Current);
        let now = Instant::now();
        let mut out = vec![];
        p.accept_measurement(meas(0.0, 1.0), now).unwrap();
        p.release(now, true, &mut out);
        assert_eq!(out[0].u, vec![0.0]);
        assert!(out[0].held);
    }
}
