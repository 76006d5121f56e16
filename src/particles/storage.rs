//! Structure-of-arrays particle storage with per-voxel offsets (CSR) over the tree's tiles.

use super::ParticleError;
use crate::math::{Vec3, TILE_VOXELS};
use crate::tree::{TileId, Topology, TreeSpec};
use std::ops::Range;

/// Names of the three APIC affine columns (the gradients of u, v and w at the particle).
pub const AFFINE: [&str; 3] = ["apic_x", "apic_y", "apic_z"];

/// Most particles a store can hold (two values are reserved for drop markers).
pub(crate) const MAX_PARTICLES: usize = u32::MAX as usize - 2;

/// Which topology the offsets were built for and where each voxel's particles start.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Blocking {
    pub(crate) spec: TreeSpec,
    /// Tiles per level of the topology.
    pub(crate) tiles: Vec<usize>,
    /// Global tile index (level by level) of each level's first tile.
    pub(crate) level_start: Vec<usize>,
    /// `offsets[g * 125 + v]`: first particle of voxel v of the tile with global index g;
    /// one extra entry at the end (the particle count).
    pub(crate) offsets: Vec<u32>,
}

impl Blocking {
    pub(crate) fn layout(topo: &Topology) -> (Vec<usize>, Vec<usize>) {
        let tiles: Vec<usize> = (0..topo.num_levels()).map(|l| topo.tiles_at(l)).collect();
        let mut start = Vec::with_capacity(tiles.len());
        let mut acc = 0;
        for &n in &tiles {
            start.push(acc);
            acc += n;
        }
        (tiles, start)
    }

    fn matches(&self, topo: &Topology) -> bool {
        self.spec == *topo.spec()
            && self.tiles.len() == topo.num_levels() as usize
            && self
                .tiles
                .iter()
                .enumerate()
                .all(|(l, &n)| topo.tiles_at(l as u8) == n)
    }

    #[inline]
    pub(crate) fn global(&self, id: TileId) -> usize {
        self.level_start[id.level as usize] + id.index as usize
    }

    /// Particle range of voxel `v` of `id` (ids assumed valid).
    #[inline]
    pub(crate) fn voxel(&self, id: TileId, v: usize) -> Range<usize> {
        let k = self.global(id) * TILE_VOXELS + v;
        self.offsets[k] as usize..self.offsets[k + 1] as usize
    }

    #[inline]
    pub(crate) fn tile(&self, id: TileId) -> Range<usize> {
        let k = self.global(id) * TILE_VOXELS;
        self.offsets[k] as usize..self.offsets[k + TILE_VOXELS] as usize
    }
}

/// One named per-particle attribute column.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum Column {
    Scalar(Vec<f32>, f32),
    Vector(Vec<Vec3>, Vec3),
}

impl Column {
    pub(crate) fn gather(&self, perm: &[u32]) -> Column {
        use rayon::prelude::*;
        match self {
            Column::Scalar(v, d) => {
                Column::Scalar(perm.par_iter().map(|&i| v[i as usize]).collect(), *d)
            }
            Column::Vector(v, d) => {
                Column::Vector(perm.par_iter().map(|&i| v[i as usize]).collect(), *d)
            }
        }
    }
}

/// Particles as structure of arrays: positions, velocities and named `f32` / `Vec3` attribute
/// columns, all of one length. After [`Particles::reblock`] the particles are ordered by the
/// leaf voxel that contains them (tile by tile in the topology's global order, voxel by voxel
/// inside a tile) and [`Particles::tile_range`] / [`Particles::voxel_range`] address them; no
/// allocation per particle. Moving particles ([`Particles::positions_mut`], advection) or
/// adding them marks the store as not blocked until the next re-block.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Particles {
    pub(crate) positions: Vec<Vec3>,
    pub(crate) velocities: Vec<Vec3>,
    pub(crate) columns: Vec<(String, Column)>,
    pub(crate) blocking: Option<Blocking>,
}

impl Particles {
    pub fn new() -> Self {
        Self::default()
    }

    /// Particles at `positions` with `velocities` (same length), not yet blocked.
    pub fn from_positions(
        positions: Vec<Vec3>,
        velocities: Vec<Vec3>,
    ) -> Result<Self, ParticleError> {
        if velocities.len() != positions.len() {
            return Err(ParticleError::LengthMismatch {
                what: "velocities".into(),
                expected: positions.len(),
                found: velocities.len(),
            });
        }
        if positions.len() > MAX_PARTICLES {
            return Err(ParticleError::TooMany {
                count: positions.len(),
            });
        }
        Ok(Self {
            positions,
            velocities,
            columns: Vec::new(),
            blocking: None,
        })
    }

    pub fn len(&self) -> usize {
        self.positions.len()
    }
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// Appends particles; attributes get their default values. The store is no longer blocked.
    pub fn extend(&mut self, positions: &[Vec3], velocities: &[Vec3]) -> Result<(), ParticleError> {
        if velocities.len() != positions.len() {
            return Err(ParticleError::LengthMismatch {
                what: "velocities".into(),
                expected: positions.len(),
                found: velocities.len(),
            });
        }
        if self.len() + positions.len() > MAX_PARTICLES {
            return Err(ParticleError::TooMany {
                count: self.len() + positions.len(),
            });
        }
        self.positions.extend_from_slice(positions);
        self.velocities.extend_from_slice(velocities);
        let n = self.positions.len();
        for (_, c) in &mut self.columns {
            match c {
                Column::Scalar(v, d) => v.resize(n, *d),
                Column::Vector(v, d) => v.resize(n, *d),
            }
        }
        self.blocking = None;
        Ok(())
    }

    pub fn positions(&self) -> &[Vec3] {
        &self.positions
    }
    /// Mutable positions; the store counts as moved (re-block before the next transfer).
    pub fn positions_mut(&mut self) -> &mut [Vec3] {
        self.blocking = None;
        &mut self.positions
    }
    pub fn velocities(&self) -> &[Vec3] {
        &self.velocities
    }
    pub fn velocities_mut(&mut self) -> &mut [Vec3] {
        &mut self.velocities
    }

    fn add(&mut self, name: &str, col: Column) -> Result<(), ParticleError> {
        if self.columns.iter().any(|(n, _)| n == name) {
            return Err(ParticleError::AttributeExists { name: name.into() });
        }
        self.columns.push((name.to_string(), col));
        Ok(())
    }

    /// Adds an `f32` attribute, every particle (present and future) starting at `default`.
    pub fn add_scalar(&mut self, name: &str, default: f32) -> Result<(), ParticleError> {
        let n = self.len();
        self.add(name, Column::Scalar(vec![default; n], default))
    }

    /// Adds a `Vec3` attribute, every particle (present and future) starting at `default`.
    pub fn add_vector(&mut self, name: &str, default: Vec3) -> Result<(), ParticleError> {
        let n = self.len();
        self.add(name, Column::Vector(vec![default; n], default))
    }

    /// Adds the three APIC affine columns ([`AFFINE`]) if they are missing.
    pub fn add_affine(&mut self) -> Result<(), ParticleError> {
        for name in AFFINE {
            if !self.has_attribute(name) {
                self.add_vector(name, Vec3::ZERO)?;
            }
        }
        Ok(())
    }

    pub fn has_attribute(&self, name: &str) -> bool {
        self.columns.iter().any(|(n, _)| n == name)
    }

    /// Attribute names in the order they were added.
    pub fn attribute_names(&self) -> Vec<&str> {
        self.columns.iter().map(|(n, _)| n.as_str()).collect()
    }

    pub fn remove_attribute(&mut self, name: &str) -> Result<(), ParticleError> {
        let i = self.column_index(name)?;
        self.columns.remove(i);
        Ok(())
    }

    fn column_index(&self, name: &str) -> Result<usize, ParticleError> {
        self.columns
            .iter()
            .position(|(n, _)| n == name)
            .ok_or_else(|| ParticleError::NoSuchAttribute { name: name.into() })
    }

    fn wrong(name: &str, want: &str) -> ParticleError {
        ParticleError::BadParameter {
            name: "attribute",
            why: format!("'{name}' is not a {want} attribute"),
        }
    }

    pub fn scalar(&self, name: &str) -> Result<&[f32], ParticleError> {
        match &self.columns[self.column_index(name)?].1 {
            Column::Scalar(v, _) => Ok(v),
            _ => Err(Self::wrong(name, "f32")),
        }
    }
    pub fn scalar_mut(&mut self, name: &str) -> Result<&mut [f32], ParticleError> {
        let i = self.column_index(name)?;
        match &mut self.columns[i].1 {
            Column::Scalar(v, _) => Ok(v),
            _ => Err(Self::wrong(name, "f32")),
        }
    }
    pub fn vector(&self, name: &str) -> Result<&[Vec3], ParticleError> {
        match &self.columns[self.column_index(name)?].1 {
            Column::Vector(v, _) => Ok(v),
            _ => Err(Self::wrong(name, "Vec3")),
        }
    }
    pub fn vector_mut(&mut self, name: &str) -> Result<&mut [Vec3], ParticleError> {
        let i = self.column_index(name)?;
        match &mut self.columns[i].1 {
            Column::Vector(v, _) => Ok(v),
            _ => Err(Self::wrong(name, "Vec3")),
        }
    }

    /// The three affine columns, if all are present.
    pub(crate) fn affine(&self) -> Option<[&[Vec3]; 3]> {
        Some([
            self.vector(AFFINE[0]).ok()?,
            self.vector(AFFINE[1]).ok()?,
            self.vector(AFFINE[2]).ok()?,
        ])
    }

    /// Whether the offsets are valid for `topo` (same spec and tiles per level, not moved
    /// since the last re-block).
    pub fn is_blocked_for(&self, topo: &Topology) -> bool {
        self.blocking.as_ref().is_some_and(|b| b.matches(topo))
    }

    pub(crate) fn blocking_for(&self, topo: &Topology) -> Result<&Blocking, ParticleError> {
        match &self.blocking {
            Some(b) if b.matches(topo) => Ok(b),
            _ => Err(ParticleError::NotBlocked),
        }
    }

    /// Index range of the particles in the leaf voxels of tile `id`.
    pub fn tile_range(&self, topo: &Topology, id: TileId) -> Result<Range<usize>, ParticleError> {
        topo.global_index(id)?;
        Ok(self.blocking_for(topo)?.tile(id))
    }

    /// Index range of the particles in voxel `voxel` of tile `id` (empty for refined voxels).
    pub fn voxel_range(
        &self,
        topo: &Topology,
        id: TileId,
        voxel: u8,
    ) -> Result<Range<usize>, ParticleError> {
        topo.global_index(id)?;
        if voxel as usize >= TILE_VOXELS {
            return Err(crate::tree::TreeError::VoxelOutOfRange { voxel }.into());
        }
        Ok(self.blocking_for(topo)?.voxel(id, voxel as usize))
    }

    /// Bytes held by the particle arrays and the offsets.
    pub fn bytes(&self) -> usize {
        let v = std::mem::size_of::<Vec3>();
        let mut b = (self.positions.capacity() + self.velocities.capacity()) * v;
        for (_, c) in &self.columns {
            b += match c {
                Column::Scalar(x, _) => x.capacity() * 4,
                Column::Vector(x, _) => x.capacity() * v,
            };
        }
        b + self
            .blocking
            .as_ref()
            .map_or(0, |b| b.offsets.capacity() * 4)
    }
}

/// Splits `data` into consecutive mutable slices of the given lengths (which must sum to at
/// most `data.len()`), so per-tile work can write its own part in parallel without locks.
pub(crate) fn split_lengths<T>(
    mut data: &mut [T],
    lengths: impl Iterator<Item = usize>,
) -> Vec<&mut [T]> {
    let mut out = Vec::new();
    for n in lengths {
        let (a, b) = std::mem::take(&mut data).split_at_mut(n);
        out.push(a);
        data = b;
    }
    out
}
