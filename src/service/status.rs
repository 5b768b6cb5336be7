//! The status queryables: `<prefix>/*/status` (one reply per stream) and `<prefix>/status`
//! (the daemon).

use kfml_core::keys::Keys;
use std::sync::Arc;

use tracing::debug;
use zenoh::bytes::Encoding;
use zenoh::key_expr::KeyExpr;
use zenoh::query::Query;

use super::daemon::Queryable;
use super::registry::Registry;
use super::stream::{DaemonStatus, StreamShared};

/// Answers status queries until the queryable goes away.
pub(super) async fn serve_status(queryable: Queryable, registry: Arc<Registry>) {
    while let Ok(query) = queryable.recv_async().await {
        let answers: Vec<(String, String)> = {
            let streams = registry.streams.read().unwrap_or_else(|p| p.into_inner());
            let daemon = registry.daemon_counts(streams.len());
            let answer = |id: &str, s: &StreamShared| {
                let json =
                    serde_json::to_string(&s.status(daemon.clone())).expect("status serialises");
                (Keys::new(registry.prefix.as_str()).stream_status(id), json)
            };
            let ke = query.key_expr();
            if !ke.is_wild() {
                // One stream: a lookup, not a scan of every stream.
                ke.as_str()
                    .strip_prefix(registry.prefix.as_str())
                    .and_then(|r| r.strip_prefix('/'))
                    .and_then(|r| r.strip_suffix("/status"))
                    .and_then(|id| streams.get_key_value(id))
                    .map(|(id, s)| answer(id, s))
                    .into_iter()
                    .collect()
            } else {
                streams
                    .iter()
                    .filter(|(id, _)| {
                        KeyExpr::new(Keys::new(registry.prefix.as_str()).stream_status(id))
                            .is_ok_and(|k| ke.intersects(&k))
                    })
                    .map(|(id, s)| answer(id, s))
                    .collect()
            }
        };
        reply_json(&query, answers, "unknown stream", "status").await;
    }
}

/// Replies to `query` with each (key, JSON) answer; a get on one key (no wildcard) that matched
/// nothing gets an error reply `{"error": missing, "key"}`. `what` names the queryable in the
/// debug log of a failed reply. Shared by the status, baseline and relearn queryables.
pub(super) async fn reply_json(
    query: &Query,
    answers: Vec<(String, String)>,
    missing: &str,
    what: &str,
) {
    if answers.is_empty() && !query.key_expr().is_wild() {
        let body = serde_json::json!({"error": missing, "key": query.key_expr().as_str()});
        if let Err(e) = query
            .reply_err(body.to_string())
            .encoding(Encoding::APPLICATION_JSON)
            .await
        {
            debug!("{what} reply failed: {e}");
        }
    }
    for (key, json) in answers {
        if let Err(e) = query
            .reply(key, json)
            .encoding(Encoding::APPLICATION_JSON)
            .await
        {
            debug!("{what} reply failed: {e}");
        }
    }
}

/// The fixed part of the daemon's status.
pub(super) struct DaemonInfo {
    pub(super) model: String,
    pub(super) window: usize,
    pub(super) workers: usize,
    pub(super) idle_timeout_ms: Option<u64>,
}

/// Answers `<prefix>/status` queries until the queryable goes away.
pub(super) async fn serve_daemon_status(
    queryable: Queryable,
    registry: Arc<Registry>,
    info: DaemonInfo,
) {
    while let Ok(query) = queryable.recv_async().await {
        let (streams, totals) = registry.totals();
        let status = DaemonStatus {
            prefix: registry.prefix.clone(),
            zid: registry.zid.clone(),
            uptime_s: registry.started.elapsed().as_secs_f64(),
            model: info.model.clone(),
            window: info.window,
            workers: info.workers,
            idle_timeout_ms: info.idle_timeout_ms,
            daemon: registry.daemon_counts(streams),
            totals,
            fleet: registry.fleet.status(streams),
        };
        let json = serde_json::to_string(&status).expect("status serialises");
        let key = Keys::new(registry.prefix.as_str()).status();
        if let Err(e) = query
            .reply(key, json)
            .encoding(Encoding::APPLICATION_JSON)
            .await
        {
            debug!("daemon status reply failed: {e}");
        }
    }
}
