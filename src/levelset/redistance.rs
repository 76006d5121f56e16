//! Adaptive fast-sweeping redistancing.
//!
//! 1. The input level set is restricted fine-to-coarse by the tree's restriction, so every
//!    level holds a consistent φ.
//! 2. Coarse-to-fine, at each level: voxels with a sign change to a face neighbour get the
//!    first-order distance `φ/|∇φ|` (central differences; exact for planes, second-order for a
//!    smooth distorted φ) and are frozen; the other voxels are seeded with the prolongation of the
//!    already-finished coarser level (level 0: "far", ±1e30) with the sign of φ.
//! 3. Each level is then swept: every tile builds its haloed tile of the current distance
//!    (same-level neighbours, or the prolonged coarser result where absent) and runs the
//!    eight Gauss-Seidel orderings of the Godunov eikonal update over its 125 voxels. Tiles
//!    read the level as the last pass left it and their results are written after the pass
//!    (Jacobi between tiles), so the result does not depend on the thread count; passes repeat
//!    until the largest change is below the tolerance, and after the first pass only tiles
//!    with a changed tile among their 27 neighbours sweep. The active tiles go eight at a time
//!    through one AVX2 sweep (`sweep_lanes`, one tile per lane, the scalar `sweep_tile`'s bits),
//!    and the ghost voxels of their halos (prolonged from the coarser levels, which are fixed
//!    meanwhile) are built once per level sweep (`GhostCache`).
//! 4. Fine to coarse (`correct_coarse`): each coarser level's refined voxels are frozen at the
//!    restriction of the finer result, the leaves next to them are set from it, and the other
//!    leaves are swept again. Next to the finest band those leaves are a least-squares fit that
//!    makes the linear prolongation into the band's halo ring continue the band's values
//!    (`fit_band_edge`), because every difference across the band's edge reads them there.
//! 5. The result replaces φ on every level, and the level-of-detail values are restricted again.

use super::LevelSetError;
use crate::math::{
    prolongation_weights, voxel_index, voxel_local, I64Vec3, Interp, HALO_VOXELS, TILE_VOXELS,
};
use crate::tree::{build_halo, Block, Channel, ChannelSpec, Halo, Restriction, TileId, TileTree};
use crate::tree::{Topology, TreeError, Value};
use rayon::prelude::*;

/// Far value for voxels that no front has reached yet.
const FAR: f32 = 1e30;
const N7: usize = 7;

/// Parameters of [`redistance`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RedistanceOptions {
    /// Stop sweeping a level when no voxel changed by more than this fraction of its voxel size.
    pub tolerance: f32,
    /// Upper bound on sweep passes per level.
    pub max_passes: usize,
    /// After the coarse-to-fine pass, correct the coarser levels fine-to-coarse from the finer
    /// result (refined voxels frozen at its restriction, leaves next to them set from it, the
    /// other leaves swept again). The finest level is the same either way; without it the
    /// coarse leaves around a band keep their own, coarser interface estimate.
    pub correct_coarse: bool,
    /// With `correct_coarse`: fit the leaves next to the finest band so that the linear
    /// prolongation into the band's halo ring continues the band's values (least squares over
    /// the ring voxels), instead of the linear expansion of the nearest refined voxel. This is
    /// what differences across the band's edge read (6.4 % → 4.4 % worst |∇φ| − 1 on the
    /// distorted sphere of tests/levelset.rs).
    pub fit_band_edge: bool,
    /// Sweep only a band of tiles around the interface: `Some(b)` keeps exact (as swept
    /// everywhere) the tiles within `b` tiles of one holding an interface voxel, and pass `p`
    /// of `max_passes` sweeps only the tiles within `b + max_passes − p` tiles (what those
    /// tiles read by the last pass: a pass reads the previous one's tiles one tile around).
    /// Tiles beyond keep the sign and a rougher distance (the prolonged coarser level's,
    /// partly swept). `None`: every tile, every pass.
    pub band: Option<usize>,
}

impl Default for RedistanceOptions {
    fn default() -> Self {
        Self {
            tolerance: 1e-4,
            max_passes: 500,
            correct_coarse: true,
            fit_band_edge: true,
            band: None,
        }
    }
}

/// What happened at one level.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LevelReport {
    pub level: u8,
    pub tiles: usize,
    /// Voxels frozen next to the interface.
    pub frozen: usize,
    /// Sweep passes (one pass = every tile, eight orderings).
    pub passes: usize,
    /// Largest change of the last pass, in voxels of this level.
    pub last_change: f32,
    /// Passes of the fine-to-coarse correction (the level's refined voxels frozen at the
    /// restriction of the finer result); 0 on the finest level.
    pub correction_passes: usize,
}

/// Replaces the `f32` level set `name` by the signed distance to its zero set, on every level
/// of the tree. Values equal to the channel's background are treated as "no data" when looking
/// for sign changes (the domain edge is not an interface).
pub fn redistance(
    tree: &mut TileTree,
    name: &str,
    opts: &RedistanceOptions,
) -> Result<Vec<LevelReport>, LevelSetError> {
    if !(opts.tolerance > 0.0 && opts.tolerance.is_finite()) {
        return Err(LevelSetError::BadParameter {
            name: "tolerance",
            why: format!("must be finite and > 0, got {}", opts.tolerance),
        });
    }
    if opts.max_passes == 0 {
        return Err(LevelSetError::BadParameter {
            name: "max_passes",
            why: "must be at least 1".into(),
        });
    }
    let bg = tree.channel::<f32>(name)?.spec.background;
    tree.restrict::<f32>(name)?;
    let a_name = format!("{name}.__redistance_a");
    tree.add_channel(ChannelSpec::new(
        &a_name,
        bg,
        Restriction::Mean,
        Interp::Linear,
    ))?;
    let result = run(tree, name, &a_name, bg, opts);
    if result.is_ok() {
        let levels = tree.topology().num_levels();
        let (_, a, phi) = tree.split_pair::<f32, f32>(&a_name, name)?;
        for l in 0..levels {
            phi.level_mut(l).copy_from_slice(a.level(l));
        }
        tree.restrict::<f32>(name)?;
    }
    tree.remove_channel(&a_name)?;
    result
}

fn run(
    tree: &mut TileTree,
    phi_name: &str,
    a_name: &str,
    bg: f32,
    opts: &RedistanceOptions,
) -> Result<Vec<LevelReport>, LevelSetError> {
    let levels = tree.topology().num_levels();
    let mut reports = Vec::new();
    let mut interface: Vec<Vec<u128>> = Vec::new();
    let seeds = SeedStencil::new();
    // Coarse to fine: each level starts from the finished coarser one.
    for l in 0..levels {
        let tiles = tree.topology().tiles_at(l);
        if tiles == 0 {
            break;
        }
        let h = tree.spec().voxel_size(l) as f32;
        // Initialise: frozen interface voxels and seeds from the coarser level.
        let init: Vec<(Block<f32>, u128)> = {
            let (topo, phi, a) = tree.split_pair::<f32, f32>(phi_name, a_name)?;
            (0..tiles)
                .into_par_iter()
                .map_init(
                    || (Box::new(Halo::new(bg)), Box::new(Halo::new(bg)), None),
                    |(hp, ha, built), i| {
                        let id = TileId::new(l, i as u32);
                        init_tile(topo, phi, a, id, h, bg, &seeds, hp, ha, built)
                    },
                )
                .collect::<Result<_, TreeError>>()?
        };
        let frozen_masks: Vec<u128> = init.iter().map(|x| x.1).collect();
        let frozen = frozen_masks.iter().map(|m| m.count_ones() as usize).sum();
        {
            let a = tree.channel_mut::<f32>(a_name)?;
            for (blk, (v, _)) in a.level_mut(l).iter_mut().zip(init) {
                *blk = v;
            }
        }
        let (passes, last_change) = sweep_level(tree, a_name, l, &frozen_masks, bg, opts)?;
        interface.push(frozen_masks);
        reports.push(LevelReport {
            level: l,
            tiles,
            frozen,
            passes,
            last_change,
            correction_passes: 0,
        });
    }
    // Fine to coarse: a coarse level's own interface estimate is a coarse voxel's worth of
    // accuracy, but next to a finer band its refined voxels can hold the restriction of the
    // finer (better) distance. Freezing those and sweeping the coarse leaves again makes the
    // coarse leaves around a band consistent with it, so differences across the band's edge
    // (which read a coarse leaf) stay accurate.
    let corrected = if opts.correct_coarse {
        reports.len()
    } else {
        0
    };
    for l in (0..corrected.saturating_sub(1)).rev() {
        let ul = l as u8;
        let restricted: Vec<(Block<f32>, u128)> = {
            let topo = tree.topology();
            let a = tree.channel::<f32>(a_name)?;
            let (coarse, fine) = (a.level(ul), a.level(ul + 1));
            (0..topo.tiles_at(ul))
                .into_par_iter()
                .map(|i| {
                    let id = TileId::new(ul, i as u32);
                    let mut blk = coarse[id.index as usize];
                    let mask = topo.child_mask(id)?;
                    let mut m = mask;
                    while m != 0 {
                        let v = m.trailing_zeros();
                        m &= m - 1;
                        if let Some(c) = topo.child(id, v as u8)? {
                            blk[v as usize] =
                                f32::restrict(Restriction::Mean, &fine[c.index as usize]);
                        }
                    }
                    Ok((blk, mask))
                })
                .collect::<Result<_, TreeError>>()?
        };
        // Leaves next to a refined voxel: second-order Taylor values from the finer band.
        let h = tree.spec().voxel_size(ul);
        let restricted: Vec<(Block<f32>, u128)> = {
            let topo = tree.topology();
            let fine = tree.channel::<f32>(a_name)?.level(ul + 1);
            restricted
                .into_par_iter()
                .enumerate()
                .map(|(i, (mut blk, mask))| {
                    let id = TileId::new(ul, i as u32);
                    let skip = mask | interface[l][i];
                    let edge = band_edge_values(topo, fine, id, h, skip, &mut blk)?;
                    Ok((blk, mask | edge))
                })
                .collect::<Result<_, TreeError>>()?
        };
        // Then the leaves next to refined voxels are fitted so that the prolongation into the
        // finer tiles' halo rings continues the finer result (see `fit_band_edge`).
        let refined: Vec<u128> = (0..restricted.len())
            .map(|i| tree.topology().child_mask(TileId::new(ul, i as u32)))
            .collect::<Result<_, _>>()?;
        let (mut coarse, edge): (Vec<Block<f32>>, Vec<u128>) = restricted.into_iter().unzip();
        // Only next to the finest band: at coarser levels the rings are themselves coarse, a
        // leaf's 25-voxel ring faces span kinks of φ that extrapolation cannot cross, and the
        // linear expansion is the better value (exact for planes; the fit made the box's level
        // 0 worse, 0.0003 → 0.10 voxel).
        let fitted = if l + 2 == corrected && opts.fit_band_edge {
            fit_band_edge(tree, a_name, ul, &refined, &interface[l], &mut coarse)?
        } else {
            vec![0; coarse.len()]
        };
        let masks: Vec<u128> = (0..coarse.len())
            .map(|i| edge[i] | fitted[i] | interface[l][i])
            .collect();
        {
            let a = tree.channel_mut::<f32>(a_name)?;
            for (blk, v) in a.level_mut(ul).iter_mut().zip(coarse) {
                *blk = v;
            }
        }
        let (passes, last_change) = sweep_level(tree, a_name, ul, &masks, bg, opts)?;
        reports[l].correction_passes = passes;
        reports[l].last_change = reports[l].last_change.max(last_change);
    }
    Ok(reports)
}

/// Leaf voxels of tile `id` (not in `skip`) with a refined voxel among their 26 neighbours get
/// the linear expansion `φ_y + ∇φ_y·δ` of the finer result about the refined neighbour `y`
/// whose normal points most nearly at them (smallest tangential offset of `δ`, where a
/// distance's Hessian vanishes along the normal), with `φ_y` and `∇φ_y` from the centre voxel
/// of `y`'s child tile (it sits at `y`'s centre). First-order upwinding at the coarse level is
/// off by about `h²κ/2` there, a fifth of a finer voxel, which differences across the finer
/// band's edge would read. (A quadratic term from the finer values' second differences was
/// tried: their noise, amplified over a coarse voxel, made it worse.) Returns the voxels set;
/// a candidate of the other sign is not used.
fn band_edge_values(
    topo: &Topology,
    fine: &[Block<f32>],
    id: TileId,
    h: f64,
    skip: u128,
    blk: &mut Block<f32>,
) -> Result<u128, TreeError> {
    let neighbours = topo.neighbors(id)?;
    let hf = h / 5.0;
    let mut set = 0u128;
    for (v, own) in blk.iter_mut().enumerate() {
        if skip >> v & 1 == 1 {
            continue;
        }
        let q = voxel_local(v);
        let mut best: Option<(f64, f64)> = None;
        for k in 0..27 {
            if k == 13 {
                continue;
            }
            let o = crate::tree::slot_offset(k);
            let p = q + o;
            let t = I64Vec3::new(p.x.div_euclid(5), p.y.div_euclid(5), p.z.div_euclid(5));
            let nb = neighbours[crate::tree::neighbor_slot(t)];
            if nb == crate::tree::NONE {
                continue;
            }
            let pl = p - t * 5;
            let Some(child) = topo.child(
                TileId::new(id.level, nb),
                voxel_index(pl.x, pl.y, pl.z) as u8,
            )?
            else {
                continue;
            };
            let f = &fine[child.index as usize];
            let at = |x: i64, y: i64, z: i64| f[voxel_index(x + 2, y + 2, z + 2)] as f64;
            let c = at(0, 0, 0);
            let g = [
                (at(1, 0, 0) - at(-1, 0, 0)) / (2.0 * hf),
                (at(0, 1, 0) - at(0, -1, 0)) / (2.0 * hf),
                (at(0, 0, 1) - at(0, 0, -1)) / (2.0 * hf),
            ];
            let gl = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
            if !(gl > 0.5 && gl < 2.0 && c.abs() < FAR as f64) {
                continue;
            }
            // From y to the voxel.
            let d = [-o.x as f64 * h, -o.y as f64 * h, -o.z as f64 * h];
            let along = (g[0] * d[0] + g[1] * d[1] + g[2] * d[2]) / gl;
            let dd = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
            let tangential = (dd - along * along).max(0.0);
            if best.is_some_and(|(bt, _)| bt <= tangential) {
                continue;
            }
            let value = c + g[0] * d[0] + g[1] * d[1] + g[2] * d[2];
            best = Some((tangential, value));
        }
        if let Some((_, value)) = best {
            if value.is_finite() && (value < 0.0) == (*own < 0.0) && value != 0.0 {
                *own = value as f32;
                set |= 1 << v;
            }
        }
    }
    Ok(set)
}

/// Damped Jacobi iterations of the band-edge fit (ω, count). Measured on the distorted sphere
/// (docs/levelset.md): the residual stops changing after about ten.
const FIT_OMEGA: f64 = 0.5;
const FIT_ITERATIONS: usize = 12;

/// Sets the leaves of level `l` next to refined voxels (not refined, not interface-frozen;
/// `coarse` holds level `l` with its refined voxels at the restriction of level `l + 1`) to the
/// least-squares fit of the finer level's continuation: every face-ring voxel of a level-`l + 1`
/// tile without a same-level neighbour on that side is the linear prolongation of 2×2×2 (or
/// fewer) values of `coarse`, and should equal the finer values extrapolated linearly across
/// the face (`2φ₀ − φ₁`, the one-sided difference continued, second order). A coarse value
/// cannot make the prolongation exact — its tangential interpolation error is fixed by the
/// curvature — but the fit centres that error instead of adding it to the coarse level's own,
/// which is what differences across the band's edge read. Damped Jacobi on the normal
/// equations, parallel over tiles in two gather phases (ring residuals per finer tile, then
/// the update per coarse tile), so the result does not depend on the thread count. Returns
/// the voxels that some ring voxel reads (their values are the fit and must stay frozen); a
/// fit that would change a leaf's sign keeps the old value.
fn fit_band_edge(
    tree: &TileTree,
    a_name: &str,
    l: u8,
    refined: &[u128],
    interface: &[u128],
    coarse: &mut [Block<f32>],
) -> Result<Vec<u128>, TreeError> {
    let topo = tree.topology();
    let fine = tree.channel::<f32>(a_name)?.level(l + 1);
    let candidates: Vec<u128> = (0..coarse.len())
        .map(|i| {
            let near = topo.near_finer(TileId::new(l, i as u32))?;
            Ok(near & !refined[i] & !interface[i])
        })
        .collect::<Result<_, TreeError>>()?;
    let start: Vec<Block<f32>> = coarse.to_vec();
    let mut observed = vec![0u128; coarse.len()];
    // Only the finer tiles with a face on no same-level neighbour have ring voxels (most of a
    // band's tiles have none): their residuals are held compactly, `slot` maps a finer tile to
    // its entry.
    let faces: Vec<u8> = (0..fine.len())
        .into_par_iter()
        .map(|i| open_faces(topo, TileId::new(l + 1, i as u32)))
        .collect::<Result<_, TreeError>>()?;
    let ringed: Vec<u32> = (0..fine.len() as u32)
        .filter(|&i| faces[i as usize] != 0)
        .collect();
    let mut slot = vec![crate::tree::NONE; fine.len()];
    for (j, &i) in ringed.iter().enumerate() {
        slot[i as usize] = j as u32;
    }
    let mut rings = Rings {
        slot,
        rings: Vec::new(),
    };
    let stencil = RingStencil::new();
    // What does not change between iterations: the rings' members and targets, and the
    // candidates' observations.
    let plans: Vec<RingPlan> = ringed
        .par_iter()
        .map(|&i| ring_plan(topo, fine, TileId::new(l + 1, i), faces[i as usize]))
        .collect::<Result<_, TreeError>>()?;
    let terms: Vec<FitTerms> = (0..coarse.len())
        .into_par_iter()
        .map(|i| {
            let id = TileId::new(l, i as u32);
            fit_terms(topo, &rings.slot, &faces, &ringed, id, candidates[i])
        })
        .collect::<Result<_, TreeError>>()?;
    for it in 0..FIT_ITERATIONS {
        rings.rings = plans
            .par_iter()
            .map(|plan| ring_residuals(plan, coarse, &stencil))
            .collect();
        let updated: Vec<(Block<f32>, u128)> = coarse
            .par_iter()
            .zip(&terms)
            .map(|(blk, plan)| fit_apply(plan, &rings.rings, blk))
            .collect();
        for (i, (blk, seen)) in updated.into_iter().enumerate() {
            coarse[i] = blk;
            if it == 0 {
                observed[i] = seen;
            }
        }
    }
    for (i, blk) in coarse.iter_mut().enumerate() {
        let mut m = observed[i];
        while m != 0 {
            let v = m.trailing_zeros() as usize;
            m &= m - 1;
            let (new, old) = (blk[v], start[i][v]);
            if !new.is_finite() || (new < 0.0) != (old < 0.0) || new == 0.0 {
                blk[v] = old;
            }
        }
    }
    Ok(observed)
}

/// Residuals (target − prolongation) of a tile's face-ring voxels, `[face][u][w]` with face
/// `2·axis + (side > 0)` and `u`, `w` the local coordinates on the next two axes; NaN where the
/// ring voxel lies at the domain's edge or reads no usable value. Faces with a same-level
/// neighbour have none (`faces` bit clear).
struct Ring {
    r: [f32; 150],
}

/// Level-`l` value at `q + d` (`q` local to tile `id`, `d` a 26-offset): the tile and voxel.
#[inline]
fn neighbour_voxel(nb: &[u32; 27], q: I64Vec3, d: I64Vec3) -> Option<(u32, usize)> {
    let p = q + d;
    let t = I64Vec3::new(p.x.div_euclid(5), p.y.div_euclid(5), p.z.div_euclid(5));
    let tile = nb[crate::tree::neighbor_slot(t)];
    let pl = p - t * 5;
    (tile != crate::tree::NONE).then(|| (tile, voxel_index(pl.x, pl.y, pl.z)))
}

/// The ring residuals of the finer tiles that have any (see [`fit_band_edge`]).
struct Rings {
    /// Per finer tile, its entry in `rings` (`NONE`: no face without a same-level neighbour).
    slot: Vec<u32>,
    rings: Vec<Ring>,
}

/// The faces of tile `id` without a same-level neighbour (bit `2·axis + (side > 0)`).
fn open_faces(topo: &Topology, id: TileId) -> Result<u8, TreeError> {
    let own = topo.neighbors(id)?;
    let mut faces = 0u8;
    for face in 0..6 {
        let mut e = I64Vec3::ZERO;
        e[face / 2] = if face % 2 == 0 { -1 } else { 1 };
        if own[crate::tree::neighbor_slot(e)] == crate::tree::NONE {
            faces |= 1 << face;
        }
    }
    Ok(faces)
}

/// Per face and ring voxel `(u, w)` (index `face * 25 + u * 5 + w`), the linear prolongation
/// from the parent voxel's 3³ neighbourhood: the members with a nonzero weight as (neighbour
/// slot, weight), in the order [`ring_residuals`] sums them. The same for every tile and
/// iteration of [`fit_band_edge`], so it is built once per fit.
struct RingStencil {
    len: [u8; 150],
    terms: [[(u8, f64); 27]; 150],
}

impl RingStencil {
    fn new() -> Self {
        let mut out = Self {
            len: [0; 150],
            terms: [[(0, 0.0); 27]; 150],
        };
        for face in 0..6 {
            let (a, sgn) = (face / 2, if face % 2 == 0 { -1i64 } else { 1 });
            let (b1, b2) = ((a + 1) % 3, (a + 2) % 3);
            let wa = prolongation_weights(Interp::Linear, if sgn < 0 { 4 } else { 0 });
            for u in 0..5 {
                let w1 = prolongation_weights(Interp::Linear, u);
                for w in 0..5 {
                    let w2 = prolongation_weights(Interp::Linear, w);
                    let j = face * 25 + u * 5 + w;
                    // Members: coarse voxel c = P + sgn·e_a plus offsets; relative to P the
                    // offset along a is sgn + δ_a, tangential δ.
                    for (da, &wta) in wa.iter().enumerate() {
                        for (d1, &wt1) in w1.iter().enumerate() {
                            for (d2, &wt2) in w2.iter().enumerate() {
                                let wt = (wta * wt1 * wt2) as f64;
                                if wt == 0.0 {
                                    continue;
                                }
                                let mut o = I64Vec3::ZERO;
                                o[a] = sgn + da as i64 - 1;
                                o[b1] = d1 as i64 - 1;
                                o[b2] = d2 as i64 - 1;
                                let slot = crate::tree::neighbor_slot(o) as u8;
                                out.terms[j][out.len[j] as usize] = (slot, wt);
                                out.len[j] += 1;
                            }
                        }
                    }
                }
            }
        }
        out
    }
}

/// The fixed part of a finer tile's ring residuals: the members of its parent voxel's 3³
/// neighbourhood at the coarser level (`t · 125 + v`, `NONE` outside the domain) and the
/// targets `2φ₀ − φ₁` of its ring voxels (NaN where the ring voxel is not observed).
struct RingPlan {
    faces: u8,
    src: [u32; 27],
    target: [f64; 150],
}

/// The [`RingPlan`] of tile `id` with the open `faces` (see [`open_faces`], not 0).
fn ring_plan(
    topo: &Topology,
    fine: &[Block<f32>],
    id: TileId,
    faces: u8,
) -> Result<RingPlan, TreeError> {
    let mut out = RingPlan {
        faces,
        src: [crate::tree::NONE; 27],
        target: [f64::NAN; 150],
    };
    let Some((pt, pv)) = topo.parent(id)? else {
        return Ok(out);
    };
    let pnb = topo.neighbors(pt)?;
    let pq = voxel_local(pv as usize);
    for (k, src) in out.src.iter_mut().enumerate() {
        if let Some((t, v)) = neighbour_voxel(pnb, pq, crate::tree::slot_offset(k)) {
            *src = t * TILE_VOXELS as u32 + v as u32;
        }
    }
    let f = &fine[id.index as usize];
    for face in (0..6).filter(|f| faces >> f & 1 == 1) {
        let (a, sgn) = (face / 2, if face % 2 == 0 { -1i64 } else { 1 });
        let (b1, b2) = ((a + 1) % 3, (a + 2) % 3);
        for u in 0..5 {
            for w in 0..5 {
                let mut q0 = I64Vec3::ZERO;
                q0[a] = if sgn < 0 { 0 } else { 4 };
                q0[b1] = u as i64;
                q0[b2] = w as i64;
                let mut q1 = q0;
                q1[a] -= sgn;
                let (f0, f1) = (
                    f[voxel_index(q0.x, q0.y, q0.z)] as f64,
                    f[voxel_index(q1.x, q1.y, q1.z)] as f64,
                );
                if f0.abs() >= FAR as f64 || f1.abs() >= FAR as f64 {
                    continue;
                }
                out.target[face * 25 + u * 5 + w] = 2.0 * f0 - f1;
            }
        }
    }
    Ok(out)
}

/// The residuals of a finer tile's ring (see [`RingPlan`]) against the current `coarse`
/// values: a NaN target gives a NaN residual, as an unobserved ring voxel.
fn ring_residuals(plan: &RingPlan, coarse: &[Block<f32>], stencil: &RingStencil) -> Ring {
    let mut out = Ring { r: [f32::NAN; 150] };
    // The parent voxel's 3³ neighbourhood at level l (NaN outside the domain).
    let mut n = [f32::NAN; 27];
    for (nv, &src) in n.iter_mut().zip(&plan.src) {
        if src != crate::tree::NONE {
            let (t, v) = (src as usize / TILE_VOXELS, src as usize % TILE_VOXELS);
            *nv = coarse[t][v];
        }
    }
    for face in (0..6).filter(|f| plan.faces >> f & 1 == 1) {
        for j in face * 25..face * 25 + 25 {
            let target = plan.target[j];
            if target.is_nan() {
                continue;
            }
            let mut value = 0.0f64;
            for &(slot, wt) in &stencil.terms[j][..stencil.len[j] as usize] {
                value += wt * n[slot as usize] as f64;
            }
            let r = target - value;
            if r.is_finite() && value.abs() < FAR as f64 {
                out.r[j] = r as f32;
            }
        }
    }
    out
}

/// The observations of a coarse tile's candidate voxels, fixed for the whole fit: per
/// candidate with any, the voxel and the end of its terms in `terms`, each term a ring entry,
/// the residual's index in it and its weight, in the order [`fit_apply`] sums them.
#[derive(Default)]
struct FitTerms {
    voxels: Vec<(u8, u32)>,
    terms: Vec<(u32, u8, f64)>,
}

/// The [`FitTerms`] of tile `id` from the finer tiles with ring residuals around it (`slot`
/// and `faces` as in [`Rings`]).
fn fit_terms(
    topo: &Topology,
    slot: &[u32],
    faces: &[u8],
    ringed: &[u32],
    id: TileId,
    candidates: u128,
) -> Result<FitTerms, TreeError> {
    let mut out = FitTerms::default();
    if candidates == 0 {
        return Ok(out);
    }
    let nb = topo.neighbors(id)?;
    let mut m = candidates;
    while m != 0 {
        let v = m.trailing_zeros() as usize;
        m &= m - 1;
        let q = voxel_local(v);
        let start = out.terms.len();
        for k in 0..27 {
            if k == 13 {
                continue;
            }
            let d = crate::tree::slot_offset(k);
            let Some((t, pv)) = neighbour_voxel(nb, q, d) else {
                continue;
            };
            let Some(child) = topo.child(TileId::new(id.level, t), pv as u8)? else {
                continue;
            };
            let j = slot[child.index as usize];
            if j == crate::tree::NONE {
                continue;
            }
            let ring_faces = faces[ringed[j as usize] as usize];
            // The leaf relative to the refined voxel P.
            let o = -d;
            for a in 0..3 {
                let (b1, b2) = ((a + 1) % 3, (a + 2) % 3);
                for sgn in [-1i64, 1] {
                    let da = o[a] - sgn + 1;
                    if !(0..3).contains(&da) {
                        continue;
                    }
                    let sa = if sgn < 0 { 4 } else { 0 };
                    let wa = prolongation_weights(Interp::Linear, sa)[da as usize];
                    if wa == 0.0 {
                        continue;
                    }
                    let face = 2 * a + (sgn > 0) as usize;
                    if ring_faces >> face & 1 == 0 {
                        continue;
                    }
                    let (i1, i2) = ((o[b1] + 1) as usize, (o[b2] + 1) as usize);
                    for u in 0..5 {
                        let w1 = prolongation_weights(Interp::Linear, u)[i1];
                        if w1 == 0.0 {
                            continue;
                        }
                        for w in 0..5 {
                            let w2 = prolongation_weights(Interp::Linear, w)[i2];
                            if w2 == 0.0 {
                                continue;
                            }
                            let wt = (wa * w1 * w2) as f64;
                            out.terms.push((j, (face * 25 + u * 5 + w) as u8, wt));
                        }
                    }
                }
            }
        }
        if out.terms.len() > start {
            out.voxels.push((v as u8, out.terms.len() as u32));
        }
    }
    Ok(out)
}

/// One damped Jacobi update of a coarse tile's candidate voxels from the ring residuals of
/// the finer tiles around (residuals that are NaN are not observations); returns the block and
/// the voxels with at least one observation.
fn fit_apply(plan: &FitTerms, rings: &[Ring], blk: &Block<f32>) -> (Block<f32>, u128) {
    let mut out = *blk;
    let mut seen = 0u128;
    let mut start = 0;
    for &(v, end) in &plan.voxels {
        let (mut num, mut den) = (0.0f64, 0.0f64);
        for &(j, r, wt) in &plan.terms[start..end as usize] {
            let r = rings[j as usize].r[r as usize];
            if r.is_nan() {
                continue;
            }
            num += wt * r as f64;
            den += wt * wt;
        }
        start = end as usize;
        let v = v as usize;
        if den > 0.0 {
            out[v] = (out[v] as f64 + FIT_OMEGA * num / den) as f32;
            seen |= 1 << v;
        }
    }
    (out, seen)
}

/// Sweeps level `l` of channel `a` until no voxel changes by more than the tolerance (each pass
/// reads the level as the previous pass left it and writes it after all tiles are swept), leaving the voxels of `frozen` alone; returns the passes and the
/// largest change of the last pass in voxels.
fn sweep_level(
    tree: &mut TileTree,
    a_name: &str,
    l: u8,
    frozen_masks: &[u128],
    bg: f32,
    opts: &RedistanceOptions,
) -> Result<(usize, f32), LevelSetError> {
    let tiles = tree.topology().tiles_at(l);
    let h = tree.spec().voxel_size(l) as f32;
    let mut passes = 0;
    let mut last_change = 0.0;
    // Only tiles whose haloed neighbourhood changed in the last pass are swept again (the
    // other levels are fixed while this level is swept).
    let mut active = vec![true; tiles];
    let neighbours: Vec<[u32; 27]> = (0..tiles as u32)
        .into_par_iter()
        .map(|i| tree.topology().neighbors(TileId::new(l, i)).copied())
        .collect::<Result<_, _>>()?;
    let distance = opts.band.map(|_| tile_distance(&neighbours, frozen_masks));
    let mut ghosts = GhostCache::default();
    while passes < opts.max_passes {
        if let (Some(b), Some(dist)) = (opts.band, &distance) {
            let reach = b + (opts.max_passes - passes - 1);
            for (act, &d) in active.iter_mut().zip(dist) {
                *act &= d as usize <= reach;
            }
        }
        // The active tiles in index order, swept eight at a time (one per lane, see
        // `sweep_lanes`); the chunks do not depend on the thread count.
        let list: Vec<u32> = (0..tiles as u32).filter(|&i| active[i as usize]).collect();
        if passes == 0 {
            // Later passes sweep a subset of the first pass's tiles.
            ghosts = GhostCache::new(tree, a_name, l, &list, &neighbours, bg)?;
        }
        let mut swept = vec![[0.0f32; TILE_VOXELS]; list.len()];
        let mut swept_change = vec![0.0f32; list.len()];
        {
            let a = tree.channel::<f32>(a_name)?.level(l);
            let (neighbours, ghosts) = (&neighbours, &ghosts);
            swept
                .par_chunks_mut(LANES)
                .zip(swept_change.par_chunks_mut(LANES))
                .zip(list.par_chunks(LANES))
                .map_init(
                    || Box::new(LaneScratch::new(bg)),
                    |scratch, ((out, change), ids)| {
                        let halos = Halos {
                            data: a,
                            neighbours,
                            ghosts,
                        };
                        sweep_chunk(&halos, ids, frozen_masks, h, scratch, out, change)
                    },
                )
                .for_each(|()| ());
        }
        let mut changes = vec![0.0f32; tiles];
        {
            let a = tree.channel_mut::<f32>(a_name)?.level_mut(l);
            for ((&i, blk), &c) in list.iter().zip(swept).zip(&swept_change) {
                a[i as usize] = blk;
                changes[i as usize] = c;
            }
        }
        passes += 1;
        let change = changes.iter().fold(0.0f32, |m, &c| m.max(c));
        last_change = change / h;
        let tol = opts.tolerance * h;
        if change <= tol {
            break;
        }
        for (j, (act, nb)) in active.iter_mut().zip(&neighbours).enumerate() {
            *act = changes[j] > tol
                || nb
                    .iter()
                    .any(|&n| n != crate::tree::NONE && changes[n as usize] > tol);
        }
    }
    Ok((passes, last_change))
}

/// The halos of the swept tiles that have a missing same-level neighbour, as built at the
/// level's first pass: their ghost voxels are prolonged from the coarser levels, which do not
/// change while a level is swept, so later passes copy them instead of prolonging again (the
/// resolution jumps of an adaptive tree put most band tiles next to one).
#[derive(Default)]
struct GhostCache {
    /// Per tile of the level, its entry in `halos` (`NONE`: no missing neighbour or never
    /// swept).
    slot: Vec<u32>,
    halos: Vec<Halo<f32>>,
}

impl GhostCache {
    fn new(
        tree: &TileTree,
        a_name: &str,
        l: u8,
        list: &[u32],
        neighbours: &[[u32; 27]],
        bg: f32,
    ) -> Result<Self, TreeError> {
        let (topo, a) = (tree.topology(), tree.channel::<f32>(a_name)?);
        let ghosted: Vec<u32> = list
            .iter()
            .copied()
            .filter(|&i| neighbours[i as usize].contains(&crate::tree::NONE))
            .collect();
        let mut slot = vec![crate::tree::NONE; neighbours.len()];
        for (j, &i) in ghosted.iter().enumerate() {
            slot[i as usize] = j as u32;
        }
        let halos = ghosted
            .par_iter()
            .map(|&i| {
                let mut halo = Halo::new(bg);
                build_halo(topo, a, TileId::new(l, i), Interp::Linear, &mut halo)?;
                Ok(halo)
            })
            .collect::<Result<_, TreeError>>()?;
        Ok(Self { slot, halos })
    }
}

/// What a pass builds its halos from: the level's blocks, their neighbours and the ghosts.
struct Halos<'a> {
    data: &'a [Block<f32>],
    neighbours: &'a [[u32; 27]],
    ghosts: &'a GhostCache,
}

impl Halos<'_> {
    /// The halo of tile `i`, the same as `build_halo`'s: the ghost voxels from the cache, the
    /// others copied from the same-level neighbours.
    fn build(&self, i: u32, out: &mut Halo<f32>) {
        let nb = &self.neighbours[i as usize];
        let j = self.ghosts.slot[i as usize];
        if j != crate::tree::NONE {
            out.values = self.ghosts.halos[j as usize].values;
        }
        for hz in 0..N7 {
            let (sz, lz) = halo_split(hz);
            for hy in 0..N7 {
                let (sy, ly) = halo_split(hy);
                let row = (hz * N7 + hy) * N7;
                let slot = sz * 9 + sy * 3;
                let lrow = (lz * 5 + ly) * 5;
                let (a, b, c) = (nb[slot], nb[slot + 1], nb[slot + 2]);
                if b != crate::tree::NONE {
                    out.values[row + 1..row + 6]
                        .copy_from_slice(&self.data[b as usize][lrow..lrow + 5]);
                }
                if a != crate::tree::NONE {
                    out.values[row] = self.data[a as usize][lrow + 4];
                }
                if c != crate::tree::NONE {
                    out.values[row + 6] = self.data[c as usize][lrow];
                }
            }
        }
    }
}

/// Where halo row coordinate `h` (0..7, local −1..=5) comes from: the neighbour offset 0..3
/// and the local coordinate inside that neighbour (as in `build_halo`).
#[inline(always)]
fn halo_split(h: usize) -> (usize, usize) {
    match h {
        0 => (0, 4),
        6 => (2, 0),
        _ => (1, h - 1),
    }
}

/// Every tile's distance in tiles (steps through the 26 same-level neighbours) to the nearest
/// tile with a frozen voxel; `u32::MAX` where no such tile is connected.
fn tile_distance(neighbours: &[[u32; 27]], frozen: &[u128]) -> Vec<u32> {
    let mut dist = vec![u32::MAX; neighbours.len()];
    let mut front: Vec<u32> = Vec::new();
    for (i, (d, &m)) in dist.iter_mut().zip(frozen).enumerate() {
        if m != 0 {
            *d = 0;
            front.push(i as u32);
        }
    }
    let mut next = Vec::new();
    let mut step = 0;
    while !front.is_empty() {
        step += 1;
        for &t in &front {
            for &n in &neighbours[t as usize] {
                if n != crate::tree::NONE && dist[n as usize] == u32::MAX {
                    dist[n as usize] = step;
                    next.push(n);
                }
            }
        }
        std::mem::swap(&mut front, &mut next);
        next.clear();
    }
    dist
}

#[inline(always)]
const fn hidx(x: usize, y: usize, z: usize) -> usize {
    (z * N7 + y) * N7 + x
}

/// Interface distances (frozen) and seeds for one tile. `ha` holds the halo of the coarser
/// tile `built` (if any), which consecutive tiles of one parent share: it is built only when
/// the parent changes.
#[allow(clippy::too_many_arguments)]
fn init_tile(
    topo: &Topology,
    phi: &Channel<f32>,
    a: &Channel<f32>,
    id: TileId,
    h: f32,
    bg: f32,
    seeds: &SeedStencil,
    hp: &mut Halo<f32>,
    ha: &mut Halo<f32>,
    built: &mut Option<TileId>,
) -> Result<(Block<f32>, u128), TreeError> {
    build_halo(topo, phi, id, Interp::Linear, hp)?;
    let parent = if id.level > 0 { topo.parent(id)? } else { None };
    if let Some((pt, _)) = parent {
        if *built != Some(pt) {
            *built = None;
            build_halo(topo, a, pt, Interp::Linear, ha)?;
            *built = Some(pt);
        }
    }
    // The parent voxel's 3³ neighbourhood at the coarser level (|φ| capped at the far value),
    // which every voxel's seed blends.
    let mut coarse = [0.0f32; 27];
    if let Some((_, pv)) = parent {
        let c = voxel_local(pv as usize);
        for (n, x) in coarse.iter_mut().enumerate() {
            let (i, j, k) = (n % 3, n / 3 % 3, n / 9);
            let (cx, cy, cz) = (c.x as usize + i, c.y as usize + j, c.z as usize + k);
            *x = ha.values[hidx(cx, cy, cz)].abs().min(FAR);
        }
    }
    let mut out = [0.0f32; TILE_VOXELS];
    let mut mask = 0u128;
    for (v, o) in out.iter_mut().enumerate() {
        let q = voxel_local(v);
        let (x, y, z) = (q.x as usize + 1, q.y as usize + 1, q.z as usize + 1);
        let p0 = hp.values[hidx(x, y, z)];
        if let Some(d) = interface_distance(&hp.values, x, y, z, h, bg) {
            *o = d;
            mask |= 1 << v;
            continue;
        }
        let seed = match parent {
            None => FAR,
            Some(_) => {
                let mut s = 0.0f32;
                for &(n, wt) in &seeds.terms[v][..seeds.len[v] as usize] {
                    s += wt * coarse[n as usize];
                }
                s
            }
        };
        *o = if p0 < 0.0 { -seed } else { seed };
    }
    Ok((out, mask))
}

/// Per voxel of a tile, the linear prolongation from its parent voxel's 3³ neighbourhood
/// (index `i + 3j + 9k` for offsets `(i, j, k) − 1`): the nonzero weights `wx·wy·wz` with
/// their members, in z, y, x order (the order the seeds have always been summed in).
struct SeedStencil {
    len: [u8; TILE_VOXELS],
    terms: [[(u8, f32); 8]; TILE_VOXELS],
}

impl SeedStencil {
    fn new() -> Self {
        let mut out = Self {
            len: [0; TILE_VOXELS],
            terms: [[(0, 0.0); 8]; TILE_VOXELS],
        };
        for v in 0..TILE_VOXELS {
            let q = voxel_local(v);
            let w: [[f32; 3]; 3] = [
                prolongation_weights(Interp::Linear, q.x as usize),
                prolongation_weights(Interp::Linear, q.y as usize),
                prolongation_weights(Interp::Linear, q.z as usize),
            ];
            for (k, wz) in w[2].iter().enumerate() {
                for (j, wy) in w[1].iter().enumerate() {
                    for (i, wx) in w[0].iter().enumerate() {
                        let wt = wx * wy * wz;
                        if wt != 0.0 {
                            let n = out.len[v] as usize;
                            out.terms[v][n] = ((i + 3 * j + 9 * k) as u8, wt);
                            out.len[v] += 1;
                        }
                    }
                }
            }
        }
        out
    }
}

/// Distance of halo voxel (x, y, z) to the zero set if a face neighbour has the other sign:
/// `φ / |∇φ|` with the gradient from central differences (one-sided next to "no data"), which
/// is second-order for a smooth but distorted φ, capped at one voxel; `None` away from the
/// interface.
#[inline]
fn interface_distance(p: &[f32], x: usize, y: usize, z: usize, h: f32, bg: f32) -> Option<f32> {
    let c = hidx(x, y, z);
    let p0 = p[c];
    if p0 == 0.0 {
        return Some(0.0);
    }
    let inside = p0 < 0.0;
    let valid = |x: f32| x != bg && x.is_finite();
    // Most voxels are away from the interface: the crossing test first, the gradient only
    // where it holds.
    let crosses = [1, N7, N7 * N7].iter().any(|&stride| {
        let (m, q) = (p[c - stride], p[c + stride]);
        (valid(m) && (m < 0.0) != inside) || (valid(q) && (q < 0.0) != inside)
    });
    if !crosses {
        return None;
    }
    let mut g2 = 0.0f32;
    for stride in [1, N7, N7 * N7] {
        let (m, q) = (p[c - stride], p[c + stride]);
        let g = match (valid(m), valid(q)) {
            (true, true) => 0.5 * (q - m),
            (true, false) => p0 - m,
            (false, true) => q - p0,
            (false, false) => 0.0,
        };
        g2 += g * g;
    }
    // |∇φ| in units of 1/voxel; a vanishing gradient means φ says nothing: half a voxel.
    let d = if g2 > 0.0 {
        (p0.abs() / g2.sqrt()).min(1.0) * h
    } else {
        0.5 * h
    };
    Some(if inside { -d } else { d })
}

/// The smaller of two values that are never NaN (the sweep's `u` is `|φ|` capped at
/// [`FAR`], and Godunov's results of such values): `f32::min`'s NaN handling is a third of the
/// sweep's instructions, and without NaNs both give the same value.
#[inline(always)]
fn min_num(a: f32, b: f32) -> f32 {
    if b < a {
        b
    } else {
        a
    }
}

/// The larger of two values that are never NaN (see [`min_num`]).
#[inline(always)]
fn max_num(a: f32, b: f32) -> f32 {
    if a > b {
        a
    } else {
        b
    }
}

/// Godunov upwind solution of |∇u| = 1 from the smallest neighbour per axis. All three
/// candidates (one, two and three upwind axes) are computed and the first that holds is
/// selected, without branches: which one holds varies from voxel to voxel, and the
/// mispredicted branches cost more than the two extra square roots.
#[inline(always)]
fn godunov(a: [f32; 3], h: f32) -> f32 {
    // The sorting network of three compare-and-swaps.
    let (a0, a1) = (min_num(a[0], a[1]), max_num(a[0], a[1]));
    let (a1, a2) = (min_num(a1, a[2]), max_num(a1, a[2]));
    let (a0, a1) = (min_num(a0, a1), max_num(a0, a1));
    let u1 = a0 + h;
    let d = a0 - a1;
    let u2 = 0.5 * (a0 + a1 + (2.0 * h * h - d * d).max(0.0).sqrt());
    let s = a0 + a1 + a2;
    let q = a0 * a0 + a1 * a1 + a2 * a2 - h * h;
    let u3 = (s + (s * s - 3.0 * q).max(0.0).sqrt()) / 3.0;
    if u1 <= a1 {
        u1
    } else if u2 <= a2 {
        u2
    } else {
        u3
    }
}

/// The visiting order of the eight Gauss-Seidel orderings: per ordering, the 125 voxels as
/// (halo index, voxel index), by wavefront. An ordering visits `(x, y, z)` after its upwind
/// neighbours along every axis and before the downwind ones; any order with that property
/// reads the same values, so sorting by `kx + ky + kz` (the steps from the ordering's first
/// corner) gives the lexicographic order's results exactly, while the voxels of one wavefront
/// do not depend on each other and the processor overlaps their updates.
const SWEEP_ORDERS: [[(u16, u8); TILE_VOXELS]; 8] = sweep_orders();

const fn sweep_orders() -> [[(u16, u8); TILE_VOXELS]; 8] {
    let mut out = [[(0u16, 0u8); TILE_VOXELS]; 8];
    let mut dir = 0;
    while dir < 8 {
        let mut n = 0;
        let mut s = 0;
        while s <= 12 {
            let mut kz = 0;
            while kz < 5 {
                let mut ky = 0;
                while ky < 5 {
                    let kx = s as i64 - kz as i64 - ky as i64;
                    if kx >= 0 && kx < 5 {
                        let kx = kx as usize;
                        let x = if dir & 1 != 0 { 5 - kx } else { kx + 1 };
                        let y = if dir & 2 != 0 { 5 - ky } else { ky + 1 };
                        let z = if dir & 4 != 0 { 5 - kz } else { kz + 1 };
                        let c = hidx(x, y, z);
                        let v = voxel_index(x as i64 - 1, y as i64 - 1, z as i64 - 1);
                        out[dir][n] = (c as u16, v as u8);
                        n += 1;
                    }
                    ky += 1;
                }
                kz += 1;
            }
            s += 1;
        }
        dir += 1;
    }
    out
}

/// Eight Gauss-Seidel orderings over one tile of |u| with the halo ring as boundary; writes the
/// signed result and returns the largest change. The reference for [`sweep_lanes`], and what
/// runs without AVX2.
fn sweep_tile(halo: &Halo<f32>, frozen: u128, h: f32, out: &mut Block<f32>) -> f32 {
    let mut u = [0.0f32; N7 * N7 * N7];
    for (d, s) in u.iter_mut().zip(halo.values.iter()) {
        *d = s.abs().min(FAR);
    }
    for order in &SWEEP_ORDERS {
        for &(c, v) in order {
            let c = c as usize;
            let a = [
                min_num(u[c - 1], u[c + 1]),
                min_num(u[c - N7], u[c + N7]),
                min_num(u[c - N7 * N7], u[c + N7 * N7]),
            ];
            // Frozen voxels and voxels no front has reached keep their value.
            let keep = ((frozen >> v) as u8 & 1 == 1) | (min_num(min_num(a[0], a[1]), a[2]) >= FAR);
            let g = godunov(a, h);
            u[c] = if keep { u[c] } else { g };
        }
    }
    signed_result(halo, |c| u[c], out)
}

/// Writes `±u` with the sign of the halo's old value into `out` and returns the largest change
/// (infinite if a change is not finite).
#[inline(always)]
fn signed_result(halo: &Halo<f32>, u: impl Fn(usize) -> f32, out: &mut Block<f32>) -> f32 {
    let mut change = 0.0f32;
    for (v, o) in out.iter_mut().enumerate() {
        let q = voxel_local(v);
        let c = hidx(q.x as usize + 1, q.y as usize + 1, q.z as usize + 1);
        let old = halo.values[c];
        let uc = u(c);
        let new = if old < 0.0 { -uc } else { uc };
        let dif = (new - old).abs();
        if dif.is_finite() {
            change = change.max(dif);
        } else {
            change = f32::INFINITY;
        }
        *o = new;
    }
    change
}

/// Tiles swept at once by [`sweep_lanes`], one per lane of an AVX register.
const LANES: usize = 8;

/// One worker's buffers for [`sweep_chunk`]: the lanes' halos, |u| lane-interleaved (voxel
/// `c` of lane `k` at `u[c][k]`) and the frozen voxels as lane masks.
struct LaneScratch {
    halos: [Halo<f32>; LANES],
    u: [[f32; LANES]; HALO_VOXELS],
    frozen: [[u32; LANES]; TILE_VOXELS],
}

impl LaneScratch {
    fn new(bg: f32) -> Self {
        Self {
            halos: std::array::from_fn(|_| Halo::new(bg)),
            u: [[0.0; LANES]; HALO_VOXELS],
            frozen: [[0; LANES]; TILE_VOXELS],
        }
    }
}

/// Sweeps the tiles `ids` (at most [`LANES`]) from their `halos`, writing
/// each one's result and largest change to `out` and `change`. With AVX2 the tiles go through
/// [`sweep_lanes`] together (a short chunk repeats its first tile in the spare lanes); every
/// lane does the operations of [`sweep_tile`] in its order, so the results are the same bit
/// for bit.
#[allow(clippy::too_many_arguments)]
fn sweep_chunk(
    halos: &Halos,
    ids: &[u32],
    frozen_masks: &[u128],
    h: f32,
    scratch: &mut LaneScratch,
    out: &mut [Block<f32>],
    change: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        for (&i, halo) in ids.iter().zip(scratch.halos.iter_mut()) {
            halos.build(i, halo);
        }
        let mut frozen = [0u128; LANES];
        for (f, &i) in frozen.iter_mut().zip(ids) {
            *f = frozen_masks[i as usize];
        }
        // SAFETY: the CPU has AVX2 (checked just above).
        unsafe { sweep_lanes(scratch, &frozen[..ids.len()], h, out, change) };
        return;
    }
    for (k, &i) in ids.iter().enumerate() {
        halos.build(i, &mut scratch.halos[0]);
        change[k] = sweep_tile(&scratch.halos[0], frozen_masks[i as usize], h, &mut out[k]);
    }
}

/// [`sweep_tile`] for the first `frozen.len()` halos of `scratch` (at most [`LANES`]) at once,
/// the tile with frozen voxels `frozen[k]` in lane `k`; spare lanes repeat lane 0.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
unsafe fn sweep_lanes(
    scratch: &mut LaneScratch,
    frozen: &[u128],
    h: f32,
    out: &mut [Block<f32>],
    change: &mut [f32],
) {
    let n = frozen.len();
    for (c, row) in scratch.u.iter_mut().enumerate() {
        for (k, x) in row.iter_mut().enumerate() {
            let k = if k < n { k } else { 0 };
            *x = scratch.halos[k].values[c].abs().min(FAR);
        }
    }
    for (v, row) in scratch.frozen.iter_mut().enumerate() {
        for (k, x) in row.iter_mut().enumerate() {
            let m = frozen[if k < n { k } else { 0 }];
            *x = if (m >> v) as u8 & 1 == 1 { u32::MAX } else { 0 };
        }
    }
    sweep_lanes_avx2(&mut scratch.u, &scratch.frozen, h);
    for k in 0..n {
        let u = &scratch.u;
        change[k] = signed_result(&scratch.halos[k], |c| u[c][k], &mut out[k]);
    }
}

/// [`sweep_tile`]'s eight orderings for eight tiles at once, tile `k` in lane `k` of `u`
/// (|u| with its halo ring, see [`LaneScratch`]; `frozen[v][k]` all ones where voxel `v` of
/// tile `k` is frozen). Each lane sees the scalar code's operations in the same order, with
/// the same IEEE results: `min_num(a, b)` is `vminps(b, a)` and `max_num(a, b)` `vmaxps(a, b)`
/// (both select the second operand when the comparison fails, as the scalar selects do),
/// `x.max(0.0)` is `vmaxps(x, 0)` (0 for NaN, as `f32::max`; `−0` against `+0` only differs in
/// the sign of a zero that is then added to a sum ≥ +0), separate multiplies and adds (no FMA),
/// correctly rounded square roots and divisions.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn sweep_lanes_avx2(
    u: &mut [[f32; LANES]; HALO_VOXELS],
    frozen: &[[u32; LANES]; TILE_VOXELS],
    h: f32,
) {
    use std::arch::x86_64::*;
    let p = u.as_mut_ptr() as *mut f32;
    macro_rules! ld {
        ($c:expr) => {
            _mm256_loadu_ps(p.add(($c) * LANES))
        };
    }
    macro_rules! min_num {
        ($a:expr, $b:expr) => {
            _mm256_min_ps($b, $a)
        };
    }
    macro_rules! max_num {
        ($a:expr, $b:expr) => {
            _mm256_max_ps($a, $b)
        };
    }
    let hv = _mm256_set1_ps(h);
    let two_hh = _mm256_set1_ps(2.0 * h * h);
    let hh = _mm256_set1_ps(h * h);
    let half = _mm256_set1_ps(0.5);
    let three = _mm256_set1_ps(3.0);
    let zero = _mm256_setzero_ps();
    let far = _mm256_set1_ps(FAR);
    for order in &SWEEP_ORDERS {
        for &(c, v) in order {
            let c = c as usize;
            let x = min_num!(ld!(c - 1), ld!(c + 1));
            let y = min_num!(ld!(c - N7), ld!(c + N7));
            let z = min_num!(ld!(c - N7 * N7), ld!(c + N7 * N7));
            // `godunov`, lane-wise.
            let (a0, a1) = (min_num!(x, y), max_num!(x, y));
            let (a1, a2) = (min_num!(a1, z), max_num!(a1, z));
            let (a0, a1) = (min_num!(a0, a1), max_num!(a0, a1));
            let u1 = _mm256_add_ps(a0, hv);
            let d = _mm256_sub_ps(a0, a1);
            let r2 = _mm256_sqrt_ps(_mm256_max_ps(
                _mm256_sub_ps(two_hh, _mm256_mul_ps(d, d)),
                zero,
            ));
            let u2 = _mm256_mul_ps(half, _mm256_add_ps(_mm256_add_ps(a0, a1), r2));
            let s = _mm256_add_ps(_mm256_add_ps(a0, a1), a2);
            let q = _mm256_sub_ps(
                _mm256_add_ps(
                    _mm256_add_ps(_mm256_mul_ps(a0, a0), _mm256_mul_ps(a1, a1)),
                    _mm256_mul_ps(a2, a2),
                ),
                hh,
            );
            let r3 = _mm256_sqrt_ps(_mm256_max_ps(
                _mm256_sub_ps(_mm256_mul_ps(s, s), _mm256_mul_ps(three, q)),
                zero,
            ));
            let u3 = _mm256_div_ps(_mm256_add_ps(s, r3), three);
            let g = _mm256_blendv_ps(u3, u2, _mm256_cmp_ps::<_CMP_LE_OQ>(u2, a2));
            let g = _mm256_blendv_ps(g, u1, _mm256_cmp_ps::<_CMP_LE_OQ>(u1, a1));
            // Frozen voxels and voxels no front has reached keep their value.
            let reached = min_num!(min_num!(x, y), z);
            let keep = _mm256_or_ps(
                _mm256_cmp_ps::<_CMP_GE_OQ>(reached, far),
                _mm256_loadu_ps(frozen[v as usize].as_ptr() as *const f32),
            );
            let old = ld!(c);
            _mm256_storeu_ps(p.add(c * LANES), _mm256_blendv_ps(g, old, keep));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A deterministic mix of what sweeps see: distances of both signs, zeros, the far value
    /// and values beyond it, with random frozen voxels.
    fn random_halo(seed: &mut u64, bg: f32) -> (Halo<f32>, u128) {
        let mut next = || {
            *seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (*seed >> 33) as u32
        };
        let mut halo = Halo::new(bg);
        for x in halo.values.iter_mut() {
            let r = next();
            *x = match r % 16 {
                0 => FAR,
                1 => -FAR,
                2 => 0.0,
                3 => 2e30,
                _ => (r as f32 / u32::MAX as f32 - 0.4) * 0.3,
            };
        }
        let frozen = (next() as u128) << 96 | (next() as u128) << 64 | (next() as u128) << 32;
        (
            halo,
            (frozen | next() as u128)
                & ((1u128 << TILE_VOXELS) - 1)
                & 0x5555_5555_5555_5555_5555_5555_5555_5555,
        )
    }

    /// The eight-lane sweep gives the scalar sweep's bits in every lane, full and short chunks
    /// (a lane mixed up with another, a changed operation or operand order would show).
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn lanes_match_the_scalar_sweep() {
        if !std::is_x86_feature_detected!("avx2") {
            return;
        }
        let mut seed = 7u64;
        let h = 0.05f32;
        for n in [LANES, 3, 1] {
            for _ in 0..20 {
                let mut scratch = Box::new(LaneScratch::new(f32::MAX));
                let mut frozen = [0u128; LANES];
                for (halo, f) in scratch.halos.iter_mut().zip(frozen.iter_mut()).take(n) {
                    (*halo, *f) = random_halo(&mut seed, f32::MAX);
                }
                let mut out = vec![[0.0f32; TILE_VOXELS]; n];
                let mut change = vec![0.0f32; n];
                // SAFETY: AVX2 checked above.
                unsafe { sweep_lanes(&mut scratch, &frozen[..n], h, &mut out, &mut change) };
                for k in 0..n {
                    let mut want = [0.0f32; TILE_VOXELS];
                    let c = sweep_tile(&scratch.halos[k], frozen[k], h, &mut want);
                    assert_eq!(c.to_bits(), change[k].to_bits(), "lane {k} of {n}: change");
                    for v in 0..TILE_VOXELS {
                        assert_eq!(
                            want[v].to_bits(),
                            out[k][v].to_bits(),
                            "lane {k} of {n}, voxel {v}: {} vs {}",
                            want[v],
                            out[k][v]
                        );
                    }
                }
            }
        }
    }
}
