//! The partition of solver unknowns by a tile tree: one block per tile (all levels, in the
//! tree's global tile order), the block's unknowns are the tile's selected voxels in voxel
//! order, and scatter/gather between solver vectors and f32 tree channels.

use super::vector::for_each_block_mut;
use super::{BlockPartition, Scalar, SparseError};
use crate::math::TILE_VOXELS;
use crate::tree::{Channel, TileId, TileTree, Topology};
use rayon::prelude::*;

/// Mask of all 125 voxels of a tile.
const ALL_VOXELS: u128 = (1u128 << TILE_VOXELS) - 1;

/// Solver unknowns on a tile tree: the selected voxels of every tile, tile by tile.
///
/// Block `b` is the tile of global index `b` ([`Topology::global_index`]: level by level,
/// in the order of the tile arrays); its unknowns are the selected voxels of that tile in
/// increasing voxel index. Tiles without selected voxels give empty blocks, so the block of
/// a tile is found without a search. The partition is valid for the topology it was built
/// from (until the next restructure).
///
/// ```
/// use floe::math::{DVec3, I64Vec3};
/// use floe::sparse::TreePartition;
/// use floe::tree::{TileTree, TreeSpec};
/// let roots: Vec<I64Vec3> = vec![I64Vec3::ZERO, I64Vec3::X];
/// let tree = TileTree::new(TreeSpec::new(DVec3::ZERO, 1.0, 3).unwrap(), &roots).unwrap();
/// let part = TreePartition::leaves(&tree);
/// assert_eq!(part.len(), 250);
/// let (tile, voxel) = part.voxel(130).unwrap();
/// assert_eq!(part.unknown(tile, voxel), Some(130));
/// ```
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TreePartition {
    partition: BlockPartition,
    /// The tile of every block.
    tiles: Vec<TileId>,
    /// Selected voxels of every block (bit v: voxel v is an unknown).
    masks: Vec<u128>,
    /// The local voxel of every unknown.
    voxels: Vec<u8>,
    /// First block of every level, plus the total.
    level_offsets: Vec<usize>,
}

impl TreePartition {
    /// The unknowns selected per tile by `select(tile)`, a mask of voxels (bit v: voxel v);
    /// bits above 124 are ignored. Evaluated in parallel over the tiles of each level.
    pub fn from_masks(topology: &Topology, select: impl Fn(TileId) -> u128 + Sync) -> Self {
        let levels = topology.num_levels();
        let mut tiles = Vec::with_capacity(topology.tile_count());
        let mut level_offsets = Vec::with_capacity(levels as usize + 1);
        for l in 0..levels {
            level_offsets.push(tiles.len());
            tiles.extend(topology.level_tiles(l));
        }
        level_offsets.push(tiles.len());
        let masks: Vec<u128> = tiles.par_iter().map(|&t| select(t) & ALL_VOXELS).collect();
        let sizes: Vec<usize> = masks.iter().map(|m| m.count_ones() as usize).collect();
        let partition =
            BlockPartition::from_sizes(&sizes).expect("a tile mask selects at most 125 voxels");
        let mut voxels = vec![0u8; partition.len()];
        for_each_block_mut(partition.offsets(), &mut voxels, &|b, out: &mut [u8]| {
            let mut m = masks[b];
            for v in out {
                *v = m.trailing_zeros() as u8;
                m &= m - 1;
            }
        });
        Self {
            partition,
            tiles,
            masks,
            voxels,
            level_offsets,
        }
    }

    /// The unknowns selected voxel by voxel (`select(tile, voxel)`).
    pub fn from_voxels(topology: &Topology, select: impl Fn(TileId, u8) -> bool + Sync) -> Self {
        Self::from_masks(topology, |t| {
            (0..TILE_VOXELS as u8)
                .filter(|&v| select(t, v))
                .fold(0u128, |m, v| m | (1u128 << v))
        })
    }

    /// Every leaf voxel (a voxel without a child tile) of every tile.
    pub fn leaves(tree: &TileTree) -> Self {
        let topo = tree.topology();
        Self::from_masks(topo, |t| !topo.child_mask(t).unwrap_or(ALL_VOXELS))
    }

    /// The leaf voxels whose value in the u8 channel `flags` has a bit of `bits` set (the
    /// pressure solve takes the liquid leaf voxels this way).
    pub fn flagged_leaves(tree: &TileTree, flags: &str, bits: u8) -> Result<Self, SparseError> {
        let ch = tree.channel::<u8>(flags)?;
        check_channel(tree.topology(), ch)?;
        let topo = tree.topology();
        Ok(Self::from_masks(topo, |t| {
            let block = &ch.level(t.level)[t.index as usize];
            let flagged = block
                .iter()
                .enumerate()
                .filter(|&(_, &f)| f & bits != 0)
                .fold(0u128, |m, (v, _)| m | (1u128 << v));
            flagged & !topo.child_mask(t).unwrap_or(ALL_VOXELS)
        }))
    }

    /// The block partition of the unknowns (one block per tile).
    pub fn partition(&self) -> &BlockPartition {
        &self.partition
    }

    /// Number of unknowns.
    pub fn len(&self) -> usize {
        self.partition.len()
    }

    /// True when no voxel is selected.
    pub fn is_empty(&self) -> bool {
        self.partition.is_empty()
    }

    /// Number of blocks (= tiles of the topology).
    pub fn num_blocks(&self) -> usize {
        self.tiles.len()
    }

    /// The tile of block `b`.
    pub fn tile(&self, b: usize) -> Option<TileId> {
        self.tiles.get(b).copied()
    }

    /// The block of a tile (its global tile index), if the tile exists.
    pub fn block(&self, tile: TileId) -> Option<usize> {
        let l = tile.level as usize;
        let first = *self.level_offsets.get(l)?;
        let end = *self.level_offsets.get(l + 1)?;
        let b = first + tile.index as usize;
        (b < end).then_some(b)
    }

    /// Selected voxels of block `b` (bit v: voxel v is an unknown).
    pub fn mask(&self, b: usize) -> u128 {
        self.masks.get(b).copied().unwrap_or(0)
    }

    /// The tile and local voxel of unknown `i`.
    pub fn voxel(&self, i: usize) -> Option<(TileId, u8)> {
        let (b, _) = self.partition.locate(i)?;
        Some((self.tiles[b], self.voxels[i]))
    }

    /// The unknown of voxel `voxel` of `tile`, if that voxel is selected.
    pub fn unknown(&self, tile: TileId, voxel: u8) -> Option<usize> {
        let b = self.block(tile)?;
        let m = self.masks[b];
        if voxel as usize >= TILE_VOXELS || m & (1u128 << voxel) == 0 {
            return None;
        }
        let below = m & ((1u128 << voxel) - 1);
        Some(self.partition.offset(b) + below.count_ones() as usize)
    }

    /// The local voxel of every unknown of block `b`, in unknown order.
    pub fn block_voxels(&self, b: usize) -> &[u8] {
        &self.voxels[self.partition.range(b)]
    }

    /// Copies the selected voxels of an f32 channel of the partition's tree into `out`
    /// (in parallel over blocks).
    pub fn gather<T: Scalar>(
        &self,
        channel: &Channel<f32>,
        out: &mut [T],
    ) -> Result<(), SparseError> {
        self.check_vector("gather output", out.len())?;
        self.check_levels(channel)?;
        for_each_block_mut(self.partition.offsets(), out, &|b, out: &mut [T]| {
            let t = self.tiles[b];
            let block = &channel.level(t.level)[t.index as usize];
            for (o, &v) in out.iter_mut().zip(self.block_voxels(b)) {
                *o = T::from_f64(block[v as usize] as f64);
            }
        });
        Ok(())
    }

    /// Writes `x` into the selected voxels of an f32 channel of the partition's tree (other
    /// voxels keep their values), in parallel over tiles.
    pub fn scatter<T: Scalar>(
        &self,
        x: &[T],
        channel: &mut Channel<f32>,
    ) -> Result<(), SparseError> {
        self.check_vector("scatter input", x.len())?;
        self.check_levels(channel)?;
        for l in 0..self.level_offsets.len() - 1 {
            let first = self.level_offsets[l];
            channel
                .level_mut(l as u8)
                .par_iter_mut()
                .enumerate()
                .for_each(|(i, block)| {
                    let b = first + i;
                    let values = &x[self.partition.range(b)];
                    for (&v, &xv) in self.block_voxels(b).iter().zip(values) {
                        block[v as usize] = xv.to_f64() as f32;
                    }
                });
        }
        Ok(())
    }

    /// [`gather`](Self::gather) from the channel named `name` of `tree`.
    pub fn gather_from<T: Scalar>(
        &self,
        tree: &TileTree,
        name: &str,
        out: &mut [T],
    ) -> Result<(), SparseError> {
        self.gather(tree.channel::<f32>(name)?, out)
    }

    /// [`scatter`](Self::scatter) into the channel named `name` of `tree`.
    pub fn scatter_into<T: Scalar>(
        &self,
        x: &[T],
        tree: &mut TileTree,
        name: &str,
    ) -> Result<(), SparseError> {
        self.scatter(x, tree.channel_mut::<f32>(name)?)
    }

    fn check_vector(&self, what: &'static str, len: usize) -> Result<(), SparseError> {
        if len != self.len() {
            return Err(SparseError::DimensionMismatch {
                what,
                expected: self.len(),
                got: len,
            });
        }
        Ok(())
    }

    /// The channel must have the partition's tiles level by level (same topology).
    fn check_levels<V: crate::tree::Value>(&self, channel: &Channel<V>) -> Result<(), SparseError> {
        for l in 0..self.level_offsets.len() - 1 {
            let expected = self.level_offsets[l + 1] - self.level_offsets[l];
            let got = channel.level(l as u8).len();
            if got != expected {
                return Err(SparseError::DimensionMismatch {
                    what: "tiles of a channel level (channel of another tree?)",
                    expected,
                    got,
                });
            }
        }
        Ok(())
    }
}

fn check_channel<V: crate::tree::Value>(
    topology: &Topology,
    channel: &Channel<V>,
) -> Result<(), SparseError> {
    for l in 0..topology.num_levels() {
        let (expected, got) = (topology.tiles_at(l), channel.level(l).len());
        if got != expected {
            return Err(SparseError::DimensionMismatch {
                what: "tiles of a channel level (channel of another tree?)",
                expected,
                got,
            });
        }
    }
    Ok(())
}
