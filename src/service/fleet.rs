//! Fleet mode: several `kfml serve --fleet` share the streams of one prefix over Zenoh, with no
//! protocol of their own.
//!
//! - **Membership**: each daemon declares a liveliness token `<prefix>/@daemon/<zid>`, and
//!   every daemon watches the set (a liveliness subscriber, after a liveliness get at start).
//! - **Ownership**: rendezvous hashing ([`owner`]) of the stream id over the live members, so
//!   that a daemon joining or leaving moves only the streams it gains or loses. A daemon drops
//!   the samples of the streams it does not own before parsing them.
//! - **Checkpoints**: an owner puts `<prefix>/<stream>/checkpoint` ([`Checkpoint`]: `seq`, `t`,
//!   p̂, owner, epoch) every `checkpoint_every` estimates and when it gives the stream away.
//!   Every daemon keeps the latest checkpoint of every stream ([`CheckpointStore`]) and answers
//!   gets on them, and a zenohd storage on the same keys keeps them across a restart of the
//!   whole fleet.
//! - **Takeover**: a daemon that finds itself the owner of a stream it has no state for (it
//!   joined, its owner left or died, or it restarted) rebuilds the window from the stream's
//!   recent samples: the payloads it kept while another daemon owned the stream ([`Ring`]),
//!   when they reach a whole span back past the checkpoint, else the publisher's zenoh-ext
//!   AdvancedPublisher cache (a get on `<prefix>/<stream>/{input,measurement}/@adv/pub/**`).
//!   It replays those up to the checkpoint's `t` without publishing (its first estimate is then
//!   fitted) and estimates every later one, continuing `seq` from the checkpoint with the next
//!   epoch.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::Duration;

use tracing::debug;
use zenoh::query::{ConsolidationMode, QueryTarget, ReplyKeyExpr};
use zenoh::sample::Sample;

use kfml_core::keys::Keys;
use kfml_core::wire::Checkpoint;

use super::stream::lock;

/// The rendezvous weight of `member` for `stream`: FNV-1a over both, then a 64-bit finaliser
/// (splitmix64), the same on every host and build.
pub fn weight(member: &str, stream: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in member.bytes().chain([0xff]).chain(stream.bytes()) {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h = (h ^ (h >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    h = (h ^ (h >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    h ^ (h >> 31)
}

/// The owner of `stream` among `members` (highest rendezvous weight, ties to the smaller id);
/// none when there are no members.
pub fn owner<'m>(stream: &str, members: impl IntoIterator<Item = &'m String>) -> Option<&'m str> {
    members
        .into_iter()
        .max_by(|a, b| {
            weight(a, stream)
                .cmp(&weight(b, stream))
                .then_with(|| b.cmp(a))
        })
        .map(String::as_str)
}

/// The live daemons as this one sees them.
#[derive(Debug, Clone)]
pub struct Membership {
    /// This daemon's Zenoh id.
    pub me: String,
    /// The live daemons' ids, sorted, this one included once it joined.
    pub members: Vec<String>,
    /// Times the set changed.
    pub changes: u64,
    /// Whether this daemon is a member (its token declared); until then it owns nothing.
    pub joined: bool,
    /// When the set last fell from three or more members to fewer.
    left_full: Option<std::time::Instant>,
}

/// Every other member leaving the set within this long is a lost link, not departures.
pub const COLLAPSE_WITHIN: Duration = Duration::from_millis(100);

impl Membership {
    /// A fleet of one: this daemon.
    pub fn new(me: &str) -> Membership {
        let mut m = Membership::joining(me);
        m.join();
        m
    }

    /// A daemon that watches the set but is not in it yet: it owns nothing, and keeps the
    /// samples of every stream until it [`join`](Membership::join)s.
    pub fn joining(me: &str) -> Membership {
        Membership {
            me: me.to_string(),
            members: vec![],
            changes: 0,
            joined: false,
            left_full: None,
        }
    }

    /// This daemon enters the set (its token is declared); whether the set changed.
    pub fn join(&mut self) -> bool {
        self.joined = true;
        match self.members.binary_search(&self.me) {
            Ok(_) => false,
            Err(i) => {
                self.members.insert(i, self.me.clone());
                true
            }
        }
    }

    /// Whether this daemon will own `stream` once it joined the present set.
    pub fn will_own(&self, stream: &str) -> bool {
        if self.joined {
            return self.owns(stream);
        }
        let with_me = self.members.iter().chain(std::iter::once(&self.me));
        owner(stream, with_me) == Some(self.me.as_str())
    }

    /// The other live daemons.
    pub fn others(&self) -> usize {
        self.members.iter().filter(|m| **m != self.me).count()
    }

    /// Whether every other member left at once (within [`COLLAPSE_WITHIN`] of `now`, from
    /// three or more): this daemon's session lost its link rather than the others all died.
    /// A fleet of two cannot tell the one from the other.
    pub fn collapsed(&self, now: std::time::Instant) -> bool {
        self.joined
            && self.members.len() == 1
            && self
                .left_full
                .is_some_and(|t| now.saturating_duration_since(t) < COLLAPSE_WITHIN)
    }

    /// Whether this daemon owns `stream`.
    pub fn owns(&self, stream: &str) -> bool {
        owner(stream, &self.members) == Some(self.me.as_str())
    }

    /// Adds (`alive`) or removes a member at `now`; whether the set changed. This daemon stays
    /// in it once joined, and enters it only by [`join`](Membership::join).
    pub fn update(&mut self, zid: &str, alive: bool, now: std::time::Instant) -> bool {
        if zid == self.me {
            return false;
        }
        let before = self.members.len();
        let pos = self.members.binary_search_by(|m| m.as_str().cmp(zid));
        let changed = match (alive, pos) {
            (true, Err(i)) => {
                self.members.insert(i, zid.to_string());
                true
            }
            (false, Ok(i)) if zid != self.me => {
                self.members.remove(i);
                true
            }
            _ => false,
        };
        self.changes += changed as u64;
        if before >= 3 && self.members.len() < 3 {
            self.left_full = Some(now);
        }
        changed
    }
}

/// The latest checkpoint of every stream of the prefix, as put by its owners.
#[derive(Debug, Default)]
pub struct CheckpointStore {
    by_stream: Mutex<HashMap<String, Checkpoint>>,
}

impl CheckpointStore {
    /// Keeps `c` unless a later one (higher epoch, or the same epoch and a higher `seq`) is
    /// already there.
    pub fn insert(&self, c: Checkpoint) {
        let mut m = lock(&self.by_stream);
        let later = m
            .get(&c.stream)
            .is_some_and(|old| (old.epoch, old.seq) > (c.epoch, c.seq));
        if !later {
            m.insert(c.stream.clone(), c);
        }
    }

    /// The latest checkpoint of `stream`.
    pub fn get(&self, stream: &str) -> Option<Checkpoint> {
        lock(&self.by_stream).get(stream).cloned()
    }

    /// The checkpoints whose stream `matches`.
    pub fn matching(&self, matches: impl Fn(&str) -> bool) -> Vec<Checkpoint> {
        lock(&self.by_stream)
            .values()
            .filter(|c| matches(&c.stream))
            .cloned()
            .collect()
    }
}

/// What a takeover fetched for one stream.
#[derive(Debug, Default)]
pub struct Recovered {
    /// The stream's latest checkpoint, when any daemon or storage had one.
    pub checkpoint: Option<Checkpoint>,
    /// The recent inputs' payloads, oldest first.
    pub inputs: Vec<Vec<u8>>,
    /// The recent measurements' payloads, oldest first.
    pub measurements: Vec<Vec<u8>>,
    /// Whether both cache gets ended with their final reply (not by the timeout).
    pub complete: bool,
    /// How long the fetch took.
    pub fetch: Duration,
    /// How long it waited before (the grace, other fetches).
    pub queued: Duration,
    /// The stream's learnt baseline was fetched from the fleet (the estimator is made anew
    /// with it).
    pub baseline: bool,
    /// The samples came from the publishers' caches (else from those this daemon kept).
    pub from_cache: bool,
}

/// The baseline a sample of `<prefix>/<stream>/baseline` carries (a put or a reply), when it
/// reads and fits `model` and `window`.
pub fn fitting_baseline(
    sample: &Sample,
    model: &kfml_core::model::Model,
    window: usize,
) -> Option<kfml_core::baseline::Baseline> {
    let b = serde_json::from_slice::<kfml_core::baseline::Baseline>(&sample.payload().to_bytes())
        .map_err(|e| debug!(key = %sample.key_expr(), "an unreadable baseline: {e}"))
        .ok()?;
    b.check(model, window)
        .map_err(|e| debug!(key = %sample.key_expr(), "{e}"))
        .ok()?;
    Some(b)
}

/// Stream `stream`'s learnt baseline from the fleet (a get on `<prefix>/<stream>/baseline`,
/// answered by its owner and every daemon's replica), when one fits `model` and `window`.
pub async fn fetch_baseline(
    session: &zenoh::Session,
    prefix: &str,
    stream: &str,
    timeout: Duration,
    model: &kfml_core::model::Model,
    window: usize,
) -> Option<kfml_core::baseline::Baseline> {
    let key = Keys::new(prefix).baseline(stream);
    get(session, &key, timeout, false)
        .await
        .0
        .iter()
        .find_map(|s| fitting_baseline(s, model, window))
}

/// Whether the session has a link to any router or peer: a daemon without one is cut off
/// from the fleet (the others will take its streams), not left alone in it.
pub async fn connected(session: &zenoh::Session) -> bool {
    let info = session.info();
    info.routers_zid().await.next().is_some() || info.peers_zid().await.next().is_some()
}

/// The latest checkpoint of `stream`: from `store`, else — or also, when `fresh`: the store may
/// have missed some while this daemon was cut off — from a get on
/// `<prefix>/<stream>/checkpoint`, answered by the other daemons and any storage (waiting at
/// most `timeout`).
pub async fn fetch_checkpoint(
    session: &zenoh::Session,
    prefix: &str,
    stream: &str,
    store: &CheckpointStore,
    timeout: Duration,
    fresh: bool,
) -> Option<Checkpoint> {
    let keys = Keys::new(prefix);
    let mut checkpoint = store.get(stream);
    if checkpoint.is_none() || fresh {
        for s in get(session, &keys.checkpoint(stream), timeout, false)
            .await
            .0
        {
            match serde_json::from_slice::<Checkpoint>(&s.payload().to_bytes()) {
                Ok(c)
                    if checkpoint
                        .as_ref()
                        .is_none_or(|b| (c.epoch, c.seq) > (b.epoch, b.seq)) =>
                {
                    checkpoint = Some(c)
                }
                Ok(_) => {}
                Err(e) => debug!(stream, "an unreadable checkpoint: {e}"),
            }
        }
    }
    checkpoint
}

/// Fetches what a takeover of `stream` needs after its `checkpoint`: the samples in its
/// publishers' AdvancedPublisher caches (all of them: a takeover that comes late needs more
/// than a span). Each get waits at most `timeout`.
pub async fn recover(
    session: &zenoh::Session,
    prefix: &str,
    stream: &str,
    checkpoint: Option<Checkpoint>,
    timeout: Duration,
) -> Recovered {
    let keys = Keys::new(prefix);
    let cache = |what: &str| format!("{}/@adv/pub/**", keys.stream(stream, what));
    let (input_key, measurement_key) = (cache("input"), cache("measurement"));
    let (inputs, measurements) = tokio::join!(
        get(session, &input_key, timeout, true),
        get(session, &measurement_key, timeout, true)
    );
    Recovered {
        checkpoint,
        complete: inputs.1 && measurements.1,
        inputs: payloads(inputs.0),
        measurements: payloads(measurements.0),
        fetch: Duration::ZERO,
        queued: Duration::ZERO,
        baseline: false,
        from_cache: true,
    }
}

/// The samples of every reply to a get on `key`, and whether it ended before `timeout` (errors
/// and timeouts give fewer); `cache`: a get on an AdvancedPublisher cache, whose replies carry
/// the samples' own keys.
async fn get(
    session: &zenoh::Session,
    key: &str,
    timeout: Duration,
    cache: bool,
) -> (Vec<Sample>, bool) {
    let start = std::time::Instant::now();
    let mut get = session
        .get(key)
        .with(kfml_io::replies())
        .target(QueryTarget::All)
        .consolidation(ConsolidationMode::None)
        .timeout(timeout);
    if cache {
        get = get.accept_replies(ReplyKeyExpr::Any);
    }
    let replies = match get.await {
        Ok(r) => r,
        Err(e) => {
            debug!(key, "get failed: {e}");
            return (vec![], false);
        }
    };
    let mut out = vec![];
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(s) = reply.into_result() {
            out.push(s);
        }
    }
    (out, start.elapsed() < timeout)
}

fn payloads(samples: Vec<Sample>) -> Vec<Vec<u8>> {
    samples
        .iter()
        .map(|s| s.payload().to_bytes().into_owned())
        .collect()
}

/// The recent samples of a stream another daemon owns, as this daemon received them (its
/// subscribers get every stream's samples): a takeover after the owner left replays them
/// instead of asking the publisher's cache.
#[derive(Debug, Default)]
pub struct Ring {
    /// Input payloads, oldest first.
    pub inputs: std::collections::VecDeque<Vec<u8>>,
    /// Measurement payloads, oldest first.
    pub measurements: std::collections::VecDeque<Vec<u8>>,
}

impl Ring {
    /// Keeps `payload`, dropping the oldest beyond `cap` samples of its kind.
    pub fn push(&mut self, measurement: bool, payload: Vec<u8>, cap: usize) {
        let q = if measurement {
            &mut self.measurements
        } else {
            &mut self.inputs
        };
        if q.len() >= cap {
            q.pop_front();
        }
        q.push_back(payload);
    }
}

/// The zid in a daemon token's key `<prefix>/@daemon/<zid>`.
pub fn token_zid(key: &str) -> Option<&str> {
    key.rsplit_once("/@daemon/").map(|(_, zid)| zid)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ids(n: usize) -> Vec<String> {
        (0..n)
            .map(|i| format!("{:032x}", 0x1234_5678u64 * (i as u64 + 7)))
            .collect()
    }

    #[test]
    fn rendezvous_moves_only_the_streams_of_the_member_that_left() {
        let three = ids(3);
        let two = three[..2].to_vec();
        let streams: Vec<String> = (0..3000).map(|i| format!("robot-{i}")).collect();
        let mut moved = 0;
        let mut counts = [0usize; 3];
        for s in &streams {
            let before = owner(s, &three).unwrap();
            let after = owner(s, &two).unwrap();
            counts[three.iter().position(|m| m == before).unwrap()] += 1;
            if before != three[2] {
                // A stream of a member that stayed keeps its owner.
                assert_eq!(before, after, "{s}");
            } else {
                moved += 1;
            }
        }
        assert_eq!(moved, counts[2]);
        // Balanced within 10 % of a third each.
        for c in counts {
            assert!((900..=1100).contains(&c), "{counts:?}");
        }
    }

    #[test]
    fn the_owner_is_the_same_whatever_the_order_of_the_members() {
        let mut m = ids(4);
        let a: Vec<_> = (0..100)
            .map(|i| owner(&format!("s{i}"), &m).unwrap().to_string())
            .collect();
        m.reverse();
        let b: Vec<_> = (0..100)
            .map(|i| owner(&format!("s{i}"), &m).unwrap().to_string())
            .collect();
        assert_eq!(a, b);
        assert_eq!(owner("s", &[] as &[String]), None);
    }

    #[test]
    fn membership_keeps_itself_and_counts_changes() {
        let now = std::time::Instant::now();
        let mut m = Membership::new("b");
        assert!(m.owns("anything"));
        assert!(m.update("a", true, now));
        assert!(!m.update("a", true, now));
        assert!(!m.update("b", false, now), "this daemon stays a member");
        assert_eq!(m.members, ["a", "b"]);
        assert!(m.update("a", false, now));
        assert_eq!((m.members.len(), m.changes), (1, 2));
        assert!(
            !m.collapsed(now),
            "one departure from two is not a collapse"
        );
    }

    #[test]
    fn a_joining_daemon_owns_nothing_until_it_joins() {
        let now = std::time::Instant::now();
        let mut m = Membership::joining("b");
        assert!(m.update("a", true, now));
        assert!(m.update("c", true, now));
        assert!(!m.update("b", true, now), "only join() adds this daemon");
        assert_eq!(m.others(), 2);
        let streams: Vec<String> = (0..300).map(|i| format!("robot-{i}")).collect();
        assert!(streams.iter().all(|s| !m.owns(s)));
        let mine: Vec<&String> = streams.iter().filter(|s| m.will_own(s)).collect();
        // Rendezvous over {a, b, c}: about a third, and exactly those owned after the join.
        assert!((70..=130).contains(&mine.len()), "{}", mine.len());
        assert!(m.join());
        assert!(!m.join());
        assert_eq!(m.members, ["a", "b", "c"]);
        let owned: Vec<&String> = streams.iter().filter(|s| m.owns(s)).collect();
        assert_eq!(owned, mine);
        assert_eq!(
            m.changes, 2,
            "the join is not counted as a change of the others"
        );
    }

    #[test]
    fn every_other_member_gone_at_once_is_a_collapse() {
        let t = std::time::Instant::now();
        let ms = |d: u64| t + Duration::from_millis(d);
        let mut m = Membership::new("b");
        for z in ["a", "c"] {
            m.update(z, true, t);
        }
        // Both others within a few ms: a lost link.
        m.update("a", false, ms(1000));
        assert!(!m.collapsed(ms(1000)), "one left, one is still there");
        m.update("c", false, ms(1004));
        assert!(m.collapsed(ms(1004)));
        assert!(!m.collapsed(ms(1200)), "past the window it is history");
        // One after the other, seconds apart: two departures.
        for z in ["a", "c"] {
            m.update(z, true, ms(2000));
        }
        m.update("a", false, ms(3000));
        m.update("c", false, ms(5000));
        assert!(!m.collapsed(ms(5000)));
    }

    #[test]
    fn the_store_keeps_the_latest_checkpoint() {
        let c = |epoch, seq| Checkpoint {
            stream: "s".into(),
            owner: "o".into(),
            epoch,
            seq,
            t: seq as f64,
            parameters: kfml_core::wire::ByName::new(std::sync::Arc::from(vec![]), vec![]),
            handed_over: false,
        };
        let store = CheckpointStore::default();
        store.insert(c(0, 10));
        store.insert(c(0, 5));
        assert_eq!(store.get("s").unwrap().seq, 10);
        store.insert(c(1, 3));
        assert_eq!(store.get("s").unwrap().epoch, 1);
        assert_eq!(token_zid("kfml/@daemon/abc"), Some("abc"));
    }
}
