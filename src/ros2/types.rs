//! The ROS 2 type descriptions of the messages kfml uses, and their RIHS01 type hashes
//! (REP 2011), which rmw_zenoh puts in every topic's key expression.
//!
//! RIHS01 is the SHA-256 of a JSON text: `{"type_description": T, "referenced_type_descriptions":
//! [R…]}` with the referenced types sorted by name, each type `{"type_name", "fields": [{"name",
//! "type": {"type_id", "capacity", "string_capacity", "nested_type_name"}}]}` (no default
//! values), written as Python's `json.dumps(…, separators=(", ", ": "))` writes it
//! (rosidl_generator_type_description). The descriptions below are the `.msg` files' fields; the
//! tests check the hashes against the ones ROS 2's interface packages ship.

use serde_json::{json, Value};
use sha2::{Digest, Sha256};

/// `rosidl_runtime_c` field type ids (`type_description_interfaces/msg/FieldType`).
mod field_type {
    pub const NESTED: u8 = 1;
    pub const BYTE: u8 = 16;
    pub const INT32: u8 = 6;
    pub const UINT32: u8 = 7;
    pub const STRING: u8 = 17;
    /// Added to an element type for an unbounded sequence (`T[]`; +48 is a `T[N]` array, +96
    /// a bounded `T[<=N]` sequence).
    pub const UNBOUNDED_SEQUENCE: u8 = 144;
    pub const DOUBLE: u8 = 11;
}
use field_type::*;

/// One field of a message type.
#[derive(Debug, Clone, Copy)]
pub struct Field {
    /// The field's name.
    pub name: &'static str,
    /// Its `FieldType` id.
    pub type_id: u8,
    /// The nested type's name (`pkg/msg/Type`), or "".
    pub nested: &'static str,
}

const fn field(name: &'static str, type_id: u8) -> Field {
    Field {
        name,
        type_id,
        nested: "",
    }
}

const fn nested(name: &'static str, type_id: u8, nested: &'static str) -> Field {
    Field {
        name,
        type_id,
        nested,
    }
}

/// A message type: its name and fields.
#[derive(Debug, Clone, Copy)]
pub struct TypeDescription {
    /// `pkg/msg/Type`.
    pub name: &'static str,
    /// The fields, in order.
    pub fields: &'static [Field],
}

/// `builtin_interfaces/msg/Time`.
pub const TIME: TypeDescription = TypeDescription {
    name: "builtin_interfaces/msg/Time",
    fields: &[field("sec", INT32), field("nanosec", UINT32)],
};

/// `std_msgs/msg/Header`.
pub const HEADER: TypeDescription = TypeDescription {
    name: "std_msgs/msg/Header",
    fields: &[
        nested("stamp", NESTED, TIME.name),
        field("frame_id", STRING),
    ],
};

/// `sensor_msgs/msg/JointState`.
pub const JOINT_STATE: TypeDescription = TypeDescription {
    name: "sensor_msgs/msg/JointState",
    fields: &[
        nested("header", NESTED, HEADER.name),
        field("name", STRING + UNBOUNDED_SEQUENCE),
        field("position", DOUBLE + UNBOUNDED_SEQUENCE),
        field("velocity", DOUBLE + UNBOUNDED_SEQUENCE),
        field("effort", DOUBLE + UNBOUNDED_SEQUENCE),
    ],
};

/// `diagnostic_msgs/msg/KeyValue`.
pub const KEY_VALUE: TypeDescription = TypeDescription {
    name: "diagnostic_msgs/msg/KeyValue",
    fields: &[field("key", STRING), field("value", STRING)],
};

/// `diagnostic_msgs/msg/DiagnosticStatus`.
pub const DIAGNOSTIC_STATUS: TypeDescription = TypeDescription {
    name: "diagnostic_msgs/msg/DiagnosticStatus",
    fields: &[
        field("level", BYTE),
        field("name", STRING),
        field("message", STRING),
        field("hardware_id", STRING),
        nested("values", NESTED + UNBOUNDED_SEQUENCE, KEY_VALUE.name),
    ],
};

/// `diagnostic_msgs/msg/DiagnosticArray`.
pub const DIAGNOSTIC_ARRAY: TypeDescription = TypeDescription {
    name: "diagnostic_msgs/msg/DiagnosticArray",
    fields: &[
        nested("header", NESTED, HEADER.name),
        nested(
            "status",
            NESTED + UNBOUNDED_SEQUENCE,
            DIAGNOSTIC_STATUS.name,
        ),
    ],
};

/// Every type described here.
pub const ALL: [TypeDescription; 6] = [
    TIME,
    HEADER,
    JOINT_STATE,
    KEY_VALUE,
    DIAGNOSTIC_STATUS,
    DIAGNOSTIC_ARRAY,
];

impl TypeDescription {
    /// The types this one refers to, directly or not, sorted by name, each once.
    pub fn referenced(&self) -> Vec<TypeDescription> {
        let mut found: Vec<TypeDescription> = vec![];
        let mut todo = vec![*self];
        while let Some(t) = todo.pop() {
            for f in t.fields.iter().filter(|f| !f.nested.is_empty()) {
                if !found.iter().any(|r| r.name == f.nested) {
                    let r = *ALL
                        .iter()
                        .find(|a| a.name == f.nested)
                        .expect("every nested type is described");
                    found.push(r);
                    todo.push(r);
                }
            }
        }
        found.sort_by_key(|t| t.name);
        found
    }

    fn to_json(self) -> Value {
        let fields: Vec<Value> = self
            .fields
            .iter()
            .map(|f| {
                json!({
                    "name": f.name,
                    "type": {
                        "type_id": f.type_id,
                        "capacity": 0,
                        "string_capacity": 0,
                        "nested_type_name": f.nested,
                    }
                })
            })
            .collect();
        json!({"type_name": self.name, "fields": fields})
    }

    /// The JSON text whose SHA-256 is the type hash.
    pub fn hashable_json(&self) -> String {
        let referenced: Vec<Value> = self.referenced().into_iter().map(|t| t.to_json()).collect();
        let v = json!({
            "type_description": self.to_json(),
            "referenced_type_descriptions": referenced,
        });
        let mut out = Vec::new();
        let mut ser = serde_json::Serializer::with_formatter(&mut out, PythonFormatter);
        serde::Serialize::serialize(&v, &mut ser).expect("a JSON value serialises");
        String::from_utf8(out).expect("JSON is UTF-8")
    }

    /// The RIHS01 type hash, `RIHS01_<64 hex digits>`.
    pub fn rihs01(&self) -> String {
        let digest = Sha256::digest(self.hashable_json().as_bytes());
        let mut s = String::with_capacity(7 + 64);
        s.push_str("RIHS01_");
        for b in digest {
            s.push_str(&format!("{b:02x}"));
        }
        s
    }

    /// The DDS type name, as rmw implementations and the ros2dds bridge spell it:
    /// `pkg::msg::dds_::Type_`.
    pub fn dds_name(&self) -> String {
        let mut parts = self.name.split('/');
        let (pkg, kind, ty) = (
            parts.next().unwrap_or(""),
            parts.next().unwrap_or(""),
            parts.next().unwrap_or(""),
        );
        format!("{pkg}::{kind}::dds_::{ty}_")
    }
}

/// Python's `json.dumps(separators=(", ", ": "))`: a space after every comma and colon.
struct PythonFormatter;

/// The separator before an array value or an object key.
fn comma<W: ?Sized + std::io::Write>(writer: &mut W, first: bool) -> std::io::Result<()> {
    if first {
        Ok(())
    } else {
        writer.write_all(b", ")
    }
}

impl serde_json::ser::Formatter for PythonFormatter {
    fn begin_array_value<W: ?Sized + std::io::Write>(
        &mut self,
        writer: &mut W,
        first: bool,
    ) -> std::io::Result<()> {
        comma(writer, first)
    }

    fn begin_object_key<W: ?Sized + std::io::Write>(
        &mut self,
        writer: &mut W,
        first: bool,
    ) -> std::io::Result<()> {
        comma(writer, first)
    }

    fn begin_object_value<W: ?Sized + std::io::Write>(
        &mut self,
        writer: &mut W,
    ) -> std::io::Result<()> {
        writer.write_all(b": ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_hashed_text_is_pythons_json_with_spaces() {
        let text = TIME.hashable_json();
        assert_eq!(
            text,
            "{\"type_description\": {\"type_name\": \"builtin_interfaces/msg/Time\", \"fields\": \
             [{\"name\": \"sec\", \"type\": {\"type_id\": 6, \"capacity\": 0, \
             \"string_capacity\": 0, \"nested_type_name\": \"\"}}, {\"name\": \"nanosec\", \
             \"type\": {\"type_id\": 7, \"capacity\": 0, \"string_capacity\": 0, \
             \"nested_type_name\": \"\"}}]}, \"referenced_type_descriptions\": []}"
        );
    }

    #[test]
    fn referenced_types_are_sorted_and_each_once() {
        let names: Vec<&str> = DIAGNOSTIC_ARRAY
            .referenced()
            .iter()
            .map(|t| t.name)
            .collect();
        assert_eq!(
            names,
            [
                "builtin_interfaces/msg/Time",
                "diagnostic_msgs/msg/DiagnosticStatus",
                "diagnostic_msgs/msg/KeyValue",
                "std_msgs/msg/Header"
            ]
        );
    }

    /// The hashes and descriptions ROS 2's interface packages ship (`share/<pkg>/msg/<T>.json`),
    /// copied by `scripts/ros2-vectors.py`.
    #[test]
    fn hashes_and_fields_are_the_ones_ros_ships() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/data/ros2/type-hashes.json"
        );
        let shipped: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        for t in ALL {
            let s = &shipped[t.name];
            assert_eq!(t.rihs01(), s["rihs01"].as_str().unwrap(), "{}", t.name);
            let fields = s["type_description_msg"]["type_description"]["fields"]
                .as_array()
                .unwrap();
            assert_eq!(fields.len(), t.fields.len(), "{}", t.name);
            for (f, g) in t.fields.iter().zip(fields) {
                assert_eq!(g["name"], f.name);
                assert_eq!(g["type"]["type_id"], f.type_id);
                assert_eq!(g["type"]["nested_type_name"], f.nested);
            }
        }
        assert_eq!(
            JOINT_STATE.rihs01(),
            "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
        );
    }

    #[test]
    fn dds_names_are_mangled_as_rmw_does() {
        assert_eq!(
            JOINT_STATE.dds_name(),
            "sensor_msgs::msg::dds_::JointState_"
        );
    }
}
