//! `kfml check MODEL.json`: validates a model file and prints what the estimator will work with
//! — its dimensions, parameters, the matrices A, B, G, Qc = G Gᵀ, C, D, R, x0, P0 at a parameter
//! point (nominal by default), the eigenvalues of A, the observability rank of (A, C), and the
//! exact discretisation Φ, Γ, Λ (first-order hold), Qd at a sampling interval `--dt`.
//!
//! Shell code: loading is [`kfml_io::files::load_model`] (which rejects a bad file with the file, the
//! matrix, the entry and the reason), the numbers come from [`kfml_core::model::Model::matrices`] and
//! [`kfml_core::discretize::discretize`].

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{bail, Result};
use nalgebra::DMatrix;

use kfml_core::discretize::discretize;
use kfml_core::model::{Domain, Model};

/// Which parameter point the matrices are shown at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Point {
    /// The parameters' nominal (fault-free) values.
    #[default]
    Nominal,
    /// The parameters' initial guesses (where the first fit starts).
    Initial,
}

/// The flags of `kfml check`.
#[derive(Debug, Clone, clap::Args)]
pub struct CheckArgs {
    /// The model file.
    pub model: PathBuf,
    /// Sampling interval of the discretisation shown, seconds.
    #[arg(long, default_value_t = 0.1)]
    pub dt: f64,
    /// Parameter point of the matrices.
    #[arg(long, value_enum, default_value = "nominal")]
    pub at: Point,
}

fn domain_text(d: &Domain) -> String {
    match d {
        Domain::Real => "any real".into(),
        Domain::Positive => "positive".into(),
        Domain::Above(a) => format!("> {a}"),
        Domain::Below(b) => format!("< {b}"),
        Domain::Interval(a, b) => format!("in ({a}, {b})"),
    }
}

/// Writes `m` as aligned rows, each labelled by `rows[i]`, under a header of `cols`.
fn matrix(out: &mut String, title: &str, m: &DMatrix<f64>, rows: &[String], cols: &[String]) {
    let _ = writeln!(out, "{title}  ({}×{})", m.nrows(), m.ncols());
    if m.ncols() == 0 || m.nrows() == 0 {
        let _ = writeln!(out, "    (empty)");
        return;
    }
    let label_w = rows.iter().map(|r| r.chars().count()).max().unwrap_or(0);
    let _ = write!(out, "    {:label_w$}", "");
    for c in cols {
        let _ = write!(out, " {c:>13}");
    }
    out.push('\n');
    for (i, name) in rows.iter().enumerate() {
        let _ = write!(out, "    {name:label_w$}");
        for j in 0..m.ncols() {
            let _ = write!(out, " {:>13}", num(m[(i, j)]));
        }
        out.push('\n');
    }
}

/// A number in at most 13 characters: plain when moderate, else scientific.
fn num(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if (1e-3..1e6).contains(&v.abs()) {
        format!("{v:.6}")
            .trim_end_matches('0')
            .trim_end_matches('.')
            .to_string()
    } else {
        format!("{v:.5e}")
    }
}

/// The first non-finite entry of `m`, as (row, col) 1-based.
fn non_finite(m: &DMatrix<f64>) -> Option<(usize, usize)> {
    (0..m.nrows())
        .flat_map(|i| (0..m.ncols()).map(move |j| (i, j)))
        .find(|&(i, j)| !m[(i, j)].is_finite())
        .map(|(i, j)| (i + 1, j + 1))
}

/// Numerical rank of the observability matrix [C; CA; …; CA^{n−1}].
fn observability_rank(a: &DMatrix<f64>, c: &DMatrix<f64>) -> usize {
    let (n, r) = (a.nrows(), c.nrows());
    let mut o = DMatrix::zeros(n * r, n);
    let mut block = c.clone();
    for k in 0..n {
        o.view_mut((k * r, 0), (r, n)).copy_from(&block);
        block = &block * a;
    }
    // Scale each row to unit length so that outputs in different units weigh alike.
    for mut row in o.row_iter_mut() {
        let norm = row.norm();
        if norm > 0.0 {
            row /= norm;
        }
    }
    o.rank(1e-9)
}

/// The `kfml check` report of `model` (loaded from `origin`) at `point`, discretised at `dt`.
///
/// Errors (a usage error for the caller) name the file and what is wrong: a non-positive `dt`,
/// a matrix entry that is not finite at the chosen point, a discretisation that overflows.
pub fn report(model: &Model, origin: &str, point: Point, dt: f64) -> Result<String> {
    if !(dt.is_finite() && dt > 0.0) {
        bail!("--dt {dt}: must be a positive number of seconds");
    }
    let p = match point {
        Point::Nominal => model.nominal(),
        Point::Initial => model.initial(),
    };
    let point_name = match point {
        Point::Nominal => "nominal",
        Point::Initial => "initial",
    };
    let sys = model.matrices(&p);
    let qc = sys.qc();
    for (name, m) in sys.named().into_iter().chain([("Qc", &qc)]) {
        if let Some((i, j)) = non_finite(m) {
            bail!(
                "{origin}: matrix {name}, entry ({i},{j}) is {} at the {point_name} parameters",
                m[(i - 1, j - 1)]
            );
        }
    }
    let d = discretize(&sys, dt);
    for (name, m) in [("Φ", &d.phi), ("Γ", &d.gamma), ("Qd", &d.qd)] {
        if let Some((i, j)) = non_finite(m) {
            bail!(
                "{origin}: the discretisation at dt = {dt} s overflows ({name} entry ({i},{j})); \
                 A has modes too fast for this dt or is unstable"
            );
        }
    }

    let states = &model.states;
    let inputs = &model.inputs;
    let outputs = &model.outputs;
    let noises: Vec<String> = (1..=model.q()).map(|i| format!("w{i}")).collect();
    let mut out = String::new();
    let _ = writeln!(out, "{origin}: model {:?} is valid", model.name);
    let _ = writeln!(
        out,
        "dimensions: n = {} states [{}], m = {} inputs [{}], r = {} outputs [{}], q = {} \
         Brownian motions, {} parameters",
        model.n(),
        states.join(", "),
        model.m(),
        inputs.join(", "),
        model.r(),
        outputs.join(", "),
        model.q(),
        model.n_params()
    );
    let _ = writeln!(out, "parameters:");
    for par in &model.parameters {
        let _ = writeln!(
            out,
            "    {:<10} nominal {:<12} initial {:<12} domain {}",
            par.name,
            num(par.nominal),
            num(par.initial),
            domain_text(&par.domain)
        );
    }
    if !model.constants.is_empty() {
        let list: Vec<String> = model
            .constants
            .iter()
            .map(|(k, v)| format!("{k} = {}", num(*v)))
            .collect();
        let _ = writeln!(out, "constants: {}", list.join(", "));
    }
    let dep = model.dependence();
    let depends: Vec<&str> = [
        ("A", dep.a),
        ("B", dep.b),
        ("G", dep.g),
        ("C/D/R", dep.output),
    ]
    .iter()
    .filter(|(_, d)| *d)
    .map(|(n, _)| *n)
    .collect();
    let _ = writeln!(
        out,
        "depend on the parameters: {}",
        if depends.is_empty() {
            "none".to_string()
        } else {
            depends.join(", ")
        }
    );
    let at: Vec<String> = model
        .parameters
        .iter()
        .zip(&p)
        .map(|(par, v)| format!("{} = {}", par.name, num(*v)))
        .collect();
    let _ = writeln!(out, "\nat the {point_name} parameters ({}):", at.join(", "));
    let x0 = DMatrix::from_column_slice(model.n(), 1, model.x0.as_slice());
    let one = vec![String::new()];
    matrix(&mut out, "A", &sys.a, states, states);
    matrix(&mut out, "B", &sys.b, states, inputs);
    matrix(&mut out, "G", &sys.g, states, &noises);
    matrix(&mut out, "Qc = G Gᵀ", &qc, states, states);
    matrix(&mut out, "C", &sys.c, outputs, states);
    matrix(&mut out, "D", &sys.d, outputs, inputs);
    matrix(&mut out, "R", &sys.r, outputs, outputs);
    matrix(&mut out, "x0", &x0, states, &one);
    matrix(&mut out, "P0", &model.p0, states, states);

    let eig = sys.a.complex_eigenvalues();
    let mut eigs: Vec<_> = eig.iter().copied().collect();
    eigs.sort_by(|a, b| b.norm().total_cmp(&a.norm()));
    let text: Vec<String> = eigs
        .iter()
        .map(|z| {
            if z.im.abs() < 1e-12 * z.norm().max(1.0) {
                num(z.re)
            } else {
                format!(
                    "{}{}{}i",
                    num(z.re),
                    if z.im < 0.0 { "−" } else { "+" },
                    num(z.im.abs())
                )
            }
        })
        .collect();
    let fastest = eigs.first().map_or(0.0, |z| z.norm());
    let _ = writeln!(out, "eigenvalues of A: {}", text.join(", "));
    let _ = writeln!(
        out,
        "fastest mode {} rad/s: dt·|λ|max = {} at dt = {dt} s{}",
        num(fastest),
        num(fastest * dt),
        if fastest * dt > 1.0 {
            " (an Euler step would be unstable; kfml discretises exactly)"
        } else {
            ""
        }
    );
    let rank = observability_rank(&sys.a, &sys.c);
    let _ = writeln!(
        out,
        "observability rank of (A, C): {rank} of {}{}",
        model.n(),
        if rank == model.n() {
            " (observable)"
        } else {
            " (NOT observable: some states cannot be estimated from the outputs)"
        }
    );

    let _ = writeln!(out, "\nexact discretisation at dt = {dt} s:");
    matrix(&mut out, "Φ = e^{A dt}", &d.phi, states, states);
    matrix(&mut out, "Γ (zero-order hold)", &d.gamma, states, inputs);
    matrix(&mut out, "Λ (first-order hold)", &d.lambda, states, inputs);
    matrix(&mut out, "Qd", &d.qd, states, states);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn robot() -> Model {
        let text = include_str!("../config/models/robot-joint.json");
        Model::from_json(text, "robot-joint.json").unwrap()
    }

    #[test]
    fn robot_joint_report_has_its_matrices() {
        let out = report(&robot(), "robot-joint.json", Point::Nominal, 0.1).unwrap();
        assert!(out.contains("n = 4 states"), "{out}");
        assert!(out.contains("r = 2 outputs [encoder, tacho]"), "{out}");
        // A(2,3) = c / (N² Im) = 130000 / (260.6² · 0.0011) = 1740.19…
        let a23 = 130000.0 / (260.6f64.powi(2) * 0.0011);
        assert!(out.contains(&num(a23)), "{} not in\n{out}", num(a23));
        assert!(
            out.contains("observability rank of (A, C): 4 of 4"),
            "{out}"
        );
        assert!(out.contains("an Euler step would be unstable"), "{out}");
    }

    #[test]
    fn bad_dt_is_rejected() {
        assert!(report(&robot(), "m", Point::Nominal, 0.0).is_err());
        assert!(report(&robot(), "m", Point::Nominal, f64::NAN).is_err());
    }

    #[test]
    fn numbers_are_short() {
        assert_eq!(num(0.0), "0");
        assert_eq!(num(1.5), "1.5");
        assert_eq!(num(1e-6), "1.00000e-6");
        assert!(num(-1740.192123456).len() <= 13);
    }
}
