//! Reseeding and deletion per leaf voxel: a target count at the voxel's own level, so the
//! particle density follows the voxel size (SEED §4.2–4.3). No splitting, no merging.

use super::advect::Sdf;
use super::sample::FaceField;
use super::storage::{split_lengths, Blocking, Column, Particles, AFFINE, MAX_PARTICLES};
use super::ParticleError;
use crate::math::{voxel_local, DVec3, Vec3, TILE_VOXELS};
use crate::tree::face::FaceChannel;
use crate::tree::{Accessor, TileId, TileTree, Topology};
use rayon::prelude::*;

/// Where the liquid is: reseeding and deletion act only in liquid voxels, and new particles
/// are placed only at liquid points.
#[derive(Clone, Copy)]
pub enum Liquid<'a> {
    /// Every voxel is liquid.
    Everywhere,
    /// A signed function, negative in the liquid: a voxel is liquid when it is negative at the
    /// voxel centre, a new particle is kept where it is negative.
    Sdf(Sdf<'a>),
    /// An `f32` level-set channel (negative in the liquid) of a tree with the particles'
    /// topology: the voxel's own value decides for the voxel, the trilinear sample for a point.
    Channel { tree: &'a TileTree, name: &'a str },
    /// As `Channel`, but a voxel counts as liquid only where its value is below `-inset`
    /// (world units): for a level set that may be up to `inset` out of date, so voxels the
    /// liquid may just have left are not refilled. With `tile_insets` (per level, per tile
    /// of the topology) each tile's own inset replaces `inset`, for a level set whose surface
    /// moved by different amounts in different places. New particles are kept where the
    /// sample is negative.
    ChannelInset {
        tree: &'a TileTree,
        name: &'a str,
        inset: f32,
        tile_insets: Option<&'a [Vec<f32>]>,
    },
}

/// Parameters of [`reseed`]: voxels below `min` particles are filled up to `target`, voxels
/// above `max` thinned down to `target`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReseedOptions {
    /// Particles per voxel at every level (default 8).
    pub target: u32,
    /// Reseed below this count (default 4, half the target).
    pub min: u32,
    /// Delete above this count (default 16, twice the target).
    pub max: u32,
    /// Seed of the per-voxel random streams.
    pub seed: u64,
    /// Candidate positions tried per new particle in one sub-cell before that sub-cell counts
    /// as full (candidates outside the liquid or inside a solid are rejected).
    pub attempts: u32,
    /// A bound on how fast every solid's SDF changes per unit length (1 for exact distances,
    /// as for [`super::AdvectOptions::sdf_lipschitz`]). With it, a voxel whose centre is
    /// farther from a solid's surface than this bound times the half-diagonal is known to lie
    /// wholly outside the solids (its candidates skip the solid test, which would pass them)
    /// or wholly inside one (its sub-cells are given up without drawing candidates): the same
    /// particles and statistics, fewer SDF evaluations. `None`: every candidate is tested.
    pub solid_lipschitz: Option<f64>,
    /// Also thin the leaf voxels of the finest level that the liquid test calls dry (default
    /// false). More than `max` particles in a finest voxel is a clump, not spray: particles
    /// that converged where the grid velocity is not divergence-free, in a voxel the clump's
    /// own mean leaves outside the level set, so that without this nothing ever thins it
    /// (hundreds per voxel behind a ball moving through deep water). A coarser dry voxel may
    /// hold a splash that left the fine band and is left alone.
    pub thin_dry: bool,
}

impl Default for ReseedOptions {
    fn default() -> Self {
        Self {
            target: 8,
            min: 4,
            max: 16,
            seed: 0x5eed,
            attempts: 4,
            solid_lipschitz: None,
            thin_dry: false,
        }
    }
}

impl ReseedOptions {
    /// The default band (`min = target / 2`, `max = 2 · target`) around `target`.
    pub fn with_target(target: u32) -> Self {
        Self {
            target,
            min: target / 2,
            max: target.saturating_mul(2),
            ..Self::default()
        }
    }
}

/// What a reseed did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ReseedStats {
    pub added: usize,
    pub deleted: usize,
    /// Voxels that received particles.
    pub reseeded_voxels: usize,
    /// Voxels that lost particles.
    pub thinned_voxels: usize,
    /// Sub-cells given up because no candidate was liquid and outside the solids.
    pub rejected_subcells: usize,
}

/// SplitMix64: a small, well-mixed generator; one stream per voxel makes the result
/// independent of the thread count.
struct Rng(u64);

impl Rng {
    fn new(seed: u64, level: u8, g: crate::math::I64Vec3) -> Self {
        let mut r = Rng(seed ^ 0x9e37_79b9_7f4a_7c15);
        for k in [level as u64, g.x as u64, g.y as u64, g.z as u64] {
            r.0 = r.0.wrapping_add(k.wrapping_mul(0xd1b5_4a32_d192_ed03));
            r.next();
        }
        r
    }
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// The plan for one tile: sources in final order and the new particles.
#[derive(Default)]
struct TilePlan {
    /// Final order: old index, or `NEW | k` for `born[k]`.
    src: Vec<u32>,
    counts: Vec<u32>,
    born: Vec<[Vec3; 5]>,
    stats: ReseedStats,
}

const NEW: u32 = 1 << 31;

/// What the solids' distance at a voxel's centre proves about the whole voxel.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Solid {
    /// Outside every solid.
    Clear,
    /// Inside a solid.
    Buried,
    /// Undecided: each candidate is tested.
    Test,
}

fn subcell(p: DVec3, centre: DVec3) -> usize {
    (p.x >= centre.x) as usize
        | ((p.y >= centre.y) as usize) << 1
        | ((p.z >= centre.z) as usize) << 2
}

/// Brings every liquid leaf voxel into the band `[min, max]` of `opts`: a voxel holding fewer
/// than `min` particles gets new ones up to `target`, placed in the emptiest of its 2×2×2
/// sub-cells first, uniformly inside the sub-cell from the voxel's own random stream, only at
/// liquid points outside the `solids`, with the velocity of the grid interpolant of `velocity`
/// (and its gradient for APIC particles); a voxel holding more than `max` loses particles down
/// to `target`, always from its most crowded sub-cell (the last particle in storage order).
/// Non-liquid voxels are left alone, but for [`ReseedOptions::thin_dry`]. The particles stay
/// blocked.
pub fn reseed(
    particles: &mut Particles,
    topo: &Topology,
    velocity: &FaceChannel,
    liquid: &Liquid<'_>,
    solids: &[Sdf<'_>],
    opts: &ReseedOptions,
) -> Result<ReseedStats, ParticleError> {
    let bad = |name: &'static str, why: String| ParticleError::BadParameter { name, why };
    if opts.target == 0 || opts.min > opts.target || opts.max < opts.target {
        return Err(bad(
            "target",
            format!(
                "expected 1 ≤ target and min ≤ target ≤ max, got min {} target {} max {}",
                opts.min, opts.target, opts.max
            ),
        ));
    }
    if opts.attempts == 0 {
        return Err(bad("attempts", "must be at least 1".into()));
    }
    if let Some(l) = opts.solid_lipschitz {
        if !(l.is_finite() && l > 0.0) {
            return Err(bad("solid_lipschitz", format!("must be > 0, got {l}")));
        }
    }
    let b = particles.blocking_for(topo)?.clone();
    let field = FaceField::new(topo, velocity)?;
    let channel = match liquid {
        Liquid::Channel { tree, name } | Liquid::ChannelInset { tree, name, .. } => {
            let (t, _) = Blocking::layout(tree.topology());
            if *tree.spec() != *topo.spec() || t != b.tiles {
                return Err(bad(
                    "liquid",
                    format!("channel '{name}' belongs to a tree with another topology"),
                ));
            }
            Some((tree, tree.channel::<f32>(name)?))
        }
        _ => None,
    };
    if let Liquid::ChannelInset {
        tile_insets: Some(t),
        name,
        ..
    } = liquid
    {
        let shape: Vec<usize> = (0..topo.num_levels()).map(|l| topo.tiles_at(l)).collect();
        let given: Vec<usize> = t.iter().map(|l| l.len()).collect();
        if shape != given {
            return Err(bad(
                "liquid",
                format!(
                    "the insets of channel '{name}' hold {given:?} tiles per level, the \
                     topology {shape:?}"
                ),
            ));
        }
    }
    let affine = particles.affine().is_some();
    let spec = *topo.spec();
    let n_old = particles.len();
    let tiles: Vec<TileId> = (0..topo.num_levels())
        .flat_map(|l| topo.level_tiles(l))
        .collect();
    let pos = &particles.positions;
    let finest = topo.num_levels().saturating_sub(1);
    let plans: Vec<TilePlan> = tiles
        .par_iter()
        .map_init(
            || {
                (
                    field.sampler(),
                    channel.map(|(t, c)| Accessor::new(t.topology(), c)),
                    Vec::<u32>::new(),
                )
            },
            |(sampler, acc, scratch), &id| {
                let mut plan = TilePlan {
                    counts: vec![0; TILE_VOXELS],
                    ..TilePlan::default()
                };
                let mask = topo.child_mask(id).unwrap_or(u128::MAX);
                let origin = topo.tile_origin_voxel(id).unwrap_or_default();
                let h = spec.voxel_size(id.level);
                let liquid_block = channel.and_then(|(_, c)| c.block(id).ok());
                let thin_dry = opts.thin_dry && id.level == finest;
                for v in 0..TILE_VOXELS {
                    let r = b.voxel(id, v);
                    let n = r.len();
                    let start = plan.src.len();
                    let g = origin + voxel_local(v);
                    let centre = spec.voxel_centre(id.level, g);
                    let is_liquid = mask >> v & 1 == 0
                        && match liquid {
                            Liquid::Everywhere => true,
                            Liquid::Sdf(f) => f(centre) < 0.0,
                            Liquid::Channel { .. } => liquid_block.is_some_and(|blk| blk[v] < 0.0),
                            Liquid::ChannelInset {
                                inset, tile_insets, ..
                            } => {
                                let inset = tile_insets
                                    .and_then(|t| t.get(id.level as usize)?.get(id.index as usize))
                                    .unwrap_or(inset);
                                liquid_block.is_some_and(|blk| blk[v] < -inset)
                            }
                        };
                    let target = opts.target as usize;
                    let thinned = is_liquid || (thin_dry && mask >> v & 1 == 0);
                    if thinned && n > opts.max as usize {
                        // Thin from the most crowded sub-cell, last particle first.
                        let mut lists: [Vec<u32>; 8] = Default::default();
                        for i in r.clone() {
                            lists[subcell(pos[i].as_dvec3(), centre)].push(i as u32);
                        }
                        scratch.clear();
                        for _ in 0..n - target {
                            let s = (0..8).max_by_key(|&s| (lists[s].len(), 7 - s)).unwrap_or(0);
                            if let Some(i) = lists[s].pop() {
                                scratch.push(i);
                            }
                        }
                        scratch.sort_unstable();
                        plan.src.extend(
                            r.clone()
                                .map(|i| i as u32)
                                .filter(|i| scratch.binary_search(i).is_err()),
                        );
                        plan.stats.deleted += n - target;
                        plan.stats.thinned_voxels += 1;
                    } else {
                        plan.src.extend(r.clone().map(|i| i as u32));
                    }
                    if is_liquid && n < opts.min as usize {
                        let mut count = [0usize; 8];
                        for i in r.clone() {
                            count[subcell(pos[i].as_dvec3(), centre)] += 1;
                        }
                        let mut full = [false; 8];
                        let mut rng = Rng::new(opts.seed, id.level, g);
                        let lo = centre - DVec3::splat(0.5 * h);
                        // Every candidate lies in the voxel, within the half-diagonal of the
                        // centre: a solid's distance there differs from the centre's by at
                        // most the Lipschitz bound times that (plus a slack far above the
                        // rounding of the distances).
                        let solid = match opts.solid_lipschitz {
                            Some(l) if !solids.is_empty() => {
                                let reach = l * (0.5 * 3f64.sqrt() * h) + 1e-6 * h;
                                let mut clear = true;
                                let mut buried = false;
                                for sdf in solids {
                                    let d = sdf(centre);
                                    clear &= d > reach;
                                    buried |= d < -reach;
                                }
                                if buried {
                                    Solid::Buried
                                } else if clear {
                                    Solid::Clear
                                } else {
                                    Solid::Test
                                }
                            }
                            _ => Solid::Test,
                        };
                        if solid == Solid::Buried {
                            // Every candidate of every sub-cell would be rejected.
                            plan.stats.rejected_subcells += 8;
                        }
                        let mut added = 0;
                        while solid != Solid::Buried && n + added < target {
                            let Some(s) =
                                (0..8).filter(|&s| !full[s]).min_by_key(|&s| (count[s], s))
                            else {
                                break;
                            };
                            let corner = lo
                                + DVec3::new((s & 1) as f64, (s >> 1 & 1) as f64, (s >> 2) as f64)
                                    * (0.5 * h);
                            let mut placed = None;
                            for _ in 0..opts.attempts {
                                let u = DVec3::new(rng.unit(), rng.unit(), rng.unit());
                                let x = (corner + u * (0.5 * h)).as_vec3().as_dvec3();
                                // Rounding to f32 must not move the point out of its voxel.
                                let inside =
                                    x.cmpge(lo).all() && x.cmplt(lo + DVec3::splat(h)).all();
                                // Only a candidate inside leaf voxel `v` and outside the
                                // solids is sampled (through the tile's neighbour table): the
                                // solids are cheap, and they reject every candidate of the
                                // voxels past the walls that the mirrored level set calls
                                // liquid (tens of thousands of sub-cells a step).
                                let accepted = inside
                                    && (solid == Solid::Clear
                                        || solids.iter().all(|sdf| sdf(x) >= 0.0))
                                    && match (liquid, acc.as_mut()) {
                                        (Liquid::Everywhere, _) => true,
                                        (Liquid::Sdf(f), _) => f(x) < 0.0,
                                        (
                                            Liquid::Channel { .. } | Liquid::ChannelInset { .. },
                                            Some(a),
                                        ) => a.sample_linear_in(id, v as u8, x) < 0.0,
                                        (
                                            Liquid::Channel { .. } | Liquid::ChannelInset { .. },
                                            None,
                                        ) => false,
                                    };
                                if accepted {
                                    placed = Some(x);
                                    break;
                                }
                            }
                            match placed {
                                Some(x) => {
                                    let mut gr = [DVec3::ZERO; 3];
                                    let u = sampler.sample_in(
                                        id,
                                        v as u8,
                                        x,
                                        affine.then_some(&mut gr),
                                    );
                                    plan.src.push(NEW | plan.born.len() as u32);
                                    plan.born.push([
                                        x.as_vec3(),
                                        u.as_vec3(),
                                        gr[0].as_vec3(),
                                        gr[1].as_vec3(),
                                        gr[2].as_vec3(),
                                    ]);
                                    count[s] += 1;
                                    added += 1;
                                }
                                None => {
                                    full[s] = true;
                                    plan.stats.rejected_subcells += 1;
                                }
                            }
                        }
                        if added > 0 {
                            plan.stats.added += added;
                            plan.stats.reseeded_voxels += 1;
                        }
                    }
                    plan.counts[v] = (plan.src.len() - start) as u32;
                }
                plan
            },
        )
        .collect();

    let mut stats = ReseedStats::default();
    for p in &plans {
        stats.added += p.stats.added;
        stats.deleted += p.stats.deleted;
        stats.reseeded_voxels += p.stats.reseeded_voxels;
        stats.thinned_voxels += p.stats.thinned_voxels;
        stats.rejected_subcells += p.stats.rejected_subcells;
    }
    // Nothing added or deleted: every plan keeps its voxels' particles in order, so the
    // storage and its blocking stay as they are (no gather of every column).
    if stats.added == 0 && stats.deleted == 0 {
        return Ok(stats);
    }
    let total = n_old + stats.added - stats.deleted;
    if total > MAX_PARTICLES || n_old + stats.added >= NEW as usize {
        return Err(ParticleError::TooMany {
            count: n_old + stats.added,
        });
    }
    // Global sources: old index, or n_old + index into the concatenated new particles.
    let mut born_start = Vec::with_capacity(plans.len());
    let mut acc = n_old as u32;
    for p in &plans {
        born_start.push(acc);
        acc += p.born.len() as u32;
    }
    let mut src = vec![0u32; total];
    split_lengths(&mut src, plans.iter().map(|p| p.src.len()))
        .into_par_iter()
        .zip(plans.par_iter().zip(born_start.par_iter()))
        .for_each(|(out, (p, &bs))| {
            for (o, &s) in out.iter_mut().zip(&p.src) {
                *o = if s & NEW != 0 { bs + (s & !NEW) } else { s };
            }
        });
    let born: Vec<[Vec3; 5]> = plans.iter().flat_map(|p| p.born.iter().copied()).collect();
    let mut offsets = Vec::with_capacity(plans.len() * TILE_VOXELS + 1);
    let mut acc = 0u32;
    for p in &plans {
        for &c in &p.counts {
            offsets.push(acc);
            acc += c;
        }
    }
    offsets.push(acc);

    let pick = |s: u32, old: &[Vec3], k: usize| -> Vec3 {
        if (s as usize) < n_old {
            old[s as usize]
        } else {
            born[s as usize - n_old][k]
        }
    };
    particles.positions = src
        .par_iter()
        .map(|&s| pick(s, &particles.positions, 0))
        .collect();
    particles.velocities = src
        .par_iter()
        .map(|&s| pick(s, &particles.velocities, 1))
        .collect();
    for (name, col) in &mut particles.columns {
        let k = AFFINE.iter().position(|a| a == name).map(|a| a + 2);
        *col = match &*col {
            Column::Scalar(v, d) => Column::Scalar(
                src.par_iter()
                    .map(|&s| {
                        if (s as usize) < n_old {
                            v[s as usize]
                        } else {
                            *d
                        }
                    })
                    .collect(),
                *d,
            ),
            Column::Vector(v, d) => Column::Vector(
                src.par_iter()
                    .map(|&s| match k {
                        Some(k) if affine => pick(s, v, k),
                        _ if (s as usize) < n_old => v[s as usize],
                        _ => *d,
                    })
                    .collect(),
                *d,
            ),
        };
    }
    particles.blocking = Some(Blocking { offsets, ..b });
    Ok(stats)
}
