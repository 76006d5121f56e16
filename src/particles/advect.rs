//! Advection through the grid interpolant with CFL substeps, and projection out of colliders.

use super::sample::{FaceField, TileCache, CACHE_FIELDS};
use super::storage::{split_lengths, Particles};
use super::transfer::max_face_speed;
use super::ParticleError;
use crate::math::DVec3;
use crate::tree::face::FaceChannel;
use crate::tree::{TileId, Topology};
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
    /// substep at the maximum grid speed (default 1, the seed's setting).
    pub cfl: f64,
    /// Upper bound on the substeps of one call (the time step is then covered with larger
    /// substeps, and [`AdvectStats::capped`] says so).
    pub max_substeps: u32,
    pub scheme: Scheme,
    /// Particles end at least this many finest voxels outside every collider.
    pub collider_margin: f64,
}

impl Default for AdvectOptions {
    fn default() -> Self {
        Self {
            cfl: 1.0,
            max_substeps: 256,
            scheme: Scheme::Rk2,
            collider_margin: 1e-3,
        }
    }
}

/// What an advection did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct AdvectStats {
    pub substeps: u32,
    /// The maximum grid speed the substeps were chosen from.
    pub max_speed: f64,
    /// Whether `max_substeps` limited the substep count.
    pub capped: bool,
    /// Particle positions projected out of a collider (summed over substeps).
    pub projected: usize,
}

/// A collider given as a signed distance function (negative inside the solid).
pub type Sdf<'a> = &'a (dyn Fn(DVec3) -> f64 + Sync);

/// Tiles with fewer particles sample without a cache (filling it costs about as much as
/// sampling a few dozen particles through the tree).
const CACHE_MIN_PARTICLES: usize = 32;
/// Voxels cached around a tile: a particle may travel a few voxels over the substeps and
/// still sample from the cache.
const CACHE_RADIUS: i64 = 3;

/// Moves the particles through the velocity field `velocity` (the interpolant of
/// [`FaceField`]) for time `dt`, in substeps at the CFL number of `opts` measured on the
/// maximum grid speed ([`max_face_speed`]) and the finest voxel size of the tree. After every
/// substep a particle inside a collider (`sdf < 0` for any of `colliders`) is projected out
/// along the finite-difference gradient of the SDF. The particles must be blocked for `topo`;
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
    // Tile by tile (the particles are blocked): a tile with enough particles samples from a
    // dense copy of the faces around it, the others and the points that leave it ask the
    // sampler; both give the same bits.
    let b = particles.blocking_for(topo)?;
    let tiles: Vec<(TileId, usize)> = (0..topo.num_levels())
        .flat_map(|l| topo.level_tiles(l))
        .map(|id| (id, b.tile(id).len()))
        .collect();
    let slices = split_lengths(particles.positions_mut(), tiles.iter().map(|t| t.1));
    let projected: usize = slices
        .into_par_iter()
        .zip(tiles.par_iter())
        .map_init(
            || (field.sampler(), TileCache::new()),
            |(s, cache), (chunk, &(id, len))| {
                let cached = len >= CACHE_MIN_PARTICLES;
                if cached {
                    cache.fill([Some(&mut *s), None, None], id, CACHE_RADIUS);
                }
                let mut out = [DVec3::ZERO; CACHE_FIELDS];
                let mut sample = |x: DVec3| {
                    if cached && cache.sample(x, &mut out) {
                        out[0]
                    } else {
                        s.sample(x)
                    }
                };
                let mut projected = 0;
                for p in chunk.iter_mut() {
                    let mut x = p.as_dvec3();
                    if !x.is_finite() {
                        continue;
                    }
                    for _ in 0..substeps {
                        x = match scheme {
                            Scheme::Rk2 => {
                                let k1 = sample(x);
                                x + sample(x + 0.5 * ds * k1) * ds
                            }
                            Scheme::Rk3 => {
                                let k1 = sample(x);
                                let k2 = sample(x + 0.5 * ds * k1);
                                let k3 = sample(x + 0.75 * ds * k2);
                                x + (2.0 * k1 + 3.0 * k2 + 4.0 * k3) * (ds / 9.0)
                            }
                        };
                        if let Some(y) = project_out(x, colliders, margin, h) {
                            x = y;
                            projected += 1;
                        }
                    }
                    *p = x.as_vec3();
                    // Rounding to f32 may step back in by a few ulps: push once more.
                    if let Some(y) = project_out(p.as_dvec3(), colliders, margin, h) {
                        *p = y.as_vec3();
                    }
                }
                projected
            },
        )
        .sum();
    Ok(AdvectStats {
        substeps,
        max_speed,
        capped,
        projected,
    })
}

fn union(colliders: &[Sdf<'_>], x: DVec3) -> f64 {
    colliders.iter().map(|c| c(x)).fold(f64::INFINITY, f64::min)
}

/// Moves `x` out of the union of the colliders along the SDF gradient (central differences
/// at a tenth of the finest voxel), reflected: to as far outside as it was inside, and at least
/// `margin` outside. `None` if `x` is outside.
pub(crate) fn project_out(x: DVec3, colliders: &[Sdf<'_>], margin: f64, h: f64) -> Option<DVec3> {
    if colliders.is_empty() {
        return None;
    }
    let mut phi = union(colliders, x);
    if phi.is_nan() || phi >= 0.0 {
        return None;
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
        let g = DVec3::new(
            union(colliders, y + DVec3::X * e) - union(colliders, y - DVec3::X * e),
            union(colliders, y + DVec3::Y * e) - union(colliders, y - DVec3::Y * e),
            union(colliders, y + DVec3::Z * e) - union(colliders, y - DVec3::Z * e),
        ) / (2.0 * e);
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
    Some(y)
}
