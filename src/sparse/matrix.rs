//! The segmented block-sparse matrix: generalised CSR over blocks with per-block CSR payloads,
//! parallel lock-free assembly, SpMV (with a band form of the blocks that lie on a few
//! diagonals, built on first use), diagonal extraction and the symmetry check.

use super::vector::{for_each_block_mut, for_each_block_mut_with, recycle};
use super::{BlockPartition, Scalar, SparseError};
use rayon::prelude::*;
use std::sync::OnceLock;

/// A sparse matrix whose rows and columns are cut into blocks (one block per tile, at most 125
/// unknowns), storing only the non-zero blocks.
///
/// Layout (all flat arrays, indices not pointers):
/// - `block_row_ptr[I]..block_row_ptr[I+1]` are the stored blocks of block row `I`, with sorted
///   block-column indices `block_col[b]`;
/// - block `b` is a small CSR matrix of `rows.size(I)` local rows: its local row pointer is
///   `local_ptr()[block_lptr[b]..][..rows.size(I) + 1]` (u16, relative to the block's first
///   entry `block_entry[b]`), its entries are `local_col` (u8, sorted within a row), their
///   local rows `local_row` and `values`.
///
/// The local row pointers may be built lazily from `local_row` (a product's output does not
/// write them: they are a seventh of its bytes, and products of products never read them).
///
/// The first SpMV also builds a band form of the blocks whose entries lie on a few diagonals
/// (the diagonal block of a stencil; see [`Bands`]), which later SpMVs and smoother sweeps
/// use instead of those blocks' payloads.
#[derive(Debug)]
pub struct SegmentedMatrix<T: Scalar> {
    pub(crate) rows: BlockPartition,
    pub(crate) cols: BlockPartition,
    pub(crate) block_row_ptr: Vec<usize>,
    pub(crate) block_col: Vec<u32>,
    pub(crate) block_entry: Vec<usize>,
    pub(crate) block_lptr: Vec<usize>,
    /// Built from `local_row` on first use when the constructor did not provide it; read it
    /// through [`Self::local_ptr`].
    local_ptr: OnceLock<Vec<u16>>,
    pub(crate) local_col: Vec<u8>,
    /// Local row of every entry (always present; redundant with the local row pointers; lets
    /// SpMV stream the entries of a block without visiting its empty rows).
    pub(crate) local_row: Vec<u8>,
    pub(crate) values: Vec<T>,
    /// Built from the payload on first use; code that changes `values` in place must do so
    /// on a matrix whose bands were not built yet (a clone starts without them).
    pub(crate) bands: OnceLock<Bands<T>>,
}

impl<T: Scalar> Drop for SegmentedMatrix<T> {
    /// The large entry arrays go to the pool that the outputs of later products and
    /// transposes are taken from (see `vector::recycle`): their pages need no clearing there.
    fn drop(&mut self) {
        recycle(std::mem::take(&mut self.values));
        recycle(std::mem::take(&mut self.local_col));
        recycle(std::mem::take(&mut self.local_row));
    }
}

impl<T: Scalar> Clone for SegmentedMatrix<T> {
    /// The clone starts without the band form (it is rebuilt on its first SpMV), so a clone
    /// whose values are then changed in place never runs on stale bands.
    fn clone(&self) -> Self {
        self.with_values(self.values.clone())
    }
}

/// Work arrays of [`SegmentedMatrix::block_row_times`], made once per run of blocks (see
/// [`for_each_block_mut_with`]) rather than once per block: clearing them whole for every block
/// cost as much as a 125-row block's arithmetic. 256 entries so that u8 local indices need no
/// bounds checks; a block clears (or overwrites) only the entries it reads.
pub(crate) struct RowScratch {
    /// The block row's result (the first `rows.size(i)` entries).
    pub(crate) acc: [f64; 256],
    /// The x block in f64, for a dense block run from its payload.
    xl: [f64; 256],
    /// A dense block's band sums, added to `acc` as one term per row.
    sum: [f64; 256],
}

impl RowScratch {
    pub(crate) fn new() -> Self {
        Self {
            acc: [0.0; 256],
            xl: [0.0; 256],
            sum: [0.0; 256],
        }
    }
}

/// The SpMV form of the stored blocks whose entries lie on a few diagonals (`local column -
/// local row` constant), such as the diagonal block of a 7-point stencil (7 diagonals, 725
/// entries in 813 band slots for an interior 5³ tile) and its two z-face blocks (one band of
/// 25 rows each; the x and y faces, 25 entries spread over 121 and 101 rows, keep their
/// payload). Each band is a dense run of values
/// over consecutive local rows, holes stored as zeros, so the SpMV of such a block is a few
/// contiguous multiply-add loops (vectorised, no index loads) instead of 125 short rows of
/// indexed loads whose variable lengths mispredict.
///
/// Bit-identical to the payload: the bands of a block run in increasing diagonal, i.e. every
/// row adds its terms in increasing column order as the payload does (into the row sum for a
/// dense block, straight into the accumulator for a sparse one), and a hole adds
/// `0 · x = ±0`, which leaves a sum that started at +0.0 unchanged (such a sum is never -0.0
/// in round-to-nearest). That holds for finite `x` only (`0 · ∞` is NaN), so a block whose x block holds
/// a non-finite value runs from its payload.
#[derive(Debug)]
pub(crate) struct Bands<T> {
    /// Bands of stored block `b`: `ptr[b]..ptr[b + 1]` (empty: the block runs from its payload).
    ptr: Vec<usize>,
    band: Vec<Band>,
    vals: Vec<T>,
}

#[derive(Clone, Copy, Debug)]
struct Band {
    /// First local row and number of rows.
    r0: u16,
    len: u16,
    /// Local column minus local row.
    d: i16,
    /// First value in `vals`.
    v0: usize,
}

/// Diagonals are indexed by `local column - local row + DIAG0` (local indices are below 128).
const DIAG0: i32 = 128;
/// A block gets bands when they hold at most 1.5 slots per entry and 8 rows per band on
/// average (the 7-point diagonal block: 1.12 slots per entry, 116 rows per band).
const BAND_SLOTS_PER_ENTRY: (usize, usize) = (3, 2);
const BAND_MIN_ROWS: usize = 8;

impl<T: Scalar> Bands<T> {
    fn build(m: &SegmentedMatrix<T>) -> Self {
        let nbr = m.rows.num_blocks();
        // Built before the parallel loops below, whose blocks read it (and so are the SpMV's,
        // which get the bands first).
        m.local_ptr();
        // Band descriptors per block row (small), then the values in parallel into place.
        let per_row: Vec<(Vec<usize>, Vec<Band>)> = (0..nbr)
            .into_par_iter()
            .map(|i| {
                let nr = m.rows.size(i);
                let mut counts = Vec::new();
                let mut bands = Vec::new();
                let mut v0 = 0usize;
                for b in m.block_row_ptr[i]..m.block_row_ptr[i + 1] {
                    let n0 = bands.len();
                    block_bands(m.block(b, nr), nr, &mut bands, &mut v0);
                    counts.push(bands.len() - n0);
                }
                (counts, bands)
            })
            .collect();
        let nnzb = m.block_col.len();
        let mut ptr = Vec::with_capacity(nnzb + 1);
        ptr.push(0);
        let mut band = Vec::new();
        let mut val_row = Vec::with_capacity(nbr + 1);
        val_row.push(0usize);
        for (counts, bands) in &per_row {
            let base = *val_row.last().unwrap_or(&0);
            for &c in counts {
                ptr.push(ptr.last().unwrap_or(&0) + c);
            }
            band.extend(bands.iter().map(|bd| Band {
                v0: bd.v0 + base,
                ..*bd
            }));
            let n = bands.last().map_or(0, |bd| bd.v0 + bd.len as usize);
            val_row.push(base + n);
        }
        let mut vals = vec![T::default(); *val_row.last().unwrap_or(&0)];
        for_each_block_mut(&val_row, &mut vals, &|i, out: &mut [T]| {
            let nr = m.rows.size(i);
            let base = val_row[i];
            for b in m.block_row_ptr[i]..m.block_row_ptr[i + 1] {
                let bands = &band[ptr[b]..ptr[b + 1]];
                if bands.is_empty() {
                    continue;
                }
                let mut which = [0u8; 256];
                for (k, bd) in bands.iter().enumerate() {
                    which[(bd.d as i32 + DIAG0) as usize] = k as u8;
                }
                let blk = m.block(b, nr);
                for r in 0..nr {
                    let (cs, vs) = blk.row(r);
                    for (&c, &v) in cs.iter().zip(vs) {
                        let bd = &bands[which[(c as i32 - r as i32 + DIAG0) as usize] as usize];
                        out[bd.v0 - base + r - bd.r0 as usize] = v;
                    }
                }
            }
        });
        Bands { ptr, band, vals }
    }

    fn memory_bytes(&self) -> usize {
        self.ptr.len() * std::mem::size_of::<usize>()
            + self.band.len() * std::mem::size_of::<Band>()
            + self.vals.len() * std::mem::size_of::<T>()
    }
}

/// True when every x value that the bands multiply (holes included) is finite.
/// `out[r] += v · x[r + d]` for every band, band by band in the order given (the order that
/// makes the sum the payload's, see [`Bands`]), reading `x` in place.
#[inline(always)]
fn add_bands<T: Scalar, X: Scalar>(bands: &[Band], vals: &[T], xb: &[X], out: &mut [f64]) {
    for bd in bands {
        let (r0, n) = (bd.r0 as usize, bd.len as usize);
        let c0 = (r0 as isize + bd.d as isize) as usize;
        let (Some(oo), Some(vv), Some(xx)) = (
            out.get_mut(r0..r0 + n),
            vals.get(bd.v0..bd.v0 + n),
            xb.get(c0..c0 + n),
        ) else {
            continue;
        };
        for ((o, &v), &x) in oo.iter_mut().zip(vv).zip(xx) {
            *o += v.to_f64() * x.to_f64();
        }
    }
}

#[inline(always)]
fn bands_see_finite_x<X: Scalar>(bands: &[Band], xb: &[X]) -> bool {
    bands.iter().all(|bd| {
        let c0 = (bd.r0 as isize + bd.d as isize) as usize;
        xb.get(c0..c0 + bd.len as usize).is_some_and(all_finite)
    })
}

/// True when every value is finite (no early exit, so the loop vectorises).
#[inline(always)]
fn all_finite<X: Scalar>(xs: &[X]) -> bool {
    xs.iter().fold(true, |ok, x| ok & x.to_f64().is_finite())
}

/// Appends the bands of one block when it qualifies (see [`BAND_SLOTS_PER_ENTRY`]); `v0` is
/// the running value offset within the block row.
fn block_bands<T>(blk: BlockRef<'_, T>, nr: usize, out: &mut Vec<Band>, v0: &mut usize) {
    let nnz = blk.local_col.len();
    let mut first = [u16::MAX; 256];
    let mut last = [0u16; 256];
    for r in 0..nr {
        let (cs, _) = blk.row(r);
        for &c in cs {
            let d = (c as i32 - r as i32 + DIAG0) as usize;
            if first[d] == u16::MAX {
                first[d] = r as u16;
            }
            last[d] = r as u16;
        }
    }
    let (mut slots, mut m) = (0usize, 0usize);
    for (f, l) in first.iter().zip(&last) {
        if *f != u16::MAX {
            slots += (l - f) as usize + 1;
            m += 1;
        }
    }
    let (num, den) = BAND_SLOTS_PER_ENTRY;
    if slots * den > nnz * num || slots < BAND_MIN_ROWS * m || m > 255 {
        return;
    }
    for (d, (f, l)) in first.iter().zip(&last).enumerate() {
        if *f != u16::MAX {
            let len = l - f + 1;
            out.push(Band {
                r0: *f,
                len,
                d: (d as i32 - DIAG0) as i16,
                v0: *v0,
            });
            *v0 += len as usize;
        }
    }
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
        let mut m = Self::from_raw(
            rows,
            cols,
            block_row_ptr,
            block_col,
            block_entry,
            block_lptr,
            local_ptr,
            local_col,
            Vec::new(),
            values,
        );
        m.local_row = m.compute_local_rows();
        m
    }

    /// A matrix from its raw arrays (see the field docs of [`SegmentedMatrix`]); the band
    /// form is built on the first SpMV. `local_ptr` is either the local row pointers
    /// (`Vec<u16>`) or an empty `OnceLock`, in which case they are built from `local_row` on
    /// first use (by [`Self::local_ptr`]); `block_lptr` lays them out in both cases.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn from_raw(
        rows: BlockPartition,
        cols: BlockPartition,
        block_row_ptr: Vec<usize>,
        block_col: Vec<u32>,
        block_entry: Vec<usize>,
        block_lptr: Vec<usize>,
        local_ptr: impl Into<OnceLock<Vec<u16>>>,
        local_col: Vec<u8>,
        local_row: Vec<u8>,
        values: Vec<T>,
    ) -> Self {
        Self {
            rows,
            cols,
            block_row_ptr,
            block_col,
            block_entry,
            block_lptr,
            local_ptr: local_ptr.into(),
            local_col,
            local_row,
            values,
            bands: OnceLock::new(),
        }
    }

    /// The local row pointers of all blocks (see [`SegmentedMatrix`]), built from
    /// `local_row` on first use.
    ///
    /// Built outside the `OnceLock` (in parallel) for the reason given at [`Self::bands`];
    /// parallel kernels call this before their loops, so that their tasks find it built.
    #[inline]
    pub(crate) fn local_ptr(&self) -> &[u16] {
        if let Some(p) = self.local_ptr.get() {
            return p;
        }
        let built = self.compute_local_ptrs();
        self.local_ptr.get_or_init(|| built)
    }

    /// The local row pointers from the local rows of the entries, in parallel: every block
    /// counts its entries per row, and the counts are summed in place.
    fn compute_local_ptrs(&self) -> Vec<u16> {
        let nbr = self.rows.num_blocks();
        let row_lptrs: Vec<usize> = (0..=nbr)
            .map(|i| self.block_lptr[self.block_row_ptr[i]])
            .collect();
        let mut out = vec![0u16; row_lptrs[nbr]];
        for_each_block_mut(&row_lptrs, &mut out, &|i, lp: &mut [u16]| {
            let nr = self.rows.size(i);
            for b in self.block_row_ptr[i]..self.block_row_ptr[i + 1] {
                let l0 = self.block_lptr[b] - row_lptrs[i];
                let ptr = &mut lp[l0..l0 + nr + 1];
                for &r in &self.local_row[self.block_entry[b]..self.block_entry[b + 1]] {
                    if let Some(p) = ptr.get_mut(r as usize + 1) {
                        *p += 1;
                    }
                }
                for r in 1..nr + 1 {
                    ptr[r] += ptr[r - 1];
                }
            }
        });
        out
    }

    /// The band form of the blocks that lie on a few diagonals, built on first use.
    ///
    /// Built outside the `OnceLock` (in parallel), which then only stores it: a rayon worker
    /// waiting inside `get_or_init` for a parallel build could otherwise be the one that the
    /// build's own tasks wait for, when SpMVs of one matrix run in concurrent tasks. Two
    /// concurrent first calls may both build; one result is kept (they are equal).
    #[inline]
    pub(crate) fn bands(&self) -> &Bands<T> {
        if let Some(b) = self.bands.get() {
            return b;
        }
        let built = Bands::build(self);
        self.bands.get_or_init(|| built)
    }

    /// The local row of every entry, from the local row pointers, in parallel.
    pub(crate) fn compute_local_rows(&self) -> Vec<u8> {
        let nbr = self.rows.num_blocks();
        let row_entries: Vec<usize> = (0..=nbr)
            .map(|i| self.block_entry[self.block_row_ptr[i]])
            .collect();
        let mut out = vec![0u8; self.values.len()];
        let local_ptr = self.local_ptr();
        for_each_block_mut(&row_entries, &mut out, &|i, lr: &mut [u8]| {
            let nr = self.rows.size(i);
            for b in self.block_row_ptr[i]..self.block_row_ptr[i + 1] {
                let e0 = self.block_entry[b] - row_entries[i];
                let lp = &local_ptr[self.block_lptr[b]..self.block_lptr[b] + nr + 1];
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
            + self.local_ptr.get().map_or(0, |p| p.len() * 2)
            + self.local_col.len()
            + self.local_row.len()
            + self.values.len() * size_of::<T>()
            + self.bands.get().map_or(0, Bands::memory_bytes)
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
            local_ptr: &self.local_ptr()[l0..l0 + nr + 1],
            local_col: &self.local_col[e0..e1],
            values: &self.values[e0..e1],
        }
    }

    /// The matrix with values converted to another scalar type.
    pub fn convert<U: Scalar>(&self) -> SegmentedMatrix<U> {
        self.with_values(
            self.values
                .par_iter()
                .map(|v| U::from_f64(v.to_f64()))
                .collect(),
        )
    }

    /// This matrix's structure (copied, without the band form) with `values` in its entry
    /// order.
    fn with_values<U: Scalar>(&self, values: Vec<U>) -> SegmentedMatrix<U> {
        SegmentedMatrix::from_raw(
            self.rows.clone(),
            self.cols.clone(),
            self.block_row_ptr.clone(),
            self.block_col.clone(),
            self.block_entry.clone(),
            self.block_lptr.clone(),
            self.local_ptr.clone(),
            self.local_col.clone(),
            self.local_row.clone(),
            values,
        )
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
        let bands = self.bands();
        let f = |i, yb: &mut [Y], scratch: &mut RowScratch| {
            let acc = self.block_row_times(bands, i, x, scratch);
            if b == 0.0 {
                for (y, &s) in yb.iter_mut().zip(acc.iter()) {
                    *y = Y::from_f64(a * s);
                }
            } else {
                for (y, &s) in yb.iter_mut().zip(acc.iter()) {
                    *y = Y::from_f64(a * s + b * y.to_f64());
                }
            }
        };
        for_each_block_mut_with(self.rows.offsets(), y, &RowScratch::new, &f);
        Ok(())
    }

    /// `r = b - A x` in one pass (bit for bit `r = b` followed by
    /// [`spmv_scaled`](Self::spmv_scaled)`(-1, x, 1, r)`).
    pub fn residual(&self, b: &[f64], x: &[f64], r: &mut [f64]) -> Result<(), SparseError> {
        self.check_vectors(x.len(), r.len())?;
        if b.len() != r.len() {
            return Err(SparseError::DimensionMismatch {
                what: "residual right-hand side",
                expected: r.len(),
                got: b.len(),
            });
        }
        let bands = self.bands();
        let f = |i, rb: &mut [f64], scratch: &mut RowScratch| {
            let acc = self.block_row_times(bands, i, x, scratch);
            let bb = &b[self.rows.range(i)];
            for ((r, &s), &b) in rb.iter_mut().zip(acc).zip(bb) {
                // As spmv_scaled's `a * s + b * y` with a = -1, b = 1.
                *r = -s + b;
            }
        };
        for_each_block_mut_with(self.rows.offsets(), r, &RowScratch::new, &f);
        Ok(())
    }

    /// `sum_j A(row r of block row i, j) x_j` for the rows `r` of block row `i`, with `bands`
    /// = [`Self::bands`], in `scratch` (whose accumulator is cleared here, its first
    /// `rows.size(i)` entries only: see [`RowScratch`]).
    #[inline]
    pub(crate) fn block_row_times<'s, X: Scalar>(
        &self,
        bands: &Bands<T>,
        i: usize,
        x: &[X],
        scratch: &'s mut RowScratch,
    ) -> &'s [f64] {
        let nr = self.rows.size(i);
        scratch.acc[..nr].fill(0.0);
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            unsafe { self.block_row_times_avx2(bands, i, x, scratch) };
            return &scratch.acc[..nr];
        }
        self.block_row_times_any(bands, i, x, scratch);
        &scratch.acc[..nr]
    }

    /// [`Self::block_row_times_any`] compiled with AVX2: the band loops convert, multiply and
    /// add four values per instruction instead of two (separate multiply and add, no FMA, so
    /// the result is the same bit for bit).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn block_row_times_avx2<X: Scalar>(
        &self,
        bands: &Bands<T>,
        i: usize,
        x: &[X],
        scratch: &mut RowScratch,
    ) {
        self.block_row_times_any(bands, i, x, scratch)
    }

    #[inline(always)]
    fn block_row_times_any<X: Scalar>(
        &self,
        bands: &Bands<T>,
        i: usize,
        x: &[X],
        scratch: &mut RowScratch,
    ) {
        let nr = self.rows.size(i);
        let RowScratch { acc, xl, sum } = scratch;
        // Built by `bands` (which the callers get first).
        let local_ptr = self.local_ptr();
        for b in self.block_row_ptr[i]..self.block_row_ptr[i + 1] {
            let xb = &x[self.cols.range(self.block_col[b] as usize)];
            let e0 = self.block_entry[b];
            let e1 = self.block_entry[b + 1];
            let lc = &self.local_col[e0..e1];
            let lr = &self.local_row[e0..e1];
            let vs = &self.values[e0..e1];
            if lc.len() > nr {
                // Dense enough (the diagonal block of a stencil).
                let bs = &bands.band[bands.ptr[b]..bands.ptr[b + 1]];
                if !bs.is_empty() && all_finite(xb) {
                    // Band by band in increasing diagonal (see `Bands` for why this is the
                    // payload's sum bit for bit), reading x in place.
                    let s = &mut sum[..nr];
                    s.fill(0.0);
                    add_bands(bs, &bands.vals, xb, s);
                    for (a, &s) in acc[..nr].iter_mut().zip(s.iter()) {
                        *a += s;
                    }
                    continue;
                }
                // The x block is copied to a 256-entry array so that u8 indices need no
                // bounds checks in the inner loop (its entries past the block are whatever
                // an earlier block left: local columns lie inside their block).
                for (d, s) in xl.iter_mut().zip(xb) {
                    *d = s.to_f64();
                }
                // Row by row, the row sum in a register.
                let lp = &local_ptr[self.block_lptr[b]..self.block_lptr[b] + nr + 1];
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
                let bs = &bands.band[bands.ptr[b]..bands.ptr[b + 1]];
                if !bs.is_empty() && bands_see_finite_x(bs, xb) {
                    // A sparse block on a few diagonals (a z face of a stencil: one band of
                    // 25 rows): each band adds straight into the accumulator, in increasing
                    // diagonal, as the scatter below adds the entries of a row.
                    add_bands(bs, &bands.vals, xb, acc);
                    continue;
                }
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
        // Built before the parallel loop (see `local_ptr`).
        self.local_ptr();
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
        self.local_ptr();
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sparse::TiledGrid;

    /// Pseudo-random value in [0, 1) from an index.
    fn hash(i: usize) -> f64 {
        let h = (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        ((h >> 40) as f64) / (1u64 << 24) as f64
    }

    /// A 7-point pattern on the tiled grid with random values and random missing couplings
    /// (holes inside the bands), so that band ends and holes vary from tile to tile.
    fn holey_stencil(n: usize, keep: f64) -> SegmentedMatrix<f64> {
        let grid = TiledGrid::new(n).unwrap();
        let p = grid.partition().clone();
        let n = n as isize;
        SegmentedMatrix::assemble(&p, &p, |t, asm| {
            for l in 0..p.size(t) {
                let (x, y, z) = grid.cell(t, l);
                let row = grid.index(x, y, z);
                asm.add(l, row, 6.0 + hash(row))?;
                for (k, (dx, dy, dz)) in [
                    (-1, 0, 0),
                    (1, 0, 0),
                    (0, -1, 0),
                    (0, 1, 0),
                    (0, 0, -1),
                    (0, 0, 1),
                ]
                .into_iter()
                .enumerate()
                {
                    let (u, v, w) = (x as isize + dx, y as isize + dy, z as isize + dz);
                    if !(0..n).contains(&u) || !(0..n).contains(&v) || !(0..n).contains(&w) {
                        continue;
                    }
                    if hash(row * 7 + k + 1) >= keep {
                        continue;
                    }
                    let col = grid.index(u as usize, v as usize, w as usize);
                    asm.add(l, col, hash(row * 13 + k) - 0.7)?;
                }
            }
            Ok(())
        })
        .unwrap()
    }

    /// `residual` is `b` followed by `spmv_scaled(-1, x, 1, ·)` bit for bit.
    #[test]
    fn residual_is_the_scaled_spmv_bit_for_bit() {
        let a = holey_stencil(13, 0.8);
        let n = a.num_rows();
        let x: Vec<f64> = (0..n).map(|i| hash(3 * i) - 0.5).collect();
        let b: Vec<f64> = (0..n).map(|i| hash(5 * i + 1) - 0.5).collect();
        let mut want = b.clone();
        a.spmv_scaled(-1.0, &x, 1.0, &mut want).unwrap();
        let mut got = vec![f64::NAN; n];
        a.residual(&b, &x, &mut got).unwrap();
        assert_eq!(bits(&got), bits(&want));
        assert!(a.residual(&b[1..], &x, &mut got).is_err());
    }

    /// `A x` row block by row block with the given bands (an empty band set runs every block
    /// from its payload).
    fn times<T: Scalar>(a: &SegmentedMatrix<T>, bands: &Bands<T>, x: &[f64]) -> Vec<f64> {
        let mut y = Vec::with_capacity(a.num_rows());
        for i in 0..a.rows.num_blocks() {
            let mut scratch = RowScratch::new();
            // Stale values in the scratch (as a run of blocks leaves them) must not matter.
            scratch.acc.fill(f64::NAN);
            scratch.xl.fill(f64::NAN);
            scratch.sum.fill(f64::NAN);
            y.extend_from_slice(a.block_row_times(bands, i, x, &mut scratch));
        }
        y
    }

    fn no_bands<T: Scalar>(a: &SegmentedMatrix<T>) -> Bands<T> {
        Bands {
            ptr: vec![0; a.block_col.len() + 1],
            band: Vec::new(),
            vals: Vec::new(),
        }
    }

    fn bits(v: &[f64]) -> Vec<u64> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    #[test]
    fn the_stencil_gets_bands_for_its_diagonal_block_and_z_faces() {
        let a = TiledGrid::new(15)
            .unwrap()
            .poisson_dirichlet::<f32>()
            .unwrap();
        let bands = a.bands();
        // Tile 13 is the interior tile of the 3³ tiles.
        let i = 13;
        for b in a.block_row_ptr[i]..a.block_row_ptr[i + 1] {
            let bs = &bands.band[bands.ptr[b]..bands.ptr[b + 1]];
            let j = a.block_col[b] as usize;
            let got: Vec<(i16, u16, u16)> = bs.iter().map(|b| (b.d, b.r0, b.len)).collect();
            if j == i {
                assert_eq!(
                    got,
                    [
                        (-25, 25, 100),
                        (-5, 5, 120),
                        (-1, 1, 124),
                        (0, 0, 125),
                        (1, 0, 124),
                        (5, 0, 120),
                        (25, 0, 100)
                    ]
                );
            } else if j + 9 == i {
                // The -z face: rows z = 0 couple to the neighbour's z = 4.
                assert_eq!(got, [(100, 0, 25)]);
            } else if j == i + 9 {
                assert_eq!(got, [(-100, 100, 25)]);
            } else {
                assert!(bs.is_empty(), "x or y face block {b} got bands");
            }
        }
        // Every value of the band form is an entry of the payload or a hole (zero).
        let nonzero = bands.vals.iter().filter(|v| **v != 0.0).count();
        assert!(nonzero <= a.nnz() && nonzero > 0);
        assert!(a.memory_bytes() > bands.memory_bytes());
    }

    #[test]
    fn band_spmv_is_bit_identical_to_the_payload() {
        // At keep 0.4 the diagonal blocks hold about 2 band slots per entry: no bands.
        for (n, keep) in [(15, 1.0), (23, 0.8), (17, 0.75), (16, 0.4)] {
            let a = holey_stencil(n, keep);
            let x: Vec<f64> = (0..a.num_cols()).map(|i| hash(3 * i) * 4.0 - 2.0).collect();
            let bands = a.bands();
            let dense_with_bands = (0..a.rows.num_blocks())
                .flat_map(|i| (a.block_row_ptr[i]..a.block_row_ptr[i + 1]).map(move |b| (i, b)))
                .filter(|&(i, b)| a.block_col[b] as usize == i && bands.ptr[b + 1] > bands.ptr[b])
                .count();
            assert_eq!(
                dense_with_bands == 0,
                keep < 0.5,
                "{n}³, keep {keep}: bands"
            );
            let want = times(&a, &no_bands(&a), &x);
            assert_eq!(
                bits(&times(&a, bands, &x)),
                bits(&want),
                "{n}³, keep {keep}"
            );
            let mut y = vec![0.0; a.num_rows()];
            a.spmv(&x, &mut y).unwrap();
            assert_eq!(bits(&y), bits(&want), "{n}³, keep {keep}: spmv");
            // The same through f32 values and f32 vectors.
            let a32 = a.convert::<f32>();
            let x32: Vec<f32> = x.iter().map(|&v| v as f32).collect();
            let x32_64: Vec<f64> = x32.iter().map(|&v| v as f64).collect();
            let want32 = times(&a32, &no_bands(&a32), &x32_64);
            let mut y32 = vec![0.0f64; a.num_rows()];
            a32.spmv(&x32, &mut y32).unwrap();
            assert_eq!(bits(&y32), bits(&want32), "{n}³, keep {keep}: f32");
        }
    }

    #[test]
    fn band_spmv_keeps_non_finite_inputs_out_of_other_rows() {
        let a = holey_stencil(15, 0.8);
        let mut x: Vec<f64> = (0..a.num_cols()).map(|i| hash(5 * i) - 0.5).collect();
        // An infinity and a NaN inside the interior tile (the NaN on its z = 0 layer, which
        // the z face of the tile below reads): only the rows coupled to them may become
        // non-finite, as with the payload (a band hole must not multiply them).
        let o = a.rows.offset(13);
        x[o + 62] = f64::INFINITY;
        x[o + 7] = f64::NAN;
        let want = times(&a, &no_bands(&a), &x);
        let got = times(&a, a.bands(), &x);
        assert_eq!(bits(&got), bits(&want));
        let finite = want.iter().filter(|v| v.is_finite()).count();
        assert!(
            finite + 14 >= want.len(),
            "only neighbours of the two cells are non-finite"
        );
    }

    #[test]
    fn concurrent_first_spmvs_agree() {
        let a = holey_stencil(15, 0.9);
        let x: Vec<f64> = (0..a.num_cols()).map(|i| hash(7 * i) - 0.5).collect();
        let want = times(&a, &no_bands(&a), &x);
        let ys: Vec<Vec<f64>> = (0..8)
            .into_par_iter()
            .map(|_| {
                let mut y = vec![0.0; a.num_rows()];
                a.spmv(&x, &mut y).unwrap();
                y
            })
            .collect();
        for y in &ys {
            assert_eq!(bits(y), bits(&want));
        }
    }

    #[test]
    fn clones_and_conversions_rebuild_their_bands() {
        let a = holey_stencil(15, 0.9);
        let x: Vec<f64> = (0..a.num_cols()).map(|i| hash(i) - 0.25).collect();
        let mut y = vec![0.0; a.num_rows()];
        a.spmv(&x, &mut y).unwrap();
        let mut c = a.clone();
        assert!(c.bands.get().is_none());
        for v in c.values.iter_mut() {
            *v *= 2.0;
        }
        let mut yc = vec![0.0; a.num_rows()];
        c.spmv(&x, &mut yc).unwrap();
        for (p, q) in y.iter().zip(&yc) {
            assert_eq!(2.0 * p, *q);
        }
    }

    #[test]
    fn lazily_built_row_pointers_equal_the_assembled_ones() {
        // 13³: trimmed boundary blocks; the holes leave empty rows, trailing ones included.
        let a = holey_stencil(13, 0.6);
        let eager = a.local_ptr().to_vec();
        assert!(eager.windows(2).filter(|w| w[0] == w[1]).count() > 100);
        assert_eq!(a.compute_local_ptrs(), eager);
        let lazy = SegmentedMatrix::from_raw(
            a.rows.clone(),
            a.cols.clone(),
            a.block_row_ptr.clone(),
            a.block_col.clone(),
            a.block_entry.clone(),
            a.block_lptr.clone(),
            OnceLock::new(),
            a.local_col.clone(),
            a.local_row.clone(),
            a.values.clone(),
        );
        assert!(lazy.local_ptr.get().is_none());
        assert_eq!(lazy.memory_bytes() + 2 * eager.len(), a.memory_bytes());
        assert_eq!(lazy.to_csr(), a.to_csr());
        assert_eq!(lazy.local_ptr(), &eager[..]);
        let x: Vec<f64> = (0..a.num_cols()).map(hash).collect();
        let (mut y, mut z) = (vec![0.0; a.num_rows()], vec![0.0; a.num_rows()]);
        a.spmv(&x, &mut y).unwrap();
        lazy.clone().spmv(&x, &mut z).unwrap();
        assert_eq!(bits(&y), bits(&z));
    }
}
