//! What rmw_zenoh expects of a publisher besides the payload (see `docs/rmw_zenoh.md`, read from
//! rmw_zenoh's source): the liveliness tokens that make the ROS graph (`ros2 node list`,
//! `ros2 topic list`), the gid derived from a token, and the attachment of every sample.

use super::types::TypeDescription;

/// The liveliness admin space of rmw_zenoh's graph.
pub const ADMIN_SPACE: &str = "@ros2_lv";

/// A reliable, volatile, keep-last-10 writer with default durations, every value written out
/// (rmw_zenoh writes values equal to its defaults as empty, but its default durability changed
/// between releases; explicit values read the same in every release).
pub const QOS_RELIABLE_VOLATILE_DEPTH_10: &str = "1:2:1,10:,:,:,,";

/// rmw_zenoh's `mangle_name`: every `/` becomes `%`.
pub fn mangle(name: &str) -> String {
    name.replace('/', "%")
}

/// An entity of the graph: the node or one of its publishers or subscriptions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EntityKind {
    /// `NN`.
    Node,
    /// `MP`.
    Publisher,
    /// `MS`.
    Subscription,
}

impl EntityKind {
    fn code(self) -> &'static str {
        match self {
            EntityKind::Node => "NN",
            EntityKind::Publisher => "MP",
            EntityKind::Subscription => "MS",
        }
    }
}

/// A node of the ROS graph, as rmw_zenoh names it in its tokens.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Node {
    /// The ROS domain id.
    pub domain_id: u32,
    /// The Zenoh session's id (`session.zid().to_string()`).
    pub zid: String,
    /// The node's id within the session.
    pub id: u32,
    /// The node's name (`[A-Za-z_][A-Za-z0-9_]*`).
    pub name: String,
    /// The namespace, `/` for none.
    pub namespace: String,
}

impl Node {
    /// The node's own token: `@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/%/<ns>/<name>`.
    pub fn token(&self) -> String {
        format!(
            "{ADMIN_SPACE}/{}/{}/{}/{}/{}/%/{}/{}",
            self.domain_id,
            self.zid,
            self.id,
            self.id,
            EntityKind::Node.code(),
            mangle(&self.namespace),
            mangle(&self.name)
        )
    }

    /// The token of its publisher or subscription `id` on `topic` of type `ty` with `qos`.
    pub fn entity_token(
        &self,
        kind: EntityKind,
        id: u32,
        topic: &str,
        ty: &TypeDescription,
        qos: &str,
    ) -> String {
        format!(
            "{ADMIN_SPACE}/{}/{}/{}/{id}/{}/%/{}/{}/{}/{}/{}/{qos}",
            self.domain_id,
            self.zid,
            self.id,
            kind.code(),
            mangle(&self.namespace),
            mangle(&self.name),
            mangle(topic),
            ty.dds_name(),
            ty.rihs01()
        )
    }
}

/// An entity's gid: the XXH3-128 of its token, as little-endian bytes.
pub fn gid(token: &str) -> [u8; 16] {
    xxhash_rust::xxh3::xxh3_128(token.as_bytes()).to_le_bytes()
}

/// The attachment of every sample: sequence number (from 1, +1 per put), source time (ns since
/// the Unix epoch) and gid, as zenoh-ext serialises `(i64, i64, [u8; 16])` — 33 bytes.
pub fn attachment(seq: i64, source_time_ns: i64, gid: &[u8; 16]) -> Vec<u8> {
    zenoh_ext::z_serialize(&(seq, source_time_ns, *gid))
        .to_bytes()
        .into_owned()
}

#[cfg(test)]
mod tests {
    use super::super::types::DIAGNOSTIC_ARRAY;
    use super::*;

    fn node() -> Node {
        Node {
            domain_id: 0,
            zid: "1f2e3d4c5b6a79880716253443526170".into(),
            id: 0,
            name: "kfml".into(),
            namespace: "/".into(),
        }
    }

    /// The example of `docs/rmw_zenoh.md` §6, whose gids were computed with Python's `xxhash`.
    #[test]
    fn tokens_and_gids_are_rmw_zenohs() {
        let n = node();
        assert_eq!(
            n.token(),
            "@ros2_lv/0/1f2e3d4c5b6a79880716253443526170/0/0/NN/%/%/kfml"
        );
        let hex = |b: [u8; 16]| b.iter().map(|x| format!("{x:02x}")).collect::<String>();
        assert_eq!(hex(gid(&n.token())), "37cdbc63186f51f39318900cf23993d3");
        let p = n.entity_token(
            EntityKind::Publisher,
            1,
            "/diagnostics",
            &DIAGNOSTIC_ARRAY,
            "::,10:,:,:,,",
        );
        assert_eq!(
            p,
            "@ros2_lv/0/1f2e3d4c5b6a79880716253443526170/0/1/MP/%/%/kfml/%diagnostics/\
             diagnostic_msgs::msg::dds_::DiagnosticArray_/\
             RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e/::,10:,:,:,,"
        );
        assert_eq!(hex(gid(&p)), "b26fcc86ed19a02712ed6f3360591253");
    }

    #[test]
    fn the_attachment_is_33_bytes_little_endian_with_a_length_before_the_gid() {
        let gid: [u8; 16] = std::array::from_fn(|i| i as u8);
        let a = attachment(1, 2, &gid);
        let mut want = vec![1, 0, 0, 0, 0, 0, 0, 0, 2, 0, 0, 0, 0, 0, 0, 0, 0x10];
        want.extend(0..16u8);
        assert_eq!(a, want);
    }

    #[test]
    fn names_are_mangled_slash_for_percent() {
        assert_eq!(mangle("/a/b"), "%a%b");
        assert_eq!(mangle("x"), "x");
    }
}
