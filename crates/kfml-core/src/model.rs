//! Model files (SPEC §1): the continuous–discrete linear SDE as data.
//!
//! A model names its states (n), inputs (m), outputs (r), constants and parameters, and gives
//! every entry of A (n×n), B (n×m), G (n×q), C (r×n), D (r×m), R (r×r), x0 (n) and P0 (n×n) as a
//! number or an expression string over constants and parameters. Expressions are parsed once at
//! load with [`exmex`]; evaluating the model at a parameter point only runs the compiled
//! expressions of the entries that depend on a parameter.
//!
//! This module parses text; reading the file is the caller's business (the core does no I/O).

use std::collections::HashMap;

use exmex::prelude::*;
use exmex::{literal_matcher_from_pattern, FloatOpsFactory, MatchLiteral};
use nalgebra::{DMatrix, DVector};
use serde::Deserialize;
use serde_json::Value;

literal_matcher_from_pattern!(
    NumberLiteral,
    r"^([0-9]+(\.[0-9]*)?|\.[0-9]+)([eE][+-]?[0-9]+)?"
);

type Expr = FlatEx<f64, FloatOpsFactory<f64>, NumberLiteral>;

/// Names that the expression language reserves (functions and constants of `exmex`).
const RESERVED: &[&str] = &[
    "sqrt", "exp", "ln", "log", "log2", "log10", "sin", "cos", "tan", "asin", "acos", "atan",
    "sinh", "cosh", "tanh", "abs", "signum", "floor", "ceil", "round", "fract", "cbrt", "PI", "E",
    "TAU", "atan2", "if", "else",
];

/// Why a model file was rejected: every variant names the file (`origin`) and what in it.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// The text is not valid JSON, or a field is missing or of the wrong type.
    #[error("{origin}: {source}")]
    Json {
        /// The file (or other source) the text came from.
        origin: String,
        /// The parser's message, with line and column.
        source: serde_json::Error,
    },
    /// A matrix or vector has the wrong number of rows or columns.
    #[error("{origin}: matrix {matrix}: {reason}")]
    Shape {
        /// The file.
        origin: String,
        /// Which matrix (`A`, `B`, …, `x0`, `P0`).
        matrix: &'static str,
        /// Expected against found.
        reason: String,
    },
    /// An entry is neither a number nor an expression that parses and names known symbols.
    #[error("{origin}: matrix {matrix}, entry ({row},{col}) {text:?}: {reason}")]
    Entry {
        /// The file.
        origin: String,
        /// Which matrix.
        matrix: &'static str,
        /// 1-based row.
        row: usize,
        /// 1-based column.
        col: usize,
        /// The entry as written.
        text: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A parameter's specification is unusable (domain excludes its own initial value, …).
    #[error("{origin}: parameter {name:?}: {reason}")]
    Parameter {
        /// The file.
        origin: String,
        /// The parameter.
        name: String,
        /// What is wrong.
        reason: String,
    },
    /// Names (states, inputs, outputs, constants, parameters) are inconsistent.
    #[error("{origin}: {reason}")]
    Names {
        /// The file.
        origin: String,
        /// What is wrong.
        reason: String,
    },
}

/// A parameter's admissible set; the optimiser works in an unconstrained transform of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Domain {
    /// Any real number (identity transform).
    Real,
    /// `p > 0` (log transform).
    Positive,
    /// `p > min` (p = min + e^z).
    Above(f64),
    /// `p < max` (p = max − e^z).
    Below(f64),
    /// `min < p < max` (logistic map).
    Interval(f64, f64),
}

impl Domain {
    /// Whether `p` lies strictly inside the domain.
    pub fn contains(&self, p: f64) -> bool {
        p.is_finite()
            && match *self {
                Domain::Real => true,
                Domain::Positive => p > 0.0,
                Domain::Above(lo) => p > lo,
                Domain::Below(hi) => p < hi,
                Domain::Interval(lo, hi) => p > lo && p < hi,
            }
    }

    /// The unconstrained coordinate `z` of a parameter value `p` inside the domain.
    pub fn to_unconstrained(&self, p: f64) -> f64 {
        match *self {
            Domain::Real => p,
            Domain::Positive => p.ln(),
            Domain::Above(lo) => (p - lo).ln(),
            Domain::Below(hi) => (hi - p).ln(),
            Domain::Interval(lo, hi) => {
                let s = (p - lo) / (hi - lo);
                (s / (1.0 - s)).ln()
            }
        }
    }

    /// The parameter value of an unconstrained coordinate `z`.
    pub fn from_unconstrained(&self, z: f64) -> f64 {
        match *self {
            Domain::Real => z,
            Domain::Positive => z.exp(),
            Domain::Above(lo) => lo + z.exp(),
            Domain::Below(hi) => hi - z.exp(),
            Domain::Interval(lo, hi) => lo + (hi - lo) / (1.0 + (-z).exp()),
        }
    }

    /// dp/dz at `z`, to carry gradients and Hessians between the two coordinates.
    pub fn dp_dz(&self, z: f64) -> f64 {
        match *self {
            Domain::Real => 1.0,
            Domain::Positive | Domain::Above(_) => z.exp(),
            Domain::Below(_) => -z.exp(),
            Domain::Interval(lo, hi) => {
                let s = 1.0 / (1.0 + (-z).exp());
                (hi - lo) * s * (1.0 - s)
            }
        }
    }
}

/// One parameter of the model: nominal (fault-free) value, initial guess and domain.
#[derive(Debug, Clone, PartialEq)]
pub struct Parameter {
    /// Its name as used in expressions and on the wire.
    pub name: String,
    /// The fault-free value the fault decision compares against.
    pub nominal: f64,
    /// The optimiser's starting point before the first window.
    pub initial: f64,
    /// The admissible set.
    pub domain: Domain,
}

/// The matrices of the model at one parameter point.
#[derive(Debug, Clone, PartialEq)]
pub struct SystemMatrices {
    /// Drift, n×n.
    pub a: DMatrix<f64>,
    /// Input matrix, n×m.
    pub b: DMatrix<f64>,
    /// Diffusion, n×q.
    pub g: DMatrix<f64>,
    /// Output matrix, r×n.
    pub c: DMatrix<f64>,
    /// Feed-through, r×m.
    pub d: DMatrix<f64>,
    /// Measurement-noise covariance, r×r.
    pub r: DMatrix<f64>,
}

impl SystemMatrices {
    /// The continuous-time diffusion covariance Qc = G Gᵀ.
    pub fn qc(&self) -> DMatrix<f64> {
        &self.g * self.g.transpose()
    }

    /// The matrices with the names the model file gives them: A, B, G, C, D, R.
    pub fn named(&self) -> [(&'static str, &DMatrix<f64>); 6] {
        [
            ("A", &self.a),
            ("B", &self.b),
            ("G", &self.g),
            ("C", &self.c),
            ("D", &self.d),
            ("R", &self.r),
        ]
    }
}

/// One matrix entry: a constant or a compiled expression over the symbol table.
#[derive(Debug, Clone)]
enum Entry {
    Const(f64),
    Expr {
        expr: Box<Expr>,
        /// Index into the symbol table of each of `expr`'s variables, in `var_names` order.
        symbols: Vec<usize>,
    },
}

/// A matrix of entries, row-major.
#[derive(Debug, Clone)]
struct EntryMatrix {
    rows: usize,
    cols: usize,
    entries: Vec<Entry>,
    /// Whether any entry names a parameter.
    depends_on_p: bool,
    /// ∂entry/∂pᵢ for each parameter i (row-major like `entries`); empty when constant.
    derivs: Vec<Vec<Entry>>,
    /// Whether every entry could be differentiated symbolically.
    derivs_ok: bool,
}

/// Which of the model's matrices depend on the parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dependence {
    /// A(p) is not constant.
    pub a: bool,
    /// B(p) is not constant.
    pub b: bool,
    /// G(p) is not constant.
    pub g: bool,
    /// C(p), D(p) or R(p) is not constant.
    pub output: bool,
}

/// A loaded, validated model.
#[derive(Debug, Clone)]
pub struct Model {
    /// The model's name.
    pub name: String,
    /// State names, n of them.
    pub states: Vec<String>,
    /// Input names, m of them.
    pub inputs: Vec<String>,
    /// Output names, r of them.
    pub outputs: Vec<String>,
    /// Parameters, in file order (the order of p everywhere).
    pub parameters: Vec<Parameter>,
    /// Named constants, in file order.
    pub constants: Vec<(String, f64)>,
    /// Initial state mean.
    pub x0: DVector<f64>,
    /// Initial state covariance.
    pub p0: DMatrix<f64>,
    q: usize,
    a: EntryMatrix,
    b: EntryMatrix,
    g: EntryMatrix,
    c: EntryMatrix,
    d: EntryMatrix,
    r: EntryMatrix,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ParamFile {
    nominal: f64,
    initial: f64,
    #[serde(default)]
    positive: bool,
    min: Option<f64>,
    max: Option<f64>,
    /// Free text, ignored.
    #[serde(default, rename = "description")]
    _description: Option<String>,
    /// Free text, ignored.
    #[serde(default, rename = "unit")]
    _unit: Option<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelFile {
    name: String,
    #[serde(default, rename = "description")]
    _description: Option<String>,
    states: Vec<String>,
    #[serde(default)]
    inputs: Vec<String>,
    outputs: Vec<String>,
    #[serde(default)]
    constants: serde_json::Map<String, Value>,
    parameters: serde_json::Map<String, Value>,
    #[serde(rename = "A")]
    a: Value,
    #[serde(rename = "B")]
    b: Option<Value>,
    #[serde(rename = "G")]
    g: Value,
    #[serde(rename = "C")]
    c: Value,
    #[serde(rename = "D")]
    d: Option<Value>,
    #[serde(rename = "R")]
    r: Value,
    x0: Value,
    #[serde(rename = "P0")]
    p0: Value,
}

/// Symbols visible in expressions: constants then parameters.
struct Symbols {
    names: Vec<String>,
    values: Vec<f64>,
    n_constants: usize,
}

impl Symbols {
    fn index(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|s| s == name)
    }
}

impl Model {
    /// Parses and validates a model from JSON text; `origin` (usually the file name) prefixes
    /// every error message.
    pub fn from_json(text: &str, origin: &str) -> Result<Model, ModelError> {
        let o = || origin.to_string();
        let file: ModelFile = serde_json::from_str(text).map_err(|source| ModelError::Json {
            origin: o(),
            source,
        })?;

        let names_err = |reason: String| ModelError::Names {
            origin: o(),
            reason,
        };
        if file.states.is_empty() {
            return Err(names_err(
                "\"states\" is empty: a model needs at least one state".into(),
            ));
        }
        if file.outputs.is_empty() {
            return Err(names_err(
                "\"outputs\" is empty: a model needs at least one output".into(),
            ));
        }
        let mut seen: HashMap<&str, &str> = HashMap::new();
        for (kind, list) in [
            ("state", &file.states),
            ("input", &file.inputs),
            ("output", &file.outputs),
        ] {
            for name in list {
                if let Some(prev) = seen.insert(name.as_str(), kind) {
                    return Err(names_err(format!(
                        "name {name:?} is used twice (as {prev} and as {kind})"
                    )));
                }
            }
        }

        // Constants.
        let mut symbols = Symbols {
            names: vec![],
            values: vec![],
            n_constants: 0,
        };
        let mut constants = vec![];
        for (name, v) in &file.constants {
            check_symbol_name(name).map_err(|r| names_err(format!("constant {name:?}: {r}")))?;
            let value = v.as_f64().filter(|x| x.is_finite()).ok_or_else(|| {
                names_err(format!("constant {name:?}: {v} is not a finite number"))
            })?;
            symbols.names.push(name.clone());
            symbols.values.push(value);
            constants.push((name.clone(), value));
        }
        symbols.n_constants = symbols.names.len();

        // Parameters.
        let mut parameters = vec![];
        for (name, v) in &file.parameters {
            let perr = |reason: String| ModelError::Parameter {
                origin: o(),
                name: name.clone(),
                reason,
            };
            check_symbol_name(name).map_err(perr)?;
            if symbols.index(name).is_some() {
                return Err(perr("is also a constant".into()));
            }
            let spec: ParamFile =
                serde_json::from_value(v.clone()).map_err(|e| perr(e.to_string()))?;
            let domain = match (spec.positive, spec.min, spec.max) {
                (true, None, None) => Domain::Positive,
                (true, _, _) => {
                    return Err(perr(
                        "give either \"positive\" or \"min\"/\"max\", not both".into(),
                    ))
                }
                (false, None, None) => Domain::Real,
                (false, Some(lo), None) => Domain::Above(lo),
                (false, None, Some(hi)) => Domain::Below(hi),
                (false, Some(lo), Some(hi)) => {
                    if !(lo < hi) {
                        return Err(perr(format!("min {lo} is not below max {hi}")));
                    }
                    Domain::Interval(lo, hi)
                }
            };
            for (what, x) in [("initial", spec.initial), ("nominal", spec.nominal)] {
                if !domain.contains(x) {
                    return Err(perr(format!(
                        "{what} value {x} is outside its domain {}",
                        describe_domain(&domain)
                    )));
                }
            }
            symbols.names.push(name.clone());
            symbols.values.push(spec.initial);
            parameters.push(Parameter {
                name: name.clone(),
                nominal: spec.nominal,
                initial: spec.initial,
                domain,
            });
        }
        if parameters.is_empty() {
            return Err(names_err(
                "\"parameters\" is empty: nothing to estimate".into(),
            ));
        }

        let n = file.states.len();
        let m = file.inputs.len();
        let r = file.outputs.len();
        let ctx = Ctx {
            origin,
            symbols: &symbols,
        };
        let a = ctx.matrix("A", &file.a, Some(n), Some(n))?;
        let b = match &file.b {
            Some(v) => ctx.matrix("B", v, Some(n), Some(m))?,
            None if m == 0 => EntryMatrix::zeros(n, 0),
            None => return Err(ctx.shape("B", format!("missing, but the model has {m} input(s)"))),
        };
        let g = ctx.matrix("G", &file.g, Some(n), None)?;
        let q = g.cols;
        let c = ctx.matrix("C", &file.c, Some(r), Some(n))?;
        let d = match &file.d {
            Some(v) => ctx.matrix("D", v, Some(r), Some(m))?,
            None => EntryMatrix::zeros(r, m),
        };
        let rm = ctx.matrix("R", &file.r, Some(r), Some(r))?;
        let x0m = ctx.vector("x0", &file.x0, n)?;
        let p0m = ctx.matrix("P0", &file.p0, Some(n), Some(n))?;

        let model = Model {
            name: file.name,
            states: file.states,
            inputs: file.inputs,
            outputs: file.outputs,
            x0: DVector::from_column_slice(ctx.eval(&x0m, &symbols.values).as_slice()),
            p0: ctx.eval(&p0m, &symbols.values),
            parameters,
            constants,
            q,
            a,
            b,
            g,
            c,
            d,
            r: rm,
        };
        // Every entry finite at the initial point, symmetric covariances.
        let initial = model.initial();
        for (name, em) in model.entry_matrices() {
            ctx.check_finite(name, em, &symbols.values)?;
        }
        ctx.check_finite("x0", &x0m, &symbols.values)?;
        ctx.check_finite("P0", &p0m, &symbols.values)?;
        let mats = model.matrices(&initial);
        ctx.check_symmetric("R", &mats.r)?;
        ctx.check_symmetric("P0", &model.p0)?;
        if mats.r.diagonal().iter().any(|&v| v < 0.0)
            || model.p0.diagonal().iter().any(|&v| v < 0.0)
        {
            return Err(ctx.shape("R/P0", "a covariance has a negative diagonal entry".into()));
        }
        Ok(model)
    }

    fn entry_matrices(&self) -> [(&'static str, &EntryMatrix); 6] {
        [
            ("A", &self.a),
            ("B", &self.b),
            ("G", &self.g),
            ("C", &self.c),
            ("D", &self.d),
            ("R", &self.r),
        ]
    }

    /// Number of states n.
    pub fn n(&self) -> usize {
        self.states.len()
    }
    /// Number of inputs m.
    pub fn m(&self) -> usize {
        self.inputs.len()
    }
    /// Number of outputs r.
    pub fn r(&self) -> usize {
        self.outputs.len()
    }
    /// Number of Brownian motions q (columns of G).
    pub fn q(&self) -> usize {
        self.q
    }
    /// Number of parameters.
    pub fn n_params(&self) -> usize {
        self.parameters.len()
    }
    /// The parameters' nominal values, in order.
    pub fn nominal(&self) -> Vec<f64> {
        self.parameters.iter().map(|p| p.nominal).collect()
    }
    /// The parameters' initial guesses, in order.
    pub fn initial(&self) -> Vec<f64> {
        self.parameters.iter().map(|p| p.initial).collect()
    }
    /// Names of the parameters, in order.
    pub fn parameter_names(&self) -> Vec<&str> {
        self.parameters.iter().map(|p| p.name.as_str()).collect()
    }

    /// Which matrices depend on the parameters (the rest are cached by the discretiser).
    pub fn dependence(&self) -> Dependence {
        Dependence {
            a: self.a.depends_on_p,
            b: self.b.depends_on_p,
            g: self.g.depends_on_p,
            output: self.c.depends_on_p || self.d.depends_on_p || self.r.depends_on_p,
        }
    }

    /// The symbol values (constants then parameters) at parameter point `p`.
    fn symbol_values(&self, p: &[f64], out: &mut Vec<f64>) {
        out.clear();
        out.extend(self.constants.iter().map(|(_, v)| *v));
        out.extend_from_slice(p);
    }

    /// The matrices A, B, G, C, D, R at parameter point `p` (in parameter order).
    ///
    /// Non-finite entries are returned as they are; callers that optimise treat them as an
    /// infeasible point.
    pub fn matrices(&self, p: &[f64]) -> SystemMatrices {
        assert_eq!(
            p.len(),
            self.n_params(),
            "parameter vector of the wrong length"
        );
        let mut vals = Vec::with_capacity(self.constants.len() + p.len());
        self.symbol_values(p, &mut vals);
        SystemMatrices {
            a: eval_matrix(&self.a, &vals),
            b: eval_matrix(&self.b, &vals),
            g: eval_matrix(&self.g, &vals),
            c: eval_matrix(&self.c, &vals),
            d: eval_matrix(&self.d, &vals),
            r: eval_matrix(&self.r, &vals),
        }
    }

    /// Writes the matrices at `p` into `out`, reusing its storage (no allocation once sized).
    pub fn matrices_into(&self, p: &[f64], scratch: &mut Vec<f64>, out: &mut SystemMatrices) {
        self.symbol_values(p, scratch);
        eval_matrix_into(&self.a, scratch, &mut out.a);
        eval_matrix_into(&self.b, scratch, &mut out.b);
        eval_matrix_into(&self.g, scratch, &mut out.g);
        eval_matrix_into(&self.c, scratch, &mut out.c);
        eval_matrix_into(&self.d, scratch, &mut out.d);
        eval_matrix_into(&self.r, scratch, &mut out.r);
    }
}

impl Model {
    /// Whether the symbolic derivatives of all matrices are available (else fits use
    /// difference gradients).
    pub fn has_derivatives(&self) -> bool {
        self.entry_matrices().iter().all(|(_, m)| m.derivs_ok)
    }

    /// Writes ∂A/∂pᵢ, ∂B/∂pᵢ, ∂G/∂pᵢ, ∂C/∂pᵢ, ∂D/∂pᵢ, ∂R/∂pᵢ at `p` into `out` (symbolic
    /// derivatives of the model's expressions, compiled at load).
    pub fn derivatives_into(
        &self,
        p: &[f64],
        i: usize,
        scratch: &mut Vec<f64>,
        out: &mut SystemMatrices,
    ) {
        self.symbol_values(p, scratch);
        deriv_matrix_into(&self.a, i, scratch, &mut out.a);
        deriv_matrix_into(&self.b, i, scratch, &mut out.b);
        deriv_matrix_into(&self.g, i, scratch, &mut out.g);
        deriv_matrix_into(&self.c, i, scratch, &mut out.c);
        deriv_matrix_into(&self.d, i, scratch, &mut out.d);
        deriv_matrix_into(&self.r, i, scratch, &mut out.r);
    }

    /// ∂(A, B, G, C, D, R)/∂pᵢ at `p`.
    pub fn derivatives(&self, p: &[f64], i: usize) -> SystemMatrices {
        let mut out = self.matrices(p);
        let mut scratch = vec![];
        self.derivatives_into(p, i, &mut scratch, &mut out);
        out
    }
}

fn deriv_matrix_into(em: &EntryMatrix, i: usize, vals: &[f64], out: &mut DMatrix<f64>) {
    if out.nrows() != em.rows || out.ncols() != em.cols {
        *out = DMatrix::zeros(em.rows, em.cols);
    }
    match em.derivs.get(i) {
        None => out.fill(0.0),
        Some(d) => {
            for r in 0..em.rows {
                for c in 0..em.cols {
                    out[(r, c)] = eval_entry(&d[r * em.cols + c], vals);
                }
            }
        }
    }
}

fn describe_domain(d: &Domain) -> String {
    match *d {
        Domain::Real => "(−∞, ∞)".into(),
        Domain::Positive => "(0, ∞)".into(),
        Domain::Above(lo) => format!("({lo}, ∞)"),
        Domain::Below(hi) => format!("(−∞, {hi})"),
        Domain::Interval(lo, hi) => format!("({lo}, {hi})"),
    }
}

fn check_symbol_name(name: &str) -> Result<(), String> {
    let mut chars = name.chars();
    let ok_start = chars
        .next()
        .is_some_and(|c| c.is_ascii_alphabetic() || c == '_');
    if !ok_start || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
        return Err("a name must be letters, digits and '_', starting with a letter or '_'".into());
    }
    if RESERVED.contains(&name) {
        return Err(
            "the name is reserved for a function or constant of the expression language".into(),
        );
    }
    Ok(())
}

fn eval_entry(e: &Entry, vals: &[f64]) -> f64 {
    match e {
        Entry::Const(v) => *v,
        Entry::Expr { expr, symbols } => {
            // Expressions have few variables; a small stack buffer avoids allocation.
            let mut buf = [0.0f64; 16];
            if symbols.len() <= buf.len() {
                for (slot, &i) in buf.iter_mut().zip(symbols) {
                    *slot = vals[i];
                }
                expr.eval(&buf[..symbols.len()]).unwrap_or(f64::NAN)
            } else {
                let v: Vec<f64> = symbols.iter().map(|&i| vals[i]).collect();
                expr.eval(&v).unwrap_or(f64::NAN)
            }
        }
    }
}

fn eval_matrix(em: &EntryMatrix, vals: &[f64]) -> DMatrix<f64> {
    let mut m = DMatrix::zeros(em.rows, em.cols);
    eval_matrix_into(em, vals, &mut m);
    m
}

fn eval_matrix_into(em: &EntryMatrix, vals: &[f64], out: &mut DMatrix<f64>) {
    if out.nrows() != em.rows || out.ncols() != em.cols {
        *out = DMatrix::zeros(em.rows, em.cols);
    }
    for i in 0..em.rows {
        for j in 0..em.cols {
            out[(i, j)] = eval_entry(&em.entries[i * em.cols + j], vals);
        }
    }
}

impl EntryMatrix {
    fn zeros(rows: usize, cols: usize) -> Self {
        EntryMatrix {
            rows,
            cols,
            entries: vec![Entry::Const(0.0); rows * cols],
            depends_on_p: false,
            derivs_ok: true,
            derivs: vec![],
        }
    }
}

struct Ctx<'a> {
    origin: &'a str,
    symbols: &'a Symbols,
}

impl Ctx<'_> {
    fn shape(&self, matrix: &'static str, reason: String) -> ModelError {
        ModelError::Shape {
            origin: self.origin.to_string(),
            matrix,
            reason,
        }
    }

    fn entry_err(
        &self,
        matrix: &'static str,
        i: usize,
        j: usize,
        text: String,
        reason: String,
    ) -> ModelError {
        ModelError::Entry {
            origin: self.origin.to_string(),
            matrix,
            row: i + 1,
            col: j + 1,
            text,
            reason,
        }
    }

    fn entry(
        &self,
        matrix: &'static str,
        i: usize,
        j: usize,
        v: &Value,
    ) -> Result<(Entry, bool), ModelError> {
        match v {
            Value::Number(x) => {
                let x = x.as_f64().unwrap_or(f64::NAN);
                Ok((Entry::Const(x), false))
            }
            Value::String(s) => {
                let expr = Expr::parse(s).map_err(|e| {
                    self.entry_err(matrix, i, j, s.clone(), format!("does not parse: {e}"))
                })?;
                let mut symbols = vec![];
                let mut depends = false;
                for name in expr.var_names() {
                    let idx = self.symbols.index(name).ok_or_else(|| {
                        self.entry_err(
                            matrix,
                            i,
                            j,
                            s.clone(),
                            format!("unknown symbol {name:?} (not a constant or parameter of the model)"),
                        )
                    })?;
                    depends |= idx >= self.symbols.n_constants;
                    symbols.push(idx);
                }
                if !depends {
                    // An expression of the model's constants alone ("1e-6", "c/(N^2*Im)"): the
                    // same value at every parameter point, so it is evaluated once here instead
                    // of in every filter pass.
                    let vals: Vec<f64> = symbols.iter().map(|&i| self.symbols.values[i]).collect();
                    let x = expr.eval(&vals).unwrap_or(f64::NAN);
                    return Ok((Entry::Const(x), false));
                }
                Ok((
                    Entry::Expr {
                        expr: Box::new(expr),
                        symbols,
                    },
                    depends,
                ))
            }
            other => Err(self.entry_err(
                matrix,
                i,
                j,
                other.to_string(),
                "an entry must be a number or an expression string".into(),
            )),
        }
    }

    /// The symbolic derivative of every entry by every parameter.
    fn derivatives(
        &self,
        entries: &[Entry],
        depends: bool,
    ) -> Result<Option<Vec<Vec<Entry>>>, ModelError> {
        if !depends {
            return Ok(Some(vec![]));
        }
        let n_params = self.symbols.names.len() - self.symbols.n_constants;
        let mut out = vec![];
        for pi in 0..n_params {
            let sym = self.symbols.n_constants + pi;
            let mut row = Vec::with_capacity(entries.len());
            for e in entries {
                let d = match e {
                    Entry::Expr { expr, symbols } => match symbols.iter().position(|&s| s == sym) {
                        None => Entry::Const(0.0),
                        Some(var) => {
                            // An operator without a derivative rule (abs, …): the model then
                            // has no symbolic derivatives and fits use difference gradients.
                            let Ok(dexpr) = (**expr).clone().partial(var) else {
                                return Ok(None);
                            };
                            let dsyms: Option<Vec<usize>> = dexpr
                                .var_names()
                                .iter()
                                .map(|n| self.symbols.index(n))
                                .collect();
                            match dsyms {
                                // A derivative of the constants alone (∂(θ kt/(N Im))/∂θ, or a
                                // number): a constant entry, evaluated once.
                                Some(dsyms) => match self.constants_only(&dexpr) {
                                    Some(v) => Entry::Const(v),
                                    None => Entry::Expr {
                                        expr: Box::new(dexpr),
                                        symbols: dsyms,
                                    },
                                },
                                None => Entry::Const(f64::NAN),
                            }
                        }
                    },
                    Entry::Const(_) => Entry::Const(0.0),
                };
                row.push(d);
            }
            out.push(row);
        }
        Ok(Some(out))
    }

    /// The value of `expr` when the variables its text uses are all constants of the model.
    /// (exmex keeps every variable of an entry in its derivative's list, used or not: the
    /// variables used are those of the derivative's text parsed again.)
    fn constants_only(&self, expr: &Expr) -> Option<f64> {
        let again = Expr::parse(expr.unparse()).ok()?;
        let vals: Option<Vec<f64>> = again
            .var_names()
            .iter()
            .map(|n| {
                let i = self.symbols.index(n)?;
                (i < self.symbols.n_constants).then(|| self.symbols.values[i])
            })
            .collect();
        again.eval(&vals?).ok()
    }

    fn matrix(
        &self,
        matrix: &'static str,
        v: &Value,
        rows: Option<usize>,
        cols: Option<usize>,
    ) -> Result<EntryMatrix, ModelError> {
        let list = v
            .as_array()
            .ok_or_else(|| self.shape(matrix, "must be a list of rows (a list of lists)".into()))?;
        if let Some(rows) = rows {
            if list.len() != rows {
                return Err(self.shape(matrix, format!("has {} rows, expected {rows}", list.len())));
            }
        }
        let mut ncols = cols;
        let mut entries = vec![];
        let mut depends_on_p = false;
        for (i, row) in list.iter().enumerate() {
            let row = row
                .as_array()
                .ok_or_else(|| self.shape(matrix, format!("row {} is not a list", i + 1)))?;
            let expected = *ncols.get_or_insert(row.len());
            if row.len() != expected {
                return Err(self.shape(
                    matrix,
                    format!(
                        "row {} has {} entries, expected {expected}",
                        i + 1,
                        row.len()
                    ),
                ));
            }
            for (j, e) in row.iter().enumerate() {
                let (entry, dep) = self.entry(matrix, i, j, e)?;
                depends_on_p |= dep;
                entries.push(entry);
            }
        }
        let cols = ncols.unwrap_or(0);
        if list.is_empty() && cols > 0 {
            return Err(self.shape(matrix, "is empty".into()));
        }
        let derivs = self.derivatives(&entries, depends_on_p)?;
        Ok(EntryMatrix {
            rows: list.len(),
            cols,
            entries,
            depends_on_p,
            derivs_ok: derivs.is_some(),
            derivs: derivs.unwrap_or_default(),
        })
    }

    fn vector(&self, matrix: &'static str, v: &Value, n: usize) -> Result<EntryMatrix, ModelError> {
        let list = v
            .as_array()
            .ok_or_else(|| self.shape(matrix, "must be a list of entries".into()))?;
        if list.len() != n {
            return Err(self.shape(matrix, format!("has {} entries, expected {n}", list.len())));
        }
        let mut entries = vec![];
        let mut depends_on_p = false;
        for (i, e) in list.iter().enumerate() {
            let (entry, dep) = self.entry(matrix, i, 0, e)?;
            depends_on_p |= dep;
            entries.push(entry);
        }
        Ok(EntryMatrix {
            rows: n,
            cols: 1,
            entries,
            depends_on_p,
            derivs_ok: true,
            derivs: vec![],
        })
    }

    fn eval(&self, em: &EntryMatrix, vals: &[f64]) -> DMatrix<f64> {
        eval_matrix(em, vals)
    }

    fn check_finite(
        &self,
        matrix: &'static str,
        em: &EntryMatrix,
        vals: &[f64],
    ) -> Result<(), ModelError> {
        for i in 0..em.rows {
            for j in 0..em.cols {
                let e = &em.entries[i * em.cols + j];
                let x = eval_entry(e, vals);
                if !x.is_finite() {
                    let text = match e {
                        Entry::Const(v) => v.to_string(),
                        Entry::Expr { expr, .. } => expr.unparse().to_string(),
                    };
                    return Err(self.entry_err(
                        matrix,
                        i,
                        j,
                        text,
                        format!("evaluates to {x} at the initial parameter values"),
                    ));
                }
            }
        }
        Ok(())
    }

    fn check_symmetric(&self, matrix: &'static str, m: &DMatrix<f64>) -> Result<(), ModelError> {
        let scale = m.amax().max(f64::MIN_POSITIVE);
        for i in 0..m.nrows() {
            for j in 0..i {
                if (m[(i, j)] - m[(j, i)]).abs() > 1e-12 * scale {
                    return Err(self.shape(
                        matrix,
                        format!(
                            "a covariance must be symmetric: entry ({},{}) = {} but ({},{}) = {}",
                            i + 1,
                            j + 1,
                            m[(i, j)],
                            j + 1,
                            i + 1,
                            m[(j, i)]
                        ),
                    ));
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::testdata::ROBOT;

    fn load(text: &str) -> Result<Model, ModelError> {
        Model::from_json(text, "test.json")
    }

    fn robot_with(field: &str, value: &str) -> String {
        let mut v: Value = serde_json::from_str(ROBOT).unwrap();
        v[field] = serde_json::from_str(value).unwrap();
        v.to_string()
    }

    #[test]
    fn robot_joint_matches_spec() {
        let m = load(ROBOT).unwrap();
        assert_eq!((m.n(), m.m(), m.r(), m.q(), m.n_params()), (4, 1, 2, 2, 2));
        assert_eq!(m.parameter_names(), vec!["theta", "sigma"]);
        let s = m.matrices(&[1.5, 10.0]);
        let (n, im, ison, kt, beta, c) = (260.6, 0.0011, 400.0, 0.6, 0.4, 130000.0);
        let k1 = c / (n * n * im);
        assert!((s.a[(1, 2)] - k1).abs() < 1e-12 * k1);
        assert!((s.a[(3, 2)] + (k1 + c / ison)).abs() < 1e-12 * k1);
        assert_eq!(s.a[(3, 1)], -beta / ison);
        assert!((s.b[(1, 0)] - 1.5 * kt / (n * im)).abs() < 1e-12);
        assert!((s.b[(3, 0)] + 1.5 * kt / (n * im)).abs() < 1e-12);
        assert!((s.g[(1, 0)] - 0.01).abs() < 1e-15 && (s.g[(3, 1)] - 0.01).abs() < 1e-15);
        assert_eq!(s.c[(1, 1)], n);
        assert_eq!(s.r[(0, 0)], 1e-6);
        assert_eq!(m.x0[0], 0.01);
        assert_eq!(m.p0[(2, 2)], 1e-4);
        let dep = m.dependence();
        assert!(!dep.a && dep.b && dep.g && !dep.output);
    }

    #[test]
    fn symbolic_derivatives_match_finite_differences() {
        let m = load(ROBOT).unwrap();
        let p = [1.3, 2.5];
        for i in 0..2 {
            let d = m.derivatives(&p, i);
            let h = 1e-6;
            let (mut lo, mut hi) = (p, p);
            lo[i] -= h;
            hi[i] += h;
            let (a, b) = (m.matrices(&lo), m.matrices(&hi));
            for (name, got, fd) in [
                ("A", &d.a, (&b.a - &a.a) / (2.0 * h)),
                ("B", &d.b, (&b.b - &a.b) / (2.0 * h)),
                ("G", &d.g, (&b.g - &a.g) / (2.0 * h)),
                ("R", &d.r, (&b.r - &a.r) / (2.0 * h)),
            ] {
                assert!(
                    (got - &fd).amax() <= 1e-6 * fd.amax().max(1e-12),
                    "d{name}/dp{i}: {got} vs {fd}"
                );
            }
        }
        assert!(m.has_derivatives());
        assert_eq!(m.derivatives(&p, 1).b.amax(), 0.0);
        assert!((m.derivatives(&p, 1).g[(1, 0)] - 0.001).abs() < 1e-15);
    }

    #[test]
    fn domain_transforms_round_trip() {
        for d in [
            Domain::Real,
            Domain::Positive,
            Domain::Above(-2.0),
            Domain::Below(3.0),
            Domain::Interval(0.0, 10.0),
        ] {
            for p in [0.3, 1.0, 2.5] {
                let z = d.to_unconstrained(p);
                assert!((d.from_unconstrained(z) - p).abs() < 1e-12, "{d:?} {p}");
                let h = 1e-6;
                let fd = (d.from_unconstrained(z + h) - d.from_unconstrained(z - h)) / (2.0 * h);
                assert!((fd - d.dp_dz(z)).abs() < 1e-7 * fd.abs().max(1.0), "{d:?}");
            }
        }
    }

    #[test]
    fn bad_json_names_file_and_position() {
        let e = load("{\"name\": ").unwrap_err();
        assert!(matches!(e, ModelError::Json { .. }));
        let msg = e.to_string();
        assert!(
            msg.starts_with("test.json: ") && msg.contains("line 1"),
            "{msg}"
        );
    }

    #[test]
    fn missing_field_is_named() {
        let mut v: Value = serde_json::from_str(ROBOT).unwrap();
        v.as_object_mut().unwrap().remove("C");
        let msg = load(&v.to_string()).unwrap_err().to_string();
        assert!(
            msg.contains("test.json") && msg.contains("missing field `C`"),
            "{msg}"
        );
    }

    #[test]
    fn unknown_symbol_names_matrix_and_entry() {
        let text = robot_with(
            "B",
            r#"[[0], ["thetta*kt/(N*Im)"], [0], ["-theta*kt/(N*Im)"]]"#,
        );
        let e = load(&text).unwrap_err();
        let msg = e.to_string();
        assert!(
            matches!(
                e,
                ModelError::Entry {
                    matrix: "B",
                    row: 2,
                    col: 1,
                    ..
                }
            ),
            "{msg}"
        );
        assert!(msg.contains("unknown symbol \"thetta\""), "{msg}");
    }

    #[test]
    fn unparsable_expression_is_rejected() {
        let text = robot_with("R", r#"[["1e-6*(", 0], [0, "1e-6"]]"#);
        let e = load(&text).unwrap_err();
        assert!(
            matches!(
                e,
                ModelError::Entry {
                    matrix: "R",
                    row: 1,
                    col: 1,
                    ..
                }
            ),
            "{e}"
        );
    }

    #[test]
    fn wrong_dimensions_are_named() {
        let text = robot_with("C", "[[1, 0, 1], [0, 260.6, 0, 0]]");
        let e = load(&text).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, ModelError::Shape { matrix: "C", .. }), "{msg}");
        assert!(msg.contains("row 1 has 3 entries, expected 4"), "{msg}");
        let text = robot_with("x0", "[0.01, 0, 0]");
        let e = load(&text).unwrap_err();
        assert!(matches!(e, ModelError::Shape { matrix: "x0", .. }), "{e}");
    }

    #[test]
    fn non_finite_entry_at_initial_point_is_rejected() {
        let text = robot_with(
            "G",
            r#"[[0, 0], ["a*sigma/(theta-0.3)", 0], [0, 0], [0, "a*sigma"]]"#,
        );
        let e = load(&text).unwrap_err();
        let msg = e.to_string();
        assert!(
            matches!(
                e,
                ModelError::Entry {
                    matrix: "G",
                    row: 2,
                    col: 1,
                    ..
                }
            ),
            "{msg}"
        );
        assert!(msg.contains("at the initial parameter values"), "{msg}");
    }

    #[test]
    fn domain_excluding_initial_value_is_rejected() {
        let mut v: Value = serde_json::from_str(ROBOT).unwrap();
        v["parameters"]["theta"]["min"] = serde_json::json!(0.5);
        let e = load(&v.to_string()).unwrap_err();
        let msg = e.to_string();
        assert!(
            matches!(e, ModelError::Parameter { ref name, .. } if name == "theta"),
            "{msg}"
        );
        assert!(
            msg.contains("initial value 0.3 is outside its domain (0.5, 10)"),
            "{msg}"
        );
        let mut v: Value = serde_json::from_str(ROBOT).unwrap();
        v["parameters"]["sigma"]["initial"] = serde_json::json!(-1.0);
        assert!(load(&v.to_string())
            .unwrap_err()
            .to_string()
            .contains("\"sigma\""));
    }

    #[test]
    fn reserved_and_duplicate_names_are_rejected() {
        let mut v: Value = serde_json::from_str(ROBOT).unwrap();
        v["constants"]["E"] = serde_json::json!(1.0);
        assert!(load(&v.to_string())
            .unwrap_err()
            .to_string()
            .contains("reserved"));
        let text = robot_with("outputs", r#"["encoder", "eps"]"#);
        assert!(load(&text).unwrap_err().to_string().contains("used twice"));
    }

    #[test]
    fn model_without_inputs_may_omit_b_and_d() {
        let text = r#"{"name": "ou", "states": ["x"], "inputs": [], "outputs": ["y"],
            "parameters": {"k": {"nominal": 1, "initial": 0.5, "positive": true}},
            "A": [["-k"]], "G": [[1]], "C": [[1]], "R": [[0.01]], "x0": [0], "P0": [[1]]}"#;
        let m = load(text).unwrap();
        assert_eq!((m.m(), m.matrices(&[2.0]).a[(0, 0)]), (0, -2.0));
        assert_eq!(m.matrices(&[2.0]).b.shape(), (1, 0));
        assert!(m.dependence().a);
    }

    #[test]
    fn scientific_notation_and_functions_evaluate() {
        let text = r#"{"name": "f", "states": ["x"], "outputs": ["y"],
            "constants": {"w": 4},
            "parameters": {"k": {"nominal": 1, "initial": 1}},
            "A": [["-sqrt(w)*exp(0)*abs(-k) + ln(1) + sin(0) + cos(0) - 1"]], "G": [["2.5e-1"]],
            "C": [[1]], "R": [["1E-6"]], "x0": [0], "P0": [[1]]}"#;
        let m = load(text).unwrap();
        assert!(!m.has_derivatives(), "abs has no derivative rule");
        let s = m.matrices(&[3.0]);
        assert!((s.a[(0, 0)] + 6.0).abs() < 1e-15, "{}", s.a);
        assert_eq!(s.g[(0, 0)], 0.25);
        assert_eq!(s.r[(0, 0)], 1e-6);
    }

    #[test]
    fn expressions_of_constants_alone_are_evaluated_at_load() {
        let m = load(ROBOT).unwrap();
        let (n, im, kt) = (260.6_f64, 0.0011, 0.6);
        // A[2][3] = "c/(N^2*Im)" names no parameter: a constant entry with its value.
        match &m.a.entries[6] {
            Entry::Const(v) => assert!((v / (130000.0 / (n * n * im)) - 1.0).abs() < 1e-15),
            other => panic!("A[2][3] is {other:?}"),
        }
        // B[2] = "theta*kt/(N*Im)" depends on θ; its derivative kt/(N Im) is a constant.
        assert!(matches!(m.b.entries[1], Entry::Expr { .. }));
        match &m.b.derivs[0][1] {
            Entry::Const(v) => assert!((v / (kt / (n * im)) - 1.0).abs() < 1e-15),
            other => panic!("dB[2]/dθ is {other:?}"),
        }
        let d = m.derivatives(&[1.0, 1.0], 0).b;
        assert!((d[(1, 0)] / (kt / (n * im)) - 1.0).abs() < 1e-15);
        // The matrices at a point are unchanged by folding: B at θ = 2 is twice B at θ = 1.
        let b1 = m.matrices(&[1.0, 1.0]).b;
        let b2 = m.matrices(&[2.0, 1.0]).b;
        assert!((b2[(1, 0)] - 2.0 * b1[(1, 0)]).abs() < 1e-12 * b1[(1, 0)].abs());
    }
}
