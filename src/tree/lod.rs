//! Level of detail: restriction (children → parent voxel, bottom-up) and prolongation
//! (parent → children, top-down), both parallel over the tiles of a level.

use super::halo::{gather_parent_stencil, prolong_stencil};
use super::topology::{neighbor_slot, Topology};
use super::{AnyChannel, Block, Channel, TileId, TileTree, TreeError, Value};
use crate::math::{voxel_local, Interp, TILE_VOXELS};
use rayon::prelude::*;

/// Restricts every refined voxel of `ch` from its child tile, finest level first.
pub(crate) fn restrict_channel<T: Value>(topo: &Topology, ch: &mut Channel<T>) {
    let rule = ch.spec.restriction;
    for l in (0..topo.levels.len().saturating_sub(1)).rev() {
        let level = &topo.levels[l];
        let (coarse, fine) = ch.levels.split_at_mut(l + 1);
        let fine = &fine[0];
        coarse[l].par_iter_mut().enumerate().for_each(|(t, block)| {
            let mut m = level.child_mask[t];
            let mut c = level.first_child[t] as usize;
            while m != 0 {
                let v = m.trailing_zeros() as usize;
                block[v] = T::restrict(rule, &fine[c]);
                c += 1;
                m &= m - 1;
            }
        });
    }
}

/// Values of a child tile by prolongation of its parent's 3³ stencil.
pub(crate) fn prolong_block<T: Value>(
    topo: &Topology,
    data: &[Vec<Block<T>>],
    background: T,
    tile: TileId,
    kind: Interp,
) -> Block<T> {
    let mut stencil = [background; 27];
    gather_parent_stencil(topo, data, background, tile, kind, &mut stencil);
    let mut out = [background; TILE_VOXELS];
    for (v, o) in out.iter_mut().enumerate() {
        *o = prolong_stencil(kind, voxel_local(v), |d| stencil[neighbor_slot(d)]);
    }
    out
}

/// Prolongs tiles of levels ≥ 1 top-down; `only(tile)` selects which tiles are overwritten.
pub(crate) fn prolong_channel<T: Value>(
    topo: &Topology,
    ch: &mut Channel<T>,
    only: &(dyn Fn(TileId) -> bool + Sync),
) {
    let kind = ch.spec.prolongation;
    let bg = ch.spec.background;
    for l in 1..topo.levels.len() {
        let (coarse, fine) = ch.levels.split_at_mut(l);
        let coarse: &[Vec<Block<T>>] = coarse;
        fine[0].par_iter_mut().enumerate().for_each(|(i, block)| {
            let id = TileId::new(l as u8, i as u32);
            if only(id) {
                *block = prolong_block(topo, coarse, bg, id, kind);
            }
        });
    }
}

fn with_channel(c: &mut AnyChannel, topo: &Topology, restrict: bool) {
    fn go<T: Value>(topo: &Topology, ch: &mut Channel<T>, restrict: bool) {
        if restrict {
            restrict_channel(topo, ch)
        } else {
            prolong_channel(topo, ch, &|_| true)
        }
    }
    match c {
        AnyChannel::F32(ch) => go(topo, ch, restrict),
        AnyChannel::Vec3(ch) => go(topo, ch, restrict),
        AnyChannel::U8(ch) => go(topo, ch, restrict),
    }
}

impl TileTree {
    /// Restriction of one channel: every refined voxel gets the channel's restriction of its
    /// child tile, bottom-up, in parallel per level.
    pub fn restrict<T: Value>(&mut self, name: &str) -> Result<(), TreeError> {
        let (topo, ch) = self.split_mut::<T>(name)?;
        restrict_channel(topo, ch);
        Ok(())
    }
    /// Prolongation of one channel: every tile of level ≥ 1 gets its parent's values by the
    /// channel's prolongation rule, top-down, in parallel per level.
    pub fn prolong<T: Value>(&mut self, name: &str) -> Result<(), TreeError> {
        let (topo, ch) = self.split_mut::<T>(name)?;
        prolong_channel(topo, ch, &|_| true);
        Ok(())
    }
    /// Restriction of all channels.
    pub fn restrict_all(&mut self) {
        let topo = &self.topo;
        for c in self.channels.iter_mut() {
            with_channel(c, topo, true);
        }
    }
    /// Prolongation of all channels.
    pub fn prolong_all(&mut self) {
        let topo = &self.topo;
        for c in self.channels.iter_mut() {
            with_channel(c, topo, false);
        }
    }
}
