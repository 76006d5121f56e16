//! Point location with a per-level cache, and re-blocking by a parallel stable counting sort.

use super::storage::{split_lengths, Blocking, Particles};
use super::ParticleError;
use crate::math::{floor_div3, pow5, voxel_index, DVec3, I64Vec3, TILE, TILE_VOXELS};
use crate::tree::{TileId, Topology, MAX_LEVELS, NONE};
use rayon::prelude::*;

/// Leaf voxel location with a one-entry cache per level (particles sorted by voxel hit it
/// almost always, so a lookup is a few integer divisions and no hashing).
pub struct Locator<'a> {
    topo: &'a Topology,
    cache: [(I64Vec3, u32, u128); MAX_LEVELS],
    /// Per level: finest voxels per voxel of the level, and its reciprocal (the divisions of
    /// a lookup become multiplications, see [`div_pow5`]).
    scale: [(i64, f64); MAX_LEVELS],
}

/// `a.div_euclid(s)` for `s = 5^k ≤ 5^7`: exact as `⌊(a + ½)·(1/s)⌋` for `0 ≤ a < 2⁴⁰` (the
/// quotient's fractional part stays within [½/s, 1 − ½/s], far wider than the f64 rounding of
/// the product), the integer division otherwise.
#[inline]
fn div_pow5(a: i64, s: i64, inv: f64) -> i64 {
    if (0..1i64 << 40).contains(&a) {
        ((a as f64 + 0.5) * inv) as i64
    } else {
        a.div_euclid(s)
    }
}

/// `x.floor() as i64` without the libm call (baseline x86-64 has no rounding instruction),
/// for finite `|x| ≤ 1e15`.
#[inline]
pub(crate) fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    if t as f64 > x {
        t - 1
    } else {
        t
    }
}

impl<'a> Locator<'a> {
    pub fn new(topo: &'a Topology) -> Self {
        Self {
            topo,
            cache: [(I64Vec3::MAX, NONE, 0); MAX_LEVELS],
            scale: std::array::from_fn(|l| {
                let s = pow5((MAX_LEVELS - 1 - l) as u32);
                (s, 1.0 / s as f64)
            }),
        }
    }

    /// The leaf tile and local voxel containing `p`, `None` outside the level-0 tiles or for
    /// non-finite points. Agrees with [`Topology::locate`].
    #[inline]
    pub fn locate(&mut self, p: DVec3) -> Option<(TileId, u8)> {
        let spec = self.topo.spec();
        // `TreeSpec::finest_coord`, with the floor inlined.
        let x = (p - spec.origin) / spec.voxel_size(MAX_LEVELS as u8 - 1);
        if !x.is_finite() || x.abs().max_element() > 1e15 {
            return None;
        }
        let f = I64Vec3::new(floor_i64(x.x), floor_i64(x.y), floor_i64(x.z));
        for level in 0..self.topo.num_levels() {
            let (s, inv) = self.scale[level as usize];
            let g = I64Vec3::new(
                div_pow5(f.x, s, inv),
                div_pow5(f.y, s, inv),
                div_pow5(f.z, s, inv),
            );
            let tc = floor_div3(g, TILE);
            let c = &mut self.cache[level as usize];
            if c.0 != tc {
                let id = self.topo.find_tile(level, tc)?;
                *c = (tc, id.index, self.topo.child_mask(id).ok()?);
            }
            let l = g - tc * TILE;
            let v = voxel_index(l.x, l.y, l.z) as u8;
            if c.2 >> v & 1 == 0 {
                return Some((TileId::new(level, c.1), v));
            }
        }
        None
    }
}

/// What a re-block did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ReblockStats {
    /// Particles kept (inside the level-0 tiles).
    pub kept: usize,
    /// Particles dropped because they left the allocated domain.
    pub dropped_outside: usize,
    /// Particles dropped because their position was NaN or infinite.
    pub dropped_nonfinite: usize,
}

const DROP_OUTSIDE: u32 = u32::MAX;
const DROP_NONFINITE: u32 = u32::MAX - 1;
/// Particles per task when locating.
const LOCATE_CHUNK: usize = 4096;

impl Particles {
    /// Sorts the particles into the leaf voxels of `topo` (tile by tile in the global tile
    /// order, voxel by voxel) and rebuilds the offsets. Particles outside the level-0 tiles or
    /// with non-finite positions are dropped and counted.
    ///
    /// A parallel counting sort: locate every particle, count per tile in each of a few
    /// contiguous chunks, prefix-sum over (tile, chunk), then per tile gather and sort its
    /// particles into its 125 voxels. The sort is stable (ties keep their previous order), so
    /// the result does not depend on the thread count or the chunking.
    pub fn reblock(&mut self, topo: &Topology) -> Result<ReblockStats, ParticleError> {
        let (tiles, level_start) = Blocking::layout(topo);
        let ntiles: usize = tiles.iter().sum();
        if ntiles.saturating_mul(TILE_VOXELS) >= DROP_NONFINITE as usize {
            return Err(ParticleError::BadParameter {
                name: "topology",
                why: format!("{ntiles} tiles exceed the 32-bit voxel keys of the particle sort"),
            });
        }
        let n = self.len();
        // 1. Keys: global voxel slot g * 125 + v, or a drop marker.
        let mut keys = vec![0u32; n];
        keys.par_chunks_mut(LOCATE_CHUNK)
            .zip(self.positions.par_chunks(LOCATE_CHUNK))
            .for_each(|(k, p)| {
                let mut loc = Locator::new(topo);
                for (k, p) in k.iter_mut().zip(p) {
                    *k = if !p.is_finite() {
                        DROP_NONFINITE
                    } else {
                        match loc.locate(p.as_dvec3()) {
                            Some((id, v)) => {
                                ((level_start[id.level as usize] + id.index as usize) * TILE_VOXELS
                                    + v as usize) as u32
                            }
                            None => DROP_OUTSIDE,
                        }
                    };
                }
            });
        let dropped_nonfinite = keys.par_iter().filter(|&&k| k == DROP_NONFINITE).count();
        let dropped_outside = keys.par_iter().filter(|&&k| k == DROP_OUTSIDE).count();

        // 2. Per chunk: tile histogram and the chunk's particles sorted stably by tile.
        let nchunks = (rayon::current_num_threads() * 4).clamp(1, n / 1024 + 1);
        let chunk = n.div_ceil(nchunks).max(1);
        let chunks: Vec<(Vec<u32>, Vec<u32>)> = keys
            .par_chunks(chunk)
            .map(|ks| {
                let mut start = vec![0u32; ntiles + 1];
                for &k in ks {
                    if k < DROP_NONFINITE {
                        start[k as usize / TILE_VOXELS + 1] += 1;
                    }
                }
                for t in 0..ntiles {
                    start[t + 1] += start[t];
                }
                let mut pos = start.clone();
                let mut sorted = vec![0u32; start[ntiles] as usize];
                for (i, &k) in ks.iter().enumerate() {
                    if k < DROP_NONFINITE {
                        let t = k as usize / TILE_VOXELS;
                        sorted[pos[t] as usize] = i as u32;
                        pos[t] += 1;
                    }
                }
                (start, sorted)
            })
            .collect();

        // 3. Tile sizes and starts.
        let sizes: Vec<usize> = (0..ntiles)
            .into_par_iter()
            .map(|t| chunks.iter().map(|(s, _)| (s[t + 1] - s[t]) as usize).sum())
            .collect();
        let kept: usize = sizes.iter().sum();

        // 4. Per tile: gather its particles (chunk order = previous order), sort into voxels.
        let mut perm = vec![0u32; kept];
        let mut offsets = vec![0u32; ntiles * TILE_VOXELS + 1];
        let mut tile_start = Vec::with_capacity(ntiles);
        let mut acc = 0usize;
        for &s in &sizes {
            tile_start.push(acc);
            acc += s;
        }
        offsets[ntiles * TILE_VOXELS] = kept as u32;
        let slices = split_lengths(&mut perm, sizes.iter().copied());
        slices
            .into_par_iter()
            .zip(offsets[..ntiles * TILE_VOXELS].par_chunks_mut(TILE_VOXELS))
            .enumerate()
            .for_each_init(Vec::new, |scratch: &mut Vec<u32>, (t, (out, voff))| {
                scratch.clear();
                for (c, (s, sorted)) in chunks.iter().enumerate() {
                    let base = (c * chunk) as u32;
                    scratch.extend(
                        sorted[s[t] as usize..s[t + 1] as usize]
                            .iter()
                            .map(|&i| base + i),
                    );
                }
                let mut count = [0u32; TILE_VOXELS + 1];
                for &i in scratch.iter() {
                    count[keys[i as usize] as usize % TILE_VOXELS + 1] += 1;
                }
                for v in 0..TILE_VOXELS {
                    count[v + 1] += count[v];
                }
                for v in 0..TILE_VOXELS {
                    voff[v] = (tile_start[t] + count[v] as usize) as u32;
                }
                for &i in scratch.iter() {
                    let v = keys[i as usize] as usize % TILE_VOXELS;
                    out[count[v] as usize] = i;
                    count[v] += 1;
                }
            });

        // 5. Apply the permutation to every column.
        self.apply(&perm);
        self.blocking = Some(Blocking {
            spec: *topo.spec(),
            tiles,
            level_start,
            offsets,
        });
        Ok(ReblockStats {
            kept,
            dropped_outside,
            dropped_nonfinite,
        })
    }

    /// Replaces every column by `column[perm[i]]` (dropping particles not in `perm`).
    pub(crate) fn apply(&mut self, perm: &[u32]) {
        let gather = |v: &Vec<crate::math::Vec3>| -> Vec<crate::math::Vec3> {
            perm.par_iter().map(|&i| v[i as usize]).collect()
        };
        self.positions = gather(&self.positions);
        self.velocities = gather(&self.velocities);
        for (_, c) in &mut self.columns {
            *c = c.gather(perm);
        }
    }
}
