//! Key expressions the daemon declares for each stream it hears, so that Zenoh routes its
//! samples from a cached route.
//!
//! Zenoh keeps a route per declared key expression (a resource of its routing tables) and
//! reuses it for every sample on that key. A sample on a key nobody declared on the receiving
//! side gets its route computed anew, by matching it against the children of every node on its
//! path: under `<prefix>`, one child per stream that any session declared anything for. The
//! robot-side publishers declare their keys, and an AdvancedPublisher its cache queryable and
//! tokens under them, so the tables hold every stream anyway; without declarations of its own,
//! every sample the daemon received was matched against all of them, in the daemon's session
//! and in a router between (`Resource::get_matches`, a fifth of the daemon's CPU at 300
//! streams behind AdvancedPublishers, see the README's Performance section). A key the receiver
//! declared also makes the sender's side (a router) address it by the receiver's numeric id.
//!
//! The receiver calls [`Declarer::ensure`] from Zenoh's receive callback, where declaring is
//! not allowed (a declaration takes the routing tables' write lock, which the callback's caller
//! holds for reading): the declarations are made by a task, in the order asked.

use std::collections::HashMap;

use tokio::sync::mpsc;
use tracing::{debug, warn};
use zenoh::key_expr::KeyExpr;
use zenoh::sample::Sample;
use zenoh::session::EntityGlobalId;

use kfml_core::keys::Keys;

use super::receiver::Kind;

/// What the task is asked to do, by stream id.
enum Op {
    /// Declare the stream's keys.
    Declare(String),
    /// Declare the heartbeat key of the stream's input (0) or measurement (1) publisher, in
    /// place of the previous publisher's.
    Heartbeat(String, usize, String),
    /// Undeclare the stream's keys.
    Undeclare(String),
}

/// The streams whose keys are declared (or asked to be), and the publisher of each one's input
/// and measurement whose heartbeat key is.
pub(super) struct Declarer {
    tx: mpsc::UnboundedSender<Op>,
    declared: HashMap<String, [Option<EntityGlobalId>; 2]>,
}

impl Declarer {
    /// Starts the declaring task on the current Tokio runtime, for keys under `prefix`; with
    /// `fleet`, each stream's `checkpoint` too (the other daemons' checkpoints arrive there).
    pub(super) fn start(session: zenoh::Session, prefix: &str, fleet: bool) -> Declarer {
        let (tx, rx) = mpsc::unbounded_channel();
        tokio::spawn(run(session, Keys::new(prefix), fleet, rx));
        Declarer {
            tx,
            declared: HashMap::new(),
        }
    }

    /// Declares stream `id`'s keys unless they are already (and only if `kept`: the receiver
    /// keeps the stream, i.e. it was not refused), and the heartbeat key of the AdvancedPublisher
    /// that sent `sample` (`<key>/@adv/pub/<zid>/<eid>/_`, which its sample-miss detection puts
    /// on) when it is a new one. One map lookup per sample once the stream is declared.
    pub(super) fn ensure(
        &mut self,
        id: &str,
        kind: Kind,
        sample: &Sample,
        kept: impl FnOnce() -> bool,
    ) {
        let sources = match self.declared.get_mut(id) {
            Some(s) => s,
            None if kept() => {
                let _ = self.tx.send(Op::Declare(id.to_string()));
                self.declared.entry(id.to_string()).or_default()
            }
            None => return,
        };
        let Some(source) = sample.source_info().map(|s| *s.source_id()) else {
            return;
        };
        let slot = usize::from(kind == Kind::Measurement);
        if sources[slot] != Some(source) {
            sources[slot] = Some(source);
            let key = heartbeat_key(sample.key_expr().as_str(), &source);
            let _ = self.tx.send(Op::Heartbeat(id.to_string(), slot, key));
        }
    }

    /// Undeclares the keys of every stream `keep` says no to (evicted streams).
    pub(super) fn retain(&mut self, keep: impl Fn(&str) -> bool) {
        let tx = &self.tx;
        self.declared.retain(|id, _| {
            let kept = keep(id);
            if !kept {
                let _ = tx.send(Op::Undeclare(id.to_string()));
            }
            kept
        });
    }
}

/// The key an AdvancedPublisher with sample-miss detection puts its heartbeats on (zenoh-ext's
/// `<key>/@adv/pub/<zid>/<eid>/_`, no metadata), from its samples' key and source.
fn heartbeat_key(key: &str, source: &EntityGlobalId) -> String {
    format!("{key}/@adv/pub/{}/{}/_", source.zid(), source.eid())
}

/// A stream's declared keys.
#[derive(Default)]
struct Held {
    keys: Vec<KeyExpr<'static>>,
    heartbeats: [Option<KeyExpr<'static>>; 2],
}

/// Declares `key`, logging a failure (only the route's cache is lost: the samples still
/// arrive).
async fn declare(session: &zenoh::Session, id: &str, key: String) -> Option<KeyExpr<'static>> {
    match session.declare_keyexpr(key.clone()).await {
        Ok(k) => Some(k),
        Err(e) => {
            warn!(stream = %id, "cannot declare {key}: {e}");
            None
        }
    }
}

/// The declaring task: holds the declared key expressions until they are undeclared or the
/// session closes.
async fn run(
    session: zenoh::Session,
    keys: Keys,
    fleet: bool,
    mut rx: mpsc::UnboundedReceiver<Op>,
) {
    let mut held: HashMap<String, Held> = HashMap::new();
    while let Some(op) = rx.recv().await {
        match op {
            Op::Declare(id) => {
                let mut h = Held::default();
                let mut names = vec![keys.measurement(&id), keys.input(&id)];
                if fleet {
                    names.push(keys.checkpoint(&id));
                }
                for key in names {
                    h.keys.extend(declare(&session, &id, key).await);
                }
                held.insert(id, h);
            }
            Op::Heartbeat(id, slot, key) => {
                let new = declare(&session, &id, key).await;
                let beat = &mut held.entry(id).or_default().heartbeats[slot];
                if let Some(old) = std::mem::replace(beat, new) {
                    let _ = session.undeclare(old).await;
                }
            }
            Op::Undeclare(id) => {
                let h = held.remove(&id).unwrap_or_default();
                for k in h.keys.into_iter().chain(h.heartbeats.into_iter().flatten()) {
                    if let Err(e) = session.undeclare(k).await {
                        debug!(stream = %id, "cannot undeclare a key: {e}");
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use kfml_io::zenoh_args::{free_local_port, ZenohArgs};
    use zenoh::Wait;
    use zenoh_ext::{AdvancedPublisherBuilderExt, CacheConfig, MissDetectionConfig};

    use super::*;

    /// The heartbeat key made from a sample's source is the one zenoh-ext's AdvancedPublisher
    /// puts its heartbeats on (seen by a subscriber on `<key>/@adv/pub/**`).
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_heartbeat_key_is_the_advanced_publishers() {
        let port = free_local_port().unwrap();
        let config = ZenohArgs::loopback(Some(port), None).to_config().unwrap();
        let session = zenoh::open(config).await.unwrap();
        let key = "kfml-declared-test/r1/measurement";
        let samples = session.declare_subscriber(key).await.unwrap();
        let beats = session
            .declare_subscriber(format!("{key}/@adv/pub/**"))
            .await
            .unwrap();
        let publisher = session
            .declare_publisher(key)
            .cache(CacheConfig::default().max_samples(10))
            .sample_miss_detection(
                MissDetectionConfig::default().heartbeat(Duration::from_millis(50)),
            )
            .wait()
            .unwrap();
        publisher.put("1").await.unwrap();
        let sample = tokio::time::timeout(Duration::from_secs(5), samples.recv_async())
            .await
            .unwrap()
            .unwrap();
        let source = *sample.source_info().expect("a source").source_id();
        let beat = tokio::time::timeout(Duration::from_secs(5), beats.recv_async())
            .await
            .unwrap()
            .unwrap();
        assert_eq!(
            heartbeat_key(sample.key_expr().as_str(), &source),
            beat.key_expr().as_str()
        );
    }
}
