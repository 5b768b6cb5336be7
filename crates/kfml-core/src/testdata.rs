//! Reference data shipped in `tests/data/` (copied from the peer implementation), for unit tests.

use nalgebra::DMatrix;

use crate::data::{parse_csv, DataSet};
use crate::model::Model;

/// The robot joint model file.
pub const ROBOT: &str = include_str!("../../../config/models/robot-joint.json");

/// The robot joint model.
pub fn robot() -> Model {
    Model::from_json(crate::testdata::ROBOT, "robot-joint.json").unwrap()
}

/// The peer's simulated data of case `a` or `b`, seed 1.
pub fn case_data(case: &str) -> DataSet {
    let text = match case {
        "a" => include_str!("../../../tests/data/case_a_seed1.data.csv"),
        "b" => include_str!("../../../tests/data/case_b_seed1.data.csv"),
        _ => panic!("no case {case}"),
    };
    parse_csv(text, &robot(), case).unwrap()
}

/// A JSON nested list as a matrix (a flat list becomes one row).
pub fn json_matrix(v: &serde_json::Value) -> DMatrix<f64> {
    let rows: Vec<Vec<f64>> = match v.as_array().unwrap()[0] {
        serde_json::Value::Array(_) => serde_json::from_value(v.clone()).unwrap(),
        _ => vec![serde_json::from_value(v.clone()).unwrap()],
    };
    let (r, c) = (rows.len(), rows[0].len());
    DMatrix::from_row_iterator(r, c, rows.into_iter().flatten())
}
