//! One stream inside the daemon: its queue of accepted measurements, its estimator (owned by
//! whichever worker runs it), its counters and the status answer.

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;

use indexmap::IndexMap;
use serde::{Deserialize, Serialize};
use tracing::{error, warn};

use crate::estimator::{Estimator, SampleError};
use crate::model::Model;
use crate::wire::{Estimate, FaultEvent, ParameterDeviation};

use super::intake::Reason;
use super::pairing::Ready;
use super::sink::{Sink, StreamSink};

/// Locks a mutex, carrying on after a panic elsewhere (the counters stay meaningful).
pub(crate) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// The counts of a stream, as in status.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Counts {
    /// Measurements accepted (each gets an estimate with the next `seq`).
    pub accepted: u64,
    /// Estimates published.
    pub estimates: u64,
    /// Accepted measurements not yet estimated (waiting for input or a worker).
    pub pending: u64,
    /// Input samples accepted.
    pub inputs: u64,
    /// Estimates made with a held input (`input_held`).
    pub input_held: u64,
    /// Rejected samples by reason (every reason listed, 0 included).
    pub rejected: BTreeMap<String, u64>,
    /// Window fits run.
    pub fits: u64,
    /// Window fits skipped because newer samples were waiting (newest window wins).
    pub skipped_fits: u64,
    /// Fits that failed or did not converge (the last good estimate was kept).
    pub failed_fits: u64,
    /// Window resets: time gaps over `max_gap`, running-filter restarts (estimator).
    #[serde(default)]
    pub window_resets: u64,
    /// Mean wall time of a fit, microseconds (null before the first).
    pub mean_fit_micros: Option<f64>,
    /// Fault events published.
    pub fault_events: u64,
    /// Estimates or fault events the sink failed to publish.
    pub publish_errors: u64,
}

/// Daemon-wide counts, in every status answer.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DaemonCounts {
    /// Streams with state.
    pub streams: usize,
    /// The stream limit.
    pub max_streams: usize,
    /// Distinct stream ids refused because of the limit (counted up to 65536 ids).
    pub refused_streams: u64,
    /// Samples of refused streams.
    pub refused_samples: u64,
    /// Samples on a key whose stream chunk is not a valid stream id (`bad_key`).
    pub bad_key: u64,
}

/// The answer to `<prefix>/<stream>/status`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StreamStatus {
    /// The stream id.
    pub stream: String,
    /// The model's name.
    pub model: String,
    /// The window length N.
    pub window: usize,
    /// Sample time of the last accepted measurement.
    pub last_t: Option<f64>,
    /// The stream's counts.
    pub counts: Counts,
    /// Daemon-wide counts.
    pub daemon: DaemonCounts,
    /// The last published estimate.
    pub last_estimate: Option<Estimate>,
}

/// Counters and the last estimate (short critical sections only).
#[derive(Debug, Default)]
pub(crate) struct Stats {
    pub accepted: u64,
    pub last_t: Option<f64>,
    pub inputs: u64,
    pub input_held: u64,
    pub rejected: BTreeMap<Reason, u64>,
    pub estimates: u64,
    pub fits: u64,
    pub skipped_fits: u64,
    pub failed_fits: u64,
    pub window_resets: u64,
    pub fit_micros: u64,
    pub fault_events: u64,
    pub publish_errors: u64,
    pub last_estimate: Option<Estimate>,
}

/// The queue between the receiver and the workers.
#[derive(Debug, Default)]
pub(crate) struct WorkQueue {
    pub jobs: VecDeque<Ready>,
    /// Whether a driver task owns the stream (queued for or running on a worker).
    pub busy: bool,
}

/// What only the worker running the stream touches.
pub(crate) struct Engine {
    pub estimator: Estimator,
    pub sink: Option<Box<dyn StreamSink>>,
    /// The last fault decision published or started from: (active, deviating parameters).
    pub fault: (bool, Vec<String>),
    pub last_publish_error: Option<Instant>,
}

/// A stream, shared by the receiver, the workers and the status queryable.
pub(crate) struct StreamShared {
    pub name: String,
    pub model: Arc<Model>,
    pub window: usize,
    pub work: Mutex<WorkQueue>,
    pub engine: Mutex<Engine>,
    pub stats: Mutex<Stats>,
}

impl StreamShared {
    /// A new stream with a fresh estimator.
    pub fn new(name: &str, estimator: Estimator) -> StreamShared {
        StreamShared {
            name: name.to_string(),
            model: estimator.model().clone(),
            window: estimator.config().window,
            work: Mutex::new(WorkQueue::default()),
            engine: Mutex::new(Engine {
                estimator,
                sink: None,
                fault: (false, vec![]),
                last_publish_error: None,
            }),
            stats: Mutex::new(Stats::default()),
        }
    }

    /// Counts a rejected sample.
    pub fn reject(&self, reason: Reason) {
        *lock(&self.stats).rejected.entry(reason).or_default() += 1;
    }

    /// The status answer.
    pub fn status(&self, daemon: DaemonCounts) -> StreamStatus {
        let s = lock(&self.stats);
        let rejected = Reason::ALL
            .iter()
            .map(|r| (r.key().to_string(), s.rejected.get(r).copied().unwrap_or(0)))
            .collect();
        StreamStatus {
            stream: self.name.clone(),
            model: self.model.name.clone(),
            window: self.window,
            last_t: s.last_t,
            counts: Counts {
                accepted: s.accepted,
                estimates: s.estimates,
                pending: s.accepted.saturating_sub(s.estimates),
                inputs: s.inputs,
                input_held: s.input_held,
                rejected,
                fits: s.fits,
                skipped_fits: s.skipped_fits,
                failed_fits: s.failed_fits,
                window_resets: s.window_resets,
                mean_fit_micros: (s.fits > 0).then(|| s.fit_micros as f64 / s.fits as f64),
                fault_events: s.fault_events,
                publish_errors: s.publish_errors,
            },
            daemon,
            last_estimate: s.last_estimate.clone(),
        }
    }

    /// Runs every queued measurement through the estimator and publishes the estimates.
    /// When several are queued the fits have fallen behind: the newest window wins, the older
    /// ones are stepped without a fit (cheap: the running filter only) and counted as skipped.
    /// Returns the number of measurements processed. Runs on a blocking worker thread.
    pub fn run_batch(&self, sink: &dyn Sink) -> usize {
        let jobs: Vec<Ready> = {
            let mut w = lock(&self.work);
            w.jobs.drain(..).collect()
        };
        let mut engine = lock(&self.engine);
        let engine = &mut *engine;
        if engine.sink.is_none() {
            match sink.open(&self.name) {
                Ok(s) => engine.sink = Some(s),
                Err(e) => error!(stream = %self.name, "cannot open the outputs: {e:#}"),
            }
        }
        let n = jobs.len();
        for (i, job) in jobs.into_iter().enumerate() {
            let fit = i + 1 == n;
            let failed_before = engine.estimator.failed_fits();
            let resets_before = engine.estimator.window_resets();
            let result = engine.estimator.step(job.t, &job.u, &job.y, fit);
            let mut estimate = match result {
                Ok(e) => e,
                Err(e) => {
                    // The receiver checks with the estimator's own rules, so this is a bug.
                    error!(stream = %self.name, t = job.t, "estimator refused a checked sample: {e}");
                    let mut s = lock(&self.stats);
                    s.accepted = s.accepted.saturating_sub(1);
                    *s.rejected.entry(reason_of(&e)).or_default() += 1;
                    continue;
                }
            };
            estimate.input_held = job.held;
            let fault_event = self.fault_change(engine, &estimate);
            let mut errors = 0;
            if let Some(out) = engine.sink.as_mut() {
                if let Err(e) = out.estimate(&estimate) {
                    errors += 1;
                    log_publish_error(&self.name, &mut engine.last_publish_error, &e);
                }
                if let Some(ev) = &fault_event {
                    if let Err(e) = out.fault(ev) {
                        errors += 1;
                        log_publish_error(&self.name, &mut engine.last_publish_error, &e);
                    }
                }
            } else {
                errors += 1 + fault_event.is_some() as u64;
            }
            let mut s = lock(&self.stats);
            s.estimates += 1;
            s.publish_errors += errors;
            if job.held {
                s.input_held += 1;
            }
            if let Some(f) = &estimate.fit {
                if f.skipped {
                    s.skipped_fits += 1;
                } else {
                    s.fits += 1;
                    s.fit_micros += f.micros;
                }
            }
            s.failed_fits += engine.estimator.failed_fits() - failed_before;
            s.window_resets += engine.estimator.window_resets() - resets_before;
            s.fault_events += fault_event.is_some() as u64;
            s.last_estimate = Some(estimate);
        }
        n
    }

    /// The fault event to publish, when the decision (active, or the deviating set) changed.
    fn fault_change(&self, engine: &mut Engine, e: &Estimate) -> Option<FaultEvent> {
        let now = (e.fault.active, e.fault.parameters.clone());
        if now == engine.fault {
            return None;
        }
        engine.fault = now;
        let params = &self.model.parameters;
        let parameters: IndexMap<String, ParameterDeviation> = e
            .fault
            .parameters
            .iter()
            .filter_map(|name| {
                let p = params.iter().find(|p| &p.name == name)?;
                let estimate = *e.parameters.get(name)?;
                let deviation = if p.nominal != 0.0 {
                    (estimate - p.nominal) / p.nominal.abs()
                } else {
                    estimate - p.nominal
                };
                Some((
                    name.clone(),
                    ParameterDeviation {
                        estimate,
                        nominal: p.nominal,
                        deviation,
                    },
                ))
            })
            .collect();
        Some(FaultEvent {
            stream: self.name.clone(),
            t: e.t,
            active: e.fault.active,
            parameters,
        })
    }
}

fn reason_of(e: &SampleError) -> Reason {
    match e {
        SampleError::InputDimension { .. } | SampleError::OutputDimension { .. } => {
            Reason::WrongDimension
        }
        SampleError::NonFinite(_) => Reason::NonFinite,
        SampleError::TimeOrder { .. } => Reason::TimeOrder,
    }
}

fn log_publish_error(stream: &str, last: &mut Option<Instant>, e: &anyhow::Error) {
    let now = Instant::now();
    if last.is_none_or(|l| now.duration_since(l).as_secs() >= 1) {
        *last = Some(now);
        warn!(stream, "publishing failed: {e:#}");
    }
}
