//! Transpose, sparse matrix-matrix product and the Galerkin product `P^T A P`, all parallel
//! over output block rows: each block row is computed independently from read-only inputs,
//! so there are no locks and the result is the same at any thread count.

use super::vector::{large_for_overwrite, zeroed_large};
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
        let mut out = Payload::<T>::new(block_lptr[nnzb], block_entry[nnzb]);
        out.rows()
            .for_each(&lptr_row, &entry_row, 0, nbc, 0, 0, &|j, o| {
                let nr = rows_t.size(j);
                let mut base = 0usize;
                for (q, &(_, b)) in src[start[j]..start[j + 1]].iter().enumerate() {
                    // The entries are read with their local rows: the source's row pointers
                    // are not needed (and may not be built, for a product's output).
                    let e0 = self.block_entry[b];
                    let e1 = self.block_entry[b + 1];
                    let n = e1 - e0;
                    let (src_cols, src_vals) = (&self.local_col[e0..e1], &self.values[e0..e1]);
                    let ptr = &mut o.local_ptr[q * (nr + 1)..(q + 1) * (nr + 1)];
                    // Counts shifted by two and summed, so that `ptr[c + 1]` is the fill cursor
                    // of output row c and ends as its end: no separate cursor array.
                    for &c in src_cols {
                        if let Some(p) = ptr.get_mut(c as usize + 2) {
                            *p += 1;
                        }
                    }
                    for r in 2..nr + 1 {
                        ptr[r] += ptr[r - 1];
                    }
                    let lc = &mut o.local_col[base..base + n];
                    let lr = &mut o.local_row[base..base + n];
                    let vs = &mut o.values[base..base + n];
                    let src_rows = &self.local_row[e0..e1];
                    for ((&r, &c), &w) in src_rows.iter().zip(src_cols).zip(src_vals) {
                        let slot = &mut ptr[c as usize + 1];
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
        SegmentedMatrix::from_raw(
            rows_t,
            cols_t,
            start,
            block_col,
            block_entry,
            block_lptr,
            out.local_ptr,
            out.local_col,
            out.local_row,
            out.values,
        )
    }

    /// `C = A B` (Gustavson's row-by-row product, in parallel over block rows of `A`, f64
    /// accumulation in a fixed order). The column partition of `A` must equal the row
    /// partition of `B`.
    ///
    /// Two passes over the block rows of `A`. The symbolic pass counts the entries of every
    /// output block with bit masks: each row of `B` is summarised by one 128-bit column mask
    /// per block it touches (for a 7-point stencil: the diagonal block plus one per tile face
    /// the cell lies on, about 2 instead of its 7 entries), so counting costs a fraction of
    /// the product. Both passes walk the rows of `A` and `B` merged across their blocks
    /// (row-major copies built once, in parallel), so no empty local row is visited. The
    /// symbolic pass keeps every output row's masks (slot and 128-bit mask per touched output
    /// block: 20 bytes each, about 30% of the output's bytes for an f64 stencil product), so
    /// the numeric pass only multiplies and adds into a dense accumulator and reads the masks
    /// out. The output arrays are laid out once and the numeric pass writes every block row in
    /// place, block-major, with no intermediate copy.
    pub fn spgemm(&self, b: &SegmentedMatrix<T>) -> Result<SegmentedMatrix<T>, SparseError> {
        if self.cols != b.rows {
            return Err(SparseError::DimensionMismatch {
                what: "SpGEMM: rows of B (the column partition of A must equal B's row partition)",
                expected: self.num_cols(),
                got: b.num_rows(),
            });
        }
        // Merged rows address a block by a 24-bit position in its block row.
        for (m, what) in [
            (
                b,
                "SpGEMM: stored blocks in a block row of B (at most 2^24)",
            ),
            (
                self,
                "SpGEMM: stored blocks in a block row of A (at most 2^24)",
            ),
        ] {
            if let Some(k) = (0..m.rows.num_blocks())
                .find(|&k| m.block_row_ptr[k + 1] - m.block_row_ptr[k] >= 1 << 24)
            {
                return Err(SparseError::IndexOutOfRange {
                    what,
                    index: k,
                    len: 1 << 24,
                });
            }
        }
        let merged: Vec<MergedRows<T>> = (0..b.rows.num_blocks())
            .into_par_iter()
            .map(|k| MergedRows::new(b, k))
            .collect();
        let same = std::ptr::eq(self, b);
        let merged_a: Vec<MergedRows<T>> = if same {
            Vec::new()
        } else {
            (0..self.rows.num_blocks())
                .into_par_iter()
                .map(|i| MergedRows::new(self, i))
                .collect()
        };
        let merged_a = if same { &merged } else { &merged_a };
        let plans: Vec<RowPlan> = (0..self.rows.num_blocks())
            .into_par_iter()
            .map_init(Scratch::default, |s, i| {
                self.spgemm_plan(b, &merged_a[i], &merged, i, s)
            })
            .collect();
        // Output layout from the counts.
        let nbr = self.rows.num_blocks();
        let mut block_row_ptr = Vec::with_capacity(nbr + 1);
        let mut block_col = Vec::new();
        let mut block_entry = vec![0usize];
        let mut block_lptr = vec![0usize];
        let mut entry_row = Vec::with_capacity(nbr + 1);
        block_row_ptr.push(0);
        for (i, plan) in plans.iter().enumerate() {
            entry_row.push(*block_entry.last().unwrap_or(&0));
            let stride = self.rows.size(i) + 1;
            for (&j, &n) in plan.cand.iter().zip(&plan.count) {
                if n > 0 {
                    block_col.push(j);
                    block_entry.push(block_entry.last().unwrap_or(&0) + n as usize);
                    block_lptr.push(block_lptr.last().unwrap_or(&0) + stride);
                }
            }
            block_row_ptr.push(block_col.len());
        }
        entry_row.push(*block_entry.last().unwrap_or(&0));
        let nnz = entry_row[nbr];
        // The local row pointers are left to be built from the local rows when a kernel first
        // needs them (a seventh of the output's bytes: 126 u16 per block, most of them for
        // blocks of a few entries), so they are neither written nor page-cleared here.
        let no_lptr = vec![0usize; nbr + 1];
        let mut out = Payload::<T>::new(0, nnz);
        out.rows()
            .for_each(&no_lptr, &entry_row, 0, nbr, 0, 0, &|i, o| {
                SCRATCH.with(|s| {
                    self.spgemm_numeric(&merged_a[i], &merged, &plans[i], i, o, &mut s.borrow_mut())
                })
            });
        Ok(SegmentedMatrix::from_raw(
            self.rows.clone(),
            b.cols.clone(),
            block_row_ptr,
            block_col,
            block_entry,
            block_lptr,
            std::sync::OnceLock::new(),
            out.local_col,
            out.local_row,
            out.values,
        ))
    }

    /// Symbolic pass of block row `i`: the candidate output block columns, the slot of every
    /// B block met, and the number of entries of every candidate block.
    fn spgemm_plan(
        &self,
        b: &SegmentedMatrix<T>,
        ma: &MergedRows<T>,
        merged: &[MergedRows<T>],
        i: usize,
        s: &mut Scratch,
    ) -> RowPlan {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("popcnt") {
            // SAFETY: the CPU has the POPCNT instruction (checked just above).
            return unsafe { self.spgemm_plan_popcnt(b, ma, merged, i, s) };
        }
        self.spgemm_plan_any(b, ma, merged, i, s)
    }

    /// [`Self::spgemm_plan_any`] compiled with the POPCNT instruction: the x86-64 baseline
    /// lacks it, and counting the entries of every output row's masks is a software popcount
    /// of about a dozen instructions per 64-bit word without it.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "popcnt")]
    unsafe fn spgemm_plan_popcnt(
        &self,
        b: &SegmentedMatrix<T>,
        ma: &MergedRows<T>,
        merged: &[MergedRows<T>],
        i: usize,
        s: &mut Scratch,
    ) -> RowPlan {
        self.spgemm_plan_any(b, ma, merged, i, s)
    }

    #[inline(always)]
    fn spgemm_plan_any(
        &self,
        b: &SegmentedMatrix<T>,
        ma: &MergedRows<T>,
        merged: &[MergedRows<T>],
        i: usize,
        s: &mut Scratch,
    ) -> RowPlan {
        let nr = self.rows.size(i);
        let a_cols = &self.block_col[self.block_row_ptr[i]..self.block_row_ptr[i + 1]];
        let mut cand = Vec::new();
        for &k in a_cols {
            let k = k as usize;
            cand.extend_from_slice(&b.block_col[b.block_row_ptr[k]..b.block_row_ptr[k + 1]]);
        }
        cand.sort_unstable();
        cand.dedup();
        let m = cand.len();
        let mut slot = Vec::new();
        let mut slot_start = Vec::with_capacity(a_cols.len() + 1);
        for &k in a_cols {
            let k = k as usize;
            slot_start.push(slot.len() as u32);
            for &j in &b.block_col[b.block_row_ptr[k]..b.block_row_ptr[k + 1]] {
                slot.push(cand.binary_search(&j).unwrap_or(0) as u32);
            }
        }
        slot_start.push(slot.len() as u32);
        let mut count = vec![0u32; m];
        let mut mask_ptr = Vec::with_capacity(nr + 1);
        mask_ptr.push(0u32);
        let mut mask_slot = Vec::with_capacity(4 * nr);
        let mut mask_bits = Vec::with_capacity(4 * nr);
        s.bits.clear();
        s.bits.resize(m, [0; 2]);
        s.touched.clear();
        s.touched.resize(m + 1, 0);
        // Plain slices (see the numeric pass).
        let bits: &mut [[u64; 2]] = &mut s.bits;
        let touched: &mut [u32] = &mut s.touched;
        for r in 0..nr {
            let mut nt = 0;
            for ea in ma.ptr[r] as usize..ma.ptr[r + 1] as usize {
                let key = ma.key[ea];
                let q = (key >> 8) as usize;
                let c = (key & 0xff) as usize;
                let mb = &merged[a_cols[q] as usize];
                let sl = &slot[slot_start[q] as usize..slot_start[q + 1] as usize];
                let (m0, m1) = (mb.mptr[c] as usize, mb.mptr[c + 1] as usize);
                for (&mq, mbits) in mb.mq[m0..m1].iter().zip(&mb.mbits[m0..m1]) {
                    let t = sl[mq as usize] as usize;
                    let w = &mut bits[t];
                    // Branch-free first-touch record (`touched` has one spare entry).
                    touched[nt] = t as u32;
                    nt += (w[0] | w[1] == 0) as usize;
                    w[0] |= mbits[0];
                    w[1] |= mbits[1];
                }
            }
            // The row's column masks are kept, which spares the numeric pass the mask work.
            for &t in &touched[..nt] {
                let w = &mut bits[t as usize];
                count[t as usize] += w[0].count_ones() + w[1].count_ones();
                mask_slot.push(t);
                mask_bits.push(*w);
                *w = [0; 2];
            }
            mask_ptr.push(mask_slot.len() as u32);
        }
        RowPlan {
            cand,
            count,
            slot,
            slot_start,
            mask_ptr,
            mask_slot,
            mask_bits,
        }
    }

    /// Numeric pass of block row `i`, written in place into its output slices.
    fn spgemm_numeric(
        &self,
        ma: &MergedRows<T>,
        merged: &[MergedRows<T>],
        plan: &RowPlan,
        i: usize,
        o: OutRows<'_, T>,
        s: &mut Scratch,
    ) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("bmi1") && std::is_x86_feature_detected!("bmi2") {
            // SAFETY: the CPU has BMI1 and BMI2 (checked just above).
            return unsafe { self.spgemm_numeric_bmi(ma, merged, plan, i, o, s) };
        }
        self.spgemm_numeric_any(ma, merged, plan, i, o, s)
    }

    /// [`Self::spgemm_numeric_any`] compiled with BMI1 and BMI2 (flag-free shifts for the
    /// accumulator index, `tzcnt`/`blsr` for the read-out's set-bit walk).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "bmi1,bmi2")]
    unsafe fn spgemm_numeric_bmi(
        &self,
        ma: &MergedRows<T>,
        merged: &[MergedRows<T>],
        plan: &RowPlan,
        i: usize,
        o: OutRows<'_, T>,
        s: &mut Scratch,
    ) {
        self.spgemm_numeric_any(ma, merged, plan, i, o, s)
    }

    #[inline(always)]
    fn spgemm_numeric_any(
        &self,
        ma: &MergedRows<T>,
        merged: &[MergedRows<T>],
        plan: &RowPlan,
        i: usize,
        o: OutRows<'_, T>,
        s: &mut Scratch,
    ) {
        let nr = self.rows.size(i);
        let a_cols = &self.block_col[self.block_row_ptr[i]..self.block_row_ptr[i + 1]];
        let m = plan.cand.len();
        // Entry cursor of every slot (relative to the block row).
        s.cursor.clear();
        let mut e = 0usize;
        for &n in &plan.count {
            s.cursor.push(e);
            e += n as usize;
        }
        if s.acc.len() < 128 * m {
            s.acc.resize(128 * m, 0.0);
        }
        // Plain slices, so that the output stores (u8 slices may alias anything as far as
        // the optimiser knows) do not force the scratch vectors' pointers to be reloaded.
        let acc: &mut [f64] = &mut s.acc[..128 * m];
        let cursor: &mut [usize] = &mut s.cursor;
        let mask_slot: &[u32] = &plan.mask_slot;
        let mask_bits: &[[u64; 2]] = &plan.mask_bits;
        let OutRows {
            local_ptr: _,
            local_col: lc,
            local_row: lr,
            values: vs,
        } = o;
        for r in 0..nr {
            for ea in ma.ptr[r] as usize..ma.ptr[r + 1] as usize {
                let key = ma.key[ea];
                let v = ma.val[ea].to_f64();
                let q = (key >> 8) as usize;
                let c = (key & 0xff) as usize;
                let mb = &merged[a_cols[q] as usize];
                let sl = &plan.slot[plan.slot_start[q] as usize..plan.slot_start[q + 1] as usize];
                let (e0, e1) = (mb.ptr[c] as usize, mb.ptr[c + 1] as usize);
                for (&key, &w) in mb.key[e0..e1].iter().zip(&mb.val[e0..e1]) {
                    let idx = ((sl[(key >> 8) as usize] as usize) << 7) | (key & 0x7f) as usize;
                    acc[idx] += v * w.to_f64();
                }
            }
            let (m0, m1) = (plan.mask_ptr[r] as usize, plan.mask_ptr[r + 1] as usize);
            for (&t, bits) in mask_slot[m0..m1].iter().zip(&mask_bits[m0..m1]) {
                let t = t as usize;
                let mut p = cursor[t];
                for (half, &word) in bits.iter().enumerate() {
                    let mut x = word;
                    while x != 0 {
                        let c = (half << 6) | x.trailing_zeros() as usize;
                        let idx = (t << 7) | c;
                        lc[p] = c as u8;
                        lr[p] = r as u8;
                        vs[p] = T::from_f64(acc[idx]);
                        acc[idx] = 0.0;
                        p += 1;
                        x &= x - 1;
                    }
                }
                cursor[t] = p;
            }
        }
    }

    /// The Galerkin product `P^T A P` (with `self` = A), built from [`Self::transpose`] and two
    /// [`Self::spgemm`]s.
    pub fn galerkin(&self, p: &SegmentedMatrix<T>) -> Result<SegmentedMatrix<T>, SparseError> {
        let ap = self.spgemm(p)?;
        p.transpose().spgemm(&ap)
    }
}

/// The payload arrays of a product's output (in huge pages when large and fresh).
struct Payload<T> {
    local_ptr: Vec<u16>,
    local_col: Vec<u8>,
    local_row: Vec<u8>,
    values: Vec<T>,
}

impl<T: Clone + Default + Send + 'static> Payload<T> {
    /// Zeroed local row pointers (the transpose counts into them) and entry arrays that the
    /// caller overwrites entry by entry, recycled from dropped matrices when possible.
    fn new(local_ptrs: usize, entries: usize) -> Self {
        Self {
            local_ptr: zeroed_large(local_ptrs),
            local_col: large_for_overwrite(entries),
            local_row: large_for_overwrite(entries),
            values: large_for_overwrite(entries),
        }
    }

    fn rows(&mut self) -> OutRows<'_, T> {
        OutRows {
            local_ptr: &mut self.local_ptr,
            local_col: &mut self.local_col,
            local_row: &mut self.local_row,
            values: &mut self.values,
        }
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

/// The rows of one block row of B merged across its blocks, with a column mask per row and
/// touched block for the symbolic pass.
struct MergedRows<T> {
    ptr: Vec<u32>,
    /// Block position within the block row (high 24 bits) and local column (low 8 bits).
    key: Vec<u32>,
    /// Values in the matrix's own type (half the memory for f32 matrices).
    val: Vec<T>,
    /// The masks of row `c` are `mptr[c]..mptr[c + 1]`: block position and 128-bit mask of
    /// local columns.
    mptr: Vec<u32>,
    mq: Vec<u32>,
    mbits: Vec<[u64; 2]>,
}

impl<T: Scalar> MergedRows<T> {
    /// Block row `k` of `b`, merged: a counting pass over the blocks' local rows sizes the
    /// rows, then each block streams its rows into place (blocks in order, so every merged row
    /// lists its entries by block, then by column). The local row pointers are not read, so a
    /// product's output (which has them unbuilt) is merged without building them.
    fn new(b: &SegmentedMatrix<T>, k: usize) -> Self {
        let nk = b.rows.size(k);
        let blocks = b.block_row_ptr[k]..b.block_row_ptr[k + 1];
        let mut ptr = vec![0u32; nk + 1];
        let mut mptr = vec![0u32; nk + 1];
        for bb in blocks.clone() {
            let lr = &b.local_row[b.block_entry[bb]..b.block_entry[bb + 1]];
            let mut prev = usize::MAX;
            for &r in lr {
                let r = r as usize;
                if let (Some(p), Some(m)) = (ptr.get_mut(r + 1), mptr.get_mut(r + 1)) {
                    *p += 1;
                    *m += (r != prev) as u32;
                }
                prev = r;
            }
        }
        for c in 0..nk {
            ptr[c + 1] += ptr[c];
            mptr[c + 1] += mptr[c];
        }
        let nnz = ptr[nk] as usize;
        let nm = mptr[nk] as usize;
        let mut key = vec![0u32; nnz];
        let mut val = vec![T::default(); nnz];
        let mut mq = vec![0u32; nm];
        let mut mbits = vec![[0u64; 2]; nm];
        let mut cur: Vec<u32> = ptr[..nk].to_vec();
        let mut mcur: Vec<u32> = mptr[..nk].to_vec();
        for (q, bb) in blocks.enumerate() {
            let e0 = b.block_entry[bb];
            let e1 = b.block_entry[bb + 1];
            let lr = &b.local_row[e0..e1];
            let lc = &b.local_col[e0..e1];
            let vs = &b.values[e0..e1];
            // The block's entries run row by row: each run of one local row is a row here.
            let mut t = 0;
            while t < lr.len() {
                let s = t;
                let c = lr[s] as usize;
                while t < lr.len() && lr[t] as usize == c {
                    t += 1;
                }
                let mut mask = [0u64; 2];
                let mut p = cur[c] as usize;
                for (&c2, &v) in lc[s..t].iter().zip(&vs[s..t]) {
                    key[p] = ((q as u32) << 8) | c2 as u32;
                    val[p] = v;
                    mask[(c2 >> 6) as usize & 1] |= 1 << (c2 & 63);
                    p += 1;
                }
                cur[c] = p as u32;
                let mi = mcur[c] as usize;
                mq[mi] = q as u32;
                mbits[mi] = mask;
                mcur[c] += 1;
            }
        }
        MergedRows {
            ptr,
            key,
            val,
            mptr,
            mq,
            mbits,
        }
    }
}

/// The symbolic result of one output block row.
struct RowPlan {
    /// Candidate output block columns (sorted) and the entries of each.
    cand: Vec<u32>,
    count: Vec<u32>,
    /// Slot in `cand` of every B block met, grouped by A block (`slot_start`).
    slot: Vec<u32>,
    slot_start: Vec<u32>,
    /// The column masks of every local row: `mask_ptr[r]..mask_ptr[r + 1]` index the slots
    /// it touches (increasing) and their 128-bit masks of local columns.
    mask_ptr: Vec<u32>,
    mask_slot: Vec<u32>,
    mask_bits: Vec<[u64; 2]>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

/// Per-thread scratch of the SpGEMM (reused across block rows). `acc` is all zero between
/// uses: every entry set by a row is reset when the row is read out.
#[derive(Default)]
struct Scratch {
    acc: Vec<f64>,
    bits: Vec<[u64; 2]>,
    touched: Vec<u32>,
    cursor: Vec<usize>,
}
