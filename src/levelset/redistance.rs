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
//!    read a snapshot and write a second buffer (Jacobi between tiles), so the result does not
//!    depend on the thread count; passes repeat until the largest change is below the tolerance,
//!    and after the first pass only tiles with a changed tile among their 27 neighbours sweep.
//! 4. The result replaces φ on every level, and the level-of-detail values are restricted again.

use super::LevelSetError;
use crate::math::{prolongation_weights, voxel_index, voxel_local, Interp, TILE_VOXELS};
use crate::tree::{build_halo, Block, Channel, ChannelSpec, Halo, Restriction, TileId, TileTree};
use crate::tree::{Topology, TreeError};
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
}

impl Default for RedistanceOptions {
    fn default() -> Self {
        Self {
            tolerance: 1e-4,
            max_passes: 500,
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
    let b_name = format!("{name}.__redistance_b");
    for n in [&a_name, &b_name] {
        tree.add_channel(ChannelSpec::new(n, bg, Restriction::Mean, Interp::Linear))?;
    }
    let result = run(tree, name, &a_name, &b_name, bg, opts);
    if result.is_ok() {
        let levels = tree.topology().num_levels();
        let (_, a, phi) = tree.split_pair::<f32, f32>(&a_name, name)?;
        for l in 0..levels {
            phi.level_mut(l).copy_from_slice(a.level(l));
        }
        tree.restrict::<f32>(name)?;
    }
    tree.remove_channel(&a_name)?;
    tree.remove_channel(&b_name)?;
    result
}

fn run(
    tree: &mut TileTree,
    phi_name: &str,
    a_name: &str,
    b_name: &str,
    bg: f32,
    opts: &RedistanceOptions,
) -> Result<Vec<LevelReport>, LevelSetError> {
    let levels = tree.topology().num_levels();
    let mut reports = Vec::new();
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
                    || (Box::new(Halo::new(bg)), Box::new(Halo::new(bg))),
                    |(hp, ha), i| init_tile(topo, phi, a, TileId::new(l, i as u32), h, bg, hp, ha),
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
        let mut passes = 0;
        let mut last_change = 0.0;
        // Only tiles whose haloed neighbourhood changed in the last pass are swept again (the
        // coarser levels are final while this level is swept).
        let mut active = vec![true; tiles];
        let neighbours: Vec<[u32; 27]> = tree
            .topology()
            .level_tiles(l)
            .map(|id| tree.topology().neighbors(id).copied())
            .collect::<Result<_, _>>()?;
        while passes < opts.max_passes {
            let changes: Vec<f32> = {
                let (topo, a, b) = tree.split_pair::<f32, f32>(a_name, b_name)?;
                let (frozen_masks, active) = (&frozen_masks, &active);
                let prev = a.level(l);
                b.level_mut(l)
                    .par_iter_mut()
                    .enumerate()
                    .map_init(
                        || Box::new(Halo::new(bg)),
                        |halo, (i, out)| {
                            if !active[i] {
                                *out = prev[i];
                                return Ok(0.0);
                            }
                            let id = TileId::new(l, i as u32);
                            build_halo(topo, a, id, Interp::Linear, halo)
                                .map(|_| sweep_tile(halo, frozen_masks[i], h, out))
                        },
                    )
                    .collect::<Result<_, TreeError>>()?
            };
            {
                let (_, b, a) = tree.split_pair::<f32, f32>(b_name, a_name)?;
                a.level_mut(l).copy_from_slice(b.level(l));
            }
            passes += 1;
            let change = changes.iter().fold(0.0f32, |m, &c| m.max(c));
            last_change = change / h;
            if change <= opts.tolerance * h {
                break;
            }
            let tol = opts.tolerance * h;
            for (j, (act, nb)) in active.iter_mut().zip(&neighbours).enumerate() {
                *act = changes[j] > tol
                    || nb
                        .iter()
                        .any(|&n| n != crate::tree::NONE && changes[n as usize] > tol);
            }
        }
        reports.push(LevelReport {
            level: l,
            tiles,
            frozen,
            passes,
            last_change,
        });
    }
    Ok(reports)
}

#[inline(always)]
fn hidx(x: usize, y: usize, z: usize) -> usize {
    (z * N7 + y) * N7 + x
}

/// Interface distances (frozen) and seeds for one tile.
#[allow(clippy::too_many_arguments)]
fn init_tile(
    topo: &Topology,
    phi: &Channel<f32>,
    a: &Channel<f32>,
    id: TileId,
    h: f32,
    bg: f32,
    hp: &mut Halo<f32>,
    ha: &mut Halo<f32>,
) -> Result<(Block<f32>, u128), TreeError> {
    build_halo(topo, phi, id, Interp::Linear, hp)?;
    let parent = if id.level > 0 { topo.parent(id)? } else { None };
    if let Some((pt, _)) = parent {
        build_halo(topo, a, pt, Interp::Linear, ha)?;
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
            Some((_, pv)) => {
                let c = voxel_local(pv as usize);
                let mut s = 0.0f32;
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
                                let cx = (c.x + i as i64) as usize; // c − 1 + i, shifted by +1
                                let cy = (c.y + j as i64) as usize;
                                let cz = (c.z + k as i64) as usize;
                                s += wt * ha.values[hidx(cx, cy, cz)].abs().min(FAR);
                            }
                        }
                    }
                }
                s
            }
        };
        *o = if p0 < 0.0 { -seed } else { seed };
    }
    Ok((out, mask))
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
    let mut crosses = false;
    let mut g2 = 0.0f32;
    for stride in [1, N7, N7 * N7] {
        let (m, q) = (p[c - stride], p[c + stride]);
        let (mv, qv) = (m != bg && m.is_finite(), q != bg && q.is_finite());
        crosses |= (mv && (m < 0.0) != inside) || (qv && (q < 0.0) != inside);
        let g = match (mv, qv) {
            (true, true) => 0.5 * (q - m),
            (true, false) => p0 - m,
            (false, true) => q - p0,
            (false, false) => 0.0,
        };
        g2 += g * g;
    }
    if !crosses {
        return None;
    }
    // |∇φ| in units of 1/voxel; a vanishing gradient means φ says nothing: half a voxel.
    let d = if g2 > 0.0 {
        (p0.abs() / g2.sqrt()).min(1.0) * h
    } else {
        0.5 * h
    };
    Some(if inside { -d } else { d })
}

/// Godunov upwind solution of |∇u| = 1 from the smallest neighbour per axis.
#[inline(always)]
fn godunov(mut a: [f32; 3], h: f32) -> f32 {
    if a[0] > a[1] {
        a.swap(0, 1);
    }
    if a[1] > a[2] {
        a.swap(1, 2);
    }
    if a[0] > a[1] {
        a.swap(0, 1);
    }
    let u = a[0] + h;
    if u <= a[1] {
        return u;
    }
    let d = a[0] - a[1];
    let u = 0.5 * (a[0] + a[1] + (2.0 * h * h - d * d).max(0.0).sqrt());
    if u <= a[2] {
        return u;
    }
    let s = a[0] + a[1] + a[2];
    let q = a[0] * a[0] + a[1] * a[1] + a[2] * a[2] - h * h;
    (s + (s * s - 3.0 * q).max(0.0).sqrt()) / 3.0
}

/// Eight Gauss-Seidel orderings over one tile of |u| with the halo ring as boundary; writes the
/// signed result and returns the largest change.
fn sweep_tile(halo: &Halo<f32>, frozen: u128, h: f32, out: &mut Block<f32>) -> f32 {
    let mut u = [0.0f32; N7 * N7 * N7];
    for (d, s) in u.iter_mut().zip(halo.values.iter()) {
        *d = s.abs().min(FAR);
    }
    for dir in 0..8 {
        let rx = dir & 1 != 0;
        let ry = dir & 2 != 0;
        let rz = dir & 4 != 0;
        for kz in 0..5 {
            let z = if rz { 5 - kz } else { kz + 1 };
            for ky in 0..5 {
                let y = if ry { 5 - ky } else { ky + 1 };
                for kx in 0..5 {
                    let x = if rx { 5 - kx } else { kx + 1 };
                    let v = voxel_index(x as i64 - 1, y as i64 - 1, z as i64 - 1);
                    if frozen >> v & 1 == 1 {
                        continue;
                    }
                    let c = hidx(x, y, z);
                    let a = [
                        u[c - 1].min(u[c + 1]),
                        u[c - N7].min(u[c + N7]),
                        u[c - N7 * N7].min(u[c + N7 * N7]),
                    ];
                    if a[0].min(a[1]).min(a[2]) >= FAR {
                        continue;
                    }
                    u[c] = godunov(a, h);
                }
            }
        }
    }
    let mut change = 0.0f32;
    for (v, o) in out.iter_mut().enumerate() {
        let q = voxel_local(v);
        let c = hidx(q.x as usize + 1, q.y as usize + 1, q.z as usize + 1);
        let old = halo.values[c];
        let new = if old < 0.0 { -u[c] } else { u[c] };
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
