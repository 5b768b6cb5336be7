//! ROS 2 without glue: `sensor_msgs/msg/JointState` in, `diagnostic_msgs/msg/DiagnosticArray`
//! out, over Zenoh as zenoh-plugin-ros2dds or rmw_zenoh carries them.
//!
//! - [`msgs`]: the message types and their CDR payloads;
//! - [`types`]: their type descriptions and RIHS01 hashes;
//! - [`keys`]: topic → Zenoh key, per bridge;
//! - [`config`]: the config file's `ros2` section;
//! - [`joints`]: a JointState → one sample per mapped joint;
//! - [`diagnostics`]: an estimate → a `DiagnosticStatus`;
//! - [`rmw`]: rmw_zenoh's liveliness tokens, gids and attachment.
//!
//! The daemon's side (the subscriber and the publisher thread) is in
//! [`crate::service::ros2`].

pub mod config;
pub mod diagnostics;
pub mod joints;
pub mod keys;
pub mod msgs;
pub mod rmw;
pub mod types;
