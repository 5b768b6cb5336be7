//! The receive path, run in Zenoh's receive callback: payload size, parse, check, pair, queue.
//! Everything here is quick; fits run on the pool's threads.

use std::cmp::Reverse;
use std::collections::hash_map::RandomState;
use std::collections::{BinaryHeap, HashMap, HashSet};
use std::hash::BuildHasher;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Result;
use tokio::sync::Notify;
use tracing::{debug, info, warn};
use zenoh::sample::Sample;

use crate::config::{validate_chunk, OnTimeReset, ServeConfig};
use kfml_core::baseline::BaselineChoice;
use kfml_core::estimator::Estimator;
use kfml_core::wire::BaselineStatus;
use kfml_core::wire::{InputSample, MeasurementSample};

use super::baselines::BaselineStore;
use super::intake::{parse_input, parse_measurement, Reason, Rejection};
use super::pairing::{Pairing, Ready};
use super::pool::FitPool;
use super::registry::Registry;
use super::stream::{lock, Job, StreamShared};
use super::Report;

/// Distinct refused stream ids remembered, as 64-bit hashes (≈ 2.4 MB at most); beyond,
/// `refused_streams` stops growing while `refused_samples` still counts.
pub const MAX_REFUSED_IDS: usize = 200_000;

/// Minimum interval between two rejection warnings of one stream.
const LOG_INTERVAL: Duration = Duration::from_secs(1);

/// Which subscriber a sample came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Kind {
    Input,
    Measurement,
}

/// At most one message per interval, counting what it suppressed.
#[derive(Debug, Default)]
pub(super) struct RateLimit {
    pub(super) last: Option<Instant>,
    pub(super) suppressed: u64,
}

impl RateLimit {
    /// Whether to log now; `Some(n)` with the number of messages suppressed since the last.
    pub(super) fn allow(&mut self, now: Instant) -> Option<u64> {
        if self
            .last
            .is_some_and(|l| now.duration_since(l) < LOG_INTERVAL)
        {
            self.suppressed += 1;
            return None;
        }
        self.last = Some(now);
        Some(std::mem::take(&mut self.suppressed))
    }
}

/// The receiver's view of a stream.
pub(super) struct RecvStream {
    pub(super) shared: Arc<StreamShared>,
    pub(super) pairing: Pairing,
    /// The deadline already in the heap for the pairing's oldest waiting measurement.
    pub(super) armed: Option<Instant>,
    pub(super) log: RateLimit,
    /// When the stream was created or last accepted a sample.
    pub(super) last_active: Instant,
}

/// The receive path: everything here is quick; fits run elsewhere.
pub(super) struct Receiver {
    pub(super) config: Arc<ServeConfig>,
    pub(super) registry: Arc<Registry>,
    /// The fit workers.
    pub(super) pool: Arc<FitPool>,
    pub(super) streams: HashMap<String, RecvStream>,
    /// Hashes of the refused stream ids (at most [`MAX_REFUSED_IDS`]).
    pub(super) refused_ids: HashSet<u64>,
    pub(super) id_hasher: RandomState,
    pub(super) deadlines: BinaryHeap<Reverse<(Instant, String)>>,
    /// Wakes [`keep_time`] when a deadline is armed.
    pub(super) timer: Arc<Notify>,
    pub(super) bad_key_log: RateLimit,
    pub(super) refused_log: RateLimit,
    pub(super) ready: Vec<Ready>,
    /// Set at shutdown: samples are ignored.
    pub(super) closed: bool,
    /// The streams' baselines.
    pub(super) baselines: Arc<BaselineStore>,
}

/// A parsed sample.
pub(super) enum Parsed {
    Input(InputSample),
    Measurement(MeasurementSample),
}

impl Parsed {
    pub(super) fn t(&self) -> f64 {
        match self {
            Parsed::Input(i) => i.t,
            Parsed::Measurement(m) => m.t,
        }
    }
}

/// The stream id in `key` (`<prefix>/<stream>/<suffix>`), or why it is not valid (`bad_key`).
pub fn stream_id<'k>(prefix: &str, key: &'k str) -> Result<&'k str, String> {
    let rest = key
        .strip_prefix(prefix)
        .and_then(|r| r.strip_prefix('/'))
        .ok_or_else(|| format!("key {key:?} is not under the prefix"))?;
    let (id, _suffix) = rest
        .rsplit_once('/')
        .ok_or_else(|| format!("key {key:?} has no stream chunk"))?;
    validate_chunk(id).map_err(|r| format!("key {key:?}: {r}"))?;
    Ok(id)
}

impl Receiver {
    /// The stream id in `key`, see [`stream_id`].
    pub(super) fn stream_id<'k>(&self, key: &'k str) -> Result<&'k str, String> {
        stream_id(&self.registry.prefix, key)
    }

    pub(super) fn handle(&mut self, kind: Kind, sample: &Sample, now: Instant) {
        if self.closed {
            return;
        }
        let key = sample.key_expr().as_str();
        let id = match self.stream_id(key) {
            Ok(id) => id,
            Err(reason) => {
                self.registry.bad_key.fetch_add(1, Ordering::Relaxed);
                if let Some(n) = self.bad_key_log.allow(now) {
                    warn!(suppressed = n, "rejected sample (bad_key): {reason}");
                }
                return;
            }
        };
        if !self.streams.contains_key(id) && !self.create(id, now) {
            return;
        }
        let result = self.parse(kind, sample).and_then(|p| {
            if self.jumps_back(id, &p) {
                self.restart(id, p.t(), now);
            }
            self.accept(id, p, now)
        });
        if let Err(rej) = result {
            let s = self.streams.get_mut(id).expect("stream exists");
            s.shared.reject(rej.reason);
            if let Some(n) = s.log.allow(now) {
                warn!(stream = id, key, suppressed = n, "rejected sample ({rej})");
            }
            return;
        }
        self.release(id, now, false);
    }

    /// Checks the payload's size and parses it.
    pub(super) fn parse(&self, kind: Kind, sample: &Sample) -> Result<Parsed, Rejection> {
        let max_payload = self.config.max_payload_bytes;
        let payload = sample.payload();
        if payload.len() > max_payload {
            return Err(Rejection::new(
                Reason::TooLarge,
                format!("{} bytes (at most {max_payload})", payload.len()),
            ));
        }
        let bytes = payload.to_bytes();
        match kind {
            Kind::Input => parse_input(&bytes).map(Parsed::Input),
            Kind::Measurement => parse_measurement(&bytes).map(Parsed::Measurement),
        }
    }

    /// Whether `p` starts a new time sequence of stream `id` (`on_time_reset: restart` and
    /// its `t` more than `time_reset_s` before the last one of its kind).
    pub(super) fn jumps_back(&self, id: &str, p: &Parsed) -> bool {
        if self.config.on_time_reset != OnTimeReset::Restart {
            return false;
        }
        let s = &self.streams[id];
        let last = match p {
            Parsed::Input(_) => s.pairing.last_input_t(),
            Parsed::Measurement(_) => s.pairing.last_measurement_t(),
        };
        last.is_some_and(|last| p.t() < last - self.config.time_reset_s)
    }

    /// Starts stream `id` over at time `t`: what waits for an input is released with the last
    /// input held, then the pairing and (after the queued work) the estimator are new.
    pub(super) fn restart(&mut self, id: &str, t: f64, now: Instant) {
        self.release(id, now, true);
        let fresh = self.new_estimator(id);
        let pairing = self.new_pairing();
        let s = self.streams.get_mut(id).expect("stream exists");
        let last_t = s.pairing.last_measurement_t();
        s.pairing = pairing;
        s.armed = None;
        {
            let mut w = lock(&s.shared.work);
            if w.busy || !w.jobs.is_empty() {
                w.jobs.push_back(Job::Reset(Box::new(fresh)));
            } else {
                // No worker owns the stream (only this thread starts one): reset it here.
                drop(w);
                lock(&s.shared.engine).monitor.restart(fresh);
            }
        }
        let mut st = lock(&s.shared.stats);
        st.time_resets += 1;
        st.last_t = None;
        warn!(
            stream = id,
            t,
            last_t,
            "t went back by more than {} s: a new time sequence, the stream starts over",
            self.config.time_reset_s
        );
    }

    /// Records an accepted sample in stream `id`'s pairing, or says why not.
    pub(super) fn accept(&mut self, id: &str, p: Parsed, now: Instant) -> Result<(), Rejection> {
        let max_queue = self.config.max_queue;
        let s = self.streams.get_mut(id).expect("stream exists");
        match p {
            Parsed::Input(i) => {
                s.pairing.accept_input(i)?;
                lock(&s.shared.stats).inputs += 1;
            }
            Parsed::Measurement(m) => {
                let queued = s.pairing.pending() + lock(&s.shared.work).jobs.len();
                if queued >= max_queue {
                    return Err(Rejection::new(
                        Reason::QueueFull,
                        format!("{queued} measurements already waiting"),
                    ));
                }
                let t = m.t;
                s.pairing.accept_measurement(m, now)?;
                let mut st = lock(&s.shared.stats);
                st.accepted += 1;
                st.last_t = Some(t);
            }
        }
        s.last_active = now;
        Ok(())
    }

    /// A fresh estimator for stream `id`: with the stream's own baseline when it has one
    /// (learnt earlier, or reloaded from `baseline_dir`), unless the decision is against nominal.
    pub(super) fn new_estimator(&self, id: &str) -> Estimator {
        let cfg = &self.config.estimator;
        let mut est = Estimator::new(id, self.config.model.clone(), cfg.clone());
        if cfg.baseline != BaselineChoice::Nominal {
            let own = self
                .baselines
                .get(id)
                .or_else(|| self.baselines.reload(id, &self.config.model, cfg.window));
            if let Some(b) = own {
                est.use_baseline(b, BaselineStatus::Learnt);
            }
        }
        est
    }

    /// The ids of the streams with state.
    pub(super) fn stream_ids(&self) -> impl Iterator<Item = String> + '_ {
        self.streams.keys().cloned()
    }

    /// Makes stream `id` learn its baseline anew from its next measurement (after the work
    /// already queued); whether the stream exists.
    pub(super) fn relearn(&mut self, id: &str) -> bool {
        let Some(s) = self.streams.get(id) else {
            return false;
        };
        let mut w = lock(&s.shared.work);
        if w.busy || !w.jobs.is_empty() {
            w.jobs.push_back(Job::Relearn);
        } else {
            // No worker owns the stream (only the receiver starts one, and we hold it).
            drop(w);
            s.shared.relearn(&mut lock(&s.shared.engine));
        }
        true
    }

    pub(super) fn new_pairing(&self) -> Pairing {
        let model = &self.config.model;
        Pairing::new(
            model.m(),
            model.r(),
            self.config.input_pairing,
            self.config.input_wait,
        )
    }

    /// Creates a stream's state, unless the limit is reached (then counts the refusal).
    pub(super) fn create(&mut self, id: &str, now: Instant) -> bool {
        if self.streams.len() >= self.config.max_streams {
            self.registry
                .refused_samples
                .fetch_add(1, Ordering::Relaxed);
            let hash = self.id_hasher.hash_one(id);
            if self.refused_ids.len() < MAX_REFUSED_IDS && self.refused_ids.insert(hash) {
                self.registry
                    .refused_streams
                    .fetch_add(1, Ordering::Relaxed);
                if let Some(n) = self.refused_log.allow(now) {
                    warn!(
                        stream = id,
                        max_streams = self.config.max_streams,
                        suppressed = n,
                        "stream refused: the daemon is at its stream limit"
                    );
                }
            }
            return false;
        }
        let shared = Arc::new(StreamShared::new(
            id,
            self.new_estimator(id),
            self.config.catch_up,
            self.config.search_defer,
            self.baselines.clone(),
        ));
        let pairing = self.new_pairing();
        self.registry
            .streams
            .write()
            .unwrap_or_else(|p| p.into_inner())
            .insert(id.to_string(), shared.clone());
        self.streams.insert(
            id.to_string(),
            RecvStream {
                shared,
                pairing,
                armed: None,
                log: RateLimit::default(),
                last_active: now,
            },
        );
        debug!(stream = id, "new stream");
        true
    }

    /// Moves the stream's releasable measurements to its work queue and queues the stream
    /// for the fit workers unless it is already queued or running.
    pub(super) fn release(&mut self, id: &str, now: Instant, flush: bool) {
        let Some(s) = self.streams.get_mut(id) else {
            return;
        };
        self.ready.clear();
        s.pairing.release(now, flush, &mut self.ready);
        if let Some(d) = s.pairing.deadline() {
            if s.armed != Some(d) {
                s.armed = Some(d);
                if self
                    .deadlines
                    .peek()
                    .is_none_or(|Reverse((next, _))| d < *next)
                {
                    self.timer.notify_one();
                }
                self.deadlines.push(Reverse((d, id.to_string())));
            }
        } else {
            s.armed = None;
        }
        if self.ready.is_empty() {
            return;
        }
        let start = {
            let mut w = lock(&s.shared.work);
            let now = Instant::now();
            w.jobs
                .extend(self.ready.drain(..).map(|r| Job::Sample(r, now)));
            !std::mem::replace(&mut w.busy, true)
        };
        if start {
            self.pool.submit(s.shared.clone());
        }
    }

    /// Releases the measurements whose input wait is over.
    pub(super) fn expire(&mut self, now: Instant) {
        while let Some(Reverse((next, _))) = self.deadlines.peek() {
            if *next > now {
                break;
            }
            let Reverse((d, id)) = self.deadlines.pop().expect("peeked");
            if self.streams.get(&id).is_some_and(|s| s.armed == Some(d)) {
                debug!(stream = %id, "input wait over; holding the last input");
                self.release(&id, now, false);
            }
        }
    }

    /// Releases every waiting measurement (shutdown), holding the last input.
    pub(super) fn flush(&mut self) {
        let ids: Vec<String> = self.streams.keys().cloned().collect();
        let now = Instant::now();
        for id in ids {
            self.release(&id, now, true);
        }
        self.deadlines.clear();
    }

    /// Evicts the streams idle for `idle_timeout` (no accepted sample, nothing waiting or
    /// queued); their counts go into the daemon's totals.
    pub(super) fn evict(&mut self, now: Instant) {
        let Some(idle) = self.config.idle_timeout else {
            return;
        };
        let stale: Vec<String> = self
            .streams
            .iter()
            .filter(|(_, s)| {
                now.duration_since(s.last_active) >= idle && s.pairing.pending() == 0 && {
                    let w = lock(&s.shared.work);
                    w.jobs.is_empty() && !w.busy
                }
            })
            .map(|(id, _)| id.clone())
            .collect();
        if stale.is_empty() {
            return;
        }
        let mut registry = self
            .registry
            .streams
            .write()
            .unwrap_or_else(|p| p.into_inner());
        let mut retired = lock(&self.registry.retired);
        for id in &stale {
            if let Some(s) = self.streams.remove(id) {
                retired.add(&s.shared.counts());
                self.baselines.evict(id);
                debug!(stream = %id, "stream evicted (idle)");
            }
            registry.remove(id);
        }
        self.registry
            .evicted_streams
            .fetch_add(stale.len() as u64, Ordering::Relaxed);
        info!(
            evicted = stale.len(),
            streams = registry.len(),
            "evicted streams idle for {idle:?}"
        );
    }

    pub(super) fn report(&self) -> Report {
        let (streams, t) = self.registry.totals();
        Report {
            streams,
            accepted: t.accepted,
            estimates: t.estimates,
            rejected: t.rejected
                + self.registry.refused_samples.load(Ordering::Relaxed)
                + self.registry.bad_key.load(Ordering::Relaxed),
            fits: t.fits,
            skipped_fits: t.skipped_fits,
            dropped: t.dropped,
        }
    }
}
