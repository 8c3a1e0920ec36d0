//! Fixed-step Radau IIA (3 stages, order 5, L-stable, stiffly accurate) for semi-explicit
//! index-1 DAEs `M y' = F(y)` with a diagonal 0/1 mass matrix.
//!
//! The stacked stage equations are solved by simplified Newton in the transformed form of
//! Hairer & Wanner's RADAU5: the 3N x 3N iteration matrix `I - h A (x) J` decouples, through
//! the eigenvectors of A^-1, into one real N x N system `(gamma/h M - J)` and one complex
//! N x N system `((alpha + i beta)/h M - J)`, each factorised once (nalgebra's LU) and
//! reused across Newton iterations and across steps while it keeps converging fast.
//! (A hand-written fixed-size LU was 27 % faster in the 6 x 6 DAE form; in the plant's
//! default state-space form, 2 x 2, nalgebra's is within 2 % of it, so it was dropped.)
//! The Jacobian is a forward finite difference (N+1 residual evaluations, cheap next to a
//! factorisation for the small per-well systems here).
//!
//! The solver works in scaled variables `y/Y_SCALE`, `F/R_SCALE` so that one Newton
//! tolerance fits quantities from 1e-4 kg to 1e5 Pa.

use nalgebra::linalg::LU;
use nalgebra::{Complex, Const, DimMin, SMatrix, SVector};
use serde::{Deserialize, Serialize};

/// A semi-explicit DAE `M y' = F(y)`: differential rows have `M_ii = 1`, algebraic rows 0.
pub trait Dae<const N: usize> {
    /// Which unknowns (and rows) are differential.
    const DIFFERENTIAL: [bool; N];
    /// Typical magnitude of each unknown.
    const Y_SCALE: [f64; N];
    /// Typical magnitude of each residual row (differential rows: per second).
    const R_SCALE: [f64; N];
    /// Evaluate `F(y)` into `out`.
    fn residual(&self, y: &SVector<f64, N>, out: &mut SVector<f64, N>);
    /// Optionally replace the algebraic unknowns of `y` by the solution of the algebraic
    /// equations for its differential unknowns (where the model can do so cheaply). The
    /// solver's fallback iteration projects every stage value so, which turns it into Newton
    /// on the differential part alone; the default does nothing.
    fn project(&self, _y: &mut SVector<f64, N>) {}
}

/// Newton settings of the stage equations.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NewtonOptions {
    /// Convergence: the scaled max-norm of the last stage increment, times the estimated
    /// contraction factor theta/(1-theta), at most this.
    pub tol: f64,
    /// Iterations allowed before the attempt counts as failed.
    pub max_iter: usize,
    /// Refresh the Jacobian at the next step when an iteration contracted slower than this.
    pub refresh_theta: f64,
    /// Start the Newton iteration from the extrapolated collocation polynomial of the last
    /// step (when the model did not change) rather than from zero increments.
    pub extrapolate: bool,
}

impl Default for NewtonOptions {
    fn default() -> Self {
        NewtonOptions {
            // 1e-12, not 1e-10: a simplified Newton stopped at the tolerance leaves an error of
            // one sign step after step, and at 1e-10 it added up to 1e-8 in m_l over the bench's
            // 10,000 steps in the state-space form (the method's own error there is 1.5e-9).
            // The extra iterations cost about 10 % (scripts/bench_plant_vs_scipy.py).
            tol: 1e-12,
            max_iter: 10,
            refresh_theta: 0.05,
            extrapolate: true,
        }
    }
}

/// Counters for benchmarks and tests.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SolverStats {
    /// Accepted steps.
    pub steps: u64,
    /// Newton iterations (each: 3 residual evaluations and 2 triangular solves).
    pub newton_iters: u64,
    /// Jacobian evaluations (each: N+1 residual evaluations).
    pub jacobians: u64,
    /// Pairs of LU factorisations.
    pub factorizations: u64,
}

/// Failure of one step attempt.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepFailure {
    /// Scaled residual max-norm at the last iterate.
    pub residual: f64,
}

// Radau IIA (s = 3) coefficients.
const SQ6: f64 = 2.449_489_742_783_178;
const C1: f64 = (4.0 - SQ6) / 10.0;
const C2: f64 = (4.0 + SQ6) / 10.0;

/// Butcher matrix A of Radau IIA, order 5 (for tests and the extrapolation).
pub const RADAU_A: [[f64; 3]; 3] = [
    [
        (88.0 - 7.0 * SQ6) / 360.0,
        (296.0 - 169.0 * SQ6) / 1800.0,
        (-2.0 + 3.0 * SQ6) / 225.0,
    ],
    [
        (296.0 + 169.0 * SQ6) / 1800.0,
        (88.0 + 7.0 * SQ6) / 360.0,
        (-2.0 - 3.0 * SQ6) / 225.0,
    ],
    [(16.0 - SQ6) / 36.0, (16.0 + SQ6) / 36.0, 1.0 / 9.0],
];

// The digits of T and T^-1 are RADAU5's, kept as published.
#[allow(clippy::excessive_precision)]
/// Eigenvector basis T of A^-1 (RADAU5's T): `T^-1 A^-1 T = diag(gamma, [[alpha, -beta],
/// [beta, alpha]])`.
pub const RADAU_T: [[f64; 3]; 3] = [
    [
        9.123_239_487_089_294_3e-2,
        -0.141_255_295_020_954_21,
        -3.002_919_410_514_742_4e-2,
    ],
    [
        0.241_717_932_707_107_02,
        0.204_129_352_293_799_93,
        0.382_942_112_757_261_94,
    ],
    [0.966_048_182_615_092_94, 1.0, 0.0],
];

/// T^-1.
#[allow(clippy::excessive_precision)]
pub const RADAU_TI: [[f64; 3]; 3] = [
    [
        4.325_579_890_063_155_4,
        0.339_199_251_815_809_87,
        0.541_770_539_935_874_87,
    ],
    [
        -4.178_718_591_551_904_7,
        -0.327_682_820_761_062_39,
        0.476_623_554_500_550_45,
    ],
    [
        -0.502_872_634_945_786_88,
        2.571_926_949_855_605_4,
        -0.596_039_204_828_224_92,
    ],
];

/// Eigenvalues of A^-1: the real one, and the real and imaginary parts of the complex pair.
pub fn radau_eigen() -> (f64, f64, f64) {
    let c81 = 81f64.cbrt();
    let c9 = 9f64.cbrt();
    let gamma = 30.0 / (6.0 + c81 - c9);
    let alph = (12.0 - c81 + c9) / 60.0;
    let beta = (c81 + c9) * 3f64.sqrt() / 60.0;
    let cno = alph * alph + beta * beta;
    (gamma, alph / cno, beta / cno)
}

/// Lagrange weights that extrapolate the last step's collocation polynomial (nodes 0, c1,
/// c2, 1 with values 0, Z1, Z2, Z3) to the next step's nodes 1 + r c_i, for a next step
/// `r` times the last (as RADAU5 does when the step changes).
fn extrapolation_weights(r: f64) -> [[f64; 3]; 3] {
    let nodes = [0.0, C1, C2, 1.0];
    let mut w = [[0.0; 3]; 3];
    for (i, &ci) in [C1, C2, 1.0].iter().enumerate() {
        let s = 1.0 + r * ci;
        for j in 1..4 {
            let mut l = 1.0;
            for m in 0..4 {
                if m != j {
                    l *= (s - nodes[m]) / (nodes[j] - nodes[m]);
                }
            }
            w[i][j - 1] = l;
        }
    }
    w
}

type Vect<const N: usize> = SVector<f64, N>;

/// Longest next step, relative to the last, that starts Newton from the last step's
/// extrapolated collocation polynomial (the graded restart grows steps by at most 4).
const MAX_EXTRAPOLATION_RATIO: f64 = 4.0;

/// Solver state for one DAE system: the cached Jacobian and factorisations, and the last
/// step's stage increments for the Newton starting guess.
#[derive(Clone, Debug)]
pub struct Radau<const N: usize>
where
    Const<N>: DimMin<Const<N>, Output = Const<N>>,
{
    opts: NewtonOptions,
    jac: SMatrix<f64, N, N>,
    lu_real: Option<LU<f64, Const<N>, Const<N>>>,
    lu_cplx: Option<LU<Complex<f64>, Const<N>, Const<N>>>,
    /// Step size the factorisations were made for.
    h_lu: f64,
    /// Whether `jac` is evaluated at the current step's start (a retry cannot improve it).
    jac_current: bool,
    /// Refresh the Jacobian before the next step.
    jac_stale: bool,
    z_prev: Option<([Vect<N>; 3], f64)>,
    /// Extrapolation weights for the step ratio `ext_r`.
    ext_w: [[f64; 3]; 3],
    ext_r: f64,
    eig: (f64, f64, f64),
    /// Work counters.
    pub stats: SolverStats,
}

impl<const N: usize> Radau<N>
where
    Const<N>: DimMin<Const<N>, Output = Const<N>>,
{
    /// A solver with no cached Jacobian.
    pub fn new(opts: NewtonOptions) -> Self {
        Radau {
            opts,
            jac: SMatrix::zeros(),
            lu_real: None,
            lu_cplx: None,
            h_lu: f64::NAN,
            jac_current: false,
            jac_stale: true,
            z_prev: None,
            ext_w: extrapolation_weights(1.0),
            ext_r: 1.0,
            eig: radau_eigen(),
            stats: SolverStats::default(),
        }
    }

    /// Forget the cached Jacobian and starting guess: call when the model (its inputs)
    /// changed discontinuously.
    pub fn invalidate(&mut self) {
        self.jac_stale = true;
        self.z_prev = None;
    }

    fn scaled_residual<D: Dae<N>>(dae: &D, ys: &Vect<N>, out: &mut Vect<N>) {
        let mut y = *ys;
        for k in 0..N {
            y[k] *= D::Y_SCALE[k];
        }
        dae.residual(&y, out);
        for k in 0..N {
            out[k] /= D::R_SCALE[k];
        }
    }

    fn refresh_jacobian<D: Dae<N>>(&mut self, dae: &D, ys: &Vect<N>) {
        let mut f0 = Vect::<N>::zeros();
        Self::scaled_residual(dae, ys, &mut f0);
        let mut f1 = Vect::<N>::zeros();
        for j in 0..N {
            let mut yp = *ys;
            // Scaled unknowns are O(1): a fixed relative-absolute increment is adequate.
            let d = 1e-7 * ys[j].abs().max(1.0);
            yp[j] += d;
            Self::scaled_residual(dae, &yp, &mut f1);
            for i in 0..N {
                self.jac[(i, j)] = (f1[i] - f0[i]) / d;
            }
        }
        self.stats.jacobians += 1;
        self.jac_current = true;
        self.jac_stale = false;
        self.lu_real = None;
    }

    fn factorize<D: Dae<N>>(&mut self, h: f64) -> bool {
        let (gamma, alpha, beta) = self.eig;
        let mut e1 = -self.jac;
        let mut e2: SMatrix<Complex<f64>, N, N> = self.jac.map(|x| Complex::new(-x, 0.0));
        for k in 0..N {
            if D::DIFFERENTIAL[k] {
                e1[(k, k)] += gamma / h;
                e2[(k, k)] += Complex::new(alpha / h, beta / h);
            }
        }
        let l1 = e1.lu();
        let l2 = e2.lu();
        self.stats.factorizations += 1;
        let ok = l1.is_invertible() && l2.is_invertible();
        self.lu_real = Some(l1);
        self.lu_cplx = Some(l2);
        self.h_lu = h;
        ok
    }

    /// Advance `y` by one step of size `h`. `y` need not be consistent on entry (after an
    /// input jump its algebraic part is not); on success it is, since the method is stiffly
    /// accurate. On failure `y` is unchanged.
    pub fn step<D: Dae<N>>(&mut self, dae: &D, y: &mut Vect<N>, h: f64) -> Result<(), StepFailure> {
        let mut ys = *y;
        for k in 0..N {
            ys[k] /= D::Y_SCALE[k];
        }
        self.jac_current = false;
        if self.jac_stale || self.lu_real.is_none() {
            self.refresh_jacobian(dae, &ys);
        }
        loop {
            if self.lu_real.is_none() || self.h_lu != h {
                let ok = self.factorize::<D>(h);
                if !ok {
                    if self.jac_current {
                        return Err(StepFailure {
                            residual: f64::INFINITY,
                        });
                    }
                    self.refresh_jacobian(dae, &ys);
                    continue;
                }
            }
            match self.newton(dae, &ys, h, None, false) {
                Ok(z3) => {
                    self.accept::<D>(y, &ys, &z3);
                    return Ok(());
                }
                Err((f, z)) => {
                    self.z_prev = None;
                    if self.jac_current {
                        // Simplified Newton with the Jacobian at the step's start failed:
                        // the stage values are far from it (an input step moved a valve
                        // across zero flow). Continue from the last iterate with the
                        // Jacobian refreshed at every iteration, at the last stage value.
                        return match self.newton(dae, &ys, h, Some(z), true) {
                            Ok(z3) => {
                                self.jac_stale = true;
                                self.accept::<D>(y, &ys, &z3);
                                Ok(())
                            }
                            Err((f2, _)) => {
                                self.jac_stale = true;
                                Err(StepFailure {
                                    residual: f2.residual.min(f.residual),
                                })
                            }
                        };
                    }
                    self.refresh_jacobian(dae, &ys);
                }
            }
        }
    }

    fn accept<D: Dae<N>>(&mut self, y: &mut Vect<N>, ys: &Vect<N>, z3: &Vect<N>) {
        for k in 0..N {
            y[k] = (ys[k] + z3[k]) * D::Y_SCALE[k];
        }
        self.stats.steps += 1;
    }

    /// Newton on the stage equations from `z_start` (or the extrapolated / zero guess).
    /// With `refresh`, the Jacobian is re-evaluated at the last stage value and both systems
    /// refactorised before every iteration (nearly full Newton; for hard steps only).
    /// On failure returns the last iterate too.
    #[allow(clippy::type_complexity)]
    fn newton<D: Dae<N>>(
        &mut self,
        dae: &D,
        ys: &Vect<N>,
        h: f64,
        z_start: Option<[Vect<N>; 3]>,
        refresh: bool,
    ) -> Result<Vect<N>, (StepFailure, [Vect<N>; 3])> {
        let t = RADAU_T;
        let ti = RADAU_TI;
        let (gamma, alpha, beta) = self.eig;
        let (fac1, alphn, betan) = (gamma / h, alpha / h, beta / h);
        let mass = D::DIFFERENTIAL;

        // Starting stage increments Z, and W = T^-1 Z.
        let mut z = [Vect::<N>::zeros(); 3];
        if let Some(zs) = z_start {
            z = zs;
        } else if self.opts.extrapolate
            && let Some((zp, hp)) = &self.z_prev
            // Far beyond the last step the polynomial is no better a guess than zero.
            && h <= MAX_EXTRAPOLATION_RATIO * *hp
        {
            let r = h / *hp;
            if r != self.ext_r {
                self.ext_w = extrapolation_weights(r);
                self.ext_r = r;
            }
            let w = &self.ext_w;
            for i in 0..3 {
                z[i] = zp[0] * w[i][0] + zp[1] * w[i][1] + zp[2] * w[i][2] - zp[2];
            }
        }
        let mut w = [Vect::<N>::zeros(); 3];
        for i in 0..3 {
            w[i] = z[0] * ti[i][0] + z[1] * ti[i][1] + z[2] * ti[i][2];
        }

        let mut f = [Vect::<N>::zeros(); 3];
        let mut prev_norm = f64::NAN;
        let mut theta_max: f64 = 0.0;
        let mut last_res = f64::INFINITY;
        let max_iter = if refresh {
            3 * self.opts.max_iter
        } else {
            self.opts.max_iter
        };
        for it in 0..max_iter {
            if refresh {
                let y3 = ys + z[2];
                self.refresh_jacobian(dae, &y3);
                if !self.factorize::<D>(h) {
                    return Err((StepFailure { residual: last_res }, z));
                }
            }
            let lu1 = self.lu_real.as_ref().expect("factorised before newton");
            let lu2 = self.lu_cplx.as_ref().expect("factorised before newton");
            for i in 0..3 {
                let yi = ys + z[i];
                Self::scaled_residual(dae, &yi, &mut f[i]);
                if !f[i].iter().all(|r| r.is_finite()) {
                    return Err((StepFailure { residual: last_res }, z));
                }
            }
            self.stats.newton_iters += 1;
            // Right-hand sides in the transformed basis.
            let mut r1 = f[0] * ti[0][0] + f[1] * ti[0][1] + f[2] * ti[0][2];
            let mut r2 = f[0] * ti[1][0] + f[1] * ti[1][1] + f[2] * ti[1][2];
            let mut r3 = f[0] * ti[2][0] + f[1] * ti[2][1] + f[2] * ti[2][2];
            for k in 0..N {
                if mass[k] {
                    r1[k] -= fac1 * w[0][k];
                    r2[k] += -alphn * w[1][k] + betan * w[2][k];
                    r3[k] += -betan * w[1][k] - alphn * w[2][k];
                }
            }
            // The stage equations' residual in the transformed basis (zero at convergence).
            let res = r1.amax().max(r2.amax()).max(r3.amax());
            last_res = res;
            let mut c: SVector<Complex<f64>, N> =
                SVector::from_fn(|k, _| Complex::new(r2[k], r3[k]));
            if !lu1.solve_mut(&mut r1) || !lu2.solve_mut(&mut c) {
                return Err((StepFailure { residual: res }, z));
            }
            let dw = [r1, c.map(|x| x.re), c.map(|x| x.im)];
            let mut norm: f64 = 0.0;
            if refresh {
                for i in 0..3 {
                    let dz = dw[0] * t[i][0] + dw[1] * t[i][1] + dw[2] * t[i][2];
                    // Project the new stage value onto the algebraic manifold.
                    let mut y: Vect<N> = ys + z[i] + dz;
                    for k in 0..N {
                        y[k] *= D::Y_SCALE[k];
                    }
                    dae.project(&mut y);
                    for k in 0..N {
                        y[k] /= D::Y_SCALE[k];
                    }
                    let znew = y - ys;
                    norm = norm.max((znew - z[i]).amax());
                    z[i] = znew;
                }
                for i in 0..3 {
                    w[i] = z[0] * ti[i][0] + z[1] * ti[i][1] + z[2] * ti[i][2];
                }
            } else {
                for i in 0..3 {
                    w[i] += dw[i];
                    let dz = dw[0] * t[i][0] + dw[1] * t[i][1] + dw[2] * t[i][2];
                    z[i] += dz;
                    norm = norm.max(dz.amax());
                }
            }
            if !norm.is_finite() {
                return Err((StepFailure { residual: res }, z));
            }
            let converged = if it == 0 {
                norm <= self.opts.tol
            } else {
                let theta = norm / prev_norm;
                theta_max = theta_max.max(theta);
                if theta >= 0.99 && !refresh {
                    return Err((StepFailure { residual: res }, z));
                }
                theta < 1.0 && theta / (1.0 - theta) * norm <= self.opts.tol
            };
            if converged {
                if theta_max > self.opts.refresh_theta {
                    self.jac_stale = true;
                }
                self.z_prev = Some((z, h));
                return Ok(z[2]);
            }
            prev_norm = norm;
        }
        Err((StepFailure { residual: last_res }, z))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mat(a: [[f64; 3]; 3]) -> SMatrix<f64, 3, 3> {
        SMatrix::from_fn(|i, j| a[i][j])
    }

    #[test]
    fn transformation_diagonalises_a_inverse() {
        let a = mat(RADAU_A);
        let t = mat(RADAU_T);
        let ti = mat(RADAU_TI);
        assert!((ti * t - SMatrix::<f64, 3, 3>::identity()).amax() < 1e-14);
        let ainv = a.try_inverse().unwrap();
        let lam = ti * ainv * t;
        let (g, al, be) = radau_eigen();
        let expect = mat([[g, 0.0, 0.0], [0.0, al, -be], [0.0, be, al]]);
        assert!((lam - expect).amax() < 1e-12, "{lam}");
    }

    /// The linear index-1 DAE y' = -y + z, 0 = z - 2: exact y = 2 + (y0 - 2) e^-t.
    struct Lin;
    impl Dae<2> for Lin {
        const DIFFERENTIAL: [bool; 2] = [true, false];
        const Y_SCALE: [f64; 2] = [1.0, 1.0];
        const R_SCALE: [f64; 2] = [1.0, 1.0];
        fn residual(&self, y: &SVector<f64, 2>, out: &mut SVector<f64, 2>) {
            out[0] = -y[0] + y[1];
            out[1] = y[1] - 2.0;
        }
    }

    #[test]
    fn linear_dae_matches_exact_solution_with_inconsistent_start() {
        let mut s = Radau::<2>::new(NewtonOptions::default());
        let mut y = SVector::from([0.0, 0.0]); // z inconsistent on purpose
        for _ in 0..10 {
            s.step(&Lin, &mut y, 0.1).unwrap();
        }
        let exact = 2.0 - 2.0 * (-1.0f64).exp();
        assert!((y[0] - exact).abs() < 2e-9, "{} vs {exact}", y[0]);
        assert!((y[1] - 2.0).abs() < 1e-12);
    }

    #[test]
    fn order_five_on_linear_dae() {
        let exact = 2.0 - 2.0 * (-1.0f64).exp();
        let err = |n: u32| {
            let opts = NewtonOptions {
                tol: 1e-14,
                ..Default::default()
            };
            let mut s = Radau::<2>::new(opts);
            let mut y = SVector::from([0.0, 2.0]);
            for _ in 0..n {
                s.step(&Lin, &mut y, 1.0 / f64::from(n)).unwrap();
            }
            (y[0] - exact).abs()
        };
        let (e1, e2) = (err(5), err(10));
        let order = (e1 / e2).log2();
        assert!((4.8..5.3).contains(&order), "observed order {order}");
    }
}
