//! Parallel traversals over tiles: per level (breadth-first), top-down, bottom-up and
//! depth-first, each taking a closure per tile. Rayon stays inside: tiles of a level are
//! contiguous, so a traversal is a `par_iter_mut` over one level's blocks.

use super::halo::{build_halo, Halo};
use super::topology::Level;
use super::{Block, TileId, TileTree, TreeError, Value};
use crate::math::Interp;
use rayon::prelude::*;

/// Read access to the child tiles of one tile during a bottom-up traversal.
pub struct ChildBlocks<'a, T> {
    level: &'a Level,
    tile: u32,
    fine: &'a [Block<T>],
}

impl<T: Value> ChildBlocks<'_, T> {
    /// Refined-voxel mask of the tile.
    pub fn mask(&self) -> u128 {
        self.level.child_mask[self.tile as usize]
    }
    /// Values of the child tile of `voxel`, if refined.
    pub fn get(&self, voxel: u8) -> Option<&Block<T>> {
        if voxel >= 125 {
            return None;
        }
        super::topology::child_of(self.level, self.tile, voxel).map(|c| &self.fine[c as usize])
    }
}

impl TileTree {
    /// Calls `f` for every tile of `level`, in parallel.
    pub fn for_each_tile(&self, level: u8, f: impl Fn(TileId) + Sync) -> Result<(), TreeError> {
        let n = self.topo.level(level)?.len();
        (0..n as u32)
            .into_par_iter()
            .for_each(|i| f(TileId::new(level, i)));
        Ok(())
    }

    /// Maps every tile of `level` to a value, in parallel; results in tile order (so fixed-order
    /// reductions over them do not depend on the thread count).
    pub fn map_tiles<R: Send>(
        &self,
        level: u8,
        f: impl Fn(TileId) -> R + Sync,
    ) -> Result<Vec<R>, TreeError> {
        let n = self.topo.level(level)?.len();
        Ok((0..n as u32)
            .into_par_iter()
            .map(|i| f(TileId::new(level, i)))
            .collect())
    }

    /// Breadth-first: level 0, then level 1, …; the tiles of each level in parallel.
    pub fn breadth_first(&self, f: impl Fn(TileId) + Sync) {
        for l in 0..self.topo.num_levels() {
            let _ = self.for_each_tile(l, &f);
        }
    }

    /// Depth-first: the subtrees of the level-0 tiles in parallel, each visited in pre-order
    /// (a tile, then its children in voxel order).
    pub fn depth_first(&self, f: impl Fn(TileId) + Sync) {
        let topo = &self.topo;
        (0..topo.tiles_at(0) as u32).into_par_iter().for_each(|i| {
            let mut stack = vec![TileId::new(0, i)];
            while let Some(t) = stack.pop() {
                f(t);
                let l = &topo.levels[t.level as usize];
                let m = l.child_mask[t.index as usize];
                let first = l.first_child[t.index as usize];
                for k in (0..m.count_ones()).rev() {
                    stack.push(TileId::new(t.level + 1, first + k));
                }
            }
        });
    }

    /// The pre-order of [`TileTree::depth_first`] as a list (sequential).
    pub fn depth_first_order(&self) -> Vec<TileId> {
        let topo = &self.topo;
        let mut out = Vec::with_capacity(topo.tile_count());
        for i in 0..topo.tiles_at(0) as u32 {
            let mut stack = vec![TileId::new(0, i)];
            while let Some(t) = stack.pop() {
                out.push(t);
                let l = &topo.levels[t.level as usize];
                let m = l.child_mask[t.index as usize];
                let first = l.first_child[t.index as usize];
                for k in (0..m.count_ones()).rev() {
                    stack.push(TileId::new(t.level + 1, first + k));
                }
            }
        }
        out
    }

    /// Calls `f` with every tile's values of one channel at `level`, in parallel.
    pub fn par_level_mut<T: Value>(
        &mut self,
        name: &str,
        level: u8,
        f: impl Fn(TileId, &mut Block<T>) + Sync,
    ) -> Result<(), TreeError> {
        let (topo, ch) = self.split_mut::<T>(name)?;
        topo.level(level)?;
        ch.levels[level as usize]
            .par_iter_mut()
            .enumerate()
            .for_each(|(i, b)| f(TileId::new(level, i as u32), b));
        Ok(())
    }

    /// Top-down: level by level from the coarsest, tiles of a level in parallel; `f` gets the
    /// parent tile's (already visited) values and the parent voxel.
    pub fn top_down<T: Value>(
        &mut self,
        name: &str,
        f: impl Fn(TileId, Option<(&Block<T>, u8)>, &mut Block<T>) + Sync,
    ) -> Result<(), TreeError> {
        let (topo, ch) = self.split_mut::<T>(name)?;
        for l in 0..topo.levels.len() {
            let level = &topo.levels[l];
            let (coarse, fine) = ch.levels.split_at_mut(l);
            let parent_level = coarse.last();
            fine[0].par_iter_mut().enumerate().for_each(|(i, b)| {
                let parent =
                    parent_level.map(|p| (&p[level.parent[i] as usize], level.parent_voxel[i]));
                f(TileId::new(l as u8, i as u32), parent, b)
            });
        }
        Ok(())
    }

    /// Bottom-up: level by level from the finest, tiles of a level in parallel; `f` gets read
    /// access to the tile's (already visited) child tiles.
    pub fn bottom_up<T: Value>(
        &mut self,
        name: &str,
        f: impl Fn(TileId, &ChildBlocks<'_, T>, &mut Block<T>) + Sync,
    ) -> Result<(), TreeError> {
        let (topo, ch) = self.split_mut::<T>(name)?;
        for l in (0..topo.levels.len()).rev() {
            let level = &topo.levels[l];
            let (coarse, fine) = ch.levels.split_at_mut(l + 1);
            let fine: &[Block<T>] = fine.first().map_or(&[], |v| v.as_slice());
            coarse[l].par_iter_mut().enumerate().for_each(|(i, b)| {
                let kids = ChildBlocks {
                    level,
                    tile: i as u32,
                    fine,
                };
                f(TileId::new(l as u8, i as u32), &kids, b)
            });
        }
        Ok(())
    }

    /// The haloed tile of `tile` for channel `name` (see [`build_halo`]).
    pub fn halo<T: Value>(
        &self,
        name: &str,
        tile: TileId,
        kind: Interp,
    ) -> Result<Halo<T>, TreeError> {
        let ch = self.channel::<T>(name)?;
        let mut h = Halo::new(ch.spec.background);
        build_halo(&self.topo, ch, tile, kind, &mut h)?;
        Ok(h)
    }

    /// For every tile of `level` in parallel: builds the haloed tile of `src` and lets `f`
    /// write the tile's values of `dst` (a stencil sweep that needs no knowledge of
    /// adaptivity). One halo buffer per worker, no allocation per tile.
    pub fn map_halo<S: Value, D: Value>(
        &mut self,
        src: &str,
        dst: &str,
        level: u8,
        kind: Interp,
        f: impl Fn(TileId, &Halo<S>, &mut Block<D>) + Sync,
    ) -> Result<(), TreeError> {
        let (topo, s, d) = self.split_pair::<S, D>(src, dst)?;
        topo.level(level)?;
        let bg = s.spec.background;
        d.levels[level as usize]
            .par_iter_mut()
            .enumerate()
            .for_each_init(
                || Box::new(Halo::new(bg)),
                |h, (i, b)| {
                    let id = TileId::new(level, i as u32);
                    build_halo(topo, s, id, kind, h).expect("tile index from the level itself");
                    f(id, h, b)
                },
            );
        Ok(())
    }
}
