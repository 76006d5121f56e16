//! Building trees from a refinement predicate and refining/coarsening in place.

use super::lod::prolong_block;
use super::topology::Topology;
use super::{AnyChannel, Block, Channel, TileId, TileTree, TreeError, TreeSpec, Value};
use crate::math::{floor_div3, voxel_index, voxel_local, DVec3, I64Vec3, TILE, TILE_VOXELS};
use rayon::prelude::*;

/// A voxel as seen by refinement predicates and restructure criteria.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VoxelInfo {
    pub level: u8,
    pub tile: TileId,
    /// Local voxel index in the tile.
    pub voxel: u8,
    /// Integer voxel coordinate at `level`.
    pub coord: I64Vec3,
    /// World centre.
    pub centre: DVec3,
    /// Voxel edge length.
    pub size: f64,
}

/// Per-voxel decision of [`TileTree::restructure`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Action {
    Keep,
    /// Merge this voxel's tile into its parent voxel (only when all 125 voxels of a tile of
    /// leaves agree).
    Coarsen,
    /// Give this leaf voxel a child tile (ignored at the finest level).
    Refine,
}

/// What a restructure did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RestructureStats {
    /// Tiles created by `Refine`.
    pub refined: usize,
    /// Tiles removed by `Coarsen`.
    pub coarsened: usize,
    /// Tiles added (or kept) by the grading rule.
    pub graded: usize,
}

impl TileTree {
    /// Builds a tree from level-0 tiles, refining every leaf voxel for which `refine` holds,
    /// level by level (each level in parallel), graded after each level.
    pub fn build(
        spec: TreeSpec,
        roots: &[I64Vec3],
        refine: impl Fn(&VoxelInfo) -> bool + Sync,
    ) -> Result<Self, TreeError> {
        let mut tree = Self::new(spec, roots)?;
        for l in 0..spec.levels.saturating_sub(1) {
            let s = tree.restructure(|v| {
                if v.level == l && refine(v) {
                    Action::Refine
                } else {
                    Action::Keep
                }
            })?;
            if s.refined == 0 {
                break;
            }
        }
        Ok(tree)
    }

    /// Refines and coarsens in place by a per-leaf-voxel criterion, evaluated in parallel.
    /// A tile of leaves is removed when all its voxels say `Coarsen` (its parent voxel gets
    /// the restriction of its values); a leaf saying `Refine` gets a child tile whose values
    /// are prolonged by each channel's rule. Grading is then enforced (refinement wins), new
    /// grading tiles are prolonged too, and every other tile keeps its values.
    pub fn restructure(
        &mut self,
        criterion: impl Fn(&VoxelInfo) -> Action + Sync,
    ) -> Result<RestructureStats, TreeError> {
        let old = &self.topo;
        let spec = old.spec;
        let nl = old.levels.len();
        let mut stats = RestructureStats::default();
        let mut sets = old.to_sets();
        let mut removed: Vec<Vec<(I64Vec3, u32)>> = vec![Vec::new(); nl];
        for l in 0..nl {
            let level = &old.levels[l];
            let can_refine = l + 1 < nl;
            let out: Vec<(Vec<I64Vec3>, bool)> = (0..level.len())
                .into_par_iter()
                .map(|i| {
                    let mask = level.child_mask[i];
                    let t = level.coords[i];
                    let mut kids = Vec::new();
                    let mut all_coarsen = l > 0 && mask == 0;
                    for v in 0..TILE_VOXELS {
                        if mask >> v & 1 == 1 {
                            continue;
                        }
                        let coord = t * TILE + voxel_local(v);
                        let info = VoxelInfo {
                            level: l as u8,
                            tile: TileId::new(l as u8, i as u32),
                            voxel: v as u8,
                            coord,
                            centre: spec.voxel_centre(l as u8, coord),
                            size: spec.voxel_size(l as u8),
                        };
                        match criterion(&info) {
                            Action::Refine => {
                                all_coarsen = false;
                                if can_refine {
                                    kids.push(coord);
                                }
                            }
                            Action::Keep => all_coarsen = false,
                            Action::Coarsen => {}
                        }
                    }
                    (kids, all_coarsen)
                })
                .collect();
            for (i, (kids, rm)) in out.into_iter().enumerate() {
                stats.refined += kids.len();
                if l + 1 < nl {
                    sets[l + 1].extend(kids);
                }
                if rm {
                    sets[l].remove(&level.coords[i]);
                    removed[l].push((level.coords[i], i as u32));
                }
            }
        }
        stats.coarsened = removed.iter().map(|r| r.len()).sum();
        let before: usize = sets.iter().map(|s| s.len()).sum();
        Topology::enforce_grading(&mut sets);
        stats.graded = sets.iter().map(|s| s.len()).sum::<usize>() - before;
        // A removed tile that grading put back keeps its values.
        for (l, r) in removed.iter_mut().enumerate() {
            r.retain(|(c, _)| !sets[l].contains(c));
        }
        let new = Topology::from_sets(spec, sets)?;
        let mut channels = std::mem::take(&mut self.channels);
        for c in channels.iter_mut() {
            match c {
                AnyChannel::F32(ch) => remap(&self.topo, &new, ch, &removed),
                AnyChannel::Vec3(ch) => remap(&self.topo, &new, ch, &removed),
                AnyChannel::U8(ch) => remap(&self.topo, &new, ch, &removed),
            }
        }
        self.channels = channels;
        self.topo = new;
        Ok(stats)
    }
}

/// Moves a channel from `old` to `new` topology: surviving tiles copy, parents of removed
/// tiles restrict them, new tiles prolong from the (final) coarser level.
fn remap<T: Value>(
    old: &Topology,
    new: &Topology,
    ch: &mut Channel<T>,
    removed: &[Vec<(I64Vec3, u32)>],
) {
    let bg = ch.spec.background;
    let kind = ch.spec.prolongation;
    let rule = ch.spec.restriction;
    let old_data = std::mem::take(&mut ch.levels);
    let mut data: Vec<Vec<Block<T>>> = Vec::with_capacity(new.levels.len());
    for l in 0..new.levels.len() {
        let nlv = &new.levels[l];
        let olv = &old.levels[l];
        let fresh: Vec<bool> = nlv
            .coords
            .iter()
            .map(|c| !olv.map.contains_key(c))
            .collect();
        let mut level: Vec<Block<T>> = nlv
            .coords
            .par_iter()
            .map(|c| match olv.map.get(c) {
                Some(&o) => old_data[l][o as usize],
                None => [bg; TILE_VOXELS],
            })
            .collect();
        if l + 1 < new.levels.len() {
            for &(t, o) in &removed[l + 1] {
                let pc = floor_div3(t, TILE);
                if let Some(&p) = nlv.map.get(&pc) {
                    let lv = t - pc * TILE;
                    level[p as usize][voxel_index(lv.x, lv.y, lv.z)] =
                        T::restrict(rule, &old_data[l + 1][o as usize]);
                }
            }
        }
        if l > 0 {
            let coarse: &[Vec<Block<T>>] = &data;
            level.par_iter_mut().enumerate().for_each(|(i, b)| {
                if fresh[i] {
                    *b = prolong_block(new, coarse, bg, TileId::new(l as u8, i as u32), kind);
                }
            });
        }
        data.push(level);
    }
    ch.levels = data;
}
