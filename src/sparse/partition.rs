//! Block partitions of rows and columns: one block per tile, at most [`MAX_BLOCK`] unknowns.

use super::SparseError;

/// The largest block: one 5×5×5 tile.
pub const MAX_BLOCK: usize = 125;

/// A partition of `0..len` into consecutive blocks of at most [`MAX_BLOCK`] unknowns.
///
/// The tile tree produces its tile order as such a partition (one block per tile, the block's
/// unknowns are the tile's active voxels). Blocks may be empty (a tile without active voxels).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BlockPartition {
    offsets: Vec<usize>,
}

impl BlockPartition {
    /// Builds a partition from block sizes; a size above [`MAX_BLOCK`] is an error.
    pub fn from_sizes(sizes: &[usize]) -> Result<Self, SparseError> {
        let mut offsets = Vec::with_capacity(sizes.len() + 1);
        offsets.push(0);
        let mut at = 0usize;
        for (block, &size) in sizes.iter().enumerate() {
            if size > MAX_BLOCK {
                return Err(SparseError::BlockTooLarge { block, size });
            }
            at += size;
            offsets.push(at);
        }
        Ok(Self { offsets })
    }

    /// A partition of `len` unknowns into full blocks of `block` unknowns (the last one shorter).
    pub fn uniform(len: usize, block: usize) -> Result<Self, SparseError> {
        if block == 0 || block > MAX_BLOCK {
            return Err(SparseError::BlockTooLarge {
                block: 0,
                size: block,
            });
        }
        let mut sizes = vec![block; len / block];
        if len % block != 0 {
            sizes.push(len % block);
        }
        Self::from_sizes(&sizes)
    }

    /// Number of blocks.
    pub fn num_blocks(&self) -> usize {
        self.offsets.len() - 1
    }

    /// Total number of unknowns.
    pub fn len(&self) -> usize {
        *self.offsets.last().unwrap_or(&0)
    }

    /// True when the partition holds no unknowns.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// First unknown of block `b` (`b == num_blocks()` gives `len()`).
    #[inline]
    pub fn offset(&self, b: usize) -> usize {
        self.offsets[b]
    }

    /// Number of unknowns of block `b`.
    #[inline]
    pub fn size(&self, b: usize) -> usize {
        self.offsets[b + 1] - self.offsets[b]
    }

    /// The unknowns of block `b`.
    #[inline]
    pub fn range(&self, b: usize) -> std::ops::Range<usize> {
        self.offsets[b]..self.offsets[b + 1]
    }

    /// All block offsets, `num_blocks() + 1` of them.
    pub fn offsets(&self) -> &[usize] {
        &self.offsets
    }

    /// The block holding unknown `i` and its local index inside the block.
    pub fn locate(&self, i: usize) -> Option<(usize, usize)> {
        if i >= self.len() {
            return None;
        }
        // Rightmost offset <= i that starts a non-empty block.
        let b = self.offsets.partition_point(|&o| o <= i) - 1;
        Some((b, i - self.offsets[b]))
    }
}
