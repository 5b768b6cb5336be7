//! A JointState message → one measurement (with its input) per mapped joint.

use kfml_core::wire::MeasurementSample;

use super::config::{FieldMap, JointTopic, SampleTime};
use super::msgs::JointState;
use crate::service::intake::{Reason, Rejection};

/// The sample of each of `topic`'s joints in `msg`, in `topic.joints`' order: `t` the header
/// stamp (or `received`, the arrival time, with [`SampleTime::Received`]), the mapped fields
/// scaled are `y` and `u`. A joint missing from the message, a field array too short for it, or
/// a non-finite value is that joint's rejection.
pub fn samples<'t>(
    topic: &'t JointTopic,
    msg: &JointState,
    received: impl FnOnce() -> f64,
) -> Vec<(&'t str, Result<MeasurementSample, Rejection>)> {
    let t = match topic.time {
        SampleTime::Header => msg.header.stamp.seconds(),
        SampleTime::Received => received(),
    };
    topic
        .joints
        .iter()
        .map(|(joint, stream)| (stream.as_str(), sample(topic, msg, joint, t)))
        .collect()
}

fn values(
    maps: &[FieldMap],
    names: impl Fn(usize) -> String,
    msg: &JointState,
    i: usize,
    joint: &str,
) -> Result<Vec<f64>, Rejection> {
    maps.iter()
        .enumerate()
        .map(|(k, m)| {
            let arr = m.field.of(msg);
            let Some(&raw) = arr.get(i) else {
                return Err(Rejection::new(
                    Reason::MissingField,
                    format!(
                        "joint {joint:?} (index {i}) has no {} (the array has {} of {} joints), \
                         needed for {}",
                        m.field.name(),
                        arr.len(),
                        msg.name.len(),
                        names(k)
                    ),
                ));
            };
            let v = raw * m.scale;
            if !v.is_finite() {
                return Err(Rejection::new(
                    Reason::NonFinite,
                    format!("joint {joint:?}: {}[{i}] is {raw}", m.field.name()),
                ));
            }
            Ok(v)
        })
        .collect()
}

fn sample(
    topic: &JointTopic,
    msg: &JointState,
    joint: &str,
    t: f64,
) -> Result<MeasurementSample, Rejection> {
    let Some(i) = msg.name.iter().position(|n| n == joint) else {
        return Err(Rejection::new(
            Reason::MissingJoint,
            format!(
                "joint {joint:?} is not in the message on {} (it has {:?})",
                topic.topic, msg.name
            ),
        ));
    };
    let y = values(&topic.outputs, |k| format!("output {k}"), msg, i, joint)?;
    let u = values(&topic.inputs, |k| format!("input {k}"), msg, i, joint)?;
    Ok(MeasurementSample {
        t,
        y,
        u: (!u.is_empty()).then_some(u),
    })
}

#[cfg(test)]
mod tests {
    use super::super::config::JointField;
    use super::super::msgs::{Header, Time};
    use super::*;

    fn topic() -> JointTopic {
        JointTopic {
            topic: "/joint_states".into(),
            key: "joint_states".into(),
            joints: vec![("a".into(), "s-a".into()), ("b".into(), "s-b".into())],
            outputs: vec![
                FieldMap {
                    field: JointField::Position,
                    scale: 1.0,
                },
                FieldMap {
                    field: JointField::Velocity,
                    scale: 2.0,
                },
            ],
            inputs: vec![FieldMap {
                field: JointField::Effort,
                scale: 0.5,
            }],
            time: SampleTime::Header,
        }
    }

    fn never() -> f64 {
        panic!("the arrival time is not asked for with header stamps")
    }

    fn msg() -> JointState {
        JointState {
            header: Header {
                stamp: Time {
                    sec: 12,
                    nanosec: 300_000_000,
                },
                frame_id: String::new(),
            },
            name: vec!["b".into(), "a".into()],
            position: vec![1.0, 3.0],
            velocity: vec![2.0, 4.0],
            effort: vec![6.0, 8.0],
        }
    }

    #[test]
    fn each_joint_takes_its_own_index_and_the_scales() {
        let tp = topic();
        let got = samples(&tp, &msg(), never);
        assert_eq!(got.len(), 2);
        assert_eq!(got[0].0, "s-a");
        let a = got[0].1.as_ref().unwrap();
        assert_eq!(a.t, 12.3);
        assert_eq!(a.y, [3.0, 8.0]);
        assert_eq!(a.u.as_deref(), Some(&[4.0][..]));
        let b = got[1].1.as_ref().unwrap();
        assert_eq!(b.y, [1.0, 4.0]);
        assert_eq!(b.u.as_deref(), Some(&[3.0][..]));
    }

    #[test]
    fn a_missing_joint_a_short_array_or_a_nan_rejects_that_joint_only() {
        let tp = topic();
        let mut m = msg();
        m.name = vec!["b".into()];
        let got = samples(&tp, &m, never);
        assert_eq!(got[0].1.as_ref().unwrap_err().reason, Reason::MissingJoint);
        assert!(got[1].1.is_ok());

        let mut m = msg();
        m.effort = vec![6.0];
        let got = samples(&tp, &m, never);
        let e = got[0].1.as_ref().unwrap_err();
        assert_eq!(e.reason, Reason::MissingField);
        assert!(e.detail.contains("has no effort"), "{}", e.detail);
        assert!(got[1].1.is_ok());

        let mut m = msg();
        m.velocity[0] = f64::NAN;
        let got = samples(&tp, &m, never);
        assert!(got[0].1.is_ok());
        assert_eq!(got[1].1.as_ref().unwrap_err().reason, Reason::NonFinite);
    }

    #[test]
    fn with_received_time_the_arrival_is_t_whatever_the_stamp() {
        let mut t = topic();
        t.time = SampleTime::Received;
        let mut m = msg();
        m.header.stamp = Time::default();
        let got = samples(&t, &m, || 1_765_000_000.25);
        assert_eq!(got[0].1.as_ref().unwrap().t, 1_765_000_000.25);
        assert_eq!(got[1].1.as_ref().unwrap().t, 1_765_000_000.25);
    }

    #[test]
    fn without_mapped_inputs_the_measurement_has_none() {
        let mut t = topic();
        t.inputs.clear();
        let got = samples(&t, &msg(), never);
        assert_eq!(got[0].1.as_ref().unwrap().u, None);
    }
}
