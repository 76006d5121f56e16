//! CSG, offsets, smoothing and measures of level sets on the tree.

use super::LevelSetError;
use crate::math::{voxel_local, Interp, TILE_VOXELS};
use crate::tree::{build_halo, Block, Halo, TileId, TileTree};
use rayon::prelude::*;

/// A boolean operation on two level sets (negative inside).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CsgOp {
    /// `min(a, b)`.
    Union,
    /// `max(a, b)`.
    Intersection,
    /// `a − b`: `max(a, −b)`.
    Difference,
}

/// `a := a op b` on every leaf voxel of two `f32` channels of the same tree; the level of
/// detail of `a` is then restricted again by `a`'s restriction rule, so coarse values follow
/// the rule for the combined field (not the op of the two coarse fields).
pub fn csg(tree: &mut TileTree, a: &str, b: &str, op: CsgOp) -> Result<(), LevelSetError> {
    let (topo, cb, ca) = tree.split_pair::<f32, f32>(b, a)?;
    for l in 0..topo.num_levels() {
        let masks: Vec<u128> = topo
            .level_tiles(l)
            .map(|id| topo.child_mask(id))
            .collect::<Result<_, _>>()?;
        ca.level_mut(l)
            .par_iter_mut()
            .zip(cb.level(l).par_iter())
            .zip(masks.par_iter())
            .for_each(|((x, y), &m)| {
                for v in 0..TILE_VOXELS {
                    if m >> v & 1 == 0 {
                        x[v] = match op {
                            CsgOp::Union => x[v].min(y[v]),
                            CsgOp::Intersection => x[v].max(y[v]),
                            CsgOp::Difference => x[v].max(-y[v]),
                        };
                    }
                }
            });
    }
    tree.restrict::<f32>(a)?;
    Ok(())
}

/// Offsets a level set by `distance` (world units; > 0 dilates, < 0 erodes), scaled per voxel
/// by the optional `f32` mask channel (0 = untouched, 1 = full offset). Exact for a distance
/// field; the level of detail is restricted again.
pub fn offset(
    tree: &mut TileTree,
    name: &str,
    distance: f32,
    mask: Option<&str>,
) -> Result<(), LevelSetError> {
    if !distance.is_finite() {
        return Err(LevelSetError::BadParameter {
            name: "distance",
            why: format!("must be finite, got {distance}"),
        });
    }
    match mask {
        None => {
            let levels = tree.topology().num_levels();
            let ch = tree.channel_mut::<f32>(name)?;
            for l in 0..levels {
                ch.level_mut(l)
                    .par_iter_mut()
                    .flatten()
                    .for_each(|x| *x -= distance);
            }
        }
        Some(m) => {
            let (topo, cm, ch) = tree.split_pair::<f32, f32>(m, name)?;
            for l in 0..topo.num_levels() {
                ch.level_mut(l)
                    .par_iter_mut()
                    .zip(cm.level(l).par_iter())
                    .for_each(|(x, w)| {
                        for v in 0..TILE_VOXELS {
                            x[v] -= distance * w[v].clamp(0.0, 1.0);
                        }
                    });
            }
        }
    }
    tree.restrict::<f32>(name)?;
    Ok(())
}

/// `iterations` explicit steps of Laplacian smoothing `φ += ½·(h²/6)·∇²φ` (half the stable
/// step, at each voxel's own level), weighted by the optional `f32` mask channel. For a
/// distance field `∇²φ` is the mean curvature (sum of principal curvatures), so this is a
/// mean-curvature flow near the interface. Each level is updated coarse-to-fine from its
/// haloed tiles (Jacobi, independent of the thread count); the level of detail is restricted
/// after each step.
pub fn smooth(
    tree: &mut TileTree,
    name: &str,
    iterations: usize,
    mask: Option<&str>,
) -> Result<(), LevelSetError> {
    let bg = tree.channel::<f32>(name)?.spec.background;
    let levels = tree.topology().num_levels();
    let masks: Option<Vec<Vec<Block<f32>>>> = match mask {
        Some(m) => {
            let c = tree.channel::<f32>(m)?;
            Some((0..levels).map(|l| c.level(l).to_vec()).collect())
        }
        None => None,
    };
    for _ in 0..iterations {
        for l in 0..levels {
            let topo = tree.topology();
            let ch = tree.channel::<f32>(name)?;
            let new: Vec<Block<f32>> = (0..topo.tiles_at(l))
                .into_par_iter()
                .map_init(
                    || Box::new(Halo::new(bg)),
                    |h, i| {
                        build_halo(topo, ch, TileId::new(l, i as u32), Interp::Linear, h)?;
                        let mut out = [0.0f32; TILE_VOXELS];
                        for (v, o) in out.iter_mut().enumerate() {
                            let q = voxel_local(v);
                            let (x, y, z) = (q.x as i32, q.y as i32, q.z as i32);
                            let c = h.get(x, y, z);
                            let lap = h.get(x + 1, y, z)
                                + h.get(x - 1, y, z)
                                + h.get(x, y + 1, z)
                                + h.get(x, y - 1, z)
                                + h.get(x, y, z + 1)
                                + h.get(x, y, z - 1)
                                - 6.0 * c;
                            let w = masks
                                .as_ref()
                                .map_or(1.0, |m| m[l as usize][i][v].clamp(0.0, 1.0));
                            *o = c + w * lap / 12.0;
                        }
                        Ok(out)
                    },
                )
                .collect::<Result<_, crate::tree::TreeError>>()?;
            tree.channel_mut::<f32>(name)?
                .level_mut(l)
                .copy_from_slice(&new);
        }
        tree.restrict::<f32>(name)?;
    }
    Ok(())
}

/// Enclosed volume and surface area of a level set.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Measures {
    pub volume: f64,
    pub area: f64,
}

/// Volume `Σ H_ε(−φ) h³` and area `Σ δ_ε(φ) |∇φ| h³` over the leaf voxels, with the cosine
/// smoothed Heaviside/delta of half-width ε = 1.5 h of each leaf's level, and `|∇φ|` by central
/// differences from the haloed tile. Sums are in f64 in tile order (independent of the thread
/// count). Voxels far from the interface contribute `h³` or nothing, so coarse leaves are exact.
pub fn measure(tree: &TileTree, name: &str) -> Result<Measures, LevelSetError> {
    let ch = tree.channel::<f32>(name)?;
    let topo = tree.topology();
    let bg = ch.spec.background;
    let mut vol = 0.0f64;
    let mut area = 0.0f64;
    for l in 0..topo.num_levels() {
        let h = topo.voxel_size(l);
        let eps = 1.5 * h;
        let parts: Vec<(f64, f64)> = (0..topo.tiles_at(l))
            .into_par_iter()
            .map_init(
                || Box::new(Halo::new(bg)),
                |hb, i| {
                    let id = TileId::new(l, i as u32);
                    let mask = topo.child_mask(id)?;
                    let blk = ch.block(id)?;
                    let mut halo_built = false;
                    let (mut v_sum, mut a_sum) = (0.0f64, 0.0f64);
                    for (v, &p) in blk.iter().enumerate() {
                        if mask >> v & 1 == 1 {
                            continue;
                        }
                        let p = p as f64;
                        v_sum += heaviside(-p, eps);
                        if p.abs() < eps {
                            if !halo_built {
                                build_halo(topo, ch, id, Interp::Linear, hb)?;
                                halo_built = true;
                            }
                            let q = voxel_local(v);
                            let (x, y, z) = (q.x as i32, q.y as i32, q.z as i32);
                            let g = [
                                hb.get(x + 1, y, z) - hb.get(x - 1, y, z),
                                hb.get(x, y + 1, z) - hb.get(x, y - 1, z),
                                hb.get(x, y, z + 1) - hb.get(x, y, z - 1),
                            ];
                            let gn = g.iter().map(|c| (*c as f64).powi(2)).sum::<f64>().sqrt()
                                / (2.0 * h);
                            a_sum += delta(p, eps) * gn;
                        }
                    }
                    Ok((v_sum * h * h * h, a_sum * h * h * h))
                },
            )
            .collect::<Result<_, crate::tree::TreeError>>()?;
        for (v, a) in parts {
            vol += v;
            area += a;
        }
    }
    Ok(Measures { volume: vol, area })
}

fn heaviside(x: f64, eps: f64) -> f64 {
    if x <= -eps {
        0.0
    } else if x >= eps {
        1.0
    } else {
        0.5 * (1.0 + x / eps + (std::f64::consts::PI * x / eps).sin() / std::f64::consts::PI)
    }
}

fn delta(x: f64, eps: f64) -> f64 {
    if x.abs() >= eps {
        0.0
    } else {
        (1.0 + (std::f64::consts::PI * x / eps).cos()) / (2.0 * eps)
    }
}
