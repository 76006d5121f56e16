//! Tile topology: levels of contiguous tiles, parent/child links, neighbour tables, grading.

use super::{TileId, TreeError, NONE};
use crate::math::{
    floor_div3, floor_div3_pow5, pow5, voxel_index, voxel_local, DVec3, I64Vec3, TILE,
};
use rayon::prelude::*;
use std::collections::{HashMap, HashSet};
use std::hash::{BuildHasherDefault, Hasher};

/// Most levels a tree may have (levels 0..=7).
pub const MAX_LEVELS: usize = 8;

/// Multiply-xor hasher for integer tile coordinates (std's SipHash is 3–5× slower here).
#[derive(Default, Clone, Copy)]
pub struct CoordHasher(u64);

impl Hasher for CoordHasher {
    fn finish(&self) -> u64 {
        let h = self.0 ^ (self.0 >> 29);
        h.wrapping_mul(0xbf58_476d_1ce4_e5b9) ^ (h >> 32)
    }
    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.write_u64(*b as u64);
        }
    }
    fn write_i64(&mut self, i: i64) {
        self.write_u64(i as u64);
    }
    fn write_u64(&mut self, i: u64) {
        self.0 = (self.0.rotate_left(23) ^ i).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    }
}

/// Hash map from integer tile coordinate to tile index at one level.
pub type TileMap = HashMap<I64Vec3, u32, BuildHasherDefault<CoordHasher>>;
/// Set of integer tile coordinates at one level.
pub type TileSet = HashSet<I64Vec3, BuildHasherDefault<CoordHasher>>;

/// Offset index `(dz+1)*9 + (dy+1)*3 + (dx+1)` of a 26-neighbour (13 is the tile itself).
#[inline]
pub fn neighbor_slot(d: I64Vec3) -> usize {
    ((d.z + 1) * 9 + (d.y + 1) * 3 + (d.x + 1)) as usize
}

/// Offset of a neighbour slot.
#[inline]
pub fn slot_offset(slot: usize) -> I64Vec3 {
    let s = slot as i64;
    I64Vec3::new(s % 3 - 1, (s / 3) % 3 - 1, s / 9 - 1)
}

/// Placement of the tree in the world and its depth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TreeSpec {
    /// World position of the corner of level-0 voxel (0, 0, 0).
    pub origin: DVec3,
    /// Voxel size at level 0; level l has `h0 / 5^l`.
    pub h0: f64,
    /// Number of levels, 1..=8 (7, as in Bifrost, gives 5^6 = 15 625 finest voxels per
    /// level-0 voxel edge).
    pub levels: u8,
}

impl TreeSpec {
    pub fn new(origin: DVec3, h0: f64, levels: u8) -> Result<Self, TreeError> {
        if !(1..=MAX_LEVELS as u8).contains(&levels) {
            return Err(TreeError::BadSpec(format!(
                "levels must be 1..={MAX_LEVELS}, got {levels}"
            )));
        }
        if !(h0.is_finite() && h0 > 0.0 && origin.is_finite()) {
            return Err(TreeError::BadSpec(format!(
                "h0 must be finite and > 0 and origin finite, got h0 {h0}, origin {origin}"
            )));
        }
        Ok(Self { origin, h0, levels })
    }
    /// Voxel size at `level`.
    #[inline]
    pub fn voxel_size(&self, level: u8) -> f64 {
        self.h0 / pow5(level as u32) as f64
    }
    /// World centre of the voxel with integer coordinate `v` at `level`.
    #[inline]
    pub fn voxel_centre(&self, level: u8, v: I64Vec3) -> DVec3 {
        self.origin + (v.as_dvec3() + DVec3::splat(0.5)) * self.voxel_size(level)
    }
    /// Integer coordinate of the voxel containing `p` at the finest addressable level
    /// (`MAX_LEVELS − 1`); coarser coordinates follow exactly by [`floor_div3`] with 5^k, so the
    /// levels always nest. `None` for non-finite or astronomically far points.
    #[inline]
    pub fn finest_coord(&self, p: DVec3) -> Option<I64Vec3> {
        let g = (p - self.origin) / self.voxel_size(MAX_LEVELS as u8 - 1);
        if !g.is_finite() || g.abs().max_element() > 1e15 {
            return None;
        }
        // floor by truncation and a correction: baseline x86-64 has no rounding instruction,
        // and the libm floor per axis weighed in every binning of the particles (exact for
        // |g| ≤ 1e15 < 2⁵³).
        let floor = |x: f64| {
            let t = x as i64;
            t - (t as f64 > x) as i64
        };
        Some(I64Vec3::new(floor(g.x), floor(g.y), floor(g.z)))
    }
    /// Integer voxel coordinate of `p` at `level` (exact nesting across levels).
    #[inline]
    pub fn voxel_coord(&self, level: u8, p: DVec3) -> Option<I64Vec3> {
        let f = self.finest_coord(p)?;
        Some(floor_div3_pow5(f, (MAX_LEVELS - 1 - level as usize) as u32))
    }
}

/// The tiles of one level, structure of arrays, addressed by index.
#[derive(Clone, Debug, Default)]
pub struct Level {
    /// Tile coordinate (voxel coordinate of the first voxel / 5).
    pub(crate) coords: Vec<I64Vec3>,
    /// Parent tile index at the coarser level ([`NONE`] at level 0).
    pub(crate) parent: Vec<u32>,
    /// Local voxel in the parent tile that this tile refines.
    pub(crate) parent_voxel: Vec<u8>,
    /// Bit v set: voxel v has a child tile.
    pub(crate) child_mask: Vec<u128>,
    /// Index of the first child at the finer level; children are stored in voxel order.
    pub(crate) first_child: Vec<u32>,
    /// Same-level neighbour tile indices by [`neighbor_slot`] ([`NONE`] where absent).
    pub(crate) neighbors: Vec<[u32; 27]>,
    /// Bit v set: some 26-neighbour voxel of v (or v itself) is refined.
    pub(crate) near_finer: Vec<u128>,
    pub(crate) map: TileMap,
}

impl Level {
    pub fn len(&self) -> usize {
        self.coords.len()
    }
    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }
}

/// The shape of a tree: which tiles exist at which level; no channel data.
#[derive(Clone, Debug)]
pub struct Topology {
    pub(crate) spec: TreeSpec,
    pub(crate) levels: Vec<Level>,
    level_offset: Vec<usize>,
}

/// One of the six face directions (axis 0..3, sign).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Face {
    pub axis: u8,
    pub positive: bool,
}

impl Face {
    pub const ALL: [Face; 6] = [
        Face {
            axis: 0,
            positive: false,
        },
        Face {
            axis: 0,
            positive: true,
        },
        Face {
            axis: 1,
            positive: false,
        },
        Face {
            axis: 1,
            positive: true,
        },
        Face {
            axis: 2,
            positive: false,
        },
        Face {
            axis: 2,
            positive: true,
        },
    ];
    pub fn offset(self) -> I64Vec3 {
        let mut d = I64Vec3::ZERO;
        d[self.axis as usize] = if self.positive { 1 } else { -1 };
        d
    }
}

/// What lies behind a voxel face.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FaceNeighbor {
    /// A leaf voxel of the same level.
    Same { tile: TileId, voxel: u8 },
    /// The voxel is not present at this level; the coarser voxel covering the position.
    Coarser { tile: TileId, voxel: u8 },
    /// The neighbour voxel is refined: its child tile and the 25 child voxels touching the face.
    Finer { tile: TileId, voxels: [u8; 25] },
    /// Outside the allocated domain.
    Outside,
}

impl Topology {
    /// Builds a topology from tile coordinates per level. Missing ancestors are added; the
    /// caller decides about grading (see [`Topology::enforce_grading`]).
    pub fn from_sets(spec: TreeSpec, mut sets: Vec<TileSet>) -> Result<Self, TreeError> {
        let nl = spec.levels as usize;
        if sets.len() > nl {
            if sets[nl..].iter().any(|s| !s.is_empty()) {
                return Err(TreeError::LevelOutOfRange {
                    level: nl as u32,
                    levels: spec.levels,
                });
            }
            sets.truncate(nl);
        }
        sets.resize_with(nl, TileSet::default);
        close_ancestors(&mut sets);
        let mut levels: Vec<Level> = Vec::with_capacity(nl);
        for (l, set) in sets.iter().enumerate() {
            let mut level = Level::default();
            if l == 0 {
                let mut c: Vec<I64Vec3> = set.iter().copied().collect();
                c.sort_by_key(|v| (v.z, v.y, v.x));
                level.parent = vec![NONE; c.len()];
                level.parent_voxel = vec![0; c.len()];
                level.coords = c;
            } else {
                let up = &mut levels[l - 1];
                let mut c: Vec<(u32, u8, I64Vec3)> = set
                    .iter()
                    .map(|&t| {
                        let pc = floor_div3(t, TILE);
                        let pi = up.map[&pc];
                        let lv = t - pc * TILE;
                        (pi, voxel_index(lv.x, lv.y, lv.z) as u8, t)
                    })
                    .collect();
                c.sort_unstable_by_key(|&(p, v, _)| (p, v));
                for (i, &(p, v, _)) in c.iter().enumerate() {
                    let p = p as usize;
                    if up.child_mask[p] == 0 {
                        up.first_child[p] = i as u32;
                    }
                    up.child_mask[p] |= 1u128 << v;
                }
                level.parent = c.iter().map(|e| e.0).collect();
                level.parent_voxel = c.iter().map(|e| e.1).collect();
                level.coords = c.iter().map(|e| e.2).collect();
            }
            let n = level.coords.len();
            level.child_mask = vec![0; n];
            level.first_child = vec![NONE; n];
            level.map = level
                .coords
                .iter()
                .enumerate()
                .map(|(i, &c)| (c, i as u32))
                .collect();
            levels.push(level);
        }
        for level in levels.iter_mut() {
            let map = &level.map;
            level.neighbors = level
                .coords
                .par_iter()
                .map(|&c| {
                    let mut n = [NONE; 27];
                    for (s, slot) in n.iter_mut().enumerate() {
                        *slot = map.get(&(c + slot_offset(s))).copied().unwrap_or(NONE);
                    }
                    n
                })
                .collect();
            let masks = &level.child_mask;
            level.near_finer = level
                .neighbors
                .par_iter()
                .map(|nb| near_finer_mask(nb, masks))
                .collect();
        }
        let mut level_offset = Vec::with_capacity(nl + 1);
        let mut acc = 0;
        for l in &levels {
            level_offset.push(acc);
            acc += l.len();
        }
        level_offset.push(acc);
        Ok(Self {
            spec,
            levels,
            level_offset,
        })
    }

    /// Adds the tiles that the grading rule requires (refinement wins over coarsening).
    ///
    /// Rule: for every tile at level l ≥ 2 refining voxel P at level l−1, every 26-neighbour
    /// voxel of P exists at level l−1. Hence 26-adjacent leaves differ by at most one level, a
    /// halo ring lies in same-level tiles or in P's 3³ neighbourhood, and the 3³ coarse
    /// stencil of any prolongation exists (level-0 voxels outside the allocated domain count
    /// as background).
    pub fn enforce_grading(sets: &mut [TileSet]) {
        for l in (1..sets.len()).rev() {
            let (coarse, fine) = sets.split_at_mut(l);
            let up = &mut coarse[l - 1];
            for &t in fine[0].iter() {
                if l >= 2 {
                    for s in 0..27 {
                        up.insert(floor_div3(t + slot_offset(s), TILE));
                    }
                } else {
                    up.insert(floor_div3(t, TILE));
                }
            }
        }
    }

    /// Checks the grading rule of [`Topology::enforce_grading`]; the first violation as error.
    pub fn check_grading(&self) -> Result<(), TreeError> {
        for l in 2..self.levels.len() {
            let up = &self.levels[l - 1];
            for (i, &t) in self.levels[l].coords.iter().enumerate() {
                for s in 0..27 {
                    let n = t + slot_offset(s);
                    if !up.map.contains_key(&floor_div3(n, TILE)) {
                        return Err(TreeError::Ungraded {
                            tile: TileId::new(l as u8, i as u32),
                            missing: n,
                        });
                    }
                }
            }
        }
        Ok(())
    }

    /// Tile coordinates per level (the input of [`Topology::from_sets`]).
    pub fn to_sets(&self) -> Vec<TileSet> {
        self.levels
            .iter()
            .map(|l| l.coords.iter().copied().collect())
            .collect()
    }

    pub fn spec(&self) -> &TreeSpec {
        &self.spec
    }
    pub fn num_levels(&self) -> u8 {
        self.levels.len() as u8
    }
    /// Number of tiles at `level` (0 for levels out of range).
    pub fn tiles_at(&self, level: u8) -> usize {
        self.levels.get(level as usize).map_or(0, |l| l.len())
    }
    /// Number of tiles of all levels.
    pub fn tile_count(&self) -> usize {
        *self.level_offset.last().unwrap_or(&0)
    }
    pub(crate) fn level(&self, level: u8) -> Result<&Level, TreeError> {
        self.levels
            .get(level as usize)
            .ok_or(TreeError::LevelOutOfRange {
                level: level as u32,
                levels: self.spec.levels,
            })
    }
    fn check(&self, id: TileId) -> Result<&Level, TreeError> {
        let l = self.level(id.level)?;
        if id.index as usize >= l.len() {
            return Err(TreeError::TileOutOfRange {
                tile: id,
                tiles: l.len(),
            });
        }
        Ok(l)
    }
    /// Stable global order of all tiles: level by level, within a level by parent then voxel
    /// (the order of the tile arrays). Valid until the next restructure.
    pub fn global_index(&self, id: TileId) -> Result<usize, TreeError> {
        self.check(id)?;
        Ok(self.level_offset[id.level as usize] + id.index as usize)
    }
    /// Tile at `level` with integer tile coordinate `coord`.
    pub fn find_tile(&self, level: u8, coord: I64Vec3) -> Option<TileId> {
        let l = self.levels.get(level as usize)?;
        l.map.get(&coord).map(|&i| TileId::new(level, i))
    }
    pub fn tile_coord(&self, id: TileId) -> Result<I64Vec3, TreeError> {
        Ok(self.check(id)?.coords[id.index as usize])
    }
    /// Integer voxel coordinate (at the tile's level) of voxel 0 of the tile.
    pub fn tile_origin_voxel(&self, id: TileId) -> Result<I64Vec3, TreeError> {
        Ok(self.tile_coord(id)? * TILE)
    }
    pub fn parent(&self, id: TileId) -> Result<Option<(TileId, u8)>, TreeError> {
        let l = self.check(id)?;
        let p = l.parent[id.index as usize];
        Ok((p != NONE).then(|| {
            (
                TileId::new(id.level - 1, p),
                l.parent_voxel[id.index as usize],
            )
        }))
    }
    /// Refined-voxel mask of a tile (bit v: voxel v has a child tile); leaves are the zeros.
    pub fn child_mask(&self, id: TileId) -> Result<u128, TreeError> {
        Ok(self.check(id)?.child_mask[id.index as usize])
    }
    /// Bit v set: voxel v of `id` or one of its 26 neighbours (in the 27 tiles around) is
    /// refined — where sampling must look one level finer to stay continuous across a jump.
    pub fn near_finer(&self, id: TileId) -> Result<u128, TreeError> {
        Ok(self.check(id)?.near_finer[id.index as usize])
    }
    /// The child tile of voxel `voxel` of `id`, if refined.
    pub fn child(&self, id: TileId, voxel: u8) -> Result<Option<TileId>, TreeError> {
        let l = self.check(id)?;
        Ok(child_of(l, id.index, voxel).map(|c| TileId::new(id.level + 1, c)))
    }
    /// Same-level neighbour tile indices by [`neighbor_slot`].
    pub fn neighbors(&self, id: TileId) -> Result<&[u32; 27], TreeError> {
        Ok(&self.check(id)?.neighbors[id.index as usize])
    }
    /// Voxel size of the tile's level.
    pub fn voxel_size(&self, level: u8) -> f64 {
        self.spec.voxel_size(level)
    }

    /// What lies behind face `face` of voxel `voxel` of tile `id`: same-level leaf, the coarser
    /// voxel, the 25 finer voxels of the refined neighbour, or outside.
    pub fn face_neighbor(
        &self,
        id: TileId,
        voxel: u8,
        face: Face,
    ) -> Result<FaceNeighbor, TreeError> {
        let l = self.check(id)?;
        if voxel as usize >= 125 {
            return Err(TreeError::VoxelOutOfRange { voxel });
        }
        let t = l.coords[id.index as usize];
        let g = t * TILE + voxel_local(voxel as usize) + face.offset();
        let tc = floor_div3(g, TILE);
        if let Some(&ni) = l.map.get(&tc) {
            let lv = g - tc * TILE;
            let v = voxel_index(lv.x, lv.y, lv.z) as u8;
            if let Some(c) = child_of(l, ni, v) {
                let a = face.axis as usize;
                let (b, cc) = ((a + 1) % 3, (a + 2) % 3);
                let fixed = if face.positive { 0 } else { 4 };
                let mut voxels = [0u8; 25];
                for j in 0..5 {
                    for i in 0..5 {
                        let mut p = I64Vec3::ZERO;
                        p[a] = fixed;
                        p[b] = i;
                        p[cc] = j;
                        voxels[(j * 5 + i) as usize] = voxel_index(p.x, p.y, p.z) as u8;
                    }
                }
                return Ok(FaceNeighbor::Finer {
                    tile: TileId::new(id.level + 1, c),
                    voxels,
                });
            }
            return Ok(FaceNeighbor::Same {
                tile: TileId::new(id.level, ni),
                voxel: v,
            });
        }
        if id.level == 0 {
            return Ok(FaceNeighbor::Outside);
        }
        let up = &self.levels[id.level as usize - 1];
        let ptc = floor_div3(tc, TILE);
        match up.map.get(&ptc) {
            Some(&pi) => {
                let lv = tc - ptc * TILE;
                Ok(FaceNeighbor::Coarser {
                    tile: TileId::new(id.level - 1, pi),
                    voxel: voxel_index(lv.x, lv.y, lv.z) as u8,
                })
            }
            None => Ok(FaceNeighbor::Outside),
        }
    }

    /// Topology bytes of one tile (all per-tile arrays plus its hash-map entry).
    pub fn bytes_per_tile() -> usize {
        use std::mem::size_of;
        size_of::<I64Vec3>()
            + size_of::<u32>() * 2
            + size_of::<u8>()
            + size_of::<u128>() * 2
            + size_of::<[u32; 27]>()
            + size_of::<(I64Vec3, u32)>()
            + 1
    }
    /// Topology bytes of the whole tree (arrays and hash-map capacity).
    pub fn bytes(&self) -> usize {
        use std::mem::size_of;
        self.levels
            .iter()
            .map(|l| {
                l.coords.capacity() * size_of::<I64Vec3>()
                    + (l.parent.capacity() + l.first_child.capacity()) * size_of::<u32>()
                    + l.parent_voxel.capacity()
                    + (l.child_mask.capacity() + l.near_finer.capacity()) * size_of::<u128>()
                    + l.neighbors.capacity() * size_of::<[u32; 27]>()
                    + l.map.capacity() * (size_of::<(I64Vec3, u32)>() + 1)
            })
            .sum::<usize>()
            + size_of::<Self>()
    }

    /// Tile coordinates of a level in storage order (origin voxel = coordinate × `TILE`;
    /// empty for out-of-range levels): for traversals that zip tiles with a channel's blocks.
    pub fn tile_coords(&self, level: u8) -> &[I64Vec3] {
        self.levels.get(level as usize).map_or(&[], |l| &l.coords)
    }

    /// Tile ids of a level in storage order (empty for out-of-range levels).
    pub fn level_tiles(&self, level: u8) -> impl Iterator<Item = TileId> + '_ {
        (0..self.tiles_at(level) as u32).map(move |i| TileId::new(level, i))
    }

    /// Leaf voxel containing `p` (tile and local voxel), or `None` outside the domain.
    pub fn locate(&self, p: DVec3) -> Option<(TileId, u8)> {
        let f = self.spec.finest_coord(p)?;
        let mut level = 0u8;
        let l0 = &self.levels[0];
        let v0 = floor_div3_pow5(f, (MAX_LEVELS - 1) as u32);
        let tc = floor_div3(v0, TILE);
        let mut idx = *l0.map.get(&tc)?;
        let mut v = v0 - tc * TILE;
        loop {
            let vi = voxel_index(v.x, v.y, v.z) as u8;
            let lv = &self.levels[level as usize];
            match child_of(lv, idx, vi) {
                Some(c) => {
                    level += 1;
                    idx = c;
                    let g = floor_div3_pow5(f, (MAX_LEVELS - 1 - level as usize) as u32);
                    v = g - lv.coords_child(c, &self.levels[level as usize]) * TILE;
                }
                None => return Some((TileId::new(level, idx), vi)),
            }
        }
    }
}

impl Level {
    #[inline]
    fn coords_child(&self, c: u32, finer: &Level) -> I64Vec3 {
        finer.coords[c as usize]
    }
}

/// Child tile index of voxel `v` in tile `t` of `level`: children are stored in voxel order,
/// so it is the first child plus the number of refined voxels before `v`.
#[inline]
pub(crate) fn child_of(level: &Level, t: u32, v: u8) -> Option<u32> {
    let m = level.child_mask[t as usize];
    if m >> v & 1 == 0 {
        return None;
    }
    let below = m & ((1u128 << v) - 1);
    Some(level.first_child[t as usize] + below.count_ones())
}

fn close_ancestors(sets: &mut [TileSet]) {
    for l in (1..sets.len()).rev() {
        let (coarse, fine) = sets.split_at_mut(l);
        for &t in fine[0].iter() {
            coarse[l - 1].insert(floor_div3(t, TILE));
        }
    }
}

fn near_finer_mask(nb: &[u32; 27], masks: &[u128]) -> u128 {
    if nb.iter().all(|&n| n == NONE || masks[n as usize] == 0) {
        return 0;
    }
    let mut out = 0u128;
    for v in 0..125 {
        let p = voxel_local(v);
        'search: for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let q = p + I64Vec3::new(dx, dy, dz);
                    let tq = floor_div3(q, TILE);
                    let n = nb[neighbor_slot(tq)];
                    if n == NONE {
                        continue;
                    }
                    let lq = q - tq * TILE;
                    if masks[n as usize] >> voxel_index(lq.x, lq.y, lq.z) & 1 == 1 {
                        out |= 1u128 << v;
                        break 'search;
                    }
                }
            }
        }
    }
    out
}
