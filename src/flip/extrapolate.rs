//! Velocity extrapolation on the MAC faces of the tile tree: after P2G and the pressure
//! projection only faces next to liquid hold meaningful velocities, but G2P and the advection
//! read the grid interpolant up to a few voxels into the air. This module owns which faces are
//! known ([`known_faces`]) and the layer-by-layer fill of the others ([`extrapolate_faces`];
//! several fields that share the known faces in one pass with [`extrapolate_faces_many`]).
//!
//! Each level is extrapolated on its own face lattice (`layers` counts that level's voxels),
//! finest level first: a face whose neighbour position has no tile at its level reads the
//! coarser level's interpolant there (as `particles::FaceField` does), renormalised over the
//! known coarse faces it combines; once a level is done, [`FaceChannel::restrict_owned`]
//! rebuilds the coarser level's level-of-detail faces from the filled fine faces, and those
//! whose 25 fine faces are all known seed the coarser level's layers. Everything reads owned
//! faces only, so the mirror planes are refreshed once, at the end. See `docs/liquid-step.md`, "Velocity
//! extrapolation".
//!
//! ```
//! use floe::flip::extrapolate::{extrapolate_faces, known_faces, ExtrapolateOptions};
//! use floe::math::{DVec3, I64Vec3, Interp};
//! use floe::tree::{face::FaceChannel, ChannelSpec, Restriction, TileTree, TreeSpec};
//!
//! let spec = TreeSpec::new(DVec3::ZERO, 1.0, 1).unwrap();
//! let mut tree = TileTree::build(spec, &[I64Vec3::ZERO], |_| false).unwrap();
//! tree.add_channel(ChannelSpec::new("phi", 1.0f32, Restriction::Mean, Interp::Linear)).unwrap();
//! tree.fill(|p| (p.y - 2.0) as f32, "phi").unwrap(); // liquid below y = 2
//! let topo = tree.topology();
//! let mut known = known_faces(&tree, "phi").unwrap();
//! let mut u = FaceChannel::new("velocity", topo, 0.0);
//! u.fill(topo, |axis, p| if axis == 0 && p.y < 2.0 { 3.0 } else { 0.0 });
//! let stats = extrapolate_faces(topo, &mut u, &mut known, &ExtrapolateOptions::default()).unwrap();
//! assert!(stats.filled > 0);
//! // The x velocity of the liquid carries on into the air above it.
//! assert_eq!(u.value(topo, 0, 0, I64Vec3::new(2, 4, 2)), Some(3.0));
//! ```

use super::FlipError;
use crate::math::{
    floor_div3, prolongation_weights, voxel_index, I64Vec3, Interp, TILE, TILE_VOXELS,
};
use crate::pde::{cover, Cover};
use crate::tree::face::{
    face_index, face_local, owns_upper, FaceBlock, FaceChannel, AXIS_FACES, FACE_BLOCK,
};
use crate::tree::{neighbor_slot, Channel, Level, TileId, TileTree, Topology, NONE};
use rayon::prelude::*;

/// Settings of [`extrapolate_faces`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExtrapolateOptions {
    /// Layers of faces filled around the known ones, counted in each level's own voxels (≥ 1).
    pub layers: u32,
}

impl Default for ExtrapolateOptions {
    fn default() -> Self {
        Self { layers: 4 }
    }
}

/// What one extrapolation did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ExtrapolateStats {
    /// Faces filled by the layer passes, summed over the levels (each physical face once,
    /// level-of-detail faces included).
    pub filled: usize,
    /// Most layers that filled at least one face on some level (≤ the requested layers).
    pub layers: u32,
}

/// Checks that `faces` has one block per tile of `topo` at every level.
fn check_faces(topo: &Topology, faces: &FaceChannel) -> Result<(), FlipError> {
    match faces.mismatch(topo) {
        Some((level, expected, found)) => Err(FlipError::FaceChannelMismatch {
            channel: faces.name().to_string(),
            level,
            expected,
            found,
        }),
        None => Ok(()),
    }
}

/// The unit vector along `axis`.
#[inline]
fn unit(axis: usize) -> I64Vec3 {
    let mut d = I64Vec3::ZERO;
    d[axis] = 1;
    d
}

/// The canonical slot of the face at local lattice coordinate `c` of tile `t` (components may
/// step one tile outside): the tile that owns it and its index there, `None` when no tile of
/// this level holds that face. Slot 5 is returned only when it is owned (no +axis neighbour).
#[inline]
fn owner(level: &Level, t: u32, axis: usize, c: I64Vec3) -> Option<(u32, usize)> {
    let d = floor_div3(c, TILE);
    if d.abs().max_element() > 1 {
        return None;
    }
    let lc = c - d * TILE;
    let n = level.neighbors[t as usize][neighbor_slot(d)];
    if n != NONE {
        return Some((n, face_index(axis, lc.x, lc.y, lc.z)));
    }
    if lc[axis] != 0 {
        return None;
    }
    let mut below = d;
    below[axis] -= 1;
    if below.abs().max_element() > 1 {
        return None;
    }
    let n = level.neighbors[t as usize][neighbor_slot(below)];
    if n == NONE {
        return None;
    }
    let mut c5 = lc;
    c5[axis] = 5;
    Some((n, face_index(axis, c5.x, c5.y, c5.z)))
}

/// [`owner`] of the face one step along `d` by `s` from face `c` (slot `i`) of tile `t`, a
/// step out of the tile's owned faces: the common case, the same face plane in the face
/// neighbour that way (the coordinate along `d` wraps between 0 and 4), is read off directly.
#[inline]
fn owner_across(
    level: &Level,
    t: u32,
    axis: usize,
    c: I64Vec3,
    i: usize,
    d: usize,
    s: i64,
) -> Option<(u32, usize)> {
    if c[axis] <= 4 {
        let n = level.neighbors[t as usize][neighbor_slot(unit(d) * s)];
        if n != NONE {
            let stride = [
                1,
                if axis == 0 { 6 } else { 5 },
                if axis == 2 { 25 } else { 30 },
            ];
            return Some((n, (i as i64 - s * 4 * stride[d]) as usize));
        }
    }
    let mut q = c;
    q[d] += s;
    owner(level, t, axis, q)
}

/// Like [`owner`] for any global lattice coordinate of the level (hash lookup when the tile is
/// not a 26-neighbour of `hint`).
fn owner_global(level: &Level, hint: u32, axis: usize, g: I64Vec3) -> Option<(u32, usize)> {
    let origin = level.coords[hint as usize] * TILE;
    let c = g - origin;
    if floor_div3(c, TILE).abs().max_element() <= 1 {
        return owner(level, hint, axis, c);
    }
    let tc = floor_div3(g, TILE);
    let t = *level.map.get(&tc).or_else(|| {
        let mut b = tc;
        b[axis] -= 1;
        level.map.get(&b)
    })?;
    owner(level, t, axis, g - level.coords[t as usize] * TILE)
}

/// Whether a tile of `level` holds voxel `v` (global coordinate).
fn has_voxel(level: &Level, hint: u32, v: I64Vec3) -> bool {
    let tc = floor_div3(v, TILE);
    let d = tc - level.coords[hint as usize];
    if d.abs().max_element() <= 1 {
        level.neighbors[hint as usize][neighbor_slot(d)] != NONE
    } else {
        level.map.contains_key(&tc)
    }
}

/// Flags `≥ threshold` become 1, the others (NaN included) 0, on every slot.
fn normalise(known: &mut FaceChannel, levels: u8, threshold: f32) {
    for l in 0..levels {
        known.level_mut(l).par_iter_mut().for_each(|b| {
            for v in b.iter_mut() {
                *v = if *v >= threshold { 1.0 } else { 0.0 };
            }
        });
    }
}

/// Rebuilds level-of-detail values and flags: restricted velocities, and a flag of 1 on a
/// level-of-detail face exactly when all 25 fine faces under it are known (the mean of 0/1
/// flags is 1 only then, exactly, in f64 → f32). Only owned faces change: the mirrors keep
/// what they held (the layers read owned faces only) until [`sync_all`]. The flags of the
/// finest level are 0/1 already (restriction writes coarser levels only), so only the coarser
/// ones are normalised.
fn restrict_all(topo: &Topology, velocities: &mut [&mut FaceChannel], known: &mut FaceChannel) {
    for v in velocities.iter_mut() {
        v.restrict_owned(topo);
    }
    known.restrict_owned(topo);
    normalise(known, topo.num_levels().saturating_sub(1), 1.0);
}

/// The mirror refresh that [`restrict_all`] leaves out, once at the end.
fn sync_all(topo: &Topology, velocities: &mut [&mut FaceChannel], known: &mut FaceChannel) {
    for v in velocities.iter_mut() {
        v.sync_mirrors(topo);
    }
    known.sync_mirrors(topo);
}

/// 1.0 on every face whose velocity is known: a face that touches a liquid leaf voxel
/// (`liquid_phi < 0` at the voxel centre, the voxel's own value) at the face's level — the faces
/// the pressure projection updates (a side across a jump is the coarser leaf covering it; a
/// side in a refined voxel means the face is stored at the finer level instead) — plus, across
/// jumps, the level-of-detail faces that [`FaceChannel::restrict`] rebuilds from 25 known fine
/// faces; 0.0 elsewhere. Mirrors in sync.
pub fn known_faces(tree: &TileTree, liquid_phi: &str) -> Result<FaceChannel, FlipError> {
    let topo = tree.topology();
    let phi = tree.channel::<f32>(liquid_phi)?;
    // Which tiles hold a liquid leaf voxel: a tile whose neighbourhood (and its parent's) has
    // none cannot have a face touching one.
    let wet: Vec<Vec<bool>> = (0..topo.num_levels())
        .map(|l| {
            let lv = &topo.levels[l as usize];
            phi.level(l)
                .par_iter()
                .enumerate()
                .map(|(t, b)| {
                    let mask = lv.child_mask[t];
                    b.iter()
                        .enumerate()
                        .any(|(v, &p)| p < 0.0 && mask >> v & 1 == 0)
                })
                .collect()
        })
        .collect();
    let near_wet = |l: u8, t: u32| {
        let any = |l: u8, t: u32| {
            topo.levels[l as usize].neighbors[t as usize]
                .iter()
                .any(|&n| n != NONE && wet[l as usize][n as usize])
        };
        any(l, t) || (l > 0 && any(l - 1, topo.levels[l as usize].parent[t as usize]))
    };
    let mut known = FaceChannel::new("known", topo, 0.0);
    for l in 0..topo.num_levels() {
        known
            .level_mut(l)
            .par_iter_mut()
            .enumerate()
            .for_each(|(t, b)| {
                let id = TileId::new(l, t as u32);
                if near_wet(l, t as u32) {
                    known_tile(topo, phi, id, b);
                }
            });
    }
    // The finest level holds 0/1 flags only (restriction writes coarser levels).
    known.restrict(topo);
    normalise(&mut known, topo.num_levels().saturating_sub(1), 1.0);
    Ok(known)
}

/// Marks the faces of one tile that touch a liquid leaf voxel at the tile's level.
fn known_tile(topo: &Topology, phi: &Channel<f32>, id: TileId, b: &mut FaceBlock) {
    let origin = topo.tile_origin_voxel(id).unwrap_or(I64Vec3::ZERO);
    // Some(liquid) for a leaf side, None for a refined one.
    let side = |g: I64Vec3| match cover(topo, id, g) {
        Cover::Same { refined: true, .. } => None,
        Cover::Same { tile, voxel, .. } | Cover::Coarser { tile, voxel } => {
            Some(phi.level(tile.level)[tile.index as usize][voxel as usize] < 0.0)
        }
        Cover::Outside => Some(false),
    };
    // The tile's own voxels, looked up directly (what `side` gives for them); `cover` only
    // for the sides in a neighbouring tile.
    let mask = topo.child_mask(id).unwrap_or(0);
    let values = &phi.level(id.level)[id.index as usize];
    let own: [Option<bool>; TILE_VOXELS] =
        std::array::from_fn(|v| (mask >> v & 1 == 0).then(|| values[v] < 0.0));
    let side_at = |local: I64Vec3| {
        if local.min_element() >= 0 && local.max_element() < TILE {
            own[voxel_index(local.x, local.y, local.z)]
        } else {
            side(origin + local)
        }
    };
    for axis in 0..3 {
        let owns = owns_upper(topo, id, axis).unwrap_or(false);
        for (i, v) in b.iter_mut().enumerate() {
            let (a, c) = face_local(i);
            if a != axis || (c[axis] == 5 && !owns) {
                continue;
            }
            if let (Some(l), Some(u)) = (side_at(c - unit(axis)), side_at(c)) {
                if l || u {
                    *v = 1.0;
                }
            }
        }
    }
}

/// Fills unknown faces (known == 0) layer by layer from known neighbours: each layer, every
/// unknown face with at least one known face among its 6 same-axis neighbours takes their mean
/// and becomes known (Jacobi: a layer reads the previous layer only, so the result does not
/// depend on the order or the thread count). Faces farther than `layers` from any known face
/// are set to 0. Works on every level, finest first: neighbours are looked up across tiles; at a
/// resolution jump a face with no same-level neighbour tile reads the coarser level's value at
/// its position (as FaceField does) if that one is known (renormalised over the known coarse
/// faces of the interpolation stencil); after each level the coarser
/// level-of-detail faces are restricted from it (known when their 25 fine faces are), and the
/// end is `restrict` (which syncs the mirrors), so every face has its level-of-detail value.
/// `known` is updated in place (1.0 where filled); a flag counts as known when it is ≥ 0.5.
pub fn extrapolate_faces(
    topo: &Topology,
    velocity: &mut FaceChannel,
    known: &mut FaceChannel,
    opts: &ExtrapolateOptions,
) -> Result<ExtrapolateStats, FlipError> {
    extrapolate_faces_many(topo, &mut [velocity], known, opts)
}

/// Most fields one [`extrapolate_faces_many`] call fills.
pub const MAX_FIELDS: usize = 4;

/// [`extrapolate_faces`] of several face fields that share the known faces (the liquid
/// step's P2G and projected velocities): which faces a layer fills depends on the flags
/// alone, so one pass walks the faces, their neighbours and the coarse fallbacks once and
/// fills every field. Each field ends as [`extrapolate_faces`] alone would leave it
/// (bit-identical for finite values; a coarse fallback counts as known by its flags, so a
/// non-finite coarse value spreads instead of being skipped). At most [`MAX_FIELDS`] fields.
pub fn extrapolate_faces_many(
    topo: &Topology,
    velocities: &mut [&mut FaceChannel],
    known: &mut FaceChannel,
    opts: &ExtrapolateOptions,
) -> Result<ExtrapolateStats, FlipError> {
    if opts.layers == 0 {
        return Err(FlipError::BadParameter {
            name: "layers",
            why: "must be at least 1 (faces to fill around the known ones), got 0".into(),
        });
    }
    if velocities.is_empty() || velocities.len() > MAX_FIELDS {
        return Err(FlipError::BadParameter {
            name: "velocities",
            why: format!(
                "1 to {MAX_FIELDS} fields per extrapolation, got {}",
                velocities.len()
            ),
        });
    }
    for v in velocities.iter() {
        check_faces(topo, v)?;
    }
    check_faces(topo, known)?;
    normalise(known, topo.num_levels(), 0.5);
    let mut stats = ExtrapolateStats::default();
    for l in (0..topo.num_levels()).rev() {
        restrict_all(topo, velocities, known);
        let (filled, layers) = extrapolate_level(topo, l, velocities, known, opts.layers);
        stats.filled += filled;
        stats.layers = stats.layers.max(layers);
    }
    restrict_all(topo, velocities, known);
    sync_all(topo, velocities, known);
    Ok(stats)
}

/// The coarser level's face field at the level-`l` lattice point `g`: FaceField's trilinear
/// interpolation of the nested coarse faces, over the known ones (weights renormalised; the
/// weights are non-negative, so the value stays within the known values), for every field of
/// `cv` into `out`; `false` (and `out` untouched) when none of them is known.
fn coarse_value(
    coarse: &Level,
    cv: &[&[FaceBlock]],
    ck: &[FaceBlock],
    hint: u32,
    axis: usize,
    g: I64Vec3,
    out: &mut [f32],
) -> bool {
    let tc = floor_div3(g, TILE);
    let local = g - tc * TILE;
    // Outside the coarser level's voxels (past the domain), FaceField reads no coarse value.
    let below = (local[axis] == 0).then(|| tc - unit(axis));
    if !has_voxel(coarse, hint, tc) && !below.is_some_and(|b| has_voxel(coarse, hint, b)) {
        return false;
    }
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
    let mut acc = [0.0f64; MAX_FIELDS];
    let mut wsum = 0.0;
    for (k, &wz) in w[2].iter().enumerate() {
        for (j, &wy) in w[1].iter().enumerate() {
            for (i, &wx) in w[0].iter().enumerate() {
                let wt = wx * wy * wz;
                if wt == 0.0 {
                    continue;
                }
                let q = tc + I64Vec3::new(i as i64 - 1, j as i64 - 1, k as i64 - 1);
                if let Some((t, s)) = owner_global(coarse, hint, axis, q) {
                    if ck[t as usize][s] >= 1.0 {
                        for (a, f) in acc.iter_mut().zip(cv) {
                            *a += wt * f[t as usize][s] as f64;
                        }
                        wsum += wt;
                    }
                }
            }
        }
    }
    if wsum > 0.0 {
        for (o, a) in out.iter_mut().zip(acc) {
            *o = (a / wsum) as f32;
        }
    }
    wsum > 0.0
}

/// Slots of a tile's coarse-fallback cache: per axis block, neighbour direction and side, the
/// 6 × 6 (at most) face coordinates across that direction.
const GHOSTS: usize = 3 * 3 * 2 * 36;

/// `slot_of` of a tile without layer buffers (its faces are the incoming ones).
const NO_SLOT: u32 = u32::MAX;

/// `ghost_of` of a tile without a coarse-fallback cache.
const NO_GHOSTS: usize = u32::MAX as usize;

/// Cache slot of the neighbour of face `c` (axis block `axis`) one step along `d` by `s`.
#[inline]
fn ghost_index(axis: usize, d: usize, s: i64, c: I64Vec3) -> usize {
    let (e1, e2) = ((d + 1) % 3, (d + 2) % 3);
    ((axis * 3 + d) * 2 + (s > 0) as usize) * 36 + (c[e1] * 6 + c[e2]) as usize
}

/// Where a known neighbour's value comes from.
#[derive(Clone, Copy)]
enum Source {
    /// Tile and slot of this level (in the layer's read buffers).
    Face(u32, usize),
    /// Slot of the tile's coarse-fallback cache.
    Ghost(usize),
}

/// Whether any, and whether all, of a tile's owned faces are known (`owns`: which upper
/// planes it owns); mirror planes are not looked at.
fn owned_known(k: &FaceBlock, owns: [bool; 3]) -> (bool, bool) {
    let (mut any, mut all) = (false, true);
    for (&k, &p) in k.iter().zip(UPPER_PLANE.iter()) {
        if p != 0 && !owns[p as usize - 1] {
            continue;
        }
        let known = k >= 1.0;
        any |= known;
        all &= known;
    }
    (any, all)
}

/// Per block slot: axis + 1 for a face of the upper plane (slot 5 along its axis), else 0.
static UPPER_PLANE: [u8; FACE_BLOCK] = upper_plane_table();

const fn upper_plane_table() -> [u8; FACE_BLOCK] {
    let mut t = [0u8; FACE_BLOCK];
    let mut i = 0;
    while i < FACE_BLOCK {
        let axis = i / AXIS_FACES;
        let r = i % AXIS_FACES;
        let along = match axis {
            0 => r % 6,
            1 => (r / 5) % 6,
            _ => r / 25,
        };
        if along == 5 {
            t[i] = axis as u8 + 1;
        }
        i += 1;
    }
    t
}

/// Jacobi layers on one level of every field; returns the faces filled and the layers that
/// filled any.
fn extrapolate_level(
    topo: &Topology,
    l: u8,
    velocities: &mut [&mut FaceChannel],
    known: &mut FaceChannel,
    layers: u32,
) -> (usize, u32) {
    let level = &topo.levels[l as usize];
    let n = level.len();
    let nf = velocities.len();
    if n == 0 {
        return (0, 0);
    }
    // The level as it came in: a tile outside the working set below is unchanged, so its
    // faces are read (and finally zeroed where unknown) here.
    let orig_v: Vec<&[FaceBlock]> = velocities.iter().map(|v| v.level(l)).collect();
    let orig_k: &[FaceBlock] = known.level(l);
    let coarse_v: Vec<&[FaceBlock]> = if l > 0 {
        velocities.iter().map(|v| v.level(l - 1)).collect()
    } else {
        Vec::new()
    };
    let coarse = (l > 0).then(|| (&topo.levels[l as usize - 1], known.level(l - 1)));
    // Per tile: which upper planes it owns, and whether a face-neighbour tile is missing
    // (only then can a neighbour lookup fall back to the coarser level).
    let owns: Vec<[bool; 3]> = (0..n)
        .map(|t| std::array::from_fn(|a| level.neighbors[t][neighbor_slot(unit(a))] == NONE))
        .collect();
    let at_jump: Vec<bool> = (0..n)
        .map(|t| {
            coarse.is_some()
                && (0..3).any(|a| {
                    level.neighbors[t][neighbor_slot(unit(a))] == NONE
                        || level.neighbors[t][neighbor_slot(-unit(a))] == NONE
                })
        })
        .collect();
    // Per tile, over its owned faces only (the mirrors may be stale here, see `restrict_all`;
    // a known mirror's owner is a neighbour whose own flag counts): whether any face is known
    // (the first layer's front) and whether all are (the tile can fill nothing: it gets no
    // layer buffers and no coarse fallbacks, and is read from the incoming level).
    let (any_known, all_known): (Vec<bool>, Vec<bool>) = orig_k
        .par_iter()
        .zip(owns.par_iter())
        .map(|(b, &o)| owned_known(b, o))
        .unzip();
    // Past a jump a tile reads the coarse level's faces within two coarse voxels of its
    // parent voxel, all in the parent tile's neighbourhood: where none of those is known, no
    // coarse fallback is either (the cache below would hold only unknown slots).
    let coarse_near: Vec<bool> = match coarse {
        Some((cl, ck)) => {
            let any: Vec<bool> = ck.par_iter().map(|b| b.iter().any(|&k| k >= 1.0)).collect();
            (0..cl.len())
                .into_par_iter()
                .map(|p| {
                    cl.neighbors[p]
                        .iter()
                        .any(|&m| m != NONE && any[m as usize])
                })
                .collect()
        }
        None => Vec::new(),
    };
    let needs_ghosts: Vec<bool> = (0..n)
        .map(|t| at_jump[t] && !all_known[t] && coarse_near[level.parent[t] as usize])
        .collect();
    // The coarse values past the jump do not change during this level's layers: computed once
    // per tile at a jump that may read a known one (`ghost_of` its index there), with a flag
    // per slot saying whether a known coarse face contributes; values of tile g, field f,
    // slot s at (g · nf + f) · GHOSTS + s.
    let mut ghost_of = vec![NO_GHOSTS as u32; n];
    let mut jumps = 0u32;
    for (t, &j) in needs_ghosts.iter().enumerate() {
        if j {
            ghost_of[t] = jumps;
            jumps += 1;
        }
    }
    let jump_tiles: Vec<usize> = (0..n).filter(|&t| needs_ghosts[t]).collect();
    let mut ghost_v = vec![0.0f32; jump_tiles.len() * nf * GHOSTS];
    let mut ghost_k = vec![false; jump_tiles.len() * GHOSTS];
    if let Some((cl, ck)) = coarse {
        ghost_v
            .par_chunks_mut(nf * GHOSTS)
            .zip(ghost_k.par_chunks_mut(GHOSTS))
            .zip(jump_tiles.par_iter())
            .for_each(|((gv, gk), &t)| {
                let origin = level.coords[t] * TILE;
                let mut vals = [0.0f32; MAX_FIELDS];
                for d in 0..3 {
                    for s in [-1i64, 1] {
                        // A step out of the block along d lands in the face neighbour that
                        // way; where it exists, every such face has an owner.
                        if level.neighbors[t][neighbor_slot(unit(d) * s)] != NONE {
                            continue;
                        }
                        let (e1, e2) = ((d + 1) % 3, (d + 2) % 3);
                        for axis in 0..3 {
                            let top = |e: usize| 4 + (e == axis) as i64;
                            let mut c = I64Vec3::ZERO;
                            c[d] = if s < 0 { 0 } else { top(d) };
                            for i1 in 0..=top(e1) {
                                for i2 in 0..=top(e2) {
                                    c[e1] = i1;
                                    c[e2] = i2;
                                    let mut q = c;
                                    q[d] += s;
                                    if owner(level, t as u32, axis, q).is_some() {
                                        continue;
                                    }
                                    let gi = ghost_index(axis, d, s, c);
                                    let out = &mut vals[..nf];
                                    if coarse_value(
                                        cl,
                                        &coarse_v,
                                        ck,
                                        level.parent[t],
                                        axis,
                                        origin + q,
                                        out,
                                    ) {
                                        gk[gi] = true;
                                        for (f, &v) in out.iter().enumerate() {
                                            gv[f * GHOSTS + gi] = v;
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
            });
    }
    let (mut filled, mut done) = (0usize, 0u32);
    // A layer fills faces only in tiles next to the front, so only those tiles get double
    // buffers (a layer reads `cur` only and writes `next`; the fields of slot s are adjacent,
    // field f at s · nf + f): `slot_of` maps a tile to its slot, and a tile joins when it
    // first becomes active. Its buffers start as its incoming faces, which every tile outside
    // still holds, so a layer reads `cur` for a tile with a slot and the incoming level for
    // any other.
    let mut slot_of = vec![NO_SLOT; n];
    let mut tiles: Vec<u32> = Vec::new();
    let mut cur_v: Vec<FaceBlock> = Vec::new();
    let mut next_v: Vec<FaceBlock> = Vec::new();
    let mut cur_k: Vec<FaceBlock> = Vec::new();
    let mut next_k: Vec<FaceBlock> = Vec::new();
    // Per slot: whether its `next` buffers differ from `cur` (after the swap, exactly the
    // tiles the layer filled faces in): only those are copied, and only their neighbourhoods
    // are visited again, so a layer costs the tiles at the front, not the whole level.
    let mut stale: Vec<bool> = Vec::new();
    let mut active = vec![false; n];
    for layer in 1..=layers {
        // A tile fills a face only from its own and its 26 neighbours' faces (and the fixed
        // coarse values past a jump). After the first layer, a tile none of whose
        // neighbourhood filled anything in the last layer sees what it saw then, and it
        // filled nothing then: it is skipped (interior tiles, the settled parts of the front).
        if layer == 1 {
            active.par_iter_mut().enumerate().for_each(|(t, a)| {
                *a = !all_known[t]
                    && (needs_ghosts[t]
                        || level.neighbors[t]
                            .iter()
                            .any(|&m| m != NONE && any_known[m as usize]))
            });
        } else {
            active.iter_mut().for_each(|a| *a = false);
            for (s, _) in stale.iter().enumerate().filter(|(_, &st)| st) {
                for &m in &level.neighbors[tiles[s] as usize] {
                    if m != NONE && !all_known[m as usize] {
                        active[m as usize] = true;
                    }
                }
            }
        }
        let joining: Vec<usize> = (0..n)
            .filter(|&t| active[t] && slot_of[t] == NO_SLOT)
            .collect();
        for &t in &joining {
            slot_of[t] = tiles.len() as u32;
            tiles.push(t as u32);
        }
        // The copies in parallel (they are most of a layer's set-up on the first layer).
        let fields = |i: usize| orig_v[i % nf][joining[i / nf]];
        cur_v.par_extend((0..joining.len() * nf).into_par_iter().map(fields));
        next_v.par_extend((0..joining.len() * nf).into_par_iter().map(fields));
        cur_k.par_extend(joining.par_iter().map(|&t| orig_k[t]));
        next_k.par_extend(joining.par_iter().map(|&t| orig_k[t]));
        stale.resize(tiles.len(), false);
        let k_of = |o: u32| match slot_of[o as usize] {
            NO_SLOT => &orig_k[o as usize],
            s => &cur_k[s as usize],
        };
        let v_of = |o: u32, f: usize| match slot_of[o as usize] {
            NO_SLOT => &orig_v[f][o as usize],
            s => &cur_v[s as usize * nf + f],
        };
        let per_slot: Vec<usize> = next_v
            .par_chunks_mut(nf)
            .zip(next_k.par_iter_mut())
            .enumerate()
            .map(|(slot, (nv, nk))| {
                if stale[slot] {
                    nv.copy_from_slice(&cur_v[slot * nf..(slot + 1) * nf]);
                    *nk = cur_k[slot];
                }
                let t = tiles[slot];
                if !active[t as usize] {
                    return 0;
                }
                let g = ghost_of[t as usize] as usize;
                let kt = &cur_k[slot];
                let mut filled = 0;
                for axis in 0..3 {
                    // Slots per dimension and strides of this axis block (x fastest).
                    let dims = [
                        if axis == 0 { 6 } else { 5 },
                        if axis == 1 { 6 } else { 5 },
                        if axis == 2 { 6 } else { 5 },
                    ];
                    let stride = [1i64, dims[0], dims[0] * dims[1]];
                    // Largest coordinate of an owned face per dimension.
                    let mut top = [4i64; 3];
                    if owns[t as usize][axis] {
                        top[axis] = 5;
                    }
                    let base = axis * AXIS_FACES;
                    for z in 0..=top[2] {
                        for y in 0..=top[1] {
                            for x in 0..=top[0] {
                                let i = base + (x + y * stride[1] + z * stride[2]) as usize;
                                if kt[i] >= 1.0 {
                                    continue;
                                }
                                let c = I64Vec3::new(x, y, z);
                                let mut sources = [Source::Ghost(0); 6];
                                let mut m = 0usize;
                                for d in 0..3 {
                                    for s in [-1i64, 1] {
                                        let q = c[d] + s;
                                        let source = if (0..=top[d]).contains(&q) {
                                            let j = (i as i64 + s * stride[d]) as usize;
                                            (kt[j] >= 1.0).then_some(Source::Face(t, j))
                                        } else {
                                            match owner_across(level, t, axis, c, i, d, s) {
                                                Some((o, j)) => (k_of(o)[j] >= 1.0)
                                                    .then_some(Source::Face(o, j)),
                                                // Past a jump, the coarse fallback; at the
                                                // domain's edge (no cache), nothing.
                                                None if g != NO_GHOSTS => {
                                                    let gi = ghost_index(axis, d, s, c);
                                                    ghost_k[g * GHOSTS + gi]
                                                        .then_some(Source::Ghost(gi))
                                                }
                                                None => None,
                                            }
                                        };
                                        if let Some(src) = source {
                                            sources[m] = src;
                                            m += 1;
                                        }
                                    }
                                }
                                if m == 0 {
                                    continue;
                                }
                                // Each field's mean, summed in the neighbours' order.
                                for (f, out) in nv.iter_mut().enumerate() {
                                    let mut sum = 0.0f64;
                                    for src in &sources[..m] {
                                        sum += match *src {
                                            Source::Face(o, j) => v_of(o, f)[j] as f64,
                                            Source::Ghost(gi) => {
                                                ghost_v[(g * nf + f) * GHOSTS + gi] as f64
                                            }
                                        };
                                    }
                                    out[i] = (sum / m as f64) as f32;
                                }
                                nk[i] = 1.0;
                                filled += 1;
                            }
                        }
                    }
                }
                filled
            })
            .collect();
        std::mem::swap(&mut cur_v, &mut next_v);
        std::mem::swap(&mut cur_k, &mut next_k);
        let count: usize = per_slot.iter().sum();
        if count == 0 {
            break;
        }
        for (s, &f) in stale.iter_mut().zip(&per_slot) {
            *s = f > 0;
        }
        filled += count;
        done = layer;
    }
    // Beyond the layers: zero (mirrors and level-of-detail faces are rebuilt by restrict).
    drop(orig_v);
    for (f, vel) in velocities.iter_mut().enumerate() {
        vel.level_mut(l)
            .par_iter_mut()
            .enumerate()
            .for_each(|(t, b)| {
                let k = match slot_of[t] {
                    NO_SLOT => &orig_k[t],
                    s => {
                        *b = cur_v[s as usize * nf + f];
                        &cur_k[s as usize]
                    }
                };
                for (v, &k) in b.iter_mut().zip(k.iter()) {
                    if k < 1.0 {
                        *v = 0.0;
                    }
                }
            });
    }
    known
        .level_mut(l)
        .par_iter_mut()
        .zip(slot_of.par_iter())
        .for_each(|(k, &s)| {
            if s != NO_SLOT {
                *k = cur_k[s as usize];
            }
        });
    (filled, done)
}

/// Marks as known (1.0) the faces that particles reached (`weight > 0`) away from the liquid
/// and from the solids: neither voxel beside the face has a known face (so it is not next to a
/// liquid voxel), and `solid_phi` at both voxels is above `distance` finest voxels (a coarse
/// voxel's own size would keep every coarse face of a small box from flying). Spray and lone particles then keep their own velocity (plus the body forces) and fly
/// ballistically, instead of taking a velocity extrapolated from liquid that may be far away
/// (or zero where there is none). Faces next to the liquid are still extrapolated from it,
/// whose velocity is divergence free. The liquid's level set is not used: a lone particle's
/// own sphere is too small to make a liquid voxel but would hide it from a distance test.
/// Returns the faces marked.
pub fn mark_spray_faces(
    tree: &TileTree,
    solid_phi: &str,
    weight: &FaceChannel,
    known: &mut FaceChannel,
    distance: f32,
) -> Result<usize, FlipError> {
    let topo = tree.topology();
    check_faces(topo, weight)?;
    check_faces(topo, known)?;
    let solid = tree.channel::<f32>(solid_phi)?;
    let refined = |l: u8, g: I64Vec3| {
        let tc = floor_div3(g, TILE);
        topo.find_tile(l, tc).is_some_and(|t| {
            let v = g - tc * TILE;
            let i = (v.z * 25 + v.y * 5 + v.x) as u32;
            topo.child_mask(t).unwrap_or(0) >> i & 1 == 1
        })
    };
    let mut marked = 0;
    let far = distance * topo.voxel_size(topo.num_levels() - 1) as f32;
    for l in 0..topo.num_levels() {
        // The flags before this level's marking: a face marked here must not make its
        // neighbours look liquid-adjacent (and the result must not depend on the tile order).
        let before: Vec<FaceBlock> = known.level(l).to_vec();
        let near_liquid = |g: I64Vec3| {
            let tc = floor_div3(g, TILE);
            topo.find_tile(l, tc).is_some_and(|t| {
                let c = g - tc * TILE;
                let b = &before[t.index as usize];
                (0..3).any(|a| {
                    let e = c + unit(a);
                    b[face_index(a, c.x, c.y, c.z)] >= 0.5 || b[face_index(a, e.x, e.y, e.z)] >= 0.5
                })
            })
        };
        marked += known
            .level_mut(l)
            .par_iter_mut()
            .zip(weight.level(l).par_iter())
            .zip(topo.tile_coords(l).par_iter())
            .map_init(
                || crate::tree::Accessor::new(topo, solid),
                |sol, ((k, w), &tc)| {
                    let o = tc * TILE;
                    let mut n = 0;
                    for (f, (k, &w)) in k.iter_mut().zip(w.iter()).enumerate() {
                        if *k >= 0.5 || w <= 0.0 {
                            continue;
                        }
                        let (axis, c) = face_local(f);
                        let g = o + c;
                        let below = g - unit(axis);
                        // Only faces stored at their own level: a level-of-detail face of a
                        // refined voxel is rebuilt from the finer faces (and read by the finer
                        // level's extrapolation), so its unprojected velocity must not stay.
                        if refined(l, g) || refined(l, below) {
                            continue;
                        }
                        if !near_liquid(g)
                            && !near_liquid(below)
                            && sol.value_at(l, g, Interp::Linear) > far
                            && sol.value_at(l, below, Interp::Linear) > far
                        {
                            *k = 1.0;
                            n += 1;
                        }
                    }
                    n
                },
            )
            .sum::<usize>();
    }
    Ok(marked)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn upper_plane_table_marks_slot_5_along_each_axis() {
        for (i, &p) in UPPER_PLANE.iter().enumerate() {
            let (axis, c) = face_local(i);
            assert_eq!(p, if c[axis] == 5 { axis as u8 + 1 } else { 0 }, "slot {i}");
        }
        // Owned faces: slots 0..=4 along the axis always, slot 5 only where owned.
        let mut k = [0.0f32; FACE_BLOCK];
        assert_eq!(owned_known(&k, [true; 3]), (false, false));
        for (i, v) in k.iter_mut().enumerate() {
            let (axis, c) = face_local(i);
            *v = if c[axis] == 5 { 0.0 } else { 1.0 };
        }
        assert_eq!(owned_known(&k, [false; 3]), (true, true));
        assert_eq!(owned_known(&k, [false, true, false]), (true, false));
    }

    /// The shortcut agrees with [`owner`] on every step out of every tile of a tree with
    /// missing neighbours (domain edges and a hole), for every owned face and direction.
    #[test]
    fn owner_across_agrees_with_owner() {
        use crate::math::DVec3;
        use crate::tree::TreeSpec;
        let spec = TreeSpec::new(DVec3::ZERO, 1.0, 1).unwrap();
        let roots: Vec<I64Vec3> = (0..27)
            .map(|i| I64Vec3::new(i % 3, (i / 3) % 3, i / 9))
            .filter(|&c| c != I64Vec3::new(1, 1, 2))
            .collect();
        let tree = TileTree::build(spec, &roots, |_| false).unwrap();
        let level = &tree.topology().levels[0];
        let mut checked = 0;
        for t in 0..level.len() as u32 {
            for i in 0..FACE_BLOCK {
                let (axis, c) = face_local(i);
                let owns = level.neighbors[t as usize][neighbor_slot(unit(axis))] == NONE;
                if c[axis] == 5 && !owns {
                    continue;
                }
                for d in 0..3 {
                    let top = if d == axis && owns { 5 } else { 4 };
                    for s in [-1i64, 1] {
                        if (0..=top).contains(&(c[d] + s)) {
                            continue;
                        }
                        let mut q = c;
                        q[d] += s;
                        assert_eq!(
                            owner_across(level, t, axis, c, i, d, s),
                            owner(level, t, axis, q),
                            "tile {t} face {i} step {d} {s}"
                        );
                        checked += 1;
                    }
                }
            }
        }
        assert!(checked > 10_000, "{checked}");
    }
}
