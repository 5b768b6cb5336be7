//! # kfml-io — the I/O shared by the `kfml` command and `sim-publisher`
//!
//! - [`files`]: loading model, scenario and data files, naming the file in every error;
//! - [`zenoh_args`]: the Zenoh flags every command takes (`-m`, `-e`, `-l`,
//!   `--no-multicast-scouting`, `--zenoh-config`, `--cfg`) turned into one `zenoh::Config`;
//! - [`logging`]: `--log-format text|json` and the `tracing` subscriber;
//! - [`simpub`]: publishing simulated streams (the core's simulator) over Zenoh, used by
//!   `sim-publisher` and `kfml demo`;
//! - [`shutdown_signal`]: SIGINT / SIGTERM as a future;
//! - [`since_epoch`]: the wall clock;
//! - [`replies`]: the reply channel of a get that may have many replies.
//!
//! It depends on the estimation core (`kfml-core`) and on Zenoh, never on the daemon.

pub mod files;
pub mod logging;
pub mod simpub;
pub mod zenoh_args;

use tracing::warn;

/// The wall clock: the time since the Unix epoch (zero for a clock set before it).
pub fn since_epoch() -> std::time::Duration {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default()
}

/// Room for the replies of one get before anyone reads them: one per stream, or per sample of
/// a publisher's cache, can be thousands.
pub const REPLY_ROOM: usize = 1 << 16;

/// The reply channel for a get with many replies (`session.get(k).with(replies())`). Zenoh's
/// default holds 256 and blocks the sender when full; replies that fill it before the get's
/// own call has returned block the call itself — the get never returns (seen with 300 stored
/// checkpoints). Room is taken as replies come, not up front.
pub fn replies() -> zenoh::handlers::FifoChannel {
    zenoh::handlers::FifoChannel::new(REPLY_ROOM)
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;
    use zenoh::Wait;

    /// A get whose replies come before its own call returns (a queryable of the same session
    /// answers inside the call): 1000 of them fill Zenoh's default 256-reply channel and the
    /// call never returns; with `replies()` it returns them all.
    #[test]
    fn a_get_with_more_replies_than_the_default_channel_returns() {
        let config = zenoh_args::ZenohArgs::loopback(None, None)
            .to_config()
            .unwrap();
        let session = zenoh::open(config).wait().unwrap();
        let _queryable = session
            .declare_queryable("test/**")
            .callback(|q| {
                for i in 0..1000 {
                    q.reply(format!("test/{i}"), "x").wait().unwrap();
                }
            })
            .wait()
            .unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let get = session.clone();
        std::thread::spawn(move || {
            let replies = get
                .get("test/**")
                .with(replies())
                .consolidation(zenoh::query::ConsolidationMode::None)
                .wait()
                .unwrap();
            let n = std::iter::from_fn(|| replies.recv().ok()).count();
            let _ = tx.send(n);
        });
        let n = rx
            .recv_timeout(Duration::from_secs(20))
            .expect("the get returned");
        assert_eq!(n, 1000);
    }
}
