//! Transpose, sparse matrix-matrix product and the Galerkin product `P^T A P`, all parallel
//! over output block rows: each block row is computed independently from read-only inputs,
//! so there are no locks and the result is the same at any thread count.

use super::matrix::RowParts;
use super::{Scalar, SegmentedMatrix, SparseError};
use rayon::prelude::*;

impl<T: Scalar> SegmentedMatrix<T> {
    /// `A^T`. The block structure is transposed with one counting pass over the stored blocks
    /// (a few per tile); the payloads, which hold the work, are transposed block by block in
    /// parallel over the output block rows.
    pub fn transpose(&self) -> SegmentedMatrix<T> {
        let nbr = self.rows.num_blocks();
        let nbc = self.cols.num_blocks();
        let mut start = vec![0usize; nbc + 1];
        for &c in &self.block_col {
            start[c as usize + 1] += 1;
        }
        for j in 0..nbc {
            start[j + 1] += start[j];
        }
        // For every output block (in output order): its source block row and block index.
        let mut fill = start.clone();
        let mut src = vec![(0u32, 0usize); self.block_col.len()];
        for i in 0..nbr {
            for b in self.block_row_ptr[i]..self.block_row_ptr[i + 1] {
                let j = self.block_col[b] as usize;
                src[fill[j]] = (i as u32, b);
                fill[j] += 1;
            }
        }
        let parts: Vec<RowParts<T>> = (0..nbc)
            .into_par_iter()
            .map(|j| {
                let nr = self.cols.size(j);
                let srcs = &src[start[j]..start[j + 1]];
                let total: usize = srcs
                    .iter()
                    .map(|&(_, b)| self.block_entry[b + 1] - self.block_entry[b])
                    .sum();
                let mut parts = RowParts::new();
                parts.local_ptr.reserve(srcs.len() * (nr + 1));
                parts.local_col.resize(total, 0);
                parts.values.resize(total, T::default());
                let mut base = 0usize;
                for &(i, b) in srcs {
                    let i = i as usize;
                    let blk = self.block(b, self.rows.size(i));
                    let n = blk.values.len();
                    let mut ptr = [0u16; 126];
                    for &c in blk.local_col {
                        ptr[c as usize + 1] += 1;
                    }
                    for r in 0..nr {
                        ptr[r + 1] += ptr[r];
                    }
                    parts.local_ptr.extend_from_slice(&ptr[..nr + 1]);
                    let lc = &mut parts.local_col[base..base + n];
                    let vs = &mut parts.values[base..base + n];
                    for r in 0..self.rows.size(i) {
                        let (cs, ws) = blk.row(r);
                        for (&c, &w) in cs.iter().zip(ws) {
                            let p = ptr[c as usize] as usize;
                            ptr[c as usize] += 1;
                            lc[p] = r as u8;
                            vs[p] = w;
                        }
                    }
                    parts.block_col.push(i as u32);
                    parts.block_nnz.push(n);
                    base += n;
                }
                parts
            })
            .collect();
        SegmentedMatrix::from_parts(self.cols.clone(), self.rows.clone(), parts)
    }

    /// `C = A B` (Gustavson's row-by-row product, in parallel over block rows of `A`, f64
    /// accumulation in a fixed order). The column partition of `A` must equal the row
    /// partition of `B`.
    pub fn spgemm(&self, b: &SegmentedMatrix<T>) -> Result<SegmentedMatrix<T>, SparseError> {
        if self.cols != b.rows {
            return Err(SparseError::DimensionMismatch {
                what: "SpGEMM: rows of B (the column partition of A must equal B's row partition)",
                expected: self.num_cols(),
                got: b.num_rows(),
            });
        }
        let parts: Vec<RowParts<T>> = (0..self.rows.num_blocks())
            .into_par_iter()
            .map_init(Scratch::default, |s, i| self.spgemm_block_row(b, i, s))
            .collect();
        Ok(SegmentedMatrix::from_parts(
            self.rows.clone(),
            b.cols.clone(),
            parts,
        ))
    }

    fn spgemm_block_row(&self, b: &SegmentedMatrix<T>, i: usize, s: &mut Scratch) -> RowParts<T> {
        let nr = self.rows.size(i);
        let a_blocks = self.block_row_ptr[i]..self.block_row_ptr[i + 1];
        // Symbolic phase on blocks: the output block columns.
        s.jcols.clear();
        for ab in a_blocks.clone() {
            let k = self.block_col[ab] as usize;
            s.jcols
                .extend_from_slice(&b.block_col[b.block_row_ptr[k]..b.block_row_ptr[k + 1]]);
        }
        s.jcols.sort_unstable();
        s.jcols.dedup();
        let m = s.jcols.len();
        s.soff.clear();
        s.soff.push(0);
        for &j in &s.jcols {
            s.soff
                .push(s.soff.last().unwrap() + b.cols.size(j as usize) as u32);
        }
        let width = *s.soff.last().unwrap() as usize;
        s.slot_of.clear();
        for (slot, w) in s.soff.windows(2).enumerate() {
            s.slot_of
                .extend(std::iter::repeat_n(slot as u32, (w[1] - w[0]) as usize));
        }
        if s.acc.len() < width {
            s.acc.resize(width, 0.0);
            s.mark.resize(width, u32::MAX);
        }
        // Every A block of this block row, and for each the B blocks it meets with their
        // accumulator column offsets (built once per block row, not per entry).
        let mut arefs = Vec::with_capacity(a_blocks.len());
        let mut brefs = Vec::new();
        let mut bstart = Vec::with_capacity(a_blocks.len() + 1);
        for ab in a_blocks.clone() {
            let k = self.block_col[ab] as usize;
            arefs.push(self.block(ab, nr));
            bstart.push(brefs.len());
            let nk = b.rows.size(k);
            for bb in b.block_row_ptr[k]..b.block_row_ptr[k + 1] {
                let slot = s.jcols.binary_search(&b.block_col[bb]).unwrap_or(0);
                brefs.push((s.soff[slot] as usize, b.block(bb, nk)));
            }
        }
        bstart.push(brefs.len());
        // Numeric phase, one local row at a time; entries are kept row-major in `tmp`.
        let Scratch {
            acc,
            mark,
            generation,
            list,
            tmp,
            row_start,
            ..
        } = &mut *s;
        tmp.clear();
        row_start.clear();
        for r in 0..nr {
            row_start.push(tmp.len());
            *generation = generation.wrapping_add(1);
            if *generation == u32::MAX {
                mark.iter_mut().for_each(|m| *m = u32::MAX);
                *generation = 0;
            }
            let gen = *generation;
            list.clear();
            for (ka, ablk) in arefs.iter().enumerate() {
                let (acs, avs) = ablk.row(r);
                let bs = &brefs[bstart[ka]..bstart[ka + 1]];
                for (&c, &v) in acs.iter().zip(avs) {
                    let v = v.to_f64();
                    let c = c as usize;
                    for (off, bblk) in bs {
                        let (e0, e1) = (bblk.local_ptr[c] as usize, bblk.local_ptr[c + 1] as usize);
                        for (&c2, &w) in bblk.local_col[e0..e1].iter().zip(&bblk.values[e0..e1]) {
                            let idx = off + c2 as usize;
                            let p = v * w.to_f64();
                            if mark[idx] != gen {
                                mark[idx] = gen;
                                acc[idx] = p;
                                list.push(idx as u32);
                            } else {
                                acc[idx] += p;
                            }
                        }
                    }
                }
            }
            list.sort_unstable();
            for &idx in list.iter() {
                tmp.push((idx, acc[idx as usize]));
            }
        }
        row_start.push(tmp.len());
        // Reorder row-major entries into block-major per-block CSR.
        let stride = nr + 1;
        s.counts.clear();
        s.counts.resize(m * stride, 0);
        for r in 0..nr {
            for &(idx, _) in &s.tmp[s.row_start[r]..s.row_start[r + 1]] {
                let slot = s.slot_of[idx as usize] as usize;
                s.counts[slot * stride + r + 1] += 1;
            }
        }
        let mut parts = RowParts::new();
        let mut base = vec![0usize; m + 1];
        for slot in 0..m {
            let c = &mut s.counts[slot * stride..(slot + 1) * stride];
            for r in 0..nr {
                c[r + 1] += c[r];
            }
            base[slot + 1] = base[slot] + c[nr] as usize;
        }
        let total = base[m];
        parts.local_col.resize(total, 0);
        parts.values.resize(total, T::default());
        s.cursor.clear();
        s.cursor.extend_from_slice(&s.counts);
        for r in 0..nr {
            for &(idx, v) in &s.tmp[s.row_start[r]..s.row_start[r + 1]] {
                let slot = s.slot_of[idx as usize] as usize;
                let cur = &mut s.cursor[slot * stride + r];
                let p = base[slot] + *cur as usize;
                *cur += 1;
                parts.local_col[p] = (idx - s.soff[slot]) as u8;
                parts.values[p] = T::from_f64(v);
            }
        }
        for slot in 0..m {
            let n = base[slot + 1] - base[slot];
            if n == 0 {
                continue;
            }
            parts.block_col.push(s.jcols[slot]);
            parts.block_nnz.push(n);
            parts
                .local_ptr
                .extend_from_slice(&s.counts[slot * stride..(slot + 1) * stride]);
        }
        parts
    }

    /// The Galerkin product `P^T A P` (with `self` = A), built from [`Self::transpose`] and two
    /// [`Self::spgemm`]s.
    pub fn galerkin(&self, p: &SegmentedMatrix<T>) -> Result<SegmentedMatrix<T>, SparseError> {
        let ap = self.spgemm(p)?;
        p.transpose().spgemm(&ap)
    }
}

/// Per-thread scratch of the SpGEMM (reused across block rows).
#[derive(Default)]
struct Scratch {
    jcols: Vec<u32>,
    soff: Vec<u32>,
    slot_of: Vec<u32>,
    acc: Vec<f64>,
    mark: Vec<u32>,
    generation: u32,
    list: Vec<u32>,
    tmp: Vec<(u32, f64)>,
    row_start: Vec<usize>,
    counts: Vec<u16>,
    cursor: Vec<u16>,
}
