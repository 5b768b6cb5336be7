//! How a ROS 2 topic becomes a Zenoh key expression, by the bridge or by rmw_zenoh.

use serde::{Deserialize, Serialize};

use super::types::TypeDescription;

/// The mapping of ROS 2 topics onto Zenoh keys.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KeyFormat {
    /// zenoh-plugin-ros2dds (zenohd's plugin or `zenoh-bridge-ros2dds`): the topic without its
    /// leading `/` (`/joint_states` → `joint_states`), payloads CDR.
    #[default]
    Ros2dds,
    /// rmw_zenoh (ROS 2 itself on Zenoh): `<domain>/<topic>/<DDS type name>/<RIHS01 hash>`,
    /// payloads CDR with rmw_zenoh's attachment, the graph made by liveliness tokens.
    RmwZenoh,
}

impl KeyFormat {
    /// The key of `topic` (absolute, checked) of type `ty` in domain `domain_id`.
    pub fn topic_key(self, domain_id: u32, topic: &str, ty: &TypeDescription) -> String {
        let name = topic.trim_start_matches('/');
        match self {
            KeyFormat::Ros2dds => name.to_string(),
            KeyFormat::RmwZenoh => {
                format!("{domain_id}/{name}/{}/{}", ty.dds_name(), ty.rihs01())
            }
        }
    }
}
