//! The timer task: releases measurements whose input wait is over, evicts idle streams.

use std::cmp::Reverse;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::receiver::Receiver;
use super::stream::lock;

/// Releases the measurements whose input wait is over, and evicts idle streams, until aborted.
pub(super) async fn keep_time(receiver: Arc<Mutex<Receiver>>, idle: Option<Duration>) {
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

pub(super) async fn sleep_until(deadline: Option<Instant>) {
    if let Some(d) = deadline {
        tokio::time::sleep_until(d.into()).await;
    }
}
