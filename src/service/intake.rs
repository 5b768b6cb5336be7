//! Parsing of incoming samples, and the reasons a sample is rejected (SPEC §4).
//!
//! The good path is one `serde_json` pass straight into the wire type. Only a payload that
//! fails it is looked at again, to say why: not JSON, a missing field, a field of the wrong
//! type, a non-finite number. JSON has no NaN or infinity, so a sender's non-finite value
//! arrives as an overflowing literal (`1e999`), as `null` (what JavaScript's `JSON.stringify`
//! makes of NaN) or as a string such as `"NaN"`; all three count as `non_finite`.

use std::fmt;

use serde_json::Value;

use kfml_core::wire::{InputSample, MeasurementSample};

/// Why a sample was rejected. The `key()` names are the keys of `counts.rejected` in status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Reason {
    /// Not UTF-8 or not JSON.
    NotJson,
    /// A required field (`t`, `u`, `y`) is absent.
    MissingField,
    /// Valid JSON of the wrong shape: not an object, or a field of the wrong type.
    WrongType,
    /// A field the sample type does not have (inputs are strict: `{"t", "u"}` only).
    UnknownField,
    /// A vector of the wrong length for the model.
    WrongDimension,
    /// NaN or infinity (see the module docs for how they arrive).
    NonFinite,
    /// The time is not after the last accepted one (duplicate or out of order).
    TimeOrder,
    /// The payload is larger than `max_payload_bytes` (not parsed).
    TooLarge,
    /// The stream already has `max_queue` measurements waiting.
    QueueFull,
    /// A ROS 2 payload that is not the CDR of its topic's message type.
    NotCdr,
    /// A ROS 2 JointState without the stream's joint.
    MissingJoint,
}

impl Reason {
    /// Every reason, in the order status lists them.
    pub const ALL: [Reason; 11] = [
        Reason::NotJson,
        Reason::MissingField,
        Reason::WrongType,
        Reason::UnknownField,
        Reason::WrongDimension,
        Reason::NonFinite,
        Reason::TimeOrder,
        Reason::TooLarge,
        Reason::QueueFull,
        Reason::NotCdr,
        Reason::MissingJoint,
    ];

    /// The reason's key in status JSON.
    pub fn key(self) -> &'static str {
        match self {
            Reason::NotJson => "not_json",
            Reason::MissingField => "missing_field",
            Reason::WrongType => "wrong_type",
            Reason::UnknownField => "unknown_field",
            Reason::WrongDimension => "wrong_dimension",
            Reason::NonFinite => "non_finite",
            Reason::TimeOrder => "time_order",
            Reason::TooLarge => "too_large",
            Reason::QueueFull => "queue_full",
            Reason::NotCdr => "not_cdr",
            Reason::MissingJoint => "missing_joint",
        }
    }
}

impl fmt::Display for Reason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.key())
    }
}

/// A rejected sample: the reason and a detail for the log.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rejection {
    /// The counted reason.
    pub reason: Reason,
    /// What exactly was wrong.
    pub detail: String,
}

impl Rejection {
    /// A rejection for `reason` with `detail`.
    pub fn new(reason: Reason, detail: impl Into<String>) -> Rejection {
        Rejection {
            reason,
            detail: detail.into(),
        }
    }
}

impl fmt::Display for Rejection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.reason, self.detail)
    }
}

/// Parses an input sample `{"t": …, "u": […]}`.
pub fn parse_input(payload: &[u8]) -> Result<InputSample, Rejection> {
    serde_json::from_slice::<InputSample>(payload)
        .map_err(|e| classify(payload, &e, &["t", "u"], &[], false))
}

/// Parses a measurement `{"t": …, "y": […]}`, optionally with `"u": […]`.
pub fn parse_measurement(payload: &[u8]) -> Result<MeasurementSample, Rejection> {
    serde_json::from_slice::<MeasurementSample>(payload)
        .map_err(|e| classify(payload, &e, &["t", "y"], &["u"], true))
}

/// Says why `payload` did not parse (`err` is the typed parser's error).
fn classify(
    payload: &[u8],
    err: &serde_json::Error,
    required: &[&str],
    optional: &[&str],
    extra_fields_ok: bool,
) -> Rejection {
    if std::str::from_utf8(payload).is_err() {
        return Rejection::new(Reason::NotJson, "payload is not UTF-8");
    }
    let value: Value = match serde_json::from_slice(payload) {
        Ok(v) => v,
        Err(e) if is_overflow(&e) => return Rejection::new(Reason::NonFinite, e.to_string()),
        Err(e) => return Rejection::new(Reason::NotJson, e.to_string()),
    };
    let Value::Object(map) = value else {
        return Rejection::new(Reason::WrongType, "expected a JSON object");
    };
    for field in required {
        match map.get(*field) {
            None => return Rejection::new(Reason::MissingField, format!("no field {field:?}")),
            Some(v) => {
                if let Some(r) = check_field(field, v) {
                    return r;
                }
            }
        }
    }
    for field in optional {
        if let Some(v) = map.get(*field).filter(|v| !v.is_null()) {
            if let Some(r) = check_field(field, v) {
                return r;
            }
        }
    }
    if !extra_fields_ok {
        if let Some(k) = map
            .keys()
            .find(|k| !required.contains(&k.as_str()) && !optional.contains(&k.as_str()))
        {
            return Rejection::new(Reason::UnknownField, format!("unknown field {k:?}"));
        }
    }
    Rejection::new(Reason::WrongType, err.to_string())
}

/// serde_json's error for a literal beyond f64's range (`1e999`).
fn is_overflow(e: &serde_json::Error) -> bool {
    e.to_string().starts_with("number out of range")
}

/// Whether a JSON value stands for a non-finite number (`null`, `"NaN"`, `"inf"`, …).
fn is_non_finite_token(v: &Value) -> bool {
    match v {
        Value::Null => true,
        Value::String(s) => s.trim().parse::<f64>().is_ok_and(|x| !x.is_finite()),
        _ => false,
    }
}

/// The rejection for field `name` = `v`, if any: `t` is a number, `u`/`y` arrays of numbers.
fn check_field(name: &str, v: &Value) -> Option<Rejection> {
    let number = |what: String, x: &Value| -> Option<Rejection> {
        if x.is_number() {
            None
        } else if is_non_finite_token(x) {
            Some(Rejection::new(
                Reason::NonFinite,
                format!("{what} is {x} (not a finite number)"),
            ))
        } else {
            Some(Rejection::new(
                Reason::WrongType,
                format!("{what} must be a number, got {x}"),
            ))
        }
    };
    if name == "t" {
        return number("t".into(), v);
    }
    let Value::Array(items) = v else {
        return Some(Rejection::new(
            Reason::WrongType,
            format!("{name} must be an array of numbers"),
        ));
    };
    items
        .iter()
        .enumerate()
        .find_map(|(i, x)| number(format!("{name}[{i}]"), x))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn m(s: &str) -> Result<MeasurementSample, Reason> {
        parse_measurement(s.as_bytes()).map_err(|r| r.reason)
    }
    fn i(s: &str) -> Result<InputSample, Reason> {
        parse_input(s.as_bytes()).map_err(|r| r.reason)
    }

    #[test]
    fn good_samples_parse() {
        let s = m(r#"{"t": 1.5, "y": [0.1, 2]}"#).unwrap();
        assert_eq!((s.t, s.y, s.u), (1.5, vec![0.1, 2.0], None));
        let s = m(r#"{"t": 1.5, "y": [0.1], "u": [3], "seq": 7}"#).unwrap();
        assert_eq!(s.u, Some(vec![3.0]));
        assert_eq!(i(r#"{"t": 0, "u": [-0.5]}"#).unwrap().u, vec![-0.5]);
        assert_eq!(i(r#"{"t": 0, "u": []}"#).unwrap().u, Vec::<f64>::new());
    }

    #[test]
    fn reasons() {
        assert_eq!(m("this is not json"), Err(Reason::NotJson));
        assert_eq!(m(r#"{"t": 1, "y": [1"#), Err(Reason::NotJson));
        assert_eq!(
            parse_measurement(&[0xff, 0xfe]).unwrap_err().reason,
            Reason::NotJson
        );
        assert_eq!(m("[1, 2]"), Err(Reason::WrongType));
        assert_eq!(m(r#"{"t": 1}"#), Err(Reason::MissingField));
        assert_eq!(m(r#"{"y": [1, 2]}"#), Err(Reason::MissingField));
        assert_eq!(m(r#"{"t": "soon", "y": [1]}"#), Err(Reason::WrongType));
        assert_eq!(m(r#"{"t": 1, "y": 3}"#), Err(Reason::WrongType));
        assert_eq!(m(r#"{"t": 1, "y": [1, true]}"#), Err(Reason::WrongType));
        assert_eq!(m(r#"{"t": 1, "y": [1e999, 0]}"#), Err(Reason::NonFinite));
        assert_eq!(m(r#"{"t": 1, "y": [null, 0]}"#), Err(Reason::NonFinite));
        assert_eq!(m(r#"{"t": 1, "y": ["NaN", 0]}"#), Err(Reason::NonFinite));
        assert_eq!(m(r#"{"t": "-inf", "y": [0]}"#), Err(Reason::NonFinite));
        assert_eq!(
            m(r#"{"t": 1, "y": [0], "u": ["nan"]}"#),
            Err(Reason::NonFinite)
        );
        assert_eq!(
            i(r#"{"t": 1, "u": [0], "extra": 1}"#),
            Err(Reason::UnknownField)
        );
        assert_eq!(i(r#"{"t": 1}"#), Err(Reason::MissingField));
    }

    #[test]
    fn reason_keys_are_distinct() {
        let mut keys: Vec<_> = Reason::ALL.iter().map(|r| r.key()).collect();
        keys.sort();
        keys.dedup();
        assert_eq!(keys.len(), Reason::ALL.len());
    }
}
