//! The daemon's lifecycle: open the session, declare the subscribers and queryables, serve,
//! then drain the fits and stop (see the module docs of [`super`]).

use kfml_core::keys::Keys;
use std::collections::hash_map::RandomState;
use std::collections::{BinaryHeap, HashMap, HashSet};
use std::future::Future;
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use tokio::sync::Notify;
use tracing::{debug, error, info, warn};

use crate::config::ServeConfig;

use super::baselines::{serve_baselines, serve_relearn, BaselineStore};
use super::declared::Declarer;
use super::digest::{DigestBuffer, DigestPublisher};
use super::fleet::{self, CheckpointStore, Membership};
use super::pool::FitPool;
use super::receiver::{FleetState, Kind, RateLimit, Receiver};
use super::registry::FleetCounters;
use super::registry::Registry;
use super::ros2::{self, DiagnosticsBoard, DiagnosticsPublisher};
use super::sink::{Sink, ZenohSink};
use super::status::{serve_daemon_status, serve_status, DaemonInfo};
use super::stream::{lock, Totals};
use super::timer::keep_time;
use super::{wakeup, Report};
use kfml_core::wire::Checkpoint;
use zenoh_ext::{AdvancedSubscriberBuilderExt, RecoveryConfig};

/// How often fleet mode checks that the session still has a link.
const LINK_POLL: Duration = Duration::from_millis(100);

/// The shortest hold of a daemon joining a running fleet: long enough to see a sample of
/// every stream (at 1 Hz or faster).
const JOIN_LOOK: Duration = Duration::from_millis(1100);

/// Takeover fetches (checkpoint and cache gets of one stream) run at once.
const FETCHES_AT_ONCE: usize = 8;

/// How long, past the drain timeout, shutdown waits for the fits still in flight.
const ABORT_GRACE: Duration = Duration::from_millis(300);

/// How long [`flush_to_routers`] waits for each router.
const FLUSH_TIMEOUT: Duration = Duration::from_secs(1);

/// A started daemon: session open, subscriptions and queryable declared. [`Daemon::run`] it.
pub struct Daemon {
    pub(super) config: Arc<ServeConfig>,
    pub(super) session: zenoh::Session,
    pub(super) owns_session: bool,
    pub(super) registry: Arc<Registry>,
    pub(super) receiver: Arc<Mutex<Receiver>>,
    pub(super) subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    pub(super) queryable: Queryable,
    pub(super) daemon_queryable: Queryable,
    /// `<prefix>/*/baseline` and `<prefix>/*/baseline/relearn`.
    pub(super) baseline_queryables: (Queryable, Queryable),
    pub(super) baselines: Arc<BaselineStore>,
    /// The CPU wake-up latency request, held until the run ends (`cpu_latency_us`).
    pub(super) wakeup: Option<wakeup::WakeupLatency>,
    /// Fleet mode's declarations.
    pub(super) fleet: Option<FleetParts>,
    /// The digest's publisher (with [`Daemon::start`] and `digest_ms` > 0).
    pub(super) digest: Option<DigestPublisher>,
    /// The ROS 2 diagnostics' publisher (with [`Daemon::start`] and a `ros2` section).
    pub(super) diagnostics: Option<DiagnosticsPublisher>,
    /// The ROS graph's liveliness tokens (rmw_zenoh keys), held while serving.
    pub(super) ros_graph: Vec<zenoh::liveliness::LivelinessToken>,
}

/// What fleet mode declares: the token, the watch on the other tokens, the checkpoints.
pub(super) struct FleetParts {
    /// The daemon's token once declared: at once, or after the hold of a daemon joining a
    /// running fleet ([`join_when_ready`]).
    token: tokio::task::JoinHandle<Option<zenoh::liveliness::LivelinessToken>>,
    /// The watch on the daemons' tokens (kept declared).
    members: zenoh::pubsub::Subscriber<()>,
    /// The checkpoint replica's subscriber (kept declared).
    checkpoints: zenoh::pubsub::Subscriber<()>,
    checkpoint_queryable: Queryable,
    store: Arc<CheckpointStore>,
    /// The sample subscribers: AdvancedSubscribers with recovery of missed samples.
    subscribers: Vec<zenoh_ext::AdvancedSubscriber<()>>,
    /// The watch on the session's links (a cut, and the link back).
    link_watch: tokio::task::JoinHandle<()>,
    /// The baseline replica's subscriber (kept declared).
    baselines: zenoh::pubsub::Subscriber<()>,
}

/// A queryable with the default FIFO handler.
pub(super) type Queryable =
    zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>;

impl Daemon {
    /// Opens a Zenoh session from `config.zenoh` and declares everything; publishes on Zenoh.
    pub async fn start(config: ServeConfig) -> Result<Daemon> {
        let session = zenoh::open(config.zenoh.clone())
            .await
            .map_err(anyhow::Error::from_boxed)
            .context("cannot open the Zenoh session")?;
        let mut sink = ZenohSink::new(session.clone(), &config.prefix);
        if !config.declares_keys() {
            sink = sink.undeclared();
        }
        let digest = config.digest.map(|period| {
            let zid = session.zid().to_string();
            let model = &config.model;
            let names = model.parameters.iter().map(|p| p.name.clone()).collect();
            let buffer = Arc::new(DigestBuffer::new(&zid, names, model.outputs.clone()));
            let key = Keys::new(config.prefix.as_str()).digest(&zid);
            info!(period_ms = period.as_millis() as u64, "digest on {key}");
            DigestPublisher::start(session.clone(), key, buffer, period)
        });
        if let Some(d) = &digest {
            sink = sink.with_digest(d.buffer().clone());
        }
        let diagnostics = config.ros2.as_ref().and_then(|r| {
            let board = Arc::new(DiagnosticsBoard::new(&config, r.diagnostics.clone()?));
            Some(DiagnosticsPublisher::start(session.clone(), r, board))
        });
        if let Some(d) = &diagnostics {
            sink = sink.with_diagnostics(d.board().clone());
        }
        let mut d = Daemon::start_with(config, session, Arc::new(sink)).await?;
        d.owns_session = true;
        d.digest = digest;
        if let Some(p) = &diagnostics {
            p.board().set_baselines(d.baselines.clone());
        }
        d.diagnostics = diagnostics;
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
        let baselines = Arc::new(BaselineStore::open(
            config.baseline_dir.as_deref(),
            &config.model,
            config.estimator.window,
        )?);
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
            fleet: FleetCounters {
                enabled: config.fleet.is_some(),
                members: Mutex::new(vec![session.zid().to_string()]),
                ..FleetCounters::default()
            },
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
            baselines: baselines.clone(),
            fleet: None,
            others: HashMap::new(),
            declarer: config
                .declares_keys()
                .then(|| Declarer::start(session.clone(), &prefix, config.fleet.is_some())),
        }));
        let fleet = match &config.fleet {
            Some(fc) => Some(start_fleet(&session, &prefix, fc, &receiver).await?),
            None => None,
        };
        let mut subscribers = Vec::new();
        for (kind, suffix) in [(Kind::Input, "input"), (Kind::Measurement, "measurement")] {
            if fleet.is_some() {
                continue;
            }
            let key = Keys::new(prefix.as_str()).all(suffix);
            let rx = receiver.clone();
            let sub = session
                .declare_subscriber(key.clone())
                .callback(move |sample| lock(&rx).handle(kind, &sample, Instant::now()))
                .await
                .map_err(anyhow::Error::from_boxed)
                .with_context(|| format!("cannot subscribe to {key}"))?;
            subscribers.push(sub);
        }
        let mut ros_graph = vec![];
        if let Some(r) = &config.ros2 {
            // Plain subscribers in fleet mode too: a ROS publisher keeps no cache to recover from.
            for (i, t) in r.joint_states.iter().enumerate() {
                let rx = receiver.clone();
                let sub = session
                    .declare_subscriber(t.key.clone())
                    .callback(move |sample| {
                        lock(&rx).handle_joint_state(i, &sample, Instant::now())
                    })
                    .await
                    .map_err(anyhow::Error::from_boxed)
                    .with_context(|| format!("cannot subscribe to {} ({})", t.key, t.topic))?;
                info!(
                    topic = %t.topic,
                    joints = t.joints.len(),
                    "sensor_msgs/msg/JointState from {}", t.key
                );
                subscribers.push(sub);
            }
            ros_graph = ros2::declare_graph(&session, r).await?;
        }
        let status_key = Keys::new(prefix.as_str()).all("status");
        let daemon_key = Keys::new(prefix.as_str()).status();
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
        let keys = Keys::new(prefix.as_str());
        let declare = |key: String| {
            let session = session.clone();
            async move {
                session
                    .declare_queryable(key.clone())
                    .await
                    .map_err(anyhow::Error::from_boxed)
                    .with_context(|| format!("cannot declare the queryable {key}"))
            }
        };
        let baseline_queryables = (
            declare(keys.all("baseline")).await?,
            declare(keys.all("baseline/relearn")).await?,
        );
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
            baseline = %config.estimator.baseline,
            workers = config.workers,
            "serving {prefix}/*/input, {prefix}/*/measurement, {status_key}, {daemon_key}, {prefix}/*/baseline, {prefix}/*/baseline/relearn"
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
            baseline_queryables,
            baselines,
            wakeup,
            fleet,
            digest: None,
            diagnostics: None,
            ros_graph,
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
            baseline_queryables,
            baselines,
            wakeup: _wakeup,
            fleet,
            digest,
            diagnostics,
            ros_graph,
        } = self;
        let (fleet_token, fleet_subscribers, fleet_rest, checkpoint_task, link_watch) = match fleet
        {
            Some(f) => {
                let task = tokio::spawn(serve_checkpoints(
                    f.checkpoint_queryable,
                    f.store,
                    config.prefix.clone(),
                ));
                (
                    Some(f.token),
                    f.subscribers,
                    Some((f.members, f.checkpoints, f.baselines)),
                    Some(task),
                    Some(f.link_watch),
                )
            }
            None => (None, vec![], None, None, None),
        };
        let baseline_task = tokio::spawn(serve_baselines(
            baseline_queryables.0,
            baselines.clone(),
            config.prefix.clone(),
        ));
        let relearn_task = tokio::spawn(serve_relearn(
            baseline_queryables.1,
            receiver.clone(),
            baselines,
            config.prefix.clone(),
        ));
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
        if let Some(w) = link_watch {
            // At shutdown the streams are handed over, not given up as by a cut.
            w.abort();
        }

        info!("shutting down: no more samples; finishing the fits in flight");
        for sub in subscribers {
            if let Err(e) = sub.undeclare().await {
                warn!("undeclaring a subscriber: {e}");
            }
        }
        for sub in fleet_subscribers {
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
        // A daemon still holding its token back owns nothing: it just stops.
        let fleet_token = match fleet_token {
            Some(t) if t.is_finished() => t.await.ok().flatten(),
            Some(t) => {
                t.abort();
                None
            }
            None => None,
        };
        if let Some(token) = fleet_token {
            // Hand the streams over: the last checkpoints first, then the token goes, and the
            // new owners take the samples since from the publishers' caches.
            let r = registry.clone();
            if let Err(e) = tokio::task::spawn_blocking(move || hand_over(&r)).await {
                warn!("putting the final checkpoints: {e}");
            }
            // Before the token goes and the session closes: the checkpoints must have left.
            flush_to_routers(&session, FLUSH_TIMEOUT).await;
            if let Err(e) = token.undeclare().await {
                warn!("withdrawing the liveliness token: {e}");
            }
        }
        if let Some(d) = digest {
            // The drained fits' estimates go out in a last digest.
            if let Err(e) = tokio::task::spawn_blocking(move || d.stop()).await {
                warn!("putting the last digest: {e}");
            }
        }
        if let Some(d) = diagnostics {
            // And in a last diagnostics array.
            if let Err(e) = tokio::task::spawn_blocking(move || d.stop()).await {
                warn!("putting the last diagnostics: {e}");
            }
        }
        for token in ros_graph {
            if let Err(e) = token.undeclare().await {
                warn!("withdrawing a ROS graph token: {e}");
            }
        }
        drop(fleet_rest);
        if let Some(t) = checkpoint_task {
            t.abort();
        }
        status_task.abort();
        daemon_status_task.abort();
        baseline_task.abort();
        relearn_task.abort();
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
            // The drained estimates, the last digest and diagnostics must have left first.
            flush_to_routers(&session, FLUSH_TIMEOUT).await;
            session
                .close()
                .await
                .map_err(anyhow::Error::from_boxed)
                .context("closing the Zenoh session")?;
        }
        Ok(report)
    }
}

/// Fleet mode's start ([`super::fleet`]): the liveliness token, the live set (a liveliness get,
/// then a subscriber for the changes), the checkpoint replica and its queryable, and the sample
/// subscribers (AdvancedSubscribers with recovery: a missed sample is fetched from its
/// publisher's cache).
async fn start_fleet(
    session: &zenoh::Session,
    prefix: &str,
    fc: &crate::config::FleetConfig,
    receiver: &Arc<Mutex<Receiver>>,
) -> Result<FleetParts> {
    let keys = Keys::new(prefix);
    let me = session.zid().to_string();
    let zerr = anyhow::Error::from_boxed;
    let store = Arc::new(CheckpointStore::default());
    lock(receiver).fleet = Some(FleetState {
        membership: Membership::joining(&me),
        session: session.clone(),
        runtime: tokio::runtime::Handle::current(),
        checkpoints: store.clone(),
        recover_timeout: fc.recover_timeout,
        checkpoint_every: fc.checkpoint_every,
        fetches: Arc::new(tokio::sync::Semaphore::new(FETCHES_AT_ONCE)),
        receiver: Arc::downgrade(receiver),
        cut: false,
        reconnected: None,
        last_cut: None,
    });
    let update = {
        let rx = receiver.clone();
        move |zid: &str, alive: bool| {
            let mut r = lock(&rx);
            let changed = r
                .fleet
                .as_mut()
                .is_some_and(|f| f.membership.update(zid, alive, Instant::now()));
            if changed {
                r.membership_changed(Instant::now());
            }
        }
    };
    let members = {
        let update = update.clone();
        session
            .liveliness()
            .declare_subscriber(keys.daemon_tokens())
            .history(true)
            .callback(move |sample| {
                if let Some(zid) = fleet::token_zid(sample.key_expr().as_str()) {
                    update(zid, sample.kind() == zenoh::sample::SampleKind::Put);
                }
            })
            .await
            .map_err(zerr)
            .context("cannot watch the daemons' liveliness tokens")?
    };
    // The live set before the first sample, so that no stream is taken for a moment.
    match session
        .liveliness()
        .get(keys.daemon_tokens())
        .timeout(fc.recover_timeout)
        .await
    {
        Ok(replies) => {
            while let Ok(reply) = replies.recv_async().await {
                if let Ok(s) = reply.result() {
                    if let Some(zid) = fleet::token_zid(s.key_expr().as_str()) {
                        update(zid, true);
                    }
                }
            }
        }
        Err(e) => warn!("cannot list the daemons: {e}"),
    }
    let checkpoints = {
        let store = store.clone();
        let rx = Arc::downgrade(receiver);
        session
            .declare_subscriber(keys.all("checkpoint"))
            .callback(move |sample| {
                if let Ok(c) = serde_json::from_slice::<Checkpoint>(&sample.payload().to_bytes()) {
                    if let Some(rx) = rx.upgrade() {
                        lock(&rx).checkpoint_seen(&c, Instant::now());
                    }
                    store.insert(c);
                }
            })
            .await
            .map_err(zerr)
            .context("cannot subscribe to the checkpoints")?
    };
    // Every stream's learnt baseline, kept by every daemon: the next owner of a stream goes on
    // with the baseline its previous owner learnt (and answers gets on it).
    let (baselines, model, window) = {
        let r = lock(receiver);
        (
            r.baselines.clone(),
            r.config.model.clone(),
            r.config.estimator.window,
        )
    };
    let baseline_replica = {
        let (k, store, model) = (keys.clone(), baselines.clone(), model.clone());
        session
            .declare_subscriber(keys.all("baseline"))
            .callback(move |sample| {
                let id = k.stream_of(sample.key_expr().as_str(), "baseline");
                if let (Some(id), Some(b)) = (id, fleet::fitting_baseline(&sample, &model, window))
                {
                    store.keep(id, Arc::new(b));
                }
            })
            .await
            .map_err(zerr)
            .context("cannot subscribe to the baselines")?
    };
    // The baselines learnt before this daemon joined: the replica starts complete (the daemons
    // that learnt them may leave before this one takes their streams).
    match session
        .get(keys.all("baseline"))
        .with(kfml_io::replies())
        .timeout(fc.recover_timeout)
        .await
    {
        Ok(replies) => {
            let mut n = 0;
            while let Ok(reply) = replies.recv_async().await {
                let Ok(s) = reply.result() else { continue };
                let id = keys.stream_of(s.key_expr().as_str(), "baseline");
                if let (Some(id), Some(b)) = (id, fleet::fitting_baseline(s, &model, window)) {
                    baselines.keep(id, Arc::new(b));
                    n += 1;
                }
            }
            if n > 0 {
                info!(baselines = n, "the fleet's learnt baselines kept");
            }
        }
        Err(e) => warn!("cannot get the fleet's baselines: {e}"),
    }
    let checkpoint_queryable = session
        .declare_queryable(keys.all("checkpoint"))
        .await
        .map_err(zerr)
        .context("cannot declare the checkpoint queryable")?;
    let mut subscribers = Vec::new();
    for (kind, suffix) in [(Kind::Input, "input"), (Kind::Measurement, "measurement")] {
        let key = keys.all(suffix);
        let rx = receiver.clone();
        let sub = session
            .declare_subscriber(key.clone())
            .recovery(RecoveryConfig::default().heartbeat())
            .callback(move |sample| lock(&rx).handle(kind, &sample, Instant::now()))
            .await
            .map_err(zerr)
            .with_context(|| format!("cannot subscribe to {key}"))?;
        subscribers.push(sub);
    }
    // Alone (or the whole fleet starting at once): the token at once, and this daemon takes
    // every stream as it comes. Into a running fleet: the token only once the samples kept of
    // the streams it will own reach a span, so that each takeover starts from them, fitted, at
    // the owner's hand-over, instead of from a cache get of the publisher's after it.
    let others = lock(receiver)
        .fleet
        .as_ref()
        .map_or(0, |f| f.membership.others());
    let token_key = keys.daemon_token(&me);
    let token = if others == 0 || fc.join_wait.is_zero() {
        let token = declare_and_join(session, &token_key, receiver).await?;
        info!(zid = %me, members = others + 1, "fleet mode: token {token_key}");
        tokio::spawn(async move { Some(token) })
    } else {
        info!(
            zid = %me,
            others,
            "fleet mode: joining a running fleet; the token waits until the samples kept of \
             this daemon's future streams reach a span (at most {:?})",
            fc.join_wait
        );
        tokio::spawn(join_when_ready(
            session.clone(),
            token_key,
            Arc::downgrade(receiver),
            fc.join_wait,
        ))
    };
    // A daemon that loses every link is cut off, not alone: the others take its streams, and
    // it takes its share back, from their checkpoints, when the link is back.
    let link_watch = {
        let (session, rx) = (session.clone(), Arc::downgrade(receiver));
        tokio::spawn(async move {
            let mut was = true;
            loop {
                tokio::time::sleep(LINK_POLL).await;
                let now = fleet::connected(&session).await;
                if now == was {
                    continue;
                }
                was = now;
                let Some(rx) = rx.upgrade() else { return };
                let mut r = lock(&rx);
                if now {
                    r.reconnected(Instant::now());
                } else {
                    r.disconnected(Instant::now());
                }
            }
        })
    };
    Ok(FleetParts {
        link_watch,
        baselines: baseline_replica,
        token,
        members,
        checkpoints,
        checkpoint_queryable,
        store,
        subscribers,
    })
}

/// Declares this daemon's liveliness token and enters the fleet: the streams it owns in the
/// set are taken over.
async fn declare_and_join(
    session: &zenoh::Session,
    token_key: &str,
    receiver: &Mutex<Receiver>,
) -> Result<zenoh::liveliness::LivelinessToken> {
    let token = session
        .liveliness()
        .declare_token(token_key.to_string())
        .await
        .map_err(anyhow::Error::from_boxed)
        .with_context(|| format!("cannot declare the daemon's liveliness token {token_key}"))?;
    lock(receiver).join(Instant::now());
    Ok(token)
}

/// The hold of a daemon that found a fleet running: every [`LINK_POLL`], whether each stream it
/// will own has a span of kept samples; then (or after `join_wait`, or at once if the others
/// all left) the token is declared and the daemon joins. The token, None if it could not be
/// declared.
async fn join_when_ready(
    session: zenoh::Session,
    token_key: String,
    receiver: std::sync::Weak<Mutex<Receiver>>,
    join_wait: Duration,
) -> Option<zenoh::liveliness::LivelinessToken> {
    let start = Instant::now();
    let seen = loop {
        tokio::time::sleep(LINK_POLL).await;
        let seen = lock(&*receiver.upgrade()?).join_readiness();
        // Samples of every stream come at 1 Hz at least: after JOIN_LOOK each has been seen.
        let all_kept = start.elapsed() >= JOIN_LOOK && seen.ready == seen.streams;
        if seen.others == 0 || all_kept || start.elapsed() >= join_wait {
            break seen;
        }
    };
    let token = match declare_and_join(&session, &token_key, &*receiver.upgrade()?).await {
        Ok(t) => t,
        Err(e) => {
            error!("{e:#}");
            return None;
        }
    };
    let held_s = start.elapsed().as_secs_f64();
    if seen.ready < seen.streams {
        warn!(
            held_s,
            streams = seen.streams,
            kept = seen.ready,
            "joined the fleet before a span of every future stream was kept: the rest start \
             from the publishers' caches"
        );
    } else {
        info!(
            held_s,
            streams = seen.streams,
            "joined the fleet: token {token_key}"
        );
    }
    Some(token)
}

/// Answers gets on `<prefix>/*/checkpoint` from the replica of every stream's latest checkpoint.
async fn serve_checkpoints(queryable: Queryable, store: Arc<CheckpointStore>, prefix: String) {
    let keys = Keys::new(prefix.as_str());
    while let Ok(query) = queryable.recv_async().await {
        let ke = query.key_expr().clone();
        let found = if ke.is_wild() {
            store.matching(|id| {
                zenoh::key_expr::KeyExpr::new(keys.checkpoint(id)).is_ok_and(|k| ke.intersects(&k))
            })
        } else {
            // One stream: a lookup, not a scan of every stream.
            keys.stream_of(ke.as_str(), "checkpoint")
                .and_then(|id| store.get(id))
                .into_iter()
                .collect()
        };
        let answers: Vec<(String, String)> = found
            .into_iter()
            .filter_map(|c| Some((keys.checkpoint(&c.stream), serde_json::to_string(&c).ok()?)))
            .collect();
        for (key, json) in answers {
            if let Err(e) = query
                .reply(key, json)
                .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                .await
            {
                debug!("checkpoint reply failed: {e}");
            }
        }
    }
}

/// Puts the final checkpoint (`handed_over`) of every stream this daemon has, through the
/// streams' own sinks, after its fits drained: the next owner continues `seq` exactly.
fn hand_over(registry: &Registry) {
    let streams: Vec<_> = registry
        .streams
        .read()
        .unwrap_or_else(|p| p.into_inner())
        .values()
        .cloned()
        .collect();
    for s in &streams {
        s.put_checkpoint(&mut lock(&s.engine), true);
    }
    info!(
        streams = streams.len(),
        "handed the streams over: final checkpoints put"
    );
}

/// Waits until every router the session is linked to has what was put before (at most
/// `timeout` per router): a get on the router's admin space (`@/<zid>/router`) is answered only
/// after the router has taken the messages queued before it on the same link. Closing the session
/// right after a put can otherwise lose it — seen: a daemon's final checkpoints, put at SIGTERM,
/// never reached the router's storage. (A peer reached directly, without a router, is not
/// waited for.)
async fn flush_to_routers(session: &zenoh::Session, timeout: Duration) {
    let routers: Vec<_> = session.info().routers_zid().await.collect();
    for zid in routers {
        let key = format!("@/{zid}/router");
        match session.get(&key).timeout(timeout).await {
            Ok(replies) => {
                let mut answered = false;
                while let Ok(r) = replies.recv_async().await {
                    answered |= r.result().is_ok();
                }
                if !answered {
                    debug!("no reply from {key} within {timeout:?}");
                }
            }
            Err(e) => debug!("get {key}: {e}"),
        }
    }
}
