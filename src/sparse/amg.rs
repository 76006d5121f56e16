//! Aggregation algebraic multigrid (smoothed or plain aggregation) used as a symmetric
//! V-cycle preconditioner for CG.
//!
//! Setup, level by level: aggregate the unknowns of every block (tile) in parallel from the
//! strong couplings inside the block; group neighbouring blocks (from the block sparsity) into
//! coarse blocks of at most 125 aggregates; the tentative prolongator `P0` maps each unknown
//! to its aggregate; smoothed aggregation uses `P = (I - ω D⁻¹A) P0` with `ω = 4 / (3 ρ)`
//! and `ρ` a power-iteration estimate of `ρ(D⁻¹A)`; the coarse operator is the Galerkin product
//! `Pᵀ A P` from the parallel SpGEMM. The coarsest level is solved by dense Cholesky.
//! The cycle smooths with damped Jacobi, the same number of sweeps before and after the coarse
//! correction, and restricts with `Pᵀ`, so the preconditioner is symmetric and CG stays valid.

use super::matrix::{RowParts, RowScratch};
use super::pcg::{positive_inverse_diagonal, Preconditioner};
use super::vector::{copy_dot, dot, for_each_block_mut, for_each_block_mut_with, norm2};
use super::{BlockPartition, Scalar, SegmentedMatrix, SparseError, MAX_BLOCK};
use rayon::prelude::*;
use std::borrow::Cow;

/// Settings of the aggregation multigrid.
#[derive(Clone, Copy, Debug)]
pub struct AmgOptions {
    /// Smoothed aggregation (true) or plain aggregation (false: `P = P0`).
    pub smoothed: bool,
    /// Strength threshold θ: `a_ij` couples strongly when `|a_ij| >= θ sqrt(a_ii a_jj)`.
    pub strength: f64,
    /// Damped Jacobi sweeps before and (as many) after the coarse correction.
    pub sweeps: usize,
    /// Jacobi damping as a fraction of `1 / ρ(D⁻¹A)` (power-iteration estimate).
    pub jacobi_weight: f64,
    /// Stop coarsening at or below this many unknowns and solve there directly.
    pub coarse_size: usize,
    /// Most levels, the coarsest included.
    pub max_levels: usize,
    /// Scale of the coarse-grid correction (over-correction, 0 < s < 2; 1 = none). Plain
    /// aggregation's piecewise-constant prolongator under-corrects smooth errors; scaling the
    /// correction by about 1.6 makes up most of it at no cost (Braess 1995's over-correction). In
    /// (0, 2) the coarse correction stays an A-norm contraction, so the cycle remains a
    /// symmetric positive definite preconditioner for CG.
    pub coarse_scale: f64,
}

impl Default for AmgOptions {
    fn default() -> Self {
        Self {
            smoothed: true,
            strength: 0.0,
            sweeps: 2,
            jacobi_weight: 4.0 / 3.0,
            coarse_size: 400,
            max_levels: 12,
            coarse_scale: 1.0,
        }
    }
}

impl AmgOptions {
    /// Plain aggregation with over-correction: for the pressure Poisson problem about 2.5-3×
    /// cheaper per solve than smoothed aggregation (a third of its setup; about twice its
    /// iterations, each cheaper, since `P` has one entry per row). See docs/sparse.md.
    pub fn plain_over_corrected() -> Self {
        Self {
            smoothed: false,
            coarse_scale: 1.6,
            ..Self::default()
        }
    }
}

/// Largest coarsest level that is factorised densely.
const MAX_DENSE: usize = 4000;

struct Level<'a, T: Scalar> {
    /// The level's operator: the finest is the caller's matrix, borrowed (a copy would cost
    /// its bytes twice over, once copied and once for its own band form).
    a: Cow<'a, SegmentedMatrix<T>>,
    inv_diag: Vec<f64>,
    omega: f64,
    p: SegmentedMatrix<T>,
    r: SegmentedMatrix<T>,
}

struct Work {
    x: Vec<f64>,
    b: Vec<f64>,
    t: Vec<f64>,
}

/// The aggregation AMG V-cycle preconditioner; it borrows the finest operator.
pub struct AmgPreconditioner<'a, T: Scalar> {
    levels: Vec<Level<'a, T>>,
    coarse: DenseCholesky,
    coarse_nnz: usize,
    work: Vec<Work>,
    sweeps: usize,
    coarse_scale: f64,
}

impl<'a, T: Scalar> AmgPreconditioner<'a, T> {
    /// Builds the hierarchy for the SPD matrix `a`.
    pub fn new(a: &'a SegmentedMatrix<T>, opts: &AmgOptions) -> Result<Self, SparseError> {
        Self::build(Cow::Borrowed(a), opts)
    }

    /// Builds the hierarchy of `a` with every level stored in `T`, say f32 for an f64 system:
    /// each cycle then streams half the matrix bytes (the matrices are most of what a cycle
    /// reads), while CG keeps multiplying by `a` itself. The preconditioner only has to be a
    /// fixed symmetric positive definite operator, which the rounded one still is.
    pub fn converted<U: Scalar>(
        a: &SegmentedMatrix<U>,
        opts: &AmgOptions,
    ) -> Result<AmgPreconditioner<'static, T>, SparseError> {
        a.check_square()?;
        AmgPreconditioner::build(Cow::Owned(a.convert::<T>()), opts)
    }

    fn build(a: Cow<'a, SegmentedMatrix<T>>, opts: &AmgOptions) -> Result<Self, SparseError> {
        a.check_square()?;
        if !(opts.coarse_scale > 0.0 && opts.coarse_scale < 2.0) {
            return Err(SparseError::BadOption {
                name: "coarse_scale",
                why: format!(
                    "must lie in (0, 2) for the cycle to stay positive definite, got {}",
                    opts.coarse_scale
                ),
            });
        }
        let mut levels = Vec::new();
        let mut cur = a;
        while cur.num_rows() > opts.coarse_size && levels.len() + 1 < opts.max_levels {
            let inv_diag = positive_inverse_diagonal(&cur)?;
            let rho = spectral_radius(&cur, &inv_diag)?;
            let (p0, aggregation) = tentative_prolongator(&cur, &inv_diag, opts.strength)?;
            if p0.num_cols() as f64 > 0.9 * cur.num_rows() as f64 {
                break;
            }
            let (p, r, coarse) = if opts.smoothed {
                let p = jacobi_smoothing_matrix(&cur, &inv_diag, 4.0 / (3.0 * rho)).spgemm(&p0)?;
                let r = p.transpose();
                let ap = cur.spgemm(&p)?;
                let coarse = r.spgemm(&ap)?;
                (p, r, coarse)
            } else {
                // P0 has one unit entry per row: Pᵀ A P sums A over pairs of aggregates.
                let coarse = aggregated_galerkin(&cur, &aggregation);
                let r = p0.transpose();
                (p0, r, coarse)
            };
            let omega = opts.jacobi_weight / rho;
            levels.push(Level {
                a: cur,
                inv_diag,
                omega,
                p,
                r,
            });
            cur = Cow::Owned(coarse);
        }
        if cur.num_rows() > MAX_DENSE {
            return Err(SparseError::CoarseningStalled {
                level: levels.len(),
                size: cur.num_rows(),
            });
        }
        let coarse = DenseCholesky::new(&cur, levels.len())?;
        let mut work: Vec<Work> = levels
            .iter()
            .map(|l| {
                let n = l.a.num_rows();
                Work {
                    x: vec![0.0; n],
                    b: vec![0.0; n],
                    t: vec![0.0; n],
                }
            })
            .collect();
        let n = cur.num_rows();
        work.push(Work {
            x: vec![0.0; n],
            b: vec![0.0; n],
            t: Vec::new(),
        });
        // The finest level's right-hand side is the caller's vector (see `cycle`).
        work[0].b = Vec::new();
        Ok(Self {
            levels,
            coarse,
            coarse_nnz: cur.nnz(),
            work,
            sweeps: opts.sweeps.max(1),
            coarse_scale: opts.coarse_scale,
        })
    }

    /// Unknowns per level, finest first.
    pub fn level_sizes(&self) -> Vec<usize> {
        let mut s: Vec<usize> = self.levels.iter().map(|l| l.a.num_rows()).collect();
        s.push(self.coarse.n);
        s
    }

    /// Sum of the stored entries of all level operators over those of the finest.
    pub fn operator_complexity(&self) -> f64 {
        let total: usize = self.levels.iter().map(|l| l.a.nnz()).sum::<usize>() + self.coarse_nnz;
        let fine = self
            .levels
            .first()
            .map(|l| l.a.nnz())
            .unwrap_or(self.coarse_nnz);
        total as f64 / fine.max(1) as f64
    }

    /// One V-cycle from level `l` down for the right-hand side `b` (the caller's residual at
    /// the finest level, read in place; below, the level's own `Work::b`), leaving the
    /// result in `work[0].x`.
    fn cycle(&self, l: usize, b: &[f64], work: &mut [Work]) {
        if l == self.levels.len() {
            self.coarse.solve(b, &mut work[0].x);
            return;
        }
        let lv = &self.levels[l];
        let (here, below) = work.split_first_mut().expect("one work set per level");
        // Pre-smoothing from x = 0: the first sweep is x = ω D⁻¹ b.
        here.x
            .par_iter_mut()
            .zip(b.par_iter().zip(&lv.inv_diag))
            .for_each(|(x, (b, d))| *x = lv.omega * d * b);
        for _ in 1..self.sweeps {
            jacobi_sweep(lv, b, &here.x, &mut here.t);
            std::mem::swap(&mut here.x, &mut here.t);
        }
        // Coarse correction with the residual restricted by Pᵀ.
        lv.a.residual(b, &here.x, &mut here.t)
            .expect("level sizes agree");
        // Taken out for the recursion, which reads it while it writes the levels below.
        let mut bc = std::mem::take(&mut below[0].b);
        lv.r.spmv(&here.t, &mut bc).expect("level sizes agree");
        self.cycle(l + 1, &bc, below);
        below[0].b = bc;
        lv.p.spmv_scaled(self.coarse_scale, &below[0].x, 1.0, &mut here.x)
            .expect("level sizes agree");
        for _ in 0..self.sweeps {
            jacobi_sweep(lv, b, &here.x, &mut here.t);
            std::mem::swap(&mut here.x, &mut here.t);
        }
    }
}

impl<T: Scalar> Preconditioner for AmgPreconditioner<'_, T> {
    fn apply(&mut self, r: &[f64], z: &mut [f64]) {
        let mut work = std::mem::take(&mut self.work);
        self.cycle(0, r, &mut work);
        z.copy_from_slice(&work[0].x);
        self.work = work;
    }

    fn apply_dot(&mut self, r: &[f64], z: &mut [f64]) -> f64 {
        let mut work = std::mem::take(&mut self.work);
        self.cycle(0, r, &mut work);
        let rz = copy_dot(&work[0].x, r, z);
        self.work = work;
        rz
    }

    fn dimension(&self) -> Option<usize> {
        self.work.first().map(|w| w.x.len())
    }
}

/// `x_new = x + ω D⁻¹ (b - A x)`.
fn jacobi_sweep<T: Scalar>(lv: &Level<'_, T>, b: &[f64], x: &[f64], x_new: &mut [f64]) {
    let part = lv.a.row_partition();
    let bands = lv.a.bands();
    let f = |i, out: &mut [f64], scratch: &mut RowScratch| {
        let acc = lv.a.block_row_times(bands, i, x, scratch);
        let o = part.offset(i);
        for (k, (y, s)) in out.iter_mut().zip(acc.iter()).enumerate() {
            *y = x[o + k] + lv.omega * lv.inv_diag[o + k] * (b[o + k] - s);
        }
    };
    for_each_block_mut_with(part.offsets(), x_new, &RowScratch::new, &f);
}

/// Estimate of `ρ(D⁻¹A)` by power iteration with the Rayleigh quotient `xᵀAx / xᵀDx`, from a
/// fixed pseudo-random start vector (so the estimate does not depend on the thread count).
fn spectral_radius<T: Scalar>(
    a: &SegmentedMatrix<T>,
    inv_diag: &[f64],
) -> Result<f64, SparseError> {
    let n = a.num_rows();
    let mut x: Vec<f64> = (0..n)
        .map(|i| {
            let h = (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
            0.5 + ((h >> 40) as f64) / (1u64 << 24) as f64
        })
        .collect();
    let mut y = vec![0.0; n];
    let mut rho = 0.0;
    for _ in 0..POWER_STEPS {
        a.spmv(&x, &mut y)?;
        let xax = dot(&x, &y);
        let xdx: f64 = dot_weighted(&x, inv_diag);
        rho = xax / xdx;
        y.par_iter_mut().zip(inv_diag).for_each(|(y, d)| *y *= d);
        let s = 1.0 / norm2(&y).max(f64::MIN_POSITIVE);
        x.par_iter_mut().zip(&y).for_each(|(x, y)| *x = y * s);
    }
    Ok(rho)
}

const POWER_STEPS: usize = 15;

/// `sum_i x_i² / d_i` with `d = 1 / inv_diag`, fixed order.
fn dot_weighted(x: &[f64], inv_diag: &[f64]) -> f64 {
    const CHUNK: usize = 4096;
    let partial: Vec<f64> = x
        .par_chunks(CHUNK)
        .zip(inv_diag.par_chunks(CHUNK))
        .map(|(x, d)| x.iter().zip(d).map(|(x, d)| x * (x / d)).sum::<f64>())
        .collect();
    partial.iter().sum()
}

/// `I - ω D⁻¹ A` with the sparsity of `A` (whose diagonal is stored, being positive).
fn jacobi_smoothing_matrix<T: Scalar>(
    a: &SegmentedMatrix<T>,
    inv_diag: &[f64],
    omega: f64,
) -> SegmentedMatrix<T> {
    let mut s = a.clone();
    // Built before the parallel loop, whose blocks read it.
    a.local_ptr();
    let part = a.row_partition();
    let row_entries: Vec<usize> = (0..=part.num_blocks())
        .map(|i| a.block_entry[a.block_row_ptr[i]])
        .collect();
    for_each_block_mut(&row_entries, &mut s.values, &|i, vals: &mut [T]| {
        let (nr, o) = (part.size(i), part.offset(i));
        for b in a.block_row_ptr[i]..a.block_row_ptr[i + 1] {
            let blk = a.block(b, nr);
            let e0 = a.block_entry[b] - row_entries[i];
            for r in 0..nr {
                let d = inv_diag[o + r];
                for k in blk.local_ptr[r] as usize..blk.local_ptr[r + 1] as usize {
                    let diag = blk.col_block == i && blk.local_col[k] as usize == r;
                    let v = blk.values[k].to_f64();
                    vals[e0 + k] = T::from_f64(if diag { 1.0 } else { 0.0 } - omega * d * v);
                }
            }
        }
    });
    s
}

/// The aggregates of one level, as the tentative prolongator `P0` maps them.
struct Aggregation {
    /// Coarse block of every fine block.
    group: Vec<u32>,
    /// Fine blocks of every coarse block, in increasing order.
    members: Vec<Vec<usize>>,
    /// Local index in its coarse block of every fine unknown's aggregate ([`ISOLATED`]: none).
    local: Vec<u8>,
    coarse: BlockPartition,
}

/// Aggregates every block in parallel, groups blocks into coarse blocks and returns `P0` and
/// the aggregates.
fn tentative_prolongator<T: Scalar>(
    a: &SegmentedMatrix<T>,
    inv_diag: &[f64],
    theta: f64,
) -> Result<(SegmentedMatrix<T>, Aggregation), SparseError> {
    let part = a.row_partition();
    let nb = part.num_blocks();
    // Built before the parallel loop, whose blocks read it.
    a.local_ptr();
    let aggs: Vec<(Vec<u8>, usize)> = (0..nb)
        .into_par_iter()
        .map(|i| aggregate_block(a, inv_diag, theta, i))
        .collect();
    // Group neighbouring blocks (block sparsity graph) into coarse blocks of <= 125 aggregates.
    let count = |i: usize| aggs[i].1;
    let mut group = vec![usize::MAX; nb];
    let mut groups: Vec<Vec<usize>> = Vec::new();
    let neighbours = |i: usize| {
        a.block_col[a.block_row_ptr[i]..a.block_row_ptr[i + 1]]
            .iter()
            .map(|&c| c as usize)
            .filter(move |&c| c != i)
    };
    for pass in 0..2 {
        for i in 0..nb {
            if group[i] != usize::MAX {
                continue;
            }
            if pass == 0 && neighbours(i).any(|j| group[j] != usize::MAX) {
                continue;
            }
            let g = groups.len();
            let mut members = vec![i];
            let mut size = count(i);
            group[i] = g;
            for j in neighbours(i) {
                if group[j] == usize::MAX && size + count(j) <= MAX_BLOCK {
                    group[j] = g;
                    size += count(j);
                    members.push(j);
                }
            }
            groups.push(members);
        }
    }
    let mut base = vec![0usize; nb];
    let mut sizes = Vec::with_capacity(groups.len());
    for members in &groups {
        let mut s = 0;
        for &m in members {
            base[m] = s;
            s += count(m);
        }
        sizes.push(s);
    }
    let coarse = BlockPartition::from_sizes(&sizes)?;
    let p0 = SegmentedMatrix::assemble(part, &coarse, |i, asm| {
        for (r, &g) in aggs[i].0.iter().enumerate() {
            if g != ISOLATED {
                asm.add_local(r, group[i], base[i] + g as usize, 1.0)?;
            }
        }
        Ok(())
    })?;
    let mut local = vec![ISOLATED; part.len()];
    for_each_block_mut(part.offsets(), &mut local, &|i, out: &mut [u8]| {
        for (o, &g) in out.iter_mut().zip(&aggs[i].0) {
            if g != ISOLATED {
                *o = (base[i] + g as usize) as u8;
            }
        }
    });
    for members in groups.iter_mut() {
        members.sort_unstable();
    }
    let aggregation = Aggregation {
        group: group.iter().map(|&g| g as u32).collect(),
        members: groups,
        local,
        coarse,
    };
    Ok((p0, aggregation))
}

/// The Galerkin product `P0ᵀ A P0` of plain aggregation, straight from the aggregates: entry
/// (a, b) sums `A` over the fine rows of aggregate `a` and the columns of aggregate `b`. In
/// parallel over coarse block rows, with no SpGEMM plan and no `A P0` stored.
///
/// The same matrix bit for bit as `P0ᵀ (A P0)` from two [`SegmentedMatrix::spgemm`]s (tested
/// in `tests/sparse.rs`), whose sums it reproduces term by term: every fine row's sum per
/// aggregate in increasing column (that row of `A P0`, rounded to `T`), then those sums
/// over the aggregate's fine rows in increasing order, from 0.0, in f64.
fn aggregated_galerkin<T: Scalar>(a: &SegmentedMatrix<T>, agg: &Aggregation) -> SegmentedMatrix<T> {
    let part = a.row_partition();
    let coarse = &agg.coarse;
    // Built before the parallel loop, whose blocks read it.
    a.local_ptr();
    let parts: Vec<RowParts<T>> = (0..coarse.num_blocks())
        .into_par_iter()
        .map(|g| {
            let nr = coarse.size(g);
            let members = &agg.members[g];
            // The coarse column blocks this block row meets, sorted: the slots of the
            // accumulator; and the slot of every stored block of the members.
            let mut cbs: Vec<u32> = Vec::new();
            for &i in members {
                let cols = &a.block_col[a.block_row_ptr[i]..a.block_row_ptr[i + 1]];
                cbs.extend(cols.iter().map(|&j| agg.group[j as usize]));
            }
            cbs.sort_unstable();
            cbs.dedup();
            let mut slot_of = Vec::new();
            let mut slot_start = Vec::with_capacity(members.len() + 1);
            for &i in members {
                slot_start.push(slot_of.len());
                let cols = &a.block_col[a.block_row_ptr[i]..a.block_row_ptr[i + 1]];
                slot_of.extend(
                    cols.iter()
                        .map(|&j| cbs.binary_search(&agg.group[j as usize]).unwrap_or(0) as u32),
                );
            }
            // The fine rows of every coarse row (member, local row), in increasing fine
            // order: members are sorted and their rows run in order.
            let mut start = vec![0u32; nr + 1];
            for &i in members {
                for &l in &agg.local[part.range(i)] {
                    if l != ISOLATED {
                        start[l as usize + 1] += 1;
                    }
                }
            }
            for k in 0..nr {
                start[k + 1] += start[k];
            }
            let mut fine = vec![(0u32, 0u8); start[nr] as usize];
            let mut fill = start.clone();
            for (m, &i) in members.iter().enumerate() {
                for (r, &l) in agg.local[part.range(i)].iter().enumerate() {
                    if l != ISOLATED {
                        fine[fill[l as usize] as usize] = (m as u32, r as u8);
                        fill[l as usize] += 1;
                    }
                }
            }
            // Accumulator per (slot, coarse local column) with the entries it holds.
            let mut acc = vec![0.0f64; cbs.len() << 7];
            let mut held = vec![false; cbs.len() << 7];
            let mut touched: Vec<u32> = Vec::new();
            let mut row: Vec<(u32, f64)> = Vec::new();
            // (slot, coarse row, coarse column, value), row by row.
            let mut out: Vec<(u32, u8, u8, T)> = Vec::new();
            for c in 0..nr {
                for &(m, r) in &fine[start[c] as usize..start[c + 1] as usize] {
                    let i = members[m as usize];
                    let slots = &slot_of[slot_start[m as usize]..];
                    // This fine row of `A P0`: its sum per aggregate, in increasing column.
                    row.clear();
                    for (q, blk) in a.block_row(i).enumerate() {
                        let o = part.offset(blk.col_block);
                        let (cs, vs) = blk.row(r as usize);
                        for (&col, &v) in cs.iter().zip(vs) {
                            let l = agg.local[o + col as usize];
                            if l == ISOLATED {
                                continue;
                            }
                            let key = slots[q] << 7 | l as u32;
                            match row.iter_mut().find(|e| e.0 == key) {
                                Some(e) => e.1 += v.to_f64(),
                                None => row.push((key, 0.0 + v.to_f64())),
                            }
                        }
                    }
                    for &(key, s) in &row {
                        let k = key as usize;
                        if !held[k] {
                            held[k] = true;
                            touched.push(key);
                        }
                        acc[k] += T::from_f64(s).to_f64();
                    }
                }
                touched.sort_unstable();
                for &key in &touched {
                    let k = key as usize;
                    out.push((key >> 7, c as u8, (key & 0x7f) as u8, T::from_f64(acc[k])));
                    acc[k] = 0.0;
                    held[k] = false;
                }
                touched.clear();
            }
            // Block by block (stable by slot: rows stay in order within a block).
            let mut count = vec![0usize; cbs.len() + 1];
            for e in &out {
                count[e.0 as usize + 1] += 1;
            }
            for k in 0..cbs.len() {
                count[k + 1] += count[k];
            }
            let mut sorted = vec![(0u8, 0u8, T::default()); out.len()];
            let mut fill = count.clone();
            for &(sl, r, c, v) in &out {
                sorted[fill[sl as usize]] = (r, c, v);
                fill[sl as usize] += 1;
            }
            let mut rp = RowParts::new();
            for (sl, &cb) in cbs.iter().enumerate() {
                let block = &sorted[count[sl]..count[sl + 1]];
                if block.is_empty() {
                    continue;
                }
                rp.block_col.push(cb);
                rp.block_nnz.push(block.len());
                let mut ptr = vec![0u16; nr + 1];
                for &(r, c, v) in block {
                    ptr[r as usize + 1] += 1;
                    rp.local_col.push(c);
                    rp.values.push(v);
                }
                for k in 0..nr {
                    ptr[k + 1] += ptr[k];
                }
                rp.local_ptr.extend_from_slice(&ptr);
            }
            rp
        })
        .collect();
    SegmentedMatrix::from_parts(coarse.clone(), coarse.clone(), parts)
}

/// Marks an unknown without an aggregate (no off-diagonal coupling at all).
const ISOLATED: u8 = u8::MAX - 1;
/// Temporary mark during aggregation.
const COUPLED: u8 = u8::MAX - 2;

/// Greedy aggregation of the unknowns of block `i` over the strong couplings inside the
/// block: roots with untouched neighbourhoods first, then stragglers join a neighbouring
/// aggregate, then the rest form new aggregates. Returns each unknown's aggregate and the count.
fn aggregate_block<T: Scalar>(
    a: &SegmentedMatrix<T>,
    inv_diag: &[f64],
    theta: f64,
    i: usize,
) -> (Vec<u8>, usize) {
    const NONE: u8 = u8::MAX;
    let part = a.row_partition();
    let nr = part.size(i);
    let o = part.offset(i);
    let mut adj: Vec<Vec<(u8, f64)>> = vec![Vec::new(); nr];
    if let Some(blk) = a.block_row(i).find(|b| b.col_block == i) {
        for (r, list) in adj.iter_mut().enumerate() {
            let (cs, vs) = blk.row(r);
            for (&c, &v) in cs.iter().zip(vs) {
                let v = v.to_f64().abs();
                let scale = (inv_diag[o + r] * inv_diag[o + c as usize]).sqrt();
                if c as usize != r && v > 0.0 && v * scale >= theta {
                    list.push((c, v * scale));
                }
            }
        }
    }
    let mut agg = vec![NONE; nr];
    // A row without any off-diagonal entry is solved exactly by its diagonal: it gets no
    // aggregate (a zero row of P) and is left to the smoother, so decoupled unknowns (say
    // isolated liquid cells) do not pile up on the coarse levels.
    for blk in a.block_row(i) {
        for (r, g) in agg.iter_mut().enumerate() {
            let (cs, vs) = blk.row(r);
            if cs
                .iter()
                .zip(vs)
                .any(|(&c, &v)| v.to_f64() != 0.0 && (blk.col_block != i || c as usize != r))
            {
                *g = COUPLED;
            }
        }
    }
    for g in agg.iter_mut() {
        *g = if *g == COUPLED { NONE } else { ISOLATED };
    }
    let mut k = 0u8;
    for r in 0..nr {
        if agg[r] == NONE && adj[r].iter().all(|&(c, _)| agg[c as usize] == NONE) {
            agg[r] = k;
            for &(c, _) in &adj[r] {
                agg[c as usize] = k;
            }
            k += 1;
        }
    }
    let phase1 = agg.clone();
    for r in 0..nr {
        if agg[r] == NONE {
            let best = adj[r]
                .iter()
                .filter(|&&(c, _)| phase1[c as usize] != NONE)
                .fold(None, |best: Option<(u8, f64)>, &(c, s)| match best {
                    Some((_, bs)) if bs >= s => best,
                    _ => Some((phase1[c as usize], s)),
                });
            if let Some((g, _)) = best {
                agg[r] = g;
            }
        }
    }
    for r in 0..nr {
        if agg[r] == NONE {
            agg[r] = k;
            for &(c, _) in &adj[r] {
                if agg[c as usize] == NONE {
                    agg[c as usize] = k;
                }
            }
            k += 1;
        }
    }
    (agg, k as usize)
}

/// Dense Cholesky factor of the coarsest operator.
struct DenseCholesky {
    n: usize,
    l: Vec<f64>,
}

impl DenseCholesky {
    fn new<T: Scalar>(a: &SegmentedMatrix<T>, level: usize) -> Result<Self, SparseError> {
        let n = a.num_rows();
        let mut l = a.to_dense();
        for j in 0..n {
            let mut d = l[j * n + j];
            for k in 0..j {
                d -= l[j * n + k] * l[j * n + k];
            }
            if d.is_nan() || d <= 0.0 {
                return Err(SparseError::CoarseNotPositiveDefinite {
                    level,
                    row: j,
                    pivot: d,
                });
            }
            let d = d.sqrt();
            l[j * n + j] = d;
            for i in j + 1..n {
                let mut s = l[i * n + j];
                for k in 0..j {
                    s -= l[i * n + k] * l[j * n + k];
                }
                l[i * n + j] = s / d;
            }
        }
        Ok(Self { n, l })
    }

    fn solve(&self, b: &[f64], x: &mut [f64]) {
        let n = self.n;
        for i in 0..n {
            let row = &self.l[i * n..i * n + i];
            let s = b[i] - row.iter().zip(&x[..i]).map(|(l, x)| l * x).sum::<f64>();
            x[i] = s / self.l[i * n + i];
        }
        for i in (0..n).rev() {
            let s = x[i]
                - (i + 1..n)
                    .zip(&x[i + 1..n])
                    .map(|(k, x)| self.l[k * n + i] * x)
                    .sum::<f64>();
            x[i] = s / self.l[i * n + i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sparse::TiledGrid;

    /// `D A D` for a pseudo-random positive diagonal `D`: SPD with entries that are not
    /// integers, so that a changed summation order would show in the low bits.
    fn scaled<T: Scalar>(a: &SegmentedMatrix<T>) -> SegmentedMatrix<T> {
        let part = a.row_partition();
        let d: Vec<f64> = (0..a.num_rows())
            .map(|i| 0.5 + ((i as u64 * 0x9E37_79B9_7F4A_7C15) >> 40) as f64 / (1u64 << 24) as f64)
            .collect();
        SegmentedMatrix::assemble(part, part, |i, asm| {
            for blk in a.block_row(i) {
                let (oi, oj) = (part.offset(i), part.offset(blk.col_block));
                for r in 0..part.size(i) {
                    let (cs, vs) = blk.row(r);
                    for (&c, &v) in cs.iter().zip(vs) {
                        let w = v.to_f64() * d[oi + r] * d[oj + c as usize];
                        asm.add_local(r, blk.col_block, c as usize, w)?;
                    }
                }
            }
            Ok(())
        })
        .unwrap()
    }

    fn assert_same<T: Scalar>(got: &SegmentedMatrix<T>, want: &SegmentedMatrix<T>) {
        assert_eq!(got.row_partition(), want.row_partition());
        assert_eq!(got.col_partition(), want.col_partition());
        assert_eq!(got.block_row_ptr, want.block_row_ptr);
        assert_eq!(got.block_col, want.block_col);
        assert_eq!(got.block_entry, want.block_entry);
        assert_eq!(got.local_ptr(), want.local_ptr());
        assert_eq!(got.local_col, want.local_col);
        assert_eq!(got.local_row, want.local_row);
        let bits = |m: &SegmentedMatrix<T>| -> Vec<u64> {
            m.values.iter().map(|v| v.to_f64().to_bits()).collect()
        };
        assert_eq!(bits(got), bits(want));
    }

    /// The direct plain-aggregation Galerkin product is `P0ᵀ (A P0)` from the SpGEMM bit for
    /// bit, on the finest level (trimmed boundary tiles) and on the next, whose blocks are
    /// groups of tiles with longer rows.
    fn galerkin_matches_spgemm<T: Scalar>() {
        let mut a = scaled(
            &TiledGrid::new(23)
                .unwrap()
                .poisson_dirichlet::<T>()
                .unwrap(),
        );
        for level in 0..2 {
            let inv_diag = positive_inverse_diagonal(&a).unwrap();
            let (p0, agg) = tentative_prolongator(&a, &inv_diag, 0.0).unwrap();
            assert!(p0.num_cols() < a.num_rows() / 4, "level {level} coarsens");
            let direct = aggregated_galerkin(&a, &agg);
            let product = p0.transpose().spgemm(&a.spgemm(&p0).unwrap()).unwrap();
            assert_same(&direct, &product);
            a = direct;
        }
    }

    #[test]
    fn aggregated_galerkin_equals_the_spgemm_product_f64() {
        galerkin_matches_spgemm::<f64>();
    }

    #[test]
    fn aggregated_galerkin_equals_the_spgemm_product_f32() {
        galerkin_matches_spgemm::<f32>();
    }
}
