//! Cell lookups shared by the PDE discretisations: the voxel at a global coordinate near a
//! known tile (through the precomputed neighbour table, no hashing in the common case), and
//! the leaf that covers a position across a resolution jump.

use crate::math::{floor_div3, voxel_index, I64Vec3, TILE};
use crate::tree::{neighbor_slot, TileId, Topology, NONE};

/// The voxel with global integer coordinate `g` at the level of `hint`, looked up from the
/// neighbour table of `hint` when it lies in a 26-neighbour tile (a hash lookup otherwise).
/// `None` when no tile of that level holds `g`.
#[inline]
pub fn voxel_near(topo: &Topology, hint: TileId, g: I64Vec3) -> Option<(TileId, u8)> {
    let tc = floor_div3(g, TILE);
    let origin = topo.tile_coord(hint).ok()?;
    let d = tc - origin;
    let tile = if d.abs().max_element() <= 1 {
        let n = topo.neighbors(hint).ok()?[neighbor_slot(d)];
        if n == NONE {
            return None;
        }
        TileId::new(hint.level, n)
    } else {
        topo.find_tile(hint.level, tc)?
    };
    let l = g - tc * TILE;
    Some((tile, voxel_index(l.x, l.y, l.z) as u8))
}

/// What holds a level-l position next to a level-l tile.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cover {
    /// A level-l voxel exists there (leaf or refined).
    Same {
        tile: TileId,
        voxel: u8,
        refined: bool,
    },
    /// No level-l voxel: the level-(l−1) voxel covering the position (a leaf in a graded
    /// tree).
    Coarser { tile: TileId, voxel: u8 },
    /// Outside the allocated domain.
    Outside,
}

/// The cover of level-`hint.level` coordinate `g` (see [`Cover`]).
pub fn cover(topo: &Topology, hint: TileId, g: I64Vec3) -> Cover {
    if let Some((tile, voxel)) = voxel_near(topo, hint, g) {
        let refined = topo.child_mask(tile).unwrap_or(0) >> voxel & 1 == 1;
        return Cover::Same {
            tile,
            voxel,
            refined,
        };
    }
    let Ok(Some((parent, _))) = topo.parent(hint) else {
        return Cover::Outside;
    };
    match voxel_near(topo, parent, floor_div3(g, TILE)) {
        Some((tile, voxel)) => Cover::Coarser { tile, voxel },
        None => Cover::Outside,
    }
}

/// Global integer coordinate of local voxel `voxel` of `tile`.
#[inline]
pub fn voxel_coord(topo: &Topology, tile: TileId, voxel: u8) -> I64Vec3 {
    topo.tile_origin_voxel(tile).unwrap_or(I64Vec3::ZERO) + crate::math::voxel_local(voxel as usize)
}
