//! The tile tree: an adaptive tree of 5×5×5 voxel tiles with level of detail, named typed
//! channels, haloed tiles, cached point location and sampling, parallel traversals,
//! refine/coarsen with grading, and a memory report.
//!
//! Level 0 is the coarsest; a voxel at level l has size `h0 / 5^l` and may be refined into one
//! child tile at level l+1. Tiles of a level are contiguous and addressed by [`TileId`]; every
//! channel holds 125 values for every tile (refined voxels hold their level-of-detail value).
//! See `docs/tile-tree.md` for the coordinate conventions, the grading rule and the sampling
//! semantics.
//!
//! ```
//! use floe::math::{DVec3, I64Vec3, Interp};
//! use floe::tree::{ChannelSpec, Restriction, TileTree, TreeSpec};
//!
//! let spec = TreeSpec::new(DVec3::ZERO, 1.0, 7).unwrap();
//! let roots: Vec<I64Vec3> = vec![I64Vec3::ZERO];
//! // Refine the voxels within one voxel of the plane x = 2.5, down to level 2.
//! let mut tree = TileTree::build(spec, &roots, |v| v.level < 2 && (v.centre.x - 2.5).abs() < v.size)
//!     .unwrap();
//! tree.add_channel(ChannelSpec::new("phi", 0.0f32, Restriction::Mean, Interp::Linear)).unwrap();
//! tree.fill(|p| p.x as f32, "phi").unwrap();
//! let mut acc = tree.accessor::<f32>("phi").unwrap();
//! assert!((acc.sample(DVec3::new(2.41, 1.3, 0.7), Interp::Linear) - 2.41).abs() < 1e-5);
//! ```

mod build;
mod channel;
pub mod face;
mod halo;
mod lod;
mod topology;
mod traverse;

pub use build::{Action, RestructureStats, VoxelInfo};
pub use channel::{AnyChannel, Block, Channel, ChannelSpec, Restriction, Value, ValueKind};
pub(crate) use halo::sample_linear_halo;
pub use halo::{build_halo, Accessor, Halo};
pub use topology::{
    neighbor_slot, slot_offset, CoordHasher, Face, FaceNeighbor, Level, TileMap, TileSet, Topology,
    TreeSpec, MAX_LEVELS,
};
pub use traverse::ChildBlocks;

use crate::math::{voxel_local, DVec3, I64Vec3, TILE_VOXELS};
use rayon::prelude::*;
use std::fmt;

/// Marker for "no tile" in index tables.
pub const NONE: u32 = u32::MAX;

/// Compact tile address: level and index into that level's tile arrays.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct TileId {
    pub level: u8,
    pub index: u32,
}

impl TileId {
    pub const fn new(level: u8, index: u32) -> Self {
        Self { level, index }
    }
}

/// Everything that can go wrong when using a tree with bad input.
#[derive(Clone, Debug, PartialEq)]
pub enum TreeError {
    BadSpec(String),
    LevelOutOfRange {
        level: u32,
        levels: u8,
    },
    TileOutOfRange {
        tile: TileId,
        tiles: usize,
    },
    VoxelOutOfRange {
        voxel: u8,
    },
    NoSuchChannel {
        name: String,
    },
    ChannelExists {
        name: String,
    },
    WrongType {
        name: String,
        expected: ValueKind,
        found: ValueKind,
    },
    SameChannel {
        name: String,
    },
    Ungraded {
        tile: TileId,
        missing: I64Vec3,
    },
}

impl fmt::Display for TreeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TreeError::BadSpec(s) => write!(f, "bad tree spec: {s}"),
            TreeError::LevelOutOfRange { level, levels } => {
                write!(
                    f,
                    "level {level} out of range: the tree has levels 0..{levels}"
                )
            }
            TreeError::TileOutOfRange { tile, tiles } => write!(
                f,
                "tile {} at level {} out of range: the level has {tiles} tiles",
                tile.index, tile.level
            ),
            TreeError::VoxelOutOfRange { voxel } => {
                write!(f, "voxel {voxel} out of range: a tile has 125 voxels")
            }
            TreeError::NoSuchChannel { name } => write!(f, "no channel named '{name}'"),
            TreeError::ChannelExists { name } => write!(f, "channel '{name}' already exists"),
            TreeError::WrongType {
                name,
                expected,
                found,
            } => write!(
                f,
                "channel '{name}' holds {found:?} values, but {expected:?} was expected"
            ),
            TreeError::SameChannel { name } => write!(
                f,
                "channel '{name}' cannot be both source and destination of one traversal"
            ),
            TreeError::Ungraded { tile, missing } => write!(
                f,
                "grading violated: tile {} at level {} needs voxel {missing} at level {}",
                tile.index,
                tile.level,
                tile.level - 1
            ),
        }
    }
}

impl std::error::Error for TreeError {}

/// Tile and voxel counts of one level.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LevelStats {
    pub tiles: usize,
    pub voxels: usize,
    pub leaf_voxels: usize,
}

/// Bytes held by a tree.
#[derive(Clone, Debug, PartialEq)]
pub struct MemoryStats {
    /// Topology bytes of one tile ([`Topology::bytes_per_tile`]).
    pub topology_per_tile: usize,
    /// Topology bytes of the tree.
    pub topology: usize,
    /// Bytes per channel, in channel order.
    pub channels: Vec<(String, usize)>,
    /// Topology plus all channels.
    pub total: usize,
}

/// An adaptive tile tree: one topology shared by any number of channels.
#[derive(Clone, Debug)]
pub struct TileTree {
    pub(crate) topo: Topology,
    pub(crate) channels: Vec<AnyChannel>,
}

impl TileTree {
    /// A tree with the given level-0 tiles and no finer ones.
    /// Root coordinates must lie within ±2^40 so that finer coordinates (× 5^7) fit in i64.
    pub fn new(spec: TreeSpec, roots: &[I64Vec3]) -> Result<Self, TreeError> {
        const LIMIT: u64 = 1 << 40;
        if let Some(r) = roots
            .iter()
            .find(|r| [r.x, r.y, r.z].iter().any(|c| c.unsigned_abs() > LIMIT))
        {
            return Err(TreeError::BadSpec(format!(
                "level-0 tile coordinate {r} is beyond ±2^40"
            )));
        }
        let mut sets = vec![TileSet::default(); spec.levels as usize];
        sets[0].extend(roots.iter().copied());
        Ok(Self {
            topo: Topology::from_sets(spec, sets)?,
            channels: Vec::new(),
        })
    }

    pub fn topology(&self) -> &Topology {
        &self.topo
    }
    pub fn spec(&self) -> &TreeSpec {
        &self.topo.spec
    }

    /// Adds a channel filled with its background value (only its values are allocated).
    pub fn add_channel<T: Value>(&mut self, spec: ChannelSpec<T>) -> Result<(), TreeError> {
        if self.channels.iter().any(|c| c.name() == spec.name) {
            return Err(TreeError::ChannelExists { name: spec.name });
        }
        let levels = self
            .topo
            .levels
            .iter()
            .map(|l| vec![[spec.background; TILE_VOXELS]; l.len()])
            .collect();
        self.channels.push(T::wrap(Channel { spec, levels }));
        Ok(())
    }

    /// Removes a channel and returns it.
    pub fn remove_channel(&mut self, name: &str) -> Result<AnyChannel, TreeError> {
        let i = self.index_of(name)?;
        Ok(self.channels.remove(i))
    }

    pub fn channel_names(&self) -> Vec<&str> {
        self.channels.iter().map(|c| c.name()).collect()
    }

    fn index_of(&self, name: &str) -> Result<usize, TreeError> {
        self.channels
            .iter()
            .position(|c| c.name() == name)
            .ok_or_else(|| TreeError::NoSuchChannel {
                name: name.to_string(),
            })
    }

    fn wrong_type<T: Value>(c: &AnyChannel) -> TreeError {
        TreeError::WrongType {
            name: c.name().to_string(),
            expected: T::KIND,
            found: c.kind(),
        }
    }

    /// A channel by name and type.
    pub fn channel<T: Value>(&self, name: &str) -> Result<&Channel<T>, TreeError> {
        let c = &self.channels[self.index_of(name)?];
        T::unwrap_ref(c).ok_or_else(|| Self::wrong_type::<T>(c))
    }

    pub fn channel_mut<T: Value>(&mut self, name: &str) -> Result<&mut Channel<T>, TreeError> {
        let i = self.index_of(name)?;
        let c = &mut self.channels[i];
        if T::unwrap_ref(c).is_none() {
            return Err(Self::wrong_type::<T>(c));
        }
        Ok(T::unwrap_mut(c).expect("type checked above"))
    }

    /// The topology, a source channel and a different destination channel at once.
    pub fn split_pair<S: Value, D: Value>(
        &mut self,
        src: &str,
        dst: &str,
    ) -> Result<(&Topology, &Channel<S>, &mut Channel<D>), TreeError> {
        let (i, j) = (self.index_of(src)?, self.index_of(dst)?);
        if i == j {
            return Err(TreeError::SameChannel {
                name: src.to_string(),
            });
        }
        if S::unwrap_ref(&self.channels[i]).is_none() {
            return Err(Self::wrong_type::<S>(&self.channels[i]));
        }
        if D::unwrap_ref(&self.channels[j]).is_none() {
            return Err(Self::wrong_type::<D>(&self.channels[j]));
        }
        let (a, b) = if i < j {
            let (lo, hi) = self.channels.split_at_mut(j);
            (&lo[i], &mut hi[0])
        } else {
            let (lo, hi) = self.channels.split_at_mut(i);
            (&hi[0], &mut lo[j])
        };
        Ok((
            &self.topo,
            S::unwrap_ref(a).expect("checked"),
            D::unwrap_mut(b).expect("checked"),
        ))
    }

    /// The topology and one channel, mutably, for traversals written outside this module.
    pub fn split_mut<T: Value>(
        &mut self,
        name: &str,
    ) -> Result<(&Topology, &mut Channel<T>), TreeError> {
        let i = self.index_of(name)?;
        let c = &mut self.channels[i];
        if T::unwrap_ref(c).is_none() {
            return Err(Self::wrong_type::<T>(c));
        }
        Ok((&self.topo, T::unwrap_mut(c).expect("checked")))
    }

    /// Sets every voxel of every tile (LOD included) of a channel to `f(voxel centre)`.
    pub fn fill<T: Value>(
        &mut self,
        f: impl Fn(DVec3) -> T + Sync,
        name: &str,
    ) -> Result<(), TreeError> {
        let (topo, ch) = self.split_mut::<T>(name)?;
        for (l, level) in topo.levels.iter().enumerate() {
            let spec = topo.spec;
            ch.levels[l]
                .par_iter_mut()
                .zip(level.coords.par_iter())
                .for_each(|(b, &t)| {
                    for (v, x) in b.iter_mut().enumerate() {
                        *x = f(spec.voxel_centre(l as u8, t * 5 + voxel_local(v)));
                    }
                });
        }
        Ok(())
    }

    /// A cached accessor for point location, voxel values and sampling of one channel.
    pub fn accessor<T: Value>(&self, name: &str) -> Result<Accessor<'_, T>, TreeError> {
        Ok(Accessor::new(&self.topo, self.channel::<T>(name)?))
    }

    /// Tiles, voxels and leaf voxels per level.
    pub fn level_stats(&self) -> Vec<LevelStats> {
        self.topo
            .levels
            .iter()
            .map(|l| LevelStats {
                tiles: l.len(),
                voxels: l.len() * TILE_VOXELS,
                leaf_voxels: l
                    .child_mask
                    .iter()
                    .map(|m| TILE_VOXELS - m.count_ones() as usize)
                    .sum(),
            })
            .collect()
    }

    /// Memory held by the topology and each channel.
    pub fn memory(&self) -> MemoryStats {
        let topology = self.topo.bytes();
        let channels: Vec<(String, usize)> = self
            .channels
            .iter()
            .map(|c| (c.name().to_string(), c.bytes()))
            .collect();
        let total = topology + channels.iter().map(|c| c.1).sum::<usize>();
        MemoryStats {
            topology_per_tile: Topology::bytes_per_tile(),
            topology,
            channels,
            total,
        }
    }
}
