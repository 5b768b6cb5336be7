//! The Zenoh daemon behind `kfml serve` (SPEC §4): one KF-ML estimator per stream.
//!
//! Data flow:
//! 1. two subscribers, `<prefix>/*/input` and `<prefix>/*/measurement`, hand every sample to
//!    the receiver right in Zenoh's receive callback (one lock, no channel or task hop; the
//!    samples of one link arrive in order);
//! 2. the receiver checks the payload size, parses, validates with the estimator's rules and
//!    pairs measurements with inputs ([`pairing`]); a rejected sample is counted by reason,
//!    logged (rate-limited) and changes nothing; an accepted one goes into its stream's queue.
//!    No fit ever runs here (a few µs per sample); a timer task releases the measurements
//!    whose input wait is over and evicts idle streams;
//! 3. a stream with queued work is queued for the `workers` fit threads (streams take
//!    turns), and one of them runs its whole queue ([`stream`]): older samples fitted while
//!    they have waited less than `catch_up`, else stepped without a fit, every estimate
//!    published in `seq` order through a [`sink::Sink`] (Zenoh: `<prefix>/<stream>/estimate`,
//!    `…/fault` on every change of the decision);
//! 4. a queryable on `<prefix>/*/status` answers with [`stream::StreamStatus`] as JSON, one on
//!    `<prefix>/status` with [`stream::DaemonStatus`] (daemon-wide counts and totals).
//!
//! Limits: at most `max_streams` streams have state (samples of further stream ids are refused
//! and counted, distinct refused ids remembered as 64-bit hashes, at most
//! [`MAX_REFUSED_IDS`]); a stream with no accepted sample and no work for `idle_timeout` is
//! evicted (its counts go into the daemon totals). A sample whose `t` jumps back by more than
//! `time_reset_s` is, with `on_time_reset: restart`, the start of a new time sequence: the
//! stream's pairing and estimator start over (queued work of the old sequence is finished
//! first), `seq` continues.
//!
//! Shutdown ([`Daemon::run`]'s future resolves): the subscribers are undeclared, samples
//! arriving after that are ignored, measurements still waiting for an input are released with the
//! last input held, in-flight and queued fits finish and are published (up to
//! `drain_timeout`); past it the queued measurements are dropped and counted (a fit in flight
//! still completes, so only whole estimates are published), then the session is closed.

pub mod intake;
pub mod pairing;
mod pool;
pub mod sink;
pub mod stream;
pub mod wakeup;

use std::cmp::Reverse;
use std::collections::hash_map::RandomState;
use std::collections::{BinaryHeap, HashMap, HashSet};
use std::future::Future;
use std::hash::BuildHasher;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use tokio::sync::Notify;
use tracing::{debug, error, info, warn};
use zenoh::bytes::Encoding;
use zenoh::key_expr::KeyExpr;
use zenoh::sample::Sample;

use crate::config::{validate_chunk, OnTimeReset, ServeConfig};
use kfml_core::estimator::Estimator;
use kfml_core::wire::{InputSample, MeasurementSample};

use intake::{parse_input, parse_measurement, Reason, Rejection};
use pairing::{Pairing, Ready};
use pool::FitPool;
use sink::{Sink, ZenohSink};
use stream::{lock, DaemonCounts, DaemonStatus, Job, StreamShared, Totals};

/// Distinct refused stream ids remembered, as 64-bit hashes (≈ 2.4 MB at most); beyond,
/// `refused_streams` stops growing while `refused_samples` still counts.
pub const MAX_REFUSED_IDS: usize = 200_000;

/// How long, past the drain timeout, shutdown waits for the fits still in flight.
const ABORT_GRACE: Duration = Duration::from_millis(300);

/// Minimum interval between two rejection warnings of one stream.
const LOG_INTERVAL: Duration = Duration::from_secs(1);

/// Runs the daemon until `shutdown` resolves; opens and closes its own Zenoh session.
pub async fn run(config: ServeConfig, shutdown: impl Future<Output = ()>) -> Result<Report> {
    Daemon::start(config).await?.run(shutdown).await
}

pub use kfml_io::shutdown_signal;

/// Totals at the end of a run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Report {
    /// Streams that had state.
    pub streams: usize,
    /// Measurements accepted, all streams.
    pub accepted: u64,
    /// Estimates published (or handed to the sink), all streams.
    pub estimates: u64,
    /// Samples rejected, all streams and reasons, plus refused and bad-key samples.
    pub rejected: u64,
    /// Window fits run.
    pub fits: u64,
    /// Window fits skipped (newest window won).
    pub skipped_fits: u64,
    /// Accepted measurements dropped unestimated at shutdown (past the drain timeout).
    pub dropped: u64,
}

/// Which subscriber a sample came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Input,
    Measurement,
}

/// What the status queryables and the receiver share.
struct Registry {
    prefix: String,
    max_streams: usize,
    streams: RwLock<HashMap<String, Arc<StreamShared>>>,
    refused_streams: AtomicU64,
    refused_samples: AtomicU64,
    bad_key: AtomicU64,
    evicted_streams: AtomicU64,
    /// Totals of the evicted streams.
    retired: Mutex<Totals>,
    started: Instant,
    zid: String,
}

impl Registry {
    fn daemon_counts(&self, streams: usize) -> DaemonCounts {
        DaemonCounts {
            streams,
            max_streams: self.max_streams,
            refused_streams: self.refused_streams.load(Ordering::Relaxed),
            refused_samples: self.refused_samples.load(Ordering::Relaxed),
            bad_key: self.bad_key.load(Ordering::Relaxed),
            evicted_streams: self.evicted_streams.load(Ordering::Relaxed),
        }
    }

    /// Totals over the daemon's life: the streams with state and the evicted ones.
    fn totals(&self) -> (usize, Totals) {
        let streams = self.streams.read().unwrap_or_else(|p| p.into_inner());
        let mut t = lock(&self.retired).clone();
        for s in streams.values() {
            t.add(&s.counts());
        }
        (streams.len(), t)
    }
}

/// A started daemon: session open, subscriptions and queryable declared. [`Daemon::run`] it.
pub struct Daemon {
    config: Arc<ServeConfig>,
    session: zenoh::Session,
    owns_session: bool,
    registry: Arc<Registry>,
    receiver: Arc<Mutex<Receiver>>,
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    queryable: Queryable,
    daemon_queryable: Queryable,
    /// The CPU wake-up latency request, held until the run ends (`cpu_latency_us`).
    wakeup: Option<wakeup::WakeupLatency>,
}

/// A queryable with the default FIFO handler.
type Queryable = zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>;

impl Daemon {
    /// Opens a Zenoh session from `config.zenoh` and declares everything; publishes on Zenoh.
    pub async fn start(config: ServeConfig) -> Result<Daemon> {
        let session = zenoh::open(config.zenoh.clone())
            .await
            .map_err(anyhow::Error::from_boxed)
            .context("cannot open the Zenoh session")?;
        let sink = Arc::new(ZenohSink::new(session.clone(), &config.prefix));
        let mut d = Daemon::start_with(config, session, sink).await?;
        d.owns_session = true;
        Ok(d)
    }

    /// Declares everything on an existing `session`, publishing through `sink`; the session
    /// is left open at the end of the run.
    pub async fn start_with(
        config: ServeConfig,
        session: zenoh::Session,
        sink: Arc<dyn Sink>,
    ) -> Result<Daemon> {
        let prefix = config.prefix.clone();
        let config = Arc::new(config);
        let registry = Arc::new(Registry {
            prefix: prefix.clone(),
            max_streams: config.max_streams,
            streams: RwLock::new(HashMap::new()),
            refused_streams: AtomicU64::new(0),
            refused_samples: AtomicU64::new(0),
            bad_key: AtomicU64::new(0),
            evicted_streams: AtomicU64::new(0),
            retired: Mutex::new(Totals::default()),
            started: Instant::now(),
            zid: session.zid().to_string(),
        });
        let receiver = Arc::new(Mutex::new(Receiver {
            pool: Arc::new(FitPool::start(config.workers, sink)?),
            config: config.clone(),
            registry: registry.clone(),
            streams: HashMap::new(),
            refused_ids: HashSet::new(),
            id_hasher: RandomState::new(),
            deadlines: BinaryHeap::new(),
            timer: Arc::new(Notify::new()),
            bad_key_log: RateLimit::default(),
            refused_log: RateLimit::default(),
            ready: Vec::new(),
            closed: false,
        }));
        let mut subscribers = Vec::new();
        for (kind, suffix) in [(Kind::Input, "input"), (Kind::Measurement, "measurement")] {
            let key = format!("{prefix}/*/{suffix}");
            let rx = receiver.clone();
            let sub = session
                .declare_subscriber(key.clone())
                .callback(move |sample| lock(&rx).handle(kind, &sample, Instant::now()))
                .await
                .map_err(anyhow::Error::from_boxed)
                .with_context(|| format!("cannot subscribe to {key}"))?;
            subscribers.push(sub);
        }
        let status_key = format!("{prefix}/*/status");
        let daemon_key = format!("{prefix}/status");
        let mut queryables = Vec::new();
        for key in [&status_key, &daemon_key] {
            let q = session
                .declare_queryable(key.clone())
                .await
                .map_err(anyhow::Error::from_boxed)
                .with_context(|| format!("cannot declare the queryable {key}"))?;
            queryables.push(q);
        }
        let daemon_queryable = queryables.pop().expect("two queryables");
        let queryable = queryables.pop().expect("two queryables");
        let wakeup = config.cpu_latency_us.and_then(|us| {
            match wakeup::hold(std::path::Path::new(wakeup::CPU_DMA_LATENCY), us) {
                Ok(held) => {
                    info!(us, "holding a CPU wake-up latency request");
                    Some(held)
                }
                Err(e) => {
                    warn!("cpu_latency_us {us}: {e:#}; running without the request");
                    None
                }
            }
        });
        info!(
            prefix = %prefix,
            model = %config.model.name,
            window = config.estimator.window,
            workers = config.workers,
            "serving {prefix}/*/input, {prefix}/*/measurement, {status_key}, {daemon_key}"
        );
        Ok(Daemon {
            config,
            session,
            owns_session: false,
            registry,
            receiver,
            subscribers,
            queryable,
            daemon_queryable,
            wakeup,
        })
    }

    /// The Zenoh session.
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// Serves until `shutdown` resolves, then drains and stops (see the module docs).
    pub async fn run(self, shutdown: impl Future<Output = ()>) -> Result<Report> {
        let Daemon {
            config,
            session,
            owns_session,
            registry,
            receiver,
            subscribers,
            queryable,
            daemon_queryable,
            wakeup: _wakeup,
        } = self;
        let status_task = tokio::spawn(serve_status(queryable, registry.clone()));
        let info = DaemonInfo {
            model: config.model.name.clone(),
            window: config.estimator.window,
            workers: config.workers,
            idle_timeout_ms: config.idle_timeout.map(|d| d.as_millis() as u64),
        };
        let daemon_status_task = tokio::spawn(serve_daemon_status(
            daemon_queryable,
            registry.clone(),
            info,
        ));
        let timer_task = tokio::spawn(keep_time(receiver.clone(), config.idle_timeout));
        shutdown.await;

        info!("shutting down: no more samples; finishing the fits in flight");
        for sub in subscribers {
            if let Err(e) = sub.undeclare().await {
                warn!("undeclaring a subscriber: {e}");
            }
        }
        timer_task.abort();
        let pool = {
            let mut rx = lock(&receiver);
            // A callback still running past the undeclaration finds the receiver closed.
            rx.closed = true;
            rx.flush();
            rx.pool.clone()
        };
        if !pool.wait_idle(config.drain_timeout).await {
            // Queued measurements are dropped from here on; the fits in flight complete.
            pool.abort();
            if !pool.wait_idle(ABORT_GRACE).await {
                error!("fits still running {ABORT_GRACE:?} past the drain timeout; leaving them");
            }
        }
        status_task.abort();
        daemon_status_task.abort();
        let report = lock(&receiver).report();
        pool.close();
        if report.dropped > 0 {
            warn!(
                dropped = report.dropped,
                "measurements dropped unestimated: the drain timeout of {:?} passed",
                config.drain_timeout
            );
        }
        info!(
            streams = report.streams,
            accepted = report.accepted,
            published = report.estimates,
            dropped = report.dropped,
            rejected = report.rejected,
            fits = report.fits,
            skipped_fits = report.skipped_fits,
            "stopped"
        );
        if owns_session {
            session
                .close()
                .await
                .map_err(anyhow::Error::from_boxed)
                .context("closing the Zenoh session")?;
        }
        Ok(report)
    }
}

/// Releases the measurements whose input wait is over, and evicts idle streams, until aborted.
async fn keep_time(receiver: Arc<Mutex<Receiver>>, idle: Option<Duration>) {
    let wake = lock(&receiver).timer.clone();
    // The idle scan runs a few times per idle period (at most every second).
    let scan = idle.map_or(Duration::from_secs(3600), |d| {
        (d / 4).clamp(Duration::from_millis(10), Duration::from_secs(1))
    });
    let mut evict_tick = tokio::time::interval(scan);
    evict_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        let deadline = lock(&receiver).deadlines.peek().map(|Reverse((d, _))| *d);
        tokio::select! {
            _ = wake.notified() => {}
            _ = sleep_until(deadline), if deadline.is_some() => lock(&receiver).expire(Instant::now()),
            _ = evict_tick.tick(), if idle.is_some() => lock(&receiver).evict(Instant::now()),
        }
    }
}

async fn sleep_until(deadline: Option<Instant>) {
    if let Some(d) = deadline {
        tokio::time::sleep_until(d.into()).await;
    }
}

/// At most one message per interval, counting what it suppressed.
#[derive(Debug, Default)]
struct RateLimit {
    last: Option<Instant>,
    suppressed: u64,
}

impl RateLimit {
    /// Whether to log now; `Some(n)` with the number of messages suppressed since the last.
    fn allow(&mut self, now: Instant) -> Option<u64> {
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
struct RecvStream {
    shared: Arc<StreamShared>,
    pairing: Pairing,
    /// The deadline already in the heap for the pairing's oldest waiting measurement.
    armed: Option<Instant>,
    log: RateLimit,
    /// When the stream was created or last accepted a sample.
    last_active: Instant,
}

/// The receive path: everything here is quick; fits run elsewhere.
struct Receiver {
    config: Arc<ServeConfig>,
    registry: Arc<Registry>,
    /// The fit workers.
    pool: Arc<FitPool>,
    streams: HashMap<String, RecvStream>,
    /// Hashes of the refused stream ids (at most [`MAX_REFUSED_IDS`]).
    refused_ids: HashSet<u64>,
    id_hasher: RandomState,
    deadlines: BinaryHeap<Reverse<(Instant, String)>>,
    /// Wakes [`keep_time`] when a deadline is armed.
    timer: Arc<Notify>,
    bad_key_log: RateLimit,
    refused_log: RateLimit,
    ready: Vec<Ready>,
    /// Set at shutdown: samples are ignored.
    closed: bool,
}

/// A parsed sample.
enum Parsed {
    Input(InputSample),
    Measurement(MeasurementSample),
}

impl Parsed {
    fn t(&self) -> f64 {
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
    fn stream_id<'k>(&self, key: &'k str) -> Result<&'k str, String> {
        stream_id(&self.registry.prefix, key)
    }

    fn handle(&mut self, kind: Kind, sample: &Sample, now: Instant) {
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
    fn parse(&self, kind: Kind, sample: &Sample) -> Result<Parsed, Rejection> {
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
    fn jumps_back(&self, id: &str, p: &Parsed) -> bool {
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
    fn restart(&mut self, id: &str, t: f64, now: Instant) {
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
    fn accept(&mut self, id: &str, p: Parsed, now: Instant) -> Result<(), Rejection> {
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

    fn new_estimator(&self, id: &str) -> Estimator {
        Estimator::new(id, self.config.model.clone(), self.config.estimator.clone())
    }

    fn new_pairing(&self) -> Pairing {
        let model = &self.config.model;
        Pairing::new(
            model.m(),
            model.r(),
            self.config.input_pairing,
            self.config.input_wait,
        )
    }

    /// Creates a stream's state, unless the limit is reached (then counts the refusal).
    fn create(&mut self, id: &str, now: Instant) -> bool {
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
    fn release(&mut self, id: &str, now: Instant, flush: bool) {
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
    fn expire(&mut self, now: Instant) {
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
    fn flush(&mut self) {
        let ids: Vec<String> = self.streams.keys().cloned().collect();
        let now = Instant::now();
        for id in ids {
            self.release(&id, now, true);
        }
        self.deadlines.clear();
    }

    /// Evicts the streams idle for `idle_timeout` (no accepted sample, nothing waiting or
    /// queued); their counts go into the daemon's totals.
    fn evict(&mut self, now: Instant) {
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

    fn report(&self) -> Report {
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

/// Answers status queries until the queryable goes away.
async fn serve_status(queryable: Queryable, registry: Arc<Registry>) {
    while let Ok(query) = queryable.recv_async().await {
        let answers: Vec<(String, String)> = {
            let streams = registry.streams.read().unwrap_or_else(|p| p.into_inner());
            let daemon = registry.daemon_counts(streams.len());
            let answer = |id: &str, s: &StreamShared| {
                let json =
                    serde_json::to_string(&s.status(daemon.clone())).expect("status serialises");
                (format!("{}/{id}/status", registry.prefix), json)
            };
            let ke = query.key_expr();
            if !ke.is_wild() {
                // One stream: a lookup, not a scan of every stream.
                ke.as_str()
                    .strip_prefix(registry.prefix.as_str())
                    .and_then(|r| r.strip_prefix('/'))
                    .and_then(|r| r.strip_suffix("/status"))
                    .and_then(|id| streams.get_key_value(id))
                    .map(|(id, s)| answer(id, s))
                    .into_iter()
                    .collect()
            } else {
                streams
                    .iter()
                    .filter(|(id, _)| {
                        KeyExpr::new(format!("{}/{id}/status", registry.prefix))
                            .is_ok_and(|k| ke.intersects(&k))
                    })
                    .map(|(id, s)| answer(id, s))
                    .collect()
            }
        };
        if answers.is_empty() && !query.key_expr().is_wild() {
            let body = serde_json::json!({
                "error": "unknown stream",
                "key": query.key_expr().as_str(),
            });
            if let Err(e) = query
                .reply_err(body.to_string())
                .encoding(Encoding::APPLICATION_JSON)
                .await
            {
                debug!("status reply failed: {e}");
            }
        }
        for (key, json) in answers {
            if let Err(e) = query
                .reply(key, json)
                .encoding(Encoding::APPLICATION_JSON)
                .await
            {
                debug!("status reply failed: {e}");
            }
        }
    }
}

/// The fixed part of the daemon's status.
struct DaemonInfo {
    model: String,
    window: usize,
    workers: usize,
    idle_timeout_ms: Option<u64>,
}

/// Answers `<prefix>/status` queries until the queryable goes away.
async fn serve_daemon_status(queryable: Queryable, registry: Arc<Registry>, info: DaemonInfo) {
    while let Ok(query) = queryable.recv_async().await {
        let (streams, totals) = registry.totals();
        let status = DaemonStatus {
            prefix: registry.prefix.clone(),
            zid: registry.zid.clone(),
            uptime_s: registry.started.elapsed().as_secs_f64(),
            model: info.model.clone(),
            window: info.window,
            workers: info.workers,
            idle_timeout_ms: info.idle_timeout_ms,
            daemon: registry.daemon_counts(streams),
            totals,
        };
        let json = serde_json::to_string(&status).expect("status serialises");
        let key = format!("{}/status", registry.prefix);
        if let Err(e) = query
            .reply(key, json)
            .encoding(Encoding::APPLICATION_JSON)
            .await
        {
            debug!("daemon status reply failed: {e}");
        }
    }
}
