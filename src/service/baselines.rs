//! The daemon's baselines: one per stream, kept in memory for the `<prefix>/*/baseline`
//! queryable and the streams created later, written to `baseline_dir` when learnt and reloaded
//! from it at start (so a restart does not relearn); and the relearn queryable.
//!
//! A baseline file is `<baseline_dir>/<stream>.json`, the stream id percent-encoded where it
//! has a character other than ASCII letters, digits, `-`, `_` and `.` (and a leading `.`), so
//! that any key chunk is one plain file name.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};

use anyhow::{Context, Result};
use tracing::{debug, info, warn};
use zenoh::key_expr::KeyExpr;

use kfml_core::baseline::Baseline;
use kfml_core::keys::Keys;
use kfml_core::model::Model;

use super::daemon::Queryable;
use super::receiver::Receiver;
use super::status::reply_json;
use super::stream::lock;

/// The streams' baselines, shared by the receiver, the fit workers and the queryables.
#[derive(Debug, Default)]
pub struct BaselineStore {
    dir: Option<PathBuf>,
    by_stream: RwLock<HashMap<String, Arc<Baseline>>>,
}

/// The file name of stream `id`'s baseline.
pub fn file_name(id: &str) -> String {
    let mut name = String::with_capacity(id.len() + 5);
    for (i, b) in id.bytes().enumerate() {
        let plain = b.is_ascii_alphanumeric() || b == b'-' || b == b'_' || (b == b'.' && i > 0);
        if plain {
            name.push(b as char);
        } else {
            name.push_str(&format!("%{b:02X}"));
        }
    }
    name + ".json"
}

impl BaselineStore {
    /// A store writing to `dir` (created if missing), with every baseline found there that fits
    /// `model` and `window` loaded; files that do not fit are named in a warning and left alone.
    pub fn open(dir: Option<&Path>, model: &Model, window: usize) -> Result<BaselineStore> {
        let store = BaselineStore {
            dir: dir.map(Path::to_path_buf),
            by_stream: RwLock::default(),
        };
        let Some(dir) = dir else {
            return Ok(store);
        };
        std::fs::create_dir_all(dir)
            .with_context(|| format!("--baseline-dir {}: cannot create it", dir.display()))?;
        let entries = std::fs::read_dir(dir)
            .with_context(|| format!("--baseline-dir {}: cannot read it", dir.display()))?;
        let mut map = store.by_stream.write().unwrap_or_else(|p| p.into_inner());
        for entry in entries.flatten() {
            let path = entry.path();
            if path.extension().is_none_or(|e| e != "json") {
                continue;
            }
            match kfml_io::files::load_baseline(&path, model, window) {
                Ok(b) => match &b.stream {
                    Some(id) if path.file_name().is_some_and(|f| *f == *file_name(id)) => {
                        debug!(stream = %id, file = %path.display(), "baseline reloaded");
                        map.insert(id.clone(), b);
                    }
                    _ => warn!(
                        file = %path.display(),
                        "not a stream's baseline (its \"stream\" does not name this file); ignored"
                    ),
                },
                Err(e) => warn!("{e:#}; ignored (the stream learns anew)"),
            }
        }
        info!(
            dir = %dir.display(),
            baselines = map.len(),
            "baselines reloaded"
        );
        drop(map);
        Ok(store)
    }

    /// Stream `id`'s baseline, if it has one.
    pub fn get(&self, id: &str) -> Option<Arc<Baseline>> {
        self.read().get(id).cloned()
    }

    fn read(&self) -> std::sync::RwLockReadGuard<'_, HashMap<String, Arc<Baseline>>> {
        self.by_stream.read().unwrap_or_else(|p| p.into_inner())
    }

    fn write(&self) -> std::sync::RwLockWriteGuard<'_, HashMap<String, Arc<Baseline>>> {
        self.by_stream.write().unwrap_or_else(|p| p.into_inner())
    }

    /// Keeps `b` as stream `id`'s baseline and writes it to the folder (a write error is
    /// logged: the baseline is still in use).
    pub fn insert(&self, id: &str, b: Arc<Baseline>) {
        if let Some(dir) = &self.dir {
            let path = dir.join(file_name(id));
            if let Err(e) = kfml_io::files::write_baseline(&path, &b) {
                warn!(stream = id, "{e:#}");
            }
        }
        self.write().insert(id.to_string(), b);
    }

    /// Keeps `b` for stream `id` in memory only (a baseline given as a file).
    pub fn keep(&self, id: &str, b: Arc<Baseline>) {
        self.write().insert(id.to_string(), b);
    }

    /// Forgets stream `id`'s baseline and deletes its file; whether there was one.
    pub fn remove(&self, id: &str) -> bool {
        let had = self.write().remove(id).is_some();
        if let Some(dir) = &self.dir {
            let path = dir.join(file_name(id));
            match std::fs::remove_file(&path) {
                Ok(()) => return true,
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => warn!(stream = id, "cannot delete {}: {e}", path.display()),
            }
        }
        had
    }

    /// Forgets stream `id`'s baseline in memory only (the stream was evicted; its file stays
    /// and is read again if it comes back).
    pub fn evict(&self, id: &str) {
        self.write().remove(id);
    }

    /// Stream `id`'s baseline from the folder, when it has a file there that fits.
    pub fn reload(&self, id: &str, model: &Model, window: usize) -> Option<Arc<Baseline>> {
        let path = self.dir.as_ref()?.join(file_name(id));
        if !path.exists() {
            return None;
        }
        match kfml_io::files::load_baseline(&path, model, window) {
            Ok(b) => {
                self.write().insert(id.to_string(), b.clone());
                Some(b)
            }
            Err(e) => {
                warn!(stream = id, "{e:#}; the stream learns anew");
                None
            }
        }
    }

    /// The streams with a baseline and their baselines, whose `key(stream)` intersects `ke`.
    fn matching(&self, ke: &KeyExpr<'_>, key: impl Fn(&str) -> String) -> Vec<(String, String)> {
        self.read()
            .iter()
            .filter(|(id, _)| KeyExpr::new(key(id)).is_ok_and(|k| ke.intersects(&k)))
            .map(|(id, b)| {
                (
                    key(id),
                    serde_json::to_string(b.as_ref()).expect("a baseline serialises"),
                )
            })
            .collect()
    }
}

/// Answers gets on `<prefix>/*/baseline` with the matching streams' baselines; a get on one
/// stream without a baseline gets an error reply saying so.
pub(super) async fn serve_baselines(
    queryable: Queryable,
    store: Arc<BaselineStore>,
    prefix: String,
) {
    let keys = Keys::new(prefix.as_str());
    while let Ok(query) = queryable.recv_async().await {
        let ke = query.key_expr().clone();
        let answers = store.matching(&ke, |id| keys.baseline(id));
        let missing = "no baseline (nominal, still learning, or unknown stream)";
        reply_json(&query, answers, missing, "baseline").await;
    }
}

/// Answers gets on `<prefix>/*/baseline/relearn`: each stream the key names forgets its
/// baseline (and its file) and learns anew from its next measurement; the reply is
/// `{"stream", "baseline": "learning"}`. A query must end in `/baseline/relearn` literally, so
/// that a browsing get on `<prefix>/**` relearns nothing.
pub(super) async fn serve_relearn(
    queryable: Queryable,
    receiver: Arc<Mutex<Receiver>>,
    store: Arc<BaselineStore>,
    prefix: String,
) {
    let keys = Keys::new(prefix.as_str());
    while let Ok(query) = queryable.recv_async().await {
        let ke = query.key_expr().clone();
        let ids: Vec<String> = if !ke.as_str().ends_with("/baseline/relearn") {
            vec![]
        } else if !ke.is_wild() {
            keys.stream_of(ke.as_str(), "baseline/relearn")
                .map(str::to_string)
                .into_iter()
                .collect()
        } else {
            let rx = lock(&receiver);
            rx.stream_ids()
                .filter(|id| KeyExpr::new(keys.relearn(id)).is_ok_and(|k| ke.intersects(&k)))
                .collect()
        };
        let mut answers = Vec::new();
        for id in ids {
            let known = lock(&receiver).relearn(&id);
            let stored = store.remove(&id);
            if !(known || stored) {
                continue;
            }
            info!(stream = %id, "relearning the baseline (asked over {ke})");
            let body = serde_json::json!({"stream": id, "baseline": "learning"});
            answers.push((keys.relearn(&id), body.to_string()));
        }
        reply_json(&query, answers, "unknown stream", "relearn").await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_names_are_plain_for_any_stream_id() {
        assert_eq!(file_name("robot-1"), "robot-1.json");
        assert_eq!(file_name("a.b_c"), "a.b_c.json");
        assert_eq!(file_name(".."), "%2E..json");
        assert_eq!(file_name("r 1ü"), "r%201%C3%BC.json");
        assert_ne!(file_name("a%20"), file_name("a "));
    }
}
