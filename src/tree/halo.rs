//! Haloed tiles, the cached accessor, voxel values at any level and point sampling.
//!
//! The field of a channel at level l is defined at every level-l voxel: the stored value where
//! the voxel exists, otherwise the prolongation (by the requested [`Interp`]) of the level l−1
//! field, and the background value outside the level-0 tiles. Halos, [`Accessor::value_at`]
//! and [`Accessor::sample`] all evaluate this one definition, with the same weights in the same
//! order, so they agree bit for bit.

use super::topology::{child_of, neighbor_slot, Level, Topology, MAX_LEVELS};
use super::{Block, Channel, TileId, TreeError, Value, NONE};
use crate::math::{
    floor_div3, floor_div3_pow5, prolongation_weights, quadratic_bspline_weights, voxel_index,
    DVec3, I64Vec3, Interp, HALO, HALO_VOXELS, TILE,
};

/// A 7×7×7 block: one tile plus a one-voxel ring, x fastest; local coordinates −1..=5.
#[derive(Clone, Debug, PartialEq)]
pub struct Halo<T> {
    pub values: [T; HALO_VOXELS],
}

impl<T: Value> Halo<T> {
    pub fn new(fill: T) -> Self {
        Self {
            values: [fill; HALO_VOXELS],
        }
    }
    /// Index of local voxel (x, y, z), each in −1..=5.
    #[inline(always)]
    pub fn index(x: i32, y: i32, z: i32) -> usize {
        ((z + 1) as usize * HALO + (y + 1) as usize) * HALO + (x + 1) as usize
    }
    #[inline(always)]
    pub fn get(&self, x: i32, y: i32, z: i32) -> T {
        self.values[Self::index(x, y, z)]
    }
}

/// Where halo row coordinate h (0..7, i.e. local −1..=5) comes from: neighbour offset 0..3 and
/// the local coordinate inside that neighbour.
#[inline(always)]
fn split(h: usize) -> (usize, usize) {
    match h {
        0 => (0, 4),
        6 => (2, 0),
        _ => (1, h - 1),
    }
}

/// Combines coarse values with the tensor-product prolongation weights of the fine voxel at
/// local position `s` (0..5 per axis) inside its coarse voxel. `get(d)` returns the coarse value
/// at offset d ∈ {−1,0,1}³ from that coarse voxel. Zero weights are skipped, so only existing
/// stencil voxels are touched.
#[inline]
pub(crate) fn prolong_stencil<T: Value>(
    kind: Interp,
    s: I64Vec3,
    mut get: impl FnMut(I64Vec3) -> T,
) -> T {
    let wx = prolongation_weights(kind, s.x as usize);
    let wy = prolongation_weights(kind, s.y as usize);
    let wz = prolongation_weights(kind, s.z as usize);
    let mut items = [(0.0f32, get_zero::<T>()); 27];
    let mut n = 0;
    for (k, &z) in wz.iter().enumerate() {
        if z == 0.0 {
            continue;
        }
        for (j, &y) in wy.iter().enumerate() {
            if y == 0.0 {
                continue;
            }
            for (i, &x) in wx.iter().enumerate() {
                if x == 0.0 {
                    continue;
                }
                let d = I64Vec3::new(i as i64 - 1, j as i64 - 1, k as i64 - 1);
                items[n] = (z * y * x, get(d));
                n += 1;
            }
        }
    }
    T::blend(&items[..n])
}

#[inline]
fn get_zero<T: Value>() -> T {
    // Any value works as filler: only the first n items are blended.
    T::blend(&[])
}

const UNKNOWN: u32 = NONE - 1;

/// Per-sample memo: the tiles around the sample's voxel (by neighbour slot) and the coarser
/// values that absent voxels prolong from.
struct StencilMemo<T> {
    centre_tile: I64Vec3,
    tiles: [u32; 27],
    coarse: [T; 64],
    filled: u64,
}

/// Cached point location and evaluation for one channel (OpenVDB's ValueAccessor idea): the
/// last tile found at each level is remembered, so coherent queries skip the hash lookups.
pub struct Accessor<'a, T> {
    topo: &'a Topology,
    data: &'a [Vec<Block<T>>],
    background: T,
    cache: [(I64Vec3, u32); MAX_LEVELS],
}

impl<'a, T: Value> Accessor<'a, T> {
    pub fn new(topo: &'a Topology, ch: &'a Channel<T>) -> Self {
        Self::from_parts(topo, &ch.levels, ch.spec.background)
    }

    pub(crate) fn from_parts(topo: &'a Topology, data: &'a [Vec<Block<T>>], background: T) -> Self {
        Self {
            topo,
            data,
            background,
            cache: [(I64Vec3::MAX, NONE); MAX_LEVELS],
        }
    }

    #[inline]
    fn tile(&mut self, level: u8, tc: I64Vec3) -> Option<u32> {
        let c = &mut self.cache[level as usize];
        if c.0 == tc {
            return Some(c.1);
        }
        let i = *self.topo.levels[level as usize].map.get(&tc)?;
        *c = (tc, i);
        Some(i)
    }

    /// Value of the level-`level` field at integer voxel coordinate `v` (see the module
    /// docs). Background for levels out of range or the data's levels.
    pub fn value_at(&mut self, level: u8, v: I64Vec3, kind: Interp) -> T {
        if level as usize >= self.data.len() {
            return self.background;
        }
        let tc = floor_div3(v, TILE);
        if let Some(i) = self.tile(level, tc) {
            let l = v - tc * TILE;
            return self.data[level as usize][i as usize][voxel_index(l.x, l.y, l.z)];
        }
        if level == 0 {
            return self.background;
        }
        prolong_stencil(kind, v - tc * TILE, |d| {
            self.value_at(level - 1, tc + d, kind)
        })
    }

    /// `value_at(level, v)` for the voxels of one sample's stencil: the coarser values that
    /// absent voxels prolong from are memoised in a 4³ block starting at coarse voxel `lo`.
    #[inline]
    fn stencil_value(
        &mut self,
        level: u8,
        v: I64Vec3,
        kind: Interp,
        lo: I64Vec3,
        memo: &mut StencilMemo<T>,
    ) -> T {
        let tc = floor_div3(v, TILE);
        let slot = neighbor_slot(tc - memo.centre_tile);
        let mut i = memo.tiles[slot];
        if i == UNKNOWN {
            i = self.topo.levels[level as usize]
                .map
                .get(&tc)
                .copied()
                .unwrap_or(NONE);
            memo.tiles[slot] = i;
        }
        if i != NONE {
            let l = v - tc * TILE;
            return self.data[level as usize][i as usize][voxel_index(l.x, l.y, l.z)];
        }
        if level == 0 {
            return self.background;
        }
        prolong_stencil(kind, v - tc * TILE, |d| {
            let q = tc + d;
            let r = q - lo;
            if r.min_element() < 0 || r.max_element() > 3 {
                return self.value_at(level - 1, q, kind);
            }
            let i = (r.z * 16 + r.y * 4 + r.x) as usize;
            if memo.filled >> i & 1 == 0 {
                memo.coarse[i] = self.value_at(level - 1, q, kind);
                memo.filled |= 1 << i;
            }
            memo.coarse[i]
        })
    }

    /// Leaf voxel containing `p`, `None` outside the level-0 tiles.
    pub fn locate(&mut self, p: DVec3) -> Option<(TileId, u8)> {
        let f = self.topo.spec.finest_coord(p)?;
        let mut level = 0u8;
        let v0 = floor_div3_pow5(f, (MAX_LEVELS - 1) as u32);
        let tc = floor_div3(v0, TILE);
        let mut idx = self.tile(0, tc)?;
        let mut v = v0 - tc * TILE;
        loop {
            let vi = voxel_index(v.x, v.y, v.z) as u8;
            let lv = &self.topo.levels[level as usize];
            match child_of(lv, idx, vi) {
                Some(c) => {
                    level += 1;
                    idx = c;
                    let g = floor_div3_pow5(f, (MAX_LEVELS - 1 - level as usize) as u32);
                    v = g - self.topo.levels[level as usize].coords[c as usize] * TILE;
                }
                None => return Some((TileId::new(level, idx), vi)),
            }
        }
    }

    /// Interpolates the channel at `p`. Outside the level-0 tiles: the background value.
    ///
    /// The sample is the `kind` interpolant of the level-S field, where S is the leaf level at
    /// `p`, or one finer if a 26-neighbour of the leaf voxel is refined. Because prolongation
    /// is exact for the interpolant (linear interpolation, B-spline knot insertion), every
    /// level ≥ S gives the same value: the result is one global C⁰ (linear) or C¹ (quadratic)
    /// function, continuous across resolution jumps. Injection returns the leaf voxel value.
    pub fn sample(&mut self, p: DVec3, kind: Interp) -> T {
        let Some((tile, voxel)) = self.locate(p) else {
            return self.background;
        };
        let lv: &Level = &self.topo.levels[tile.level as usize];
        if kind == Interp::Injection {
            return self.data[tile.level as usize][tile.index as usize][voxel as usize];
        }
        let mut s = tile.level;
        if lv.near_finer[tile.index as usize] >> voxel & 1 == 1
            && (s as usize + 1) < self.data.len()
        {
            s += 1;
        }
        let spec = self.topo.spec;
        let Some(f) = spec.finest_coord(p) else {
            return self.background;
        };
        let mut c = floor_div3_pow5(f, (MAX_LEVELS - 1 - s as usize) as u32);
        if s > tile.level {
            // The finer level only matters if a stored finer voxel lies in the stencil; the
            // value is the same at either level, the coarser one is cheaper.
            let (lo, hi) = (
                floor_div3(c - I64Vec3::ONE, TILE),
                floor_div3(c + I64Vec3::ONE, TILE),
            );
            let map = &self.topo.levels[s as usize].map;
            let mut any = false;
            for z in lo.z..=hi.z {
                for y in lo.y..=hi.y {
                    for x in lo.x..=hi.x {
                        any |= map.contains_key(&I64Vec3::new(x, y, z));
                    }
                }
            }
            if !any {
                s = tile.level;
                c = floor_div3_pow5(f, (MAX_LEVELS - 1 - s as usize) as u32);
            }
        }
        let g = (p - spec.origin) / spec.voxel_size(s);
        let frac = (g - c.as_dvec3()).clamp(DVec3::ZERO, DVec3::ONE);
        let lo = floor_div3(c - I64Vec3::ONE, TILE) - I64Vec3::ONE;
        let centre_tile = floor_div3(c, TILE);
        let mut memo = StencilMemo {
            centre_tile,
            tiles: [UNKNOWN; 27],
            coarse: [self.background; 64],
            filled: 0,
        };
        if let Some(i) = self.tile(s, centre_tile) {
            memo.tiles = self.topo.levels[s as usize].neighbors[i as usize];
        }
        match kind {
            Interp::Linear => {
                let (base, w) = linear_stencil(c, frac);
                let fill = self.background;
                blend_linear(base, &w, fill, |v| {
                    self.stencil_value(s, v, kind, lo, &mut memo)
                })
            }
            _ => {
                let w = [
                    quadratic_bspline_weights(frac.x - 0.5),
                    quadratic_bspline_weights(frac.y - 0.5),
                    quadratic_bspline_weights(frac.z - 0.5),
                ];
                let mut items = [(0.0f32, self.background); 27];
                let mut n = 0;
                for k in 0..3 {
                    for j in 0..3 {
                        for i in 0..3 {
                            let wt = (w[2][k] * w[1][j] * w[0][i]) as f32;
                            let v = c + I64Vec3::new(i as i64 - 1, j as i64 - 1, k as i64 - 1);
                            items[n] = (wt, self.stencil_value(s, v, kind, lo, &mut memo));
                            n += 1;
                        }
                    }
                }
                T::blend(&items)
            }
        }
    }

    /// `sample(p, Interp::Linear)`, bit for bit, for a point the caller knows to lie in leaf
    /// voxel `voxel` of tile `id` (a reseeding's candidates, many per tile): where the point's
    /// voxel is that leaf, no 26-neighbour is refined and the stencil lies in same-level tiles,
    /// the values come straight from the tile's neighbour table, without locating the point
    /// or looking tiles up. Anywhere else it is `sample` itself.
    pub fn sample_linear_in(&mut self, id: TileId, voxel: u8, p: DVec3) -> T {
        let Some(lv) = self.topo.levels.get(id.level as usize) else {
            return self.sample(p, Interp::Linear);
        };
        let t = id.index as usize;
        let (Some(&finer), Some(&children), Some(nb), Some(&tc)) = (
            lv.near_finer.get(t),
            lv.child_mask.get(t),
            lv.neighbors.get(t),
            lv.coords.get(t),
        ) else {
            return self.sample(p, Interp::Linear);
        };
        let spec = self.topo.spec;
        let s = id.level;
        let bit = 1u128 << (voxel as u32 & 127);
        let Some(f) = spec.finest_coord(p) else {
            return self.background;
        };
        let origin = tc * TILE;
        let c = floor_div3_pow5(f, (MAX_LEVELS - 1 - s as usize) as u32);
        if finer & bit != 0
            || children & bit != 0
            || c - origin != crate::math::voxel_local(voxel as usize)
            || s as usize >= self.data.len()
        {
            return self.sample(p, Interp::Linear);
        }
        // The same weights as `sample`'s linear branch, in the same order.
        let g = (p - spec.origin) / spec.voxel_size(s);
        let frac = (g - c.as_dvec3()).clamp(DVec3::ZERO, DVec3::ONE);
        let (base, w) = linear_stencil(c - origin, frac);
        let blocks = &self.data[s as usize];
        let mut items = [(0.0f32, self.background); 8];
        let mut n = 0;
        for k in 0..2 {
            for j in 0..2 {
                for i in 0..2 {
                    let wt = (w[2][k] * w[1][j] * w[0][i]) as f32;
                    let q = base + I64Vec3::new(i as i64, j as i64, k as i64);
                    let tq = floor_div3(q, TILE);
                    let m = nb[neighbor_slot(tq)];
                    if m == NONE {
                        return self.sample(p, Interp::Linear);
                    }
                    let l = q - tq * TILE;
                    items[n] = (wt, blocks[m as usize][voxel_index(l.x, l.y, l.z)]);
                    n += 1;
                }
            }
        }
        T::blend(&items)
    }
}

/// `Accessor::sample(p, Interp::Linear)`, bit for bit, from the haloed tile `halo` of the leaf
/// tile at `level` whose voxel origin is `origin`, where `c` is `p`'s voxel at that level:
/// valid when that voxel is the leaf at `p`, none of its 26 neighbours is refined
/// (`near_finer`), and the halo was built with `Interp::Linear` (its ghosts are the values
/// `sample` prolongs). For many points per tile (a preview's pixels), where locating each
/// point's stencil costs more than building the tile's halo once.
pub(crate) fn sample_linear_halo<T: Value>(
    spec: &super::TreeSpec,
    halo: &Halo<T>,
    level: u8,
    origin: I64Vec3,
    c: I64Vec3,
    p: DVec3,
) -> T {
    // The same weights as `sample`'s linear branch, in the same order.
    let g = (p - spec.origin) / spec.voxel_size(level);
    let frac = (g - c.as_dvec3()).clamp(DVec3::ZERO, DVec3::ONE);
    let (base, w) = linear_stencil(c - origin, frac);
    blend_linear(base, &w, halo.values[0], |q| {
        halo.get(q.x as i32, q.y as i32, q.z as i32)
    })
}

/// The trilinear blend of the 2³ values `value(base + (i, j, k))`, weights `w` per axis, in
/// the order every linear sample uses (z slowest), so that they agree bit for bit.
#[inline(always)]
fn blend_linear<T: Value>(
    base: I64Vec3,
    w: &[[f64; 2]; 3],
    fill: T,
    mut value: impl FnMut(I64Vec3) -> T,
) -> T {
    let mut items = [(0.0f32, fill); 8];
    let mut n = 0;
    for k in 0..2 {
        for j in 0..2 {
            for i in 0..2 {
                let wt = (w[2][k] * w[1][j] * w[0][i]) as f32;
                items[n] = (wt, value(base + I64Vec3::new(i as i64, j as i64, k as i64)));
                n += 1;
            }
        }
    }
    T::blend(&items)
}

/// The trilinear stencil of a point at fraction `frac` of voxel `c`: the lowest of the 2³
/// voxel centres around it and the weights per axis.
#[inline]
fn linear_stencil(c: I64Vec3, frac: DVec3) -> (I64Vec3, [[f64; 2]; 3]) {
    let mut base = c;
    let mut u = [0.0f64; 3];
    for a in 0..3 {
        let t = frac[a] - 0.5;
        if t < 0.0 {
            base[a] -= 1;
            u[a] = t + 1.0;
        } else {
            u[a] = t;
        }
    }
    (
        base,
        [
            crate::math::linear_weights(u[0]),
            crate::math::linear_weights(u[1]),
            crate::math::linear_weights(u[2]),
        ],
    )
}

/// Gathers the 3³ level-(l−1) values around the parent voxel of tile `tile` (level ≥ 1) into
/// `out` (index `neighbor_slot(d)`), through the parent tile's neighbour table; voxels of
/// absent tiles come from the coarser field.
pub(crate) fn gather_parent_stencil<T: Value>(
    topo: &Topology,
    data: &[Vec<Block<T>>],
    background: T,
    tile: TileId,
    kind: Interp,
    out: &mut [T; 27],
) {
    let l = &topo.levels[tile.level as usize];
    let pt = l.parent[tile.index as usize];
    let pv = crate::math::voxel_local(l.parent_voxel[tile.index as usize] as usize);
    let up = &topo.levels[tile.level as usize - 1];
    let pnb = &up.neighbors[pt as usize];
    let cdata = &data[tile.level as usize - 1];
    let mut acc: Option<Accessor<'_, T>> = None;
    for (slot, o) in out.iter_mut().enumerate() {
        let q = pv + super::slot_offset(slot);
        let tq = floor_div3(q, TILE);
        let n = pnb[neighbor_slot(tq)];
        let lq = q - tq * TILE;
        *o = if n != NONE {
            cdata[n as usize][voxel_index(lq.x, lq.y, lq.z)]
        } else {
            let a = acc.get_or_insert_with(|| Accessor::from_parts(topo, data, background));
            let g = up.coords[pt as usize] * TILE + q;
            a.value_at(tile.level - 1, g, kind)
        };
    }
}

/// Builds the haloed tile of `tile`: the tile's own values, same-level neighbours' values
/// (LOD values where those are refined), and for absent neighbours the prolongation of the
/// coarser field by `kind` (the background at level 0).
pub fn build_halo<T: Value>(
    topo: &Topology,
    ch: &Channel<T>,
    tile: TileId,
    kind: Interp,
    out: &mut Halo<T>,
) -> Result<(), TreeError> {
    let level = topo.level(tile.level)?;
    if tile.index as usize >= level.len() {
        return Err(TreeError::TileOutOfRange {
            tile,
            tiles: level.len(),
        });
    }
    let data = &ch.levels[tile.level as usize];
    let nb = &level.neighbors[tile.index as usize];
    let mut ghosts = 0u64; // one bit per halo row with a missing neighbour
    for hz in 0..HALO {
        let (sz, lz) = split(hz);
        for hy in 0..HALO {
            let (sy, ly) = split(hy);
            let row = (hz * HALO + hy) * HALO;
            let slot = sz * 9 + sy * 3;
            let lrow = (lz * 5 + ly) * 5;
            let (a, b, c) = (nb[slot], nb[slot + 1], nb[slot + 2]);
            if b != NONE {
                out.values[row + 1..row + 6].copy_from_slice(&data[b as usize][lrow..lrow + 5]);
            }
            if a != NONE {
                out.values[row] = data[a as usize][lrow + 4];
            }
            if c != NONE {
                out.values[row + 6] = data[c as usize][lrow];
            }
            if a == NONE || b == NONE || c == NONE {
                ghosts |= 1 << (hz * HALO + hy);
            }
        }
    }
    if ghosts != 0 {
        fill_ghosts(topo, ch, tile, kind, nb, ghosts, out);
    }
    Ok(())
}

#[cold]
fn fill_ghosts<T: Value>(
    topo: &Topology,
    ch: &Channel<T>,
    tile: TileId,
    kind: Interp,
    nb: &[u32; 27],
    ghosts: u64,
    out: &mut Halo<T>,
) {
    let bg = ch.spec.background;
    let mut coarse = [bg; 27];
    if tile.level > 0 {
        gather_parent_stencil(topo, &ch.levels, bg, tile, kind, &mut coarse);
    }
    for hz in 0..HALO {
        for hy in 0..HALO {
            if ghosts >> (hz * HALO + hy) & 1 == 0 {
                continue;
            }
            let (sz, _) = split(hz);
            let (sy, _) = split(hy);
            for hx in 0..HALO {
                let (sx, _) = split(hx);
                if nb[sz * 9 + sy * 3 + sx] != NONE {
                    continue;
                }
                let v = if tile.level == 0 {
                    bg
                } else {
                    // Halo local h ∈ −1..=5 lies in coarse voxel P + e, e = floor(h / 5).
                    let h = I64Vec3::new(hx as i64 - 1, hy as i64 - 1, hz as i64 - 1);
                    let e = floor_div3(h, TILE);
                    prolong_stencil(kind, h - e * TILE, |d| coarse[neighbor_slot(e + d)])
                };
                out.values[(hz * HALO + hy) * HALO + hx] = v;
            }
        }
    }
}
