//! The ROS 2 messages kfml reads and writes, and their CDR payloads.
//!
//! A ROS 2 payload is the message in plain CDR (OMG CDR 1, little-endian here) behind a 4-byte
//! encapsulation header; the fields are serialised in declaration order, so each struct below
//! lists its `.msg` file's fields in order (the serde layout is the wire layout).
//! [`cdr_encoding`] does the CDR; this module adds the header and the checks.

use byteorder::{BigEndian, LittleEndian};
use serde::{Deserialize, Serialize};

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Time {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds within the second, 0..1e9.
    pub nanosec: u32,
}

impl Time {
    /// The time in seconds.
    pub fn seconds(self) -> f64 {
        f64::from(self.sec) + f64::from(self.nanosec) / 1e9
    }

    /// The time of `t` seconds, rounded to the nanosecond; None when out of `int32` seconds.
    pub fn from_seconds(t: f64) -> Option<Time> {
        let ns = (t * 1e9).round();
        if !ns.is_finite() {
            return None;
        }
        let sec = (ns / 1e9).floor();
        if sec < f64::from(i32::MIN) || sec > f64::from(i32::MAX) {
            return None;
        }
        let nanosec = (ns - sec * 1e9).clamp(0.0, 999_999_999.0);
        Some(Time {
            sec: sec as i32,
            nanosec: nanosec as u32,
        })
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Header {
    /// When the data was taken.
    pub stamp: Time,
    /// The frame the data is in.
    pub frame_id: String,
}

/// `sensor_msgs/msg/JointState`: per named joint a position, a velocity and an effort, each
/// array empty or as long as `name`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct JointState {
    /// Stamp and frame.
    pub header: Header,
    /// The joints' names.
    pub name: Vec<String>,
    /// Positions (rad or m).
    pub position: Vec<f64>,
    /// Velocities (rad/s or m/s).
    pub velocity: Vec<f64>,
    /// Efforts (N·m or N).
    pub effort: Vec<f64>,
}

/// `diagnostic_msgs/msg/KeyValue`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct KeyValue {
    /// What the value is.
    pub key: String,
    /// The value, as text.
    pub value: String,
}

/// `diagnostic_msgs/msg/DiagnosticStatus`: the state of one component.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DiagnosticStatus {
    /// [`Level`] as its `byte` value.
    pub level: u8,
    /// The component, e.g. `kfml/robot-7`.
    pub name: String,
    /// A one-line description of its state.
    pub message: String,
    /// The hardware it runs on (may be empty).
    pub hardware_id: String,
    /// Values of the component.
    pub values: Vec<KeyValue>,
}

/// `diagnostic_msgs/msg/DiagnosticArray`: the statuses of several components.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DiagnosticArray {
    /// When the statuses were taken.
    pub header: Header,
    /// One per component.
    pub status: Vec<DiagnosticStatus>,
}

/// `DiagnosticStatus.level`'s constants.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
#[repr(u8)]
pub enum Level {
    /// `OK = 0`.
    Ok = 0,
    /// `WARN = 1`.
    Warn = 1,
    /// `ERROR = 2`.
    Error = 2,
    /// `STALE = 3`: no recent data.
    Stale = 3,
}

/// Why a payload is not the message it should be.
#[derive(Debug, thiserror::Error)]
pub enum CdrError {
    /// Shorter than the 4-byte encapsulation header.
    #[error("payload of {0} bytes is shorter than the 4-byte CDR encapsulation header")]
    TooShort(usize),
    /// An encapsulation other than plain CDR (XCDR2, parameter lists).
    #[error("CDR encapsulation 0x{0:04x} is not plain CDR (0x0000 big- or 0x0001 little-endian)")]
    Encapsulation(u16),
    /// The CDR body does not decode as the type.
    #[error("CDR body does not decode: {0}")]
    Body(#[from] cdr_encoding::Error),
    /// Bytes left after the message (beyond the alignment padding).
    #[error("{0} bytes left after the message")]
    Trailing(usize),
}

/// The most bytes accepted after a message.
const MAX_TRAILING: usize = 8;

/// Encapsulation identifiers (RTPS 2.5 table 10.3).
const CDR_BE: [u8; 2] = [0x00, 0x00];
const CDR_LE: [u8; 2] = [0x00, 0x01];

/// `msg` as a ROS 2 payload: the little-endian CDR encapsulation header (options 0), then the
/// body, with no final padding — as rclpy's `serialize_message`, rmw_zenoh and rosbags write it
/// (a DDS writer pads the body to 4 bytes on the wire; readers ignore either).
pub fn to_cdr<T: Serialize>(msg: &T) -> Result<Vec<u8>, CdrError> {
    let mut out = Vec::with_capacity(256);
    out.extend_from_slice(&CDR_LE);
    out.extend_from_slice(&[0, 0]);
    cdr_encoding::to_writer::<T, LittleEndian, _>(&mut out, msg)?;
    Ok(out)
}

/// The message in a ROS 2 payload (plain CDR, either byte order).
pub fn from_cdr<T: for<'de> Deserialize<'de>>(payload: &[u8]) -> Result<T, CdrError> {
    if payload.len() < 4 {
        return Err(CdrError::TooShort(payload.len()));
    }
    let (head, body) = payload.split_at(4);
    let (msg, used) = match [head[0], head[1]] {
        CDR_LE => cdr_encoding::from_bytes::<T, LittleEndian>(body)?,
        CDR_BE => cdr_encoding::from_bytes::<T, BigEndian>(body)?,
        other => return Err(CdrError::Encapsulation(u16::from_be_bytes(other))),
    };
    // The final alignment's padding may follow, and rclpy's `serialize_message` leaves up to 8
    // bytes of its size estimate after the message; more is not this type.
    let left = body.len() - used;
    if left > MAX_TRAILING {
        return Err(CdrError::Trailing(left));
    }
    Ok(msg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_from_seconds_rounds_to_the_nanosecond_and_back() {
        let t = Time::from_seconds(10.1).unwrap();
        assert_eq!(
            t,
            Time {
                sec: 10,
                nanosec: 100_000_000
            }
        );
        assert_eq!(t.seconds(), 10.1);
        let neg = Time::from_seconds(-0.25).unwrap();
        assert_eq!(
            neg,
            Time {
                sec: -1,
                nanosec: 750_000_000
            }
        );
        assert_eq!(neg.seconds(), -0.25);
        assert_eq!(Time::from_seconds(f64::NAN), None);
        assert_eq!(Time::from_seconds(1e12), None);
    }

    #[test]
    fn a_short_or_foreign_payload_is_refused_with_the_reason() {
        assert!(matches!(
            from_cdr::<JointState>(&[0, 1]),
            Err(CdrError::TooShort(2))
        ));
        assert!(matches!(
            from_cdr::<JointState>(&[0, 0x07, 0, 0, 0, 0, 0, 0]),
            Err(CdrError::Encapsulation(0x0007))
        ));
        // A header and a stamp, then nothing: the strings and arrays are missing.
        assert!(matches!(
            from_cdr::<JointState>(&[0, 1, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0]),
            Err(CdrError::Body(_))
        ));
        let mut ok = to_cdr(&JointState::default()).unwrap();
        assert!(from_cdr::<JointState>(&ok).is_ok());
        ok.extend_from_slice(&[0; 8]);
        assert!(from_cdr::<JointState>(&ok).is_ok());
        ok.extend_from_slice(&[0; 4]);
        assert!(matches!(
            from_cdr::<JointState>(&ok),
            Err(CdrError::Trailing(12))
        ));
    }

    fn hex(s: &str) -> Vec<u8> {
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
            .collect()
    }

    fn check<T>(v: &serde_json::Value) -> usize
    where
        T: Serialize + for<'de> Deserialize<'de> + PartialEq + std::fmt::Debug,
    {
        let name = v["name"].as_str().unwrap();
        let msg: T = serde_json::from_value(v["message"].clone()).unwrap();
        let want = hex(v["cdr"].as_str().unwrap());
        assert_eq!(to_cdr(&msg).unwrap(), want, "{name}: encoded bytes");
        assert_eq!(
            from_cdr::<T>(&want).unwrap(),
            msg,
            "{name}: decoded message"
        );
        1
    }

    /// The vectors of `scripts/ros2-vectors.py`: each message as rclpy's `serialize_message` (Fast
    /// DDS's CDR) and the rosbags package encode it, byte for byte the same.
    #[test]
    fn payloads_are_byte_exact_with_rclpy_and_rosbags() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/data/ros2/cdr-vectors.json"
        );
        let vectors: Vec<serde_json::Value> =
            serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        let mut n = [0; 2];
        for v in &vectors {
            match v["type"].as_str().unwrap() {
                "sensor_msgs/msg/JointState" => n[0] += check::<JointState>(v),
                "diagnostic_msgs/msg/DiagnosticArray" => n[1] += check::<DiagnosticArray>(v),
                other => panic!("no vector type {other}"),
            }
        }
        assert!(n[0] >= 5 && n[1] >= 3, "vectors per type: {n:?}");
    }

    #[test]
    fn a_big_endian_payload_decodes_too() {
        let msg = JointState {
            header: Header {
                stamp: Time { sec: 3, nanosec: 4 },
                frame_id: "base".into(),
            },
            name: vec!["j1".into()],
            position: vec![0.5],
            velocity: vec![],
            effort: vec![-2.0],
        };
        let mut be = vec![0, 0, 0, 0];
        be.extend(cdr_encoding::to_vec::<_, BigEndian>(&msg).unwrap());
        assert_eq!(from_cdr::<JointState>(&be).unwrap(), msg);
    }
}
