//! Extension of a channel along the normals of a level set (e.g. liquid velocity into air).
//!
//! The same machinery as redistancing: coarse-to-fine over the levels; at each level voxels
//! on the known side are frozen and the others are seeded with the prolongation of the finished
//! coarser level; tiles then sweep their haloed values with the eight Gauss-Seidel orderings of
//! the upwind discretisation of `∇q · ∇φ = 0`,
//! `q = Σ_a w_a q_a / Σ_a w_a`, `w_a = max(0, φ − φ_a)` over the neighbour of smaller φ per
//! axis, reading a snapshot and writing a second buffer (Jacobi between tiles, independent of
//! the thread count) until a pass changes nothing.

use super::LevelSetError;
use crate::math::{prolongation_weights, voxel_local, Interp, TILE_VOXELS};
use crate::tree::{build_halo, Block, Channel, ChannelSpec, Halo, TileId, TileTree, Value};
use rayon::prelude::*;

const N7: usize = 7;

/// Which side of the level set holds the known values.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    /// φ < 0 is known (liquid velocity extended into air).
    Inside,
    /// φ > 0 is known (e.g. extrapolating into a solid whose φ is positive in the fluid).
    Outside,
}

/// Parameters of [`extend`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExtendOptions {
    pub known: Side,
    /// Upper bound on sweep passes per level (a pass that changes no value ends the level).
    pub max_passes: usize,
    /// Extend only where |φ| is below this distance (world units); beyond it values are kept.
    pub max_distance: f64,
}

impl Default for ExtendOptions {
    fn default() -> Self {
        Self {
            known: Side::Inside,
            max_passes: 500,
            max_distance: f64::INFINITY,
        }
    }
}

/// Extends channel `name` (f32, Vec3 or any [`Value`]) from the known side of the signed
/// distance `phi` to the other side, constant along the normals, on every level. `phi` should be
/// a distance field (see [`super::redistance`]); its level of detail is restricted first.
/// Returns the sweep passes used per level.
pub fn extend<T: Value>(
    tree: &mut TileTree,
    phi: &str,
    name: &str,
    opts: &ExtendOptions,
) -> Result<Vec<usize>, LevelSetError> {
    if opts.max_passes == 0 {
        return Err(LevelSetError::BadParameter {
            name: "max_passes",
            why: "must be at least 1".into(),
        });
    }
    if opts.max_distance.is_nan() || opts.max_distance <= 0.0 {
        return Err(LevelSetError::BadParameter {
            name: "max_distance",
            why: format!("must be > 0, got {}", opts.max_distance),
        });
    }
    tree.channel::<f32>(phi)?;
    let spec = tree.channel::<T>(name)?.spec.clone();
    if phi == name {
        return Err(LevelSetError::BadParameter {
            name: "name",
            why: format!("cannot extend the level set `{phi}` itself"),
        });
    }
    tree.restrict::<f32>(phi)?;
    // Known values come from the leaves; make the level of detail consistent first.
    tree.restrict::<T>(name)?;
    let tmp = format!("{name}.__extend_b");
    tree.add_channel(ChannelSpec::new(
        &tmp,
        spec.background,
        spec.restriction,
        spec.prolongation,
    ))?;
    let result = run::<T>(tree, phi, name, &tmp, opts);
    tree.remove_channel(&tmp)?;
    let passes = result?;
    tree.restrict::<T>(name)?;
    Ok(passes)
}

fn run<T: Value>(
    tree: &mut TileTree,
    phi_name: &str,
    name: &str,
    tmp: &str,
    opts: &ExtendOptions,
) -> Result<Vec<usize>, LevelSetError> {
    let levels = tree.topology().num_levels();
    let sign = match opts.known {
        Side::Inside => 1.0f32,
        Side::Outside => -1.0f32,
    };
    let maxd = opts.max_distance.min(f32::MAX as f64) as f32;
    let phi_bg = tree.channel::<f32>(phi_name)?.spec.background;
    let bg = tree.channel::<T>(name)?.spec.background;
    let mut passes_per_level = Vec::new();
    for l in 0..levels {
        let tiles = tree.topology().tiles_at(l);
        if tiles == 0 {
            break;
        }
        // φ halos (oriented so that the known side is negative), fixed during the level.
        let phis: Vec<Box<[f32; N7 * N7 * N7]>> = {
            let topo = tree.topology();
            let ph = tree.channel::<f32>(phi_name)?;
            (0..tiles)
                .into_par_iter()
                .map_init(
                    || Box::new(Halo::new(phi_bg)),
                    |h, i| {
                        build_halo(topo, ph, TileId::new(l, i as u32), Interp::Linear, h)?;
                        let mut o = Box::new([0.0f32; N7 * N7 * N7]);
                        for (d, s) in o.iter_mut().zip(h.values.iter()) {
                            *d = sign * s;
                        }
                        Ok(o)
                    },
                )
                .collect::<Result<_, crate::tree::TreeError>>()?
        };
        let solve = |p: &[f32; N7 * N7 * N7], v: usize| -> bool {
            let q = voxel_local(v);
            let c = hidx(q.x as usize + 1, q.y as usize + 1, q.z as usize + 1);
            p[c] > 0.0 && p[c] < maxd
        };
        if l > 0 {
            // Seed the unknown voxels from the finished coarser level.
            let seeds: Vec<Block<T>> = {
                let topo = tree.topology();
                let ch = tree.channel::<T>(name)?;
                (0..tiles)
                    .into_par_iter()
                    .map_init(
                        || Box::new(Halo::new(bg)),
                        |ha, i| seed_tile(topo, ch, TileId::new(l, i as u32), ha),
                    )
                    .collect::<Result<_, crate::tree::TreeError>>()?
            };
            let ch = tree.channel_mut::<T>(name)?;
            for (i, (blk, seed)) in ch.level_mut(l).iter_mut().zip(seeds).enumerate() {
                for v in 0..TILE_VOXELS {
                    if solve(&phis[i], v) {
                        blk[v] = seed[v];
                    }
                }
            }
        }
        let mut passes = 0;
        while passes < opts.max_passes {
            let changed = {
                let (topo, a, b) = tree.split_pair::<T, T>(name, tmp)?;
                let phis = &phis;
                b.level_mut(l)
                    .par_iter_mut()
                    .enumerate()
                    .map_init(
                        || Box::new(Halo::new(bg)),
                        |halo, (i, out)| {
                            let id = TileId::new(l, i as u32);
                            build_halo(topo, a, id, Interp::Linear, halo)?;
                            Ok(sweep_tile(halo, &phis[i], maxd, out))
                        },
                    )
                    .try_reduce(|| false, |x, y| Ok(x || y))
                    .map_err(|e: crate::tree::TreeError| e)?
            };
            {
                let (_, b, a) = tree.split_pair::<T, T>(tmp, name)?;
                a.level_mut(l).copy_from_slice(b.level(l));
            }
            passes += 1;
            if !changed {
                break;
            }
        }
        passes_per_level.push(passes);
    }
    Ok(passes_per_level)
}

#[inline(always)]
fn hidx(x: usize, y: usize, z: usize) -> usize {
    (z * N7 + y) * N7 + x
}

/// The prolongation of the coarser level into every voxel of `id` (linear weights).
fn seed_tile<T: Value>(
    topo: &crate::tree::Topology,
    ch: &Channel<T>,
    id: TileId,
    ha: &mut Halo<T>,
) -> Result<Block<T>, crate::tree::TreeError> {
    let (pt, pv) = topo.parent(id)?.expect("level > 0 tiles have a parent");
    build_halo(topo, ch, pt, Interp::Linear, ha)?;
    let c = voxel_local(pv as usize);
    let mut out = [ch.spec.background; TILE_VOXELS];
    for (v, o) in out.iter_mut().enumerate() {
        let q = voxel_local(v);
        let w = [
            prolongation_weights(Interp::Linear, q.x as usize),
            prolongation_weights(Interp::Linear, q.y as usize),
            prolongation_weights(Interp::Linear, q.z as usize),
        ];
        let mut items = [(0.0f32, ch.spec.background); 8];
        let mut n = 0;
        for (k, wz) in w[2].iter().enumerate() {
            for (j, wy) in w[1].iter().enumerate() {
                for (i, wx) in w[0].iter().enumerate() {
                    let wt = wx * wy * wz;
                    if wt != 0.0 && n < 8 {
                        let idx = hidx(
                            (c.x + i as i64) as usize,
                            (c.y + j as i64) as usize,
                            (c.z + k as i64) as usize,
                        );
                        items[n] = (wt, ha.values[idx]);
                        n += 1;
                    }
                }
            }
        }
        *o = T::blend(&items[..n]);
    }
    Ok(out)
}

/// Eight Gauss-Seidel orderings of the upwind extension over one tile; returns whether any
/// value changed.
fn sweep_tile<T: Value>(
    halo: &Halo<T>,
    p: &[f32; N7 * N7 * N7],
    maxd: f32,
    out: &mut Block<T>,
) -> bool {
    let mut u = halo.values;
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
                    let c = hidx(x, y, z);
                    let pc = p[c];
                    if !(pc > 0.0 && pc < maxd) {
                        continue;
                    }
                    let mut items = [(0.0f32, u[c]); 3];
                    let mut wsum = 0.0f32;
                    for (a, s) in [1, N7, N7 * N7].into_iter().enumerate() {
                        let (m, q) = (c - s, c + s);
                        let n = if p[m] <= p[q] { m } else { q };
                        let w = (pc - p[n]).max(0.0);
                        items[a] = (w, u[n]);
                        wsum += w;
                    }
                    if wsum > 0.0 {
                        for it in items.iter_mut() {
                            it.0 /= wsum;
                        }
                        u[c] = T::blend(&items);
                    }
                }
            }
        }
    }
    let mut changed = false;
    for (v, o) in out.iter_mut().enumerate() {
        let q = voxel_local(v);
        let c = hidx(q.x as usize + 1, q.y as usize + 1, q.z as usize + 1);
        changed |= u[c] != halo.values[c];
        *o = u[c];
    }
    changed
}
