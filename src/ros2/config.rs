//! The config file's `ros2` section: which JointState topics feed which streams, field by field,
//! and where the diagnostics go.

use std::collections::BTreeMap;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use kfml_core::keys::validate_chunk;
use kfml_core::model::Model;

use super::keys::KeyFormat;
use super::msgs::JointState;
use super::types::{DIAGNOSTIC_ARRAY, JOINT_STATE};

/// Default `/diagnostics` period when no fault changes, ms.
pub const DEFAULT_DIAGNOSTICS_PERIOD_MS: u64 = 1000;
/// Default time without an estimate after which a stream's status is STALE, ms.
pub const DEFAULT_STALE_AFTER_MS: u64 = 3000;

/// A JointState field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JointField {
    /// `position[i]`.
    Position,
    /// `velocity[i]`.
    Velocity,
    /// `effort[i]`.
    Effort,
}

impl JointField {
    /// The field's array in `msg`.
    pub fn of(self, msg: &JointState) -> &[f64] {
        match self {
            JointField::Position => &msg.position,
            JointField::Velocity => &msg.velocity,
            JointField::Effort => &msg.effort,
        }
    }

    /// The field's name in the message.
    pub fn name(self) -> &'static str {
        match self {
            JointField::Position => "position",
            JointField::Velocity => "velocity",
            JointField::Effort => "effort",
        }
    }
}

/// Where a JointState's sample time comes from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SampleTime {
    /// The message's `header.stamp` (the time the driver read the joints).
    #[default]
    Header,
    /// The daemon's wall clock when the message arrived, for drivers that leave the stamp at 0
    /// (the transport's delay and jitter then enter the model's time base).
    Received,
}

/// A model input or output fed from a JointState field: `value = scale × field[i]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldMap {
    /// The JointState field.
    pub field: JointField,
    /// The factor from the field's unit to the model's (default 1).
    #[serde(default = "one")]
    pub scale: f64,
}

fn one() -> f64 {
    1.0
}

/// One JointState topic, as written in the config file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointTopicFile {
    /// The ROS 2 topic, e.g. `/joint_states`.
    pub topic: String,
    /// The Zenoh key to subscribe to, when not the one `keys` makes of the topic.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub key: Option<String>,
    /// Joint name → stream id.
    pub joints: BTreeMap<String, String>,
    /// Model output name → the field that measures it.
    pub outputs: BTreeMap<String, FieldMap>,
    /// Model input name → the field that carries it.
    #[serde(default)]
    pub inputs: BTreeMap<String, FieldMap>,
    /// Where the sample time comes from (default `header`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time: Option<SampleTime>,
}

/// The `/diagnostics` output, as written.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiagnosticsFile {
    /// Publish at all (default true).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub enabled: Option<bool>,
    /// The topic (default `/diagnostics`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub topic: Option<String>,
    /// The Zenoh key, when not the one `keys` makes of the topic.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub key: Option<String>,
    /// The period of the full array when no fault changes, ms (default 1000).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub period_ms: Option<u64>,
    /// Time without an estimate after which a stream's status is STALE, ms (default 3000).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stale_after_ms: Option<u64>,
    /// Every status's `hardware_id` (default empty).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hardware_id: Option<String>,
}

/// The config file's `ros2` section.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ros2File {
    /// How topics map to Zenoh keys: `ros2dds` (zenoh-plugin-ros2dds, the default) or
    /// `rmw_zenoh`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub keys: Option<KeyFormat>,
    /// The ROS domain id (rmw_zenoh's first key chunk; default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub domain_id: Option<u32>,
    /// The JointState topics read.
    #[serde(default)]
    pub joint_states: Vec<JointTopicFile>,
    /// The `/diagnostics` output.
    #[serde(default)]
    pub diagnostics: DiagnosticsFile,
}

/// One JointState topic, resolved against the model.
#[derive(Debug, Clone, PartialEq)]
pub struct JointTopic {
    /// The ROS 2 topic.
    pub topic: String,
    /// The Zenoh key subscribed to.
    pub key: String,
    /// (joint name, stream id), sorted by joint name.
    pub joints: Vec<(String, String)>,
    /// The field of each model output, in the model's order.
    pub outputs: Vec<FieldMap>,
    /// The field of each model input, in the model's order.
    pub inputs: Vec<FieldMap>,
    /// Where the sample time comes from.
    pub time: SampleTime,
}

/// The `/diagnostics` output, resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct DiagnosticsConfig {
    /// The ROS 2 topic.
    pub topic: String,
    /// The Zenoh key published on.
    pub key: String,
    /// Period of the full array.
    pub period: Duration,
    /// Time without an estimate after which a status is STALE.
    pub stale_after: Duration,
    /// Every status's `hardware_id`.
    pub hardware_id: String,
}

/// The daemon's ROS 2 side, resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct Ros2Config {
    /// The key format.
    pub keys: KeyFormat,
    /// The ROS domain id.
    pub domain_id: u32,
    /// The JointState topics.
    pub joint_states: Vec<JointTopic>,
    /// The diagnostics output (None: off).
    pub diagnostics: Option<DiagnosticsConfig>,
}

/// Checks a ROS 2 topic name: absolute, chunks of `[A-Za-z0-9_]`, not starting with a digit.
pub fn validate_topic(topic: &str) -> Result<(), String> {
    let Some(rest) = topic.strip_prefix('/') else {
        return Err(format!("topic {topic:?} must start with '/'"));
    };
    for token in rest.split('/') {
        if token.is_empty() {
            return Err(format!("topic {topic:?} has an empty name part"));
        }
        if let Some(c) = token
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || *c == '_'))
        {
            return Err(format!(
                "topic {topic:?} contains {c:?} (only letters, digits, '_' and '/')"
            ));
        }
        if token.starts_with(|c: char| c.is_ascii_digit()) {
            return Err(format!("topic {topic:?}: a name part starts with a digit"));
        }
    }
    Ok(())
}

/// The field of each of the model's `names` (its outputs or inputs, `what` one of them) from
/// `given`, the topic's `<what>s` map at `at`.
fn resolve_fields(
    what: &str,
    given: &BTreeMap<String, FieldMap>,
    names: &[String],
    at: &str,
) -> Result<Vec<FieldMap>> {
    if let Some(unknown) = given.keys().find(|k| !names.contains(k)) {
        bail!("{at}.{what}s: the model has no {what} {unknown:?} (it has {names:?})");
    }
    names
        .iter()
        .map(|n| {
            let f = given.get(n).with_context(|| {
                format!(
                    "{at}.{what}s: no field for the model's {what} {n:?} (every one of \
                     {names:?} needs one)"
                )
            })?;
            if !(f.scale.is_finite() && f.scale != 0.0) {
                bail!(
                    "{at}.{what}s.{n}.scale: {} must be a finite, non-zero number",
                    f.scale
                );
            }
            Ok(*f)
        })
        .collect()
}

impl Ros2File {
    /// The section resolved against `model`; `origin` names the file in errors.
    pub fn resolve(&self, model: &Model, origin: &str) -> Result<Ros2Config> {
        let keys = self.keys.unwrap_or_default();
        let domain_id = self.domain_id.unwrap_or(0);
        if domain_id > 232 {
            bail!("{origin}: ros2.domain_id {domain_id} is out of ROS 2's range 0..=232");
        }
        if self.joint_states.is_empty() {
            bail!("{origin}: ros2.joint_states is empty (at least one JointState topic is needed)");
        }
        let mut streams: BTreeMap<&str, String> = BTreeMap::new();
        let mut joint_states = vec![];
        for (i, t) in self.joint_states.iter().enumerate() {
            let at = format!("{origin}: ros2.joint_states[{i}]");
            validate_topic(&t.topic).map_err(|e| anyhow::anyhow!("{at}.topic: {e}"))?;
            if t.joints.is_empty() {
                bail!("{at}.joints is empty (map each joint name to a stream id)");
            }
            for (joint, stream) in &t.joints {
                validate_chunk(stream)
                    .map_err(|e| anyhow::anyhow!("{at}.joints.{joint}: stream id {e}"))?;
                if let Some(other) = streams.insert(stream, format!("{at}.joints.{joint}")) {
                    bail!("{at}.joints.{joint}: stream {stream:?} is already fed by {other}");
                }
            }
            let outputs = resolve_fields("output", &t.outputs, &model.outputs, &at)?;
            let inputs = resolve_fields("input", &t.inputs, &model.inputs, &at)?;
            let key = match &t.key {
                Some(k) => k.clone(),
                None => keys.topic_key(domain_id, &t.topic, &JOINT_STATE),
            };
            joint_states.push(JointTopic {
                topic: t.topic.clone(),
                key,
                joints: t
                    .joints
                    .iter()
                    .map(|(j, s)| (j.clone(), s.clone()))
                    .collect(),
                outputs,
                inputs,
                time: t.time.unwrap_or_default(),
            });
        }
        let d = &self.diagnostics;
        let diagnostics = if d.enabled == Some(false) {
            None
        } else {
            let topic = d.topic.clone().unwrap_or_else(|| "/diagnostics".into());
            validate_topic(&topic)
                .map_err(|e| anyhow::anyhow!("{origin}: ros2.diagnostics.topic: {e}"))?;
            let period_ms = d.period_ms.unwrap_or(DEFAULT_DIAGNOSTICS_PERIOD_MS);
            if period_ms == 0 {
                bail!("{origin}: ros2.diagnostics.period_ms must be at least 1");
            }
            Some(DiagnosticsConfig {
                key: match &d.key {
                    Some(k) => k.clone(),
                    None => keys.topic_key(domain_id, &topic, &DIAGNOSTIC_ARRAY),
                },
                topic,
                period: Duration::from_millis(period_ms),
                stale_after: Duration::from_millis(
                    d.stale_after_ms.unwrap_or(DEFAULT_STALE_AFTER_MS),
                ),
                hardware_id: d.hardware_id.clone().unwrap_or_default(),
            })
        };
        Ok(Ros2Config {
            keys,
            domain_id,
            joint_states,
            diagnostics,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> Model {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/config/models/robot-joint.json"
        );
        kfml_io::files::load_model(std::path::Path::new(path))
            .unwrap()
            .as_ref()
            .clone()
    }

    fn file(json: serde_json::Value) -> Result<Ros2Config> {
        let f: Ros2File = serde_json::from_value(json)?;
        f.resolve(&model(), "kfml.json")
    }

    fn joint_topic() -> serde_json::Value {
        serde_json::json!({
            "topic": "/joint_states",
            "joints": {"shoulder": "robot-1", "elbow": "robot-2"},
            "outputs": {"encoder": {"field": "position"},
                        "tacho": {"field": "velocity", "scale": 260.6}},
            "inputs": {"i_c": {"field": "effort", "scale": 0.5}}
        })
    }

    #[test]
    fn a_topic_resolves_in_the_models_order_with_its_keys() {
        let c = file(serde_json::json!({"joint_states": [joint_topic()]})).unwrap();
        assert_eq!(c.keys, KeyFormat::Ros2dds);
        let t = &c.joint_states[0];
        assert_eq!(t.key, "joint_states");
        assert_eq!(
            t.joints,
            [
                ("elbow".to_string(), "robot-2".to_string()),
                ("shoulder".to_string(), "robot-1".to_string())
            ]
        );
        assert_eq!(t.outputs[0].field, JointField::Position);
        assert_eq!(t.outputs[0].scale, 1.0);
        assert_eq!(t.outputs[1].field, JointField::Velocity);
        assert_eq!(t.outputs[1].scale, 260.6);
        assert_eq!(t.inputs[0].scale, 0.5);
        let d = c.diagnostics.unwrap();
        assert_eq!(d.key, "diagnostics");
        assert_eq!(d.period, Duration::from_secs(1));
    }

    #[test]
    fn rmw_zenoh_keys_carry_the_domain_the_type_and_its_hash() {
        let c = file(serde_json::json!({"keys": "rmw_zenoh", "domain_id": 7,
                                        "joint_states": [joint_topic()]}))
        .unwrap();
        assert_eq!(
            c.joint_states[0].key,
            format!(
                "7/joint_states/sensor_msgs::msg::dds_::JointState_/{}",
                JOINT_STATE.rihs01()
            )
        );
        assert!(c
            .diagnostics
            .unwrap()
            .key
            .starts_with("7/diagnostics/diagnostic_msgs::msg::dds_::DiagnosticArray_/RIHS01_"));
    }

    #[test]
    fn every_mistake_names_the_field_and_what_is_wrong() {
        let err = |mut v: serde_json::Value, edit: &dyn Fn(&mut serde_json::Value)| {
            edit(&mut v);
            format!(
                "{:#}",
                file(serde_json::json!({"joint_states": [v]})).unwrap_err()
            )
        };
        let e = err(joint_topic(), &|v| {
            v["outputs"].as_object_mut().unwrap().remove("tacho");
        });
        assert!(
            e.contains("ros2.joint_states[0].outputs") && e.contains("\"tacho\""),
            "{e}"
        );
        let e = err(joint_topic(), &|v| {
            v["outputs"]["speed"] = serde_json::json!({"field": "velocity"})
        });
        assert!(e.contains("has no output \"speed\""), "{e}");
        let e = err(joint_topic(), &|v| {
            v["inputs"]["i_c"]["scale"] = serde_json::json!(0.0)
        });
        assert!(e.contains("inputs.i_c.scale"), "{e}");
        let e = err(joint_topic(), &|v| {
            v["topic"] = serde_json::json!("joint_states")
        });
        assert!(e.contains("must start with '/'"), "{e}");
        let e = err(joint_topic(), &|v| {
            v["joints"]["wrist"] = serde_json::json!("robot-1")
        });
        assert!(e.contains("already fed by"), "{e}");
        let e = err(joint_topic(), &|v| {
            v["joints"]["wrist"] = serde_json::json!("a/b")
        });
        assert!(e.contains("joints.wrist: stream id"), "{e}");
        let bad: Result<Ros2File, _> =
            serde_json::from_value(serde_json::json!({"joint_states": [], "domain": 3}));
        assert!(bad
            .unwrap_err()
            .to_string()
            .contains("unknown field `domain`"));
        let e = format!(
            "{:#}",
            file(serde_json::json!({"domain_id": 300, "joint_states": [joint_topic()]}))
                .unwrap_err()
        );
        assert!(e.contains("domain_id 300"), "{e}");
    }

    #[test]
    fn topic_names_follow_ros_rules() {
        assert!(validate_topic("/joint_states").is_ok());
        assert!(validate_topic("/robot_7/joint_states").is_ok());
        assert!(validate_topic("/a//b").is_err());
        assert!(validate_topic("/a-b").is_err());
        assert!(validate_topic("/7a").is_err());
    }
}
