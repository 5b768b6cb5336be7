//! The daemon's ROS 2 side ([`crate::ros2`]): the `/diagnostics` publisher, and with rmw_zenoh
//! keys the liveliness tokens that put the daemon in the ROS graph. The JointState subscribers
//! hand their samples to the receiver (`Receiver::handle_joint_state`).
//!
//! The fit workers only refresh their stream's [`Snapshot`] under a lock; a `kfml-diagnostics`
//! thread writes and puts the arrays: every `period` one with every stream's status, and
//! [`FAULT_FLUSH`] after a change of a fault decision one with the statuses of the streams whose
//! decision changed.

use std::collections::HashMap;
use std::sync::{Arc, Condvar, Mutex, OnceLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use tracing::{info, warn};
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use kfml_core::baseline::Baseline;
use kfml_core::model::Model;
use kfml_core::wire::Estimate;

use super::baselines::BaselineStore;
use super::stream::lock;
use crate::config::ServeConfig;
use crate::ros2::config::{DiagnosticsConfig, Ros2Config};
use crate::ros2::diagnostics::{stale, status, Snapshot};
use crate::ros2::keys::KeyFormat;
use crate::ros2::msgs::{to_cdr, DiagnosticArray, Header, Time};
use crate::ros2::rmw::{self, EntityKind, Node};
use crate::ros2::types::{DIAGNOSTIC_ARRAY, JOINT_STATE};

/// How soon after a change of a fault decision the changed statuses go out.
pub const FAULT_FLUSH: Duration = Duration::from_millis(20);

/// The rmw_zenoh entity id of the diagnostics publisher (the node is 0; the JointState
/// subscriptions follow from 2).
const DIAGNOSTICS_ENTITY: u32 = 1;

#[derive(Debug)]
struct Entry {
    snapshot: Snapshot,
    updated: Instant,
}

#[derive(Debug, Default)]
struct Board {
    streams: HashMap<String, Entry>,
    /// Streams whose fault decision changed since the last array, in order.
    changed: Vec<String>,
    /// When the first of them changed.
    changed_at: Option<Instant>,
    stop: bool,
}

/// What the diagnostics thread publishes next.
enum Due {
    /// The statuses of these streams, whose fault decision changed.
    Changed(Vec<String>),
    /// Every stream's status, at the period.
    Full,
    /// Every stream's status, the last time (the daemon stops).
    Last,
}

/// The latest estimate of every stream, for `/diagnostics` (shared by the streams' sinks).
#[derive(Debug)]
pub struct DiagnosticsBoard {
    model: Arc<Model>,
    config: DiagnosticsConfig,
    /// A status older than this is dropped (fleet mode: the stream may be another daemon's now
    /// — [`DiagnosticsConfig::stale_after`]; else the idle timeout).
    drop_after: Option<Duration>,
    /// The learnt baselines, once the daemon has its store.
    baselines: OnceLock<Arc<BaselineStore>>,
    /// The baseline file's, when the decision tests against one.
    file_reference: Option<Arc<Baseline>>,
    board: Mutex<Board>,
    wake: Condvar,
}

impl DiagnosticsBoard {
    /// A board for `config`'s daemon publishing as `diagnostics` says.
    pub fn new(config: &ServeConfig, diagnostics: DiagnosticsConfig) -> DiagnosticsBoard {
        let drop_after = if config.fleet.is_some() {
            Some(diagnostics.stale_after)
        } else {
            config.idle_timeout
        };
        DiagnosticsBoard {
            model: config.model.clone(),
            config: diagnostics,
            drop_after,
            baselines: OnceLock::new(),
            file_reference: config.estimator.reference.clone(),
            board: Mutex::new(Board::default()),
            wake: Condvar::new(),
        }
    }

    /// Gives the board the daemon's baseline store (the `<p>.baseline` values).
    pub fn set_baselines(&self, store: Arc<BaselineStore>) {
        let _ = self.baselines.set(store);
    }

    /// Records `e` as its stream's latest estimate.
    pub fn update(&self, e: &Estimate) {
        let now = Instant::now();
        let mut b = lock(&self.board);
        match b.streams.get_mut(&e.stream) {
            Some(entry) => {
                entry.snapshot.update(e);
                entry.updated = now;
            }
            None => {
                let entry = Entry {
                    snapshot: Snapshot::of(e),
                    updated: now,
                };
                b.streams.insert(e.stream.clone(), entry);
            }
        }
    }

    /// Stream `stream`'s fault decision changed: its status goes out within [`FAULT_FLUSH`].
    pub fn fault_changed(&self, stream: &str) {
        let mut b = lock(&self.board);
        if !b.changed.iter().any(|s| s == stream) {
            b.changed.push(stream.to_string());
        }
        if b.changed_at.is_none() {
            b.changed_at = Some(Instant::now());
            self.wake.notify_one();
        }
    }

    fn stop(&self) {
        lock(&self.board).stop = true;
        self.wake.notify_one();
    }

    /// Waits until the full array is due at `full_at`, changed statuses are, or the board stops.
    fn wait(&self, full_at: Instant) -> Due {
        let mut b = lock(&self.board);
        loop {
            if b.stop {
                return Due::Last;
            }
            let now = Instant::now();
            let urgent_at = b.changed_at.map(|t| t + FAULT_FLUSH);
            if urgent_at.is_some_and(|at| at <= now) {
                b.changed_at = None;
                return Due::Changed(std::mem::take(&mut b.changed));
            }
            if full_at <= now {
                b.changed.clear();
                b.changed_at = None;
                return Due::Full;
            }
            let until = urgent_at.map_or(full_at, |u| u.min(full_at));
            b = self
                .wake
                .wait_timeout(b, until - now)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }

    /// The array of the `only` streams' statuses, or of every stream's; statuses of streams
    /// without an estimate for `stale_after` are STALE, those past `drop_after` are dropped.
    pub fn array(&self, only: Option<&[String]>, stamp: Time) -> DiagnosticArray {
        let now = Instant::now();
        let baselines = self.baselines.get();
        let mut b = lock(&self.board);
        if let Some(limit) = self.drop_after {
            b.streams
                .retain(|_, e| now.duration_since(e.updated) <= limit);
        }
        let mut ids: Vec<&String> = match only {
            Some(ids) => ids
                .iter()
                .filter(|id| b.streams.contains_key(*id))
                .collect(),
            None => b.streams.keys().collect(),
        };
        ids.sort();
        let status = ids
            .into_iter()
            .map(|id| {
                let e = &b.streams[id];
                let learnt = baselines.and_then(|s| s.get(id));
                let reference = learnt.as_deref().or(self.file_reference.as_deref());
                let s = status(
                    &e.snapshot,
                    &self.model,
                    reference,
                    &self.config.hardware_id,
                );
                let age = now.duration_since(e.updated);
                if age > self.config.stale_after {
                    stale(&s, age.as_secs_f64())
                } else {
                    s
                }
            })
            .collect();
        DiagnosticArray {
            header: Header {
                stamp,
                frame_id: String::new(),
            },
            status,
        }
    }
}

/// The wall clock as a ROS time, and in nanoseconds (rmw_zenoh's source time).
fn wall_time() -> (Time, i64) {
    let d = kfml_io::since_epoch();
    let time = Time {
        sec: d.as_secs().min(i32::MAX as u64) as i32,
        nanosec: d.subsec_nanos(),
    };
    (time, d.as_nanos().min(i64::MAX as u128) as i64)
}

/// The daemon's node in the ROS graph (rmw_zenoh keys).
pub fn node(session: &zenoh::Session, ros2: &Ros2Config) -> Node {
    let zid = session.zid().to_string();
    Node {
        domain_id: ros2.domain_id,
        name: format!("kfml_{zid}"),
        zid,
        id: 0,
        namespace: "/".into(),
    }
}

/// The rmw_zenoh token of the daemon's diagnostics publisher on `topic` (its gid is the token's
/// hash).
fn diagnostics_token(node: &Node, topic: &str) -> String {
    node.entity_token(
        EntityKind::Publisher,
        DIAGNOSTICS_ENTITY,
        topic,
        &DIAGNOSTIC_ARRAY,
        rmw::QOS_RELIABLE_VOLATILE_DEPTH_10,
    )
}

/// The rmw_zenoh liveliness tokens of the daemon: its node, its JointState subscriptions and its
/// diagnostics publisher, so that `ros2 node list` and `ros2 topic list` show them. Held until
/// dropped. None with ros2dds keys (the bridge makes the DDS side's graph).
pub async fn declare_graph(
    session: &zenoh::Session,
    ros2: &Ros2Config,
) -> Result<Vec<zenoh::liveliness::LivelinessToken>> {
    if ros2.keys != KeyFormat::RmwZenoh {
        return Ok(vec![]);
    }
    let n = node(session, ros2);
    let mut keys = vec![n.token()];
    if let Some(d) = &ros2.diagnostics {
        keys.push(diagnostics_token(&n, &d.topic));
    }
    for (i, t) in ros2.joint_states.iter().enumerate() {
        keys.push(n.entity_token(
            EntityKind::Subscription,
            DIAGNOSTICS_ENTITY + 1 + i as u32,
            &t.topic,
            &JOINT_STATE,
            rmw::QOS_RELIABLE_VOLATILE_DEPTH_10,
        ));
    }
    let mut tokens = vec![];
    for key in keys {
        let token = session
            .liveliness()
            .declare_token(key.clone())
            .await
            .map_err(anyhow::Error::from_boxed)
            .with_context(|| format!("cannot declare the ROS graph's token {key}"))?;
        tokens.push(token);
    }
    info!(
        node = %n.name,
        domain_id = ros2.domain_id,
        "in the ROS 2 graph (rmw_zenoh): node and {} entity tokens",
        tokens.len() - 1
    );
    Ok(tokens)
}

/// Puts the diagnostics arrays; dropping it puts a last full array and stops the thread.
pub struct DiagnosticsPublisher {
    board: Arc<DiagnosticsBoard>,
    thread: Option<JoinHandle<()>>,
}

impl DiagnosticsPublisher {
    /// Starts publishing `board`'s arrays through `session` (`ros2`'s key format).
    pub fn start(
        session: zenoh::Session,
        ros2: &Ros2Config,
        board: Arc<DiagnosticsBoard>,
    ) -> DiagnosticsPublisher {
        let b = board.clone();
        let key = board.config.key.clone();
        let period = board.config.period;
        // rmw_zenoh readers drop a sample without the attachment, and count a gap in its
        // sequence numbers as lost messages.
        let gid = (ros2.keys == KeyFormat::RmwZenoh).then(|| {
            rmw::gid(&diagnostics_token(
                &node(&session, ros2),
                &board.config.topic,
            ))
        });
        info!(
            period_ms = period.as_millis() as u64,
            "diagnostics ({}) on {key}", board.config.topic
        );
        let thread = std::thread::Builder::new()
            .name("kfml-diagnostics".into())
            .spawn(move || {
                let mut seq: i64 = 0;
                let mut full_at = Instant::now() + period;
                loop {
                    let due = b.wait(full_at);
                    let (stamp, ns) = wall_time();
                    let array = match &due {
                        Due::Changed(ids) => b.array(Some(ids), stamp),
                        Due::Full | Due::Last => {
                            full_at = Instant::now() + period;
                            b.array(None, stamp)
                        }
                    };
                    // A change of a stream gone meanwhile leaves nothing to say; the full array
                    // goes out even when empty.
                    if !array.status.is_empty() || !matches!(due, Due::Changed(_)) {
                        seq += 1;
                        let attachment = gid.map(|g| rmw::attachment(seq, ns, &g));
                        publish(&session, &key, &array, attachment);
                    }
                    if matches!(due, Due::Last) {
                        return;
                    }
                }
            })
            .expect("spawn the diagnostics thread");
        DiagnosticsPublisher {
            board,
            thread: Some(thread),
        }
    }

    /// The board the streams' sinks update.
    pub fn board(&self) -> &Arc<DiagnosticsBoard> {
        &self.board
    }

    /// Puts a last full array and stops the thread (blocks until it has; dropping does the same).
    pub fn stop(self) {
        drop(self);
    }
}

impl Drop for DiagnosticsPublisher {
    fn drop(&mut self) {
        self.board.stop();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn publish(
    session: &zenoh::Session,
    key: &str,
    array: &DiagnosticArray,
    attachment: Option<Vec<u8>>,
) {
    let cdr = match to_cdr(array) {
        Ok(c) => c,
        Err(e) => {
            warn!("writing the diagnostics array: {e}");
            return;
        }
    };
    let mut put = session
        .put(key, cdr)
        .encoding(Encoding::APPLICATION_CDR)
        .congestion_control(CongestionControl::Block);
    if let Some(a) = attachment {
        put = put.attachment(a);
    }
    if let Err(e) = put.wait() {
        warn!("publishing the diagnostics on {key}: {e}");
    }
}
