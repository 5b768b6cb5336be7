//! The window fit (paper eq. 6): minimise the window NLL with BFGS (argmin) over unconstrained
//! coordinates z of the parameters, and standard errors from the information at the optimum.
//!
//! The solver is a BFGS on argmin's [`Solver`] trait with argmin's Moré–Thuente line search and
//! the safeguards argmin's own `BFGS` lacks (it divides by yᵀs unconditionally): the update is
//! skipped when the curvature yᵀs is not positive, the inverse Hessian is reset when −H g is not
//! a descent direction, and a failed line search ends the fit with its best point instead of an
//! error.
//!
//! Each parameter is optimised in the transform of its domain (log for positive, logistic for an
//! interval, see [`Domain`]), so every trial point is admissible. The gradient is a central
//! difference in z, or exact (forward sensitivities) where the model allows. The inverse Hessian
//! at the optimum warm-starts the next window's BFGS together with the estimate itself, so a fit
//! on a window that moved by one sample usually takes a handful of iterations. After a long step
//! the inverse Fisher information at the new point replaces the BFGS matrix. The information
//! matrix made for the standard errors at the optimum (the Fisher information of the last
//! sensitivity pass by default, else the difference Hessian) also gives a last scoring (Newton)
//! step from the BFGS point.

use std::cell::{Cell, RefCell};
use std::time::Instant;

use argmin::core::{
    CostFunction, Error as ArgminError, Executor, Gradient, IterState, LineSearch,
    Problem as ArgminProblem, Solver, State, TerminationReason, TerminationStatus, KV,
};
use argmin::solver::linesearch::MoreThuenteLineSearch;
use nalgebra::DMatrix;

use crate::filter::FilterError;
use crate::likelihood::{Span, WindowLikelihood, WindowPrior};
use crate::model::{Domain, Model};

/// Which information matrix at p̂ gives the standard errors, the next window's warm start and
/// the last Newton (or scoring) step of the fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Information {
    /// The expected (Fisher) information, accumulated by the fit's own last sensitivity pass
    /// (no extra filter pass). Models without an exact gradient use the observed information.
    #[default]
    Fisher,
    /// The observed information: the NLL's Hessian by differences of the exact gradient at p̂
    /// (one extra filter pass per parameter).
    Observed,
}

impl std::str::FromStr for Information {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "fisher" => Ok(Information::Fisher),
            "observed" => Ok(Information::Observed),
            _ => Err(format!(
                "unknown information {s:?} (expected fisher or observed)"
            )),
        }
    }
}

impl std::fmt::Display for Information {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Information::Fisher => "fisher",
            Information::Observed => "observed",
        })
    }
}

/// Settings of the optimiser.
#[derive(Debug, Clone, PartialEq)]
pub struct FitOptions {
    /// Maximum BFGS iterations per window.
    pub max_iters: u64,
    /// Convergence: Euclidean norm of the gradient in z below this.
    pub tol_grad: f64,
    /// Relative step of the central differences in z.
    pub fd_step: f64,
    /// The information matrix behind the standard errors and the finishing step.
    pub information: Information,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            max_iters: 100,
            tol_grad: 1e-5,
            fd_step: 1e-5,
            information: Information::default(),
        }
    }
}

/// The outcome of one window fit.
#[derive(Debug, Clone, PartialEq)]
pub struct FitResult {
    /// The estimate p̂ (natural coordinates, parameter order).
    pub p: Vec<f64>,
    /// NLL at p̂.
    pub nll: f64,
    /// BFGS iterations.
    pub iterations: u64,
    /// NLL evaluations (filter passes), including those of gradients and the Hessian.
    pub evaluations: u64,
    /// Whether BFGS met its convergence test (not the iteration cap, not an error).
    pub converged: bool,
    /// Wall time of the fit, microseconds.
    pub micros: u64,
    /// Standard error of each p̂ᵢ, `None` where the Hessian is not positive definite there.
    pub std: Vec<Option<f64>>,
    /// Inverse Hessian in z at p̂, to warm-start the next fit.
    pub inv_hessian_z: Option<Vec<Vec<f64>>>,
    /// Why the fit failed, when it did.
    pub error: Option<FitError>,
}

/// The line search's exit reason when it could not lower the NLL.
const STALLED: &str = "line search made no progress";

/// Why a window fit failed or did not converge; the estimate is then not replaced. Its text is
/// what an estimate's `fit.error` says.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    /// The filter failed at a point the fit had to evaluate (the start, or the optimum for its
    /// standard errors): S not positive definite, or a non-finite value.
    #[error("NLL at p = {p:?}: {source}")]
    Nll {
        /// The parameter point, natural coordinates.
        p: Vec<f64>,
        /// What the filter reported.
        source: FilterError,
    },
    /// The sensitivity pass for the first step's Fisher information did not produce it.
    #[error("the Fisher information was not computed")]
    NoFisher,
    /// argmin's executor returned an error.
    #[error("optimiser failed: {0}")]
    Optimiser(String),
    /// The optimiser ended without a finite estimate.
    #[error("optimiser returned no finite estimate ({0:?})")]
    NoFiniteEstimate(TerminationStatus),
    /// The optimiser ended where the NLL is not finite (every point it tried was infeasible).
    #[error("non-finite NLL at the optimum ({0:?})")]
    NonFiniteOptimum(TerminationStatus),
    /// BFGS reached [`FitOptions::max_iters`] before its convergence test.
    #[error(
        "BFGS stopped without converging: {:?}",
        TerminationStatus::Terminated(TerminationReason::MaxItersReached)
    )]
    IterationCap,
    /// The line search could not lower the NLL while the gradient was still above its noise
    /// level.
    #[error(
        "BFGS stopped without converging: {:?}",
        TerminationStatus::Terminated(TerminationReason::SolverExit(STALLED.into()))
    )]
    Stalled,
    /// BFGS ended for another reason without meeting its convergence test.
    #[error("BFGS stopped without converging: {0:?}")]
    NotConverged(TerminationStatus),
    /// The fit "converged" at the edge of a parameter's domain (z → ±∞; set by the estimator).
    #[error("diverged: {parameter} reached the edge of its domain ({p:?})")]
    Diverged {
        /// The first parameter at its domain's edge.
        parameter: String,
        /// Where the optimiser ended, natural coordinates.
        p: Vec<f64>,
    },
    /// An output is constant over the window (a frozen sensor): not fitted (set by the
    /// estimator).
    #[error("output {output} is constant over the window (frozen sensor): not fitted")]
    FrozenSensor {
        /// The output's name.
        output: String,
    },
}

impl FitError {
    /// The failure of a BFGS run that ended with `status` other than converged.
    fn not_converged(status: TerminationStatus) -> FitError {
        match &status {
            TerminationStatus::Terminated(TerminationReason::MaxItersReached) => {
                FitError::IterationCap
            }
            TerminationStatus::Terminated(TerminationReason::SolverExit(why)) if why == STALLED => {
                FitError::Stalled
            }
            _ => FitError::NotConverged(status),
        }
    }
}

/// One exact evaluation at z: the NLL, its z-gradient and, when it was asked for, the Fisher
/// information in z.
struct Evaluation {
    z: Vec<f64>,
    nll: f64,
    grad: Vec<f64>,
    fisher: Option<DMatrix<f64>>,
}

/// The fit problem handed to argmin: NLL over z. All references, so the line search can work
/// on a copy and the solver keeps the original if it fails.
#[derive(Clone, Copy)]
struct Problem<'a> {
    model: &'a Model,
    lik: &'a RefCell<&'a mut WindowLikelihood>,
    prior: &'a WindowPrior,
    span: Span<'a>,
    domains: &'a [Domain],
    fd_step: f64,
    evaluations: &'a Cell<u64>,
    /// Whether the likelihood has an exact gradient (forward sensitivities).
    exact: bool,
    /// The last exact evaluation: the line search asks for the cost and then the gradient at
    /// the same point, which one sensitivity pass gives together.
    last: &'a RefCell<Option<Evaluation>>,
    /// Whether exact evaluations also accumulate the Fisher information (set by the solver
    /// around the line search of a long step).
    want_fisher: &'a Cell<bool>,
    /// Whether every exact evaluation accumulates it ([`Information::Fisher`]): the fit then
    /// ends with the information at p̂ from the pass that gave its gradient.
    always_fisher: bool,
}

impl Problem<'_> {
    fn params_of(&self, z: &[f64]) -> Vec<f64> {
        z.iter()
            .zip(self.domains)
            .map(|(&z, d)| d.from_unconstrained(z))
            .collect()
    }

    fn nll_z(&self, z: &[f64]) -> Result<f64, FitError> {
        self.evaluations.set(self.evaluations.get() + 1);
        let p = self.params_of(z);
        let f = self
            .lik
            .borrow_mut()
            .nll(self.model, &p, self.prior, self.span, None);
        f.map_err(|source| FitError::Nll { p, source })
    }

    /// The NLL as the line search sees it: an infeasible point (the filter failed there) is a
    /// large finite cost, so the search backs off instead of aborting.
    fn cost_or_penalty(&self, z: &[f64]) -> f64 {
        let f = if self.exact {
            self.value_grad_z(z).map(|(f, _)| f)
        } else {
            self.nll_z(z)
        };
        f.unwrap_or(INFEASIBLE)
    }

    fn step(&self, z: f64) -> f64 {
        self.fd_step * z.abs().max(1.0)
    }

    /// Whether the next exact evaluation accumulates the Fisher information.
    fn fisher_wanted(&self) -> bool {
        self.always_fisher || self.want_fisher.get()
    }

    /// NLL and its z-gradient in one sensitivity pass (exact models only), cached; with the
    /// Fisher information too while [`Problem::want_fisher`] is set.
    fn value_grad_z(&self, z: &[f64]) -> Result<(f64, Vec<f64>), FitError> {
        if let Some(e) = self.last.borrow().as_ref() {
            if e.z.as_slice() == z && (e.fisher.is_some() || !self.fisher_wanted()) {
                return Ok((e.nll, e.grad.clone()));
            }
        }
        self.evaluations.set(self.evaluations.get() + 1);
        let k = z.len();
        let p = self.params_of(z);
        let mut g = vec![0.0; k];
        let mut info = self.fisher_wanted().then(|| DMatrix::zeros(k, k));
        let f = self.lik.borrow_mut().nll_grad(
            self.model,
            &p,
            self.prior,
            self.span,
            &mut g,
            info.as_mut(),
        );
        let f = f.map_err(|source| FitError::Nll { p, source })?;
        // Chain rule to the unconstrained coordinates: ∂f/∂zᵢ = ∂f/∂pᵢ · dpᵢ/dzᵢ, and
        // F_z = J F_p J with J = diag(dp/dz).
        let jac = |i: usize| self.domains[i].dp_dz(z[i]);
        for (i, gi) in g.iter_mut().enumerate() {
            *gi *= jac(i);
        }
        let fisher = info.map(|f| DMatrix::from_fn(k, k, |i, j| jac(i) * f[(i, j)] * jac(j)));
        *self.last.borrow_mut() = Some(Evaluation {
            z: z.to_vec(),
            nll: f,
            grad: g.clone(),
            fisher,
        });
        Ok((f, g))
    }

    /// The Fisher information in z cached with the last evaluation, if that was at z.
    fn cached_fisher_z(&self, z: &[f64]) -> Option<DMatrix<f64>> {
        let last = self.last.borrow();
        let e = last.as_ref()?;
        (e.z.as_slice() == z).then(|| e.fisher.clone()).flatten()
    }

    fn grad_z(&self, z: &[f64]) -> Result<Vec<f64>, FitError> {
        if self.exact {
            return self.value_grad_z(z).map(|(_, g)| g);
        }
        let mut g = vec![0.0; z.len()];
        let mut zz = z.to_vec();
        for i in 0..z.len() {
            let h = self.step(z[i]);
            zz[i] = z[i] + h;
            let fp = self.nll_z(&zz)?;
            zz[i] = z[i] - h;
            let fm = self.nll_z(&zz)?;
            zz[i] = z[i];
            g[i] = (fp - fm) / (2.0 * h);
        }
        Ok(g)
    }

    /// The window's Fisher information in z, J F J with J = dp/dz (exact models only): an
    /// approximation of the Hessian from one sensitivity pass, to start BFGS on a cold window.
    fn fisher_z(&self, z: &[f64]) -> Result<DMatrix<f64>, FitError> {
        let asked = self.want_fisher.replace(true);
        let pass = self.value_grad_z(z);
        self.want_fisher.set(asked);
        pass?;
        self.cached_fisher_z(z).ok_or(FitError::NoFisher)
    }

    /// Hessian in z by differences (f0 = NLL at z): of the exact gradient where there is one,
    /// else central second differences of the NLL.
    fn hessian_z(&self, z: &[f64], f0: f64) -> Result<DMatrix<f64>, FitError> {
        let k = z.len();
        if self.exact {
            // Forward differences of the exact gradient (k passes; the gradient at z is the
            // optimiser's last evaluation), symmetrised. Their O(h) error, h = 1e-5, is far
            // below what a standard error needs.
            let g0 = self.value_grad_z(z)?.1;
            let mut h = DMatrix::zeros(k, k);
            let mut zz = z.to_vec();
            for j in 0..k {
                let hj = 1e-5 * z[j].abs().max(1.0);
                zz[j] = z[j] + hj;
                let gp = self.value_grad_z(&zz)?.1;
                zz[j] = z[j];
                for i in 0..k {
                    h[(i, j)] = (gp[i] - g0[i]) / hj;
                }
            }
            return Ok((&h + h.transpose()) * 0.5);
        }
        let mut h = DMatrix::zeros(k, k);
        let mut zz = z.to_vec();
        // A larger step than the gradient's: second differences lose twice the digits.
        let hs: Vec<f64> = z.iter().map(|&zi| 1e-4 * zi.abs().max(1.0)).collect();
        for i in 0..k {
            zz[i] = z[i] + hs[i];
            let fp = self.nll_z(&zz)?;
            zz[i] = z[i] - hs[i];
            let fm = self.nll_z(&zz)?;
            zz[i] = z[i];
            h[(i, i)] = (fp - 2.0 * f0 + fm) / (hs[i] * hs[i]);
            for j in 0..i {
                let mut f = [0.0; 4];
                for (n, (si, sj)) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)]
                    .iter()
                    .enumerate()
                {
                    zz[i] = z[i] + si * hs[i];
                    zz[j] = z[j] + sj * hs[j];
                    f[n] = self.nll_z(&zz)?;
                }
                zz[i] = z[i];
                zz[j] = z[j];
                let v = (f[0] - f[1] - f[2] + f[3]) / (4.0 * hs[i] * hs[j]);
                h[(i, j)] = v;
                h[(j, i)] = v;
            }
        }
        Ok(h)
    }
}

/// Cost of a point where the filter fails (S not positive definite, non-finite values).
const INFEASIBLE: f64 = 1e100;

impl CostFunction for Problem<'_> {
    type Param = Vec<f64>;
    type Output = f64;
    fn cost(&self, z: &Self::Param) -> Result<f64, ArgminError> {
        Ok(self.cost_or_penalty(z))
    }
}

impl Gradient for Problem<'_> {
    type Param = Vec<f64>;
    type Gradient = Vec<f64>;
    fn gradient(&self, z: &Self::Param) -> Result<Vec<f64>, ArgminError> {
        // At an infeasible point there is no gradient; zero makes the line search reject it.
        Ok(self.grad_z(z).unwrap_or_else(|_| vec![0.0; z.len()]))
    }
}

/// argmin's iteration state for this solver: parameters, gradient and inverse Hessian as vectors.
type BfgsState = IterState<Vec<f64>, Vec<f64>, (), Vec<Vec<f64>>, (), f64>;

/// The line search: Moré–Thuente (strong Wolfe conditions) from the unit step. A warm-started
/// quasi-Newton step usually meets them at once, so most iterations cost one filter pass
/// (which also yields the gradient for the next one).
type LineSearchKind = MoreThuenteLineSearch<Vec<f64>, Vec<f64>, f64>;

/// Largest change of any unconstrained coordinate in one iteration (a factor e² on a positive
/// parameter): far from the optimum the quasi-Newton step can be absurdly long.
const MAX_STEP_Z: f64 = 2.0;

/// A step longer than this in some z coordinate (10 % on a positive parameter) is a long step:
/// its line search asks for the Fisher information, which then replaces the inverse Hessian.
/// The curvature where such a step lands can differ wholly from where it started (a fault that
/// doubled σ makes θ four times less identifiable), and a BFGS update along one long step
/// learns it only over many small ones.
const LONG_STEP_Z: f64 = 0.1;

/// Curvature condition of the line search of a capped step (strong Wolfe c₂; 0.9 otherwise):
/// a capped step is no quasi-Newton step, so the search goes on to near the minimum along it
/// instead of taking the first point of sufficient decrease (at a fault onset that point
/// overshoots σ̂ by a factor e, and BFGS crept back over ten iterations).
const CAPPED_C2: f64 = 0.1;

/// With an exact gradient, BFGS hands over to the finishing step once its next quasi-Newton step
/// is shorter than this in every z coordinate (and the step just taken was local, at most
/// [`LOCAL_STEP_Z`]). From there the scoring step with the Fisher information (the default)
/// lands within 1.7e-4 standard errors of the Newton-finished optimum (worst window of the
/// sliding runs of cases a and b; 6e-5 with 1e-4 here, 1.4e-2 with 1e-3, where the θ of case b
/// jumps), and the Newton step with the difference Hessian (`information: observed`) within
/// 3e-7 relative. Each tenfold looser threshold saves BFGS about one filter pass in twelve warm
/// fits, spent polishing the stiff coordinate (the joint's θ, curvature ≈ 5·10⁴ in z).
const FINISH_STEP_Z: f64 = 3e-4;

/// The largest previous step after which a short predicted step is trusted (see
/// [`FINISH_STEP_Z`]): the iterates are then in the quadratic regime.
const LOCAL_STEP_Z: f64 = 1e-2;

/// BFGS with curvature safeguards, on argmin's [`Solver`] trait.
#[derive(Clone)]
struct SafeBfgs {
    linesearch: LineSearchKind,
    tol_grad: f64,
    /// Whether the Newton finish follows (exact gradients): stop at [`FINISH_STEP_Z`].
    hand_over: bool,
    /// Longest z change of the last accepted step (∞ before the first).
    last_step: f64,
    /// Set when the line search could not improve the cost: the fit ends there.
    stalled: bool,
    /// Set when the fit has converged: the quasi-Newton step promises less decrease than the
    /// NLL's rounding (no further progress can be verified), or, with `hand_over`, it is
    /// shorter than [`FINISH_STEP_Z`].
    finished: bool,
}

/// Relative size, to 1 + |NLL|, of a predicted decrease too small to verify: the window NLL is
/// a sum of N terms each rounded at ≈ 1e-16 relative.
const NOISE_FLOOR: f64 = 1e-12;

fn mat_vec(h: &[Vec<f64>], g: &[f64]) -> Vec<f64> {
    h.iter()
        .map(|row| row.iter().zip(g).map(|(a, b)| a * b).sum())
        .collect()
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn scaled_identity(k: usize, s: f64) -> Vec<Vec<f64>> {
    (0..k)
        .map(|i| (0..k).map(|j| if i == j { s } else { 0.0 }).collect())
        .collect()
}

impl<'a> Solver<Problem<'a>, BfgsState> for SafeBfgs {
    fn name(&self) -> &str {
        "BFGS (safeguarded)"
    }

    fn init(
        &mut self,
        problem: &mut ArgminProblem<Problem<'a>>,
        state: BfgsState,
    ) -> Result<(BfgsState, Option<KV>), ArgminError> {
        let mut state = state;
        let x = state
            .take_param()
            .ok_or_else(|| ArgminError::msg("no initial parameters"))?;
        let cost = problem.cost(&x)?;
        let grad = problem.gradient(&x)?;
        Ok((state.param(x).cost(cost).gradient(grad), None))
    }

    fn next_iter(
        &mut self,
        problem: &mut ArgminProblem<Problem<'a>>,
        state: BfgsState,
    ) -> Result<(BfgsState, Option<KV>), ArgminError> {
        let mut state = state;
        let x = state
            .take_param()
            .ok_or_else(|| ArgminError::msg("no parameters in state"))?;
        let g = state
            .take_gradient()
            .ok_or_else(|| ArgminError::msg("no gradient in state"))?;
        let mut h = state
            .take_inv_hessian()
            .ok_or_else(|| ArgminError::msg("no inverse Hessian"))?;
        let cost = state.get_cost();
        let k = x.len();
        let gnorm = dot(&g, &g).sqrt();
        let mut d: Vec<f64> = mat_vec(&h, &g).into_iter().map(|v| -v).collect();
        let slope = dot(&g, &d);
        if !(slope < 0.0) || !slope.is_finite() {
            // −H g is no descent direction: restart from steepest descent with a unit first step.
            h = scaled_identity(k, 1.0 / gnorm.max(1e-300));
            d = mat_vec(&h, &g).into_iter().map(|v| -v).collect();
        }
        let longest = d.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
        let capped = longest > MAX_STEP_Z;
        if capped {
            d.iter_mut().for_each(|v| *v *= MAX_STEP_Z / longest);
        }
        let slope = dot(&g, &d);
        // (A small gradient as well: a poor H must not stop the fit early.)
        let at_floor =
            gnorm < 1e3 * self.tol_grad && -0.5 * slope < NOISE_FLOOR * (1.0 + cost.abs());
        let hand_over = self.hand_over && longest < FINISH_STEP_Z && self.last_step <= LOCAL_STEP_Z;
        if at_floor || hand_over {
            self.finished = true;
            return Ok((state.param(x).gradient(g).inv_hessian(h).cost(cost), None));
        }
        let long = longest.min(MAX_STEP_Z) > LONG_STEP_Z;
        let mut linesearch = if capped {
            LineSearchKind::new().with_c(1e-4, CAPPED_C2)?
        } else {
            self.linesearch.clone()
        };
        linesearch.search_direction(d);
        linesearch.initial_step_length(1.0)?;
        let ls_problem = *problem
            .problem
            .as_ref()
            .ok_or_else(|| ArgminError::msg("problem missing"))?;
        ls_problem.want_fisher.set(long && ls_problem.exact);
        let ls = Executor::new(ls_problem, linesearch)
            .configure(|c| c.param(x.clone()).gradient(g.clone()).cost(cost))
            .ctrlc(false)
            .run();
        ls_problem.want_fisher.set(false);
        let Ok(mut ls) = ls else {
            self.stalled = true;
            return Ok((state.param(x).gradient(g).inv_hessian(h).cost(cost), None));
        };
        let x1 = ls.state.take_param().unwrap_or_else(|| x.clone());
        let cost1 = ls.state.get_cost();
        if !(cost1 < cost) {
            self.stalled = true;
            return Ok((state.param(x).gradient(g).inv_hessian(h).cost(cost), None));
        }
        let g1 = problem.gradient(&x1)?;
        let s: Vec<f64> = x1.iter().zip(&x).map(|(a, b)| a - b).collect();
        self.last_step = s.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
        let y: Vec<f64> = g1.iter().zip(&g).map(|(a, b)| a - b).collect();
        let ys = dot(&y, &s);
        let went_far = s.iter().any(|v| v.abs() > LONG_STEP_Z);
        let fresh = went_far
            .then(|| ls_problem.cached_fisher_z(&x1))
            .flatten()
            .and_then(|f| spd_inverse_rows(&f));
        if let Some(inv) = fresh {
            // A long step: the inverse Fisher information where it landed.
            h = inv;
        } else if ys > 1e-12 * dot(&y, &y).sqrt() * dot(&s, &s).sqrt() {
            // H ← (I − ρ s yᵀ) H (I − ρ y sᵀ) + ρ s sᵀ, ρ = 1 / yᵀs.
            let rho = 1.0 / ys;
            let hy = mat_vec(&h, &y);
            let yhy = dot(&y, &hy);
            let mut h1 = h.clone();
            for i in 0..k {
                for j in 0..k {
                    h1[i][j] += -rho * (hy[i] * s[j] + s[i] * hy[j])
                        + (rho * rho * yhy + rho) * s[i] * s[j];
                }
            }
            h = h1;
        }
        Ok((
            state.param(x1).cost(cost1).gradient(g1).inv_hessian(h),
            None,
        ))
    }

    fn terminate(&mut self, state: &BfgsState) -> TerminationStatus {
        let g = state
            .get_gradient()
            .map(|g| dot(g, g).sqrt())
            .unwrap_or(f64::INFINITY);
        if g < self.tol_grad || self.finished {
            self.finished = false;
            return TerminationStatus::Terminated(TerminationReason::SolverConverged);
        }
        if self.stalled {
            self.stalled = false;
            // No further decrease possible: an optimum if the gradient is at its noise level.
            return if g < 1e3 * self.tol_grad {
                TerminationStatus::Terminated(TerminationReason::SolverConverged)
            } else {
                TerminationStatus::Terminated(TerminationReason::SolverExit(STALLED.into()))
            };
        }
        TerminationStatus::NotTerminated
    }
}

/// Second derivative d²p/dz² of a domain's transform, for the Hessian's change of coordinates.
fn d2p_dz2(d: &Domain, z: f64) -> f64 {
    match *d {
        Domain::Real => 0.0,
        Domain::Positive | Domain::Above(_) => z.exp(),
        Domain::Below(_) => -z.exp(),
        Domain::Interval(lo, hi) => {
            let s = 1.0 / (1.0 + (-z).exp());
            (hi - lo) * s * (1.0 - s) * (1.0 - 2.0 * s)
        }
    }
}

/// Longest Newton step the finish takes (in z): a converged BFGS point is far closer than this.
const NEWTON_FINISH_MAX: f64 = 1e-3;

/// The last step from a converged BFGS point with the information matrix computed there for the
/// standard errors anyway, no further filter pass: (z − H⁻¹ g, NLL − ½ gᵀ H⁻¹ g), a Newton step
/// with the difference Hessian or a scoring step with the Fisher information. BFGS stops with its
/// predicted step below [`FINISH_STEP_Z`] (or where the NLL's rounding hides further decrease);
/// this step, made from the exact gradient, lands close enough to the optimum (see
/// [`FINISH_STEP_Z`]) that the estimate depends on the optimiser's path only far below its
/// standard error. `None` when H is not positive definite or the step is longer than
/// [`NEWTON_FINISH_MAX`].
fn newton_finish(z: &[f64], f: f64, hz: &DMatrix<f64>, gz: &[f64]) -> Option<(Vec<f64>, f64)> {
    let step = hz
        .clone()
        .cholesky()?
        .solve(&nalgebra::DVector::from_column_slice(gz));
    if !(step.amax() <= NEWTON_FINISH_MAX) {
        return None;
    }
    let z1 = z.iter().zip(step.iter()).map(|(zi, s)| zi - s).collect();
    Some((z1, f - 0.5 * dot(gz, step.as_slice())))
}

/// Standard errors and the inverse z-information from the information matrix in z at p̂, `hz`.
/// With `gz` (the z-gradient) `hz` is the NLL's Hessian: NLL(z) = f(p(z)) gives H_z = J H_p J +
/// diag(p''(z) ∂f/∂p), so H_p follows from H_z. Without it `hz` is the Fisher information
/// J F_p J, which has no curvature term of the transform. The standard errors are
/// √diag(H_p⁻¹).
fn uncertainty(
    domains: &[Domain],
    z: &[f64],
    hz: &DMatrix<f64>,
    gz: Option<&[f64]>,
) -> (Vec<Option<f64>>, Option<Vec<Vec<f64>>>) {
    let k = z.len();
    let jac: Vec<f64> = domains.iter().zip(z).map(|(d, &z)| d.dp_dz(z)).collect();
    let hp = DMatrix::from_fn(k, k, |i, j| {
        let mut v = hz[(i, j)];
        if let (true, Some(gz)) = (i == j, gz) {
            v -= d2p_dz2(&domains[i], z[i]) * gz[i] / jac[i];
        }
        v / (jac[i] * jac[j])
    });
    let std = match hp.cholesky() {
        Some(ch) => {
            let cov = ch.inverse();
            (0..k)
                .map(|i| Some(cov[(i, i)].sqrt()).filter(|s| s.is_finite()))
                .collect()
        }
        None => vec![None; k],
    };
    (std, spd_inverse_rows(hz))
}

/// The inverse of a symmetric positive definite matrix as rows (the solver's inverse-Hessian
/// form), `None` when it is not positive definite.
fn spd_inverse_rows(m: &DMatrix<f64>) -> Option<Vec<Vec<f64>>> {
    let inv = m.clone().cholesky()?.inverse();
    Some(
        inv.row_iter()
            .map(|r| r.iter().copied().collect())
            .collect(),
    )
}

/// Fits the window: BFGS from `start` (natural coordinates), warm-started with `inv_hessian_z`
/// when given; never panics — a failure is reported in [`FitResult::error`] with `p = start`.
pub fn fit_window(
    model: &Model,
    lik: &mut WindowLikelihood,
    prior: &WindowPrior,
    span: Span<'_>,
    start: &[f64],
    inv_hessian_z: Option<&[Vec<f64>]>,
    opts: &FitOptions,
) -> FitResult {
    let started = Instant::now();
    let domains: Vec<Domain> = model.parameters.iter().map(|p| p.domain).collect();
    let k = domains.len();
    let z0: Vec<f64> = start
        .iter()
        .zip(&domains)
        .map(|(&p, d)| d.to_unconstrained(p))
        .collect();
    let lik = RefCell::new(lik);
    let evaluations = Cell::new(0);
    let last = RefCell::new(None);
    let want_fisher = Cell::new(false);
    let exact = WindowLikelihood::has_exact_gradient(model);
    let problem = Problem {
        model,
        lik: &lik,
        prior,
        span,
        domains: &domains,
        fd_step: opts.fd_step,
        evaluations: &evaluations,
        exact,
        last: &last,
        want_fisher: &want_fisher,
        always_fisher: opts.information == Information::Fisher && exact,
    };
    let fail = |problem: &Problem, error: FitError| FitResult {
        p: start.to_vec(),
        nll: f64::NAN,
        iterations: 0,
        evaluations: problem.evaluations.get(),
        converged: false,
        micros: started.elapsed().as_micros() as u64,
        std: vec![None; k],
        inv_hessian_z: None,
        error: Some(error),
    };

    // Initial inverse Hessian: the previous window's, else the inverse of a difference Hessian
    // at z0 (far from the optimum the observed Hessian, not the Fisher information, keeps the
    // first step in range), else the inverse Fisher information.
    let h0: Vec<Vec<f64>> = match inv_hessian_z {
        Some(h) if h.len() == k => h.to_vec(),
        _ => {
            let f0 = match problem.nll_z(&z0) {
                Ok(f) => f,
                Err(e) => return fail(&problem, e),
            };
            let hz = problem
                .hessian_z(&z0, f0)
                .ok()
                .filter(|h| h.clone().cholesky().is_some());
            let hz = match hz {
                Some(h) => Ok(h),
                None if problem.exact => problem.fisher_z(&z0),
                None => Ok(DMatrix::identity(k, k) * 1e3),
            };
            let hz = match hz {
                Ok(h) => h,
                Err(e) => return fail(&problem, e),
            };
            spd_inverse_rows(&hz).unwrap_or_else(|| scaled_identity(k, 1e-3))
        }
    };

    let solver = SafeBfgs {
        linesearch: LineSearchKind::new(),
        tol_grad: opts.tol_grad,
        hand_over: problem.exact,
        last_step: f64::INFINITY,
        stalled: false,
        finished: false,
    };
    let run = Executor::new(problem, solver)
        .configure(|s| {
            s.param(z0.clone())
                .inv_hessian(h0)
                .max_iters(opts.max_iters)
        })
        .ctrlc(false)
        .run();
    let mut res = match run {
        Ok(r) => r,
        Err(e) => return fail(&problem, FitError::Optimiser(e.to_string())),
    };
    let state = &mut res.state;
    let iterations = state.get_iter();
    let converged = matches!(
        state.get_termination_status(),
        TerminationStatus::Terminated(TerminationReason::SolverConverged)
    );
    let reason = state.get_termination_status().clone();
    let z_hat = state.take_best_param().or_else(|| state.take_param());
    let nll = state.get_best_cost();
    let Some(z_hat) = z_hat.filter(|z| z.iter().all(|v| v.is_finite())) else {
        return fail(&problem, FitError::NoFiniteEstimate(reason));
    };
    if !(nll < INFEASIBLE) {
        return fail(&problem, FitError::NonFiniteOptimum(reason));
    }
    let (mut z_hat, mut nll) = (z_hat, nll);
    // The gradient first: at ẑ it is the optimiser's last evaluation, still cached (after the
    // Hessian's perturbed passes it would cost a pass of its own).
    let gz = problem.grad_z(&z_hat);
    let information = if problem.always_fisher {
        // Cached with the gradient when ẑ was the last evaluation (a pass otherwise).
        problem.fisher_z(&z_hat)
    } else {
        problem.hessian_z(&z_hat, nll)
    };
    let (std, inv_h) = match (gz, information) {
        (Ok(gz), Ok(hz)) => {
            // The Fisher information has no curvature term: no gradient for it.
            let curvature = (!problem.always_fisher).then_some(gz.as_slice());
            let out = uncertainty(&domains, &z_hat, &hz, curvature);
            if converged {
                if let Some((z, f)) = newton_finish(&z_hat, nll, &hz, &gz) {
                    (z_hat, nll) = (z, f);
                }
            }
            out
        }
        _ => (vec![None; k], None),
    };
    let p = problem.params_of(&z_hat);
    let error = (!converged).then(|| FitError::not_converged(reason));
    FitResult {
        p,
        nll,
        iterations,
        evaluations: evaluations.get(),
        converged,
        micros: started.elapsed().as_micros() as u64,
        std,
        inv_hessian_z: inv_h,
        error,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::DataSet;
    use crate::testdata::{case_data, robot};

    /// Fits the first window of case a (N = 30) cold, from the model's prior and initial
    /// guess, and hands the fit with what made it to `check`.
    fn with_first_window_fit(
        check: impl FnOnce(&Model, &mut WindowLikelihood, &WindowPrior, Span<'_>, FitResult),
    ) {
        let model = robot();
        let data = case_data("a");
        let mut lik = WindowLikelihood::new(&model);
        let prior = WindowPrior::initial(&model);
        let span = first_window(&data);
        let fit = fit_window(
            &model,
            &mut lik,
            &prior,
            span,
            &model.initial(),
            None,
            &FitOptions::default(),
        );
        assert!(fit.converged, "{fit:?}");
        check(&model, &mut lik, &prior, span, fit);
    }

    /// The first window of a data set of the robot joint, N = 30, no lead-in.
    fn first_window(data: &DataSet) -> Span<'_> {
        Span {
            t: &data.t[..30],
            u: &data.u[..30],
            y: &data.y[..60],
            nll_from: 0,
        }
    }

    #[test]
    fn fits_the_first_window_of_case_a_near_the_peer() {
        with_first_window_fit(|model, lik, prior, span, fit| {
            // The peer's row M = 29 (results/case_a_seed1.csv).
            let peer = [1.0119944030106494, 0.994_540_491_735_308_2];
            assert!((fit.p[0] / peer[0] - 1.0).abs() < 1e-5, "{:?}", fit.p);
            assert!((fit.p[1] / peer[1] - 1.0).abs() < 1e-4, "{:?}", fit.p);
            let std = fit.std.iter().map(|s| s.unwrap()).collect::<Vec<_>>();
            assert!(
                std[0] > 0.0 && std[0] < 0.1 && std[1] > 0.0 && std[1] < 2.0,
                "{std:?}"
            );
            // The optimum: the NLL is no lower at nearby points.
            for d in [[1e-3, 0.0], [-1e-3, 0.0], [0.0, 1e-2], [0.0, -1e-2]] {
                let q = [fit.p[0] + d[0], fit.p[1] + d[1]];
                assert!(lik.nll(model, &q, prior, span, None).unwrap() >= fit.nll);
            }
        });
    }

    #[test]
    fn the_newton_finish_lands_on_the_optimum_of_a_quadratic() {
        // f(z) = ½ (z − z*)ᵀ H (z − z*) + f*: one Newton step from anywhere gives z* and f*.
        let hz = DMatrix::from_row_slice(2, 2, &[4.0, 1.0, 1.0, 3.0]);
        let (z_star, f_star) = ([0.5, -2.0], 7.0);
        let z = [0.5004, -2.0003];
        let e = nalgebra::DVector::from_column_slice(&[z[0] - z_star[0], z[1] - z_star[1]]);
        let g = &hz * &e;
        let f = f_star + 0.5 * e.dot(&g);
        let (z1, f1) = newton_finish(&z, f, &hz, g.as_slice()).unwrap();
        assert!((z1[0] - z_star[0]).abs() < 1e-15 && (z1[1] - z_star[1]).abs() < 1e-15);
        assert!((f1 - f_star).abs() < 1e-15, "{f1}");
        // Not positive definite, or a step too long to be a finish: no step.
        let indefinite = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0]);
        assert!(newton_finish(&z, f, &indefinite, g.as_slice()).is_none());
        assert!(newton_finish(&z, f, &hz, &[1.0, 0.0]).is_none());
    }

    #[test]
    fn the_estimate_is_the_optimum_not_where_bfgs_stopped() {
        // BFGS alone stops where the NLL's rounding hides further decrease, |∇_z NLL| up to
        // ≈ 1e-4 here; after the Newton finish the exact gradient at p̂ is ≈ 1e-7.
        with_first_window_fit(|model, lik, prior, span, fit| {
            let mut g = [0.0; 2];
            let f = lik
                .nll_grad(model, &fit.p, prior, span, &mut g, None)
                .unwrap();
            // Both parameters are positive: ∂f/∂zᵢ = pᵢ ∂f/∂pᵢ.
            let gz = (fit.p[0] * g[0]).hypot(fit.p[1] * g[1]);
            assert!(gz < 1e-6, "|∇_z NLL| = {gz:e} at {:?}", fit.p);
            // The reported NLL is the quadratic model's value there, equal to the NLL to 1e-9.
            assert!((f - fit.nll).abs() < 1e-9, "{f} vs {}", fit.nll);
        });
    }

    #[test]
    fn standard_errors_match_the_inverse_hessian_in_natural_coordinates() {
        // A quadratic NLL in p maps through the transforms; the std must come out in p units.
        let domains = [Domain::Positive, Domain::Interval(0.0, 10.0)];
        let p = [2.0, 3.0];
        let z: Vec<f64> = domains
            .iter()
            .zip(p)
            .map(|(d, p)| d.to_unconstrained(p))
            .collect();
        // f(p) = ½ (p−p*)ᵀ H (p−p*) with H = diag(4, 25) at p = p*: H_z = J H J.
        let j: Vec<f64> = domains.iter().zip(&z).map(|(d, &z)| d.dp_dz(z)).collect();
        let hz = DMatrix::from_row_slice(2, 2, &[4.0 * j[0] * j[0], 0.0, 0.0, 25.0 * j[1] * j[1]]);
        let (std, inv) = uncertainty(&domains, &z, &hz, Some(&[0.0, 0.0]));
        assert!((std[0].unwrap() - 0.5).abs() < 1e-12 && (std[1].unwrap() - 0.2).abs() < 1e-12);
        assert!(inv.is_some());
    }

    #[test]
    fn fisher_standard_errors_are_the_inverse_information_in_natural_coordinates() {
        // F_p with a correlation, mapped to z by J: the std must be √diag(F_p⁻¹).
        let domains = [Domain::Positive, Domain::Interval(0.0, 10.0)];
        let p = [2.0, 3.0];
        let z: Vec<f64> = domains
            .iter()
            .zip(p)
            .map(|(d, p)| d.to_unconstrained(p))
            .collect();
        let j: Vec<f64> = domains.iter().zip(&z).map(|(d, &z)| d.dp_dz(z)).collect();
        let fp = [[4.0, 3.0], [3.0, 25.0]];
        let fz = DMatrix::from_fn(2, 2, |a, b| j[a] * fp[a][b] * j[b]);
        let (std, inv) = uncertainty(&domains, &z, &fz, None);
        // F_p⁻¹ = [25, −3; −3, 4] / 91.
        assert!(
            (std[0].unwrap() - (25.0_f64 / 91.0).sqrt()).abs() < 1e-12,
            "{std:?}"
        );
        assert!(
            (std[1].unwrap() - (4.0_f64 / 91.0).sqrt()).abs() < 1e-12,
            "{std:?}"
        );
        let inv = inv.unwrap();
        let det = fz[(0, 0)] * fz[(1, 1)] - fz[(0, 1)] * fz[(1, 0)];
        assert!((inv[0][0] - fz[(1, 1)] / det).abs() < 1e-9 * inv[0][0].abs());
    }

    #[test]
    fn the_two_informations_give_their_own_standard_errors_and_fisher_costs_no_pass() {
        let model = robot();
        let data = case_data("a");
        let mut lik = WindowLikelihood::new(&model);
        let prior = WindowPrior::initial(&model);
        let span = first_window(&data);
        let fit_with = |lik: &mut WindowLikelihood, information| {
            let opts = FitOptions {
                information,
                ..FitOptions::default()
            };
            fit_window(&model, lik, &prior, span, &model.initial(), None, &opts)
        };
        let fisher = fit_with(&mut lik, Information::Fisher);
        let observed = fit_with(&mut lik, Information::Observed);
        assert!(fisher.converged && observed.converged);
        // The Fisher std is √diag(I⁻¹) of the window's expected information at p̂.
        let mut g = [0.0; 2];
        let mut info = DMatrix::zeros(2, 2);
        lik.nll_grad(&model, &fisher.p, &prior, span, &mut g, Some(&mut info))
            .unwrap();
        let cov = info.cholesky().unwrap().inverse();
        for i in 0..2 {
            let (s, want) = (fisher.std[i].unwrap(), cov[(i, i)].sqrt());
            assert!(
                (s / want - 1.0).abs() < 1e-3,
                "std {i}: {s} vs √(I⁻¹)ᵢᵢ {want}"
            );
        }
        // The observed std is the inverse difference Hessian's: a different number, close.
        for i in 0..2 {
            let (f, o) = (fisher.std[i].unwrap(), observed.std[i].unwrap());
            assert!(f != o && (f / o - 1.0).abs() < 0.2, "std {i}: {f} vs {o}");
        }
        // Both land on the same optimum; the observed information costs k = 2 more passes
        // (forward differences of the gradient at p̂) unless BFGS took another path.
        for i in 0..2 {
            assert!((fisher.p[i] / observed.p[i] - 1.0).abs() < 1e-6);
        }
        assert!(
            observed.evaluations >= fisher.evaluations + 2,
            "{} vs {}",
            observed.evaluations,
            fisher.evaluations
        );
    }
}
