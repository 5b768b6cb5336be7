//! The window filter pass: the Kalman filter run over a span of samples from a window prior,
//! with and without the forward sensitivities of its state by the parameters — the fit's hot
//! loop, and the one place the recursion is written.
//!
//! Each sample is one [`filter::time_update`] and one [`filter::measure`] / [`filter::correct`]
//! in the [`filter::Fast`] form; the sensitivities ∂x/∂pᵢ, ∂P/∂pᵢ ride along and give the NLL's
//! gradient and the Fisher information. The recursion is generic over nalgebra's dimension
//! types: the common model sizes run on stack matrices whose sizes are compile-time constants (no
//! allocation per sample, unrolled small products), every other size on heap matrices, by the
//! same code in the same order (and so to the same bits). Where the CPU has AVX2 and FMA the pass
//! is compiled a second time for them (chosen at run time).
//!
//! Callers may also receive each sample's innovation and the Cholesky factor of its covariance
//! ([`Observed`]), e.g. for standardised innovations; nothing is copied where none asks.

use nalgebra::allocator::Allocator;
use nalgebra::{Const, DMatrix, DVector, DefaultAllocator, Dim, Dyn, OMatrix, OVector, U1};

use crate::discretize::{dt_key, Discrete, Hold};
use crate::filter::{
    self, FilterAlloc, FilterError, Form, Gaussian, Innovation, Observation, Transition,
};
use crate::model::SystemMatrices;

/// The window pass's arithmetic.
type Fast<const FMA: bool> = filter::Fast<FMA>;

/// The samples a window filter runs over, as flat slices (sample-major).
#[derive(Debug, Clone, Copy)]
pub struct Span<'a> {
    /// Sample times t₀ < t₁ < …, seconds.
    pub t: &'a [f64],
    /// Inputs in force at each sample time (held until the next sample), len·m.
    pub u: &'a [f64],
    /// Measurements, len·r.
    pub y: &'a [f64],
    /// Index of the first sample whose innovation enters the NLL (0 = all).
    pub nll_from: usize,
}

impl Span<'_> {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.t.len()
    }
    /// Whether the span has no samples.
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }
}

/// The state the window filter starts from.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowPrior {
    /// The Gaussian the filter starts from.
    pub state: Gaussian,
    /// `None`: `state` is already the predicted prior of the span's first sample (no time update
    /// before it). `Some((t, u))`: `state` is a filtered estimate at time `t`, predicted to the
    /// first sample with the candidate p and the input `u` in force at `t`.
    pub predict_from: Option<(f64, DVector<f64>)>,
}

impl WindowPrior {
    /// The model's (x0, P0) as the predicted prior of the stream's first sample.
    pub fn initial(model: &crate::model::Model) -> Self {
        WindowPrior {
            state: Gaussian::new(model.x0.clone(), model.p0.clone()),
            predict_from: None,
        }
    }
}

/// Everything the filter produced over a span, for the smoother and the published state.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trace {
    /// Predicted estimates x⁻ₖ, P⁻ₖ.
    pub predicted: Vec<Gaussian>,
    /// Filtered estimates xₖ, Pₖ.
    pub filtered: Vec<Gaussian>,
    /// The transition Φ used to predict sample k from k − 1 (index 0: from the prior).
    pub phi: Vec<DMatrix<f64>>,
}

/// One sample's innovation as the pass met it, handed to an observer (see [`Outputs`]).
#[derive(Debug, Clone, Copy)]
pub struct Observed<'a> {
    /// The sample's index in the span.
    pub sample: usize,
    /// Whether its term enters the NLL (`sample >= span.nll_from`).
    pub in_nll: bool,
    /// The innovation r = y − C x⁻ − D u, r values.
    pub innovation: &'a [f64],
    /// The lower-triangular Cholesky factor L of its covariance S = L Lᵀ, column-major r × r
    /// (zero above the diagonal).
    pub factor: &'a [f64],
    /// The sample's NLL term ½ rᵀ S⁻¹ r + ½ ln det S + (r/2) ln 2π.
    pub nll: f64,
}

impl Observed<'_> {
    /// The standardised innovation L⁻¹ r (independent standard normal components under the
    /// model), by forward substitution.
    pub fn standardised(&self) -> Vec<f64> {
        let mut e = Vec::with_capacity(self.innovation.len());
        self.push_standardised(&mut e);
        e
    }

    /// [`Observed::standardised`] appended to `out` (no allocation once `out` has room).
    pub fn push_standardised(&self, out: &mut Vec<f64>) {
        let r = self.innovation.len();
        let l = |i: usize, j: usize| self.factor[j * r + i];
        let start = out.len();
        out.extend_from_slice(self.innovation);
        let e = &mut out[start..];
        for i in 0..r {
            let mut v = e[i];
            for j in 0..i {
                v -= l(i, j) * e[j];
            }
            e[i] = v / l(i, i);
        }
    }
}

/// One filter pass as given to [`run`]: the model at p, its derivatives, the discretised
/// intervals, the prior and the samples.
pub struct Pass<'a> {
    /// A, B, G, C, D, R at p.
    pub sys: &'a SystemMatrices,
    /// Their derivatives by each parameter (empty: the value alone, no sensitivities).
    pub dsys: &'a [SystemMatrices],
    /// (cache key, Φ Γ Λ Qd) per distinct sampling interval of the span (and of the prior's
    /// time update).
    pub steps: &'a [(i64, Discrete)],
    /// ∂(Φ, Γ, Λ, Qd)/∂pᵢ per interval, parallel to `steps` (missing entries count as zero).
    pub dsteps: &'a [Vec<Discrete>],
    /// The window prior.
    pub prior: &'a WindowPrior,
    /// The samples.
    pub span: Span<'a>,
    /// The input hold.
    pub hold: Hold,
}

/// What a pass writes besides the NLL it returns.
#[derive(Default)]
pub struct Outputs<'a> {
    /// The NLL's gradient by p, one entry per element of [`Pass::dsys`] (empty for the value).
    pub grad: &'a mut [f64],
    /// The window's expected (Fisher) information at p, I_ij = Σ_k ∂rₖᵀ S⁻¹ ∂rₖ (i, j)
    /// + ½ tr(S⁻¹ ∂Sᵢ S⁻¹ ∂Sⱼ) over the NLL's samples (with sensitivities only).
    pub fisher: Option<&'a mut DMatrix<f64>>,
    /// The filter's predicted and filtered estimates and Φ of every sample, written reusing the
    /// trace's storage.
    pub trace: Option<&'a mut Trace>,
    /// Called with every sample's innovation, after its update succeeded.
    pub observe: Option<&'a mut dyn FnMut(&Observed<'_>)>,
}

/// Runs the pass: on stack matrices where the model's (n, m, r) is one of the compiled sizes,
/// on heap matrices otherwise or with `heap_only`. Returns the NLL over the span's samples from
/// `nll_from`, or the first filter failure (to the optimiser an infeasible point).
pub fn run(pass: &Pass<'_>, out: Outputs<'_>, heap_only: bool) -> Result<f64, FilterError> {
    let sys = pass.sys;
    let (n, m, r) = (sys.a.nrows(), sys.b.ncols(), sys.c.nrows());
    macro_rules! sizes {
        ($(($n:literal, $m:literal, $r:literal)),*) => {
            match (n, m, r) {
                $(($n, $m, $r) if !heap_only => {
                    best(pass, out, (Const::<$n>, Const::<$m>, Const::<$r>))
                })*
                _ => best(pass, out, (Dyn(n), Dyn(m), Dyn(r))),
            }
        };
    }
    // The robot joint (4, 1, 2) and small motor, oscillator and scalar models.
    sizes!(
        (4, 1, 2),
        (2, 1, 1),
        (2, 1, 2),
        (3, 1, 1),
        (3, 1, 2),
        (1, 1, 1),
        (1, 0, 1),
        (2, 0, 1)
    )
}

/// [`run_in`] in the best variant the CPU runs.
fn best<N: Dim, M: Dim, R: Dim>(
    pass: &Pass<'_>,
    out: Outputs<'_>,
    dims: (N, M, R),
) -> Result<f64, FilterError>
where
    DefaultAllocator: FilterAlloc<N, M, R>,
{
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has AVX2 and FMA, the only requirements of the variant.
        return unsafe { run_avx2(pass, out, dims) };
    }
    run_in::<false, N, M, R>(pass, out, dims)
}

/// [`run_in`] compiled for AVX2 and FMA (4 doubles per instruction in the small products, each
/// multiply-add fused). Same operations in the same order; the fused products round once
/// instead of twice, so results differ from the portable variant in the last bits only.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn run_avx2<N: Dim, M: Dim, R: Dim>(
    pass: &Pass<'_>,
    out: Outputs<'_>,
    dims: (N, M, R),
) -> Result<f64, FilterError>
where
    DefaultAllocator: FilterAlloc<N, M, R>,
{
    run_in::<true, N, M, R>(pass, out, dims)
}

/// Which derivative blocks of one parameter are non-zero anywhere in the pass: a parameter
/// usually enters one or two of the system matrices, and the pass skips the products of the
/// others.
#[derive(Clone, Copy, Default)]
struct Enters {
    phi: bool,
    gamma: bool,
    lambda: bool,
    qd: bool,
    c: bool,
    d: bool,
    r: bool,
}

impl Enters {
    /// Whether the parameter moves the covariances (through Φ, Qd, C or R). When it does not
    /// (it enters Γ, Λ or D only: an input gain) ∂P stays exactly zero over the pass, the prior
    /// not depending on p, and the pass skips its ∂P, ∂S and ∂K products — about half of the
    /// per-parameter work.
    fn cov(&self) -> bool {
        self.phi || self.qd || self.c || self.r
    }
}

fn nonzero(m: &DMatrix<f64>) -> bool {
    m.iter().any(|v| *v != 0.0)
}

/// A heap matrix or vector in the pass's dimension types (same shape, same values).
fn to<R: Dim, C: Dim, C0: Dim>(m: &OMatrix<f64, Dyn, C0>, r: R, c: C) -> OMatrix<f64, R, C>
where
    DefaultAllocator: Allocator<R, C> + Allocator<Dyn, C0>,
{
    OMatrix::from_column_slice_generic(r, c, m.as_slice())
}

/// One sampling interval in the pass's dimension types, with ∂(Φ, Γ, Λ, Qd) by each parameter.
struct Step<N: Dim, M: Dim>
where
    DefaultAllocator: Allocator<N, N> + Allocator<N, M>,
{
    key: i64,
    phi: OMatrix<f64, N, N>,
    phi_t: OMatrix<f64, N, N>,
    gamma: OMatrix<f64, N, M>,
    lambda: OMatrix<f64, N, M>,
    qd: OMatrix<f64, N, N>,
    d: Vec<StepDerivative<N, M>>,
}

/// ∂Φ, ∂Γ, ∂Λ, ∂Qd by one parameter.
type StepDerivative<N, M> = (
    OMatrix<f64, N, N>,
    OMatrix<f64, N, M>,
    OMatrix<f64, N, M>,
    OMatrix<f64, N, N>,
);

/// One parameter's part of the pass: where it enters, ∂C, ∂D, ∂R, and the sensitivities of the
/// filter's state and (for the Fisher information) of the current innovation.
struct Param<N: Dim, M: Dim, R: Dim>
where
    DefaultAllocator: FilterAlloc<N, M, R>,
{
    enters: Enters,
    dc: OMatrix<f64, R, N>,
    dd: OMatrix<f64, R, M>,
    dr: OMatrix<f64, R, R>,
    /// ∂x/∂pᵢ, ∂P/∂pᵢ.
    dx: OVector<f64, N>,
    dp: OMatrix<f64, N, N>,
    /// ∂r/∂pᵢ, ∂S/∂pᵢ of the sample (kept for the Fisher information).
    sens_r: OVector<f64, R>,
    sens_s: OMatrix<f64, R, R>,
    /// S⁻¹ ∂S/∂pᵢ of the sample (the Fisher information's scratch, kept here so that adding a
    /// sample's information allocates nothing).
    si_s: OMatrix<f64, R, R>,
}

/// Copies `src` into `dst`, reusing its storage when the shape matches.
fn store<R: Dim, C: Dim>(dst: &mut DMatrix<f64>, src: &OMatrix<f64, R, C>)
where
    DefaultAllocator: Allocator<R, C>,
{
    if dst.shape() != src.shape() {
        *dst = DMatrix::zeros(src.nrows(), src.ncols());
    }
    // Both column-major and contiguous: one slice copy (nalgebra's `copy_from` goes element by
    // element through strides, 5 % of the daemon's cycles in the window pass's trace).
    dst.as_mut_slice().copy_from_slice(src.as_slice());
}

/// Writes sample `k`'s estimate into `out[k]`, growing `out` by at most one entry.
fn store_gaussian<N: Dim>(
    out: &mut Vec<Gaussian>,
    k: usize,
    x: &OVector<f64, N>,
    p: &OMatrix<f64, N, N>,
) where
    DefaultAllocator: Allocator<N, N> + Allocator<N>,
{
    let n = x.len();
    if out.len() <= k {
        out.push(Gaussian::new(DVector::zeros(n), DMatrix::zeros(n, n)));
    }
    let g = &mut out[k];
    if g.x.len() != n {
        g.x = DVector::zeros(n);
    }
    g.x.as_mut_slice().copy_from_slice(x.as_slice());
    store(&mut g.p, p);
}

/// Records sample `k`'s Φ in the trace (growing it by at most one entry).
fn store_phi<N: Dim>(out: &mut Vec<DMatrix<f64>>, k: usize, phi: &OMatrix<f64, N, N>)
where
    DefaultAllocator: Allocator<N, N>,
{
    if out.len() <= k {
        out.push(DMatrix::zeros(phi.nrows(), phi.ncols()));
    }
    store(&mut out[k], phi);
}

/// The pass on matrices of dimension types (N, M, R); `FMA` selects fused products.
#[inline(always)]
fn run_in<const FMA: bool, N: Dim, M: Dim, R: Dim>(
    pass: &Pass<'_>,
    out: Outputs<'_>,
    (n, m, r): (N, M, R),
) -> Result<f64, FilterError>
where
    DefaultAllocator: FilterAlloc<N, M, R>,
{
    macro_rules! mm {
        ($a:expr, $b:expr) => {
            <Fast<FMA> as Form>::mul($a, $b)
        };
    }
    let Outputs {
        grad,
        mut fisher,
        mut trace,
        mut observe,
    } = out;
    let Pass {
        sys,
        dsys,
        prior,
        span,
        hold,
        ..
    } = *pass;
    let k = dsys.len();
    let foh = hold == Hold::Foh;
    let steps: Vec<Step<N, M>> = pass
        .steps
        .iter()
        .enumerate()
        .map(|(s, (key, d))| {
            let dd = pass.dsteps.get(s).map_or(&[][..], |v| v.as_slice());
            let phi = to(&d.phi, n, n);
            Step {
                key: *key,
                phi_t: phi.transpose(),
                phi,
                gamma: to(&d.gamma, n, m),
                lambda: to(&d.lambda, n, m),
                qd: to(&d.qd, n, n),
                d: (0..k)
                    .map(|i| match dd.get(i) {
                        Some(di) => (
                            to(&di.phi, n, n),
                            to(&di.gamma, n, m),
                            to(&di.lambda, n, m),
                            to(&di.qd, n, n),
                        ),
                        None => (
                            OMatrix::zeros_generic(n, n),
                            OMatrix::zeros_generic(n, m),
                            OMatrix::zeros_generic(n, m),
                            OMatrix::zeros_generic(n, n),
                        ),
                    })
                    .collect(),
            }
        })
        .collect();
    let c: OMatrix<f64, R, N> = to(&sys.c, r, n);
    let ct = c.transpose();
    let dm: OMatrix<f64, R, M> = to(&sys.d, r, m);
    let noise: OMatrix<f64, R, R> = to(&sys.r, r, r);
    let h = Observation {
        c: &c,
        ct: &ct,
        d: &dm,
        noise: &noise,
    };
    let mut params: Vec<Param<N, M, R>> = dsys
        .iter()
        .enumerate()
        .map(|(i, ds)| {
            let mut e = Enters {
                c: nonzero(&ds.c),
                d: nonzero(&ds.d),
                r: nonzero(&ds.r),
                ..Enters::default()
            };
            for dd in pass.dsteps {
                if let Some(di) = dd.get(i) {
                    e.phi |= nonzero(&di.phi);
                    e.gamma |= nonzero(&di.gamma);
                    e.lambda |= nonzero(&di.lambda);
                    e.qd |= nonzero(&di.qd);
                }
            }
            Param {
                enters: e,
                dc: to(&ds.c, r, n),
                dd: to(&ds.d, r, m),
                dr: to(&ds.r, r, r),
                dx: OVector::zeros_generic(n, U1),
                dp: OMatrix::zeros_generic(n, n),
                sens_r: OVector::zeros_generic(r, U1),
                sens_s: OMatrix::zeros_generic(r, r),
                si_s: OMatrix::zeros_generic(r, r),
            }
        })
        .collect();
    let mut x: OVector<f64, N> = to(&prior.state.x, n, U1);
    let mut p: OMatrix<f64, N, N> = to(&prior.state.p, n, n);
    if let Some(f) = fisher.as_deref_mut() {
        *f = DMatrix::zeros(k, k);
    }
    grad.iter_mut().for_each(|g| *g = 0.0);
    let u_at = |idx: usize| {
        OVector::<f64, M>::from_column_slice_generic(m, U1, &span.u[idx * m.value()..][..m.value()])
    };
    let mut nll = 0.0;
    for step in 0..span.len() {
        let u_next = u_at(step);
        let from = if step == 0 {
            prior.predict_from.as_ref().map(|(t, u)| (*t, to(u, m, U1)))
        } else {
            Some((span.t[step - 1], u_at(step - 1)))
        };
        if let Some((t_prev, u_prev)) = from {
            let key = dt_key(span.t[step] - t_prev);
            let st = steps
                .iter()
                .find(|s| s.key == key)
                .ok_or(FilterError::NonFinite)?;
            let du = &u_next - &u_prev;
            // P Φᵀ is shared by the predicted covariance and every ∂Φ P Φᵀ term.
            let p_phit = mm!(&p, &st.phi_t);
            for (pi, (dphi, dgamma, dlambda, dqd)) in params.iter_mut().zip(&st.d) {
                // ∂x⁻ = ∂Φ x + Φ ∂x + ∂Γ u (+ ∂Λ Δu);  ∂P⁻ = ∂Φ P Φᵀ + Φ ∂P Φᵀ + Φ P ∂Φᵀ + ∂Qd.
                let e = pi.enters;
                let mut dxi = mm!(&st.phi, &pi.dx);
                if e.phi {
                    dxi += mm!(dphi, &x);
                }
                if e.gamma {
                    dxi += mm!(dgamma, &u_prev);
                }
                if e.lambda && foh {
                    dxi += mm!(dlambda, &du);
                }
                pi.dx = dxi;
                if e.cov() {
                    let mut dpi = mm!(&mm!(&st.phi, &pi.dp), &st.phi_t);
                    if e.phi {
                        let dphi_p_phit = mm!(dphi, &p_phit);
                        dpi += &dphi_p_phit + dphi_p_phit.transpose();
                    }
                    if e.qd {
                        dpi += dqd;
                    }
                    filter::symmetrise(&mut dpi);
                    pi.dp = dpi;
                }
            }
            let t = Transition {
                phi: &st.phi,
                phi_t: &st.phi_t,
                gamma: &st.gamma,
                lambda: &st.lambda,
                qd: &st.qd,
            };
            let du = foh.then_some(&du);
            filter::time_update::<Fast<FMA>, N, M>(&mut x, &mut p, &t, &u_prev, du, Some(&p_phit));
            if let Some(tr) = trace.as_deref_mut() {
                store_phi(&mut tr.phi, step, &st.phi);
            }
        } else if let Some(tr) = trace.as_deref_mut() {
            store_phi(
                &mut tr.phi,
                step,
                &OMatrix::<f64, N, N>::identity_generic(n, n),
            );
        }
        if let Some(tr) = trace.as_deref_mut() {
            store_gaussian(&mut tr.predicted, step, &x, &p);
        }
        let y = OVector::<f64, R>::from_column_slice_generic(
            r,
            U1,
            &span.y[step * r.value()..][..r.value()],
        );
        let inn: Innovation<N, R, Fast<FMA>> = filter::measure(&x, &p, &h, y, &u_next)?;
        let counts = step >= span.nll_from;
        if !params.is_empty() {
            sensitivity_update::<FMA, N, M, R>(
                &mut params,
                &inn,
                &h,
                (&x, &p, &u_next),
                counts.then_some(&mut *grad),
                fisher.is_some(),
            );
        }
        if counts {
            nll += inn.nll;
            if let Some(f) = fisher.as_deref_mut() {
                add_fisher::<FMA, N, M, R>(f, &mut params, &inn.s_inv);
            }
        }
        if let Some(observe) = observe.as_deref_mut() {
            let l = inn.chol.lower_triangle();
            observe(&Observed {
                sample: step,
                in_nll: counts,
                innovation: inn.r.as_slice(),
                factor: l.as_slice(),
                nll: inn.nll,
            });
        }
        filter::correct(&mut x, &mut p, &inn, &h);
        if let Some(tr) = trace.as_deref_mut() {
            store_gaussian(&mut tr.filtered, step, &x, &p);
        }
    }
    if let Some(tr) = trace {
        let len = span.len();
        tr.predicted.truncate(len);
        tr.filtered.truncate(len);
        tr.phi.truncate(len);
    }
    Ok(nll)
}

/// The predicted (x, P) of a sample and its input u.
type Prediction<'a, N, M> = (
    &'a OVector<f64, N>,
    &'a OMatrix<f64, N, N>,
    &'a OVector<f64, M>,
);

/// The sensitivities through one measurement update, at the predicted (x, P) and input u; adds
/// the sample's gradient terms to `grad` when its term counts, and keeps ∂r, ∂S for the Fisher
/// information with `keep`.
#[inline(always)]
fn sensitivity_update<const FMA: bool, N: Dim, M: Dim, R: Dim>(
    params: &mut [Param<N, M, R>],
    inn: &Innovation<N, R, Fast<FMA>>,
    h: &Observation<'_, N, M, R>,
    (x, p, u): Prediction<'_, N, M>,
    mut grad: Option<&mut [f64]>,
    keep: bool,
) where
    DefaultAllocator: FilterAlloc<N, M, R>,
{
    macro_rules! mm {
        ($a:expr, $b:expr) => {
            <Fast<FMA> as Form>::mul($a, $b)
        };
    }
    let (s_inv, s_inv_r, gain) = (&inn.s_inv, &inn.s_inv_r, &inn.gain);
    let gain_t = gain.transpose();
    for (i, pi) in params.iter_mut().enumerate() {
        let e = pi.enters;
        // ∂r = −∂C x − C ∂x − ∂D u.
        let mut dri = -mm!(h.c, &pi.dx);
        if e.c {
            dri -= mm!(&pi.dc, x);
        }
        if e.d {
            dri -= mm!(&pi.dd, u);
        }
        if !e.cov() {
            // ∂S = 0, ∂K = 0, ∂P stays 0: only the innovation's sensitivity.
            if let Some(g) = grad.as_deref_mut() {
                g[i] += s_inv_r.dot(&dri);
                if keep {
                    pi.sens_r.copy_from(&dri);
                    pi.sens_s.fill(0.0);
                }
            }
            pi.dx += mm!(gain, &dri);
            continue;
        }
        // ∂S = ∂C P Cᵀ + C ∂P Cᵀ + C P ∂Cᵀ + ∂R; rhs = ∂P Cᵀ + P ∂Cᵀ.
        let mut rhs = mm!(&pi.dp, h.ct);
        let mut dsi = mm!(h.c, &rhs);
        if e.c {
            let dc_pct = mm!(&pi.dc, &inn.pct);
            dsi += &dc_pct + dc_pct.transpose();
            rhs += mm!(p, &pi.dc.transpose());
        }
        if e.r {
            dsi += &pi.dr;
        }
        if let Some(g) = grad.as_deref_mut() {
            // ∂(½ rᵀS⁻¹r + ½ ln det S) = (S⁻¹r)ᵀ∂r − ½ (S⁻¹r)ᵀ ∂S (S⁻¹r) + ½ tr(S⁻¹ ∂S), and
            // tr(S⁻¹ ∂S) for symmetric S⁻¹ and ∂S is the sum of their elementwise product.
            let tr = s_inv.component_mul(&dsi).sum();
            g[i] += s_inv_r.dot(&dri) - 0.5 * s_inv_r.dot(&mm!(&dsi, s_inv_r)) + 0.5 * tr;
            if keep {
                pi.sens_r.copy_from(&dri);
                pi.sens_s.copy_from(&dsi);
            }
        }
        // ∂K = (∂P Cᵀ + P ∂Cᵀ − K ∂S) S⁻¹;  ∂x⁺ = ∂x + ∂K r + K ∂r.
        let k_ds = mm!(gain, &dsi);
        rhs -= &k_ds;
        let dk = mm!(&rhs, s_inv);
        pi.dx += mm!(&dk, &inn.r) + mm!(gain, &dri);
        // ∂P⁺ = ∂P − ∂K S Kᵀ − K S ∂Kᵀ − K ∂S Kᵀ with ∂K S = rhs: with V = rhs + ½ K ∂S
        // (K ∂S Kᵀ is symmetric) it is ∂P − V Kᵀ − (V Kᵀ)ᵀ, one N × R × N product.
        let v_kt = mm!(&(rhs + k_ds * 0.5), &gain_t);
        let mut dpi = &pi.dp - &v_kt - v_kt.transpose();
        filter::symmetrise(&mut dpi);
        pi.dp = dpi;
    }
}

/// Adds one sample's Fisher information Σ ∂rᵢᵀ S⁻¹ ∂rⱼ + ½ tr(S⁻¹ ∂Sᵢ S⁻¹ ∂Sⱼ) to `f`.
fn add_fisher<const FMA: bool, N: Dim, M: Dim, R: Dim>(
    f: &mut DMatrix<f64>,
    params: &mut [Param<N, M, R>],
    s_inv: &OMatrix<f64, R, R>,
) where
    DefaultAllocator: FilterAlloc<N, M, R>,
{
    macro_rules! mm {
        ($a:expr, $b:expr) => {
            <Fast<FMA> as Form>::mul($a, $b)
        };
    }
    for pi in params.iter_mut() {
        pi.si_s = mm!(s_inv, &pi.sens_s);
    }
    for (i, pi) in params.iter().enumerate() {
        let si_r = mm!(s_inv, &pi.sens_r);
        for (j, pj) in params.iter().enumerate().take(i + 1) {
            // tr(A B) = Σ_ab A_ab B_ba, without forming the product (or a transpose).
            let (a, b) = (&pi.si_s, &pj.si_s);
            let n = a.nrows();
            let mut tr = 0.0;
            for c in 0..n {
                for e in 0..n {
                    tr += a[(c, e)] * b[(e, c)];
                }
            }
            let v = pj.sens_r.dot(&si_r) + 0.5 * tr;
            f[(i, j)] += v;
            if i != j {
                f[(j, i)] += v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::discretize::Discretizer;
    use crate::testdata::{case_data, robot};

    /// The window pass (the fast form of the step, on stack and on heap matrices) and the
    /// running filter's [`filter::predict_hold`] / [`filter::update`] (the reference form) are
    /// the same recursion: the same filtered estimates and NLL up to rounding.
    #[test]
    fn the_pass_is_the_running_filters_step_up_to_rounding() {
        let model = robot();
        let data = case_data("b");
        let sys = model.matrices(&[1.2, 3.0]);
        let len = 60;
        let mut discretizer = Discretizer::new(true);
        let mut steps: Vec<(i64, Discrete)> = Vec::new();
        for w in data.t[..len].windows(2) {
            let key = dt_key(w[1] - w[0]);
            if !steps.iter().any(|(k, _)| *k == key) {
                let mut d = Discrete::zeros(4, 1);
                discretizer.discretize_into(&sys, key, &mut d);
                steps.push((key, d));
            }
        }
        let prior = WindowPrior::initial(&model);
        let span = Span {
            t: &data.t[..len],
            u: &data.u[..len],
            y: &data.y[..2 * len],
            nll_from: 0,
        };
        for hold in [Hold::Zoh, Hold::Foh] {
            let pass = Pass {
                sys: &sys,
                dsys: &[],
                steps: &steps,
                dsteps: &[],
                prior: &prior,
                span,
                hold,
            };
            for heap_only in [false, true] {
                let mut trace = Trace::default();
                let out = Outputs {
                    trace: Some(&mut trace),
                    ..Outputs::default()
                };
                let nll = run(&pass, out, heap_only).unwrap();
                let mut g = prior.state.clone();
                let mut sum = 0.0;
                for k in 0..len {
                    if k > 0 {
                        let key = dt_key(data.t[k] - data.t[k - 1]);
                        let d = &steps.iter().find(|(s, _)| *s == key).unwrap().1;
                        filter::predict_hold(&mut g, d, hold, &data.u[k - 1..k], &data.u[k..=k]);
                    }
                    let y = &data.y[2 * k..2 * k + 2];
                    sum += filter::update(&mut g, &sys, y, &data.u[k..=k]).unwrap().nll;
                    let f = &trace.filtered[k];
                    assert!((&f.x - &g.x).amax() <= 1e-9 * g.x.amax(), "x at {k}");
                    assert!((&f.p - &g.p).amax() <= 1e-9 * g.p.amax(), "P at {k}");
                }
                assert!((nll - sum).abs() <= 1e-12 * sum.abs(), "{nll} vs {sum}");
            }
        }
    }

    #[test]
    fn standardised_innovations_solve_the_factor() {
        // L = [[2, 0], [1, 3]], r = L e with e = (0.5, −1).
        let factor = [2.0, 1.0, 0.0, 3.0];
        let innovation = [1.0, 0.5 - 3.0];
        let o = Observed {
            sample: 0,
            in_nll: true,
            innovation: &innovation,
            factor: &factor,
            nll: 0.0,
        };
        assert_eq!(o.standardised(), vec![0.5, -1.0]);
    }
}
