//! The continuous velocity interpolant of a staggered (MAC) face field on the adaptive tree.
//!
//! The level-l face field: a face's stored value where a level-l tile holds it (leaf faces,
//! faces at a jump stored on the fine side, level-of-detail means where the region is finer);
//! elsewhere the trilinear interpolation of the level-(l−1) face field at the face centre (the
//! face lattices of consecutive levels nest, because 5 is odd); zero outside the level-0 tiles.
//! A sample at p is the trilinear interpolant of the level-S field, S the leaf level at p, or
//! one finer when a 26-neighbour of the leaf voxel is refined. Interpolating a coarse
//! trilinear field at nested fine nodes and interpolating those again gives the coarse
//! function back, so every level ≥ S agrees where S is chosen: the result is one global C⁰
//! function, continuous across resolution jumps and exact for linear fields whose faces hold
//! exact values (restriction by the mean of 25 fine faces is exact for them).

use super::reblock::{floor_i64, Locator};
use super::ParticleError;
use crate::math::{
    div_by, exact_inverse, floor_div, floor_div3, floor_div3_pow5, prolongation_weights, DVec3,
    I64Vec3, Interp, TILE,
};
use crate::tree::face::{face_index, face_local, FaceBlock, FaceChannel, AXIS_FACES};
use crate::tree::{TileId, Topology, MAX_LEVELS, NONE};

/// A face channel prepared for sampling: checked against its topology, with the per-voxel
/// "a neighbour is refined" masks that choose the sampling level. Shared by all threads;
/// each thread takes its own [`FaceSampler`].
pub struct FaceField<'a> {
    pub(crate) topo: &'a Topology,
    pub(crate) faces: &'a FaceChannel,
    near_finer: Vec<Vec<u128>>,
}

/// Checks that `faces` has one block per tile of `topo` at every level.
pub(crate) fn check_faces(topo: &Topology, faces: &FaceChannel) -> Result<(), ParticleError> {
    match faces.mismatch(topo) {
        Some((level, expected, found)) => Err(ParticleError::FaceChannelMismatch {
            channel: faces.name().to_string(),
            level,
            expected,
            found,
        }),
        None => Ok(()),
    }
}

impl<'a> FaceField<'a> {
    pub fn new(topo: &'a Topology, faces: &'a FaceChannel) -> Result<Self, ParticleError> {
        check_faces(topo, faces)?;
        let near_finer = (0..topo.num_levels())
            .map(|l| {
                topo.level_tiles(l)
                    .map(|id| topo.near_finer(id).unwrap_or(0))
                    .collect()
            })
            .collect();
        Ok(Self {
            topo,
            faces,
            near_finer,
        })
    }

    pub fn topology(&self) -> &'a Topology {
        self.topo
    }

    /// A sampler with its own lookup caches (one per thread).
    pub fn sampler(&self) -> FaceSampler<'_> {
        FaceSampler {
            field: self,
            loc: Locator::new(self.topo),
            tiles: [[(I64Vec3::MAX, NONE); 8]; MAX_LEVELS],
        }
    }

    /// The level at which points in leaf voxel `voxel` of `id` are sampled.
    #[inline]
    pub(crate) fn sample_level(&self, id: TileId, voxel: u8) -> u8 {
        let finer = self.near_finer[id.level as usize][id.index as usize] >> voxel & 1 == 1;
        if finer && id.level + 1 < self.topo.num_levels() {
            id.level + 1
        } else {
            id.level
        }
    }
}

/// Per-thread sampler of a [`FaceField`]: leaf location and tile lookups are cached (a
/// direct-mapped cache of 8 tiles per level keyed by the parity of the tile coordinate, so the
/// up to 2×2×2 tiles of one stencil never evict each other).
pub struct FaceSampler<'a> {
    field: &'a FaceField<'a>,
    loc: Locator<'a>,
    tiles: [[(I64Vec3, u32); 8]; MAX_LEVELS],
}

/// The coarser faces around one parent voxel (see [`FaceSampler::face_value_memo`]), for one
/// field: level-`level` faces of component `axis` at `centre + (i − 1, j − 1, k − 1)`,
/// slot `k·9 + j·3 + i`, computed on first use.
pub(crate) struct CoarseFaces {
    level: u8,
    axis: usize,
    centre: I64Vec3,
    vals: [f64; 27],
    filled: u32,
}

impl CoarseFaces {
    pub(crate) const EMPTY: Self = Self {
        level: 0,
        axis: 0,
        centre: I64Vec3::MAX,
        vals: [0.0; 27],
        filled: 0,
    };

    #[inline]
    fn get(
        &mut self,
        s: &mut FaceSampler<'_>,
        level: u8,
        axis: usize,
        centre: I64Vec3,
        slot: usize,
    ) -> f64 {
        if (self.level, self.axis, self.centre) != (level, axis, centre) {
            *self = Self {
                level,
                axis,
                centre,
                ..Self::EMPTY
            };
        }
        if self.filled >> slot & 1 == 0 {
            self.vals[slot] = s.face_value(level, axis, centre + crate::tree::slot_offset(slot));
            self.filled |= 1 << slot;
        }
        self.vals[slot]
    }
}

/// The lower corner of the 8 faces of component `axis` around `x` (level-voxel units; faces
/// of axis `axis` sit at integer coordinates along it and at half voxels across it) and the
/// fractions of `x` between them: the one staggered lattice both samplers read.
#[inline(always)]
fn face_cell(axis: usize, x: DVec3) -> (I64Vec3, DVec3) {
    let mut base = I64Vec3::ZERO;
    let mut t = DVec3::ZERO;
    for d in 0..3 {
        let y = if d == axis { x[d] } else { x[d] - 0.5 };
        let f = floor_i64(y);
        base[d] = f;
        t[d] = y - f as f64;
    }
    (base, t)
}

/// The weights of the coarser faces (slots −1..=1 around the parent voxel per dimension)
/// in the level-l face at tile-local `local` of component `axis`: linear along the axis (the
/// fine face lies between two coarse faces, or on one), the linear prolongation across.
#[inline(always)]
fn coarse_weights(axis: usize, local: I64Vec3) -> [[f64; 3]; 3] {
    std::array::from_fn(|d| dim_weights(d == axis, local[d] as usize))
}

/// One dimension of [`coarse_weights`] at tile-local `s` (0..5), `along` the face's axis or
/// across it.
#[inline(always)]
fn dim_weights(along: bool, s: usize) -> [f64; 3] {
    if along {
        let t = s as f64 / 5.0;
        [0.0, 1.0 - t, t]
    } else {
        let m = prolongation_weights(Interp::Linear, s);
        [m[0] as f64, m[1] as f64, m[2] as f64]
    }
}

/// `Σ w_z·w_y·w_x·coarse(slot)` over the non-zero weights, slot `k·9 + j·3 + i`, z outermost:
/// the one place the sum is written, so every path that interpolates gives the same bits.
#[inline(always)]
fn interpolate_coarse(w: &[[f64; 3]; 3], mut coarse: impl FnMut(usize) -> f64) -> f64 {
    let mut acc = 0.0;
    for (k, &wz) in w[2].iter().enumerate() {
        if wz == 0.0 {
            continue;
        }
        for (j, &wy) in w[1].iter().enumerate() {
            if wy == 0.0 {
                continue;
            }
            for (i, &wx) in w[0].iter().enumerate() {
                if wx == 0.0 {
                    continue;
                }
                acc += wx * wy * wz * coarse(k * 9 + j * 3 + i);
            }
        }
    }
    acc
}

/// One missing level-`level` tile `tc` as [`TileCache::fill`] reads its faces of component
/// `axis`: the tile below it along the axis (whose upper faces are its faces at local 0),
/// whether it (and the tile below) lie outside the level-0 tiles, where the faces are zero,
/// the weights of the coarser faces per dimension and local coordinate ([`dim_weights`]), and
/// the memo of the coarser faces its faces interpolate (as [`CoarseFaces`], without its key).
struct MissingFaces {
    level: u8,
    axis: usize,
    tc: I64Vec3,
    below: Option<u32>,
    zero_here: bool,
    zero_below: bool,
    weights: [[[f64; 3]; 5]; 3],
    vals: [f64; 27],
    filled: u32,
}

impl FaceSampler<'_> {
    #[inline]
    fn tile(&mut self, level: u8, tc: I64Vec3) -> Option<u32> {
        let slot = ((tc.x & 1) | (tc.y & 1) << 1 | (tc.z & 1) << 2) as usize;
        let c = &mut self.tiles[level as usize][slot];
        if c.0 != tc {
            *c = (
                tc,
                self.field
                    .topo
                    .find_tile(level, tc)
                    .map_or(NONE, |t| t.index),
            );
        }
        (c.1 != NONE).then_some(c.1)
    }

    /// The level-`level` face field (see the module docs) at the lower face along `axis` of
    /// voxel `g`.
    pub fn face_value(&mut self, level: u8, axis: usize, g: I64Vec3) -> f64 {
        self.face_value_memo(level, axis, g, None)
    }

    /// [`Self::face_value`], with the coarser faces an interpolated face reads kept in `memo`:
    /// the faces of one missing tile all interpolate from the at most 3×3×3 coarser faces
    /// around the tile's parent voxel (the tile's coordinate), 4 to 8 of them per face; a
    /// remembered value is the one the call would return, summed in the same order, so the
    /// result has the same bits.
    pub(crate) fn face_value_memo(
        &mut self,
        level: u8,
        axis: usize,
        g: I64Vec3,
        mut memo: Option<&mut CoarseFaces>,
    ) -> f64 {
        if level >= self.field.topo.num_levels() {
            return 0.0;
        }
        let tc = floor_div3(g, TILE);
        let local = g - tc * TILE;
        let blocks = self.field.faces.level(level);
        if let Some(t) = self.tile(level, tc) {
            return blocks[t as usize][face_index(axis, local.x, local.y, local.z)] as f64;
        }
        if local[axis] == 0 {
            let mut below = tc;
            below[axis] -= 1;
            if let Some(t) = self.tile(level, below) {
                let mut c = local;
                c[axis] = 5;
                return blocks[t as usize][face_index(axis, c.x, c.y, c.z)] as f64;
            }
        }
        if level == 0 {
            return 0.0;
        }
        // Outside the level-0 tiles on both sides: the background, without descending the
        // 8^level prolongation stencils that would all end there. The level-0 tile of a
        // level-l voxel is its coordinate divided by 5^(l+1) (nested floors are one floor):
        // divisions by constants, where dividing by 5^l and then by 5 took six divisions by
        // a run-time value per face at a resolution jump.
        let k = level as u32 + 1;
        let mut below = g;
        below[axis] -= 1;
        if self.tile(0, floor_div3_pow5(g, k)).is_none()
            && self.tile(0, floor_div3_pow5(below, k)).is_none()
        {
            return 0.0;
        }
        // Trilinear interpolation of the coarser face lattice at this face's centre.
        let w = coarse_weights(axis, local);
        interpolate_coarse(&w, |slot| match memo.as_deref_mut() {
            Some(m) => m.get(self, level - 1, axis, tc, slot),
            None => self.face_value(level - 1, axis, tc + crate::tree::slot_offset(slot)),
        })
    }

    /// What [`Self::face_value_memo`] needs to know of missing level-`level` tile `tc` to give
    /// its faces of component `axis`, found once for all of them (see [`MissingFaces`]).
    fn missing_faces(&mut self, level: u8, axis: usize, tc: I64Vec3) -> MissingFaces {
        debug_assert!(self.tile(level, tc).is_none());
        let mut below = tc;
        below[axis] -= 1;
        let below_tile = self.tile(level, below);
        // A tile lies in one level-0 tile (its coordinate divided by 5^level), and so does
        // the one below it.
        let (zero_here, zero_below) = if level == 0 {
            (true, true)
        } else {
            let k = level as u32;
            (
                self.tile(0, floor_div3_pow5(tc, k)).is_none(),
                self.tile(0, floor_div3_pow5(below, k)).is_none(),
            )
        };
        MissingFaces {
            level,
            axis,
            tc,
            below: below_tile,
            zero_here,
            zero_below,
            weights: std::array::from_fn(|d| std::array::from_fn(|s| dim_weights(d == axis, s))),
            vals: [0.0; 27],
            filled: 0,
        }
    }

    /// [`Self::face_value_memo`] of the face at `local` (each component in 0..5) in the
    /// missing tile `m` describes: the same branches in the same order, without the per-face
    /// tile lookups and divisions, so the same bits.
    #[inline]
    fn missing_face(&mut self, m: &mut MissingFaces, local: I64Vec3) -> f64 {
        let axis = m.axis;
        if local[axis] == 0 {
            if let Some(t) = m.below {
                let mut c = local;
                c[axis] = 5;
                let blocks = self.field.faces.level(m.level);
                return blocks[t as usize][face_index(axis, c.x, c.y, c.z)] as f64;
            }
        }
        // Level 0 has no coarser field; elsewhere the background outside the level-0 tiles
        // (on both sides of the face: the lower side is the tile below only at local 0).
        if m.zero_here && (local[axis] != 0 || m.zero_below) {
            return 0.0;
        }
        let w = [
            m.weights[0][local.x as usize],
            m.weights[1][local.y as usize],
            m.weights[2][local.z as usize],
        ];
        let (level, tc) = (m.level - 1, m.tc);
        let (vals, filled) = (&mut m.vals, &mut m.filled);
        interpolate_coarse(&w, |slot| {
            if *filled >> slot & 1 == 0 {
                vals[slot] = self.face_value(level, axis, tc + crate::tree::slot_offset(slot));
                *filled |= 1 << slot;
            }
            vals[slot]
        })
    }

    /// [`Self::face_value`] at every face of a level-`level` tile at coordinate `tc` (whether
    /// or not this field's topology has it), in [`FaceBlock`] order, rounded to f32: a
    /// resampled tile's block. Per axis the faces lie in two tiles (the upper faces along the
    /// axis are the next tile's lowest), each looked up once, and the faces of a missing one
    /// read the coarser faces through one memo ([`MissingFaces`]): the same branches and sums
    /// as `face_value`, so the same bits.
    pub fn tile_faces(&mut self, level: u8, tc: I64Vec3, out: &mut FaceBlock) {
        if level >= self.field.topo.num_levels() {
            out.fill(0.0);
            return;
        }
        for axis in 0..3 {
            let mut up = tc;
            up[axis] += 1;
            let tiles = [self.tile(level, tc), self.tile(level, up)];
            let mut missing: [Option<MissingFaces>; 2] = [None, None];
            let (lo, hi) = (axis * AXIS_FACES, (axis + 1) * AXIS_FACES);
            for (f, o) in out[lo..hi].iter_mut().enumerate() {
                let (_, mut c) = face_local(lo + f);
                let k = (c[axis] == TILE) as usize;
                c[axis] -= k as i64 * TILE;
                *o = match tiles[k] {
                    Some(t) => {
                        self.field.faces.level(level)[t as usize][face_index(axis, c.x, c.y, c.z)]
                    }
                    None => {
                        let t = [tc, up][k];
                        let m =
                            missing[k].get_or_insert_with(|| self.missing_faces(level, axis, t));
                        self.missing_face(m, c) as f32
                    }
                };
            }
        }
    }

    /// Trilinear interpolation of component `axis` of the level-`s` field at `x` (position in
    /// level-`s` voxel units from the origin); with `grad`, also its gradient in those units.
    #[inline]
    fn component(&mut self, s: u8, axis: usize, x: DVec3, grad: Option<&mut DVec3>) -> f64 {
        let (base, t) = face_cell(axis, x);
        // Fast path: all 8 faces in one existing tile (about 2 stencils in 3), read directly.
        let tc = floor_div3(base, TILE);
        let local = base - tc * TILE;
        let mut vals = [0.0f64; 8];
        let across = (0..3).all(|d| d == axis || local[d] < 4);
        match self.tile(s, tc).filter(|_| across) {
            Some(t) => {
                let blk = &self.field.faces.level(s)[t as usize];
                for (n, v) in vals.iter_mut().enumerate() {
                    let c = local + I64Vec3::new(n as i64 & 1, (n as i64 >> 1) & 1, n as i64 >> 2);
                    *v = blk[face_index(axis, c.x, c.y, c.z)] as f64;
                }
            }
            None => {
                // The stencil straddles tiles: each corner from the (cached) tile that holds
                // it, as `face_value` would find it, without its divisions; only corners with
                // no tile at this level take the general path.
                let field = self.field;
                let blocks = field.faces.level(s);
                for (n, v) in vals.iter_mut().enumerate() {
                    let o = I64Vec3::new(n as i64 & 1, (n as i64 >> 1) & 1, n as i64 >> 2);
                    let mut c = local + o;
                    let mut t = tc;
                    for d in 0..3 {
                        if c[d] == TILE {
                            c[d] = 0;
                            t[d] += 1;
                        }
                    }
                    *v = match self.tile(s, t) {
                        Some(i) => blocks[i as usize][face_index(axis, c.x, c.y, c.z)] as f64,
                        None => self.face_value(s, axis, base + o),
                    };
                }
            }
        }
        blend(t, &vals, grad)
    }

    fn eval(&mut self, s: u8, p: DVec3, grad: Option<&mut [DVec3; 3]>) -> DVec3 {
        let spec = self.field.topo.spec();
        let h = spec.voxel_size(s);
        let x = (p - spec.origin) / h;
        match grad {
            None => DVec3::new(
                self.component(s, 0, x, None),
                self.component(s, 1, x, None),
                self.component(s, 2, x, None),
            ),
            Some(g) => {
                let mut u = DVec3::ZERO;
                for (a, ga) in g.iter_mut().enumerate() {
                    u[a] = self.component(s, a, x, Some(ga));
                    *ga /= h;
                }
                u
            }
        }
    }

    /// The sampling level at `p` in leaf voxel `voxel` of `id`: one finer than the leaf only
    /// if a finer tile lies in the stencil; otherwise every finer value would be interpolated
    /// from the leaf level and give the same sample at a higher cost.
    #[inline]
    fn level_at(&mut self, id: TileId, voxel: u8, p: DVec3) -> u8 {
        let s = self.field.sample_level(id, voxel);
        if s == id.level {
            return s;
        }
        let spec = self.field.topo.spec();
        let x = ((p - spec.origin) / spec.voxel_size(s)).floor();
        let f = I64Vec3::new(x.x as i64, x.y as i64, x.z as i64);
        let (lo, hi) = (
            floor_div3(f - I64Vec3::ONE, TILE),
            floor_div3(f + I64Vec3::ONE, TILE),
        );
        for z in lo.z..=hi.z {
            for y in lo.y..=hi.y {
                for x in lo.x..=hi.x {
                    if self.tile(s, I64Vec3::new(x, y, z)).is_some() {
                        return s;
                    }
                }
            }
        }
        id.level
    }

    /// The velocity at `p` (zero outside the level-0 tiles or for non-finite points).
    pub fn sample(&mut self, p: DVec3) -> DVec3 {
        match self.loc.locate(p) {
            Some((id, v)) => {
                let s = self.level_at(id, v, p);
                self.eval(s, p, None)
            }
            None => DVec3::ZERO,
        }
    }

    /// The velocity at `p` and the gradient of each component (`grad[a]` = ∇u_a), as used by
    /// APIC's affine columns.
    pub fn sample_with_gradient(&mut self, p: DVec3) -> (DVec3, [DVec3; 3]) {
        let mut g = [DVec3::ZERO; 3];
        match self.loc.locate(p) {
            Some((id, v)) => {
                let s = self.level_at(id, v, p);
                (self.eval(s, p, Some(&mut g)), g)
            }
            None => (DVec3::ZERO, g),
        }
    }

    /// [`FaceSampler::sample`] for a point known to lie in leaf voxel `voxel` of `id`.
    #[inline]
    pub(crate) fn sample_in(
        &mut self,
        id: TileId,
        voxel: u8,
        p: DVec3,
        grad: Option<&mut [DVec3; 3]>,
    ) -> DVec3 {
        let s = self.level_at(id, voxel, p);
        self.eval(s, p, grad)
    }
}

/// The trilinear blend of a stencil's 8 values (`vals[i + 2j + 4k]`) at fractions `t`, and
/// with `grad` its gradient in voxel units. The one place the blend is written, so the cached
/// and the uncached samplers give the same bits.
#[inline(always)]
fn blend(t: DVec3, vals: &[f64; 8], grad: Option<&mut DVec3>) -> f64 {
    let mut val = 0.0;
    let mut g = DVec3::ZERO;
    let want = grad.is_some();
    for k in 0..2 {
        let (wz, dz) = if k == 0 {
            (1.0 - t.z, -1.0)
        } else {
            (t.z, 1.0)
        };
        for j in 0..2 {
            let (wy, dy) = if j == 0 {
                (1.0 - t.y, -1.0)
            } else {
                (t.y, 1.0)
            };
            for i in 0..2 {
                let (wx, dx) = if i == 0 {
                    (1.0 - t.x, -1.0)
                } else {
                    (t.x, 1.0)
                };
                let v = vals[k * 4 + j * 2 + i];
                val += wx * wy * wz * v;
                if want {
                    g += DVec3::new(dx * wy * wz, wx * dy * wz, wx * wy * dz) * v;
                }
            }
        }
    }
    if let Some(out) = grad {
        *out = g;
    }
    val
}

/// The same-level tile holding tile-relative lattice point `c` (a tile's neighbour list
/// `nb`, `c` within one tile of it) and `c` local to that tile; `None` where that tile is
/// missing.
#[inline(always)]
fn neighbour_local(nb: &[u32; 27], c: I64Vec3) -> Option<(usize, I64Vec3)> {
    let d = floor_div3(c, TILE);
    let m = nb[crate::tree::neighbor_slot(d)];
    (m != NONE).then(|| (m as usize, c - d * TILE))
}

/// Most fields one [`TileCache`] holds (G2P's new, old and PIC-weight fields).
pub(crate) const CACHE_FIELDS: usize = 3;

/// A dense copy of the level-`l` face fields around one level-`l` tile, `r` voxels past each
/// side, so the particles of the tile sample them without tile lookups, coarse fallbacks or
/// point location: the particles are blocked by leaf tile, and most of their samples (the
/// RK2 midpoints and several substeps of the advection, every G2P sample) stay near it.
///
/// A cached sample is bit-for-bit the sample of [`FaceSampler`]: the values are the ones its
/// stencils read ([`FaceSampler::face_value`], the same-level tiles' slots; slot 5 of a tile
/// is read from the next tile's slot 0, equal where the mirrors are in sync, as after
/// [`FaceChannel::restrict`], and as the uncached sampler's two stencil paths already assume),
/// and the blend is the same code ([`blend`]). Points whose sampling level would differ, or
/// whose stencil leaves the box, are answered by `false` (the caller asks the sampler).
pub(crate) struct TileCache {
    level: u8,
    /// Lattice points per dimension (`6 + 2r`).
    n: i64,
    /// Global level-`level` lattice coordinate of the box's first point.
    lo: I64Vec3,
    nf: usize,
    /// `[field][axis][z][y][x]`, `n³` per field and axis (f64: a coarse fallback is an
    /// interpolated value, which the sampler does not round to f32).
    vals: Vec<f64>,
    /// Per voxel of the box (`n − 1` per dimension): a point in it samples this level, located
    /// in it or (rounding) in any of its 26 neighbours (see [`TileCache::sample`]); at a jump
    /// this includes the coarse side's voxels sampled on this level's lattice.
    ok: Vec<bool>,
    /// Per voxel of the box: bit 1, a point located in it samples this level if bit 2 of its
    /// own voxel holds (a tile of this level lies in the point's stencil).
    raw: Vec<u8>,
    /// Scratch of the erosion that turns `raw` into `ok` (kept between fills).
    erosion: [Vec<u8>; 2],
    /// Whether every voxel inside the box's outer layer is `ok`: then every point the cache
    /// accepts is a blend of the box's values alone ([`TileCache::speed_bound`]).
    all_ok: bool,
    origin: DVec3,
    h: f64,
    /// [`exact_inverse`] of `h`.
    inv_h: Option<f64>,
}

impl TileCache {
    pub(crate) fn new() -> Self {
        Self {
            level: 0,
            n: 0,
            lo: I64Vec3::ZERO,
            nf: 0,
            vals: Vec::new(),
            ok: Vec::new(),
            raw: Vec::new(),
            erosion: [Vec::new(), Vec::new()],
            all_ok: false,
            origin: DVec3::ZERO,
            h: 1.0,
            inv_h: Some(1.0),
        }
    }

    /// Fills the cache for tile `id` with the fields of the given samplers (all on the same
    /// topology; field f is the f-th `Some`), `r` voxels (1 to 4: the box stays within the 27
    /// tiles around) around the tile.
    pub(crate) fn fill(
        &mut self,
        samplers: [Option<&mut FaceSampler<'_>>; CACHE_FIELDS],
        id: TileId,
        r: i64,
    ) {
        debug_assert!((1..=4).contains(&r));
        let mut samplers = samplers.into_iter().flatten();
        let Some(first) = samplers.next() else {
            self.nf = 0;
            self.n = 0;
            self.all_ok = false;
            return;
        };
        let topo = first.field.topo;
        let level = &topo.levels[id.level as usize];
        let t = id.index as usize;
        let spec = topo.spec();
        let n = 6 + 2 * r;
        let tile_origin = level.coords[t] * TILE;
        self.level = id.level;
        self.n = n;
        self.lo = tile_origin - I64Vec3::splat(r);
        let mut list: [Option<&mut FaceSampler<'_>>; CACHE_FIELDS] = [Some(first), None, None];
        for (slot, s) in list.iter_mut().skip(1).zip(samplers) {
            *slot = Some(s);
        }
        self.nf = list.iter().filter(|s| s.is_some()).count();
        self.h = spec.voxel_size(id.level);
        self.inv_h = exact_inverse(self.h);
        self.origin = spec.origin;
        let n3 = (n * n * n) as usize;
        self.vals.resize(self.nf * 3 * n3, 0.0);
        let nb = &level.neighbors[t];
        // Row by row, in runs of one same-level tile each (tile-relative x in −r..=−1, 0..=4
        // and 5..=5 + r), copied from its block or, where that tile is missing, interpolated.
        let runs: [(i64, i64, i64); 3] = [(-1, -r, -1), (0, 0, 4), (1, 5, 5 + r)];
        for (f, s) in list.iter_mut().flatten().enumerate() {
            let blocks = s.field.faces.level(id.level);
            for axis in 0..3 {
                // Per missing neighbour tile, of this field and axis, what its faces need
                // (found on the first face read).
                let mut missing: [Option<MissingFaces>; 27] = std::array::from_fn(|_| None);
                let out = &mut self.vals[(f * 3 + axis) * n3..(f * 3 + axis + 1) * n3];
                for z in 0..n {
                    let cz = z - r;
                    let dz = floor_div(cz, TILE);
                    for y in 0..n {
                        let cy = y - r;
                        let dy = floor_div(cy, TILE);
                        let row = &mut out[((z * n + y) * n) as usize..][..n as usize];
                        for &(dx, x0, x1) in &runs {
                            let m = nb[crate::tree::neighbor_slot(I64Vec3::new(dx, dy, dz))];
                            let cells = &mut row[(x0 + r) as usize..=(x1 + r) as usize];
                            if m != NONE {
                                let blk = &blocks[m as usize];
                                let (ly, lz) = (cy - dy * TILE, cz - dz * TILE);
                                for (o, cx) in cells.iter_mut().zip(x0..) {
                                    *o = blk[face_index(axis, cx - dx * TILE, ly, lz)] as f64;
                                }
                            } else {
                                let d = I64Vec3::new(dx, dy, dz);
                                let m = missing[crate::tree::neighbor_slot(d)].get_or_insert_with(
                                    || s.missing_faces(id.level, axis, level.coords[t] + d),
                                );
                                let (ly, lz) = (cy - dy * TILE, cz - dz * TILE);
                                for (o, cx) in cells.iter_mut().zip(x0..) {
                                    // Interpolated coarse values are not f32: keep all their
                                    // bits.
                                    *o = s.missing_face(m, I64Vec3::new(cx - dx * TILE, ly, lz));
                                }
                            }
                        }
                    }
                }
            }
        }
        // Per voxel of the box, whether a point located in it is sampled at this level: a leaf
        // of a same-level tile with no finer neighbour, or a voxel of a missing same-level
        // tile whose covering coarser leaf looks one level finer (its near-finer bit): at a
        // resolution jump the coarse side is sampled on this level's lattice, whose missing
        // values the box holds already (the sampler's interpolated ones). Such a point samples
        // this level only if a tile of this level holds a voxel of its stencil
        // (`FaceSampler::level_at`): the second bit.
        let mut finer_side = [false; 27];
        if id.level > 0 {
            let coarse = &topo.levels[id.level as usize - 1];
            for (slot, f) in finer_side.iter_mut().enumerate() {
                if nb[slot] != NONE {
                    continue;
                }
                // A tile's coordinate is its parent voxel's.
                let g = level.coords[t] + crate::tree::slot_offset(slot);
                let tc = floor_div3(g, TILE);
                if let Some(p) = topo.find_tile(id.level - 1, tc) {
                    let c = g - tc * TILE;
                    let v = crate::math::voxel_index(c.x, c.y, c.z);
                    let p = p.index as usize;
                    *f = coarse.child_mask[p] >> v & 1 == 0 && coarse.near_finer[p] >> v & 1 == 1;
                }
            }
        }
        let near_tile = |c: I64Vec3| {
            let (lo, hi) = (
                floor_div3(c - I64Vec3::ONE, TILE),
                floor_div3(c + I64Vec3::ONE, TILE),
            );
            (lo.z..=hi.z).any(|z| {
                (lo.y..=hi.y).any(|y| {
                    (lo.x..=hi.x).any(|x| {
                        let d = I64Vec3::new(x, y, z);
                        d.abs().max_element() <= 1 && nb[crate::tree::neighbor_slot(d)] != NONE
                    })
                })
            })
        };
        const HERE: u8 = 1;
        const STENCIL: u8 = 2;
        let nv = n - 1;
        self.raw.clear();
        for z in 0..nv {
            for y in 0..nv {
                for x in 0..nv {
                    let c = I64Vec3::new(x, y, z) - I64Vec3::splat(r);
                    let bits = match neighbour_local(nb, c) {
                        Some((m, lc)) => {
                            let v = crate::math::voxel_index(lc.x, lc.y, lc.z);
                            let leaf = (level.child_mask[m] | level.near_finer[m]) >> v & 1 == 0;
                            STENCIL | if leaf { HERE } else { 0 }
                        }
                        None => {
                            let here = finer_side[crate::tree::neighbor_slot(floor_div3(c, TILE))];
                            if here && near_tile(c) {
                                HERE | STENCIL
                            } else if here {
                                HERE
                            } else {
                                0
                            }
                        }
                    };
                    self.raw.push(bits);
                }
            }
        }
        // A point is located in its voxel or, rounding, in a neighbour: all must sample here.
        // The 3×3×3 erosion of HERE, one axis at a time (x, then y, then z), then STENCIL.
        let nvu = nv as usize;
        let at = |x: usize, y: usize, z: usize| (z * nvu + y) * nvu + x;
        // The coordinate along the pass's axis comes from the loop counters: dividing the
        // flat index by the axis's stride took a division per voxel and pass, most of the
        // set-up's time.
        let mut er = std::mem::take(&mut self.erosion[0]);
        let mut prev = std::mem::take(&mut self.erosion[1]);
        er.clear();
        er.extend(self.raw.iter().map(|&b| b & HERE));
        for (axis, step) in [1, nvu, nvu * nvu].into_iter().enumerate() {
            std::mem::swap(&mut er, &mut prev);
            er.resize(prev.len(), 0);
            let mut i = 0;
            for z in 0..nvu {
                for y in 0..nvu {
                    for x in 0..nvu {
                        let k = [x, y, z][axis];
                        er[i] = if k == 0 || k + 1 == nvu {
                            0
                        } else {
                            prev[i - step] & prev[i] & prev[i + step]
                        };
                        i += 1;
                    }
                }
            }
        }
        self.ok.clear();
        self.ok.resize(nvu * nvu * nvu, false);
        let mut all_ok = true;
        for z in 1..nvu - 1 {
            for y in 1..nvu - 1 {
                for x in 1..nvu - 1 {
                    let i = at(x, y, z);
                    self.ok[i] = self.raw[i] & STENCIL != 0 && er[i] != 0;
                    all_ok &= self.ok[i];
                }
            }
        }
        self.all_ok = all_ok;
        self.erosion = [er, prev];
    }

    /// A bound on the speed of the first field at every point inside the box's outer layer,
    /// in the form of [`super::transfer::max_face_speed`] (the length of the per-axis largest
    /// magnitudes), if every such point is sampled from the box: each sample is then a convex
    /// blend of box values ([`blend`]'s trilinear weights). `None` where some voxel there
    /// samples another level or the sampler (a resolution jump inside the box), or a value is
    /// not finite.
    pub(crate) fn speed_bound(&self) -> Option<f64> {
        if self.nf == 0 || !self.all_ok {
            return None;
        }
        let n3 = (self.n * self.n * self.n) as usize;
        let mut m = [0.0f64; 3];
        for (axis, ma) in m.iter_mut().enumerate() {
            *ma = self.vals[axis * n3..(axis + 1) * n3]
                .iter()
                .fold(0.0, |a, &v| a.max(v.abs()));
        }
        // `max` skips NaN; the advection has checked the faces (`max_face_speed`), and an
        // infinite bound is no bound.
        Some(DVec3::from_array(m).length()).filter(|b| b.is_finite())
    }

    /// The voxel size of the cached tile's level.
    pub(crate) fn voxel_size(&self) -> f64 {
        self.h
    }

    /// Position `p` in the level's voxel units, as [`FaceSampler`] computes it.
    #[inline(always)]
    fn units(&self, p: DVec3) -> DVec3 {
        div_by(p - self.origin, self.h, self.inv_h)
    }

    /// The box voxel of `x` if it lies one voxel inside the box (so every stencil of a point
    /// in it fits), else `None` (also for non-finite `x`).
    #[inline(always)]
    fn inner_voxel(&self, x: DVec3) -> Option<I64Vec3> {
        let lo = self.lo.as_dvec3() + DVec3::ONE;
        let hi = lo + DVec3::splat((self.n - 4) as f64 + 1.0);
        // Comparisons fail for NaN, so only finite points pass.
        if x.x >= lo.x && x.y >= lo.y && x.z >= lo.z && x.x < hi.x && x.y < hi.y && x.z < hi.z {
            Some(I64Vec3::new(floor_i64(x.x), floor_i64(x.y), floor_i64(x.z)) - self.lo)
        } else {
            None
        }
    }

    /// The cached fields at level-unit position `x` into `out[..nf]`.
    #[inline(always)]
    fn blend_all(&self, x: DVec3, out: &mut [DVec3; CACHE_FIELDS]) {
        let n = self.n;
        let n3 = (n * n * n) as usize;
        for axis in 0..3 {
            let (base, t) = face_cell(axis, x);
            let b = base - self.lo;
            let i0 = ((b.z * n + b.y) * n + b.x) as usize;
            let (sy, sz) = (n as usize, (n * n) as usize);
            for (f, o) in out.iter_mut().enumerate().take(self.nf) {
                let blk = &self.vals[(f * 3 + axis) * n3..(f * 3 + axis + 1) * n3];
                let vals = [
                    blk[i0],
                    blk[i0 + 1],
                    blk[i0 + sy],
                    blk[i0 + sy + 1],
                    blk[i0 + sz],
                    blk[i0 + sz + 1],
                    blk[i0 + sz + sy],
                    blk[i0 + sz + sy + 1],
                ];
                o[axis] = blend(t, &vals, None);
            }
        }
    }

    /// [`FaceSampler::sample`] of every cached field at `p`, located by the cache: `Some`
    /// only where the point's voxel and its neighbours are this level's leaves sampled at this
    /// level (point location may round to a neighbouring voxel; it samples here too). The
    /// tests' reference for [`TileCache::sample_first`], which advection uses.
    #[cfg(test)]
    pub(crate) fn sample(&self, p: DVec3, out: &mut [DVec3; CACHE_FIELDS]) -> bool {
        let x = self.units(p);
        let Some(q) = self.inner_voxel(x) else {
            return false;
        };
        let nv = self.n - 1;
        if !self.ok[((q.z * nv + q.y) * nv + q.x) as usize] {
            return false;
        }
        self.blend_all(x, out);
        true
    }

    /// [`TileCache::sample`] of the first cached field only (advection's one field): the
    /// point's floors are taken once for the box test and the three stencils, and the blend
    /// reads one field. Same bits as [`TileCache::sample`] (the same floors, fractions and
    /// [`blend`]).
    #[inline]
    pub(crate) fn sample_first(&self, p: DVec3) -> Option<DVec3> {
        let x = self.units(p);
        let q = self.inner_voxel(x)?;
        let (n, nv) = (self.n, self.n - 1);
        if !self.ok[((q.z * nv + q.y) * nv + q.x) as usize] {
            return None;
        }
        // Box-relative lower corners and fractions: along an axis the faces sit at integer
        // coordinates (the voxel `q`), across it at half voxels.
        let along = q;
        let ta = x - (along + self.lo).as_dvec3();
        let xc = x - DVec3::splat(0.5);
        let fc = I64Vec3::new(floor_i64(xc.x), floor_i64(xc.y), floor_i64(xc.z));
        let tc = xc - fc.as_dvec3();
        let across = fc - self.lo;
        let n3 = (n * n * n) as usize;
        let (sy, sz) = (n as usize, (n * n) as usize);
        let mut u = DVec3::ZERO;
        for axis in 0..3 {
            let mut b = across;
            let mut t = tc;
            b[axis] = along[axis];
            t[axis] = ta[axis];
            let i0 = ((b.z * n + b.y) * n + b.x) as usize;
            let blk = &self.vals[axis * n3..(axis + 1) * n3];
            let c = &blk[i0..i0 + sz + sy + 2];
            let vals = [
                c[0],
                c[1],
                c[sy],
                c[sy + 1],
                c[sz],
                c[sz + 1],
                c[sz + sy],
                c[sz + sy + 1],
            ];
            u[axis] = blend(t, &vals, None);
        }
        Some(u)
    }

    /// [`FaceSampler::sample_in`] (no gradient) of every cached field at `p` in leaf voxel
    /// `voxel` of the cached tile: `false` where that voxel samples a finer level or the
    /// stencil leaves the box.
    #[inline]
    pub(crate) fn sample_in(
        &self,
        field: &FaceField<'_>,
        id: TileId,
        voxel: u8,
        p: DVec3,
        out: &mut [DVec3; CACHE_FIELDS],
    ) -> bool {
        if id.level != self.level || field.sample_level(id, voxel) != id.level {
            return false;
        }
        let x = self.units(p);
        if self.inner_voxel(x).is_none() {
            return false;
        }
        self.blend_all(x, out);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tree::face::FACE_BLOCK;
    use crate::tree::{TileTree, TreeSpec};

    /// 2×2×2 level-0 tiles (h0 = 1); level 1 within 3 of the centre, level 2 within 0.6 of
    /// (5, 5, 4): same-level neighbours, jumps 0→1 and 1→2, and the domain's edge.
    fn tree() -> TileTree {
        let spec = TreeSpec::new(DVec3::ZERO, 1.0, 3).unwrap();
        let tiles: Vec<I64Vec3> = (0..8)
            .map(|i| I64Vec3::new(i & 1, i >> 1 & 1, i >> 2))
            .collect();
        TileTree::build(spec, &tiles, |v| {
            (v.level == 0 && (v.centre - DVec3::splat(5.0)).length() < 3.0)
                || (v.level == 1 && (v.centre - DVec3::new(5.0, 5.0, 4.0)).length() < 0.6)
        })
        .unwrap()
    }

    fn channel(topo: &Topology, k: f64) -> FaceChannel {
        let mut u = FaceChannel::new("u", topo, 0.0);
        u.fill(topo, |a, x| {
            ((x.x * k).sin() + x.y * x.z * 0.1 + (x.z * 1.7).cos() * a as f64) as f32
        });
        u.restrict(topo);
        u
    }

    /// Deterministic pseudo-random numbers in [0, 1).
    fn rng(seed: u64) -> impl FnMut() -> f64 {
        let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    #[test]
    fn cached_samples_equal_the_sampler_bit_for_bit() {
        let t = tree();
        let topo = t.topology();
        let (u, w, c) = (channel(topo, 1.3), channel(topo, 0.4), channel(topo, 2.9));
        let fields = [
            FaceField::new(topo, &u).unwrap(),
            FaceField::new(topo, &w).unwrap(),
            FaceField::new(topo, &c).unwrap(),
        ];
        let mut s: Vec<FaceSampler<'_>> = fields.iter().map(|f| f.sampler()).collect();
        let mut cache = TileCache::new();
        let mut next = rng(7);
        let (mut hits, mut misses, mut hits_in, mut coarse_side) = (0usize, 0usize, 0usize, 0usize);
        let spec = *topo.spec();
        for l in 0..topo.num_levels() {
            let h = spec.voxel_size(l);
            for id in topo.level_tiles(l) {
                let o = spec.origin + topo.tile_origin_voxel(id).unwrap().as_dvec3() * h;
                let [a, b, cc] = &mut s[..] else {
                    unreachable!()
                };
                // Radius 3 or 4 (the largest), alternately.
                cache.fill([Some(a), Some(b), Some(cc)], id, 3 + (id.index & 1) as i64);
                // Random points up to 4 voxels around the tile, and lattice points (voxel
                // corners, where location rounds either way).
                let mut pts: Vec<DVec3> = (0..300)
                    .map(|_| o + DVec3::new(next(), next(), next()) * (13.0 * h) - 4.0 * h)
                    .collect();
                pts.extend((0..60).map(|_| {
                    let k = |r: f64| (r * 13.0).floor() - 4.0;
                    o + DVec3::new(k(next()), k(next()), k(next())) * h
                }));
                let mut out = [DVec3::ZERO; CACHE_FIELDS];
                for &p in &pts {
                    let first = cache.sample_first(p);
                    if cache.sample(p, &mut out) {
                        hits += 1;
                        assert_eq!(
                            first.map(|u| u.to_array().map(f64::to_bits)),
                            Some(out[0].to_array().map(f64::to_bits)),
                            "first field at {p} in {id:?}"
                        );
                        if topo.locate(p).is_some_and(|(lid, _)| lid.level < l) {
                            coarse_side += 1;
                        }
                        for (f, sf) in s.iter_mut().enumerate() {
                            let want = sf.sample(p);
                            assert_eq!(
                                out[f].to_array().map(f64::to_bits),
                                want.to_array().map(f64::to_bits),
                                "field {f} at {p} in {id:?}: {} vs {want}",
                                out[f]
                            );
                        }
                    } else {
                        assert!(first.is_none(), "{p} in {id:?}");
                        misses += 1;
                    }
                }
                // G2P's query: points in the tile's own leaf voxels, radius 1.
                let [a, b, cc] = &mut s[..] else {
                    unreachable!()
                };
                cache.fill([Some(a), Some(b), Some(cc)], id, 1);
                for _ in 0..200 {
                    let p = o + DVec3::new(next(), next(), next()) * (5.0 * h);
                    let Some((lid, v)) = topo.locate(p) else {
                        continue;
                    };
                    if lid != id {
                        continue;
                    }
                    if cache.sample_in(&fields[0], id, v, p, &mut out) {
                        hits_in += 1;
                        for (f, sf) in s.iter_mut().enumerate() {
                            let want = sf.sample_in(id, v, p, None);
                            assert_eq!(
                                out[f].to_array().map(f64::to_bits),
                                want.to_array().map(f64::to_bits),
                                "field {f} at {p} in {id:?} voxel {v}"
                            );
                        }
                    }
                }
            }
        }
        // Both answers occur: the cache serves most points (also on the coarse side of the
        // jumps, sampled on the finer lattice), the jumps' finer side and the edges fall back.
        assert!(
            hits > 10_000 && misses > 5_000 && coarse_side > 1_000,
            "{hits} hits ({coarse_side} on a jump's coarse side), {misses} misses"
        );
        assert!(hits_in > 5_000, "{hits_in}");
    }

    /// The memo of coarser faces gives `face_value`'s bits for every face of the missing
    /// tiles around each tile (a memo per neighbour, as the cache fill keeps them, and one
    /// shared memo that every new parent voxel resets).
    #[test]
    fn memoised_faces_equal_face_value_bit_for_bit() {
        let t = tree();
        let topo = t.topology();
        let u = channel(topo, 1.3);
        let field = FaceField::new(topo, &u).unwrap();
        let mut s = field.sampler();
        let mut shared = CoarseFaces::EMPTY;
        let mut interpolated = 0;
        for l in 1..topo.num_levels() {
            for id in topo.level_tiles(l) {
                let tc = topo.tile_origin_voxel(id).unwrap() / TILE;
                for axis in 0..3 {
                    let mut memos = [CoarseFaces::EMPTY; 27];
                    for (slot, memo) in memos.iter_mut().enumerate() {
                        let d = crate::tree::slot_offset(slot);
                        if topo.find_tile(l, tc + d).is_some() {
                            continue;
                        }
                        for c in 0..TILE * TILE * TILE {
                            let g = (tc + d) * TILE
                                + I64Vec3::new(c % TILE, c / TILE % TILE, c / (TILE * TILE));
                            let want = s.face_value(l, axis, g).to_bits();
                            let a = s.face_value_memo(l, axis, g, Some(memo));
                            let b = s.face_value_memo(l, axis, g, Some(&mut shared));
                            assert_eq!(a.to_bits(), want, "level {l} axis {axis} face {g}");
                            assert_eq!(b.to_bits(), want, "level {l} axis {axis} face {g}");
                            interpolated += (want != 0) as usize;
                        }
                    }
                }
            }
        }
        assert!(interpolated > 10_000, "{interpolated}");
    }

    /// A resampled block ([`FaceSampler::tile_faces`]) has `face_value`'s bits at every face,
    /// for the tiles of a finer tree (many missing in the field's tree: interpolated, zero
    /// outside the level-0 tiles, or read from the tile below) and of its own.
    #[test]
    fn tile_faces_equal_face_value_bit_for_bit() {
        let t = tree();
        let topo = t.topology();
        let u = channel(topo, 1.3);
        let field = FaceField::new(topo, &u).unwrap();
        let mut s = field.sampler();
        let spec = *topo.spec();
        let tiles: Vec<I64Vec3> = (0..8)
            .map(|i| I64Vec3::new(i & 1, i >> 1 & 1, i >> 2))
            .collect();
        let finer = TileTree::build(spec, &tiles, |v| {
            (v.level == 0 && (v.centre - DVec3::splat(4.0)).length() < 4.5)
                || (v.level == 1 && (v.centre - DVec3::new(5.0, 4.0, 4.0)).length() < 1.2)
        })
        .unwrap();
        let (mut missing, mut interpolated) = (0usize, 0usize);
        for other in [finer.topology(), topo] {
            for l in 0..other.num_levels() {
                for &tc in other.tile_coords(l) {
                    missing += topo.find_tile(l, tc).is_none() as usize;
                    let mut b = [0.0f32; FACE_BLOCK];
                    s.tile_faces(l, tc, &mut b);
                    for (f, &got) in b.iter().enumerate() {
                        let (axis, c) = face_local(f);
                        let want = s.face_value(l, axis, tc * TILE + c) as f32;
                        assert_eq!(
                            got.to_bits(),
                            want.to_bits(),
                            "level {l} tile {tc} face {f}"
                        );
                        interpolated += (topo.find_tile(l, tc).is_none() && want != 0.0) as usize;
                    }
                }
            }
        }
        assert!(
            missing > 50 && interpolated > 10_000,
            "{missing} {interpolated}"
        );
    }

    #[test]
    fn an_empty_cache_answers_nothing() {
        let t = tree();
        let topo = t.topology();
        let u = channel(topo, 1.0);
        let f = FaceField::new(topo, &u).unwrap();
        let mut s = f.sampler();
        let mut cache = TileCache::new();
        let mut out = [DVec3::ZERO; CACHE_FIELDS];
        assert!(!cache.sample(DVec3::splat(5.0), &mut out));
        let id = TileId::new(1, 0);
        cache.fill([Some(&mut s), None, None], id, 2);
        cache.fill([None, None, None], id, 2);
        assert!(!cache.sample(DVec3::splat(5.0), &mut out));
        assert!(!cache.sample(DVec3::NAN, &mut out));
    }
}
