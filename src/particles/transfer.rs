//! Particle → grid (P2G): each tile scatters its own leaves' particles into a window of its
//! own, then each destination tile gathers its neighbours' windows (and, at resolution jumps,
//! the finer and coarser particles directly), lock-free; and grid → particle (G2P) updates:
//! PIC, FLIP with a blend ratio, APIC.

use super::reblock::floor_i64;
use super::sample::{check_faces, FaceField, TileCache, CACHE_FIELDS};
use super::storage::{split_lengths, Blocking, Particles, AFFINE};
use super::ParticleError;
use crate::math::{
    div_by, exact_inverse, floor_div3, voxel_index, DVec3, I64Vec3, Vec3, TILE, TILE_VOXELS,
};
use crate::tree::face::{face_index, FaceBlock, FaceChannel, FACE_BLOCK};
use crate::tree::{neighbor_slot, slot_offset, TileId, Topology, NONE};
use rayon::prelude::*;
use std::ops::Range;

/// The result of [`p2g`]: the face velocities and the weight sum behind each face: the
/// particle-volume-weighted hat integral in units of the face's voxel volume, about 1 where the
/// hat is filled with liquid particles, less near the surface, zero where no particle lies
/// within the hat (the step extrapolates into those faces). Both are
/// restricted (level of detail) and their mirrors are in sync.
#[derive(Clone, Debug)]
pub struct Grid {
    pub velocity: FaceChannel,
    pub weight: FaceChannel,
}

/// How [`g2p`] updates particle velocities from the grid.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Transfer {
    /// The grid velocity at the particle.
    Pic,
    /// `ratio · (v_p + u_new − u_old) + (1 − ratio) · u_new` (ratio in [0, 1]; 1 is pure
    /// FLIP, 0 is PIC).
    Flip { ratio: f32 },
    /// The grid velocity and its gradient, stored in the affine columns [`AFFINE`] that
    /// [`p2g`] with `affine = true` uses.
    Apic,
}

const FULL: u128 = (1u128 << TILE_VOXELS) - 1;

/// Tiles with fewer particles in G2P sample without a cache (see `advect`'s own threshold).
const G2P_CACHE_MIN_PARTICLES: usize = 32;

/// Local coordinate `q` (each component in −1..=5, relative to the tile) to the index of the
/// 7³ neighbourhood buffer.
#[inline]
fn ring_index(q: I64Vec3) -> usize {
    (((q.z + 1) * 7 + (q.y + 1)) * 7 + (q.x + 1)) as usize
}

/// Calls `f(q, v)` for the voxels `v` of the same-level tile at offset `d` (each component in
/// −1..=1) that lie in the ring around a tile (local `q` in −1..=5), in voxel order.
#[inline]
fn for_ring_part(d: I64Vec3, mut f: impl FnMut(I64Vec3, usize)) {
    let part = |k: i64| match k {
        -1 => 4..=4,
        0 => 0..=4,
        _ => 0..=0,
    };
    for z in part(d.z) {
        for y in part(d.y) {
            for x in part(d.x) {
                f(d * TILE + I64Vec3::new(x, y, z), voxel_index(x, y, z));
            }
        }
    }
}

/// Calls `f` with the particle range and level of every leaf voxel in the subtree of `id`.
fn subtree(topo: &Topology, b: &Blocking, id: TileId, f: &mut impl FnMut(Range<usize>, u8)) {
    let mask = topo.child_mask(id).unwrap_or(0);
    for v in 0..TILE_VOXELS {
        if mask >> v & 1 == 0 {
            f(b.voxel(id, v), id.level);
        } else if let Ok(Some(c)) = topo.child(id, v as u8) {
            subtree(topo, b, c, f);
        }
    }
}

/// Particles → faces. Every authoritative face at level l (a face between two leaves of level
/// l, or between a level-l leaf and a coarser leaf) gathers the particles within its level-l
/// trilinear hat, whichever leaf tile they live in (same level, coarser or finer), and takes
/// the weighted mean of their velocity component, each particle weighted by its hat value times
/// its share of its leaf voxel's volume (voxel volume / particles in the voxel); with `affine`, APIC's `v_a + c_a·(x_f − x_p)`
/// from the [`AFFINE`] columns (missing columns count as zero). Faces touching a refined voxel
/// are then filled by [`FaceChannel::restrict`] (the mean of the 25 fine faces).
///
/// Each source tile scatters into its own window and each destination tile sums into its own
/// buffer, in a fixed order of tiles and particles (the blocking's), so there are no locks or
/// atomics and the result is independent of the thread count.
pub fn p2g(particles: &Particles, topo: &Topology, affine: bool) -> Result<Grid, ParticleError> {
    let b = particles.blocking_for(topo)?;
    let aff = if affine { particles.affine() } else { None };
    let mut velocity = FaceChannel::new("velocity", topo, 0.0);
    let mut weight = FaceChannel::new("weight", topo, 0.0);
    let spec = *topo.spec();
    for l in 0..topo.num_levels() {
        let h = spec.voxel_size(l);
        let windows: Vec<Window> = (0..topo.tiles_at(l) as u32)
            .into_par_iter()
            .map(|i| scatter_tile(particles, aff, b, topo, TileId::new(l, i), h))
            .collect();
        velocity
            .level_mut(l)
            .par_iter_mut()
            .zip(weight.level_mut(l).par_iter_mut())
            .enumerate()
            .for_each(|(i, (vb, wb))| {
                let id = TileId::new(l, i as u32);
                gather_tile(particles, aff, b, topo, &windows, id, h, vb, wb);
            });
    }
    velocity.restrict(topo);
    weight.restrict(topo);
    Ok(Grid { velocity, weight })
}

/// Half voxels per dimension over the 7³ voxels around a gathering tile (local −1..=5).
const HALF: usize = 14;

/// Face slots of one axis in a tile's scatter window: local face coordinates −1..=6 per
/// dimension (a particle of the tile reaches −1..=5, and one rounded onto the tile's upper
/// boundary the node at 6 with weight ~0).
const WINDOW: usize = 8 * 8 * 8;

/// The hat-weighted sums `[Σ w·u, Σ w]` that the particles in one tile's own leaf voxels give
/// the faces of their level around the tile, per axis (index [`window_index`]); empty for a
/// tile without such particles.
type Window = Vec<[f64; 2]>;

#[inline]
fn window_index(axis: usize, q: I64Vec3) -> usize {
    axis * WINDOW + (((q.z + 1) * 8 + (q.y + 1)) * 8 + (q.x + 1)) as usize
}

/// One particle's part in the faces of `axis` (lattice coordinates `x`, voxels of size `h`):
/// `f(node, weight, value)` for each node within `range` per dimension where its trilinear hat
/// is non-zero, the weight scaled by `vol`, the value `va` plus APIC's `c · (x_f − x_p)`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn hat(
    x: DVec3,
    h: f64,
    axis: usize,
    range: [(i64, i64); 3],
    va: f64,
    c: Option<DVec3>,
    vol: f64,
    mut f: impl FnMut(I64Vec3, f64, f64),
) {
    // Per dimension, the (up to) two stencil nodes inside the range.
    let mut nodes = [[(0i64, 0.0f64); 2]; 3];
    let mut count = [0usize; 3];
    for d in 0..3 {
        let y = if d == axis { x[d] } else { x[d] - 0.5 };
        let lo = floor_i64(y);
        let t = y - lo as f64;
        for (k, w) in [(lo, 1.0 - t), (lo + 1, t)] {
            if (range[d].0..=range[d].1).contains(&k) && w != 0.0 {
                nodes[d][count[d]] = (k, w);
                count[d] += 1;
            }
        }
    }
    for &(z, wz) in &nodes[2][..count[2]] {
        for &(y, wy) in &nodes[1][..count[1]] {
            for &(xx, wx) in &nodes[0][..count[0]] {
                let w = wx * wy * wz * vol;
                let mut u = va;
                if let Some(c) = c {
                    let mut fp = DVec3::new(xx as f64, y as f64, z as f64) + DVec3::splat(0.5);
                    fp[axis] -= 0.5;
                    u += c.dot((fp - x) * h);
                }
                f(I64Vec3::new(xx, y, z), w, u);
            }
        }
    }
}

/// Scatters the particles of the leaf voxels of tile `id` over the level's faces their hats
/// reach: each particle once, where the gather would visit it once per tile whose ring it
/// lies in (up to eight).
fn scatter_tile(
    particles: &Particles,
    aff: Option<[&[Vec3]; 3]>,
    b: &Blocking,
    topo: &Topology,
    id: TileId,
    h: f64,
) -> Window {
    let mask = topo.child_mask(id).unwrap_or(FULL);
    let origin_voxel = topo.tile_origin_voxel(id).unwrap_or(I64Vec3::ZERO);
    let base = topo.spec().origin + origin_voxel.as_dvec3() * h;
    let pos = &particles.positions;
    let vel = &particles.velocities;
    let inv_h = exact_inverse(h);
    let mut out: Window = Vec::new();
    for v in 0..TILE_VOXELS {
        let r = b.voxel(id, v);
        if mask >> v & 1 == 1 || r.is_empty() {
            continue;
        }
        if out.is_empty() {
            out = vec![[0.0; 2]; 3 * WINDOW];
        }
        let vol = 1.0 / r.len() as f64;
        for i in r {
            let x = div_by(pos[i].as_dvec3() - base, h, inv_h);
            for axis in 0..3 {
                // A particle outside its voxel by more than rounding reaches past the window:
                // it is left out rather than written out of bounds.
                let (va, c) = (vel[i][axis] as f64, aff.map(|a| a[axis][i].as_dvec3()));
                hat(x, h, axis, [(-1, 6); 3], va, c, vol, |q, w, u| {
                    let a = &mut out[window_index(axis, q)];
                    a[0] += w * u;
                    a[1] += w;
                });
            }
        }
    }
    out
}

#[allow(clippy::too_many_arguments)]
fn gather_tile(
    particles: &Particles,
    aff: Option<[&[Vec3]; 3]>,
    b: &Blocking,
    topo: &Topology,
    windows: &[Window],
    id: TileId,
    h: f64,
    vb: &mut FaceBlock,
    wb: &mut FaceBlock,
) {
    let mask = topo.child_mask(id).unwrap_or(FULL);
    if mask == FULL {
        return;
    }
    let Ok(&nb) = topo.neighbors(id) else { return };
    let masks: [u128; 27] = std::array::from_fn(|s| {
        if nb[s] == NONE {
            0
        } else {
            topo.child_mask(TileId::new(id.level, nb[s])).unwrap_or(0)
        }
    });
    // Sources besides the same-level windows: particles of finer leaves in the neighbours'
    // refined voxels, and of the coarser leaf behind a missing neighbour. Without either (the
    // uniform interior, or a missing neighbour whose coarser leaf is empty) no face is
    // refined and nothing needs `reach`, 8,000 writes per tile.
    let finer = masks.iter().any(|&m| m != 0);
    let origin_voxel = topo.tile_origin_voxel(id).unwrap_or(I64Vec3::ZERO);
    // Per missing neighbour, the particles of the coarser leaf there: the level-(l−1) voxel
    // this absent tile would refine (a tile's coordinate is its parent voxel's coordinate).
    let mut coarse: [Range<usize>; 27] = std::array::from_fn(|_| 0..0);
    if id.level > 0 {
        for (s, &n) in nb.iter().enumerate() {
            if n != NONE {
                continue;
            }
            let g = origin_voxel / TILE + slot_offset(s);
            let tc = floor_div3(g, TILE);
            if let Some(p) = topo.find_tile(id.level - 1, tc) {
                let lv = g - tc * TILE;
                let v = voxel_index(lv.x, lv.y, lv.z);
                if topo.child_mask(p).unwrap_or(0) >> v & 1 == 0 {
                    coarse[s] = b.voxel(p, v);
                }
            }
        }
    }
    let coarser = coarse.iter().any(|r| !r.is_empty());
    if !finer
        && !coarser
        && nb
            .iter()
            .all(|&n| n == NONE || windows[n as usize].is_empty())
    {
        // No particle reaches a face of this tile: every weight is zero, nothing is written.
        return;
    }
    // Per voxel of the ring (7³ around the tile), whether it is a refined voxel of a
    // same-level tile: read off each neighbour's part of the ring, not located voxel by voxel.
    let mut refined = [false; 343];
    if finer {
        for (s, &m) in masks.iter().enumerate() {
            if m != 0 {
                for_ring_part(slot_offset(s), |q, v| {
                    refined[ring_index(q)] = m >> v & 1 == 1
                });
            }
        }
    }
    // Authoritative faces and, where there are direct sources, the voxels their hats reach
    // (7³ around the tile) and, per axis, the half voxels (`support`).
    let mut auth = [false; FACE_BLOCK];
    let mut reach = [false; 343];
    let mut support = [[0u16; HALF * HALF]; 3];
    for axis in 0..3 {
        let mut up = I64Vec3::ZERO;
        up[axis] = 1;
        let last = if nb[neighbor_slot(up)] == NONE { 5 } else { 4 };
        for z in 0..5 + up.z {
            for y in 0..5 + up.y {
                for x in 0..5 + up.x {
                    let c = I64Vec3::new(x, y, z);
                    if c[axis] > last || refined[ring_index(c)] || refined[ring_index(c - up)] {
                        continue;
                    }
                    auth[face_index(axis, x, y, z)] = true;
                    if !(finer || coarser) {
                        continue;
                    }
                    // The hat of the face at `c` is non-zero on the open box `c − 1 < x_a <
                    // c + 1` along the axis and `c − ½ < x_b < c + 3⁄2` across: four half
                    // voxels per dimension, from half index 2c along and 2c + 1 across (the
                    // ring's first half voxel, at −1, is index 0).
                    let first = |d: usize| (2 * c[d] + (d != axis) as i64) as usize;
                    let row = 0xfu16 << first(0);
                    for hz in first(2)..first(2) + 4 {
                        for hy in first(1)..first(1) + 4 {
                            support[axis][hz * HALF + hy] |= row;
                        }
                    }
                }
            }
        }
    }
    // The voxels the hats reach: those holding a half voxel of any axis's support (the
    // voxel at ring index q holds half voxels 2q and 2q + 1 per dimension).
    if finer || coarser {
        for (qz, z) in (0..7).zip((0..HALF).step_by(2)) {
            for (qy, y) in (0..7).zip((0..HALF).step_by(2)) {
                let mut row = 0u16;
                for sup in &support {
                    row |= sup[z * HALF + y]
                        | sup[z * HALF + y + 1]
                        | sup[(z + 1) * HALF + y]
                        | sup[(z + 1) * HALF + y + 1];
                }
                for qx in 0..7 {
                    reach[(qz * 7 + qy) * 7 + qx] = row >> (2 * qx) & 3 != 0;
                }
            }
        }
    }
    let spec = topo.spec();
    let base = spec.origin + origin_voxel.as_dvec3() * h;
    let mut acc = [[0.0f64; 2]; FACE_BLOCK];
    let inv_h = exact_inverse(h);
    let pos = &particles.positions;
    let vel = &particles.velocities;
    // The same-level neighbours' own leaves (and this tile's): their scattered windows, where
    // they overlap this tile's faces (the face at local `c` here is at `c − 5d` there).
    for (s, &n) in nb.iter().enumerate() {
        if n == NONE {
            continue;
        }
        let d = slot_offset(s);
        let win = &windows[n as usize];
        if !win.is_empty() {
            for axis in 0..3 {
                let (mut lo, mut hi) = ([0i64; 3], [0i64; 3]);
                for k in 0..3 {
                    let top = if k == axis { 5 } else { 4 };
                    lo[k] = (-1 + 5 * d[k]).max(0);
                    hi[k] = (6 + 5 * d[k]).min(top);
                }
                for z in lo[2]..=hi[2] {
                    for y in lo[1]..=hi[1] {
                        for x in lo[0]..=hi[0] {
                            let c = I64Vec3::new(x, y, z);
                            let [wu, w] = win[window_index(axis, c - d * TILE)];
                            let a = &mut acc[face_index(axis, x, y, z)];
                            a[0] += wu;
                            a[1] += w;
                        }
                    }
                }
            }
        }
    }
    // A particle stands for an equal share of its leaf voxel's volume (in level-l voxels), so
    // the 125× denser particles of a finer neighbour do not outweigh coarse ones: the weighted
    // mean is a quadrature of the velocity over the hat, whatever the levels it covers.
    let mut add = |r: Range<usize>, level: u8| {
        if r.is_empty() {
            return;
        }
        let vol = 125f64.powi(id.level as i32 - level as i32) / r.len() as f64;
        for i in r {
            let x = div_by(pos[i].as_dvec3() - base, h, inv_h);
            if x.min_element() < -1.0 || x.max_element() > 6.0 {
                continue;
            }
            // A particle outside every authoritative face's hat of an axis adds only to faces
            // that restriction overwrites (most of a refined voxel's): that axis is skipped,
            // which leaves every authoritative face's sum as it was, term for term. Doubling
            // is exact, and a point on the ring's upper bound (half index 14) has no weight.
            let hx = floor_i64(2.0 * x.x) + 2;
            let hy = floor_i64(2.0 * x.y) + 2;
            let hz = floor_i64(2.0 * x.z) + 2;
            if hx.max(hy).max(hz) >= HALF as i64 {
                continue;
            }
            let row = (hz as usize) * HALF + hy as usize;
            for axis in 0..3 {
                if support[axis][row] >> hx & 1 == 0 {
                    continue;
                }
                let mut range = [(0, 4); 3];
                range[axis] = (0, 5);
                let (va, c) = (vel[i][axis] as f64, aff.map(|a| a[axis][i].as_dvec3()));
                hat(x, h, axis, range, va, c, vol, |q, w, u| {
                    let a = &mut acc[face_index(axis, q.x, q.y, q.z)];
                    a[0] += w * u;
                    a[1] += w;
                });
            }
        }
    };
    for (s, &n) in nb.iter().enumerate() {
        let d = slot_offset(s);
        if n != NONE {
            let nid = TileId::new(id.level, n);
            if masks[s] == 0 {
                continue;
            }
            for_ring_part(d, |q, v| {
                if reach[ring_index(q)] && masks[s] >> v & 1 == 1 {
                    if let Ok(Some(c)) = topo.child(nid, v as u8) {
                        subtree(topo, b, c, &mut add);
                    }
                }
            });
        } else if !coarse[s].is_empty() {
            let mut any = false;
            for_ring_part(d, |q, _| any |= reach[ring_index(q)]);
            if any {
                add(coarse[s].clone(), id.level - 1);
            }
        }
    }
    for f in 0..FACE_BLOCK {
        let [wu, w] = acc[f];
        if auth[f] && w > 0.0 {
            vb[f] = (wu / w) as f32;
            wb[f] = w as f32;
        }
    }
}

/// Grid → particles: new velocities (and for APIC the affine columns, added if missing) from
/// the interpolant of `new` ([`FaceField`]); FLIP also needs `old`, the field P2G produced
/// before forces and pressure.
pub fn g2p(
    particles: &mut Particles,
    topo: &Topology,
    new: &FaceChannel,
    old: Option<&FaceChannel>,
    transfer: Transfer,
) -> Result<(), ParticleError> {
    g2p_with_pic(particles, topo, new, old, transfer, None)
}

/// [`g2p`] whose FLIP blend leans to PIC where `pic` says so: `pic` holds a weight in [0, 1]
/// per face (1 on the faces a solid closes, 0 elsewhere), interpolated to each particle per
/// axis as `c`, and that axis takes `ratio · (1 − c)` of FLIP. A solid's velocity is imposed
/// on its faces, not a change of the liquid's: a particle beside them takes the grid value
/// there, so it follows the solid (no penetration at a wall, the ball's speed ahead of a
/// moving ball) without FLIP's difference adding the solid's velocity to its own.
/// Ignored for PIC and APIC.
pub fn g2p_with_pic(
    particles: &mut Particles,
    topo: &Topology,
    new: &FaceChannel,
    old: Option<&FaceChannel>,
    transfer: Transfer,
    pic: Option<&FaceChannel>,
) -> Result<(), ParticleError> {
    particles.blocking_for(topo)?;
    let new_field = FaceField::new(topo, new)?;
    let ratio = match transfer {
        Transfer::Flip { ratio } => {
            if !(0.0..=1.0).contains(&ratio) {
                return Err(ParticleError::BadParameter {
                    name: "flip ratio",
                    why: format!("must be in [0, 1], got {ratio}"),
                });
            }
            if old.is_none() {
                return Err(ParticleError::BadParameter {
                    name: "old",
                    why: "FLIP needs the grid velocity before the update".into(),
                });
            }
            ratio as f64
        }
        _ => 0.0,
    };
    let old_field = match (transfer, old) {
        (Transfer::Flip { .. }, Some(o)) => Some(FaceField::new(topo, o)?),
        _ => None,
    };
    let pic_field = match (transfer, pic) {
        (Transfer::Flip { .. }, Some(c)) => Some(FaceField::new(topo, c)?),
        _ => None,
    };
    let apic = transfer == Transfer::Apic;
    if apic {
        particles.add_affine()?;
    }
    let b = particles.blocking_for(topo)?.clone();
    let tiles: Vec<(TileId, usize)> = (0..topo.num_levels())
        .flat_map(|l| topo.level_tiles(l))
        .map(|id| (id, b.tile(id).len()))
        .collect();
    let pos = &particles.positions;
    let n = pos.len();
    let mut out = vec![[Vec3::ZERO; 4]; if apic { n } else { 0 }];
    let mut vel = std::mem::take(&mut particles.velocities);
    {
        let vs = split_lengths(&mut vel, tiles.iter().map(|t| t.1));
        let os = split_lengths(&mut out, tiles.iter().map(|t| if apic { t.1 } else { 0 }));
        vs.into_par_iter()
            .zip(os)
            .zip(tiles.par_iter())
            .for_each_init(
                || {
                    (
                        new_field.sampler(),
                        old_field.as_ref().map(|f| f.sampler()),
                        pic_field.as_ref().map(|f| f.sampler()),
                        TileCache::new(),
                    )
                },
                |(sn, so, sc, cache), ((vs, os), &(id, len))| {
                    let r0 = b.tile(id).start;
                    // A tile with enough particles reads every field from one dense copy of
                    // the faces around it (same bits as the samplers, one stencil set-up for
                    // all fields).
                    let cached = !apic && len >= G2P_CACHE_MIN_PARTICLES;
                    if cached {
                        cache.fill([Some(&mut *sn), so.as_mut(), sc.as_mut()], id, 1);
                    }
                    let mut out = [DVec3::ZERO; CACHE_FIELDS];
                    for v in 0..TILE_VOXELS {
                        for i in b.voxel(id, v) {
                            let p = pos[i].as_dvec3();
                            let k = i - r0;
                            if cached && cache.sample_in(&new_field, id, v as u8, p, &mut out) {
                                let old = so.is_some().then_some(out[1]);
                                let pic = sc.is_some().then_some(out[2]);
                                vs[k] = flip_update(vs[k], out[0], old, pic, ratio);
                            } else if apic {
                                let mut g = [DVec3::ZERO; 3];
                                let u = sn.sample_in(id, v as u8, p, Some(&mut g));
                                vs[k] = u.as_vec3();
                                os[k] =
                                    [u.as_vec3(), g[0].as_vec3(), g[1].as_vec3(), g[2].as_vec3()];
                            } else {
                                let u = sn.sample_in(id, v as u8, p, None);
                                let old = so.as_mut().map(|so| so.sample_in(id, v as u8, p, None));
                                // The PIC weight matters only to FLIP's blend.
                                let pic = match (&old, sc.as_mut()) {
                                    (Some(_), Some(sc)) => Some(sc.sample_in(id, v as u8, p, None)),
                                    _ => None,
                                };
                                vs[k] = flip_update(vs[k], u, old, pic, ratio);
                            }
                        }
                    }
                },
            );
    }
    particles.velocities = vel;
    if apic {
        for (a, name) in AFFINE.iter().enumerate() {
            let col = particles.vector_mut(name)?;
            col.par_iter_mut()
                .zip(out.par_iter())
                .for_each(|(c, o)| *c = o[a + 1]);
        }
    }
    Ok(())
}

/// G2P's update of one particle velocity `v` from the new field's `u`: with the old field's
/// `old`, FLIP `v + u − old` blended with PIC's `u` at `ratio` per axis, leaning to PIC by the
/// PIC weight `pic` (clamped to [0, 1]); without it, PIC. The one place both the cached and
/// the sampler path write it, so they give the same bits.
#[inline(always)]
fn flip_update(v: Vec3, u: DVec3, old: Option<DVec3>, pic: Option<DVec3>, ratio: f64) -> Vec3 {
    match old {
        Some(u0) => {
            let flip = v.as_dvec3() + u - u0;
            let r = match pic {
                Some(c) => (DVec3::ONE - c.clamp(DVec3::ZERO, DVec3::ONE)) * ratio,
                None => DVec3::splat(ratio),
            };
            (flip * r + u * (DVec3::ONE - r)).as_vec3()
        }
        None => u.as_vec3(),
    }
}

/// The largest face speed of a face channel: the length of the vector of per-axis maxima of
/// |value| over every face of every level (an upper bound of the grid speed). A non-finite
/// value is an error naming its level and tile.
pub fn max_face_speed(topo: &Topology, faces: &FaceChannel) -> Result<f64, ParticleError> {
    check_faces(topo, faces)?;
    let mut m = [0.0f32; 3];
    for l in 0..topo.num_levels() {
        let per: Vec<Result<[f32; 3], u32>> = faces
            .level(l)
            .par_iter()
            .enumerate()
            .map(|(t, blk)| {
                let mut m = [0.0f32; 3];
                for (a, ma) in m.iter_mut().enumerate() {
                    for &v in &blk[a * 150..(a + 1) * 150] {
                        if !v.is_finite() {
                            return Err(t as u32);
                        }
                        *ma = ma.max(v.abs());
                    }
                }
                Ok(m)
            })
            .collect();
        for r in per {
            match r {
                Ok(t) => (0..3).for_each(|a| m[a] = m[a].max(t[a])),
                Err(tile) => {
                    return Err(ParticleError::NonFiniteVelocity {
                        channel: faces.name().to_string(),
                        level: l,
                        tile,
                    })
                }
            }
        }
    }
    Ok(DVec3::new(m[0] as f64, m[1] as f64, m[2] as f64).length())
}
