//! The segmented block-sparse matrix: generalised CSR over blocks with per-block CSR payloads,
//! parallel lock-free assembly, SpMV, diagonal extraction and the symmetry check.

use super::vector::for_each_block_mut;
use super::{BlockPartition, Scalar, SparseError};
use rayon::prelude::*;

/// A sparse matrix whose rows and columns are cut into blocks (one block per tile, at most 125
/// unknowns), storing only the non-zero blocks.
///
/// Layout (all flat arrays, indices not pointers):
/// - `block_row_ptr[I]..block_row_ptr[I+1]` are the stored blocks of block row `I`, with sorted
///   block-column indices `block_col[b]`;
/// - block `b` is a small CSR matrix of `rows.size(I)` local rows: its local row pointer is
///   `local_ptr[block_lptr[b]..][..rows.size(I) + 1]` (u16, relative to the block's first
///   entry `block_entry[b]`), its entries are `local_col` (u8, sorted within a row) and
///   `values`.
#[derive(Clone, Debug)]
pub struct SegmentedMatrix<T: Scalar> {
    pub(crate) rows: BlockPartition,
    pub(crate) cols: BlockPartition,
    pub(crate) block_row_ptr: Vec<usize>,
    pub(crate) block_col: Vec<u32>,
    pub(crate) block_entry: Vec<usize>,
    pub(crate) block_lptr: Vec<usize>,
    pub(crate) local_ptr: Vec<u16>,
    pub(crate) local_col: Vec<u8>,
    /// Local row of every entry (redundant with `local_ptr`; lets SpMV stream the entries of
    /// a block without visiting its empty rows).
    pub(crate) local_row: Vec<u8>,
    pub(crate) values: Vec<T>,
}

/// One stored block, borrowed.
#[derive(Clone, Copy, Debug)]
pub struct BlockRef<'a, T> {
    /// Block-column index.
    pub col_block: usize,
    /// Local row pointer (rows of the block + 1), relative to the block's entries.
    pub local_ptr: &'a [u16],
    /// Local column of each entry.
    pub local_col: &'a [u8],
    /// Value of each entry.
    pub values: &'a [T],
}

impl<'a, T> BlockRef<'a, T> {
    /// Entries of local row `r`: local columns and values.
    #[inline]
    pub fn row(&self, r: usize) -> (&'a [u8], &'a [T]) {
        let a = self.local_ptr[r] as usize;
        let b = self.local_ptr[r + 1] as usize;
        (&self.local_col[a..b], &self.values[a..b])
    }
}

/// The blocks of one block row as built by assembly, transpose or SpGEMM, before they are
/// concatenated into a matrix.
#[derive(Debug)]
pub(crate) struct RowParts<T> {
    pub block_col: Vec<u32>,
    /// Entries per block.
    pub block_nnz: Vec<usize>,
    /// Concatenated local row pointers (rows + 1 per block).
    pub local_ptr: Vec<u16>,
    pub local_col: Vec<u8>,
    pub values: Vec<T>,
}

impl<T> RowParts<T> {
    pub fn new() -> Self {
        Self {
            block_col: Vec::new(),
            block_nnz: Vec::new(),
            local_ptr: Vec::new(),
            local_col: Vec::new(),
            values: Vec::new(),
        }
    }
}

/// Collects the contributions to one block row during [`SegmentedMatrix::assemble`].
///
/// Contributions to the same entry are summed in f64 in the order they were added.
pub struct BlockRowAssembler<'a> {
    block_row: usize,
    rows: &'a BlockPartition,
    cols: &'a BlockPartition,
    // (block column, local row, local column, value)
    entries: Vec<(u32, u8, u8, f64)>,
}

impl BlockRowAssembler<'_> {
    /// The block row being assembled.
    pub fn block_row(&self) -> usize {
        self.block_row
    }

    /// Adds `value` at (`local_row` of this block row, global column `col`).
    pub fn add(&mut self, local_row: usize, col: usize, value: f64) -> Result<(), SparseError> {
        let (cb, lc) = self.cols.locate(col).ok_or(SparseError::IndexOutOfRange {
            what: "column",
            index: col,
            len: self.cols.len(),
        })?;
        self.add_local(local_row, cb, lc, value)
    }

    /// Adds `value` at (`local_row` of this block row, local column `local_col` of block
    /// column `col_block`).
    pub fn add_local(
        &mut self,
        local_row: usize,
        col_block: usize,
        local_col: usize,
        value: f64,
    ) -> Result<(), SparseError> {
        let nr = self.rows.size(self.block_row);
        let row = self.rows.offset(self.block_row) + local_row;
        if local_row >= nr {
            return Err(SparseError::IndexOutOfRange {
                what: "local row",
                index: local_row,
                len: nr,
            });
        }
        if col_block >= self.cols.num_blocks() {
            return Err(SparseError::IndexOutOfRange {
                what: "column block",
                index: col_block,
                len: self.cols.num_blocks(),
            });
        }
        let nc = self.cols.size(col_block);
        if local_col >= nc {
            return Err(SparseError::IndexOutOfRange {
                what: "local column",
                index: local_col,
                len: nc,
            });
        }
        if !value.is_finite() {
            return Err(SparseError::NonFiniteEntry {
                row,
                col: self.cols.offset(col_block) + local_col,
            });
        }
        self.entries
            .push((col_block as u32, local_row as u8, local_col as u8, value));
        Ok(())
    }

    fn finish<T: Scalar>(mut self) -> RowParts<T> {
        // Stable sort: duplicates stay in the order they were added, so sums are deterministic.
        self.entries.sort_by_key(|&(cb, r, c, _)| (cb, r, c));
        let nr = self.rows.size(self.block_row);
        let mut parts = RowParts::new();
        let mut i = 0;
        let e = &self.entries;
        while i < e.len() {
            let cb = e[i].0;
            let start = parts.values.len();
            let mut counts = [0u16; 126];
            while i < e.len() && e[i].0 == cb {
                let (_, r, c, mut v) = e[i];
                i += 1;
                while i < e.len() && e[i].0 == cb && e[i].1 == r && e[i].2 == c {
                    v += e[i].3;
                    i += 1;
                }
                counts[r as usize + 1] += 1;
                parts.local_col.push(c);
                parts.values.push(T::from_f64(v));
            }
            parts.block_col.push(cb);
            parts.block_nnz.push(parts.values.len() - start);
            let mut acc = 0u16;
            for &n in counts.iter().take(nr + 1) {
                acc += n;
                parts.local_ptr.push(acc);
            }
        }
        parts
    }
}

impl<T: Scalar> SegmentedMatrix<T> {
    /// Assembles a matrix in parallel: `contribute(block_row, assembler)` is called once per
    /// block row (on any thread) and adds the entries of that block row only. An element that
    /// couples unknowns of several tiles is thus contributed by each tile for its own rows,
    /// which needs no locks and gives the same matrix at any thread count.
    pub fn assemble<F>(
        rows: &BlockPartition,
        cols: &BlockPartition,
        contribute: F,
    ) -> Result<Self, SparseError>
    where
        F: Fn(usize, &mut BlockRowAssembler<'_>) -> Result<(), SparseError> + Sync,
    {
        let parts: Result<Vec<RowParts<T>>, SparseError> = (0..rows.num_blocks())
            .into_par_iter()
            .map(|block_row| {
                let mut asm = BlockRowAssembler {
                    block_row,
                    rows,
                    cols,
                    entries: Vec::new(),
                };
                contribute(block_row, &mut asm)?;
                Ok(asm.finish())
            })
            .collect();
        Ok(Self::from_parts(rows.clone(), cols.clone(), parts?))
    }

    /// Builds a matrix from global `(row, col, value)` triplets (duplicates are summed).
    pub fn from_triplets(
        rows: &BlockPartition,
        cols: &BlockPartition,
        triplets: &[(usize, usize, f64)],
    ) -> Result<Self, SparseError> {
        let nb = rows.num_blocks();
        let mut start = vec![0usize; nb + 1];
        let mut located = Vec::with_capacity(triplets.len());
        for &(r, c, v) in triplets {
            let (rb, lr) = rows.locate(r).ok_or(SparseError::IndexOutOfRange {
                what: "row",
                index: r,
                len: rows.len(),
            })?;
            start[rb + 1] += 1;
            located.push((rb, lr, c, v));
        }
        for b in 0..nb {
            start[b + 1] += start[b];
        }
        let mut fill = start.clone();
        let mut bucket = vec![(0usize, 0usize, 0.0f64); located.len()];
        for (rb, lr, c, v) in located {
            bucket[fill[rb]] = (lr, c, v);
            fill[rb] += 1;
        }
        Self::assemble(rows, cols, |b, asm| {
            for &(lr, c, v) in &bucket[start[b]..start[b + 1]] {
                asm.add(lr, c, v)?;
            }
            Ok(())
        })
    }

    /// Concatenates per-block-row parts (in parallel: each block row copies into its own
    /// disjoint slices of the flat arrays).
    pub(crate) fn from_parts(
        rows: BlockPartition,
        cols: BlockPartition,
        parts: Vec<RowParts<T>>,
    ) -> Self {
        let nbr = parts.len();
        let mut block_row_ptr = Vec::with_capacity(nbr + 1);
        block_row_ptr.push(0);
        let mut entry_row = vec![0usize; nbr + 1];
        let mut lptr_row = vec![0usize; nbr + 1];
        for (i, p) in parts.iter().enumerate() {
            block_row_ptr.push(block_row_ptr[i] + p.block_col.len());
            entry_row[i + 1] = entry_row[i] + p.values.len();
            lptr_row[i + 1] = lptr_row[i] + p.local_ptr.len();
        }
        let nnzb = block_row_ptr[nbr];
        let mut block_col = Vec::with_capacity(nnzb);
        let mut block_entry = Vec::with_capacity(nnzb + 1);
        let mut block_lptr = Vec::with_capacity(nnzb + 1);
        block_entry.push(0);
        block_lptr.push(0);
        for (i, p) in parts.iter().enumerate() {
            block_col.extend_from_slice(&p.block_col);
            let stride = rows.size(i) + 1;
            for &n in &p.block_nnz {
                block_entry.push(block_entry.last().unwrap() + n);
                block_lptr.push(block_lptr.last().unwrap() + stride);
            }
        }
        let mut local_ptr = vec![0u16; lptr_row[nbr]];
        let mut local_col = vec![0u8; entry_row[nbr]];
        let mut values = vec![T::default(); entry_row[nbr]];
        for_each_block_mut(&lptr_row, &mut local_ptr, &|i, s: &mut [u16]| {
            s.copy_from_slice(&parts[i].local_ptr)
        });
        for_each_block_mut(&entry_row, &mut local_col, &|i, s: &mut [u8]| {
            s.copy_from_slice(&parts[i].local_col)
        });
        for_each_block_mut(&entry_row, &mut values, &|i, s: &mut [T]| {
            s.copy_from_slice(&parts[i].values)
        });
        let mut m = Self {
            rows,
            cols,
            block_row_ptr,
            block_col,
            block_entry,
            block_lptr,
            local_ptr,
            local_col,
            local_row: Vec::new(),
            values,
        };
        m.local_row = m.compute_local_rows();
        m
    }

    /// The local row of every entry, from the local row pointers, in parallel.
    pub(crate) fn compute_local_rows(&self) -> Vec<u8> {
        let nbr = self.rows.num_blocks();
        let row_entries: Vec<usize> = (0..=nbr)
            .map(|i| self.block_entry[self.block_row_ptr[i]])
            .collect();
        let mut out = vec![0u8; self.values.len()];
        for_each_block_mut(&row_entries, &mut out, &|i, lr: &mut [u8]| {
            let nr = self.rows.size(i);
            for b in self.block_row_ptr[i]..self.block_row_ptr[i + 1] {
                let e0 = self.block_entry[b] - row_entries[i];
                let lp = &self.local_ptr[self.block_lptr[b]..self.block_lptr[b] + nr + 1];
                for r in 0..nr {
                    lr[e0 + lp[r] as usize..e0 + lp[r + 1] as usize].fill(r as u8);
                }
            }
        });
        out
    }

    /// The row partition.
    pub fn row_partition(&self) -> &BlockPartition {
        &self.rows
    }

    /// The column partition.
    pub fn col_partition(&self) -> &BlockPartition {
        &self.cols
    }

    /// Number of rows.
    pub fn num_rows(&self) -> usize {
        self.rows.len()
    }

    /// Number of columns.
    pub fn num_cols(&self) -> usize {
        self.cols.len()
    }

    /// Number of stored entries.
    pub fn nnz(&self) -> usize {
        self.values.len()
    }

    /// Number of stored blocks.
    pub fn num_stored_blocks(&self) -> usize {
        self.block_col.len()
    }

    /// Bytes held by the matrix arrays.
    pub fn memory_bytes(&self) -> usize {
        use std::mem::size_of;
        (self.block_row_ptr.len() + self.block_entry.len() + self.block_lptr.len())
            * size_of::<usize>()
            + self.block_col.len() * 4
            + self.local_ptr.len() * 2
            + self.local_col.len()
            + self.local_row.len()
            + self.values.len() * size_of::<T>()
    }

    /// The stored blocks of block row `i`.
    #[inline]
    pub fn block_row(&self, i: usize) -> impl Iterator<Item = BlockRef<'_, T>> + '_ {
        let nr = self.rows.size(i);
        (self.block_row_ptr[i]..self.block_row_ptr[i + 1]).map(move |b| self.block(b, nr))
    }

    #[inline]
    pub(crate) fn block(&self, b: usize, nr: usize) -> BlockRef<'_, T> {
        let e0 = self.block_entry[b];
        let e1 = self.block_entry[b + 1];
        let l0 = self.block_lptr[b];
        BlockRef {
            col_block: self.block_col[b] as usize,
            local_ptr: &self.local_ptr[l0..l0 + nr + 1],
            local_col: &self.local_col[e0..e1],
            values: &self.values[e0..e1],
        }
    }

    /// The matrix with values converted to another scalar type.
    pub fn convert<U: Scalar>(&self) -> SegmentedMatrix<U> {
        SegmentedMatrix {
            rows: self.rows.clone(),
            cols: self.cols.clone(),
            block_row_ptr: self.block_row_ptr.clone(),
            block_col: self.block_col.clone(),
            block_entry: self.block_entry.clone(),
            block_lptr: self.block_lptr.clone(),
            local_ptr: self.local_ptr.clone(),
            local_col: self.local_col.clone(),
            local_row: self.local_row.clone(),
            values: self
                .values
                .par_iter()
                .map(|v| U::from_f64(v.to_f64()))
                .collect(),
        }
    }

    fn check_vectors(&self, x: usize, y: usize) -> Result<(), SparseError> {
        if x != self.num_cols() {
            return Err(SparseError::DimensionMismatch {
                what: "SpMV input vector",
                expected: self.num_cols(),
                got: x,
            });
        }
        if y != self.num_rows() {
            return Err(SparseError::DimensionMismatch {
                what: "SpMV output vector",
                expected: self.num_rows(),
                got: y,
            });
        }
        Ok(())
    }

    /// `y = A x`, in parallel over block rows, accumulating in f64.
    pub fn spmv<X: Scalar, Y: Scalar>(&self, x: &[X], y: &mut [Y]) -> Result<(), SparseError> {
        self.spmv_scaled(1.0, x, 0.0, y)
    }

    /// `y = a A x + b y`; with `b == 0` the old `y` is not read (so NaN in it does not leak).
    pub fn spmv_scaled<X: Scalar, Y: Scalar>(
        &self,
        a: f64,
        x: &[X],
        b: f64,
        y: &mut [Y],
    ) -> Result<(), SparseError> {
        self.check_vectors(x.len(), y.len())?;
        for_each_block_mut(self.rows.offsets(), y, &|i, yb: &mut [Y]| {
            let mut acc = [0.0f64; 256];
            self.block_row_times(i, x, &mut acc);
            if b == 0.0 {
                for (y, &s) in yb.iter_mut().zip(acc.iter()) {
                    *y = Y::from_f64(a * s);
                }
            } else {
                for (y, &s) in yb.iter_mut().zip(acc.iter()) {
                    *y = Y::from_f64(a * s + b * y.to_f64());
                }
            }
        });
        Ok(())
    }

    /// `acc[r] += sum_j A(row r of block row i, j) x_j`. The accumulator has 256 entries so
    /// that indexing it by a u8 local row needs no bounds check.
    #[inline]
    pub(crate) fn block_row_times<X: Scalar>(&self, i: usize, x: &[X], acc: &mut [f64; 256]) {
        let nr = self.rows.size(i);
        for b in self.block_row_ptr[i]..self.block_row_ptr[i + 1] {
            let xb = &x[self.cols.range(self.block_col[b] as usize)];
            let e0 = self.block_entry[b];
            let e1 = self.block_entry[b + 1];
            let lc = &self.local_col[e0..e1];
            let lr = &self.local_row[e0..e1];
            let vs = &self.values[e0..e1];
            if lc.len() > nr {
                // Dense enough (the diagonal block of a stencil): row by row, the row sum in a
                // register.
                // The x block is copied to a 256-entry array so that u8 indices need no
                // bounds checks in the inner loop.
                let lp = &self.local_ptr[self.block_lptr[b]..self.block_lptr[b] + nr + 1];
                let mut xl = [0.0f64; 256];
                for (d, s) in xl.iter_mut().zip(xb) {
                    *d = s.to_f64();
                }
                let mut rest_c = lc;
                let mut rest_v = vs;
                for (a, w) in acc[..nr].iter_mut().zip(lp.windows(2)) {
                    let n = (w[1] - w[0]) as usize;
                    let (rc, tc) = rest_c.split_at(n.min(rest_c.len()));
                    let (rv, tv) = rest_v.split_at(n.min(rest_v.len()));
                    let mut sum = 0.0;
                    for (&c, &v) in rc.iter().zip(rv) {
                        sum += v.to_f64() * xl[c as usize];
                    }
                    *a += sum;
                    rest_c = tc;
                    rest_v = tv;
                }
            } else {
                // Sparse (a face block: about one entry per touched row): stream the entries
                // and scatter, so empty rows cost nothing.
                for ((&r, &c), &v) in lr.iter().zip(lc).zip(vs) {
                    acc[r as usize] += v.to_f64() * xb[c as usize].to_f64();
                }
            }
        }
    }

    /// The diagonal (missing entries are 0). Needs a square matrix with equal partitions.
    pub fn diagonal(&self) -> Result<Vec<f64>, SparseError> {
        self.check_square()?;
        let mut d = vec![0.0f64; self.num_rows()];
        for_each_block_mut(self.rows.offsets(), &mut d, &|i, db: &mut [f64]| {
            for blk in self.block_row(i) {
                if blk.col_block == i {
                    for (r, dr) in db.iter_mut().enumerate() {
                        let (c, v) = blk.row(r);
                        if let Ok(k) = c.binary_search(&(r as u8)) {
                            *dr = v[k].to_f64();
                        }
                    }
                }
            }
        });
        Ok(d)
    }

    pub(crate) fn check_square(&self) -> Result<(), SparseError> {
        if self.rows != self.cols {
            return Err(SparseError::DimensionMismatch {
                what: "square matrix with equal row and column partitions (columns)",
                expected: self.num_rows(),
                got: self.num_cols(),
            });
        }
        Ok(())
    }

    /// Entry `(i, j)`, 0 when not stored.
    pub fn get(&self, i: usize, j: usize) -> f64 {
        let (Some((ib, li)), Some((jb, lj))) = (self.rows.locate(i), self.cols.locate(j)) else {
            return 0.0;
        };
        self.get_local(ib, li, jb, lj)
    }

    fn get_local(&self, ib: usize, li: usize, jb: usize, lj: usize) -> f64 {
        let bs = &self.block_col[self.block_row_ptr[ib]..self.block_row_ptr[ib + 1]];
        match bs.binary_search(&(jb as u32)) {
            Ok(k) => {
                let blk = self.block(self.block_row_ptr[ib] + k, self.rows.size(ib));
                let (c, v) = blk.row(li);
                c.binary_search(&(lj as u8))
                    .map(|p| v[p].to_f64())
                    .unwrap_or(0.0)
            }
            Err(_) => 0.0,
        }
    }

    /// True when the matrix is square and `|a_ij - a_ji| <= rel_tol * max(|a_ij|, |a_ji|)` for
    /// every stored entry (a missing counterpart counts as 0). Checked in parallel.
    pub fn is_symmetric(&self, rel_tol: f64) -> bool {
        if self.check_square().is_err() {
            return false;
        }
        (0..self.rows.num_blocks()).into_par_iter().all(|i| {
            self.block_row(i).all(|blk| {
                (0..self.rows.size(i)).all(|r| {
                    let (cs, vs) = blk.row(r);
                    cs.iter().zip(vs).all(|(&c, &v)| {
                        let v = v.to_f64();
                        let w = self.get_local(blk.col_block, c as usize, i, r);
                        (v - w).abs() <= rel_tol * v.abs().max(w.abs())
                    })
                })
            })
        })
    }

    /// Plain CSR arrays `(row_ptr, col_idx, values)` with sorted columns, for interchange.
    pub fn to_csr(&self) -> (Vec<usize>, Vec<usize>, Vec<f64>) {
        let n = self.num_rows();
        let mut ptr = Vec::with_capacity(n + 1);
        ptr.push(0);
        let mut idx = Vec::with_capacity(self.nnz());
        let mut val = Vec::with_capacity(self.nnz());
        for i in 0..self.rows.num_blocks() {
            for r in 0..self.rows.size(i) {
                for blk in self.block_row(i) {
                    let off = self.cols.offset(blk.col_block);
                    let (cs, vs) = blk.row(r);
                    for (&c, &v) in cs.iter().zip(vs) {
                        idx.push(off + c as usize);
                        val.push(v.to_f64());
                    }
                }
                ptr.push(idx.len());
            }
        }
        (ptr, idx, val)
    }

    /// Row-major dense copy (for tests and small matrices).
    pub fn to_dense(&self) -> Vec<f64> {
        let (n, m) = (self.num_rows(), self.num_cols());
        let mut d = vec![0.0; n * m];
        let (ptr, idx, val) = self.to_csr();
        for i in 0..n {
            for k in ptr[i]..ptr[i + 1] {
                d[i * m + idx[k]] += val[k];
            }
        }
        d
    }
}
