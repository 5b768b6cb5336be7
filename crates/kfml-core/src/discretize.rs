//! Exact discretisation of the continuous-time model over a sampling interval dt (SPEC §3).
//!
//! Φ = e^{A dt}, Γ = ∫₀^dt e^{As} ds · B and the first-order-hold
//! Λ = ∫₀^dt e^{A(dt−s)} B (s/dt) ds all come from one exponential of the 3-block matrix
//! [[A, B, 0], [0, 0, I/dt], [0, 0, 0]]·dt (its top row of blocks is [Φ, Γ, Λ]);
//! Qd = ∫₀^dt e^{As} G Gᵀ e^{Aᵀs} ds from Van Loan's exponential of [[−A, GGᵀ], [0, Aᵀ]]·dt.
//! The input is held constant over the step (zero-order hold: x_k = Φ x_{k−1} + Γ u_{k−1}), or
//! moves linearly from u_{k−1} to u_k (first-order hold: x_k = Φ x_{k−1} + Γ u_{k−1} +
//! Λ (u_k − u_{k−1})).
//!
//! [`Discretizer`] caches, per distinct dt, everything that does not depend on the parameters:
//! when A is parameter-free, Φ, Ψ = ∫₀^dt e^{As} ds and the Van Loan images of a basis of the
//! symmetric matrices are computed once, and a candidate p costs only Γ = Ψ B(p) and
//! Qd = Σ Qc(p)ᵢⱼ Kᵢⱼ — no matrix exponential in the optimiser's loop.

use nalgebra::DMatrix;

use crate::model::SystemMatrices;

/// Resolution of sampling intervals: intervals that differ by less are the same interval.
///
/// Timestamps read from text differ from their nominal grid by a few ulps; quantising dt to a
/// nanosecond keeps the cache at one entry for a regular stream.
pub const DT_RESOLUTION: f64 = 1e-9;

/// The cache key of a sampling interval.
pub fn dt_key(dt: f64) -> i64 {
    (dt / DT_RESOLUTION).round() as i64
}

/// The sampling interval a cache key stands for.
pub fn dt_of_key(key: i64) -> f64 {
    // Divide by the exact 1e9 so that a key of 10⁸ is the double nearest 0.1.
    key as f64 / 1e9
}

/// The discrete-time model over one interval: x⁺ = Φ x + Γ u + w, w ~ N(0, Qd).
#[derive(Debug, Clone, PartialEq)]
pub struct Discrete {
    /// State transition Φ = e^{A dt}, n×n.
    pub phi: DMatrix<f64>,
    /// Input matrix Γ = ∫₀^dt e^{As} ds B, n×m (zero-order hold).
    pub gamma: DMatrix<f64>,
    /// Process-noise covariance Qd, n×n, symmetric.
    pub qd: DMatrix<f64>,
    /// First-order-hold input matrix Λ = ∫₀^dt e^{A(dt−s)} B (s/dt) ds, n×m.
    pub lambda: DMatrix<f64>,
}

/// How the input moves between two samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Hold {
    /// Zero-order hold (the paper): u_{k−1} holds until t_k.
    #[default]
    Zoh,
    /// First-order hold: u moves linearly from u_{k−1} to u_k.
    Foh,
}

impl std::str::FromStr for Hold {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "zoh" => Ok(Hold::Zoh),
            "foh" => Ok(Hold::Foh),
            _ => Err(format!("unknown input hold {s:?} (expected zoh or foh)")),
        }
    }
}

impl std::fmt::Display for Hold {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Hold::Zoh => "zoh",
            Hold::Foh => "foh",
        })
    }
}

impl Discrete {
    /// An all-zero value of the right shape, to be filled by [`Discretizer::discretize_into`].
    pub fn zeros(n: usize, m: usize) -> Self {
        Discrete {
            phi: DMatrix::zeros(n, n),
            gamma: DMatrix::zeros(n, m),
            qd: DMatrix::zeros(n, n),
            lambda: DMatrix::zeros(n, m),
        }
    }
}

/// Largest 1-norm of an exponent accepted by [`expm`] (far beyond any physical dt·|λ|).
pub const MAX_EXPONENT_NORM: f64 = 1e15;

/// e^M, or all NaN when M is non-finite or its 1-norm exceeds [`MAX_EXPONENT_NORM`].
///
/// nalgebra's scaling and squaring picks its number of squarings from norms of powers of M up to
/// M⁸: when those overflow (an entry ≳ 1e38, e.g. an optimiser's line search stepping to a huge
/// p = e^z in a model whose A depends on p) the count becomes 2⁶⁴, a hang. NaN marks the
/// candidate infeasible for the callers instead.
fn expm(m: &DMatrix<f64>) -> DMatrix<f64> {
    let norm = m.column_iter().map(|c| c.abs().sum()).fold(0.0, f64::max);
    if norm.is_finite() && norm <= MAX_EXPONENT_NORM {
        m.exp()
    } else {
        DMatrix::from_element(m.nrows(), m.ncols(), f64::NAN)
    }
}

/// Φ, Γ and the first-order-hold Λ from one exponential of [[A, B, 0], [0, 0, I/dt], [0, 0, 0]]·dt.
pub fn phi_gamma_lambda(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    dt: f64,
) -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
    let n = a.nrows();
    let m = b.ncols();
    let mut aug = DMatrix::zeros(n + 2 * m, n + 2 * m);
    aug.view_mut((0, 0), (n, n)).copy_from(&(a * dt));
    aug.view_mut((0, n), (n, m)).copy_from(&(b * dt));
    aug.view_mut((n, n + m), (m, m)).fill_with_identity();
    let e = expm(&aug);
    (
        e.view((0, 0), (n, n)).into_owned(),
        e.view((0, n), (n, m)).into_owned(),
        e.view((0, n + m), (n, m)).into_owned(),
    )
}

/// Qd = ∫₀^dt e^{As} Qc e^{Aᵀs} ds by Van Loan's method, symmetrised.
pub fn van_loan(a: &DMatrix<f64>, qc: &DMatrix<f64>, dt: f64) -> DMatrix<f64> {
    let n = a.nrows();
    let mut f = DMatrix::zeros(2 * n, 2 * n);
    f.view_mut((0, 0), (n, n)).copy_from(&(-a * dt));
    f.view_mut((0, n), (n, n)).copy_from(&(qc * dt));
    f.view_mut((n, n), (n, n)).copy_from(&(a.transpose() * dt));
    let e = expm(&f);
    let f12 = e.view((0, n), (n, n));
    let f22 = e.view((n, n), (n, n));
    let qd = f22.transpose() * f12;
    (&qd + qd.transpose()) * 0.5
}

/// The exact discretisation at one parameter point, without any cache (the reference path).
pub fn discretize(sys: &SystemMatrices, dt: f64) -> Discrete {
    let (phi, gamma, lambda) = phi_gamma_lambda(&sys.a, &sys.b, dt);
    Discrete {
        lambda,
        phi,
        gamma,
        qd: van_loan(&sys.a, &sys.qc(), dt),
    }
}

/// What is cached for one dt when A does not depend on the parameters.
#[derive(Debug, Clone)]
struct ConstantA {
    phi: DMatrix<f64>,
    /// Ψ = ∫₀^dt e^{As} ds, so that Γ = Ψ B.
    psi: DMatrix<f64>,
    /// Ψ₂ = ∫₀^dt e^{A(dt−s)} (s/dt) ds, so that Λ = Ψ₂ B.
    psi2: DMatrix<f64>,
    /// Van Loan image of each basis matrix of the symmetric n×n matrices, in (i ≤ j) order:
    /// Eᵢᵢ on the diagonal, Eᵢⱼ + Eⱼᵢ off it.
    qd_basis: Vec<DMatrix<f64>>,
}

#[derive(Debug, Clone)]
struct CacheEntry {
    key: i64,
    constant_a: Option<ConstantA>,
}

/// Discretises a model's matrices over intervals dt, caching the parameter-free work per dt.
#[derive(Debug, Clone)]
pub struct Discretizer {
    constant_a: bool,
    cache: Vec<CacheEntry>,
    capacity: usize,
}

impl Discretizer {
    /// A discretiser for a model whose A is (`constant_a`) or is not parameter-free.
    pub fn new(constant_a: bool) -> Self {
        Discretizer {
            constant_a,
            cache: Vec::new(),
            capacity: 16,
        }
    }

    /// Number of distinct sampling intervals currently cached.
    pub fn cached_intervals(&self) -> usize {
        self.cache.len()
    }

    fn entry(&mut self, a: &DMatrix<f64>, key: i64) -> &CacheEntry {
        if let Some(i) = self.cache.iter().position(|e| e.key == key) {
            return &self.cache[i];
        }
        if self.cache.len() >= self.capacity {
            // Irregular streams: intervals enter in time order and a window slides forward, so
            // the oldest interval is the one that left the window. Regular streams use one entry.
            self.cache.remove(0);
        }
        let dt = dt_of_key(key);
        let constant_a = self.constant_a.then(|| {
            let n = a.nrows();
            let (phi, psi, psi2) = phi_gamma_lambda(a, &DMatrix::identity(n, n), dt);
            let mut qd_basis = Vec::with_capacity(n * (n + 1) / 2);
            for i in 0..n {
                for j in i..n {
                    let mut e = DMatrix::zeros(n, n);
                    e[(i, j)] = 1.0;
                    e[(j, i)] = 1.0;
                    qd_basis.push(van_loan(a, &e, dt));
                }
            }
            ConstantA {
                phi,
                psi,
                psi2,
                qd_basis,
            }
        });
        self.cache.push(CacheEntry { key, constant_a });
        self.cache.last().expect("just pushed")
    }

    /// Writes Φ, Γ, Qd of `sys` over the interval with cache key `key` into `out`.
    pub fn discretize_into(&mut self, sys: &SystemMatrices, key: i64, out: &mut Discrete) {
        let entry = self.entry(&sys.a, key);
        match &entry.constant_a {
            Some(c) => {
                out.phi.copy_from(&c.phi);
                c.psi.mul_to(&sys.b, &mut out.gamma);
                c.psi2.mul_to(&sys.b, &mut out.lambda);
                let n = sys.a.nrows();
                // Qc = G Gᵀ, accumulated entry by entry against the cached basis.
                out.qd.fill(0.0);
                let mut k = 0;
                for i in 0..n {
                    for j in i..n {
                        let qc_ij = sys.g.row(i).dot(&sys.g.row(j));
                        if qc_ij != 0.0 {
                            out.qd.zip_apply(&c.qd_basis[k], |o, b| *o += qc_ij * b);
                        }
                        k += 1;
                    }
                }
            }
            None => {
                let d = discretize(sys, dt_of_key(key));
                *out = d;
            }
        }
    }

    /// Writes ∂Φ, ∂Γ, ∂Qd by one parameter into `out`, from the model's matrices `sys` and
    /// their derivatives `dsys` by that parameter. Exact, and only for a parameter-free A:
    /// then ∂Φ = 0, ∂Γ = Ψ ∂B and ∂Qd is the cached Van Loan map applied to
    /// ∂Qc = ∂G Gᵀ + G ∂Gᵀ.
    pub fn derivative_into(
        &mut self,
        sys: &SystemMatrices,
        dsys: &SystemMatrices,
        key: i64,
        out: &mut Discrete,
    ) {
        assert!(self.constant_a, "derivative_into needs a parameter-free A");
        let entry = self.entry(&sys.a, key);
        let c = entry.constant_a.as_ref().expect("constant-A cache entry");
        out.phi.fill(0.0);
        c.psi.mul_to(&dsys.b, &mut out.gamma);
        c.psi2.mul_to(&dsys.b, &mut out.lambda);
        out.qd.fill(0.0);
        let n = sys.a.nrows();
        let mut k = 0;
        for i in 0..n {
            for j in i..n {
                let dqc_ij = dsys.g.row(i).dot(&sys.g.row(j)) + sys.g.row(i).dot(&dsys.g.row(j));
                if dqc_ij != 0.0 {
                    out.qd.zip_apply(&c.qd_basis[k], |o, b| *o += dqc_ij * b);
                }
                k += 1;
            }
        }
    }

    /// Φ, Γ, Qd of `sys` over `dt` (quantised to [`DT_RESOLUTION`]).
    pub fn discretize(&mut self, sys: &SystemMatrices, dt: f64) -> Discrete {
        let mut out = Discrete::zeros(sys.a.nrows(), sys.b.ncols());
        self.discretize_into(sys, dt_key(dt), &mut out);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_a_gives_nan_not_a_hang() {
        let a = DMatrix::from_row_slice(2, 2, &[-1.0, 0.0, 0.0, f64::NEG_INFINITY]);
        let b = DMatrix::from_element(2, 1, 1.0);
        let (phi, gamma, _) = phi_gamma_lambda(&a, &b, 0.1);
        assert!(phi.iter().all(|v| v.is_nan()) && gamma.iter().all(|v| v.is_nan()));
        let qd = van_loan(&a, &DMatrix::identity(2, 2), 0.1);
        assert!(qd.iter().all(|v| v.is_nan()));
        // Finite but huge: A⁸'s norm overflows inside the exponential's step count.
        let a = DMatrix::from_row_slice(2, 2, &[-1.0, 0.0, 0.0, -1e200]);
        let (phi, _, _) = phi_gamma_lambda(&a, &b, 0.1);
        assert!(phi.iter().all(|v| v.is_nan()));
    }
    use crate::model::Model;
    use crate::testdata::json_matrix;

    fn rel_err(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
        (a - b).amax() / b.amax().max(f64::MIN_POSITIVE)
    }

    fn scalar(a: f64, b: f64, g: f64) -> SystemMatrices {
        SystemMatrices {
            a: DMatrix::from_element(1, 1, a),
            b: DMatrix::from_element(1, 1, b),
            g: DMatrix::from_element(1, 1, g),
            c: DMatrix::from_element(1, 1, 1.0),
            d: DMatrix::zeros(1, 1),
            r: DMatrix::from_element(1, 1, 1.0),
        }
    }

    #[test]
    fn ornstein_uhlenbeck_closed_form() {
        // dx = (−λx + b u) dt + g dW: Φ = e^{−λdt}, Γ = b(1−e^{−λdt})/λ, Qd = g²(1−e^{−2λdt})/(2λ).
        let (lam, b, g) = (2.5, 0.7, 0.3);
        for dt in [1e-3, 0.1, 1.0, 3.0] {
            let d = discretize(&scalar(-lam, b, g), dt);
            let phi = (-lam * dt).exp();
            let gamma = b * (1.0 - phi) / lam;
            let qd = g * g * (1.0 - (-2.0 * lam * dt).exp()) / (2.0 * lam);
            assert!((d.phi[(0, 0)] - phi).abs() <= 1e-12 * phi, "dt {dt}");
            assert!((d.gamma[(0, 0)] - gamma).abs() <= 1e-12 * gamma, "dt {dt}");
            assert!((d.qd[(0, 0)] - qd).abs() <= 1e-12 * qd, "dt {dt}");
            let mut cached = Discretizer::new(true);
            let c = cached.discretize(&scalar(-lam, b, g), dt);
            assert!((c.qd[(0, 0)] - qd).abs() <= 1e-12 * qd);
        }
    }

    #[test]
    fn first_order_hold_closed_forms() {
        // A ramp into an integrator (ẋ = u): x(dt) = x0 + dt (u0 + u1)/2, so Λ = dt/2.
        for dt in [0.1, 1.0, 2.5] {
            let sys = scalar(0.0, 1.0, 0.0);
            for d in [
                discretize(&sys, dt),
                Discretizer::new(true).discretize(&sys, dt),
            ] {
                assert!((d.gamma[(0, 0)] - dt).abs() < 1e-12 * dt);
                assert!(
                    (d.lambda[(0, 0)] - dt / 2.0).abs() < 1e-12 * dt,
                    "dt {dt}: {}",
                    d.lambda
                );
            }
        }
        // ẋ = −a x + b u with u linear over the step: Λ = b/a − b (1 − e^{−a dt}) / (a² dt).
        let (a, b) = (3.0f64, 0.8);
        for dt in [1e-3f64, 0.1, 1.0] {
            // (b/a)(x − 1 + e^{−x})/x with x = a dt, summed as a series to avoid cancellation.
            let x = a * dt;
            let (mut term, mut sum) = (1.0f64, 0.0f64);
            for k in 1..40 {
                term *= -x / k as f64;
                if k >= 2 {
                    sum += term;
                }
            }
            let want = b / a * sum / x;
            for d in [
                discretize(&scalar(-a, b, 0.2), dt),
                Discretizer::new(true).discretize(&scalar(-a, b, 0.2), dt),
            ] {
                assert!(
                    (d.lambda[(0, 0)] - want).abs() <= 1e-12 * want,
                    "dt {dt}: {} vs {want}",
                    d.lambda
                );
            }
        }
    }

    #[test]
    fn double_integrator_closed_form() {
        // ẍ = u + g ẇ: Φ = [[1, dt], [0, 1]], Γ = [dt²/2, dt], Qd = g²[[dt³/3, dt²/2], [dt²/2, dt]].
        let g = 0.4;
        let sys = SystemMatrices {
            a: DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 0.0, 0.0]),
            b: DMatrix::from_row_slice(2, 1, &[0.0, 1.0]),
            g: DMatrix::from_row_slice(2, 1, &[0.0, g]),
            c: DMatrix::from_row_slice(1, 2, &[1.0, 0.0]),
            d: DMatrix::zeros(1, 1),
            r: DMatrix::identity(1, 1),
        };
        for dt in [0.01f64, 0.1, 2.0] {
            let phi = DMatrix::from_row_slice(2, 2, &[1.0, dt, 0.0, 1.0]);
            let gamma = DMatrix::from_row_slice(2, 1, &[dt * dt / 2.0, dt]);
            let qd = DMatrix::from_row_slice(
                2,
                2,
                &[dt.powi(3) / 3.0, dt * dt / 2.0, dt * dt / 2.0, dt],
            ) * (g * g);
            for d in [
                discretize(&sys, dt),
                Discretizer::new(true).discretize(&sys, dt),
            ] {
                assert!(rel_err(&d.phi, &phi) <= 1e-12, "dt {dt}");
                assert!(rel_err(&d.gamma, &gamma) <= 1e-12, "dt {dt}");
                assert!(rel_err(&d.qd, &qd) <= 1e-12, "dt {dt}: {} vs {}", d.qd, qd);
            }
        }
    }

    #[test]
    fn robot_joint_matches_reference_values() {
        let model = Model::from_json(crate::testdata::ROBOT, "robot-joint.json").unwrap();
        let refs: serde_json::Value =
            serde_json::from_str(include_str!("../../../tests/data/reference_values.json"))
                .unwrap();
        let mut cached = Discretizer::new(true);
        let entries = refs["discretization"].as_array().unwrap();
        assert_eq!(entries.len(), 4);
        for e in entries {
            let dt = e["dt"].as_f64().unwrap();
            let p = [e["theta"].as_f64().unwrap(), e["sigma"].as_f64().unwrap()];
            let sys = model.matrices(&p);
            let phi = json_matrix(&e["Phi"]);
            let gamma = json_matrix(&e["Gamma"]).transpose();
            let qd = json_matrix(&e["Qd"]);
            for (what, d) in [
                ("exact", discretize(&sys, dt)),
                ("cached", cached.discretize(&sys, dt)),
            ] {
                assert!(
                    rel_err(&d.phi, &phi) <= 1e-12,
                    "{what} Phi dt {dt}: {}",
                    rel_err(&d.phi, &phi)
                );
                assert!(
                    rel_err(&d.gamma, &gamma) <= 1e-12,
                    "{what} Gamma dt {dt}: {}",
                    rel_err(&d.gamma, &gamma)
                );
                assert!(
                    rel_err(&d.qd, &qd) <= 1e-12,
                    "{what} Qd dt {dt}: {}",
                    rel_err(&d.qd, &qd)
                );
            }
        }
        assert_eq!(cached.cached_intervals(), 2);
    }

    #[test]
    fn cached_equals_exact_for_parameter_dependent_a() {
        let model = Model::from_json(crate::testdata::ROBOT, "robot-joint.json").unwrap();
        let sys = model.matrices(&[1.3, 2.0]);
        let mut general = Discretizer::new(false);
        let mut cached = Discretizer::new(true);
        for dt in [0.1, 0.05, 0.1 + 1e-16, 0.2] {
            let a = general.discretize(&sys, dt);
            let b = cached.discretize(&sys, dt);
            assert!(rel_err(&a.qd, &b.qd) < 1e-12 && rel_err(&a.gamma, &b.gamma) < 1e-12);
        }
        assert_eq!(
            cached.cached_intervals(),
            3,
            "0.1 and 0.1+1e-16 are one interval"
        );
    }
}
