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
use tracing::{error, info, warn};

use crate::config::ServeConfig;

use super::baselines::{serve_baselines, serve_relearn, BaselineStore};
use super::pool::FitPool;
use super::receiver::{Kind, RateLimit, Receiver};
use super::registry::Registry;
use super::sink::{Sink, ZenohSink};
use super::status::{serve_daemon_status, serve_status, DaemonInfo};
use super::stream::{lock, Totals};
use super::timer::keep_time;
use super::{wakeup, Report};

/// How long, past the drain timeout, shutdown waits for the fits still in flight.
const ABORT_GRACE: Duration = Duration::from_millis(300);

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
        }));
        let mut subscribers = Vec::new();
        for (kind, suffix) in [(Kind::Input, "input"), (Kind::Measurement, "measurement")] {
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
        } = self;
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
            session
                .close()
                .await
                .map_err(anyhow::Error::from_boxed)
                .context("closing the Zenoh session")?;
        }
        Ok(report)
    }
}
