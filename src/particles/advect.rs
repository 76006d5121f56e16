//! Advection through the grid interpolant with CFL substeps, and projection out of colliders.

use super::sample::{FaceField, TileCache};
use super::storage::{split_lengths, Particles};
use super::transfer::max_face_speed;
use super::ParticleError;
use crate::math::{central_differences, floor_div3, DVec3, I64Vec3, TILE};
use crate::tree::face::FaceChannel;
use crate::tree::{TileId, Topology, NONE};
use rayon::prelude::*;

/// Time integration of `dx/dt = u(x)` within one substep.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scheme {
    /// Explicit midpoint (second order, two samples).
    Rk2,
    /// Ralston's third-order method (three samples).
    Rk3,
}

/// Parameters of [`advect`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdvectOptions {
    /// Substeps are chosen so that no particle moves more than `cfl` finest voxels per
    /// substep (default 1, the seed's setting): at the maximum grid speed, or, for the
    /// particles of a cached tile, at a bound of the speed within the tile's reach over the
    /// step where that is lower.
    pub cfl: f64,
    /// Upper bound on the substeps of one call (the time step is then covered with larger
    /// substeps, and [`AdvectStats::capped`] says so).
    pub max_substeps: u32,
    pub scheme: Scheme,
    /// Particles end at least this many finest voxels outside every collider.
    pub collider_margin: f64,
    /// A bound on how fast every collider's SDF changes per unit length (1 for exact
    /// distances). With it, a particle whose last tested distance exceeds this bound times
    /// its path since is known to be outside and skips the test, which would find it outside
    /// (the same positions, fewer SDF evaluations). `None`: every substep tests.
    pub sdf_lipschitz: Option<f64>,
}

impl Default for AdvectOptions {
    fn default() -> Self {
        Self {
            cfl: 1.0,
            max_substeps: 256,
            scheme: Scheme::Rk2,
            collider_margin: 1e-3,
            sdf_lipschitz: None,
        }
    }
}

/// What an advection did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct AdvectStats {
    /// Substeps at the maximum grid speed: the most any particle took.
    pub substeps: u32,
    /// Substeps summed over the particles (at most `substeps` times their number; fewer
    /// where tiles took their own, see [`AdvectOptions::cfl`]).
    pub particle_substeps: u64,
    /// The maximum grid speed the substeps were chosen from.
    pub max_speed: f64,
    /// Whether `max_substeps` limited the substep count.
    pub capped: bool,
    /// Particle positions projected out of a collider (summed over substeps).
    pub projected: usize,
}

/// A collider given as a signed distance function (negative inside the solid).
pub type Sdf<'a> = &'a (dyn Fn(DVec3) -> f64 + Sync);

/// Particles advected in lockstep (see the loop).
const LANES: usize = 4;
/// Tiles with fewer particles sample without a cache (filling it costs about as much as
/// sampling a few dozen particles through the tree).
const CACHE_MIN_PARTICLES: usize = 32;
/// Most voxels cached around a tile ([`TileCache::fill`]'s limit): a particle may travel a
/// few voxels over the substeps and still sample from the cache. The radius is the one the
/// fastest particle needs (at least 1), at most this.
const CACHE_RADIUS: i64 = 4;

/// Moves the particles through the velocity field `velocity` (the interpolant of
/// [`FaceField`]) for time `dt`, in substeps at the CFL number of `opts` measured on the
/// maximum grid speed ([`max_face_speed`]) and the finest voxel size of the tree, or, tile by
/// tile, on a bound of the speed within the tile's reach (below). After every
/// substep a particle inside a collider (`sdf < 0` for any of `colliders`) is projected out
/// along the finite-difference gradient of the SDF (with [`AdvectOptions::sdf_lipschitz`],
/// only particles that may have reached a collider are tested). The particles must be blocked for `topo`;
/// afterwards they are not (re-block them).
pub fn advect(
    particles: &mut Particles,
    topo: &Topology,
    velocity: &FaceChannel,
    dt: f64,
    colliders: &[Sdf<'_>],
    opts: &AdvectOptions,
) -> Result<AdvectStats, ParticleError> {
    let bad = |name: &'static str, why: String| ParticleError::BadParameter { name, why };
    if !(dt.is_finite() && dt >= 0.0) {
        return Err(bad("dt", format!("must be finite and ≥ 0, got {dt}")));
    }
    if !(opts.cfl.is_finite() && opts.cfl > 0.0) {
        return Err(bad("cfl", format!("must be > 0, got {}", opts.cfl)));
    }
    if opts.max_substeps == 0 {
        return Err(bad("max_substeps", "must be at least 1".into()));
    }
    if let Some(l) = opts.sdf_lipschitz {
        if !(l.is_finite() && l > 0.0) {
            return Err(bad("sdf_lipschitz", format!("must be > 0, got {l}")));
        }
    }
    if !(opts.collider_margin.is_finite() && opts.collider_margin >= 0.0) {
        return Err(bad(
            "collider_margin",
            format!("must be ≥ 0, got {}", opts.collider_margin),
        ));
    }
    particles.blocking_for(topo)?;
    let field = FaceField::new(topo, velocity)?;
    let max_speed = max_face_speed(topo, velocity)?;
    let finest = (0..topo.num_levels())
        .rev()
        .find(|&l| topo.tiles_at(l) > 0)
        .unwrap_or(0);
    let h = topo.voxel_size(finest);
    let wanted = (dt * max_speed / (opts.cfl * h)).ceil().max(1.0);
    let capped = wanted > opts.max_substeps as f64;
    let substeps = if capped {
        opts.max_substeps
    } else {
        wanted as u32
    };
    let ds = dt / substeps as f64;
    let margin = opts.collider_margin * h;
    let scheme = opts.scheme;
    // A particle moves at most `dt · max_speed` (the samples are trilinear blends of faces no
    // faster than that), `wanted` finest voxels at CFL 1: the cache box reaches as far, past
    // the voxel the stencils need, where that is at most CACHE_RADIUS.
    let radius = ((dt * max_speed / h).ceil() + 1.0).clamp(1.0, CACHE_RADIUS as f64) as i64;
    // The skip of the collider test: the distance may drop by at most `lipschitz` per unit of
    // path (measured as the L1 length, at least the Euclidean one); a tested distance counts
    // `slack` less, far above its rounding.
    let lipschitz = if colliders.is_empty() {
        None
    } else {
        opts.sdf_lipschitz
    };
    let slack = 1e-6 * h;
    // Tile by tile (the particles are blocked): a tile with enough particles samples from a
    // dense copy of the faces around it, the others and the points that leave it ask the
    // sampler; both give the same bits.
    let b = particles.blocking_for(topo)?;
    let tiles: Vec<(TileId, usize)> = (0..topo.num_levels())
        .flat_map(|l| topo.level_tiles(l))
        .map(|id| (id, b.tile(id).len()))
        .collect();
    let slices = split_lengths(particles.positions_mut(), tiles.iter().map(|t| t.1));
    let maxima = FaceMaxima::new(topo, velocity);
    let (projected, particle_substeps) = slices
        .into_par_iter()
        .zip(tiles.par_iter())
        .map_init(
            || (field.sampler(), TileCache::new()),
            |(s, cache), (chunk, &(id, len))| {
                let cached = len >= CACHE_MIN_PARTICLES;
                if cached {
                    cache.fill([Some(&mut *s), None, None], id, radius);
                }
                // The tile's own substeps. Where every point of the box less its outer
                // layer (`radius - 1` voxels past the tile) samples the box, a particle there
                // moves no faster than the box's bound (every sample is a convex blend of
                // faces). If that bound times `dt` is within the layer, no particle of the
                // tile can leave it before the step ends (it would have to move faster first),
                // and at that speed `cfl` voxels per substep take fewer substeps where the flow
                // is slow. (A collider projection may move a particle past the reach; it keeps
                // the tile's substeps.)
                // At a jump the box's values are not all a sample may read; the bound is then
                // taken over the blocks that hold those values ([`jump_bound`]).
                let (substeps, ds) = match cached
                    .then(|| {
                        cache
                            .speed_bound()
                            .unwrap_or_else(|| jump_bound(topo, &maxima, id, radius))
                    })
                    .filter(|&b| {
                        b.is_finite() && dt * b <= (radius - 1) as f64 * cache.voxel_size()
                    }) {
                    Some(bound) => {
                        let wanted = (dt * bound / (opts.cfl * h)).ceil().max(1.0);
                        if wanted < substeps as f64 {
                            (wanted as u32, dt / wanted)
                        } else {
                            (substeps, ds)
                        }
                    }
                    None => (substeps, ds),
                };
                let mut sample = |x: DVec3| {
                    if cached {
                        if let Some(u) = cache.sample_first(x) {
                            return u;
                        }
                    }
                    s.sample(x)
                };
                // The collider test at `x` with the lower bound of the distance there
                // (`clear`, the last tested distance less the path since): skipped where that
                // bound is positive.
                let test = |x: DVec3, clear: &mut f64| -> Option<DVec3> {
                    if *clear > 0.0 {
                        return None;
                    }
                    match collider_test(x, colliders, margin, h) {
                        Ok(phi) => {
                            *clear = match lipschitz {
                                Some(_) => phi - slack,
                                None => f64::NEG_INFINITY,
                            };
                            None
                        }
                        Err(y) => {
                            *clear = f64::NEG_INFINITY;
                            Some(y)
                        }
                    }
                };
                let moved = |clear: &mut f64, d: DVec3| {
                    if let Some(l) = lipschitz {
                        *clear -= l * (d.x.abs() + d.y.abs() + d.z.abs());
                    }
                };
                let mut projected = 0;
                // LANES particles in lockstep, stage by stage: each particle's arithmetic is
                // its own (the same bits as one at a time), but the independent samples of
                // several particles overlap in the pipeline, where one particle's substeps are
                // a single chain of dependent samples.
                for group in chunk.chunks_mut(LANES) {
                    let n = group.len();
                    let mut x = [DVec3::ZERO; LANES];
                    let mut live = [false; LANES];
                    for k in 0..n {
                        x[k] = group[k].as_dvec3();
                        live[k] = x[k].is_finite();
                    }
                    let mut clear = [f64::NEG_INFINITY; LANES];
                    for _ in 0..substeps {
                        let x0 = x;
                        match scheme {
                            Scheme::Rk2 => {
                                let mut k1 = [DVec3::ZERO; LANES];
                                for k in (0..n).filter(|&k| live[k]) {
                                    k1[k] = sample(x[k]);
                                }
                                for k in (0..n).filter(|&k| live[k]) {
                                    x[k] += sample(x[k] + 0.5 * ds * k1[k]) * ds;
                                }
                            }
                            Scheme::Rk3 => {
                                let (mut k1, mut k2) = ([DVec3::ZERO; LANES], [DVec3::ZERO; LANES]);
                                for k in (0..n).filter(|&k| live[k]) {
                                    k1[k] = sample(x[k]);
                                }
                                for k in (0..n).filter(|&k| live[k]) {
                                    k2[k] = sample(x[k] + 0.5 * ds * k1[k]);
                                }
                                for k in (0..n).filter(|&k| live[k]) {
                                    let k3 = sample(x[k] + 0.75 * ds * k2[k]);
                                    x[k] += (2.0 * k1[k] + 3.0 * k2[k] + 4.0 * k3) * (ds / 9.0);
                                }
                            }
                        }
                        for k in (0..n).filter(|&k| live[k]) {
                            moved(&mut clear[k], x[k] - x0[k]);
                            if let Some(y) = test(x[k], &mut clear[k]) {
                                x[k] = y;
                                projected += 1;
                            }
                        }
                    }
                    for k in (0..n).filter(|&k| live[k]) {
                        let p = &mut group[k];
                        *p = x[k].as_vec3();
                        // Rounding to f32 may step back in by a few ulps: push once more.
                        moved(&mut clear[k], p.as_dvec3() - x[k]);
                        if let Some(y) = test(p.as_dvec3(), &mut clear[k]) {
                            *p = y.as_vec3();
                        }
                    }
                }
                (projected, substeps as u64 * chunk.len() as u64)
            },
        )
        .reduce(|| (0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
    Ok(AdvectStats {
        substeps,
        particle_substeps,
        max_speed,
        capped,
        projected,
    })
}

/// Per level and tile, a bound on the speed of every sample of `velocity`'s interpolant
/// within `radius - 1` voxels (at the tile's level) of the tile, `radius` ≥ 1: the per-axis
/// maxima over the 27 same-level neighbours with every finer block under them and over every
/// coarser tile near (the sampler's reach at a resolution jump), combined as
/// [`max_face_speed`] combines them. A point that moves with the interpolant and ends a step
/// of `dt` in the tile, where `dt` times the bound is at most `radius - 1` voxels, started
/// within `dt` times the bound of where it ends (it cannot have crossed the region any
/// faster).
pub fn tile_speed_bounds(topo: &Topology, velocity: &FaceChannel, radius: i64) -> Vec<Vec<f64>> {
    let maxima = FaceMaxima::new(topo, velocity);
    (0..topo.num_levels())
        .map(|l| {
            (0..topo.tiles_at(l) as u32)
                .into_par_iter()
                .map(|i| jump_bound(topo, &maxima, TileId::new(l, i), radius.max(1)))
                .collect()
        })
        .collect()
}

/// Per level and tile, the largest |face value| per axis over the tile's block (`own`), and
/// over the block and every block under it at the finer levels (`subtree`).
struct FaceMaxima {
    own: Vec<Vec<[f32; 3]>>,
    subtree: Vec<Vec<[f32; 3]>>,
}

fn max3(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0].max(b[0]), a[1].max(b[1]), a[2].max(b[2])]
}

impl FaceMaxima {
    fn new(topo: &Topology, faces: &FaceChannel) -> Self {
        let own: Vec<Vec<[f32; 3]>> = (0..topo.num_levels())
            .map(|l| {
                faces
                    .level(l)
                    .par_iter()
                    .map(|b| {
                        std::array::from_fn(|a| {
                            b[a * 150..(a + 1) * 150]
                                .iter()
                                .fold(0.0f32, |m, &v| m.max(v.abs()))
                        })
                    })
                    .collect()
            })
            .collect();
        let mut subtree = own.clone();
        // Deepest first: a tile's coordinate is its parent voxel's.
        for l in (1..topo.num_levels()).rev() {
            let (coarse, fine) = subtree.split_at_mut(l as usize);
            for (i, &c) in topo.tile_coords(l).iter().enumerate() {
                if let Some(p) = topo.find_tile(l - 1, floor_div3(c, TILE)) {
                    let m = &mut coarse[l as usize - 1][p.index as usize];
                    *m = max3(*m, fine[0][i]);
                }
            }
        }
        Self { own, subtree }
    }
}

/// A bound on the speed of every sample within `radius - 1` voxels of tile `id` (at its
/// level), for a tile whose box holds a resolution jump. Such a sample blends, with convex
/// weights, faces of the tile's 27 same-level neighbours or of finer tiles under them (their
/// subtree maxima), or coarser faces near the point, directly or through the values the
/// sampler interpolates for missing tiles from at most 3×3×3 coarser faces: every coarser
/// tile within three of its voxels of the region is taken. The form is `max_face_speed`'s.
fn jump_bound(topo: &Topology, maxima: &FaceMaxima, id: TileId, radius: i64) -> f64 {
    let (l, t) = (id.level, id.index as usize);
    let level = &topo.levels[l as usize];
    let mut m = maxima.subtree[l as usize][t];
    for &n in &level.neighbors[t] {
        if n != NONE {
            m = max3(m, maxima.subtree[l as usize][n as usize]);
        }
    }
    let spec = topo.spec();
    let hl = spec.voxel_size(l);
    let lo = spec.origin + (level.coords[t] * TILE).as_dvec3() * hl;
    let hi = lo + DVec3::splat(TILE as f64 * hl);
    for c in 0..l {
        let hc = spec.voxel_size(c);
        let e = (radius - 1) as f64 * hl + 3.0 * hc;
        let side = TILE as f64 * hc;
        let a = ((lo - DVec3::splat(e) - spec.origin) / side)
            .floor()
            .as_i64vec3();
        let b = ((hi + DVec3::splat(e) - spec.origin) / side)
            .floor()
            .as_i64vec3();
        for z in a.z..=b.z {
            for y in a.y..=b.y {
                for x in a.x..=b.x {
                    if let Some(p) = topo.find_tile(c, I64Vec3::new(x, y, z)) {
                        m = max3(m, maxima.own[c as usize][p.index as usize]);
                    }
                }
            }
        }
    }
    DVec3::new(m[0] as f64, m[1] as f64, m[2] as f64).length()
}

fn union(colliders: &[Sdf<'_>], x: DVec3) -> f64 {
    colliders.iter().map(|c| c(x)).fold(f64::INFINITY, f64::min)
}

/// Moves `x` out of the union of the colliders along the SDF gradient (central differences
/// at a tenth of the finest voxel), reflected: to as far outside as it was inside, and at least
/// `margin` outside: `Err(y)`, the point moved out; `Ok(phi)` if `x` is outside, with the
/// union's distance there (∞ without colliders, NaN for a NaN distance).
fn collider_test(x: DVec3, colliders: &[Sdf<'_>], margin: f64, h: f64) -> Result<f64, DVec3> {
    if colliders.is_empty() {
        return Ok(f64::INFINITY);
    }
    let mut phi = union(colliders, x);
    if phi.is_nan() || phi >= 0.0 {
        return Ok(phi);
    }
    let e = 0.1 * h;
    // Reflected, not projected onto the surface: a particle that went in by `-phi` ends as far
    // outside. Projection maps the slab the particles entered onto one sheet at the margin,
    // where the grid's normal velocity vanishes, so they never leave it: after the wave hit the
    // far wall, the main dam break held 14,761 of its 22,067 particles within 0.05 voxels of
    // that wall and lost 47% of its level set's volume (docs/liquid-step.md, "Walls").
    // At most a finest voxel out: a deeper start (a particle seeded or left inside) is no
    // crossing to mirror.
    let goal = margin.max((-phi).min(h));
    let mut y = x;
    // Curved or non-Euclidean SDFs may need a few steps.
    for _ in 0..8 {
        let g = central_differences(|p| union(colliders, p), y, e) / (2.0 * e);
        let len = g.length();
        if len.is_nan() || len <= 1e-12 {
            break;
        }
        y += g / len * ((goal - phi).max(0.0) / len.max(0.5));
        phi = union(colliders, y);
        if phi >= goal - margin * 0.5 {
            break;
        }
    }
    Err(y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tree::{TileTree, TreeSpec};

    /// The bound at jumps holds for every sample within the reach it is used for: a sharp
    /// jet in the finest level (which the coarser blocks only see as a mean) and a smooth flow
    /// elsewhere, sampled on a lattice through each tile's reach, at every radius.
    #[test]
    fn jump_bound_exceeds_every_sample_in_reach() {
        let c = DVec3::splat(2.5);
        let spec = TreeSpec::new(DVec3::ZERO, 1.0, 3).unwrap();
        let tree = TileTree::build(spec, &[I64Vec3::ZERO], |v| {
            (v.level == 0 && (v.centre - c).length() < 1.2)
                || (v.level == 1 && (v.centre - DVec3::new(2.5, 2.5, 2.1)).length() < 0.3)
        })
        .unwrap();
        let topo = tree.topology();
        let jet = DVec3::new(2.52, 2.47, 2.1);
        let mut u = FaceChannel::new("u", topo, 0.0);
        u.fill(topo, |a, x| {
            let spike = 20.0 * (-(x - jet).length_squared() / 0.002).exp();
            let smooth = [x.y - 2.5, 0.5 * (x.z - 2.0), 0.3][a];
            (smooth + if a == 0 { spike } else { 0.0 }) as f32
        });
        u.restrict(topo);
        let maxima = FaceMaxima::new(topo, &u);
        let field = FaceField::new(topo, &u).unwrap();
        let mut s = field.sampler();
        let mut checked = 0;
        let mut tight = 0.0f64;
        for l in 1..topo.num_levels() {
            for id in topo.level_tiles(l) {
                let level = &topo.levels[l as usize];
                let h = spec.voxel_size(l);
                let lo = spec.origin + (level.coords[id.index as usize] * TILE).as_dvec3() * h;
                for radius in 1..=CACHE_RADIUS {
                    let b = jump_bound(topo, &maxima, id, radius);
                    let e = (radius - 1) as f64 * h;
                    let n = 12;
                    for k in 0..n * n * n {
                        let f =
                            DVec3::new((k % n) as f64, (k / n % n) as f64, (k / (n * n)) as f64)
                                / (n - 1) as f64;
                        let x = lo - DVec3::splat(e) + f * (5.0 * h + 2.0 * e);
                        let v = s.sample(x).length();
                        assert!(
                            v <= b * (1.0 + 1e-6),
                            "level {l} tile {id:?} r {radius}: |u({x})| = {v} > {b}"
                        );
                        tight = tight.max(v / b);
                        checked += 1;
                    }
                }
            }
        }
        assert!(checked > 10_000, "{checked}");
        // The jet's tiles must be bounded by the jet, not by a mean of it.
        assert!(tight > 0.5, "{tight}");
    }
}
