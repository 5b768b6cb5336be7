//! The Zenoh daemon behind `kfml serve` (SPEC §4): one KF-ML estimator per stream.
//!
//! Data flow:
//! 1. two subscribers, `<prefix>/*/input` and `<prefix>/*/measurement`, push every sample
//!    into one bounded channel from Zenoh's receive callback (a full channel blocks the
//!    callback, which pushes back on the link: nothing is dropped, and with
//!    `CongestionControl::Block` on the sender nothing is lost end to end);
//! 2. the receiver task takes them in arrival order, checks the payload size, parses,
//!    validates with the estimator's rules and pairs measurements with inputs
//!    ([`pairing`]); a rejected sample is counted by reason, logged (rate-limited) and changes
//!    nothing; an accepted one goes into its stream's queue. No fit ever runs here;
//! 3. a stream with queued work gets a driver task, which waits for one of `workers` permits
//!    (a fair semaphore, so streams take turns) and runs the whole queue on a blocking thread
//!    ([`stream`]): older samples stepped without a fit, the newest with one, every estimate
//!    published in `seq` order through a [`sink::Sink`] (Zenoh: `<prefix>/<stream>/estimate`,
//!    `…/fault` on every change of the decision);
//! 4. a queryable on `<prefix>/*/status` answers with [`stream::StreamStatus`] as JSON.
//!
//! Shutdown ([`Daemon::run`]'s future resolves): the subscribers are undeclared, samples already
//! received are still handled, measurements still waiting for an input are released with the
//! last input held, in-flight and queued fits finish and are published (up to
//! `drain_timeout`), then the session is closed.

pub mod intake;
pub mod pairing;
pub mod sink;
pub mod stream;

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap, HashSet};
use std::future::Future;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use tokio::sync::Semaphore;
use tokio::task::JoinSet;
use tracing::{debug, error, info, warn};
use zenoh::bytes::Encoding;
use zenoh::key_expr::KeyExpr;
use zenoh::sample::Sample;

use crate::config::{validate_chunk, ServeConfig};
use crate::estimator::Estimator;

use intake::{parse_input, parse_measurement, Reason, Rejection};
use pairing::{Pairing, Ready};
use sink::{Sink, ZenohSink};
use stream::{lock, DaemonCounts, StreamShared};

/// Samples the receive callback may queue ahead of the receiver before it blocks.
pub const INTAKE_CAPACITY: usize = 8192;

/// Distinct refused stream ids remembered (beyond, refused samples are still counted).
const MAX_REFUSED_IDS: usize = 65536;

/// Minimum interval between two rejection warnings of one stream.
const LOG_INTERVAL: Duration = Duration::from_secs(1);

/// Runs the daemon until `shutdown` resolves; opens and closes its own Zenoh session.
pub async fn run(config: ServeConfig, shutdown: impl Future<Output = ()>) -> Result<Report> {
    Daemon::start(config).await?.run(shutdown).await
}

/// Resolves on SIGINT or SIGTERM (Ctrl-C only, off Unix).
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(e) => {
                warn!("cannot listen for SIGTERM: {e}");
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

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
}

/// Which subscriber a sample came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Input,
    Measurement,
}

/// What the status queryable and the receiver share.
struct Registry {
    prefix: String,
    max_streams: usize,
    streams: RwLock<HashMap<String, Arc<StreamShared>>>,
    refused_streams: AtomicU64,
    refused_samples: AtomicU64,
    bad_key: AtomicU64,
}

impl Registry {
    fn daemon_counts(&self, streams: usize) -> DaemonCounts {
        DaemonCounts {
            streams,
            max_streams: self.max_streams,
            refused_streams: self.refused_streams.load(Ordering::Relaxed),
            refused_samples: self.refused_samples.load(Ordering::Relaxed),
            bad_key: self.bad_key.load(Ordering::Relaxed),
        }
    }
}

/// A started daemon: session open, subscriptions and queryable declared. [`Daemon::run`] it.
pub struct Daemon {
    config: Arc<ServeConfig>,
    session: zenoh::Session,
    owns_session: bool,
    sink: Arc<dyn Sink>,
    registry: Arc<Registry>,
    intake: flume::Receiver<(Kind, Sample)>,
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    queryable: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
}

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
        let (tx, rx) = flume::bounded(INTAKE_CAPACITY);
        let mut subscribers = Vec::new();
        for (kind, suffix) in [(Kind::Input, "input"), (Kind::Measurement, "measurement")] {
            let key = format!("{prefix}/*/{suffix}");
            let tx = tx.clone();
            // One channel for both keys keeps their arrival order; `send` blocks when full
            // (back-pressure on the link) and fails only once the daemon stopped receiving.
            let sub = session
                .declare_subscriber(key.clone())
                .callback(move |sample| {
                    let _ = tx.send((kind, sample));
                })
                .await
                .map_err(anyhow::Error::from_boxed)
                .with_context(|| format!("cannot subscribe to {key}"))?;
            subscribers.push(sub);
        }
        let status_key = format!("{prefix}/*/status");
        let queryable = session
            .declare_queryable(status_key.clone())
            .await
            .map_err(anyhow::Error::from_boxed)
            .with_context(|| format!("cannot declare the queryable {status_key}"))?;
        info!(
            prefix = %prefix,
            model = %config.model.name,
            window = config.estimator.window,
            workers = config.workers,
            "serving {prefix}/*/input, {prefix}/*/measurement, {status_key}"
        );
        let registry = Arc::new(Registry {
            prefix,
            max_streams: config.max_streams,
            streams: RwLock::new(HashMap::new()),
            refused_streams: AtomicU64::new(0),
            refused_samples: AtomicU64::new(0),
            bad_key: AtomicU64::new(0),
        });
        Ok(Daemon {
            config: Arc::new(config),
            session,
            owns_session: false,
            sink,
            registry,
            intake: rx,
            subscribers,
            queryable,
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
            sink,
            registry,
            intake,
            subscribers,
            queryable,
        } = self;
        let status_task = tokio::spawn(serve_status(queryable, registry.clone()));
        let mut rx = Receiver {
            workers: Arc::new(Semaphore::new(config.workers.max(1))),
            config: config.clone(),
            registry: registry.clone(),
            sink,
            streams: HashMap::new(),
            refused_ids: HashSet::new(),
            deadlines: BinaryHeap::new(),
            drivers: JoinSet::new(),
            bad_key_log: RateLimit::default(),
            ready: Vec::new(),
        };
        tokio::pin!(shutdown);
        loop {
            let deadline = rx.deadlines.peek().map(|Reverse((d, _))| *d);
            tokio::select! {
                _ = &mut shutdown => break,
                ev = intake.recv_async() => match ev {
                    Ok((kind, sample)) => rx.handle(kind, &sample, Instant::now()),
                    Err(_) => {
                        error!("the Zenoh subscribers stopped");
                        break;
                    }
                },
                _ = sleep_until(deadline), if deadline.is_some() => rx.expire(Instant::now()),
                Some(res) = rx.drivers.join_next(), if !rx.drivers.is_empty() => {
                    if let Err(e) = res {
                        error!("a stream driver failed: {e}");
                    }
                }
            }
        }

        info!("shutting down: no more samples; finishing the fits in flight");
        // Undeclare while still draining the channel: a receive callback blocked on a full
        // channel must be able to finish. Samples received until then are still handled.
        let undeclare = tokio::spawn(async move {
            for sub in subscribers {
                if let Err(e) = sub.undeclare().await {
                    warn!("undeclaring a subscriber: {e}");
                }
            }
        });
        tokio::pin!(undeclare);
        loop {
            tokio::select! {
                _ = &mut undeclare => break,
                ev = intake.recv_async() => match ev {
                    Ok((kind, sample)) => rx.handle(kind, &sample, Instant::now()),
                    Err(_) => break,
                },
            }
        }
        let now = Instant::now();
        while let Ok((kind, sample)) = intake.try_recv() {
            rx.handle(kind, &sample, now);
        }
        rx.flush();
        let drained = tokio::time::timeout(config.drain_timeout, async {
            while let Some(res) = rx.drivers.join_next().await {
                if let Err(e) = res {
                    error!("a stream driver failed: {e}");
                }
            }
        })
        .await;
        if drained.is_err() {
            error!(
                "fits still running after {:?}; their estimates are not published",
                config.drain_timeout
            );
        }
        status_task.abort();
        let report = rx.report();
        info!(
            streams = report.streams,
            accepted = report.accepted,
            published = report.estimates,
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
}

/// The receive path: everything here is quick; fits run elsewhere.
struct Receiver {
    config: Arc<ServeConfig>,
    registry: Arc<Registry>,
    sink: Arc<dyn Sink>,
    workers: Arc<Semaphore>,
    streams: HashMap<String, RecvStream>,
    refused_ids: HashSet<String>,
    deadlines: BinaryHeap<Reverse<(Instant, String)>>,
    drivers: JoinSet<()>,
    bad_key_log: RateLimit,
    ready: Vec<Ready>,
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
        if !self.streams.contains_key(id) && !self.create(id) {
            return;
        }
        let max_payload = self.config.max_payload_bytes;
        let max_queue = self.config.max_queue;
        let s = self.streams.get_mut(id).expect("stream exists");
        let payload = sample.payload();
        let result = if payload.len() > max_payload {
            Err(Rejection::new(
                Reason::TooLarge,
                format!("{} bytes (at most {max_payload})", payload.len()),
            ))
        } else {
            let bytes = payload.to_bytes();
            match kind {
                Kind::Input => parse_input(&bytes).and_then(|i| s.pairing.accept_input(i)),
                Kind::Measurement => parse_measurement(&bytes)
                    .and_then(|m| {
                        let queued = s.pairing.pending() + lock(&s.shared.work).jobs.len();
                        if queued >= max_queue {
                            return Err(Rejection::new(
                                Reason::QueueFull,
                                format!("{queued} measurements already waiting"),
                            ));
                        }
                        let t = m.t;
                        s.pairing.accept_measurement(m, now).map(|()| t)
                    })
                    .map(|t| {
                        let mut st = lock(&s.shared.stats);
                        st.accepted += 1;
                        st.last_t = Some(t);
                    }),
            }
        };
        match result {
            Ok(()) => {
                if kind == Kind::Input {
                    lock(&s.shared.stats).inputs += 1;
                }
            }
            Err(rej) => {
                s.shared.reject(rej.reason);
                if let Some(n) = s.log.allow(now) {
                    warn!(stream = id, key, suppressed = n, "rejected sample ({rej})");
                }
                return;
            }
        }
        let id = id.to_string();
        self.release(&id, now, false);
    }

    /// Creates a stream's state, unless the limit is reached (then counts the refusal).
    fn create(&mut self, id: &str) -> bool {
        if self.streams.len() >= self.config.max_streams {
            self.registry
                .refused_samples
                .fetch_add(1, Ordering::Relaxed);
            if self.refused_ids.len() < MAX_REFUSED_IDS && self.refused_ids.insert(id.into()) {
                self.registry
                    .refused_streams
                    .fetch_add(1, Ordering::Relaxed);
                warn!(
                    stream = id,
                    max_streams = self.config.max_streams,
                    "stream refused: the daemon is at its stream limit"
                );
            }
            return false;
        }
        let model = &self.config.model;
        let estimator = Estimator::new(id, model.clone(), self.config.estimator.clone());
        let shared = Arc::new(StreamShared::new(id, estimator));
        self.registry
            .streams
            .write()
            .unwrap_or_else(|p| p.into_inner())
            .insert(id.to_string(), shared.clone());
        self.streams.insert(
            id.to_string(),
            RecvStream {
                shared,
                pairing: Pairing::new(
                    model.m(),
                    model.r(),
                    self.config.input_pairing,
                    self.config.input_wait,
                ),
                armed: None,
                log: RateLimit::default(),
            },
        );
        info!(stream = id, "new stream");
        true
    }

    /// Moves the stream's releasable measurements to its work queue and starts a driver.
    fn release(&mut self, id: &str, now: Instant, flush: bool) {
        let Some(s) = self.streams.get_mut(id) else {
            return;
        };
        self.ready.clear();
        s.pairing.release(now, flush, &mut self.ready);
        if let Some(d) = s.pairing.deadline() {
            if s.armed != Some(d) {
                s.armed = Some(d);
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
            w.jobs.extend(self.ready.drain(..));
            !std::mem::replace(&mut w.busy, true)
        };
        if start {
            let shared = s.shared.clone();
            let sink = self.sink.clone();
            let workers = self.workers.clone();
            self.drivers.spawn(drive(shared, sink, workers));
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

    fn report(&self) -> Report {
        let mut r = Report {
            streams: self.streams.len(),
            rejected: self.registry.refused_samples.load(Ordering::Relaxed)
                + self.registry.bad_key.load(Ordering::Relaxed),
            ..Report::default()
        };
        for s in self.streams.values() {
            let st = lock(&s.shared.stats);
            r.accepted += st.accepted;
            r.estimates += st.estimates;
            r.rejected += st.rejected.values().sum::<u64>();
            r.fits += st.fits;
            r.skipped_fits += st.skipped_fits;
        }
        r
    }
}

/// Runs a stream's queue on the worker pool until it is empty. One driver per busy stream.
async fn drive(stream: Arc<StreamShared>, sink: Arc<dyn Sink>, workers: Arc<Semaphore>) {
    loop {
        // Waiting here (not in the blocking pool) bounds the fits to `workers` at a time, and
        // the semaphore's FIFO order lets streams take turns.
        let Ok(permit) = workers.clone().acquire_owned().await else {
            return;
        };
        let s = stream.clone();
        let k = sink.clone();
        let done = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            s.run_batch(&*k)
        })
        .await;
        if let Err(e) = done {
            error!(stream = %stream.name, "fit worker panicked: {e}");
        }
        let mut w = lock(&stream.work);
        if w.jobs.is_empty() {
            w.busy = false;
            return;
        }
    }
}

/// Answers status queries until the queryable goes away.
async fn serve_status(
    queryable: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
    registry: Arc<Registry>,
) {
    while let Ok(query) = queryable.recv_async().await {
        let answers: Vec<(String, String)> = {
            let streams = registry.streams.read().unwrap_or_else(|p| p.into_inner());
            let daemon = registry.daemon_counts(streams.len());
            streams
                .iter()
                .filter_map(|(id, s)| {
                    let key = format!("{}/{id}/status", registry.prefix);
                    let ke = KeyExpr::new(key.clone()).ok()?;
                    query.key_expr().intersects(&ke).then(|| {
                        let json = serde_json::to_string(&s.status(daemon.clone()))
                            .expect("status serialises");
                        (key, json)
                    })
                })
                .collect()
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
