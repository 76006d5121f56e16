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
        // Output layout, known before any payload is touched.
        let rows_t = self.cols.clone();
        let cols_t = self.rows.clone();
        let nnzb = self.block_col.len();
        let mut block_col = Vec::with_capacity(nnzb);
        let mut block_entry = Vec::with_capacity(nnzb + 1);
        let mut block_lptr = Vec::with_capacity(nnzb + 1);
        block_entry.push(0);
        block_lptr.push(0);
        for j in 0..nbc {
            for &(i, b) in &src[start[j]..start[j + 1]] {
                block_col.push(i);
                let n = self.block_entry[b + 1] - self.block_entry[b];
                block_entry.push(block_entry.last().unwrap() + n);
                block_lptr.push(block_lptr.last().unwrap() + rows_t.size(j) + 1);
            }
        }
        let entry_row: Vec<usize> = start.iter().map(|&s| block_entry[s]).collect();
        let lptr_row: Vec<usize> = start.iter().map(|&s| block_lptr[s]).collect();
        let mut local_ptr = vec![0u16; block_lptr[nnzb]];
        let mut local_col = vec![0u8; block_entry[nnzb]];
        let mut local_row = vec![0u8; block_entry[nnzb]];
        let mut values = vec![T::default(); block_entry[nnzb]];
        let out = OutRows {
            local_ptr: &mut local_ptr,
            local_col: &mut local_col,
            local_row: &mut local_row,
            values: &mut values,
        };
        out.for_each(&lptr_row, &entry_row, 0, nbc, 0, 0, &|j, o| {
            let nr = rows_t.size(j);
            let mut base = 0usize;
            for (q, &(i, b)) in src[start[j]..start[j + 1]].iter().enumerate() {
                let i = i as usize;
                let blk = self.block(b, self.rows.size(i));
                let n = blk.values.len();
                let ptr = &mut o.local_ptr[q * (nr + 1)..(q + 1) * (nr + 1)];
                for &c in blk.local_col {
                    ptr[c as usize + 1] += 1;
                }
                for r in 0..nr {
                    ptr[r + 1] += ptr[r];
                }
                let mut next = [0u16; 126];
                next[..nr + 1].copy_from_slice(ptr);
                let lc = &mut o.local_col[base..base + n];
                let lr = &mut o.local_row[base..base + n];
                let vs = &mut o.values[base..base + n];
                let e0 = self.block_entry[b];
                let src_rows = &self.local_row[e0..e0 + n];
                for ((&r, &c), &w) in src_rows.iter().zip(blk.local_col).zip(blk.values) {
                    let slot = &mut next[c as usize];
                    let p = *slot as usize;
                    *slot += 1;
                    if let (Some(lc), Some(lr), Some(vs)) =
                        (lc.get_mut(p), lr.get_mut(p), vs.get_mut(p))
                    {
                        *lc = r;
                        *lr = c;
                        *vs = w;
                    }
                }
                base += n;
            }
        });
        SegmentedMatrix {
            rows: rows_t,
            cols: cols_t,
            block_row_ptr: start,
            block_col,
            block_entry,
            block_lptr,
            local_ptr,
            local_col,
            local_row,
            values,
        }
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
        // Merged rows address a block by a 24-bit position in its block row.
        if let Some(k) = (0..b.rows.num_blocks())
            .find(|&k| b.block_row_ptr[k + 1] - b.block_row_ptr[k] >= 1 << 24)
        {
            return Err(SparseError::IndexOutOfRange {
                what: "SpGEMM: stored blocks in a block row of B (at most 2^24)",
                index: k,
                len: 1 << 24,
            });
        }
        // B's rows merged across the blocks of each block row (a transient row-major copy:
        // per entry the block position and local column packed in a u32, and the value), so
        // the product walks one contiguous list per B row as a plain CSR product would.
        let merged: Vec<MergedRows> = (0..b.rows.num_blocks())
            .into_par_iter()
            .map(|k| {
                let nk = b.rows.size(k);
                let nnz = b.block_entry[b.block_row_ptr[k + 1]] - b.block_entry[b.block_row_ptr[k]];
                let mut m = MergedRows {
                    ptr: Vec::with_capacity(nk + 1),
                    key: Vec::with_capacity(nnz),
                    val: Vec::with_capacity(nnz),
                };
                m.ptr.push(0);
                for c in 0..nk {
                    for (q, blk) in b.block_row(k).enumerate() {
                        let (cs, vs) = blk.row(c);
                        for (&c2, &w) in cs.iter().zip(vs) {
                            m.key.push(((q as u32) << 8) | c2 as u32);
                            m.val.push(w.to_f64());
                        }
                    }
                    m.ptr.push(m.key.len() as u32);
                }
                m
            })
            .collect();
        let parts: Vec<RowParts<T>> = (0..self.rows.num_blocks())
            .into_par_iter()
            .map_init(Scratch::default, |s, i| {
                self.spgemm_block_row(b, &merged, i, s)
            })
            .collect();
        Ok(SegmentedMatrix::from_parts(
            self.rows.clone(),
            b.cols.clone(),
            parts,
        ))
    }

    fn spgemm_block_row(
        &self,
        b: &SegmentedMatrix<T>,
        merged: &[MergedRows],
        i: usize,
        s: &mut Scratch,
    ) -> RowParts<T> {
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
        let words = width.div_ceil(64);
        if s.acc.len() < width {
            s.acc.resize(width, 0.0);
        }
        if s.bits.len() < words {
            s.bits.resize(words, 0);
        }
        // Every A block of this block row, and for each the B blocks it meets with their
        // accumulator column offsets (built once per block row, not per entry).
        let mut arefs = Vec::with_capacity(a_blocks.len());
        let mut brefs = Vec::new();
        let mut bstart = Vec::with_capacity(a_blocks.len() + 1);
        for ab in a_blocks.clone() {
            let k = self.block_col[ab] as usize;
            arefs.push((k, self.block(ab, nr)));
            bstart.push(brefs.len());
            for bb in b.block_row_ptr[k]..b.block_row_ptr[k + 1] {
                let slot = s.jcols.binary_search(&b.block_col[bb]).unwrap_or(0);
                brefs.push(s.soff[slot] as usize);
            }
        }
        bstart.push(brefs.len());
        // Numeric phase, one local row at a time; entries are kept row-major in `tmp`.
        // The touched columns of a row are marked in a bitmap over the accumulator, which
        // then yields them in increasing order (no sort) and is cleared as it is read.
        let Scratch {
            acc,
            bits,
            tmp,
            row_start,
            ..
        } = &mut *s;
        tmp.clear();
        row_start.clear();
        let bits = &mut bits[..words];
        for r in 0..nr {
            row_start.push(tmp.len());
            for (ka, (k, ablk)) in arefs.iter().enumerate() {
                let (acs, avs) = ablk.row(r);
                let bs = &brefs[bstart[ka]..bstart[ka + 1]];
                let mb = &merged[*k];
                for (&c, &v) in acs.iter().zip(avs) {
                    let v = v.to_f64();
                    let c = c as usize;
                    let (e0, e1) = (mb.ptr[c] as usize, mb.ptr[c + 1] as usize);
                    for (&key, &w) in mb.key[e0..e1].iter().zip(&mb.val[e0..e1]) {
                        let idx = bs[(key >> 8) as usize] + (key & 0xff) as usize;
                        let p = v * w;
                        let (word, bit) = (idx >> 6, 1u64 << (idx & 63));
                        if bits[word] & bit == 0 {
                            bits[word] |= bit;
                            acc[idx] = p;
                        } else {
                            acc[idx] += p;
                        }
                    }
                }
            }
            for (wi, word) in bits.iter_mut().enumerate() {
                let mut x = *word;
                while x != 0 {
                    let idx = wi * 64 + x.trailing_zeros() as usize;
                    tmp.push((idx as u32, acc[idx]));
                    x &= x - 1;
                }
                *word = 0;
            }
        }
        row_start.push(tmp.len());
        // Reorder the row-major entries into block-major per-block CSR. Within a row the
        // entries are sorted by accumulator index, so those of each output block come in
        // increasing block order: one cursor per row walks through them block by block.
        let mut parts = RowParts::new();
        parts.local_col.reserve(tmp.len());
        parts.values.reserve(tmp.len());
        s.cursor.clear();
        s.cursor.extend_from_slice(&s.row_start[..nr]);
        for slot in 0..m {
            let (lo, hi) = (s.soff[slot], s.soff[slot + 1]);
            let first = parts.values.len();
            let ptr_start = parts.local_ptr.len();
            parts.local_ptr.push(0);
            for r in 0..nr {
                let end = s.row_start[r + 1];
                let mut p = s.cursor[r];
                while p < end && s.tmp[p].0 < hi {
                    let (idx, v) = s.tmp[p];
                    parts.local_col.push((idx - lo) as u8);
                    parts.values.push(T::from_f64(v));
                    p += 1;
                }
                s.cursor[r] = p;
                parts.local_ptr.push((parts.values.len() - first) as u16);
            }
            let n = parts.values.len() - first;
            if n == 0 {
                parts.local_ptr.truncate(ptr_start);
            } else {
                parts.block_col.push(s.jcols[slot]);
                parts.block_nnz.push(n);
            }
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

/// The payload arrays of a matrix being written, split recursively by block rows so that
/// every block row writes its own disjoint slices.
struct OutRows<'a, T> {
    local_ptr: &'a mut [u16],
    local_col: &'a mut [u8],
    local_row: &'a mut [u8],
    values: &'a mut [T],
}

impl<T: Send> OutRows<'_, T> {
    #[allow(clippy::too_many_arguments)]
    fn for_each<F>(
        self,
        lptr_row: &[usize],
        entry_row: &[usize],
        b0: usize,
        b1: usize,
        lbase: usize,
        ebase: usize,
        f: &F,
    ) where
        F: Fn(usize, OutRows<'_, T>) + Sync,
    {
        if b1 - b0 <= 4 {
            let mut rest = self;
            for j in b0..b1 {
                let (lp, lp_rest) = rest.local_ptr.split_at_mut(lptr_row[j + 1] - lptr_row[j]);
                let ne = entry_row[j + 1] - entry_row[j];
                let (lc, lc_rest) = rest.local_col.split_at_mut(ne);
                let (lr, lr_rest) = rest.local_row.split_at_mut(ne);
                let (vs, vs_rest) = rest.values.split_at_mut(ne);
                f(
                    j,
                    OutRows {
                        local_ptr: lp,
                        local_col: lc,
                        local_row: lr,
                        values: vs,
                    },
                );
                rest = OutRows {
                    local_ptr: lp_rest,
                    local_col: lc_rest,
                    local_row: lr_rest,
                    values: vs_rest,
                };
            }
        } else {
            let mid = (b0 + b1) / 2;
            let (lpa, lpb) = self.local_ptr.split_at_mut(lptr_row[mid] - lbase);
            let ne = entry_row[mid] - ebase;
            let (lca, lcb) = self.local_col.split_at_mut(ne);
            let (lra, lrb) = self.local_row.split_at_mut(ne);
            let (vsa, vsb) = self.values.split_at_mut(ne);
            let left = OutRows {
                local_ptr: lpa,
                local_col: lca,
                local_row: lra,
                values: vsa,
            };
            let right = OutRows {
                local_ptr: lpb,
                local_col: lcb,
                local_row: lrb,
                values: vsb,
            };
            rayon::join(
                || left.for_each(lptr_row, entry_row, b0, mid, lbase, ebase, f),
                || {
                    right.for_each(
                        lptr_row,
                        entry_row,
                        mid,
                        b1,
                        lptr_row[mid],
                        entry_row[mid],
                        f,
                    )
                },
            );
        }
    }
}

/// The rows of one block row of B merged across its blocks.
struct MergedRows {
    ptr: Vec<u32>,
    /// Block position within the block row (high 24 bits) and local column (low 8 bits).
    key: Vec<u32>,
    val: Vec<f64>,
}

/// Per-thread scratch of the SpGEMM (reused across block rows).
#[derive(Default)]
struct Scratch {
    jcols: Vec<u32>,
    soff: Vec<u32>,
    acc: Vec<f64>,
    bits: Vec<u64>,
    tmp: Vec<(u32, f64)>,
    row_start: Vec<usize>,
    cursor: Vec<usize>,
}
