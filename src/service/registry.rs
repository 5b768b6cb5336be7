//! What the receiver and the status queryables share: the streams with state and the daemon
//! counts.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::Instant;

use super::stream::{lock, DaemonCounts, StreamShared, Totals};

/// What the status queryables and the receiver share.
pub(super) struct Registry {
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
