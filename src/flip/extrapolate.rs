//! TEMPORARY lead-local stand-in (replaced by the faceext branch before landing).

use super::FlipError;
use crate::math::{floor_div3, voxel_index, I64Vec3, TILE};
use crate::tree::face::{face_local, FaceChannel};
use crate::tree::{TileId, TileTree, Topology};
use rayon::prelude::*;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExtrapolateOptions {
    pub layers: u32,
}

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ExtrapolateStats {
    pub filled: usize,
    pub layers: u32,
}

pub fn known_faces(tree: &TileTree, liquid_phi: &str) -> Result<FaceChannel, FlipError> {
    let topo = tree.topology();
    let phi = tree.channel::<f32>(liquid_phi)?;
    let mut k = FaceChannel::new("known", topo, 0.0);
    let liquid_leaf = |l: u8, g: I64Vec3| -> bool {
        let tc = floor_div3(g, TILE);
        let Some(id) = topo.find_tile(l, tc) else {
            return false;
        };
        let lc = g - tc * TILE;
        let v = voxel_index(lc.x, lc.y, lc.z);
        let leaf = topo.child_mask(id).unwrap_or(0) >> v & 1 == 0;
        leaf && phi.block(id).map(|b| b[v] < 0.0).unwrap_or(false)
    };
    for l in 0..topo.num_levels() {
        let origins: Vec<I64Vec3> = topo
            .level_tiles(l)
            .map(|id| topo.tile_origin_voxel(id).unwrap_or_default())
            .collect();
        k.level_mut(l)
            .par_iter_mut()
            .zip(origins.par_iter())
            .for_each(|(b, &o)| {
                for (f, x) in b.iter_mut().enumerate() {
                    let (axis, c) = face_local(f);
                    let g = o + c;
                    let mut lo = g;
                    lo[axis] -= 1;
                    if liquid_leaf(l, g) || liquid_leaf(l, lo) {
                        *x = 1.0;
                    }
                }
            });
    }
    k.restrict(topo);
    Ok(k)
}

pub fn extrapolate_faces(
    topo: &Topology,
    velocity: &mut FaceChannel,
    known: &mut FaceChannel,
    opts: &ExtrapolateOptions,
) -> Result<ExtrapolateStats, FlipError> {
    let mut filled = 0;
    for _ in 0..opts.layers {
        let (u0, k0) = (velocity.clone(), known.clone());
        for l in 0..topo.num_levels() {
            let ids: Vec<(TileId, I64Vec3)> = topo
                .level_tiles(l)
                .map(|id| (id, topo.tile_origin_voxel(id).unwrap_or_default()))
                .collect();
            let n: usize = velocity
                .level_mut(l)
                .par_iter_mut()
                .zip(known.level_mut(l).par_iter_mut())
                .zip(ids.par_iter())
                .map(|((ub, kb), &(_, o))| {
                    let mut n = 0;
                    for f in 0..ub.len() {
                        if kb[f] > 0.0 {
                            continue;
                        }
                        let (axis, c) = face_local(f);
                        let g = o + c;
                        let (mut s, mut w) = (0.0f64, 0.0f64);
                        for d in 0..3 {
                            for sgn in [-1, 1] {
                                let mut q = g;
                                q[d] += sgn;
                                if k0.value(topo, l, axis, q).unwrap_or(0.0) > 0.0 {
                                    s += u0.value(topo, l, axis, q).unwrap_or(0.0) as f64;
                                    w += 1.0;
                                }
                            }
                        }
                        if w > 0.0 {
                            ub[f] = (s / w) as f32;
                            kb[f] = 1.0;
                            n += 1;
                        }
                    }
                    n
                })
                .sum();
            filled += n;
        }
        velocity.sync_mirrors(topo);
        known.sync_mirrors(topo);
    }
    for l in 0..topo.num_levels() {
        velocity
            .level_mut(l)
            .par_iter_mut()
            .zip(known.level(l).par_iter())
            .for_each(|(ub, kb)| {
                for f in 0..ub.len() {
                    if kb[f] <= 0.0 {
                        ub[f] = 0.0;
                    }
                }
            });
    }
    velocity.sync_mirrors(topo);
    velocity.restrict(topo);
    Ok(ExtrapolateStats {
        filled,
        layers: opts.layers,
    })
}
