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
//!    `<prefix>/status` with [`stream::DaemonStatus`] (daemon-wide counts and totals);
//! 5. with `--baseline learn`, each stream learns its baseline from its first `baseline_s`
//!    seconds; once learnt it is published on `<prefix>/<stream>/baseline`, answered by a
//!    queryable there, written to `baseline_dir` and reloaded from it at start; a get on
//!    `<prefix>/<stream>/baseline/relearn` makes the stream learn anew ([`baselines`]).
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

//!
//! Modules by role: [`daemon`] (the lifecycle: start, run, drain, stop), [`receiver`] (the
//! receive path: parse, check, pair, queue), [`timer`] (input-wait deadlines and idle
//! eviction), [`status`] (the status queryables), [`pool`] (the fit threads), [`stream`] (a
//! stream's queue, estimator, counters), [`sink`] (publishing to Zenoh), [`intake`] and
//! [`pairing`] (sample parsing and input pairing), [`wakeup`] (the PM QoS request).

pub mod baselines;
pub mod daemon;
mod declared;
pub mod digest;
pub mod fleet;
pub mod intake;
pub mod pairing;
mod pool;
pub mod receiver;
mod registry;
pub mod ros2;
pub mod sink;
mod status;
pub mod stream;
mod timer;
pub mod wakeup;

use std::future::Future;

use anyhow::Result;

use crate::config::ServeConfig;

pub use daemon::Daemon;
pub use receiver::{stream_id, MAX_REFUSED_IDS};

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
