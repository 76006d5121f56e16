//! Particles → level set: a union of spheres evaluated at every level of the tree from the
//! particles binned per tile, a spatially varying erosion (full where particles are dense,
//! little where they are sparse), then adaptive redistancing.

use super::{redistance, LevelSetError, RedistanceOptions};
use crate::math::{
    floor_div3, floor_div3_pow5, voxel_index, voxel_local, Aabb, DVec3, I64Vec3, Interp, Vec3,
    TILE, TILE_VOXELS,
};
use crate::tree::{Accessor, Block, TileId, TileTree};
use glam::IVec3;
use std::borrow::Cow;

use rayon::prelude::*;

/// Parameters of [`particles_to_levelset`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ParticleOptions {
    /// Sphere radius of every particle (used when no per-particle radii are given).
    pub radius: f32,
    /// Erosion (world units) where particles are dense; scaled down linearly with the local
    /// count of particles within two radii, reaching zero for an isolated particle's
    /// neighbourhood count of 0.
    pub erosion: f32,
    /// Count of particles within two radii of a voxel at which erosion is full.
    pub full_count: u32,
    /// Zhu & Bridson's averaged spheres instead of the plain union (0 = off): at the finest
    /// level a voxel's value is `|x − x̄| − r̄`, with `x̄` and `r̄` the means of the particles'
    /// positions and radii weighted by `(1 − d²/R²)³` within the kernel radius `R` (world
    /// units; about twice the particle spacing). Inside a dense region `x̄ ≈ x`, so jittered
    /// particles leave no holes; near the surface `x̄` moves inward. Erosion is not applied.
    pub kernel: f32,
    /// With `kernel > 0`: voxels deep inside, whose every voxel within `⌈R/h − ½⌉ + 1` voxels
    /// (the kernel's reach and one more) holds a particle, are not averaged but take minus the
    /// mean radius of their own particles (the value the averaged spheres approach there, where
    /// `x̄ ≈ x`), so only the voxels near the surface pay for the kernel. Such a voxel and its
    /// face neighbours lie inside with all their kernel's particles around them, so they are
    /// neither interface voxels nor read by one: the finest level redistances to the same
    /// distances. Coarser levels hold the restriction of the finest values, which the skipped
    /// voxels shift slightly (by `|x − x̄|`, a few hundredths of a voxel).
    pub skip_interior: bool,
    /// Mirror walls (a closed box the liquid cannot leave): before redistancing, every voxel
    /// centred outside the box takes the value of its mirror image inside it, so the level set
    /// continues through the walls as the reflection of the liquid and has no zero set along
    /// them. Liquid touching a wall then has no surface there (a refinement band or an
    /// extrapolation that reads the level set sees only the free surface). `None`: no walls.
    pub mirror: Option<Aabb>,
    /// How a level coarser than the finest sums up the particles in each of its voxels.
    pub coarse: CoarseSpheres,
    pub redistance: RedistanceOptions,
}

/// The sphere that stands for the particles of one voxel at a level coarser than the finest
/// (one sphere per occupied voxel, at the particles' mean: those levels only need the sign and
/// a rough distance, and redistancing follows).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum CoarseSpheres {
    /// Large enough to cover the voxel (radius `0.87 h`, or the largest particle radius if
    /// larger): no particle is ever lost, even one alone in a coarse leaf voxel, at the price
    /// of turning every voxel that holds a particle liquid.
    #[default]
    Cover,
    /// Holding the particles' volume: particles sampled at a spacing of about their radius `r`
    /// stand for `r³` each, so a full voxel gets radius `(3/4π)^⅓ h ≈ 0.62 h` and its centre
    /// lies 0.62 h inside, while a voxel holding one stray particle of a finer level's radius
    /// stays air. Never smaller than the largest particle's own sphere. The liquid step's
    /// choice: there a covered stray voxel is liquid volume gained, and every voxel refined
    /// from it starts liquid too.
    Volume,
}

impl ParticleOptions {
    /// Defaults for particles sampled at spacing ≈ `radius`: the union of spheres bulges about
    /// half a radius beyond the sampled volume, which the erosion removes.
    pub fn with_radius(radius: f32) -> Self {
        Self {
            radius,
            erosion: 0.5 * radius,
            full_count: 8,
            kernel: 0.0,
            skip_interior: false,
            mirror: None,
            coarse: CoarseSpheres::Cover,
            redistance: RedistanceOptions::default(),
        }
    }
}

/// Replaces the `f32` channel `name` by the level set of the particles (negative inside).
/// `radii`, if given, holds one radius per particle. Voxels farther than a few voxels from any
/// particle get the (positive) distance bound before redistancing fixes them.
pub fn particles_to_levelset(
    tree: &mut TileTree,
    name: &str,
    positions: &[Vec3],
    radii: Option<&[f32]>,
    opts: &ParticleOptions,
) -> Result<(), LevelSetError> {
    let bad = |name: &'static str, why: String| LevelSetError::BadParameter { name, why };
    if !(opts.radius.is_finite() && opts.radius > 0.0) {
        return Err(bad("radius", format!("must be > 0, got {}", opts.radius)));
    }
    if !(opts.erosion.is_finite() && opts.erosion >= 0.0) {
        return Err(bad("erosion", format!("must be ≥ 0, got {}", opts.erosion)));
    }
    if !(opts.kernel.is_finite() && opts.kernel >= 0.0) {
        return Err(bad("kernel", format!("must be ≥ 0, got {}", opts.kernel)));
    }
    if let Some(b) = &opts.mirror {
        if !(b.min.is_finite() && b.max.is_finite() && b.min.cmplt(b.max).all()) {
            return Err(bad(
                "mirror",
                format!("the mirror box {}..{} is empty or not finite", b.min, b.max),
            ));
        }
    }
    if opts.full_count == 0 {
        return Err(bad("full_count", "must be at least 1".into()));
    }
    if let Some(r) = radii {
        if r.len() != positions.len() {
            return Err(bad(
                "radii",
                format!("{} radii for {} particles", r.len(), positions.len()),
            ));
        }
        if let Some(i) = r.iter().position(|x| !(x.is_finite() && *x > 0.0)) {
            return Err(bad("radii", format!("particle {i} has radius {}", r[i])));
        }
    }
    if let Some(i) = positions.iter().position(|p| !p.is_finite()) {
        return Err(bad(
            "positions",
            format!("particle {i} is at {}", positions[i]),
        ));
    }
    tree.channel::<f32>(name)?;
    let levels = tree.topology().num_levels();
    let spec = *tree.spec();
    let finest = levels - 1;
    // Every particle's voxel at the finest addressable level, once for all levels: a level's
    // voxel follows from it by an exact integer division (what `voxel_coord` does per call).
    let fine = finest_coords(&spec, positions);
    for l in 0..levels {
        // Coarser levels only need the sign and a rough distance (redistancing follows), so
        // their spheres are aggregated per occupied voxel of the level (see
        // [`CoarseSpheres`]). The finest level uses every particle.
        let (pts, rad): (Cow<[Vec3]>, Cow<[f32]>) = if l == finest {
            (
                Cow::Borrowed(positions),
                match radii {
                    Some(r) => Cow::Borrowed(r),
                    None => Cow::Owned(vec![opts.radius; positions.len()]),
                },
            )
        } else {
            let (p, r) = aggregate(positions, &fine, radii, opts.radius, opts.coarse, &spec, l);
            (Cow::Owned(p), Cow::Owned(r))
        };
        let erosion = if l == finest { opts.erosion } else { 0.0 };
        let kernel = if l == finest { opts.kernel } else { 0.0 };
        let skip = opts.skip_interior && l == finest;
        let blocks = union_of_spheres(
            tree,
            l,
            &pts,
            (l == finest).then_some(&fine[..]),
            &rad,
            erosion,
            opts.full_count,
            kernel,
            skip,
            opts.mirror.as_ref(),
        )?;
        tree.channel_mut::<f32>(name)?
            .level_mut(l)
            .copy_from_slice(&blocks);
    }
    if let Some(b) = &opts.mirror {
        mirror_through_walls(tree, name, b)?;
    }
    redistance(tree, name, &opts.redistance)?;
    Ok(())
}

/// Continues the `f32` level set `name` through the walls of the closed box `b` by reflection:
/// every voxel centred outside `b` takes the value at its mirror image across the nearest
/// walls (clamped into the box), read at the voxel's own level (prolonged from coarser levels
/// where that level has no tile). Only outside values change, and they are read only from
/// inside, so the result does not depend on the order of the tiles. A shape touching a wall
/// then has no zero crossing there, and a [`redistance`] afterwards gives every voxel its
/// distance to the shape's surface inside the box alone (its free surface).
pub fn mirror_through_walls(
    tree: &mut TileTree,
    name: &str,
    b: &Aabb,
) -> Result<(), LevelSetError> {
    if !(b.min.is_finite() && b.max.is_finite() && b.min.cmplt(b.max).all()) {
        return Err(LevelSetError::BadParameter {
            name: "mirror",
            why: format!("the mirror box {}..{} is empty or not finite", b.min, b.max),
        });
    }
    let spec = *tree.spec();
    let levels = tree.topology().num_levels();
    for l in 0..levels {
        let topo = tree.topology();
        let ch = tree.channel::<f32>(name)?;
        let ids: Vec<TileId> = topo.level_tiles(l).collect();
        let blocks: Vec<Option<Block<f32>>> = ids
            .par_iter()
            .map_init(
                || Accessor::new(topo, ch),
                |acc, &id| -> Result<Option<Block<f32>>, crate::tree::TreeError> {
                    let o = topo.tile_origin_voxel(id)?;
                    // Voxel centres grow along each axis: a tile whose first and last centres
                    // lie inside holds no voxel to mirror.
                    if inside(&spec, l, b, o) {
                        return Ok(None);
                    }
                    let mut out = *ch.block(id)?;
                    let mut changed = false;
                    for (v, x) in out.iter_mut().enumerate() {
                        let c = spec.voxel_centre(l, o + voxel_local(v));
                        if let Some(mv) = mirror_source(&spec, l, b, c) {
                            *x = acc.value_at(l, mv, Interp::Linear);
                            changed = true;
                        }
                    }
                    Ok(changed.then_some(out))
                },
            )
            .collect::<Result<_, _>>()?;
        let level = tree.channel_mut::<f32>(name)?.level_mut(l);
        for (dst, src) in level.iter_mut().zip(blocks) {
            if let Some(src) = src {
                *dst = src;
            }
        }
    }
    Ok(())
}

/// Whether every voxel centre of the tile of level `l` with origin voxel `o` lies inside `b`
/// (centres grow along each axis, so the first and the last decide).
fn inside(spec: &crate::tree::TreeSpec, l: u8, b: &Aabb, o: I64Vec3) -> bool {
    b.contains(spec.voxel_centre(l, o)) && b.contains(spec.voxel_centre(l, o + (TILE - 1)))
}

/// The voxel of level `l` whose value [`mirror_through_walls`] gives the voxel centred at `c`:
/// `c`'s mirror image across the nearest walls of `b`, clamped to the box's voxel centres.
/// `None` for a voxel centred inside (it keeps its value).
fn mirror_source(spec: &crate::tree::TreeSpec, l: u8, b: &Aabb, c: DVec3) -> Option<I64Vec3> {
    if b.contains(c) {
        return None;
    }
    let h = spec.voxel_size(l);
    let (lo, hi) = (b.min + 0.5 * h, b.max - 0.5 * h);
    let mut m = c;
    for a in 0..3 {
        if m[a] < b.min[a] {
            m[a] = 2.0 * b.min[a] - m[a];
        } else if m[a] > b.max[a] {
            m[a] = 2.0 * b.max[a] - m[a];
        }
        // A box thinner than a voxel of this level has no centre inside.
        m[a] = if lo[a] <= hi[a] {
            m[a].clamp(lo[a], hi[a])
        } else {
            0.5 * (b.min[a] + b.max[a])
        };
    }
    spec.voxel_coord(l, m)
}

/// Per point, [`crate::tree::TreeSpec::finest_coord`]: its voxel at the finest addressable
/// level, from which [`level_coord`] gives its voxel at any level.
fn finest_coords(spec: &crate::tree::TreeSpec, points: &[Vec3]) -> Vec<Option<I64Vec3>> {
    points
        .par_iter()
        .map(|p| spec.finest_coord(p.as_dvec3()))
        .collect()
}

/// The voxel of `level` holding the point whose finest addressable voxel is `fine`: the same
/// as [`crate::tree::TreeSpec::voxel_coord`] of the point.
#[inline]
fn level_coord(fine: Option<I64Vec3>, level: u8) -> Option<I64Vec3> {
    fine.map(|f| floor_div3_pow5(f, (crate::tree::MAX_LEVELS - 1 - level as usize) as u32))
}

/// One sphere per occupied voxel of `level`, at the mean of its particles (f64 sums in index
/// order), sized by `coarse`; `fine` holds the particles' [`finest_coords`].
fn aggregate(
    positions: &[Vec3],
    fine: &[Option<I64Vec3>],
    radii: Option<&[f32]>,
    radius: f32,
    coarse: CoarseSpheres,
    spec: &crate::tree::TreeSpec,
    level: u8,
) -> (Vec<Vec3>, Vec<f32>) {
    let h = spec.voxel_size(level) as f32;
    let keys: Vec<Option<I64Vec3>> = fine.par_iter().map(|&f| level_coord(f, level)).collect();
    let cells = Cells::new(&keys);
    drop(keys);
    let order = &cells.order;
    cells
        .groups()
        .into_par_iter()
        .map(|g| {
            let n = g.len();
            let mut sum = glam::DVec3::ZERO;
            let (mut volume, mut largest) = (0.0f64, 0.0f32);
            for &i in &order[g] {
                let i = i as usize;
                sum += positions[i].as_dvec3();
                let r = radii.map_or(radius, |r| r[i]);
                volume += (r as f64).powi(3);
                largest = largest.max(r);
            }
            let r = match coarse {
                CoarseSpheres::Cover => (0.87 * h).max(largest),
                CoarseSpheres::Volume => {
                    ((0.75 / std::f64::consts::PI * volume).cbrt() as f32).max(largest)
                }
            };
            ((sum / n as f64).as_vec3(), r)
        })
        .unzip()
}

/// Particles grouped by an integer cell (a tile or voxel of one level): for each occupied
/// cell in (z, y, x) order, the indices of its particles in increasing order. The same
/// grouping as a sort of `(cell, index)` pairs, by a stable parallel counting sort over the
/// cells' bounding box where that box is small enough, else by that comparison sort.
struct Cells {
    /// Particle indices, grouped by cell.
    order: Vec<u32>,
    kind: CellIndex,
}

enum CellIndex {
    /// Dense cells of the box `lo + [0, dims)`, in (z, y, x) order: cell `c` holds
    /// `order[starts[c]..starts[c + 1]]`.
    Dense {
        lo: I64Vec3,
        dims: I64Vec3,
        starts: Vec<u32>,
    },
    /// The cell of every entry of `order` (sorted).
    Sorted(Vec<I64Vec3>),
}

/// The (z, y, x)-order index of cell offset `d` in a dense box of `dims` cells.
#[inline(always)]
fn dense_index(d: I64Vec3, dims: I64Vec3) -> usize {
    ((d.z * dims.y + d.y) * dims.x + d.x) as usize
}

/// Particles per chunk of the counting sort (a fixed size, so the grouping and every result
/// do not depend on the thread count).
const CELL_CHUNK: usize = 1 << 15;

impl Cells {
    fn new(keys: &[Option<I64Vec3>]) -> Self {
        let (lo, hi) = keys
            .par_iter()
            .filter_map(|k| *k)
            .fold(
                || (I64Vec3::MAX, I64Vec3::MIN),
                |(lo, hi), k| (lo.min(k), hi.max(k)),
            )
            .reduce(
                || (I64Vec3::MAX, I64Vec3::MIN),
                |a, b| (a.0.min(b.0), a.1.max(b.1)),
            );
        let chunks = keys.len().div_ceil(CELL_CHUNK);
        if lo.cmple(hi).all() {
            let dims = hi - lo + I64Vec3::ONE;
            let cells = (dims.x as u128) * (dims.y as u128) * (dims.z as u128);
            // One count per cell and chunk: dense only while that stays near the particle
            // count (a sparse level's box can hold far more cells than particles).
            let budget = (keys.len() as u128 + (1 << 16)).min(1 << 26);
            if cells * (chunks as u128) <= budget && keys.len() < u32::MAX as usize {
                return Self::dense(keys, lo, dims, cells as usize);
            }
        }
        Self::sorted(keys)
    }

    /// The comparison sort of `(cell, index)` pairs (for sparse boxes).
    fn sorted(keys: &[Option<I64Vec3>]) -> Self {
        let mut pairs: Vec<(I64Vec3, u32)> = keys
            .par_iter()
            .enumerate()
            .filter_map(|(i, k)| k.map(|k| (k, i as u32)))
            .collect();
        pairs.par_sort_unstable_by_key(|&(v, i)| (v.z, v.y, v.x, i));
        let (cells, order) = pairs.into_par_iter().unzip();
        Self {
            order,
            kind: CellIndex::Sorted(cells),
        }
    }

    fn dense(keys: &[Option<I64Vec3>], lo: I64Vec3, dims: I64Vec3, cells: usize) -> Self {
        let index = |k: I64Vec3| dense_index(k - lo, dims);
        // Per chunk: its particles grouped by cell (a serial counting sort) and the cell
        // starts within the chunk.
        let local: Vec<(Vec<u32>, Vec<u32>)> = keys
            .par_chunks(CELL_CHUNK)
            .enumerate()
            .map(|(c, chunk)| {
                let mut starts = vec![0u32; cells + 1];
                for k in chunk.iter().flatten() {
                    starts[index(*k) + 1] += 1;
                }
                for i in 0..cells {
                    starts[i + 1] += starts[i];
                }
                let mut next = starts.clone();
                let mut order = vec![0u32; starts[cells] as usize];
                let base = (c * CELL_CHUNK) as u32;
                for (j, k) in chunk.iter().enumerate() {
                    if let Some(k) = k {
                        let slot = &mut next[index(*k)];
                        order[*slot as usize] = base + j as u32;
                        *slot += 1;
                    }
                }
                (order, starts)
            })
            .collect();
        let counts: Vec<u32> = (0..cells)
            .into_par_iter()
            .map(|i| local.iter().map(|(_, s)| s[i + 1] - s[i]).sum())
            .collect();
        let mut starts = vec![0u32; cells + 1];
        for i in 0..cells {
            starts[i + 1] = starts[i] + counts[i];
        }
        // Every cell's run is its chunks' runs in chunk order: increasing indices.
        let mut order = vec![0u32; starts[cells] as usize];
        let mut runs: Vec<(usize, &mut [u32])> = Vec::with_capacity(cells);
        let mut rest = order.as_mut_slice();
        for (i, &n) in counts.iter().enumerate() {
            let (run, tail) = std::mem::take(&mut rest).split_at_mut(n as usize);
            if n > 0 {
                runs.push((i, run));
            }
            rest = tail;
        }
        runs.into_par_iter().for_each(|(i, run)| {
            let mut at = 0;
            for (o, s) in &local {
                let part = &o[s[i] as usize..s[i + 1] as usize];
                run[at..at + part.len()].copy_from_slice(part);
                at += part.len();
            }
        });
        Self {
            order,
            kind: CellIndex::Dense { lo, dims, starts },
        }
    }

    /// The positions in `order` of the particles of cell `k`.
    fn range(&self, k: I64Vec3) -> std::ops::Range<usize> {
        match &self.kind {
            CellIndex::Dense { lo, dims, starts } => {
                let d = k - *lo;
                if d.cmplt(I64Vec3::ZERO).any() || d.cmpge(*dims).any() {
                    return 0..0;
                }
                let i = dense_index(d, *dims);
                starts[i] as usize..starts[i + 1] as usize
            }
            CellIndex::Sorted(cells) => {
                let kk = (k.z, k.y, k.x);
                let a = cells.partition_point(|b| (b.z, b.y, b.x) < kk);
                let b = a + cells[a..].partition_point(|&b| b == k);
                a..b
            }
        }
    }

    /// The occupied cells' ranges in (z, y, x) order.
    fn groups(&self) -> Vec<std::ops::Range<usize>> {
        match &self.kind {
            CellIndex::Dense { starts, .. } => starts
                .par_windows(2)
                .filter(|w| w[1] > w[0])
                .map(|w| w[0] as usize..w[1] as usize)
                .collect(),
            CellIndex::Sorted(cells) => {
                let mut out = Vec::new();
                let mut a = 0;
                while a < cells.len() {
                    let b = a + cells[a..].partition_point(|&c| c == cells[a]);
                    out.push(a..b);
                    a = b;
                }
                out
            }
        }
    }
}

/// The eroded union of spheres at every voxel of `level`: `min_i |x − p_i| − r_i`, plus
/// `erosion · min(1, count/full_count)` where `count` is the number of particles within two
/// radii, clamped to a band of three voxels outside. With `kernel > 0` the averaged spheres
/// instead, and with `skip_interior` those only off the interior (see
/// [`ParticleOptions::skip_interior`]). With `mirror`, the voxels that
/// [`mirror_through_walls`] overwrites from a voxel inside the box are left at the band (their
/// value is never read). `fine`, if given, holds the points' [`finest_coords`].
#[allow(clippy::too_many_arguments)]
fn union_of_spheres(
    tree: &TileTree,
    l: u8,
    pts: &[Vec3],
    fine: Option<&[Option<I64Vec3>]>,
    rad: &[f32],
    erosion: f32,
    full_count: u32,
    kernel: f32,
    skip_interior: bool,
    mirror: Option<&Aabb>,
) -> Result<Vec<Block<f32>>, LevelSetError> {
    let spec = *tree.spec();
    let h = spec.voxel_size(l) as f32;
    let band = 3.0 * h;
    let rmax = rad.iter().fold(0.0f32, |m, &x| m.max(x));
    // Averaged spheres read only the kernel; the union of spheres its band and count radius.
    let reach_of = |r: f32| if kernel > 0.0 { kernel } else { 2.0 * r + band };
    let reach = reach_of(rmax);
    // Bin by tile of this level (no allocation per particle), keeping each particle's voxel
    // within its tile.
    // (Into vectors of the exact length: `unzip` would collect chunks and append them.)
    let (mut keys, mut within): (Vec<Option<I64Vec3>>, Vec<u8>) = (Vec::new(), Vec::new());
    let own;
    let fine = match fine {
        Some(f) => f,
        None => {
            own = finest_coords(&spec, pts);
            &own
        }
    };
    fine.par_iter()
        .map(|&f| match level_coord(f, l) {
            Some(v) => {
                let t = floor_div3(v, 5);
                let q = v - t * TILE;
                (Some(t), voxel_index(q.x, q.y, q.z) as u8)
            }
            None => (None, 0),
        })
        .unzip_into_vecs(&mut keys, &mut within);
    let bins = Cells::new(&keys);
    // The interior test reads the occupancy up to `depth` voxels around a voxel: the kernel's
    // reach in voxels (a particle within R of a centre lies in a voxel at most ⌈R/h − ½⌉
    // away) and one more, within the tile's 26 neighbours.
    let depth = ((kernel / h - 0.5).ceil().max(0.0) as usize + 1).min(TILE as usize + 1);
    let interior = skip_interior && kernel > 0.0 && depth <= TILE as usize;
    // Per particle in bin order, its voxel within its tile; per tile, its occupied voxels.
    let local: Vec<u8> = if interior {
        bins.order.par_iter().map(|&i| within[i as usize]).collect()
    } else {
        Vec::new()
    };
    drop(within);
    // The spheres in bin order, contiguous: every tile streams through its neighbours' bins.
    let sorted: Vec<(Vec3, f32)> = bins
        .order
        .par_iter()
        .map(|&i| (pts[i as usize], rad[i as usize]))
        .collect();
    let k = (reach / (5.0 * h)).ceil() as i64;
    // The lower corner of tile `t`, as the tile's loop below computes it.
    let lo_corner_of = |t: I64Vec3| spec.voxel_centre(l, t * TILE).as_vec3() - Vec3::splat(0.5 * h);
    // Per sphere, the tiles around its bin that its reach overlaps, one bit per offset
    // `-k..=k` on each axis (2k + 1 bits per axis): most of the (2k + 1)³ tiles that stream
    // through a bin lie out of a sphere's reach, and the tile's own test of that rejects them
    // one by one. The test is separable by axis; the bits are its bounds per axis from the
    // bin's corner (one voxel centre per sphere): a tile whose voxel centres, h/2 inside its
    // faces, lie within reach on every axis always has its bits set (rounding is far below
    // h/2), and the tile's own test rejects the rest, so the sums are the same.
    let width = 2 * k + 1;
    let masked = 3 * width <= 64;
    let reach_masks: Vec<u64> = if masked {
        bins.order
            .par_iter()
            .zip(&sorted)
            .map(|(&i, &(p, r))| {
                let Some(key) = keys[i as usize] else {
                    return 0;
                };
                let reach_p = reach_of(r);
                let corner = lo_corner_of(key);
                let side = 5.0 * h;
                let mut m = 0u64;
                for d in 0..3 {
                    for e in -k..=k {
                        let lo = corner[d] + e as f32 * side;
                        if p[d] - reach_p < lo + side && p[d] + reach_p >= lo {
                            m |= 1 << (d as i64 * width + e + k);
                        }
                    }
                }
                m
            })
            .collect()
    } else {
        Vec::new()
    };
    drop(keys);
    let topo = tree.topology();
    let ids: Vec<TileId> = topo.level_tiles(l).collect();
    let occupied: Vec<u128> = if interior {
        ids.par_iter()
            .map(|&id| {
                let range = bins.range(topo.tile_coord(id)?);
                Ok(local[range].iter().fold(0u128, |m, &v| m | 1 << v))
            })
            .collect::<Result<_, crate::tree::TreeError>>()?
    } else {
        Vec::new()
    };
    let blocks = ids
        .par_iter()
        .map(|&id| {
            let t = topo.tile_coord(id)?;
            let o = topo.tile_origin_voxel(id)?;
            let mut out = [band; TILE_VOXELS];
            let mut count = [0u32; TILE_VOXELS];
            let mut centres = [Vec3::ZERO; TILE_VOXELS];
            for (v, c) in centres.iter_mut().enumerate() {
                *c = spec.voxel_centre(l, o + voxel_local(v)).as_vec3();
            }
            let lo_corner = lo_corner_of(t);
            // Per row (y, z) of the tile, the voxels that are averaged (bit x).
            let mut rows = [0x1fu8; 25];
            let mut mean_radius = [0.0f32; TILE_VOXELS];
            if interior {
                let nb = topo.neighbors(id)?;
                let deep = interior_voxels(
                    &std::array::from_fn(|s| match nb[s] {
                        crate::tree::NONE => 0,
                        n => occupied[n as usize],
                    }),
                    depth,
                );
                for (r, row) in rows.iter_mut().enumerate() {
                    *row = !(deep >> (5 * r)) as u8 & 0x1f;
                }
                if deep != 0 {
                    // Their own particles' mean radius (f64 sums in index order).
                    let range = bins.range(t);
                    let mut sum = [(0.0f64, 0u32); TILE_VOXELS];
                    for (&v, &(_, r)) in local[range.clone()].iter().zip(&sorted[range]) {
                        let e = &mut sum[v as usize];
                        e.0 += r as f64;
                        e.1 += 1;
                    }
                    for (m, (s, n)) in mean_radius.iter_mut().zip(sum) {
                        if n > 0 {
                            *m = (s / n as f64) as f32;
                        }
                    }
                }
            }
            if let Some(b) = mirror.filter(|b| !inside(&spec, l, b, o)) {
                for v in 0..TILE_VOXELS {
                    let src = mirror_source(&spec, l, b, spec.voxel_centre(l, o + voxel_local(v)));
                    // Read from a voxel that itself keeps its value (in a box at least a voxel
                    // wide, always).
                    if src.is_some_and(|s| b.contains(spec.voxel_centre(l, s))) {
                        rows[v / 5] &= !(1 << (v % 5));
                    }
                }
            }
            // The evaluated voxels' bounding box: a sphere reaching none of it is skipped.
            let (mut live_lo, mut live_hi) = (IVec3::splat(5), IVec3::splat(-1));
            for (r, &row) in rows.iter().enumerate() {
                if row != 0 {
                    let (y, z) = ((r % 5) as i32, (r / 5) as i32);
                    let (x0, x1) = (row.trailing_zeros() as i32, 7 - row.leading_zeros() as i32);
                    live_lo = live_lo.min(IVec3::new(x0, y, z));
                    live_hi = live_hi.max(IVec3::new(x1, y, z));
                }
            }
            let live = live_lo.cmple(live_hi).all();
            if kernel > 0.0 {
                let mut sums = [[[0.0f32; 8]; 25]; 5];
                if live {
                    let tile = AveragedTile {
                        sorted: &sorted,
                        masks: &reach_masks,
                        axes: std::array::from_fn(|d| {
                            std::array::from_fn(|i| centres[[i, i * 5, i * 25][d]][d])
                        }),
                        axis_x: std::array::from_fn(|i| if i < 5 { centres[i].x } else { 0.0 }),
                        lo_corner,
                        inv_h: 1.0 / h,
                        kernel,
                        live_lo,
                        live_hi,
                        rows: &rows,
                    };
                    averaged_sums(&tile, &bins, t, k, &mut sums);
                }
                for v in 0..TILE_VOXELS {
                    let (row, x) = (v / 5, v % 5);
                    let e = |c: usize| sums[c][row][x];
                    if rows[row] >> x & 1 == 0 {
                        out[v] = (-mean_radius[v]).min(band);
                    } else if e(0) > 0.0 {
                        let mean = Vec3::new(e(1), e(2), e(3)) / e(0);
                        out[v] = ((centres[v] - mean).length() - e(4) / e(0)).min(band);
                    }
                }
                return Ok(out);
            }
            // No voxel left to evaluate: no bin is streamed.
            for dz in (-k..=k).filter(|_| live) {
                for dy in -k..=k {
                    for dx in -k..=k {
                        let key = t + I64Vec3::new(dx, dy, dz);
                        let range = bins.range(key);
                        // This tile is at offset -d from the bin.
                        let (sx, sy, sz) = (k - dx, width + k - dy, 2 * width + k - dz);
                        for (j, &(p, r)) in sorted[range.clone()].iter().enumerate() {
                            if masked {
                                let m = reach_masks[range.start + j];
                                if (m >> sx) & (m >> sy) & (m >> sz) & 1 == 0 {
                                    continue;
                                }
                            }
                            // Only the voxels of this tile within reach of the particle: the
                            // voxel range floor(lo)..=floor(hi) clamped to 0..=4, tested before
                            // any rounding (floor > 4 ⇔ ≥ 5, floor < 0 ⇔ < 0) and rounded by
                            // truncation of non-negative values (no floor call per visit).
                            let reach_p = reach_of(r);
                            let a = (p - lo_corner - Vec3::splat(reach_p)) / h;
                            let c = (p - lo_corner + Vec3::splat(reach_p)) / h;
                            if a.max_element() >= 5.0 || c.min_element() < 0.0 {
                                continue;
                            }
                            let a = a.max(Vec3::ZERO).as_ivec3().max(live_lo);
                            let c = c.as_ivec3().min(live_hi);
                            if a.cmpgt(c).any() {
                                continue;
                            }
                            // Squared offsets per axis (a centre coordinate depends on its own
                            // axis only); summed in length_squared's order, x + y + z.
                            let sq: [[f32; 5]; 3] = std::array::from_fn(|d| {
                                std::array::from_fn(|i| {
                                    let q = [i, i * 5, i * 25][d];
                                    let e = centres[q][d] - p[d];
                                    e * e
                                })
                            });
                            for z in a.z..=c.z {
                                for y in a.y..=c.y {
                                    if rows[(z * 5 + y) as usize] == 0 {
                                        continue;
                                    }
                                    for x in a.x..=c.x {
                                        let v = ((z * 5 + y) * 5 + x) as usize;
                                        let d2 = sq[0][x as usize]
                                            + sq[1][y as usize]
                                            + sq[2][z as usize];
                                        let d = d2.sqrt();
                                        out[v] = out[v].min(d - r);
                                        count[v] += (d < 2.0 * r) as u32;
                                    }
                                }
                            }
                        }
                    }
                }
            }
            for v in 0..TILE_VOXELS {
                let w = (count[v] as f32 / full_count as f32).min(1.0);
                out[v] = (out[v] + erosion * w).min(band);
            }
            Ok(out)
        })
        .collect::<Result<_, crate::tree::TreeError>>()?;
    Ok(blocks)
}

/// One tile of [`union_of_spheres`]'s averaged spheres: what its loop over the spheres of the
/// bins around it reads.
struct AveragedTile<'a> {
    /// The spheres in bin order.
    sorted: &'a [(Vec3, f32)],
    /// Per sphere, the tiles around its bin within its reach (empty: no masks).
    masks: &'a [u64],
    /// The tile's voxel centres along each axis (a centre's coordinate depends on its axis
    /// only).
    axes: [[f32; 5]; 3],
    /// `axes[0]` in eight lanes (lanes 5..8 unread: [`RowLanes::squares_x`] masks them).
    axis_x: [f32; 8],
    lo_corner: Vec3,
    inv_h: f32,
    kernel: f32,
    /// The evaluated voxels' bounding box and rows (bit x of row `z * 5 + y`).
    live_lo: IVec3,
    live_hi: IVec3,
    rows: &'a [u8; 25],
}

/// Per component (Σw, Σw·x, Σw·y, Σw·z, Σw·r) and row `z * 5 + y` of a tile, the sums of its
/// five voxels in lanes 0..5 of eight (a row is one vector; lanes 5..8 stay unread).
type RowSums = [[[f32; 8]; 25]; 5];

/// The averaged spheres' sums of one tile from the bins within `k` tiles, each voxel's
/// particles added in bin order (the order of the scalar loop this replaces, so the sums are
/// the same bit for bit). A sphere adds to whole rows of the tile: a voxel beyond the kernel
/// gets weight 0, and adding `+0` or `−0` leaves every sum as it is (a sum starting at `+0`
/// never becomes `−0`), so only the planes the kernel reaches are visited, and in them every
/// row of the sphere's box (a row past the kernel adds `+0`). The filters (masks, the tile's
/// bounds, the planes' lower bounds) only skip spheres and rows that add nothing: each keeps
/// half a voxel of margin or compares exactly.
fn averaged_sums(tile: &AveragedTile, bins: &Cells, t: I64Vec3, k: i64, sums: &mut RowSums) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above).
        return unsafe { averaged_sums_avx2(tile, bins, t, k, sums) };
    }
    averaged_sums_any::<ScalarRows>(tile, bins, t, k, sums)
}

/// [`averaged_sums_any`] compiled with AVX2, a row's eight lanes in one register by
/// [`Avx2Rows`] (separate multiplies and adds, no FMA, so the sums are the same bit for bit).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn averaged_sums_avx2(
    tile: &AveragedTile,
    bins: &Cells,
    t: I64Vec3,
    k: i64,
    sums: &mut RowSums,
) {
    averaged_sums_any::<Avx2Rows>(tile, bins, t, k, sums)
}

/// The two lane-wise steps of [`averaged_sums_any`]: a sphere's squared x offsets to a tile's
/// five voxel columns, and the weights of one row added to its sums. Both give the IEEE
/// results of the scalar expressions of [`ScalarRows`], lane by lane and in the same order.
trait RowLanes {
    /// Lanes 0..5: `(axis[i] − px)²`; lanes 5..8: `f32::MAX` (weight 0 at any row).
    fn squares_x(axis: &[f32; 8], px: f32) -> [f32; 8];
    /// `w = s > 0 ? s·s·s : 0` with `s = 1 − ((sqx + sy) + sz)·inv_k2` per lane, then
    /// `sums[0] += w` and `sums[c] += w·q[c]` for the four other components.
    fn add_row(
        sums: &mut RowSums,
        row: usize,
        sqx: &[f32; 8],
        syz: [f32; 2],
        inv_k2: f32,
        q: [f32; 5],
    );
}

/// [`RowLanes`] as plain lane loops (what the compiler vectorises as it can).
struct ScalarRows;

impl RowLanes for ScalarRows {
    #[inline(always)]
    fn squares_x(axis: &[f32; 8], px: f32) -> [f32; 8] {
        std::array::from_fn(|i| {
            let e = axis[i] - px;
            if i < 5 {
                e * e
            } else {
                f32::MAX
            }
        })
    }

    #[inline(always)]
    fn add_row(
        sums: &mut RowSums,
        row: usize,
        sqx: &[f32; 8],
        syz: [f32; 2],
        inv_k2: f32,
        q: [f32; 5],
    ) {
        let [sy, sz] = syz;
        let w: [f32; 8] = std::array::from_fn(|i| {
            let s = 1.0 - (sqx[i] + sy + sz) * inv_k2;
            if s > 0.0 {
                s * s * s
            } else {
                0.0
            }
        });
        for (c, &q) in q.iter().enumerate() {
            let e = &mut sums[c][row];
            if c == 0 {
                for i in 0..8 {
                    e[i] += w[i];
                }
            } else {
                for i in 0..8 {
                    e[i] += w[i] * q;
                }
            }
        }
    }
}

/// [`RowLanes`] in AVX registers, written out: left to the compiler, the lanes known to be
/// `f32::MAX` turned the row into a chain of shuffles and blends.
#[cfg(target_arch = "x86_64")]
struct Avx2Rows;

#[cfg(target_arch = "x86_64")]
impl RowLanes for Avx2Rows {
    #[inline(always)]
    fn squares_x(axis: &[f32; 8], px: f32) -> [f32; 8] {
        use std::arch::x86_64::*;
        let mut out = [0.0f32; 8];
        // SAFETY: only inlined into `averaged_sums_avx2` (AVX2 checked by its caller); the
        // loads and stores are of eight f32 arrays.
        unsafe {
            let e = _mm256_sub_ps(_mm256_loadu_ps(axis.as_ptr()), _mm256_set1_ps(px));
            let sq = _mm256_mul_ps(e, e);
            let v = _mm256_blend_ps::<0b1110_0000>(sq, _mm256_set1_ps(f32::MAX));
            _mm256_storeu_ps(out.as_mut_ptr(), v);
        }
        out
    }

    #[inline(always)]
    fn add_row(
        sums: &mut RowSums,
        row: usize,
        sqx: &[f32; 8],
        syz: [f32; 2],
        inv_k2: f32,
        q: [f32; 5],
    ) {
        use std::arch::x86_64::*;
        // SAFETY: as in `squares_x`; every pointer is to one `[f32; 8]` of `sums` or `sqx`.
        unsafe {
            let d = _mm256_add_ps(
                _mm256_add_ps(_mm256_loadu_ps(sqx.as_ptr()), _mm256_set1_ps(syz[0])),
                _mm256_set1_ps(syz[1]),
            );
            let s = _mm256_sub_ps(
                _mm256_set1_ps(1.0),
                _mm256_mul_ps(d, _mm256_set1_ps(inv_k2)),
            );
            let s3 = _mm256_mul_ps(_mm256_mul_ps(s, s), s);
            // `s > 0` false (or unordered): +0, as the scalar select.
            let w = _mm256_and_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(s, _mm256_setzero_ps()), s3);
            let e = sums[0][row].as_mut_ptr();
            _mm256_storeu_ps(e, _mm256_add_ps(_mm256_loadu_ps(e), w));
            for c in 1..5 {
                let e = sums[c][row].as_mut_ptr();
                let wq = _mm256_mul_ps(w, _mm256_set1_ps(q[c]));
                _mm256_storeu_ps(e, _mm256_add_ps(_mm256_loadu_ps(e), wq));
            }
        }
    }
}

#[inline(always)]
fn averaged_sums_any<L: RowLanes>(
    tile: &AveragedTile,
    bins: &Cells,
    t: I64Vec3,
    k: i64,
    sums: &mut RowSums,
) {
    let inv_k2 = 1.0 / (tile.kernel * tile.kernel);
    // d² = (x² + y²) + z² is at least z² in f32 too (rounding is monotonic), so planes whose
    // lower bound is past the kernel hold no weight.
    let outside = |d2: f32| 1.0 - d2 * inv_k2 <= 0.0;
    let width = 2 * k + 1;
    let masked = !tile.masks.is_empty();
    let reach = Vec3::splat(tile.kernel);
    for dz in -k..=k {
        for dy in -k..=k {
            for dx in -k..=k {
                let range = bins.range(t + I64Vec3::new(dx, dy, dz));
                // This tile is at offset -d from the bin.
                let (sx, sy, sz) = (k - dx, width + k - dy, 2 * width + k - dz);
                for j in range {
                    if masked {
                        let m = tile.masks[j];
                        if (m >> sx) & (m >> sy) & (m >> sz) & 1 == 0 {
                            continue;
                        }
                    }
                    let (p, r) = tile.sorted[j];
                    // The planes and rows of this tile within reach: floor(lo)..=floor(hi)
                    // clamped to 0..=4 (a voxel outside lies at least R + h/2 away along an
                    // axis, far beyond any rounding of these bounds).
                    let a = (p - tile.lo_corner - reach) * tile.inv_h;
                    let c = (p - tile.lo_corner + reach) * tile.inv_h;
                    if a.max_element() >= 5.0 || c.min_element() < 0.0 {
                        continue;
                    }
                    let a = a.max(Vec3::ZERO).as_ivec3().max(tile.live_lo);
                    let c = c.as_ivec3().min(tile.live_hi);
                    if a.cmpgt(c).any() {
                        continue;
                    }
                    // Squared offsets per axis, summed in length_squared's order, x + y + z.
                    let sq = |d: usize, i: usize| {
                        let e = tile.axes[d][i] - p[d];
                        e * e
                    };
                    let sqx = L::squares_x(&tile.axis_x, p.x);
                    let q = [1.0, p.x, p.y, p.z, r];
                    for z in a.z as usize..=c.z as usize {
                        let sz = sq(2, z);
                        if outside(sz) {
                            continue;
                        }
                        for y in a.y as usize..=c.y as usize {
                            let row = z * 5 + y;
                            // A row past the kernel gets weights +0, which leave its sums as
                            // they are: adding them costs less than the mispredicted test of
                            // `outside(sy + sz)` (a third of the rows, varying by sphere).
                            let sy = sq(1, y);
                            if tile.rows[row] == 0 {
                                continue;
                            }
                            L::add_row(sums, row, &sqx, [sy, sz], inv_k2, q);
                        }
                    }
                }
            }
        }
    }
}

/// The voxels of a tile whose every voxel within `depth ≤ 5` voxels (a cube) is occupied,
/// from the occupied voxels of the tile and its 26 neighbours (by neighbour slot; a missing
/// tile is empty): bit `voxel_index(x, y, z)`.
fn interior_voxels(occupied: &[u128; 27], depth: usize) -> u128 {
    let d = depth as i64;
    // Per row (y, z) of the 15 voxels across the three tiles in x, the window test along x:
    // bit x set if voxels x − d..=x + d of the tile's range are all occupied.
    let span = 5 + 2 * d;
    let mut along_x = [0u8; 15 * 15];
    for zz in -d..5 + d {
        for yy in -d..5 + d {
            let (ty, tz) = (yy.div_euclid(5), zz.div_euclid(5));
            let (ly, lz) = (yy - 5 * ty, zz - 5 * tz);
            let mut row = 0u32;
            for tx in -1..=1 {
                let m = occupied[crate::tree::neighbor_slot(I64Vec3::new(tx, ty, tz))];
                let bits = (m >> (5 * (lz * 5 + ly))) as u32 & 0x1f;
                row |= bits << (5 * (tx + 1));
            }
            let mut w = 0x1fu32;
            for j in -d..=d {
                w &= row >> (5 + j);
            }
            along_x[((zz + d) * span + yy + d) as usize] = w as u8 & 0x1f;
        }
    }
    let mut out = 0u128;
    for z in 0..5 {
        for y in 0..5 {
            let mut w = 0x1fu8;
            for zz in z..=z + 2 * d {
                for yy in y..=y + 2 * d {
                    w &= along_x[(zz * span + yy) as usize];
                }
            }
            out |= (w as u128) << (5 * (z * 5 + y));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The interior shortcut replaces exactly the voxels whose every voxel within the kernel's
    /// reach and one more holds a particle (brute force here), by minus the particle radius,
    /// close to and of the sign of their full value, and leaves every other voxel bit for bit.
    #[test]
    fn interior_shortcut_replaces_exactly_the_surrounded_voxels() {
        use crate::tree::TreeSpec;
        use std::collections::HashSet;
        let h = 0.05f64;
        let spec = TreeSpec::new(DVec3::ZERO, h, 1).unwrap();
        let roots: Vec<I64Vec3> = (0..64)
            .map(|i| I64Vec3::new(i % 4, i / 4 % 4, i / 16))
            .collect();
        let tree = TileTree::new(spec, &roots).unwrap();
        // Two jittered particles per axis per voxel in a box with a one-voxel gap at x = 0.5
        // (a cut the shortcut must see around) and a pocket missing one voxel's particles.
        let mut x = 7u64;
        let mut rnd = || {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (x >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        };
        let s = 0.5 * h as f32;
        let mut pts = Vec::new();
        for k in 0..40 {
            for j in 0..40 {
                for i in 0..40 {
                    let q = Vec3::new(i as f32, j as f32, k as f32);
                    let p = (q + Vec3::splat(0.5) + 0.9 * Vec3::new(rnd(), rnd(), rnd())) * s;
                    let inside = p.cmpgt(Vec3::splat(0.1)).all() && p.cmplt(Vec3::splat(0.9)).all();
                    let cut = (p.x - 0.525).abs() < 0.025;
                    let pocket = (p / h as f32).floor() == Vec3::new(6.0, 12.0, 13.0);
                    if inside && !cut && !pocket {
                        pts.push(p);
                    }
                }
            }
        }
        let r = 0.5 * h as f32;
        let rad = vec![r; pts.len()];
        let kernel = 2.0 * h as f32;
        let full =
            union_of_spheres(&tree, 0, &pts, None, &rad, 0.0, 8, kernel, false, None).unwrap();
        let skipped =
            union_of_spheres(&tree, 0, &pts, None, &rad, 0.0, 8, kernel, true, None).unwrap();
        let occupied: HashSet<I64Vec3> = pts
            .iter()
            .filter_map(|p| spec.voxel_coord(0, p.as_dvec3()))
            .collect();
        let depth = 3;
        let topo = tree.topology();
        let mut replaced = 0;
        for (id, (a, b)) in topo.level_tiles(0).zip(full.iter().zip(&skipped)) {
            let o = topo.tile_origin_voxel(id).unwrap();
            for v in 0..TILE_VOXELS {
                let c = o + voxel_local(v);
                let surrounded = (-depth..=depth).all(|dz| {
                    (-depth..=depth).all(|dy| {
                        (-depth..=depth)
                            .all(|dx| occupied.contains(&(c + I64Vec3::new(dx, dy, dz))))
                    })
                });
                if surrounded {
                    assert_eq!(b[v], -r, "voxel {c}");
                    assert!(
                        a[v] < 0.0 && (a[v] - b[v]).abs() < 0.1 * h as f32,
                        "{}",
                        a[v]
                    );
                    replaced += 1;
                } else {
                    assert_eq!(a[v].to_bits(), b[v].to_bits(), "voxel {c}");
                }
            }
        }
        assert!(replaced > 200, "{replaced}");
    }

    /// The averaged spheres equal, bit for bit, the plain sums over every particle in bin order
    /// (tile (z, y, x), then index) of the weights inside the kernel: the row-wise lanes, the
    /// masks and the tile and row bounds only skip what adds nothing.
    #[test]
    fn averaged_spheres_equal_the_plain_sums_in_bin_order() {
        use crate::tree::TreeSpec;
        let h = 0.05f64;
        let spec = TreeSpec::new(DVec3::ZERO, h, 1).unwrap();
        let roots: Vec<I64Vec3> = (0..27)
            .map(|i| I64Vec3::new(i % 3, i / 3 % 3, i / 9))
            .collect();
        let tree = TileTree::new(spec, &roots).unwrap();
        let mut x = 99u64;
        let mut rnd = || {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (x >> 40) as f32 / (1u64 << 24) as f32
        };
        // A jittered ball and some spray, across tile faces, with radii that vary.
        let mut pts = Vec::new();
        let mut rad = Vec::new();
        while pts.len() < 6000 {
            let p = Vec3::new(rnd(), rnd(), rnd()) * 0.75;
            if (p - Vec3::splat(0.4)).length() < 0.25 || rnd() < 0.05 {
                pts.push(p);
                rad.push((0.3 + 0.4 * rnd()) * h as f32);
            }
        }
        let kernel = 2.0 * h as f32;
        let got =
            union_of_spheres(&tree, 0, &pts, None, &rad, 0.0, 8, kernel, false, None).unwrap();
        let key = |p: Vec3| floor_div3(spec.voxel_coord(0, p.as_dvec3()).unwrap(), 5);
        let mut order: Vec<usize> = (0..pts.len()).collect();
        order.sort_by_key(|&i| {
            let t = key(pts[i]);
            (t.z, t.y, t.x, i)
        });
        let inv_k2 = 1.0 / (kernel * kernel);
        let band = 3.0 * h as f32;
        let topo = tree.topology();
        let mut averaged = 0;
        for (id, blk) in topo.level_tiles(0).zip(&got) {
            let o = topo.tile_origin_voxel(id).unwrap();
            for (v, value) in blk.iter().enumerate() {
                let c = spec.voxel_centre(0, o + voxel_local(v)).as_vec3();
                let mut e = [0.0f32; 5];
                for &i in &order {
                    let (p, r) = (pts[i], rad[i]);
                    let d = c - p;
                    let s = 1.0 - (d.x * d.x + d.y * d.y + d.z * d.z) * inv_k2;
                    if s > 0.0 {
                        let w = s * s * s;
                        e[0] += w;
                        e[1] += w * p.x;
                        e[2] += w * p.y;
                        e[3] += w * p.z;
                        e[4] += w * r;
                    }
                }
                let want = if e[0] > 0.0 {
                    averaged += 1;
                    let mean = Vec3::new(e[1], e[2], e[3]) / e[0];
                    ((c - mean).length() - e[4] / e[0]).min(band)
                } else {
                    band
                };
                assert_eq!(
                    value.to_bits(),
                    want.to_bits(),
                    "voxel {}",
                    o + voxel_local(v)
                );
            }
        }
        assert!(averaged > 1000, "{averaged}");
    }

    /// The AVX2 row lanes give the scalar lanes' sums bit for bit, with weights inside and
    /// outside the kernel, negative coordinates and sums that cancel to zero.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx2_rows_equal_the_scalar_rows() {
        if !std::is_x86_feature_detected!("avx2") {
            return;
        }
        let mut x = 31u64;
        let mut rnd = || {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (x >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        };
        let mut a: RowSums = [[[0.0; 8]; 25]; 5];
        let mut b = a;
        let inv_k2 = 1.0 / (0.04f32 * 0.04);
        let mut lanes = 0;
        for n in 0..20000 {
            let axis: [f32; 8] = std::array::from_fn(|i| 0.02 * i as f32 + 0.3 * rnd());
            let px = 0.05 * rnd();
            let (sx, vx) = (
                ScalarRows::squares_x(&axis, px),
                Avx2Rows::squares_x(&axis, px),
            );
            assert_eq!(sx.map(f32::to_bits), vx.map(f32::to_bits));
            let syz = [0.001 * (rnd() + 0.5), 0.001 * (rnd() + 0.5)];
            let q = [1.0, rnd(), -rnd(), rnd(), 0.01 * (rnd() + 0.5)];
            let row = n % 25;
            ScalarRows::add_row(&mut a, row, &sx, syz, inv_k2, q);
            Avx2Rows::add_row(&mut b, row, &vx, syz, inv_k2, q);
            lanes += sx
                .iter()
                .filter(|&&d| (d + syz[0] + syz[1]) * inv_k2 < 1.0)
                .count();
        }
        for (ca, cb) in a.iter().zip(&b) {
            for (ra, rb) in ca.iter().zip(cb) {
                assert_eq!(ra.map(f32::to_bits), rb.map(f32::to_bits));
            }
        }
        assert!(lanes > 10000, "{lanes}");
    }

    /// A level's voxel from the finest addressable one is the tree's own `voxel_coord` at every
    /// level, on both sides of the origin and at voxel faces.
    #[test]
    fn level_coords_from_the_finest_equal_voxel_coord() {
        use crate::tree::TreeSpec;
        let spec = TreeSpec::new(DVec3::new(-0.3, 0.1, 0.0), 0.5, 4).unwrap();
        let mut x = 5u64;
        let mut rnd = || {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (x >> 40) as f32 / (1u64 << 24) as f32 * 8.0 - 4.0
        };
        let mut pts: Vec<Vec3> = (0..3000).map(|_| Vec3::new(rnd(), rnd(), rnd())).collect();
        // Points on voxel faces of levels 0 and 3.
        pts.extend((0..40).map(|i| Vec3::splat(-0.3 + 0.5 * (i as f32 - 20.0))));
        pts.extend((0..40).map(|i| Vec3::new(0.004 * i as f32 - 0.3, 0.1, 0.0)));
        pts.push(Vec3::splat(f32::INFINITY));
        let fine = finest_coords(&spec, &pts);
        for l in 0..4 {
            for (p, &f) in pts.iter().zip(&fine) {
                assert_eq!(
                    level_coord(f, l),
                    spec.voxel_coord(l, p.as_dvec3()),
                    "{p} {l}"
                );
            }
        }
        assert!(fine.last().unwrap().is_none());
    }

    /// The counting sort groups exactly as the comparison sort of `(cell, index)` pairs, over
    /// several chunks, with cells left empty and particles outside every cell.
    #[test]
    fn counting_sort_groups_as_the_comparison_sort() {
        let n = 3 * CELL_CHUNK + 17;
        let mut x = 12345u64;
        let keys: Vec<Option<I64Vec3>> = (0..n)
            .map(|_| {
                x = x
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let r = (x >> 33) as i64;
                (r % 11 != 0).then(|| I64Vec3::new(r % 7 - 3, (r / 7) % 5 - 9, (r / 35) % 4 + 2))
            })
            .collect();
        let dense = Cells::new(&keys);
        assert!(matches!(dense.kind, CellIndex::Dense { .. }));
        let sorted = Cells::sorted(&keys);
        assert_eq!(dense.order, sorted.order);
        let groups = dense.groups();
        assert_eq!(groups, sorted.groups());
        assert!(groups.len() > 100);
        for g in &groups {
            let k = keys[dense.order[g.start] as usize].unwrap();
            assert_eq!(dense.range(k), *g);
            assert_eq!(sorted.range(k), *g);
            assert!(dense.order[g.clone()].windows(2).all(|w| w[0] < w[1]));
            assert!(dense.order[g.clone()]
                .iter()
                .all(|&i| keys[i as usize] == Some(k)));
        }
        let outside = I64Vec3::new(100, 0, 0);
        assert_eq!(dense.range(outside), 0..0);
        assert_eq!(sorted.range(outside), 0..0);
        // A box far larger than the particle count falls back to the comparison sort.
        let sparse = vec![Some(I64Vec3::ZERO), Some(I64Vec3::splat(1 << 20)), None];
        let c = Cells::new(&sparse);
        assert!(matches!(c.kind, CellIndex::Sorted(_)));
        assert_eq!(c.order, vec![0, 1]);
    }
}
