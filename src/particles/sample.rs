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
use crate::math::{floor_div3, pow5, prolongation_weights, DVec3, I64Vec3, Interp, TILE};
use crate::tree::face::{face_index, FaceChannel};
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
        // 8^level prolongation stencils that would all end there.
        let p5 = pow5(level as u32);
        let mut below = g;
        below[axis] -= 1;
        if self.tile(0, floor_div3(floor_div3(g, p5), TILE)).is_none()
            && self
                .tile(0, floor_div3(floor_div3(below, p5), TILE))
                .is_none()
        {
            return 0.0;
        }
        // Trilinear interpolation of the coarser face lattice at this face's centre.
        let mut w = [[0.0f64; 3]; 3];
        for (d, wd) in w.iter_mut().enumerate() {
            let s = local[d] as usize;
            if d == axis {
                let t = s as f64 / 5.0;
                *wd = [0.0, 1.0 - t, t];
            } else {
                let m = prolongation_weights(Interp::Linear, s);
                *wd = [m[0] as f64, m[1] as f64, m[2] as f64];
            }
        }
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
                    let q = tc + I64Vec3::new(i as i64 - 1, j as i64 - 1, k as i64 - 1);
                    acc += wx * wy * wz * self.face_value(level - 1, axis, q);
                }
            }
        }
        acc
    }

    /// Trilinear interpolation of component `axis` of the level-`s` field at `x` (position in
    /// level-`s` voxel units from the origin); with `grad`, also its gradient in those units.
    #[inline]
    fn component(&mut self, s: u8, axis: usize, x: DVec3, grad: Option<&mut DVec3>) -> f64 {
        let mut base = I64Vec3::ZERO;
        let mut t = DVec3::ZERO;
        for d in 0..3 {
            let y = if d == axis { x[d] } else { x[d] - 0.5 };
            let f = floor_i64(y);
            base[d] = f;
            t[d] = y - f as f64;
        }
        let mut val = 0.0;
        let mut g = DVec3::ZERO;
        let want = grad.is_some();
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
                    let v = vals[(k * 4 + j * 2 + i) as usize];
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
