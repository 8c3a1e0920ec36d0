//! LU with partial pivoting for the integrator's small fixed-size systems (N = 6 per well),
//! real and complex.
//!
//! With nalgebra's general LU, its generic triangular solves and factorisation were half of
//! the plant's time (perf, bench trajectory). Here the factors live in a fixed array, the
//! loops have constant bounds, and the pivot of a complex column is chosen by |re| + |im|
//! (as RADAU5's DECC does) rather than the modulus: a pivot within a factor sqrt(2) of the
//! largest modulus, which is all partial pivoting needs.

use std::ops::{Mul, Sub};

use nalgebra::{Complex, SMatrix, SVector};

/// A scalar the factorisation works on.
pub trait LuScalar: Copy + Sub<Output = Self> + Mul<Output = Self> {
    /// Size used to choose pivots (any norm equivalent to the modulus).
    fn magnitude(self) -> f64;
    /// 1 / self.
    fn recip(self) -> Self;
    fn is_finite(self) -> bool;
}

impl LuScalar for f64 {
    #[inline(always)]
    fn magnitude(self) -> f64 {
        self.abs()
    }
    #[inline(always)]
    fn recip(self) -> Self {
        1.0 / self
    }
    #[inline(always)]
    fn is_finite(self) -> bool {
        f64::is_finite(self)
    }
}

impl LuScalar for Complex<f64> {
    #[inline(always)]
    fn magnitude(self) -> f64 {
        self.re.abs() + self.im.abs()
    }
    #[inline(always)]
    fn recip(self) -> Self {
        let d = 1.0 / self.norm_sqr();
        Complex::new(self.re * d, -self.im * d)
    }
    #[inline(always)]
    fn is_finite(self) -> bool {
        self.re.is_finite() && self.im.is_finite()
    }
}

/// `P A = L U` of an N x N matrix: L unit lower (below the diagonal of `lu`), U upper.
#[derive(Clone, Debug)]
pub struct SmallLu<T, const N: usize> {
    /// Row-major factors.
    lu: [[T; N]; N],
    /// Row `i` of `P A` is row `perm[i]` of `A`.
    perm: [usize; N],
    /// 1 / U_ii: the solves multiply (a complex division costs several multiplications).
    inv_diag: [T; N],
    invertible: bool,
}

impl<T: LuScalar, const N: usize> SmallLu<T, N> {
    /// Factorise `a`. A zero or non-finite pivot leaves the factors unusable
    /// (`is_invertible` false, `solve_mut` refuses).
    pub fn new(a: &SMatrix<T, N, N>) -> Self {
        let mut lu: [[T; N]; N] = std::array::from_fn(|i| std::array::from_fn(|j| a[(i, j)]));
        let mut perm: [usize; N] = std::array::from_fn(|i| i);
        let mut inv_diag: [T; N] = [lu[0][0]; N];
        let mut invertible = true;
        for k in 0..N {
            let mut p = k;
            let mut best = lu[k][k].magnitude();
            for (i, row) in lu.iter().enumerate().skip(k + 1) {
                let m = row[k].magnitude();
                if m > best {
                    best = m;
                    p = i;
                }
            }
            if !(best > 0.0 && best.is_finite()) {
                invertible = false;
                break;
            }
            if p != k {
                lu.swap(p, k);
                perm.swap(p, k);
            }
            let inv = lu[k][k].recip();
            inv_diag[k] = inv;
            let (upper, lower) = lu.split_at_mut(k + 1);
            let rk = &upper[k];
            for row in lower.iter_mut() {
                let f = row[k] * inv;
                row[k] = f;
                for j in k + 1..N {
                    row[j] = row[j] - f * rk[j];
                }
            }
        }
        SmallLu {
            lu,
            perm,
            inv_diag,
            invertible,
        }
    }

    /// Whether every pivot was non-zero and finite.
    pub fn is_invertible(&self) -> bool {
        self.invertible
    }

    /// Overwrite `b` with `A^-1 b`. False (and `b` unspecified) when the matrix was singular
    /// or the solution is not finite.
    pub fn solve_mut(&self, b: &mut SVector<T, N>) -> bool {
        if !self.invertible {
            return false;
        }
        let mut x: [T; N] = std::array::from_fn(|i| b[self.perm[i]]);
        for i in 1..N {
            let (done, rest) = x.split_at_mut(i);
            let mut s = rest[0];
            for (l, xj) in self.lu[i][..i].iter().zip(done.iter()) {
                s = s - *l * *xj;
            }
            rest[0] = s;
        }
        for i in (0..N).rev() {
            let (head, done) = x.split_at_mut(i + 1);
            let mut s = head[i];
            for (u, xj) in self.lu[i][i + 1..].iter().zip(done.iter()) {
                s = s - *u * *xj;
            }
            head[i] = s * self.inv_diag[i];
        }
        for (i, v) in x.iter().enumerate() {
            if !v.is_finite() {
                return false;
            }
            b[i] = *v;
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solves_a_real_system_that_needs_pivoting() {
        // A zero leading entry: without row exchanges the first pivot is 0.
        let a = SMatrix::<f64, 3, 3>::new(0.0, 2.0, 1.0, 1.0, 1.0, 0.0, 3.0, 0.0, 1.0);
        let x = SVector::<f64, 3>::new(1.0, -2.0, 0.5);
        let mut b = a * x;
        let lu = SmallLu::new(&a);
        assert!(lu.is_invertible() && lu.solve_mut(&mut b));
        assert!((b - x).amax() < 1e-14, "{b}");
    }

    #[test]
    fn solves_a_complex_system_like_nalgebra() {
        let a = SMatrix::<Complex<f64>, 4, 4>::from_fn(|i, j| {
            Complex::new(
                ((i * 7 + j * 3) % 5) as f64 - 2.0 + if i == j { 4.0 } else { 0.0 },
                ((i + 2 * j) % 3) as f64 - 1.0,
            )
        });
        let b = SVector::<Complex<f64>, 4>::from_fn(|i, _| Complex::new(i as f64, 1.0 - i as f64));
        let mut ours = b;
        assert!(SmallLu::new(&a).solve_mut(&mut ours));
        let theirs = a.lu().solve(&b).expect("invertible");
        assert!((ours - theirs).camax() < 1e-13, "{ours} vs {theirs}");
    }

    #[test]
    fn singular_and_non_finite_matrices_are_refused() {
        let a = SMatrix::<f64, 2, 2>::new(1.0, 2.0, 2.0, 4.0);
        let lu = SmallLu::new(&a);
        let mut b = SVector::<f64, 2>::new(1.0, 1.0);
        assert!(!lu.is_invertible() && !lu.solve_mut(&mut b));
        let a = SMatrix::<f64, 2, 2>::new(f64::NAN, 0.0, 0.0, 1.0);
        assert!(!SmallLu::new(&a).is_invertible());
    }
}
