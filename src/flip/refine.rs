//! The refinement criterion of the liquid step: per leaf voxel keep / coarsen / refine from the
//! distance to the liquid surface, the distance to chosen colliders (each with its own band and
//! finest level), and depth (a floor on the level inside the liquid). Bands are counted in
//! voxels of each level's own size, so resolution falls off geometrically (×5 per level) away
//! from the surface; a uniform tree is the same scene with [`Adaptivity::Uniform`].
//!
//! Decisions are made from the level-of-detail values of signed-distance channels already on
//! the tree, all at once (lock-free, per tile in parallel), and then applied by
//! `TileTree::restructure`: see [`refine_tree`].

use rayon::prelude::*;

use crate::math::{voxel_local, Aabb, DVec3, Vec3};
use crate::tree::{Action, RestructureStats, TileId, TileTree, TreeError};

/// A collider that attracts resolution: its signed-distance channel on the tree, the band
/// (voxels of each level's size) and the finest level it asks for.
#[derive(Clone, Debug, PartialEq)]
pub struct ColliderBand {
    pub channel: String,
    pub band: f64,
    pub finest_level: u8,
}

/// How one collider of a step ([`super::Effects::colliders`]) attracts resolution: each
/// collider that does gets its own signed-distance channel on the tree (`collider` for the
/// first, `collider.<i>` for the i-th, see [`super::collider_channel`]) and its own band, so
/// overlapping colliders and colliders with different settings each refine around their own
/// surface.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum ColliderRefine {
    /// The criterion's own collider bands (those on the [`super::COLLIDER`] channel: the
    /// `collider_band` and `collider_level` of `liquid.source` / `liquid.refine`).
    #[default]
    Default,
    /// The collider does not attract resolution (it is still a solid).
    Off,
    /// Its own band (voxels of each level's own size) and finest level.
    Band { band: f64, finest_level: u8 },
}

/// Adaptive (the criterion) or uniform (adaptivity off: every leaf at one level).
#[derive(Clone, Debug, PartialEq)]
pub enum Adaptivity {
    Adaptive {
        /// Band around the liquid surface, in voxels of each level's own size.
        surface_band: f64,
        /// Finest level at the liquid surface.
        finest_level: u8,
        /// Inside the liquid no leaf is coarser than this level (depth floor); 0 = no floor.
        min_liquid_level: u8,
        colliders: Vec<ColliderBand>,
    },
    Uniform {
        level: u8,
    },
}

/// How far past the refinement band a voxel's parent must be before the tile coarsens
/// (hysteresis, so a surface moving back and forth by a voxel does not flip tiles each step).
pub const COARSEN_MARGIN: f64 = 1.25;

/// The criterion with its liquid level-set channel (f32, negative inside).
#[derive(Clone, Debug, PartialEq)]
pub struct RefineCriterion {
    pub liquid_channel: String,
    pub adaptivity: Adaptivity,
    /// The simulation box: voxels that do not overlap it never refine. The tree's level-0
    /// tiles should cover it grown by two level-0 voxels, so that grading never has to add
    /// level-0 tiles (which would grow the domain step after step).
    pub domain: Option<Aabb>,
    /// How far (world units) the liquid surface may have moved since the liquid channel was
    /// computed: it is taken off `|φ|` before the surface band test, so the band still covers
    /// the surface (the liquid step refines with the previous step's level set, grown by the
    /// step's largest particle displacement). 0 for a level set of the current surface.
    pub liquid_slack: f64,
}

/// How far from its centre a voxel of size `h` reaches towards a surface in any direction (half
/// its diagonal): a voxel whose centre lies within `band · h_child + VOXEL_REACH · h` of the
/// surface holds points of its children's band.
const VOXEL_REACH: f64 = 0.866_025_403_784_438_6;

/// Whether a voxel of size `h` at `level`, whose centre distance is `d` (its parent's distance
/// `dp`, parent size `hp`), should be at least one level finer, may go one level coarser, or
/// neither, for one band criterion. A band of `band` voxels means: the leaves of level `l` are
/// the ones within `band` voxels of level `l` of the surface, so a voxel refines when part of
/// it lies within its children's band (`band · h / 5` plus its own reach), and coarsens only
/// when its parent is well past the band that made the parent refine (hysteresis).
fn band_vote(d: f64, dp: Option<(f64, f64)>, level: u8, finest: u8, band: f64, h: f64) -> Action {
    if level < finest && d.abs() < band * h / 5.0 + VOXEL_REACH * h {
        return Action::Refine;
    }
    match dp {
        Some((dp, hp))
            if level > finest || dp.abs() >= COARSEN_MARGIN * (band * h + VOXEL_REACH * hp) =>
        {
            Action::Coarsen
        }
        _ => Action::Keep,
    }
}

/// Whether the voxel of size `h` centred at `c` overlaps the box (by more than a millionth of
/// `h`, so voxels that only touch a wall from outside do not, whatever the rounding of `c`).
fn overlaps(b: &Aabb, c: DVec3, h: f64) -> bool {
    let r = DVec3::splat((0.5 - 1e-6) * h);
    (c + r).cmpgt(b.min).all() && (c - r).cmplt(b.max).all()
}

/// Whether the voxel of size `h` centred at `c` lies inside the box (to a millionth of `h`,
/// so voxels whose faces lie on the walls count as inside).
fn inside(b: &Aabb, c: DVec3, h: f64) -> bool {
    let r = DVec3::splat((0.5 - 1e-6) * h);
    (c - r).cmpge(b.min).all() && (c + r).cmple(b.max).all()
}

/// Refinement wins over keep, keep over coarsen.
fn combine(a: Action, b: Action) -> Action {
    match (a, b) {
        (Action::Refine, _) | (_, Action::Refine) => Action::Refine,
        (Action::Keep, _) | (_, Action::Keep) => Action::Keep,
        _ => Action::Coarsen,
    }
}

impl RefineCriterion {
    /// Checks levels and bands against the tree.
    pub fn validate(&self, tree: &TileTree) -> Result<(), String> {
        let levels = tree.spec().levels;
        let check_level = |what: &str, l: u8| {
            if l >= levels {
                Err(format!(
                    "{what} {l} is past the tree's finest level {}",
                    levels - 1
                ))
            } else {
                Ok(())
            }
        };
        let check_band = |what: &str, b: f64| {
            if b.is_finite() && b > 0.0 {
                Ok(())
            } else {
                Err(format!("{what} must be finite and > 0 voxels, got {b}"))
            }
        };
        let has = |c: &str| {
            if tree.channel::<f32>(c).is_ok() {
                Ok(())
            } else {
                Err(format!("the tree has no f32 channel \"{c}\""))
            }
        };
        has(&self.liquid_channel)?;
        if !(self.liquid_slack.is_finite() && self.liquid_slack >= 0.0) {
            return Err(format!(
                "liquid slack must be finite and ≥ 0, got {}",
                self.liquid_slack
            ));
        }
        match &self.adaptivity {
            Adaptivity::Uniform { level } => check_level("uniform level", *level),
            Adaptivity::Adaptive {
                surface_band,
                finest_level,
                min_liquid_level,
                colliders,
            } => {
                check_band("surface band", *surface_band)?;
                check_level("finest level", *finest_level)?;
                check_level("minimum liquid level", *min_liquid_level)?;
                for c in colliders {
                    has(&c.channel)?;
                    check_band(
                        &format!("band of collider channel \"{}\"", c.channel),
                        c.band,
                    )?;
                    check_level(
                        &format!("finest level of collider channel \"{}\"", c.channel),
                        c.finest_level,
                    )?;
                }
                Ok(())
            }
        }
    }

    /// The decision for every voxel of every tile (`[level][tile][voxel]`); only leaf voxels'
    /// decisions matter to the restructure.
    pub fn decide(&self, tree: &TileTree) -> Result<Vec<Vec<[Action; 125]>>, TreeError> {
        let topo = tree.topology();
        let liquid = tree.channel::<f32>(&self.liquid_channel)?;
        // The domain grown by one finest tile: the tiles just outside the walls exist at the
        // levels inside, so the level set's halo there holds the mirrored values of its own
        // level (not the coarser level's, whose error would roughen the surface at the walls).
        let margin = 5.0 * topo.voxel_size(tree.spec().levels - 1);
        let grown = self
            .domain
            .map(|b| Aabb::new(b.min - DVec3::splat(margin), b.max + DVec3::splat(margin)))
            .unwrap_or(Aabb::new(DVec3::ZERO, DVec3::ZERO));
        let colliders = match &self.adaptivity {
            Adaptivity::Adaptive { colliders, .. } => colliders
                .iter()
                .map(|c| Ok((tree.channel::<f32>(&c.channel)?, c)))
                .collect::<Result<Vec<_>, TreeError>>()?,
            Adaptivity::Uniform { .. } => Vec::new(),
        };
        (0..topo.num_levels())
            .map(|l| {
                let h = topo.voxel_size(l);
                (0..topo.tiles_at(l) as u32)
                    .into_par_iter()
                    .map(|t| {
                        let id = TileId::new(l, t);
                        let parent = topo.parent(id)?;
                        let origin = topo.tile_origin_voxel(id)?;
                        let mut out = [Action::Keep; 125];
                        for (v, a) in out.iter_mut().enumerate() {
                            // Whether the box's wall cuts this voxel, and its parent.
                            let mut cut = (false, false);
                            if let Some(b) = &self.domain {
                                let g = origin + voxel_local(v);
                                let c = tree.spec().voxel_centre(l, g);
                                if !overlaps(&grown, c, h) {
                                    *a = if l > 0 { Action::Coarsen } else { Action::Keep };
                                    continue;
                                }
                                // Only voxels the wall itself cuts: the margin's voxels
                                // outside the box follow the level set like any other.
                                cut.0 = overlaps(b, c, h) && !inside(b, c, h);
                                if l > 0 {
                                    let gp = crate::math::floor_div3(g, 5);
                                    let hp = topo.voxel_size(l - 1);
                                    let cp = tree.spec().voxel_centre(l - 1, gp);
                                    cut.1 = overlaps(b, cp, hp) && !inside(b, cp, hp);
                                }
                            }
                            let at = |ch: &crate::tree::Channel<f32>| -> Result<_, TreeError> {
                                let d = ch.block(id)?[v] as f64;
                                let dp = match parent {
                                    Some((p, pv)) => Some((
                                        ch.block(p)?[pv as usize] as f64,
                                        topo.voxel_size(l - 1),
                                    )),
                                    None => None,
                                };
                                Ok((d, dp))
                            };
                            *a = match &self.adaptivity {
                                Adaptivity::Uniform { level } => match l.cmp(level) {
                                    std::cmp::Ordering::Less => Action::Refine,
                                    std::cmp::Ordering::Equal => Action::Keep,
                                    std::cmp::Ordering::Greater => Action::Coarsen,
                                },
                                Adaptivity::Adaptive {
                                    surface_band,
                                    finest_level,
                                    min_liquid_level,
                                    ..
                                } => {
                                    let (d, dp) = at(liquid)?;
                                    let slack = |d: f64| {
                                        d.signum() * (d.abs() - self.liquid_slack).max(0.0)
                                    };
                                    let (d, dp) = (slack(d), dp.map(|(dp, hp)| (slack(dp), hp)));
                                    let mut a =
                                        band_vote(d, dp, l, *finest_level, *surface_band, h);
                                    // Depth floor: deep liquid stays at least this fine.
                                    if d < 0.0 && l < *min_liquid_level {
                                        a = Action::Refine;
                                    } else if d < 0.0 && l == *min_liquid_level {
                                        a = combine(a, Action::Keep);
                                    }
                                    // Liquid in a voxel the wall cuts refines to the finest
                                    // level: the step classifies voxels by their centres, so
                                    // one centred in the wall is solid and would cut off the
                                    // liquid between it and the wall (up to half a voxel,
                                    // lost to the volume and the pressure). Its children keep
                                    // it refined.
                                    if d < 0.0 && cut.0 && l < *finest_level {
                                        a = Action::Refine;
                                    } else if cut.1 && dp.is_some_and(|(dp, _)| dp < 0.0) {
                                        a = combine(a, Action::Keep);
                                    }
                                    for (ch, c) in &colliders {
                                        let (d, dp) = at(ch)?;
                                        a = combine(
                                            a,
                                            band_vote(d, dp, l, c.finest_level, c.band, h),
                                        );
                                    }
                                    a
                                }
                            };
                        }
                        Ok(out)
                    })
                    .collect::<Result<Vec<_>, TreeError>>()
            })
            .collect()
    }
}

/// Applies the criterion once (one refine or coarsen step per voxel; call again to move more
/// than one level). Returns what the restructure did.
pub fn refine_tree(
    tree: &mut TileTree,
    criterion: &RefineCriterion,
) -> Result<RestructureStats, String> {
    refine_tree_with(tree, criterion, None)
}

/// A user's refinement vote per leaf voxel, combined with [`RefineCriterion`]'s (in graphs: a
/// Lua `refine` kernel connected to `liquid.step`). `Sync`, since the liquid step may call it
/// from any thread; it must give the same votes at any thread count.
pub trait VoxelVote: Sync {
    /// Votes for `pos.len()` leaf voxels at simulation time `time` (s): voxel `i` has its
    /// centre at `pos[i]` (m), is at `level[i]`, and the liquid level set at its own level is
    /// `sdf[i]` (m, negative inside). Writes one action per voxel into `out` (same length,
    /// filled with `Coarsen`, "no opinion", beforehand).
    /// An error is a message naming the vote's source; the step fails with it.
    fn vote(
        &self,
        time: f64,
        pos: &[Vec3],
        level: &[u8],
        sdf: &[f32],
        out: &mut [Action],
    ) -> Result<(), String>;
}

/// [`refine_tree`] with an optional user vote (and the time it is asked at) combined into the
/// criterion's decisions: refinement wins over keep, keep over coarsen. The vote is asked for
/// every leaf voxel that overlaps the criterion's domain (outside it the criterion's decision
/// stands, so a vote never grows the domain), in the order level, tile, voxel; so a user's
/// coarsen only counts where the criterion agrees, a whole tile must agree to coarsen, and the
/// restructure's grading holds as always.
pub fn refine_tree_with(
    tree: &mut TileTree,
    criterion: &RefineCriterion,
    user: Option<(&dyn VoxelVote, f64)>,
) -> Result<RestructureStats, String> {
    criterion.validate(tree)?;
    let mut decisions = criterion.decide(tree).map_err(|e| e.to_string())?;
    if let Some((vote, time)) = user {
        combine_vote(tree, criterion, vote, time, &mut decisions)?;
    }
    tree.restructure(|v| decisions[v.level as usize][v.tile.index as usize][v.voxel as usize])
        .map_err(|e| e.to_string())
}

/// Asks `vote` about the leaf voxels in the domain and combines its answers into `decisions`.
fn combine_vote(
    tree: &TileTree,
    criterion: &RefineCriterion,
    vote: &dyn VoxelVote,
    time: f64,
    decisions: &mut [Vec<[Action; 125]>],
) -> Result<(), String> {
    let topo = tree.topology();
    let spec = *tree.spec();
    let liquid = tree
        .channel::<f32>(&criterion.liquid_channel)
        .map_err(|e| e.to_string())?;
    // Per tile, the voxels asked (leaves in the domain) as a bit mask; the elements are laid
    // out by tile in that order, so every layout decision is independent of the thread count.
    let masks: Vec<Vec<u128>> = (0..topo.num_levels())
        .map(|l| {
            let h = topo.voxel_size(l);
            let r = DVec3::splat(0.5 * h);
            (0..topo.tiles_at(l) as u32)
                .into_par_iter()
                .map(|t| {
                    let id = TileId::new(l, t);
                    let (Ok(children), Ok(origin)) =
                        (topo.child_mask(id), topo.tile_origin_voxel(id))
                    else {
                        return 0;
                    };
                    (0..125).fold(0u128, |m, v| {
                        let c = spec.voxel_centre(l, origin + voxel_local(v));
                        let inside = criterion.domain.as_ref().is_none_or(|b| {
                            (c + r).cmpgt(b.min).all() && (c - r).cmplt(b.max).all()
                        });
                        if children >> v & 1 == 0 && inside {
                            m | 1 << v
                        } else {
                            m
                        }
                    })
                })
                .collect()
        })
        .collect();
    let counts: Vec<Vec<usize>> = masks
        .iter()
        .map(|m| m.iter().map(|m| m.count_ones() as usize).collect())
        .collect();
    let total: usize = counts.iter().flatten().sum();
    let mut pos = vec![Vec3::ZERO; total];
    let mut level = vec![0u8; total];
    let mut sdf = vec![0f32; total];
    if total == 0 {
        return Ok(());
    }
    // A vote that leaves an element unwritten has no opinion there.
    let mut out = vec![Action::Coarsen; total];
    let (mut p_rest, mut l_rest, mut s_rest) = (&mut pos[..], &mut level[..], &mut sdf[..]);
    for (l, (masks, counts)) in masks.iter().zip(&counts).enumerate() {
        let l = l as u8;
        let mut parts = Vec::with_capacity(counts.len());
        for &n in counts {
            let (p, pr) = std::mem::take(&mut p_rest).split_at_mut(n);
            let (lv, lr) = std::mem::take(&mut l_rest).split_at_mut(n);
            let (s, sr) = std::mem::take(&mut s_rest).split_at_mut(n);
            (p_rest, l_rest, s_rest) = (pr, lr, sr);
            parts.push((p, lv, s));
        }
        parts
            .into_par_iter()
            .zip(masks.par_iter())
            .enumerate()
            .try_for_each(|(t, ((p, lv, s), &mask))| {
                let id = TileId::new(l, t as u32);
                let origin = topo.tile_origin_voxel(id)?;
                let block = liquid.block(id)?;
                let asked = (0..125).filter(|v| mask >> v & 1 == 1);
                for (i, v) in asked.enumerate() {
                    p[i] = spec.voxel_centre(l, origin + voxel_local(v)).as_vec3();
                    lv[i] = l;
                    s[i] = block[v];
                }
                Ok::<(), TreeError>(())
            })
            .map_err(|e| e.to_string())?;
    }
    vote.vote(time, &pos, &level, &sdf, &mut out)?;
    let mut rest = &out[..];
    for (l, (masks, counts)) in masks.iter().zip(&counts).enumerate() {
        let mut parts = Vec::with_capacity(counts.len());
        for &n in counts {
            let (a, r) = rest.split_at(n);
            rest = r;
            parts.push(a);
        }
        decisions[l]
            .par_iter_mut()
            .zip(parts.into_par_iter().zip(masks.par_iter()))
            .for_each(|(d, (votes, &mask))| {
                let asked = (0..125).filter(|v| mask >> v & 1 == 1);
                for (v, &u) in asked.zip(votes) {
                    d[v] = combine(d[v], u);
                }
            });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::{DVec3, I64Vec3, Interp};
    use crate::tree::{ChannelSpec, Restriction, TreeSpec};

    /// A 2×2×1-tile box of 1 m level-0 voxels with a flat liquid surface at `surface` (height
    /// y) and a sphere collider channel.
    fn scene(surface: f64) -> TileTree {
        let spec = TreeSpec::new(DVec3::ZERO, 1.0, 3).unwrap();
        let roots: Vec<I64Vec3> = vec![
            I64Vec3::new(0, 0, 0),
            I64Vec3::new(1, 0, 0),
            I64Vec3::new(0, 1, 0),
            I64Vec3::new(1, 1, 0),
        ];
        let mut tree = TileTree::new(spec, &roots).unwrap();
        for name in ["phi", "ball"] {
            tree.add_channel(ChannelSpec::new(
                name,
                1e3f32,
                Restriction::Mean,
                Interp::Linear,
            ))
            .unwrap();
        }
        fill(&mut tree, surface);
        tree
    }

    /// The simulation box: the tiles inset by one level-0 voxel.
    fn domain() -> Aabb {
        Aabb::new(DVec3::new(1.0, 1.0, 1.0), DVec3::new(9.0, 9.0, 4.0))
    }

    fn fill(tree: &mut TileTree, surface: f64) {
        tree.fill(|p| (p.y - surface) as f32, "phi").unwrap();
        tree.fill(
            |p| ((p - DVec3::new(7.0, 7.0, 2.5)).length() - 1.0) as f32,
            "ball",
        )
        .unwrap();
    }

    fn adaptive(colliders: Vec<ColliderBand>, min_liquid_level: u8) -> RefineCriterion {
        RefineCriterion {
            liquid_channel: "phi".into(),
            domain: Some(domain()),
            liquid_slack: 0.0,
            adaptivity: Adaptivity::Adaptive {
                surface_band: 2.0,
                finest_level: 2,
                min_liquid_level,
                colliders,
            },
        }
    }

    /// Refines to a fixed point (each call moves at most one level): the topology stops
    /// changing (tiles the grading rule keeps may be coarsened and re-added every call).
    fn settle(tree: &mut TileTree, c: &RefineCriterion, surface: f64) {
        for _ in 0..8 {
            let before = tree.topology().to_sets();
            refine_tree(tree, c).unwrap();
            fill(tree, surface);
            if tree.topology().to_sets() == before {
                return;
            }
        }
        panic!("the criterion did not settle");
    }

    fn leaf_level_at(tree: &TileTree, p: DVec3) -> u8 {
        tree.topology().locate(p).unwrap().0.level
    }

    #[test]
    fn resolution_follows_the_surface_and_falls_off_with_distance() {
        let mut tree = scene(4.6);
        let c = adaptive(vec![], 0);
        settle(&mut tree, &c, 4.6);
        tree.topology().check_grading().unwrap();
        assert_eq!(tree.topology().tiles_at(0), 4, "the domain must not grow");
        // Bands of 2 voxels: level 2 (4 cm) within 8 cm of the surface, level 1 (20 cm)
        // within 40 cm, level 0 beyond 2 m; a voxel refines when part of it lies within its
        // children's band, so the finest leaves are the level-1 voxels centred within
        // 8 + 17.3 cm: y in 4.4..4.8 (a band of 2 voxels of the coarser level would reach
        // 4.2..5.0).
        assert_eq!(leaf_level_at(&tree, DVec3::new(3.3, 4.61, 2.1)), 2);
        assert_eq!(leaf_level_at(&tree, DVec3::new(3.3, 4.41, 2.1)), 2);
        assert_eq!(leaf_level_at(&tree, DVec3::new(3.3, 4.79, 2.1)), 2);
        assert_eq!(leaf_level_at(&tree, DVec3::new(3.3, 4.3, 2.1)), 1);
        assert_eq!(leaf_level_at(&tree, DVec3::new(3.3, 4.9, 2.1)), 1);
        assert_eq!(leaf_level_at(&tree, DVec3::new(3.3, 4.6 + 0.5, 2.1)), 1);
        assert_eq!(leaf_level_at(&tree, DVec3::new(3.3, 1.5, 2.1)), 0);
        // Every finest tile lies within the band (plus a tile of grading) of the surface.
        let h2 = tree.spec().voxel_size(2);
        assert!(tree.topology().tiles_at(2) > 0);
        for id in tree.topology().level_tiles(2) {
            let o = tree.topology().tile_origin_voxel(id).unwrap();
            let y = tree.spec().voxel_centre(2, o).y;
            assert!((y - 4.6).abs() < 6.0 * h2, "fine tile at y {y}");
        }
    }

    #[test]
    fn the_surface_moving_away_coarsens_and_uniform_switches_adaptivity_off() {
        let mut tree = scene(4.6);
        let c = adaptive(vec![], 0);
        settle(&mut tree, &c, 4.6);
        fill(&mut tree, 1.3);
        settle(&mut tree, &c, 1.3);
        // The old surface region is coarse again, the new one fine.
        assert_eq!(leaf_level_at(&tree, DVec3::new(3.3, 4.61, 2.1)), 0);
        assert_eq!(leaf_level_at(&tree, DVec3::new(3.3, 1.31, 2.1)), 2);
        let u = RefineCriterion {
            liquid_channel: "phi".into(),
            adaptivity: Adaptivity::Uniform { level: 1 },
            domain: None,
            liquid_slack: 0.0,
        };
        settle(&mut tree, &u, 1.3);
        let stats = tree.level_stats();
        assert_eq!(tree.topology().tiles_at(2), 0);
        assert_eq!(stats[1].leaf_voxels, 10 * 10 * 5 * 125, "{stats:?}");
    }

    #[test]
    fn colliders_and_depth_ask_for_their_own_levels() {
        let mut tree = scene(4.6);
        let c = adaptive(
            vec![ColliderBand {
                channel: "ball".into(),
                band: 1.0,
                finest_level: 1,
            }],
            1,
        );
        settle(&mut tree, &c, 4.6);
        // On the ball's surface (above the liquid): level 1, not finer.
        assert_eq!(leaf_level_at(&tree, DVec3::new(8.0, 7.0, 2.5)), 1);
        // Deep in the liquid: the depth floor.
        assert_eq!(leaf_level_at(&tree, DVec3::new(3.3, 1.5, 2.1)), 1);
        // Far in air: coarse.
        assert_eq!(leaf_level_at(&tree, DVec3::new(1.0, 9.5, 0.5)), 0);
    }

    #[test]
    fn bad_criteria_are_named() {
        let tree = scene(4.6);
        let mut c = adaptive(vec![], 0);
        c.liquid_channel = "nope".into();
        assert!(c.validate(&tree).unwrap_err().contains("\"nope\""));
        let c = adaptive(
            vec![ColliderBand {
                channel: "ball".into(),
                band: -1.0,
                finest_level: 2,
            }],
            0,
        );
        assert!(c.validate(&tree).unwrap_err().contains("ball"));
        let c = RefineCriterion {
            liquid_channel: "phi".into(),
            adaptivity: Adaptivity::Uniform { level: 9 },
            domain: None,
            liquid_slack: 0.0,
        };
        assert!(c.validate(&tree).unwrap_err().contains("finest level 2"));
    }
}
