//! Zenoh key expressions of the wire contract: the key builders and the checks of a prefix and a
//! stream id (one key chunk). Pure string work, shared by the daemon, the simulator and clients.

/// Default key prefix.
pub const DEFAULT_PREFIX: &str = "kfml";

/// The keys under one prefix: `<prefix>/<stream>/<what>` and `<prefix>/status`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    prefix: String,
}

impl Keys {
    /// The keys under `prefix` (checked by [`validate_prefix`] where it enters).
    pub fn new(prefix: impl Into<String>) -> Self {
        Self {
            prefix: prefix.into(),
        }
    }

    /// The prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// `<prefix>/<stream>/<what>`.
    pub fn stream(&self, stream: &str, what: &str) -> String {
        format!("{}/{stream}/{what}", self.prefix)
    }

    /// `<prefix>/<stream>/input`.
    pub fn input(&self, stream: &str) -> String {
        self.stream(stream, "input")
    }

    /// `<prefix>/<stream>/measurement`.
    pub fn measurement(&self, stream: &str) -> String {
        self.stream(stream, "measurement")
    }

    /// `<prefix>/<stream>/estimate`.
    pub fn estimate(&self, stream: &str) -> String {
        self.stream(stream, "estimate")
    }

    /// `<prefix>/<stream>/fault`.
    pub fn fault(&self, stream: &str) -> String {
        self.stream(stream, "fault")
    }

    /// `<prefix>/<stream>/truth`.
    pub fn truth(&self, stream: &str) -> String {
        self.stream(stream, "truth")
    }

    /// `<prefix>/<stream>/status`, a stream's status queryable.
    pub fn stream_status(&self, stream: &str) -> String {
        self.stream(stream, "status")
    }

    /// `<prefix>/<stream>/baseline`: the stream's learnt baseline, published when it is
    /// learnt and answered by a queryable.
    pub fn baseline(&self, stream: &str) -> String {
        self.stream(stream, "baseline")
    }

    /// `<prefix>/<stream>/baseline/relearn`: a get on it makes the stream learn its baseline
    /// anew.
    pub fn relearn(&self, stream: &str) -> String {
        self.stream(stream, "baseline/relearn")
    }

    /// `<prefix>/<stream>/checkpoint`: the owner's checkpoint of a stream (`seq`, owner, epoch),
    /// read by the next owner at a takeover.
    pub fn checkpoint(&self, stream: &str) -> String {
        self.stream(stream, "checkpoint")
    }

    /// `<prefix>/@daemon/<zid>`: a daemon's liveliness token; the live set decides who owns
    /// which stream.
    pub fn daemon_token(&self, zid: &str) -> String {
        format!("{}/@daemon/{zid}", self.prefix)
    }

    /// `<prefix>/@daemon/*`: every daemon's liveliness token.
    pub fn daemon_tokens(&self) -> String {
        format!("{}/@daemon/*", self.prefix)
    }

    /// `<prefix>/@digest/<zid>`: a daemon's digest of its estimates ([`crate::wire::Digest`]).
    pub fn digest(&self, zid: &str) -> String {
        format!("{}/@digest/{zid}", self.prefix)
    }

    /// `<prefix>/@digest/*`: every daemon's digest.
    pub fn digests(&self) -> String {
        format!("{}/@digest/*", self.prefix)
    }

    /// The stream id of a non-wild key `<prefix>/<stream>/<what>` (`what` may span chunks).
    pub fn stream_of<'k>(&self, key: &'k str, what: &str) -> Option<&'k str> {
        let id = key
            .strip_prefix(self.prefix.as_str())?
            .strip_prefix('/')?
            .strip_suffix(what)?
            .strip_suffix('/')?;
        validate_chunk(id).ok().map(|_| id)
    }

    /// `<prefix>/status`, the daemon's status queryable.
    pub fn status(&self) -> String {
        format!("{}/status", self.prefix)
    }

    /// `<prefix>/*/<what>`: every stream's `what`.
    pub fn all(&self, what: &str) -> String {
        format!("{}/*/{what}", self.prefix)
    }
}

/// Checks a key prefix: one or more key chunks, no wildcards, no `#`, `?`, `$` or empty chunk.
pub fn validate_prefix(prefix: &str) -> Result<(), String> {
    if prefix.is_empty() {
        return Err("the prefix is empty".into());
    }
    for chunk in prefix.split('/') {
        if let Err(r) = validate_chunk(chunk) {
            return Err(format!("prefix {prefix:?}: {r}"));
        }
    }
    Ok(())
}

/// Longest stream id accepted, bytes.
pub const MAX_STREAM_ID_BYTES: usize = 255;

/// Checks one key chunk (a stream id): not empty, no `/ * $ # ?`, no leading `@` (Zenoh's
/// verbatim chunks, which wildcards never match), at most [`MAX_STREAM_ID_BYTES`] bytes.
pub fn validate_chunk(chunk: &str) -> Result<(), String> {
    if chunk.is_empty() {
        return Err("empty key chunk".into());
    }
    if chunk.len() > MAX_STREAM_ID_BYTES {
        return Err(format!(
            "key chunk of {} bytes (at most {MAX_STREAM_ID_BYTES})",
            chunk.len()
        ));
    }
    if let Some(c) = chunk
        .chars()
        .find(|c| matches!(c, '/' | '*' | '$' | '#' | '?'))
    {
        return Err(format!("{chunk:?} contains {c:?}"));
    }
    if chunk.starts_with('@') {
        return Err(format!("{chunk:?} starts with '@'"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_follow_the_contract() {
        let k = Keys::new("fleet/a");
        assert_eq!(k.measurement("robot-1"), "fleet/a/robot-1/measurement");
        assert_eq!(k.input("r"), "fleet/a/r/input");
        assert_eq!(k.estimate("r"), "fleet/a/r/estimate");
        assert_eq!(k.fault("r"), "fleet/a/r/fault");
        assert_eq!(k.truth("r"), "fleet/a/r/truth");
        assert_eq!(k.stream_status("r"), "fleet/a/r/status");
        assert_eq!(k.status(), "fleet/a/status");
        assert_eq!(k.all("estimate"), "fleet/a/*/estimate");
        assert_eq!(k.baseline("r"), "fleet/a/r/baseline");
        assert_eq!(k.relearn("r"), "fleet/a/r/baseline/relearn");
        assert_eq!(
            k.stream_of("fleet/a/r-1/baseline/relearn", "baseline/relearn"),
            Some("r-1")
        );
        assert_eq!(k.stream_of("fleet/a/r-1/baseline", "baseline"), Some("r-1"));
        assert_eq!(k.stream_of("fleet/a/x/y/baseline", "baseline"), None);
        assert_eq!(k.stream_of("other/r/baseline", "baseline"), None);
    }

    #[test]
    fn chunks_and_prefixes_are_checked() {
        assert!(validate_chunk("robot-1").is_ok());
        for bad in ["", "a/b", "a*", "$x", "a#", "a?", "@x"] {
            assert!(validate_chunk(bad).is_err(), "{bad:?}");
        }
        assert!(validate_chunk(&"x".repeat(MAX_STREAM_ID_BYTES)).is_ok());
        assert!(validate_chunk(&"x".repeat(MAX_STREAM_ID_BYTES + 1)).is_err());
        assert!(validate_prefix("kfml/fleet").is_ok());
        assert!(validate_prefix("").is_err());
        assert!(validate_prefix("kfml//x").is_err());
    }
}
