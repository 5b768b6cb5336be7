//! Sample data as CSV (SPEC §5): a header with `t`, one column per model input and one per model
//! output, named as in the model file; the simulator adds the true states (`x.<state>`) and
//! parameters (`p.<parameter>`). Other columns are ignored. Parsing and writing text only.

use std::fmt::Write as _;

use crate::model::Model;

/// Samples of one stream, column-major per quantity, sample-major inside.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DataSet {
    /// Sample times, seconds.
    pub t: Vec<f64>,
    /// Inputs, len·m (the input in force at each sample time).
    pub u: Vec<f64>,
    /// Measurements, len·r.
    pub y: Vec<f64>,
    /// True states, len·n, when the file has all `x.<state>` columns.
    pub x: Option<Vec<f64>>,
    /// True parameters, len·n_params, when the file has all `p.<parameter>` columns.
    pub p: Option<Vec<f64>>,
}

impl DataSet {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.t.len()
    }
    /// Whether there are no samples.
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }
}

/// Why a data file was rejected.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The header lacks a column the model needs.
    #[error("{origin}: missing column {column:?} (the model {model:?} needs t, its inputs and its outputs)")]
    MissingColumn {
        /// The file.
        origin: String,
        /// The column.
        column: String,
        /// The model's name.
        model: String,
    },
    /// A field is not a number.
    #[error("{origin}: line {line}, column {column:?}: {text:?} is not a number")]
    BadNumber {
        /// The file.
        origin: String,
        /// 1-based line number.
        line: usize,
        /// The column's name.
        column: String,
        /// The field.
        text: String,
    },
    /// A row has fewer fields than the header.
    #[error("{origin}: line {line} has {found} fields, the header has {expected}")]
    ShortRow {
        /// The file.
        origin: String,
        /// 1-based line number.
        line: usize,
        /// Fields found.
        found: usize,
        /// Fields in the header.
        expected: usize,
    },
    /// Sample times must increase strictly.
    #[error("{origin}: line {line}: t = {t} is not after the previous sample's t = {prev}")]
    TimeOrder {
        /// The file.
        origin: String,
        /// 1-based line number.
        line: usize,
        /// This row's time.
        t: f64,
        /// The previous row's time.
        prev: f64,
    },
    /// The file has no header.
    #[error("{origin}: empty file (expected a header line)")]
    Empty {
        /// The file.
        origin: String,
    },
}

/// Parses CSV text for `model`; `origin` names the file in errors.
pub fn parse_csv(text: &str, model: &Model, origin: &str) -> Result<DataSet, DataError> {
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let (_, header) = lines.next().ok_or_else(|| DataError::Empty {
        origin: origin.into(),
    })?;
    let header: Vec<&str> = header.split(',').map(str::trim).collect();
    let col = |name: &str| -> Option<usize> { header.iter().position(|h| *h == name) };
    let need = |name: &str| -> Result<usize, DataError> {
        col(name).ok_or_else(|| DataError::MissingColumn {
            origin: origin.into(),
            column: name.into(),
            model: model.name.clone(),
        })
    };
    let t_col = need("t")?;
    let u_cols: Vec<usize> = model
        .inputs
        .iter()
        .map(|n| need(n))
        .collect::<Result<_, _>>()?;
    let y_cols: Vec<usize> = model
        .outputs
        .iter()
        .map(|n| need(n))
        .collect::<Result<_, _>>()?;
    let x_cols: Option<Vec<usize>> = model
        .states
        .iter()
        .map(|n| col(&format!("x.{n}")))
        .collect();
    let p_cols: Option<Vec<usize>> = model
        .parameters
        .iter()
        .map(|p| col(&format!("p.{}", p.name)))
        .collect();

    let mut data = DataSet {
        x: x_cols.as_ref().map(|_| vec![]),
        p: p_cols.as_ref().map(|_| vec![]),
        ..Default::default()
    };
    for (i, line) in lines {
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() < header.len() {
            return Err(DataError::ShortRow {
                origin: origin.into(),
                line: i + 1,
                found: fields.len(),
                expected: header.len(),
            });
        }
        let num = |c: usize| -> Result<f64, DataError> {
            fields[c].parse::<f64>().map_err(|_| DataError::BadNumber {
                origin: origin.into(),
                line: i + 1,
                column: header[c].into(),
                text: fields[c].into(),
            })
        };
        let t = num(t_col)?;
        if let Some(&prev) = data.t.last() {
            if !(t > prev) {
                return Err(DataError::TimeOrder {
                    origin: origin.into(),
                    line: i + 1,
                    t,
                    prev,
                });
            }
        }
        data.t.push(t);
        for &c in &u_cols {
            data.u.push(num(c)?);
        }
        for &c in &y_cols {
            data.y.push(num(c)?);
        }
        if let (Some(cols), Some(x)) = (&x_cols, data.x.as_mut()) {
            for &c in cols {
                x.push(num(c)?);
            }
        }
        if let (Some(cols), Some(p)) = (&p_cols, data.p.as_mut()) {
            for &c in cols {
                p.push(num(c)?);
            }
        }
    }
    Ok(data)
}

/// Writes `data` as CSV for `model`: t, inputs, outputs, then x.* and p.* when present.
///
/// Numbers are written in Rust's shortest round-trip form, so reading the file back gives the
/// same bits.
pub fn write_csv(data: &DataSet, model: &Model) -> String {
    let mut out = String::new();
    let mut header = vec!["t".to_string()];
    header.extend(model.inputs.iter().cloned());
    header.extend(model.outputs.iter().cloned());
    if data.x.is_some() {
        header.extend(model.states.iter().map(|s| format!("x.{s}")));
    }
    if data.p.is_some() {
        header.extend(model.parameters.iter().map(|p| format!("p.{}", p.name)));
    }
    out.push_str(&header.join(","));
    out.push('\n');
    let (m, r, n, np) = (model.m(), model.r(), model.n(), model.n_params());
    for k in 0..data.len() {
        let _ = write!(out, "{:?}", data.t[k]);
        let mut push = |vals: &[f64]| {
            for v in vals {
                let _ = write!(out, ",{v:?}");
            }
        };
        push(&data.u[k * m..(k + 1) * m]);
        push(&data.y[k * r..(k + 1) * r]);
        if let Some(x) = &data.x {
            push(&x[k * n..(k + 1) * n]);
        }
        if let Some(p) = &data.p {
            push(&p[k * np..(k + 1) * np]);
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn robot() -> Model {
        Model::from_json(crate::testdata::ROBOT, "robot-joint.json").unwrap()
    }

    #[test]
    fn reads_the_peer_data_file() {
        let d = parse_csv(
            include_str!("../../../tests/data/case_a_seed1.data.csv"),
            &robot(),
            "a.csv",
        )
        .unwrap();
        assert_eq!(d.len(), 315);
        assert_eq!(d.u[0], 0.1);
        assert_eq!(d.y[1], 0.00038322941476031687);
        assert_eq!(d.x.as_ref().unwrap()[4], 0.010282403408044129);
        assert_eq!(d.p.as_ref().unwrap()[2 * 314], 1.5);
    }

    #[test]
    fn round_trips_bit_for_bit() {
        let m = robot();
        let d = parse_csv(
            include_str!("../../../tests/data/case_b_seed1.data.csv"),
            &m,
            "b.csv",
        )
        .unwrap();
        let again = parse_csv(&write_csv(&d, &m), &m, "again.csv").unwrap();
        assert_eq!(d, again);
    }

    #[test]
    fn errors_name_file_line_and_column() {
        let m = robot();
        let e = parse_csv("t,i_c,encoder\n0,0,0\n", &m, "f.csv")
            .unwrap_err()
            .to_string();
        assert!(e.contains("f.csv") && e.contains("\"tacho\""), "{e}");
        let e = parse_csv("t,i_c,encoder,tacho\n0,0,0,x\n", &m, "f.csv")
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 2") && e.contains("\"tacho\""), "{e}");
        let e = parse_csv("t,i_c,encoder,tacho\n1,0,0,0\n1,0,0,0\n", &m, "f.csv").unwrap_err();
        assert!(matches!(e, DataError::TimeOrder { line: 3, .. }), "{e}");
    }
}
