//! Preconditioned conjugate gradients with pluggable preconditioners, and the Jacobi
//! preconditioner. Failures (cap reached, NaN/Inf, a non-SPD matrix) are typed errors.

use super::vector::{cg_update, dot, norm2, xpby};
use super::{Scalar, SegmentedMatrix, SparseError};
use rayon::prelude::*;

/// A symmetric positive definite approximation `M ≈ A`: `apply` computes `z = M⁻¹ r`.
pub trait Preconditioner {
    /// `z = M⁻¹ r` (both of the system's length).
    fn apply(&mut self, r: &[f64], z: &mut [f64]);

    /// `z = M⁻¹ r` and returns `r·z` (as [`dot`] sums it). A preconditioner that ends by
    /// copying its result into `z` can form the product in the same pass.
    fn apply_dot(&mut self, r: &[f64], z: &mut [f64]) -> f64 {
        self.apply(r, z);
        dot(r, z)
    }

    /// The system size the preconditioner was built for (`None`: any size). [`pcg`] checks it
    /// against the matrix before iterating.
    fn dimension(&self) -> Option<usize> {
        None
    }
}

/// No preconditioning: `z = r`.
#[derive(Clone, Copy, Debug, Default)]
pub struct Identity;

impl Preconditioner for Identity {
    fn apply(&mut self, r: &[f64], z: &mut [f64]) {
        z.copy_from_slice(r);
    }
}

/// Jacobi: `z = D⁻¹ r`.
#[derive(Clone, Debug)]
pub struct Jacobi {
    inv_diag: Vec<f64>,
}

impl Jacobi {
    /// Builds from the diagonal of `a`; a zero or negative diagonal entry is an error.
    pub fn new<T: Scalar>(a: &SegmentedMatrix<T>) -> Result<Self, SparseError> {
        Ok(Self {
            inv_diag: positive_inverse_diagonal(a)?,
        })
    }
}

impl Preconditioner for Jacobi {
    fn apply(&mut self, r: &[f64], z: &mut [f64]) {
        z.par_iter_mut()
            .zip(r.par_iter().zip(&self.inv_diag))
            .for_each(|(z, (r, d))| *z = r * d);
    }

    fn dimension(&self) -> Option<usize> {
        Some(self.inv_diag.len())
    }
}

/// `1 / a_ii`, or the error naming the first row whose diagonal is not positive.
pub(crate) fn positive_inverse_diagonal<T: Scalar>(
    a: &SegmentedMatrix<T>,
) -> Result<Vec<f64>, SparseError> {
    let d = a.diagonal()?;
    if let Some((row, &value)) = d.iter().enumerate().find(|(_, &v)| v.is_nan() || v <= 0.0) {
        return Err(if value < 0.0 {
            SparseError::NegativeDiagonal { row, value }
        } else if value == 0.0 {
            SparseError::ZeroDiagonal { row }
        } else {
            SparseError::NonFiniteEntry { row, col: row }
        });
    }
    Ok(d.iter().map(|v| 1.0 / v).collect())
}

/// Stopping rules of [`pcg`].
#[derive(Clone, Copy, Debug)]
pub struct PcgOptions {
    /// Stop when `|b - A x| <= rel_tol |b|`.
    pub rel_tol: f64,
    /// Give up (with [`SparseError::NotConverged`]) after this many iterations.
    pub max_iter: usize,
}

impl Default for PcgOptions {
    fn default() -> Self {
        Self {
            rel_tol: 1e-6,
            max_iter: 1000,
        }
    }
}

/// What a converged solve did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SolveReport {
    /// CG iterations (matrix products after the initial residual).
    pub iterations: usize,
    /// Final `|b - A x| / |b|` (the recurrence residual).
    pub relative_residual: f64,
    /// Always true in an `Ok` result; a solve that stops unconverged returns
    /// [`SparseError::NotConverged`].
    pub converged: bool,
}

/// Solves `A x = b` for SPD `A` by preconditioned CG, starting from the given `x`.
///
/// All vectors are f64; the matrix may store f32 or f64 (products accumulate in f64). Dot
/// products reduce in a fixed order, so the iterates are identical at any thread count.
pub fn pcg<T: Scalar, P: Preconditioner>(
    a: &SegmentedMatrix<T>,
    b: &[f64],
    x: &mut [f64],
    precond: &mut P,
    opts: &PcgOptions,
) -> Result<SolveReport, SparseError> {
    a.check_square()?;
    let n = a.num_rows();
    for (what, len) in [("right-hand side", b.len()), ("solution vector", x.len())] {
        if len != n {
            return Err(SparseError::DimensionMismatch {
                what,
                expected: n,
                got: len,
            });
        }
    }
    if let Some(m) = precond.dimension().filter(|&m| m != n) {
        return Err(SparseError::DimensionMismatch {
            what: "preconditioner",
            expected: n,
            got: m,
        });
    }
    positive_inverse_diagonal(a)?;
    let bnorm = norm2(b);
    if !bnorm.is_finite() {
        return Err(SparseError::NonFinite {
            iteration: 0,
            what: "right-hand side",
        });
    }
    if bnorm == 0.0 {
        x.iter_mut().for_each(|v| *v = 0.0);
        return Ok(SolveReport {
            iterations: 0,
            relative_residual: 0.0,
            converged: true,
        });
    }
    let mut r = b.to_vec();
    a.spmv_scaled(-1.0, x, 1.0, &mut r)?;
    let mut rel = norm2(&r) / bnorm;
    if !rel.is_finite() {
        return Err(SparseError::NonFinite {
            iteration: 0,
            what: "initial residual",
        });
    }
    if rel <= opts.rel_tol {
        return Ok(SolveReport {
            iterations: 0,
            relative_residual: rel,
            converged: true,
        });
    }
    let mut z = vec![0.0; n];
    let mut rz = precond.apply_dot(&r, &mut z);
    let mut p = z.clone();
    let mut q = vec![0.0; n];
    check_rz(rz, 0)?;
    for it in 1..=opts.max_iter {
        a.spmv(&p, &mut q)?;
        let pq = dot(&p, &q);
        if !pq.is_finite() {
            return Err(SparseError::NonFinite {
                iteration: it,
                what: "p.Ap",
            });
        }
        if pq <= 0.0 {
            return Err(SparseError::NotPositiveDefinite {
                iteration: it,
                p_ap: pq,
            });
        }
        let alpha = rz / pq;
        // x += α p, r -= α q and |r|² in one pass (bit for bit the three separate kernels).
        rel = cg_update(alpha, &p, &q, x, &mut r).sqrt() / bnorm;
        if !rel.is_finite() {
            return Err(SparseError::NonFinite {
                iteration: it,
                what: "residual",
            });
        }
        if rel <= opts.rel_tol {
            return Ok(SolveReport {
                iterations: it,
                relative_residual: rel,
                converged: true,
            });
        }
        let rz_new = precond.apply_dot(&r, &mut z);
        check_rz(rz_new, it)?;
        xpby(&z, rz_new / rz, &mut p);
        rz = rz_new;
    }
    Err(SparseError::NotConverged {
        iterations: opts.max_iter,
        relative_residual: rel,
        tolerance: opts.rel_tol,
    })
}

/// `r·M⁻¹r` must be finite and positive for an SPD preconditioner.
fn check_rz(rz: f64, iteration: usize) -> Result<(), SparseError> {
    if !rz.is_finite() {
        return Err(SparseError::NonFinite {
            iteration,
            what: "preconditioned residual",
        });
    }
    if rz <= 0.0 {
        return Err(SparseError::PreconditionerNotPositive { iteration, r_z: rz });
    }
    Ok(())
}
