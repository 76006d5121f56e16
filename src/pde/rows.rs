//! Direct assembly of the PDE operators from row-major sparse rows (a pressure face's stencil,
//! a viscosity energy sample): the rows are written straight into the segmented blocks of
//! `B` (no triplets, no per-block-row sort of every entry), and the weighted Gram matrix
//! `A = Bᵀ diag(w) B` is formed block row by block row from `Bᵀ` (which column of `B` touches
//! which rows) and the row-major rows themselves, without the general SpGEMM and without a
//! diagonal matrix for `w`.
//!
//! Both kernels run in parallel over output block rows and sum every entry in a fixed order,
//! so the matrices are the same at any thread count.
//!
//! ```text
//! let mut b = RowMajor::with_capacity(1, 2);
//! b.push_row(&[(0, 0), (0, 1)], &[1.0, -1.0]); // columns (block, local column)
//! let bm: SegmentedMatrix<f64> = b.to_matrix(&rows, &cols)?;
//! let a: SegmentedMatrix<f64> = b.gram(&bm.transpose(), Some(&weights));
//! ```

use crate::sparse::{BlockPartition, Scalar, SegmentedMatrix, SparseError};
use rayon::prelude::*;

/// A column of a segmented matrix: (column block, local column).
pub(crate) type Col = (u32, u8);

/// Sparse rows in row-major order: the entries of row r are `ptr[r]..ptr[r + 1]` of `cols`
/// and `vals`. Duplicate columns in a row are allowed (summed in order).
#[derive(Clone, Debug)]
pub(crate) struct RowMajor {
    ptr: Vec<usize>,
    cols: Vec<Col>,
    vals: Vec<f64>,
}

/// The stored blocks of one block row, before concatenation.
struct Parts<T> {
    block_col: Vec<u32>,
    block_nnz: Vec<usize>,
    local_ptr: Vec<u16>,
    local_col: Vec<u8>,
    local_row: Vec<u8>,
    values: Vec<T>,
}

/// Per-thread scratch of both kernels.
#[derive(Default)]
struct Scratch {
    blocks: Vec<u32>,
    count: Vec<usize>,
    sorted: Vec<(u8, u8, f64)>,
    acc: Vec<f64>,
    bits: Vec<u64>,
    tmp: Vec<(u32, f64)>,
    row_start: Vec<usize>,
    cursor: Vec<usize>,
    soff: Vec<u32>,
}

impl RowMajor {
    pub fn with_capacity(rows: usize, entries: usize) -> Self {
        let mut ptr = Vec::with_capacity(rows + 1);
        ptr.push(0);
        Self {
            ptr,
            cols: Vec::with_capacity(entries),
            vals: Vec::with_capacity(entries),
        }
    }

    /// Appends one row.
    pub fn push_row(&mut self, cols: &[Col], vals: &[f64]) {
        self.cols.extend_from_slice(cols);
        self.vals.extend_from_slice(vals);
        self.ptr.push(self.cols.len());
    }

    /// Appends rows of `lens[r]` entries each from the (column, value) pairs of all of them,
    /// in row order.
    pub fn push_rows(&mut self, lens: &[u8], entries: &[(Col, f64)]) {
        self.cols.extend(entries.iter().map(|e| e.0));
        self.vals.extend(entries.iter().map(|e| e.1));
        let mut end = *self.ptr.last().unwrap_or(&0);
        self.ptr.extend(lens.iter().map(|&n| {
            end += n as usize;
            end
        }));
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.ptr.len() - 1
    }

    #[inline]
    fn row(&self, r: usize) -> (&[Col], &[f64]) {
        let (a, b) = (self.ptr[r], self.ptr[r + 1]);
        (&self.cols[a..b], &self.vals[a..b])
    }

    /// The rows as a segmented matrix with row partition `rows` (whose length must be
    /// [`Self::len`]) and column partition `cols`; a column outside `cols` or a non-finite
    /// value is an error.
    pub fn to_matrix<T: Scalar>(
        &self,
        rows: &BlockPartition,
        cols: &BlockPartition,
    ) -> Result<SegmentedMatrix<T>, SparseError> {
        if rows.len() != self.len() {
            return Err(SparseError::DimensionMismatch {
                what: "row-major rows vs the row partition",
                expected: rows.len(),
                got: self.len(),
            });
        }
        let parts: Result<Vec<Parts<T>>, SparseError> = (0..rows.num_blocks())
            .into_par_iter()
            .map_init(Scratch::default, |s, i| self.block_row(rows, cols, i, s))
            .collect();
        Ok(concat(rows.clone(), cols.clone(), parts?))
    }

    /// One block row of [`Self::to_matrix`]: the entries are bucketed by column block
    /// (a counting sort that keeps the row order), then sorted by column within each row.
    fn block_row<T: Scalar>(
        &self,
        rows: &BlockPartition,
        cols: &BlockPartition,
        i: usize,
        s: &mut Scratch,
    ) -> Result<Parts<T>, SparseError> {
        let r0 = rows.offset(i);
        let nr = rows.size(i);
        let (e0, e1) = (self.ptr[r0], self.ptr[r0 + nr]);
        for r in 0..nr {
            let (cs, vs) = self.row(r0 + r);
            for (&(cb, lc), &v) in cs.iter().zip(vs) {
                let cb = cb as usize;
                if cb >= cols.num_blocks() {
                    return Err(SparseError::IndexOutOfRange {
                        what: "column block",
                        index: cb,
                        len: cols.num_blocks(),
                    });
                }
                if lc as usize >= cols.size(cb) {
                    return Err(SparseError::IndexOutOfRange {
                        what: "local column",
                        index: lc as usize,
                        len: cols.size(cb),
                    });
                }
                if !v.is_finite() {
                    return Err(SparseError::NonFiniteEntry {
                        row: r0 + r,
                        col: cols.offset(cb) + lc as usize,
                    });
                }
            }
        }
        s.blocks.clear();
        s.blocks.extend(self.cols[e0..e1].iter().map(|c| c.0));
        s.blocks.sort_unstable();
        s.blocks.dedup();
        let m = s.blocks.len();
        s.count.clear();
        s.count.resize(m + 1, 0);
        for c in &self.cols[e0..e1] {
            let k = s.blocks.binary_search(&c.0).unwrap_or(0);
            s.count[k + 1] += 1;
        }
        for k in 0..m {
            s.count[k + 1] += s.count[k];
        }
        s.sorted.clear();
        s.sorted.resize(e1 - e0, (0, 0, 0.0));
        for r in 0..nr {
            let (cs, vs) = self.row(r0 + r);
            for (&(cb, lc), &v) in cs.iter().zip(vs) {
                let k = s.blocks.binary_search(&cb).unwrap_or(0);
                s.sorted[s.count[k]] = (r as u8, lc, v);
                s.count[k] += 1;
            }
        }
        // `count[k]` is now the end of bucket k; bucket k starts at the end of k − 1.
        let mut p = Parts {
            block_col: Vec::with_capacity(m),
            block_nnz: Vec::with_capacity(m),
            local_ptr: Vec::with_capacity(m * (nr + 1)),
            local_col: Vec::with_capacity(e1 - e0),
            local_row: Vec::with_capacity(e1 - e0),
            values: Vec::with_capacity(e1 - e0),
        };
        let mut start = 0;
        for k in 0..m {
            let end = s.count[k];
            let bucket = &mut s.sorted[start..end];
            // Rows are in order (counting sort is stable); sort each row's run by column,
            // stably, so duplicates are summed in the order they were pushed.
            let first = p.values.len();
            let mut q = 0;
            p.local_ptr.push(0);
            for r in 0..nr as u8 {
                let a = q;
                while q < bucket.len() && bucket[q].0 == r {
                    q += 1;
                }
                bucket[a..q].sort_by_key(|e| e.1);
                let mut j = a;
                while j < q {
                    let (_, c, mut v) = bucket[j];
                    j += 1;
                    while j < q && bucket[j].1 == c {
                        v += bucket[j].2;
                        j += 1;
                    }
                    p.local_col.push(c);
                    p.local_row.push(r);
                    p.values.push(T::from_f64(v));
                }
                p.local_ptr.push((p.values.len() - first) as u16);
            }
            p.block_col.push(s.blocks[k]);
            p.block_nnz.push(p.values.len() - first);
            start = end;
        }
        Ok(p)
    }

    /// `A = Bᵀ diag(w) B` where `B` is these rows and `bt` is `Bᵀ` (as a segmented matrix:
    /// rows = the columns of B, columns = these rows). `weights` (one per row, `None` = 1)
    /// must have [`Self::len`] entries. Row i of A is accumulated in f64 over the rows f of B
    /// that touch column i, in the order of `bt`'s row i.
    pub fn gram<T: Scalar>(
        &self,
        bt: &SegmentedMatrix<f64>,
        weights: Option<&[f64]>,
    ) -> Result<SegmentedMatrix<T>, SparseError> {
        if bt.num_cols() != self.len() || weights.is_some_and(|w| w.len() != self.len()) {
            return Err(SparseError::DimensionMismatch {
                what: "Gram product: rows of B vs the columns of Bᵀ and the weights",
                expected: self.len(),
                got: bt.num_cols(),
            });
        }
        // Built before the parallel loop, whose rows read it.
        bt.local_ptr();
        let parts: Vec<Parts<T>> = (0..bt.rows.num_blocks())
            .into_par_iter()
            .map_init(Scratch::default, |s, i| self.gram_row(bt, weights, i, s))
            .collect();
        Ok(concat(bt.rows.clone(), bt.rows.clone(), parts))
    }

    fn gram_row<T: Scalar>(
        &self,
        bt: &SegmentedMatrix<f64>,
        weights: Option<&[f64]>,
        i: usize,
        s: &mut Scratch,
    ) -> Parts<T> {
        let nr = bt.rows.size(i);
        let stored = bt.block_row_ptr[i]..bt.block_row_ptr[i + 1];
        // Symbolic phase: the column blocks of this block row of A.
        s.blocks.clear();
        for b in stored.clone() {
            let f0 = bt.cols.offset(bt.block_col[b] as usize);
            for &lc in &bt.local_col[bt.block_entry[b]..bt.block_entry[b + 1]] {
                s.blocks
                    .extend(self.row(f0 + lc as usize).0.iter().map(|c| c.0));
            }
        }
        s.blocks.sort_unstable();
        s.blocks.dedup();
        let m = s.blocks.len();
        s.soff.clear();
        s.soff.push(0);
        for &j in &s.blocks {
            s.soff
                .push(s.soff.last().unwrap_or(&0) + bt.rows.size(j as usize) as u32);
        }
        let width = *s.soff.last().unwrap_or(&0) as usize;
        let words = width.div_ceil(64);
        if s.acc.len() < width {
            s.acc.resize(width, 0.0);
        }
        if s.bits.len() < words {
            s.bits.resize(words, 0);
        }
        // Numeric phase, row by row; the touched columns are marked in a bitmap that yields
        // them in increasing order (block, then local column) and is cleared as it is read.
        s.tmp.clear();
        s.row_start.clear();
        let Scratch {
            blocks,
            acc,
            bits,
            tmp,
            row_start,
            soff,
            ..
        } = &mut *s;
        let bits = &mut bits[..words];
        for r in 0..nr {
            row_start.push(tmp.len());
            for b in stored.clone() {
                let f0 = bt.cols.offset(bt.block_col[b] as usize);
                let lp = &bt.local_ptr()[bt.block_lptr[b]..bt.block_lptr[b] + nr + 1];
                let e = bt.block_entry[b];
                let (a, z) = (e + lp[r] as usize, e + lp[r + 1] as usize);
                for (&lf, &bv) in bt.local_col[a..z].iter().zip(&bt.values[a..z]) {
                    let f = f0 + lf as usize;
                    let v = bv * weights.map_or(1.0, |w| w[f]);
                    if v == 0.0 {
                        // A zero weight (a closed face) couples nothing: no explicit zeros.
                        continue;
                    }
                    let (cs, vs) = self.row(f);
                    for (&(cb, lc), &w) in cs.iter().zip(vs) {
                        let k = blocks.binary_search(&cb).unwrap_or(0);
                        let idx = soff[k] as usize + lc as usize;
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
        // Row-major entries to block-major blocks: within a row the entries are sorted by
        // accumulator index, so one cursor per row walks through the blocks in order.
        let mut p = Parts {
            block_col: Vec::with_capacity(m),
            block_nnz: Vec::with_capacity(m),
            local_ptr: Vec::with_capacity(m * (nr + 1)),
            local_col: Vec::with_capacity(s.tmp.len()),
            local_row: Vec::with_capacity(s.tmp.len()),
            values: Vec::with_capacity(s.tmp.len()),
        };
        s.cursor.clear();
        s.cursor.extend_from_slice(&s.row_start[..nr]);
        for k in 0..m {
            let (lo, hi) = (s.soff[k], s.soff[k + 1]);
            let first = p.values.len();
            let ptr_start = p.local_ptr.len();
            p.local_ptr.push(0);
            for r in 0..nr {
                let end = s.row_start[r + 1];
                let mut q = s.cursor[r];
                while q < end && s.tmp[q].0 < hi {
                    let (idx, v) = s.tmp[q];
                    p.local_col.push((idx - lo) as u8);
                    p.local_row.push(r as u8);
                    p.values.push(T::from_f64(v));
                    q += 1;
                }
                s.cursor[r] = q;
                p.local_ptr.push((p.values.len() - first) as u16);
            }
            let n = p.values.len() - first;
            if n == 0 {
                p.local_ptr.truncate(ptr_start);
            } else {
                p.block_col.push(s.blocks[k]);
                p.block_nnz.push(n);
            }
        }
        p
    }
}

/// Concatenates the block rows' parts into one matrix.
fn concat<T: Scalar>(
    rows: BlockPartition,
    cols: BlockPartition,
    parts: Vec<Parts<T>>,
) -> SegmentedMatrix<T> {
    let nnzb: usize = parts.iter().map(|p| p.block_col.len()).sum();
    let nnz: usize = parts.iter().map(|p| p.values.len()).sum();
    let nlp: usize = parts.iter().map(|p| p.local_ptr.len()).sum();
    let mut block_row_ptr = Vec::with_capacity(parts.len() + 1);
    let mut block_col = Vec::with_capacity(nnzb);
    let mut block_entry = Vec::with_capacity(nnzb + 1);
    let mut block_lptr = Vec::with_capacity(nnzb + 1);
    let mut local_ptr = Vec::with_capacity(nlp);
    let mut local_col = Vec::with_capacity(nnz);
    let mut local_row = Vec::with_capacity(nnz);
    let mut values = Vec::with_capacity(nnz);
    block_row_ptr.push(0);
    block_entry.push(0);
    block_lptr.push(0);
    for (i, p) in parts.into_iter().enumerate() {
        let stride = rows.size(i) + 1;
        block_col.extend_from_slice(&p.block_col);
        for &n in &p.block_nnz {
            block_entry.push(block_entry.last().unwrap_or(&0) + n);
            block_lptr.push(block_lptr.last().unwrap_or(&0) + stride);
        }
        block_row_ptr.push(block_col.len());
        local_ptr.extend_from_slice(&p.local_ptr);
        local_col.extend_from_slice(&p.local_col);
        local_row.extend_from_slice(&p.local_row);
        values.extend_from_slice(&p.values);
    }
    SegmentedMatrix::from_raw(
        rows,
        cols,
        block_row_ptr,
        block_col,
        block_entry,
        block_lptr,
        local_ptr,
        local_col,
        local_row,
        values,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A random-ish operator with duplicates, empty rows and blocks of mixed sizes.
    fn sample() -> (RowMajor, BlockPartition, BlockPartition, Vec<f64>) {
        let rows = BlockPartition::from_sizes(&[3, 0, 125, 7]).unwrap();
        let cols = BlockPartition::from_sizes(&[5, 125, 0, 2, 60]).unwrap();
        let nonempty = [0u32, 1, 3, 4];
        let mut b = RowMajor::with_capacity(0, 0);
        let mut seed = 12345u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 33) as usize
        };
        for r in 0..rows.len() {
            let n = if r % 11 == 5 { 0 } else { 1 + next() % 6 };
            let mut e = Vec::new();
            for _ in 0..n {
                let cb = nonempty[next() % 4];
                let lc = (next() % cols.size(cb as usize)) as u8;
                e.push(((cb, lc), (next() % 1000) as f64 / 100.0 - 5.0));
            }
            if n > 2 {
                e.push(e[0]); // a duplicate column
            }
            b.push_rows(&[e.len() as u8], &e);
        }
        let w = (0..rows.len()).map(|r| 0.5 + (r % 7) as f64).collect();
        (b, rows, cols, w)
    }

    fn dense_b(b: &RowMajor, cols: &BlockPartition) -> Vec<Vec<f64>> {
        (0..b.len())
            .map(|r| {
                let mut d = vec![0.0; cols.len()];
                let (cs, vs) = b.row(r);
                for (&(cb, lc), &v) in cs.iter().zip(vs) {
                    d[cols.offset(cb as usize) + lc as usize] += v;
                }
                d
            })
            .collect()
    }

    #[test]
    fn rows_become_the_same_matrix_as_the_general_assembly() {
        let (b, rows, cols, _) = sample();
        let direct: SegmentedMatrix<f64> = b.to_matrix(&rows, &cols).unwrap();
        let general = SegmentedMatrix::<f64>::assemble(&rows, &cols, |br, asm| {
            for lr in 0..rows.size(br) {
                let (cs, vs) = b.row(rows.offset(br) + lr);
                for (&(cb, lc), &v) in cs.iter().zip(vs) {
                    asm.add_local(lr, cb as usize, lc as usize, v)?;
                }
            }
            Ok(())
        })
        .unwrap();
        assert_eq!(direct.to_csr(), general.to_csr());
        assert_eq!(direct.num_stored_blocks(), general.num_stored_blocks());
        // The per-entry local rows (used by SpMV and transpose) agree too.
        let x: Vec<f64> = (0..cols.len()).map(|i| (i % 13) as f64 - 6.0).collect();
        let (mut y1, mut y2) = (vec![0.0; rows.len()], vec![0.0; rows.len()]);
        direct.spmv(&x, &mut y1).unwrap();
        general.spmv(&x, &mut y2).unwrap();
        assert_eq!(y1, y2);
        assert_eq!(direct.transpose().to_csr(), general.transpose().to_csr());
    }

    #[test]
    fn gram_equals_the_dense_weighted_product() {
        let (b, rows, cols, w) = sample();
        let bm: SegmentedMatrix<f64> = b.to_matrix(&rows, &cols).unwrap();
        let a: SegmentedMatrix<f64> = b.gram(&bm.transpose(), Some(&w)).unwrap();
        let d = dense_b(&b, &cols);
        let n = cols.len();
        let mut worst = 0.0f64;
        for i in 0..n {
            for j in 0..n {
                let e: f64 = (0..rows.len()).map(|f| d[f][i] * w[f] * d[f][j]).sum();
                worst = worst.max((a.get(i, j) - e).abs());
            }
        }
        assert!(worst < 1e-9, "{worst}");
        assert!(a.is_symmetric(1e-12));
        let ones: SegmentedMatrix<f64> = b.gram(&bm.transpose(), None).unwrap();
        let e00: f64 = (0..rows.len()).map(|f| d[f][0] * d[f][0]).sum();
        assert!((ones.get(0, 0) - e00).abs() < 1e-9);
        // The general route gives the same matrix up to the summation order (and explicit
        // zeros: B has a few zero entries, which the Gram kernel skips).
        let general = bm.transpose().spgemm(&bm).unwrap();
        let (g, o) = (general.to_dense(), ones.to_dense());
        assert!(g
            .iter()
            .zip(&o)
            .all(|(x, y)| (x - y).abs() <= 1e-12 * x.abs().max(1.0)));
        assert!(ones.nnz() <= general.nnz() && ones.nnz() + 10 > general.nnz());
    }

    #[test]
    fn bad_rows_are_errors() {
        let rows = BlockPartition::from_sizes(&[1]).unwrap();
        let cols = BlockPartition::from_sizes(&[2]).unwrap();
        let mut b = RowMajor::with_capacity(0, 0);
        b.push_row(&[(0, 2)], &[1.0]);
        assert!(matches!(
            b.to_matrix::<f64>(&rows, &cols),
            Err(SparseError::IndexOutOfRange {
                what: "local column",
                ..
            })
        ));
        let mut b = RowMajor::with_capacity(0, 0);
        b.push_row(&[(1, 0)], &[1.0]);
        assert!(matches!(
            b.to_matrix::<f64>(&rows, &cols),
            Err(SparseError::IndexOutOfRange {
                what: "column block",
                ..
            })
        ));
        let mut b = RowMajor::with_capacity(0, 0);
        b.push_row(&[(0, 0)], &[f64::NAN]);
        assert!(matches!(
            b.to_matrix::<f64>(&rows, &cols),
            Err(SparseError::NonFiniteEntry { row: 0, col: 0 })
        ));
        let two = BlockPartition::from_sizes(&[2]).unwrap();
        assert!(matches!(
            b.to_matrix::<f64>(&two, &cols),
            Err(SparseError::DimensionMismatch { .. })
        ));
    }
}
