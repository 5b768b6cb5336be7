//! What the receiver and the status queryables share: the streams with state and the daemon
//! counts.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::Instant;

use super::stream::{lock, DaemonCounts, FleetStatus, StreamShared, Totals};

/// What the status queryables and the receiver share.
pub(crate) struct Registry {
    pub(super) prefix: String,
    pub(super) max_streams: usize,
    pub(super) streams: RwLock<HashMap<String, Arc<StreamShared>>>,
    pub(super) refused_streams: AtomicU64,
    pub(super) refused_samples: AtomicU64,
    pub(super) bad_key: AtomicU64,
    pub(super) evicted_streams: AtomicU64,
    /// Totals of the evicted streams.
    pub(super) retired: Mutex<Totals>,
    pub(super) started: Instant,
    pub(super) zid: String,
    /// Fleet mode's counts (zeros without it).
    pub(super) fleet: FleetCounters,
}

/// Fleet mode's counts, shared by the receiver, the workers and the status queryable.
#[derive(Debug, Default)]
pub(super) struct FleetCounters {
    /// Whether the daemon runs in fleet mode.
    pub(super) enabled: bool,
    /// The live daemons as last seen (ids, sorted).
    pub(super) members: Mutex<Vec<String>>,
    /// Times the live set changed.
    pub(super) changes: AtomicU64,
    /// Samples of streams other daemons own, dropped unparsed.
    pub(super) not_owned: AtomicU64,
    /// Streams taken over (new here and ours: fetched from the checkpoint and the caches).
    pub(super) takeovers: AtomicU64,
    /// Samples fetched from the publishers' caches at takeovers.
    pub(super) recovered_samples: AtomicU64,
    /// Takeovers started from the samples kept here, without a cache get.
    pub(super) kept_takeovers: AtomicU64,
    /// Streams given away to another daemon.
    pub(super) handed_over: AtomicU64,
    /// Takeovers whose cache gets timed out.
    pub(super) recover_timeouts: AtomicU64,
    /// Times the daemon was cut off (its session lost every link).
    pub(super) cuts: AtomicU64,
    /// Streams found estimated by another daemon meanwhile (a higher epoch), taken over again.
    pub(super) superseded: AtomicU64,
    /// The daemon holds its token back while it keeps the samples of its future streams (the
    /// membership's `!joined`, mirrored with `members` at every change).
    pub(super) joining: std::sync::atomic::AtomicBool,
}

impl FleetCounters {
    /// The status section, None outside fleet mode.
    pub(super) fn status(&self, owned: usize) -> Option<FleetStatus> {
        self.enabled.then(|| FleetStatus {
            members: lock(&self.members).clone(),
            owned_streams: owned,
            ownership_changes: self.changes.load(Ordering::Relaxed),
            not_owned_samples: self.not_owned.load(Ordering::Relaxed),
            takeovers: self.takeovers.load(Ordering::Relaxed),
            recovered_samples: self.recovered_samples.load(Ordering::Relaxed),
            handed_over: self.handed_over.load(Ordering::Relaxed),
            recover_timeouts: self.recover_timeouts.load(Ordering::Relaxed),
            cuts: self.cuts.load(Ordering::Relaxed),
            superseded: self.superseded.load(Ordering::Relaxed),
            joining: self.joining.load(Ordering::Relaxed),
            kept_takeovers: self.kept_takeovers.load(Ordering::Relaxed),
        })
    }
}

impl Registry {
    pub(super) fn daemon_counts(&self, streams: usize) -> DaemonCounts {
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
    pub(super) fn totals(&self) -> (usize, Totals) {
        let streams = self.streams.read().unwrap_or_else(|p| p.into_inner());
        let mut t = lock(&self.retired).clone();
        for s in streams.values() {
            t.add(&s.counts());
        }
        (streams.len(), t)
    }
}
