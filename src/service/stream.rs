//! One stream inside the daemon: its queue of accepted measurements, its estimator (owned by
//! whichever worker runs it), its counters and the status answer.

use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tracing::{error, warn};

use kfml_core::detect::FaultKind;
use kfml_core::estimator::{Estimator, SampleError};
use kfml_core::model::Model;
use kfml_core::monitor::Monitor;
use kfml_core::wire::BaselineStatus;
use kfml_core::wire::{Checkpoint, Estimate};

use super::baselines::BaselineStore;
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
    /// Fitted windows whose model failed the adequacy test at p̂ (`adequacy.adequate` false).
    #[serde(default)]
    pub inadequate_windows: u64,
    /// Estimates whose fault is a model mismatch (`fault.kind` = `mismatch`).
    #[serde(default)]
    pub mismatch_windows: u64,
    /// Alarm windows whose change-point search was deferred because the measurement had
    /// waited (the daemon was behind; the search ran on a later alarm window).
    #[serde(default)]
    pub deferred_searches: u64,
    /// Fault events published.
    pub fault_events: u64,
    /// Estimates or fault events the sink failed to publish.
    pub publish_errors: u64,
    /// Times the stream started over because `t` jumped back (`on_time_reset: restart`).
    pub time_resets: u64,
    /// Accepted measurements dropped unestimated at shutdown (drain timeout passed).
    pub dropped: u64,
    /// Samples replayed unpublished at a takeover (the previous owner had estimated them; they
    /// rebuild the window). Not in `accepted`.
    #[serde(default)]
    pub replayed: u64,
}

/// Daemon-wide counts, in every status answer.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DaemonCounts {
    /// Streams with state.
    pub streams: usize,
    /// The stream limit.
    pub max_streams: usize,
    /// Distinct stream ids refused because of the limit (exact up to 200 000 ids, then it
    /// stops growing; `refused_samples` always counts).
    pub refused_streams: u64,
    /// Samples of refused streams.
    pub refused_samples: u64,
    /// Samples on a key whose stream chunk is not a valid stream id (`bad_key`).
    pub bad_key: u64,
    /// Streams evicted after `idle_timeout_ms` without an accepted sample.
    pub evicted_streams: u64,
}

/// Sums of stream counts over the daemon's life (evicted streams included).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Totals {
    /// Measurements accepted.
    pub accepted: u64,
    /// Estimates published.
    pub estimates: u64,
    /// Samples of streams with state rejected, all reasons.
    pub rejected: u64,
    /// Window fits run.
    pub fits: u64,
    /// Window fits skipped (newest window won).
    pub skipped_fits: u64,
    /// Fits that failed or did not converge.
    pub failed_fits: u64,
    /// Fitted windows whose model failed the adequacy test at p̂.
    #[serde(default)]
    pub inadequate_windows: u64,
    /// Estimates whose fault is a model mismatch.
    #[serde(default)]
    pub mismatch_windows: u64,
    /// Alarm windows whose change-point search was deferred.
    #[serde(default)]
    pub deferred_searches: u64,
    /// Estimates or fault events the sink failed to publish.
    pub publish_errors: u64,
    /// Streams started over because `t` jumped back.
    pub time_resets: u64,
    /// Accepted measurements dropped unestimated at shutdown.
    pub dropped: u64,
}

impl Totals {
    /// Adds one stream's counts.
    pub fn add(&mut self, c: &Counts) {
        self.accepted += c.accepted;
        self.estimates += c.estimates;
        self.rejected += c.rejected.values().sum::<u64>();
        self.fits += c.fits;
        self.skipped_fits += c.skipped_fits;
        self.failed_fits += c.failed_fits;
        self.inadequate_windows += c.inadequate_windows;
        self.mismatch_windows += c.mismatch_windows;
        self.deferred_searches += c.deferred_searches;
        self.publish_errors += c.publish_errors;
        self.time_resets += c.time_resets;
        self.dropped += c.dropped;
    }
}

/// A daemon's view of the fleet, in its status (fleet mode only).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FleetStatus {
    /// The live daemons' Zenoh ids, sorted (this one included).
    pub members: Vec<String>,
    /// Streams this daemon owns and has state for.
    pub owned_streams: usize,
    /// Times the live set changed since this daemon started.
    pub ownership_changes: u64,
    /// Samples of streams other daemons own, dropped unparsed.
    pub not_owned_samples: u64,
    /// Streams taken over: new here and owned, rebuilt from a checkpoint and the caches.
    pub takeovers: u64,
    /// Samples fetched from the publishers' caches at takeovers.
    pub recovered_samples: u64,
    /// Streams given away to another daemon.
    pub handed_over: u64,
    /// Takeovers whose cache gets timed out (samples may be missing).
    #[serde(default)]
    pub recover_timeouts: u64,
    /// Times this daemon was cut off from the fleet (no link to any router or peer: it gave
    /// its streams up and took its share back once the link was back).
    #[serde(default)]
    pub cuts: u64,
    /// Streams this daemon found estimated by another meanwhile (a checkpoint of a higher
    /// epoch) and took over again.
    #[serde(default)]
    pub superseded: u64,
    /// Not a member yet: the daemon found a fleet running and holds its token back until the
    /// samples it keeps of the streams it will own reach a span (`fleet.join_wait_ms` at most).
    #[serde(default)]
    pub joining: bool,
    /// Takeovers started from the samples this daemon kept of the stream (no cache get).
    #[serde(default)]
    pub kept_takeovers: u64,
}

/// The answer to `<prefix>/status`: the daemon as a whole.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DaemonStatus {
    /// The key prefix.
    pub prefix: String,
    /// The daemon's Zenoh session id (changes at every start).
    pub zid: String,
    /// Seconds since the daemon started.
    pub uptime_s: f64,
    /// The model's name.
    pub model: String,
    /// The window length N.
    pub window: usize,
    /// Fit workers.
    pub workers: usize,
    /// Idle time after which a stream is evicted, ms (null = never).
    pub idle_timeout_ms: Option<u64>,
    /// Streams, limit, refusals, evictions.
    pub daemon: DaemonCounts,
    /// Sums over every stream the daemon had.
    pub totals: Totals,
    /// Fleet mode: the live daemons and this one's share (absent outside fleet mode).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fleet: Option<FleetStatus>,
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
    /// Fleet mode: the owning daemon (this one) and its epoch for the stream.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub owner: Option<String>,
    /// The stream's ownership epoch (fleet mode).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epoch: Option<u64>,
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
    pub inadequate_windows: u64,
    pub mismatch_windows: u64,
    pub deferred_searches: u64,
    pub fault_events: u64,
    pub publish_errors: u64,
    pub time_resets: u64,
    pub dropped: u64,
    pub replayed: u64,
    pub last_estimate: Option<Estimate>,
}

/// A unit of a stream's work, run in order by its worker.
pub(crate) enum Job {
    /// An accepted measurement, paired with its input, and when it was queued.
    Sample(Ready, Instant),
    /// Start over with this fresh estimator (the stream's clock went back); `seq` continues.
    Reset(Box<Estimator>),
    /// Learn the baseline anew from the next measurement on.
    Relearn,
    /// A takeover: the epoch, the `seq` of the first estimate to publish (None: as counted
    /// here), and the time up to which samples are replayed without publishing.
    Resume {
        next_seq: Option<u64>,
        epoch: u64,
        silent_until: f64,
    },
    /// The stream was given away: put the final checkpoint, then add its counts to the
    /// daemon's totals.
    HandOver {
        /// Where the stream's counts go.
        registry: Arc<super::registry::Registry>,
        /// Put the final checkpoint (a hand-over; not when the daemon is cut off).
        checkpoint: bool,
    },
}

/// The queue between the receiver and the workers.
#[derive(Default)]
pub(crate) struct WorkQueue {
    pub jobs: VecDeque<Job>,
    /// Whether the stream is queued for or running on a fit worker.
    pub busy: bool,
}

/// What only the worker running the stream touches.
pub(crate) struct Engine {
    /// The estimator, with the stream's `seq` across resets and its last fault decision.
    pub monitor: Monitor,
    pub sink: Option<Box<dyn StreamSink>>,
    pub last_publish_error: Option<Instant>,
    /// Fleet mode: this daemon's id, stamped on every estimate (None outside fleet mode).
    pub owner: Option<String>,
    /// The stream's ownership epoch.
    pub epoch: u64,
    /// Estimates between two checkpoints (0: none are put).
    pub checkpoint_every: u64,
    /// Estimates since the last checkpoint.
    pub since_checkpoint: u64,
    /// A takeover under way: the `seq` of its first published estimate (None: as counted
    /// here) and the time up to which samples are replayed without publishing.
    pub resume: Option<(Option<u64>, f64)>,
}

/// A stream, shared by the receiver, the workers and the status queryable.
pub(crate) struct StreamShared {
    pub name: String,
    /// How long a queued measurement may wait and still be fitted.
    pub catch_up: Duration,
    /// A measurement that has waited this long defers its alarm window's change-point search.
    pub search_defer: Duration,
    pub model: Arc<Model>,
    pub window: usize,
    pub work: Mutex<WorkQueue>,
    pub engine: Mutex<Engine>,
    pub stats: Mutex<Stats>,
    /// Where a learnt baseline is kept (and written).
    pub baselines: Arc<BaselineStore>,
}

impl StreamShared {
    /// A new stream with a fresh estimator.
    pub fn new(
        name: &str,
        estimator: Estimator,
        catch_up: Duration,
        search_defer: Duration,
        baselines: Arc<BaselineStore>,
    ) -> StreamShared {
        StreamShared {
            name: name.to_string(),
            catch_up,
            search_defer,
            model: estimator.model().clone(),
            window: estimator.config().window,
            work: Mutex::new(WorkQueue::default()),
            engine: Mutex::new(Engine {
                monitor: Monitor::new(estimator),
                sink: None,
                last_publish_error: None,
                owner: None,
                epoch: 0,
                checkpoint_every: 0,
                since_checkpoint: 0,
                resume: None,
            }),
            stats: Mutex::new(Stats::default()),
            baselines,
        }
    }

    /// Makes the estimator learn its baseline anew (the receiver's relearn, or a queued job).
    pub fn relearn(&self, engine: &mut Engine) {
        let est = engine.monitor.estimator_mut();
        if est.baseline_status() != BaselineStatus::Nominal {
            est.relearn();
            self.baselines.remove(&self.name);
        }
    }

    /// Counts a rejected sample.
    pub fn reject(&self, reason: Reason) {
        *lock(&self.stats).rejected.entry(reason).or_default() += 1;
    }

    /// The status answer.
    pub fn status(&self, daemon: DaemonCounts) -> StreamStatus {
        let s = lock(&self.stats);
        StreamStatus {
            stream: self.name.clone(),
            model: self.model.name.clone(),
            window: self.window,
            last_t: s.last_t,
            counts: counts(&s),
            daemon,
            last_estimate: s.last_estimate.clone(),
            owner: s.last_estimate.as_ref().and_then(|e| e.owner.clone()),
            epoch: s.last_estimate.as_ref().and_then(|e| e.epoch),
        }
    }

    /// Puts the checkpoint after the last published estimate through the stream's sink
    /// (nothing before the first estimate); a failure is counted and logged.
    pub fn put_checkpoint(&self, engine: &mut Engine, handed_over: bool) {
        let Some(c) = self.checkpoint(engine, handed_over) else {
            return;
        };
        if let Some(out) = engine.sink.as_mut() {
            if let Err(e) = out.checkpoint(&c) {
                lock(&self.stats).publish_errors += 1;
                log_publish_error(&self.name, &mut engine.last_publish_error, &e);
            }
        }
    }

    /// The checkpoint after the last published estimate (none before the first).
    fn checkpoint(&self, engine: &Engine, handed_over: bool) -> Option<Checkpoint> {
        let s = lock(&self.stats);
        let e = s.last_estimate.as_ref()?;
        Some(Checkpoint {
            stream: self.name.clone(),
            owner: engine.owner.clone().unwrap_or_default(),
            epoch: engine.epoch,
            seq: e.seq,
            t: e.t,
            parameters: e.parameters.clone(),
            handed_over,
        })
    }

    /// The stream's counts.
    pub fn counts(&self) -> Counts {
        counts(&lock(&self.stats))
    }

    /// Runs every queued job through the estimator and publishes the estimates. When several
    /// measurements are queued the fits have fallen behind: the older ones are still fitted
    /// while they have waited less than `catch_up` (a burst, a slow cold fit), else the newest
    /// window wins: they are stepped without a fit (cheap: the running filter only) and counted
    /// as skipped.
    /// Once `abort` is set (shutdown past its drain timeout) the rest of the queue is dropped
    /// and counted, so that only whole estimates are ever published.
    /// Returns the number of measurements processed. Runs on a blocking worker thread.
    pub fn run_batch(&self, sink: &dyn Sink, abort: &AtomicBool) -> usize {
        let jobs: Vec<Job> = {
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
        // Only the newest measurement of the batch is fitted.
        let newest = jobs.iter().rposition(|j| matches!(j, Job::Sample(..)));
        let mut done = 0;
        let mut jobs = jobs.into_iter().enumerate();
        while let Some((i, job)) = jobs.next() {
            if abort.load(Ordering::Relaxed) {
                let is_sample = |j: &Job| matches!(j, Job::Sample(..));
                let left =
                    usize::from(is_sample(&job)) + jobs.filter(|(_, j)| is_sample(j)).count();
                lock(&self.stats).dropped += left as u64;
                warn!(stream = %self.name, dropped = left, "shutdown: queued measurements dropped");
                break;
            }
            let (job, queued) = match job {
                Job::Sample(job, queued) => (job, queued),
                Job::Reset(fresh) => {
                    engine.monitor.restart(*fresh);
                    continue;
                }
                Job::Relearn => {
                    self.relearn(engine);
                    continue;
                }
                Job::Resume {
                    next_seq,
                    epoch,
                    silent_until,
                } => {
                    engine.epoch = epoch;
                    engine.resume = Some((next_seq, silent_until));
                    continue;
                }
                Job::HandOver {
                    registry,
                    checkpoint,
                } => {
                    if checkpoint {
                        self.put_checkpoint(engine, true);
                    }
                    lock(&registry.retired).add(&self.counts());
                    continue;
                }
            };
            // A takeover: what the previous owner estimated rebuilds the window unpublished;
            // the first estimate after it continues its `seq` and is fitted, however long it
            // waited.
            let mut resumed = false;
            if let Some((next_seq, silent_until)) = engine.resume {
                if job.t <= silent_until {
                    if engine
                        .monitor
                        .step(job.t, &job.u, &job.y, false, job.held)
                        .is_ok()
                    {
                        let mut s = lock(&self.stats);
                        s.accepted = s.accepted.saturating_sub(1);
                        s.replayed += 1;
                    }
                    continue;
                }
                if let Some(next) = next_seq {
                    engine.monitor.resume_at(next);
                }
                engine.resume = None;
                resumed = true;
            }
            done += 1;
            let waited = queued.elapsed();
            let fit = Some(i) == newest || waited < self.catch_up || resumed;
            // Behind by `search_defer`: the change-point search waits for a later alarm window
            // (a fleet faulting at once sheds searches before fits, and before latency).
            engine
                .monitor
                .estimator_mut()
                .defer_search(waited >= self.search_defer);
            let failed_before = engine.monitor.estimator().failed_fits();
            let deferred_before = engine.monitor.estimator().deferred_searches();
            let resets_before = engine.monitor.estimator().window_resets();
            let result = engine.monitor.step(job.t, &job.u, &job.y, fit, job.held);
            let (mut estimate, fault_event, learnt) = match result {
                Ok(out) => (out.estimate, out.fault, out.baseline),
                Err(e) => {
                    // The receiver checks with the estimator's own rules, so this is a bug.
                    error!(stream = %self.name, t = job.t, "estimator refused a checked sample: {e}");
                    let mut s = lock(&self.stats);
                    s.accepted = s.accepted.saturating_sub(1);
                    *s.rejected.entry(reason_of(&e)).or_default() += 1;
                    continue;
                }
            };
            if engine.owner.is_some() {
                estimate.owner = engine.owner.clone();
                estimate.epoch = Some(engine.epoch);
            }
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
            if let Some(b) = learnt {
                let mut b = (*b).clone();
                b.stream = Some(self.name.clone());
                if let Some(out) = engine.sink.as_mut() {
                    if let Err(e) = out.baseline(&b) {
                        errors += 1;
                        log_publish_error(&self.name, &mut engine.last_publish_error, &e);
                    }
                }
                tracing::info!(stream = %self.name, t = estimate.t, "baseline learnt");
                self.baselines.insert(&self.name, Arc::new(b));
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
            let estimator = engine.monitor.estimator();
            s.failed_fits += estimator.failed_fits() - failed_before;
            s.window_resets += estimator.window_resets() - resets_before;
            s.fault_events += fault_event.is_some() as u64;
            s.inadequate_windows += estimate.adequacy.as_ref().is_some_and(|a| !a.adequate) as u64;
            s.mismatch_windows += (estimate.fault.kind == Some(FaultKind::Mismatch)) as u64;
            s.deferred_searches += estimator.deferred_searches() - deferred_before;
            s.last_estimate = Some(estimate);
            drop(s);
            if engine.checkpoint_every > 0 {
                engine.since_checkpoint += 1;
                if engine.since_checkpoint >= engine.checkpoint_every {
                    engine.since_checkpoint = 0;
                    self.put_checkpoint(engine, false);
                }
            }
        }
        done
    }
}

/// Counts from the stats.
fn counts(s: &Stats) -> Counts {
    let rejected = Reason::ALL
        .iter()
        .map(|r| (r.key().to_string(), s.rejected.get(r).copied().unwrap_or(0)))
        .collect();
    Counts {
        accepted: s.accepted,
        estimates: s.estimates,
        pending: s.accepted.saturating_sub(s.estimates + s.dropped),
        inputs: s.inputs,
        input_held: s.input_held,
        rejected,
        fits: s.fits,
        skipped_fits: s.skipped_fits,
        failed_fits: s.failed_fits,
        window_resets: s.window_resets,
        mean_fit_micros: (s.fits > 0).then(|| s.fit_micros as f64 / s.fits as f64),
        inadequate_windows: s.inadequate_windows,
        mismatch_windows: s.mismatch_windows,
        deferred_searches: s.deferred_searches,
        fault_events: s.fault_events,
        publish_errors: s.publish_errors,
        time_resets: s.time_resets,
        dropped: s.dropped,
        replayed: s.replayed,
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
