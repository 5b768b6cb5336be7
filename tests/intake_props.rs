//! Property tests of the daemon's payload parsing and of the model-file parser: arbitrary input
//! never panics, and every rejection carries a counted reason.

use kfml::model::Model;
use kfml::service::intake::{parse_input, parse_measurement};
use proptest::prelude::*;

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn arbitrary_bytes_never_panic_and_are_classified(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
        if let Err(r) = parse_measurement(&bytes) {
            prop_assert!(!r.reason.key().is_empty());
        }
        if let Err(r) = parse_input(&bytes) {
            prop_assert!(!r.reason.key().is_empty());
        }
    }

    #[test]
    fn well_formed_measurements_round_trip(t in -1e6f64..1e6, y in proptest::collection::vec(-1e9f64..1e9, 0..6)) {
        let text = serde_json::json!({"t": t, "y": y}).to_string();
        let m = parse_measurement(text.as_bytes()).expect("a well-formed measurement parses");
        prop_assert_eq!(m.t, t);
        prop_assert_eq!(m.y, y);
    }

    #[test]
    fn json_like_garbage_in_measurements_is_rejected_not_panicking(
        t in prop_oneof![Just("1.5".to_string()), Just("\"x\"".to_string()), Just("null".to_string()), Just("1e999".to_string()), Just("[]".to_string())],
        y in prop_oneof![Just("[1, 2]".to_string()), Just("[\"a\"]".to_string()), Just("{}".to_string()), Just("[1e999]".to_string()), Just("3".to_string())],
        extra in prop_oneof![Just("".to_string()), Just(", \"u\": [0.1]".to_string()), Just(", \"u\": \"x\"".to_string()), Just(", \"z\": 1".to_string())],
    ) {
        let text = format!("{{\"t\": {t}, \"y\": {y}{extra}}}");
        let _ = parse_measurement(text.as_bytes());
    }

    #[test]
    fn mutated_model_files_never_panic(pos in 0usize..2000, byte in any::<u8>()) {
        let mut text = include_str!("../config/models/robot-joint.json").as_bytes().to_vec();
        let i = pos % text.len();
        text[i] = byte;
        if let Ok(s) = String::from_utf8(text) {
            if let Err(e) = Model::from_json(&s, "mutated.json") {
                prop_assert!(e.to_string().starts_with("mutated.json"), "{}", e);
            }
        }
    }
}
