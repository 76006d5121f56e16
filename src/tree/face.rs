//! Face-centred (MAC, staggered) values on the tile tree: velocity component `a` lives on the
//! faces normal to axis `a`. This module owns the face layout, which face slot is authoritative,
//! the mirror refresh between same-level tiles and the level-of-detail restriction across
//! resolution jumps; the solvers (`pde`) and the transfers (`particles`) build on it.
//!
//! Layout: per tile, a [`FaceBlock`] of 450 values — three axis blocks of 6×5×5 faces, x
//! fastest (see [`face_index`]). Along the block's axis, slot k < 5 is the lower face of local
//! voxel k; slot 5 is the tile's upper boundary face. Slots 0..=4 are always owned by the tile;
//! slot 5 is owned only when no tile of the same level lies on the +axis side
//! ([`owns_upper`]), and is otherwise a mirror of that neighbour's slot 0 refreshed by
//! [`FaceChannel::sync_mirrors`]. Where a leaf meets a refined voxel, the 25 fine faces in the
//! child tile are authoritative and [`FaceChannel::restrict`] gives the coarse face their mean.
//!
//! ```
//! use floe::math::{DVec3, I64Vec3};
//! use floe::tree::{face::FaceChannel, TileTree, TreeSpec};
//!
//! let spec = TreeSpec::new(DVec3::ZERO, 1.0, 2).unwrap();
//! let tree = TileTree::build(spec, &[I64Vec3::ZERO], |v| v.level < 1 && v.centre.x < 1.0).unwrap();
//! let mut u = FaceChannel::new("u", tree.topology(), 0.0);
//! u.fill(tree.topology(), |axis, p| if axis == 0 { p.x as f32 } else { 0.0 });
//! u.restrict(tree.topology());
//! // The lower x face of level-0 voxel (1, 2, 2) sits at x = 1 and borders a refined voxel.
//! let v = u.value(tree.topology(), 0, 0, I64Vec3::new(1, 2, 2)).unwrap();
//! assert!((v - 1.0).abs() < 1e-6);
//! ```

use super::topology::{child_of, neighbor_slot, Level, Topology, TreeSpec};
use super::{TileId, TreeError, NONE};
use crate::math::{floor_div3, DVec3, I64Vec3, TILE};
use rayon::prelude::*;

/// Faces of one axis in a tile (6 along the axis, 5 × 5 across).
pub const AXIS_FACES: usize = 150;
/// Faces of all three axes in a tile.
pub const FACE_BLOCK: usize = 3 * AXIS_FACES;

/// One tile's face values: `[axis 0 | axis 1 | axis 2]`, each 6×5×5.
pub type FaceBlock = [f32; FACE_BLOCK];

/// Index of face `(x, y, z)` of `axis` in a [`FaceBlock`]; the coordinate along `axis` is
/// 0..=5, the other two 0..5, x fastest.
#[inline]
pub fn face_index(axis: usize, x: i64, y: i64, z: i64) -> usize {
    let nx = if axis == 0 { 6 } else { 5 };
    let ny = if axis == 1 { 6 } else { 5 };
    axis * AXIS_FACES + ((z * ny + y) * nx + x) as usize
}

/// Inverse of [`face_index`]: the axis and the local face coordinate.
#[inline]
pub fn face_local(index: usize) -> (usize, I64Vec3) {
    let axis = index / AXIS_FACES;
    let r = (index % AXIS_FACES) as i64;
    let nx = if axis == 0 { 6 } else { 5 };
    let ny = if axis == 1 { 6 } else { 5 };
    (axis, I64Vec3::new(r % nx, (r / nx) % ny, r / (nx * ny)))
}

/// World position of the lower face along `axis` of the level-`level` voxel `g` (global
/// integer voxel coordinate).
#[inline]
pub fn face_centre(spec: &TreeSpec, level: u8, axis: usize, g: I64Vec3) -> DVec3 {
    let mut c = spec.voxel_centre(level, g);
    c[axis] -= 0.5 * spec.voxel_size(level);
    c
}

/// Whether tile `id` owns its upper boundary faces along `axis` (no same-level tile there).
pub fn owns_upper(topology: &Topology, id: TileId, axis: usize) -> Result<bool, TreeError> {
    let mut d = I64Vec3::ZERO;
    d[axis] = 1;
    Ok(topology.neighbors(id)?[neighbor_slot(d)] == NONE)
}

/// A named face field matching one topology (make a new one after a restructure).
#[derive(Clone, Debug)]
pub struct FaceChannel {
    name: String,
    levels: Vec<Vec<FaceBlock>>,
}

impl FaceChannel {
    /// Every slot of every tile set to `background`.
    pub fn new(name: &str, topology: &Topology, background: f32) -> Self {
        let levels = (0..topology.num_levels())
            .map(|l| vec![[background; FACE_BLOCK]; topology.tiles_at(l)])
            .collect();
        Self {
            name: name.to_string(),
            levels,
        }
    }

    /// A channel named `name` whose every block is `f(block)` of this one's, written in
    /// one pass (a clone then a pass over the copy reads and writes every block twice).
    pub fn map_blocks(&self, name: &str, f: impl Fn(&FaceBlock, &mut FaceBlock) + Sync) -> Self {
        let levels = self
            .levels
            .iter()
            .map(|blocks| {
                blocks
                    .par_iter()
                    .map(|b| {
                        let mut out = [0.0f32; FACE_BLOCK];
                        f(b, &mut out);
                        out
                    })
                    .collect()
            })
            .collect();
        Self {
            name: name.to_string(),
            levels,
        }
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// Number of levels (equal to the topology's).
    pub fn num_levels(&self) -> u8 {
        self.levels.len() as u8
    }

    fn check_level(&self, level: u8) -> Result<(), TreeError> {
        if (level as usize) < self.levels.len() {
            Ok(())
        } else {
            Err(TreeError::LevelOutOfRange {
                level: level as u32,
                levels: self.levels.len() as u8,
            })
        }
    }

    /// The first level where this channel does not have one block per tile of `topology`
    /// (or has another number of levels), as `(level, tiles, blocks)`; `None` when it fits.
    pub fn mismatch(&self, topology: &Topology) -> Option<(u8, usize, usize)> {
        (0..topology.num_levels().max(self.num_levels())).find_map(|l| {
            let (expected, found) = (topology.tiles_at(l), self.level(l).len());
            (expected != found || self.num_levels() != topology.num_levels())
                .then_some((l, expected, found))
        })
    }

    /// The blocks of one level in tile order (empty for a level out of range).
    pub fn level(&self, level: u8) -> &[FaceBlock] {
        self.levels.get(level as usize).map_or(&[], |v| v)
    }

    /// Mutable blocks of one level in tile order (empty for a level out of range).
    pub fn level_mut(&mut self, level: u8) -> &mut [FaceBlock] {
        self.levels.get_mut(level as usize).map_or(&mut [], |v| v)
    }

    pub fn block(&self, tile: TileId) -> Result<&FaceBlock, TreeError> {
        self.check_level(tile.level)?;
        let l = &self.levels[tile.level as usize];
        l.get(tile.index as usize).ok_or(TreeError::TileOutOfRange {
            tile,
            tiles: l.len(),
        })
    }

    pub fn block_mut(&mut self, tile: TileId) -> Result<&mut FaceBlock, TreeError> {
        self.check_level(tile.level)?;
        let l = &mut self.levels[tile.level as usize];
        let tiles = l.len();
        l.get_mut(tile.index as usize)
            .ok_or(TreeError::TileOutOfRange { tile, tiles })
    }

    /// Bytes of face values held.
    pub fn bytes(&self) -> usize {
        self.levels
            .iter()
            .map(|l| l.len() * std::mem::size_of::<FaceBlock>())
            .sum()
    }

    /// Sets every slot (owned or mirror, every level) to `f(axis, world face centre)`.
    pub fn fill(&mut self, topology: &Topology, f: impl Fn(usize, DVec3) -> f32 + Sync) {
        let spec = *topology.spec();
        for (l, blocks) in self.levels.iter_mut().enumerate() {
            let level = &topology.levels[l];
            blocks.par_iter_mut().enumerate().for_each(|(t, b)| {
                let origin = level.coords[t] * TILE;
                for (i, v) in b.iter_mut().enumerate() {
                    let (axis, c) = face_local(i);
                    *v = f(axis, face_centre(&spec, l as u8, axis, origin + c));
                }
            });
        }
    }

    /// Copies every same-level neighbour's slot-0 plane into the mirror slot-5 plane, so each
    /// tile holds all six faces of its voxels.
    pub fn sync_mirrors(&mut self, topology: &Topology) {
        // Two phases keep it lock-free: gather the planes from a shared view, then write. A
        // round writes only slot-5 planes and reads only slot-0 ones, so the level can go in
        // rounds of `SYNC_ROUND` tiles through one small buffer that stays in cache (a
        // buffer for the whole level was megabytes of fresh pages on every call).
        let up = [0, 1, 2].map(|a| {
            let mut d = I64Vec3::ZERO;
            d[a] = 1;
            neighbor_slot(d)
        });
        let mut planes: Vec<[f32; 75]> = Vec::with_capacity(SYNC_ROUND);
        for (l, blocks) in self.levels.iter_mut().enumerate() {
            let level = &topology.levels[l];
            for start in (0..blocks.len()).step_by(SYNC_ROUND) {
                let end = (start + SYNC_ROUND).min(blocks.len());
                planes.clear();
                let shared: &[FaceBlock] = blocks;
                planes.par_extend((start..end).into_par_iter().map(|t| {
                    let mut p = [0.0f32; 75];
                    for (axis, &slot) in up.iter().enumerate() {
                        let n = level.neighbors[t][slot];
                        if n != NONE {
                            let out: &mut [f32; 25] =
                                (&mut p[axis * 25..axis * 25 + 25]).try_into().unwrap();
                            copy_plane_out(&shared[n as usize], axis, 0, out);
                        }
                    }
                    p
                }));
                blocks[start..end]
                    .par_iter_mut()
                    .zip(planes.par_iter())
                    .enumerate()
                    .for_each(|(i, (b, p))| {
                        for (axis, &slot) in up.iter().enumerate() {
                            if level.neighbors[start + i][slot] != NONE {
                                let src: &[f32; 25] =
                                    p[axis * 25..axis * 25 + 25].try_into().unwrap();
                                copy_plane_in(b, axis, 5, src);
                            }
                        }
                    });
            }
        }
    }

    /// Level of detail, bottom-up: every owned face at level l that touches a refined voxel gets
    /// the mean of the 25 level-(l+1) faces covering it (exact for linear fields). Faces between
    /// two leaves are left alone. Mirrors are refreshed at the end.
    pub fn restrict(&mut self, topology: &Topology) {
        self.restrict_owned(topology);
        self.sync_mirrors(topology);
    }

    /// [`Self::restrict`] without the mirror refresh: only owned faces change, and mirror
    /// planes keep whatever they held. For a caller that reads owned faces only until its own
    /// final [`Self::sync_mirrors`] (the extrapolation restricts after every level).
    pub fn restrict_owned(&mut self, topology: &Topology) {
        for l in (0..self.levels.len().saturating_sub(1)).rev() {
            let (coarse, fine) = self.levels.split_at_mut(l + 1);
            let fine = &fine[0];
            let level = &topology.levels[l];
            coarse[l].par_iter_mut().enumerate().for_each(|(t, b)| {
                restrict_tile(level, t as u32, fine, b);
            });
        }
    }

    /// Value of the lower face along `axis` of the level-`level` voxel `g` (global voxel
    /// coordinate), read from the tile that owns it; `None` when neither adjacent tile exists
    /// at that level.
    pub fn value(&self, topology: &Topology, level: u8, axis: usize, g: I64Vec3) -> Option<f32> {
        let blocks = self.levels.get(level as usize)?;
        let lv = topology.levels.get(level as usize)?;
        let tc = floor_div3(g, TILE);
        let local = g - tc * TILE;
        if let Some(&t) = lv.map.get(&tc) {
            return Some(blocks[t as usize][face_index(axis, local.x, local.y, local.z)]);
        }
        if local[axis] != 0 {
            return None;
        }
        let mut below = tc;
        below[axis] -= 1;
        let &t = lv.map.get(&below)?;
        let mut c = local;
        c[axis] = 5;
        Some(blocks[t as usize][face_index(axis, c.x, c.y, c.z)])
    }
}

/// The 25 faces of plane `k` (0..=5) along `axis`, indexed `j * 5 + i` over the other two axes
/// in cyclic order (axis+1 fastest).
#[cfg(test)]
fn plane(b: &FaceBlock, axis: usize, k: i64) -> [f32; 25] {
    let idx = &PLANE_INDEX[axis][k as usize];
    std::array::from_fn(|m| b[idx[m] as usize])
}

/// Tiles per round of [`FaceChannel::sync_mirrors`] (its plane buffer is 300 bytes a tile).
const SYNC_ROUND: usize = 1024;

/// Block index of the first face of plane `k` along `axis` and the layout of the plane as
/// `runs` runs of `len` faces, `gap` apart, consecutive faces of a run `step` apart: the
/// x planes of an x block are 25 faces 6 apart, a y plane is 5 runs of 5, a z plane one
/// run of 25. [`copy_plane_out`] and [`copy_plane_in`] use this order (not [`plane`]'s);
/// they only move a plane between blocks.
#[inline]
fn plane_runs(axis: usize, k: usize) -> (usize, usize, usize, usize, usize) {
    match axis {
        0 => (k, 1, 25, 0, 6),
        1 => (AXIS_FACES + k * 5, 5, 5, 30, 1),
        _ => (2 * AXIS_FACES + k * 25, 1, 25, 0, 1),
    }
}

#[inline]
fn copy_plane_out(b: &FaceBlock, axis: usize, k: usize, out: &mut [f32; 25]) {
    let (first, runs, len, gap, step) = plane_runs(axis, k);
    for r in 0..runs {
        for m in 0..len {
            out[r * len + m] = b[first + r * gap + m * step];
        }
    }
}

#[inline]
fn copy_plane_in(b: &mut FaceBlock, axis: usize, k: usize, p: &[f32; 25]) {
    let (first, runs, len, gap, step) = plane_runs(axis, k);
    for r in 0..runs {
        for m in 0..len {
            b[first + r * gap + m * step] = p[r * len + m];
        }
    }
}

/// Block index of face `j * 5 + i` of plane `k` along `axis` (the other two coordinates in
/// cyclic order, axis+1 fastest), tabled once: the mirrors are copied plane by plane in
/// every restriction, on every tile.
#[cfg(test)]
static PLANE_INDEX: [[[u16; 25]; 6]; 3] = plane_table();

#[cfg(test)]
const fn plane_table() -> [[[u16; 25]; 6]; 3] {
    let mut t = [[[0u16; 25]; 6]; 3];
    let mut axis = 0;
    while axis < 3 {
        let nx = if axis == 0 { 6 } else { 5 };
        let ny = if axis == 1 { 6 } else { 5 };
        let mut k = 0;
        while k < 6 {
            let mut m = 0;
            while m < 25 {
                let mut c = [0usize; 3];
                c[axis] = k;
                c[(axis + 1) % 3] = m % 5;
                c[(axis + 2) % 3] = m / 5;
                t[axis][k][m] = (axis * AXIS_FACES + (c[2] * ny + c[1]) * nx + c[0]) as u16;
                m += 1;
            }
            k += 1;
        }
        axis += 1;
    }
    t
}

fn plane_mean(b: &FaceBlock, axis: usize, k: i64) -> f32 {
    // [`plane`]'s order written out (the sum's order fixes its rounding): face j · 5 + i has
    // coordinate i along axis + 1 and j along axis + 2.
    let k = k as usize;
    let mut s = 0.0f64;
    match axis {
        0 => (0..25).for_each(|m| s += b[k + 6 * m] as f64),
        1 => {
            (0..5).for_each(|x| (0..5).for_each(|z| s += b[AXIS_FACES + 5 * k + x + 30 * z] as f64))
        }
        _ => (0..25).for_each(|m| s += b[2 * AXIS_FACES + 25 * k + m] as f64),
    }
    (s / 25.0) as f32
}

/// Local voxel `c` of tile `t` (coordinates may step one outside the tile): its tile and
/// index, if that tile exists at this level.
fn voxel_at(level: &Level, t: u32, c: I64Vec3) -> Option<(u32, u8)> {
    let d = floor_div3(c, TILE);
    let n = if d == I64Vec3::ZERO {
        t
    } else {
        level.neighbors[t as usize][neighbor_slot(d)]
    };
    if n == NONE {
        return None;
    }
    let lc = c - d * TILE;
    Some((n, crate::math::voxel_index(lc.x, lc.y, lc.z) as u8))
}

fn restrict_tile(level: &Level, t: u32, fine: &[FaceBlock], b: &mut FaceBlock) {
    let mask = level.child_mask[t as usize];
    // Cheap exit: no refined voxel in the tile or next to it.
    if level.near_finer[t as usize] == 0 && mask == 0 {
        return;
    }
    for axis in 0..3 {
        let last = if level.neighbors[t as usize][{
            let mut d = I64Vec3::ZERO;
            d[axis] = 1;
            neighbor_slot(d)
        }] == NONE
        {
            5
        } else {
            4
        };
        for k in 0..=last {
            for j in 0..5 {
                for i in 0..5 {
                    let mut c = I64Vec3::ZERO;
                    c[axis] = k;
                    c[(axis + 1) % 3] = i;
                    c[(axis + 2) % 3] = j;
                    let mut m = c;
                    m[axis] -= 1;
                    // The finer side wins: the + voxel's child holds the plane as its slot 0,
                    // otherwise the − voxel's child owns it as slot 5.
                    let plus = voxel_at(level, t, c).and_then(|(n, v)| child_of(level, n, v));
                    let value = match plus {
                        Some(ch) => Some(plane_mean(&fine[ch as usize], axis, 0)),
                        None => voxel_at(level, t, m)
                            .and_then(|(n, v)| child_of(level, n, v))
                            .map(|ch| plane_mean(&fine[ch as usize], axis, 5)),
                    };
                    if let Some(v) = value {
                        b[face_index(axis, c.x, c.y, c.z)] = v;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tree::TileTree;

    #[test]
    fn plane_table_indexes_the_planes_faces() {
        for axis in 0..3 {
            for k in 0..6 {
                for m in 0..25 {
                    let mut c = I64Vec3::ZERO;
                    c[axis] = k;
                    c[(axis + 1) % 3] = m % 5;
                    c[(axis + 2) % 3] = m / 5;
                    let want = face_index(axis, c.x, c.y, c.z);
                    assert_eq!(PLANE_INDEX[axis][k as usize][m as usize] as usize, want);
                    assert_eq!(face_local(want), (axis, c));
                }
            }
        }
    }

    /// Values over ~96 binary orders of magnitude: a sum of them in f64 depends on the order.
    fn spread(i: usize) -> f32 {
        ((i as f32 * 0.37).sin() + 1.5) * 2f32.powi((i % 9) as i32 * 12 - 48)
    }

    #[test]
    fn plane_copies_and_means_follow_the_plane_table() {
        let b: FaceBlock = std::array::from_fn(spread);
        for (axis, planes) in PLANE_INDEX.iter().enumerate() {
            for (k, index) in planes.iter().enumerate() {
                let mut s = 0.0f64;
                for &i in index {
                    s += b[i as usize] as f64;
                }
                let mean = plane_mean(&b, axis, k as i64);
                assert_eq!(mean.to_bits(), ((s / 25.0) as f32).to_bits());
                let mut p = [0.0f32; 25];
                copy_plane_out(&b, axis, k, &mut p);
                let mut c = [f32::NAN; FACE_BLOCK];
                copy_plane_in(&mut c, axis, k, &p);
                for (i, (&c, &b)) in c.iter().zip(b.iter()).enumerate() {
                    let (a, q) = face_local(i);
                    if a == axis && q[axis] == k as i64 {
                        assert_eq!(c, b, "axis {axis} plane {k} face {i}");
                    } else {
                        assert!(c.is_nan(), "axis {axis} plane {k} wrote face {i}");
                    }
                }
            }
        }
    }

    /// More tiles than one round of the mirror refresh (and rounds of unequal length): every
    /// mirror plane becomes its owner's, no owned face changes; `restrict_owned` leaves the
    /// mirrors alone.
    #[test]
    fn sync_mirrors_copies_every_owner_over_several_rounds() {
        let spec = TreeSpec::new(DVec3::ZERO, 1.0, 2).unwrap();
        let roots: Vec<I64Vec3> = (0..1400)
            .map(|i| I64Vec3::new(i % 12, (i / 12) % 12, i / 144))
            .collect();
        let tree = TileTree::build(spec, &roots, |v| v.level < 1 && v.centre.x < 2.0).unwrap();
        let topo = tree.topology();
        assert!(topo.tiles_at(0) > SYNC_ROUND + 1 && topo.tiles_at(0) % SYNC_ROUND != 0);
        let mirror = |id: TileId, i: usize| {
            let (axis, c) = face_local(i);
            c[axis] == 5 && !owns_upper(topo, id, axis).unwrap()
        };
        let mut u = FaceChannel::new("u", topo, 0.0);
        for l in 0..topo.num_levels() {
            for id in topo.level_tiles(l) {
                let b = u.block_mut(id).unwrap();
                for (i, v) in b.iter_mut().enumerate() {
                    let n = (id.index as usize * FACE_BLOCK + i) * 3 + l as usize;
                    *v = if mirror(id, i) { f32::NAN } else { spread(n) };
                }
            }
        }
        let mut r = u.clone();
        r.restrict_owned(topo);
        for l in 0..topo.num_levels() {
            for id in topo.level_tiles(l) {
                for i in 0..FACE_BLOCK {
                    if mirror(id, i) {
                        assert!(r.block(id).unwrap()[i].is_nan());
                    }
                }
            }
        }
        let before = u.clone();
        u.sync_mirrors(topo);
        let mut mirrors = 0;
        for l in 0..topo.num_levels() {
            for id in topo.level_tiles(l) {
                for axis in 0..3 {
                    let b = u.block(id).unwrap();
                    if owns_upper(topo, id, axis).unwrap() {
                        continue;
                    }
                    let mut d = I64Vec3::ZERO;
                    d[axis] = 1;
                    let n = topo.neighbors(id).unwrap()[neighbor_slot(d)];
                    assert_eq!(
                        plane(b, axis, 5),
                        plane(u.block(TileId::new(l, n)).unwrap(), axis, 0)
                    );
                    mirrors += 1;
                }
                let (b, o) = (u.block(id).unwrap(), before.block(id).unwrap());
                for i in 0..FACE_BLOCK {
                    if !mirror(id, i) {
                        assert_eq!(b[i].to_bits(), o[i].to_bits());
                    }
                }
            }
        }
        assert!(mirrors > 3 * SYNC_ROUND, "{mirrors}");
    }

    fn tree() -> TileTree {
        let spec = TreeSpec::new(DVec3::ZERO, 1.0, 3).unwrap();
        let roots: Vec<I64Vec3> = (0..8)
            .map(|i| I64Vec3::new(i & 1, (i >> 1) & 1, (i >> 2) & 1))
            .collect();
        TileTree::build(spec, &roots, |v| {
            let r = (v.centre - DVec3::splat(5.0)).length();
            v.level < 2 && (r - 2.0).abs() < 1.5 * v.size
        })
        .unwrap()
    }

    fn linear(axis: usize, p: DVec3) -> f32 {
        (1.0 + 0.5 * p.x - 0.25 * p.y + 0.125 * p.z + axis as f64) as f32
    }

    #[test]
    fn index_round_trip() {
        for i in 0..FACE_BLOCK {
            let (a, c) = face_local(i);
            assert_eq!(face_index(a, c.x, c.y, c.z), i);
        }
    }

    #[test]
    fn restriction_is_exact_for_linear_fields_and_mirrors_agree() {
        let tree = tree();
        let topo = tree.topology();
        let mut u = FaceChannel::new("u", topo, 0.0);
        u.fill(topo, linear);
        // A face touches a refined voxel when a child tile sits on either side (a child tile's
        // coordinate is its parent voxel's coordinate). Spoil exactly those: restrict must
        // rebuild every one of them from the finest level up, and touch nothing else.
        let touches_refined = |l: u8, id: TileId, i: usize| {
            let (axis, c) = face_local(i);
            let plus = topo.tile_origin_voxel(id).unwrap() + c;
            let mut minus = plus;
            minus[axis] -= 1;
            topo.find_tile(l + 1, plus).is_some() || topo.find_tile(l + 1, minus).is_some()
        };
        let mut spoiled = u.clone();
        let mut touched = 0;
        for l in 0..topo.num_levels() {
            for id in topo.level_tiles(l) {
                let b = spoiled.block_mut(id).unwrap();
                for (i, v) in b.iter_mut().enumerate() {
                    if touches_refined(l, id, i) {
                        *v = -7.0;
                        touched += 1;
                    }
                }
            }
        }
        spoiled.restrict(topo);
        for l in 0..topo.num_levels() {
            for id in topo.level_tiles(l) {
                let got = spoiled.block(id).unwrap();
                let exact = u.block(id).unwrap();
                for (i, (&g, &e)) in got.iter().zip(exact.iter()).enumerate() {
                    assert!(
                        (g - e).abs() < 2e-5,
                        "level {l} tile {id:?} face {i}: {g} vs {e}"
                    );
                }
            }
        }
        assert!(touched > 1000, "restriction touched only {touched} faces");
        // Mirrors equal their owners.
        for l in 0..topo.num_levels() {
            for id in topo.level_tiles(l) {
                for axis in 0..3 {
                    if owns_upper(topo, id, axis).unwrap() {
                        continue;
                    }
                    let mut d = I64Vec3::ZERO;
                    d[axis] = 1;
                    let n = topo.neighbors(id).unwrap()[neighbor_slot(d)];
                    let a = plane(spoiled.block(id).unwrap(), axis, 5);
                    let b = plane(spoiled.block(TileId::new(l, n)).unwrap(), axis, 0);
                    assert_eq!(a, b);
                }
            }
        }
    }

    #[test]
    fn value_reads_the_owner() {
        let tree = tree();
        let topo = tree.topology();
        let spec = *topo.spec();
        let mut u = FaceChannel::new("u", topo, 0.0);
        u.fill(topo, linear);
        for l in 0..topo.num_levels() {
            for id in topo.level_tiles(l) {
                let o = topo.tile_origin_voxel(id).unwrap();
                for axis in 0..3 {
                    for c in [I64Vec3::new(0, 2, 3), I64Vec3::new(4, 4, 4)] {
                        let mut g = o + c;
                        g[axis] += 1;
                        let v = u.value(topo, l, axis, g).unwrap();
                        let p = face_centre(&spec, l, axis, g);
                        assert!((v - linear(axis, p)).abs() < 1e-5);
                    }
                }
            }
        }
        assert_eq!(u.value(topo, 0, 0, I64Vec3::new(50, 0, 0)), None);
        assert_eq!(u.value(topo, 9, 0, I64Vec3::ZERO), None);
    }
}
