//! Surface extraction: the zero set (or any iso value) of an `f32` level-set channel of the
//! tile tree as a watertight, outward-oriented triangle mesh ([`TriMesh`]).
//!
//! Marching tetrahedra on the Kuhn split (six tetrahedra around the main diagonal) of the dual
//! grid of the finest level: corners are the finest voxel centres, and every corner value is
//! the tree's level-`L` field at that lattice point (stored, or prolonged linearly from
//! coarser data), so the corner values form one global function and cells that share a face
//! see identical values. Vertices are welded by a global edge key, so the mesh is crack-free
//! across resolution jumps. See `docs/mesh.md`.
//!
//! ```
//! use floe::math::{DVec3, I64Vec3, Interp};
//! use floe::mesh::{extract_surface, MeshOptions};
//! use floe::tree::{ChannelSpec, Restriction, TileTree, TreeSpec};
//!
//! let spec = TreeSpec::new(DVec3::ZERO, 1.0, 2).unwrap();
//! let mut tree = TileTree::build(spec, &[I64Vec3::ZERO], |v| {
//!     (v.centre - DVec3::splat(2.5)).length() < 2.0
//! })
//! .unwrap();
//! tree.add_channel(ChannelSpec::new("phi", 1.0f32, Restriction::Mean, Interp::Linear))
//!     .unwrap();
//! tree.fill(|p| ((p - DVec3::splat(2.5)).length() - 1.0) as f32, "phi").unwrap();
//! let mesh = extract_surface(&tree, "phi", &MeshOptions::default()).unwrap();
//! assert!(!mesh.triangles.is_empty());
//! ```

use crate::io::TriMesh;
use crate::math::{
    floor_div3, pow5, prolongation_weights, voxel_index, voxel_local, DVec3, I64Vec3, Interp, Vec3,
    TILE,
};
use crate::tree::{build_halo, Channel, CoordHasher, Halo, TileId, TileTree, Topology, TreeError};
use rayon::prelude::*;
use std::collections::HashMap;
use std::fmt;
use std::hash::BuildHasherDefault;

/// Options of [`extract_surface`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MeshOptions {
    /// The level of φ to extract (0 for a level set).
    pub iso: f32,
    /// Per-vertex normals from central differences of the sampled field (along +∇φ).
    pub normals: bool,
}

impl Default for MeshOptions {
    fn default() -> Self {
        Self {
            iso: 0.0,
            normals: true,
        }
    }
}

/// What can go wrong in surface extraction.
#[derive(Clone, Debug, PartialEq)]
pub enum MeshError {
    /// A tree operation failed (missing channel, wrong channel type...).
    Tree(TreeError),
    /// A parameter is out of its valid range.
    BadParameter { name: &'static str, why: String },
}

impl fmt::Display for MeshError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Tree(e) => write!(f, "mesh: {e}"),
            Self::BadParameter { name, why } => write!(f, "mesh: parameter `{name}`: {why}"),
        }
    }
}

impl std::error::Error for MeshError {}

impl From<TreeError> for MeshError {
    fn from(e: TreeError) -> Self {
        Self::Tree(e)
    }
}

/// Edge key: twice the edge midpoint on the finest lattice (`2p + d` for the edge p → p + d,
/// d ∈ {0,1}³), unique per lattice edge.
type EdgeMap = HashMap<I64Vec3, u32, BuildHasherDefault<CoordHasher>>;

/// Corner offset of cube corner c (bit 0 = x, bit 1 = y, bit 2 = z).
#[inline]
fn corner(c: usize) -> I64Vec3 {
    I64Vec3::new((c & 1) as i64, (c >> 1 & 1) as i64, (c >> 2 & 1) as i64)
}

/// The Kuhn split: one tetrahedron per axis order, each a monotone path 0 → 7, so every edge
/// goes from a corner to a corner that dominates it and face diagonals agree between cubes.
const TETS: [[usize; 4]; 6] = [
    [0, 1, 3, 7],
    [0, 1, 5, 7],
    [0, 2, 3, 7],
    [0, 2, 6, 7],
    [0, 4, 5, 7],
    [0, 4, 6, 7],
];

/// +1 if the tetrahedron's vertex order is positively oriented, −1 otherwise.
fn tet_sign(t: &[usize; 4]) -> i64 {
    let a = corner(t[1]) - corner(t[0]);
    let b = corner(t[2]) - corner(t[0]);
    let c = corner(t[3]) - corner(t[0]);
    let d = a.x * (b.y * c.z - b.z * c.y) - a.y * (b.x * c.z - b.z * c.x)
        + a.z * (b.x * c.y - b.y * c.x);
    d.signum()
}

/// Parity (+1 even, −1 odd) of a permutation of 0..4.
fn parity(p: [usize; 4]) -> i64 {
    let mut inv = 0;
    for i in 0..4 {
        for j in i + 1..4 {
            if p[i] > p[j] {
                inv += 1;
            }
        }
    }
    if inv % 2 == 0 {
        1
    } else {
        -1
    }
}

/// The triangles of one work unit, indexed into its own vertex list (in insertion order).
#[derive(Default)]
struct Patch {
    keys: Vec<I64Vec3>,
    positions: Vec<DVec3>,
    triangles: Vec<[u32; 3]>,
    map: EdgeMap,
}

impl Patch {
    /// Local index of the vertex on lattice edge a → b (a dominated by b).
    fn vertex(&mut self, spec: &Lattice, a: I64Vec3, fa: f32, b: I64Vec3, fb: f32) -> u32 {
        let key = a + b;
        if let Some(&i) = self.map.get(&key) {
            return i;
        }
        // Computed from the canonical (low → high) edge so every cell gives the same point.
        let t = (fa as f64 / (fa as f64 - fb as f64)).clamp(0.0, 1.0);
        let p = spec.point(a).lerp(spec.point(b), t);
        let i = self.keys.len() as u32;
        self.keys.push(key);
        self.positions.push(p);
        self.map.insert(key, i);
        i
    }

    /// Triangulates the cell with minimum corner `m` and corner values `f` (iso subtracted).
    fn cell(&mut self, lat: &Lattice, m: I64Vec3, f: &[f32; 8]) {
        let inside = |c: usize| f[c] < 0.0;
        let n_in = (0..8).filter(|&c| inside(c)).count();
        if n_in == 0 || n_in == 8 {
            return;
        }
        for (ti, t) in TETS.iter().enumerate() {
            let mask: Vec<usize> = (0..4).filter(|&i| inside(t[i])).collect();
            let k = mask.len();
            if k == 0 || k == 4 {
                continue;
            }
            // Order the four local vertices: inside ones first (or the lone outside one first).
            let mut perm = [0usize; 4];
            let mut n = 0;
            let first_in = k != 3;
            for want in [first_in, !first_in] {
                for (i, &c) in t.iter().enumerate() {
                    if inside(c) == want {
                        perm[n] = i;
                        n += 1;
                    }
                }
            }
            let s = lat.signs[ti] * parity(perm);
            let mut e = |i: usize, j: usize| {
                let (ci, cj) = (t[perm[i]], t[perm[j]]);
                // Monotone path: the corner with fewer bits is dominated by the other.
                let (lo, hi) = if ci & cj == ci { (ci, cj) } else { (cj, ci) };
                self.vertex(lat, m + corner(lo), f[lo], m + corner(hi), f[hi])
            };
            match k {
                1 | 3 => {
                    let (a, b, c) = (e(0, 1), e(0, 2), e(0, 3));
                    // Away from vertex 0 for positive orientation; outward means away from an
                    // inside vertex 0 (k = 1) and towards an outside vertex 0 (k = 3).
                    let out = if k == 1 { s } else { -s };
                    self.push(a, b, c, out);
                }
                _ => {
                    let (ik, il, jl, jk) = (e(0, 2), e(0, 3), e(1, 3), e(1, 2));
                    self.push(ik, il, jl, s);
                    self.push(ik, jl, jk, s);
                }
            }
        }
    }

    fn push(&mut self, a: u32, b: u32, c: u32, sign: i64) {
        if a == b || b == c || a == c {
            return;
        }
        self.triangles
            .push(if sign > 0 { [a, b, c] } else { [a, c, b] });
    }
}

/// The finest level's voxel-centre lattice.
struct Lattice {
    origin: DVec3,
    h: f64,
    signs: [i64; 6],
}

impl Lattice {
    #[inline]
    fn point(&self, p: I64Vec3) -> DVec3 {
        self.origin + (p.as_dvec3() + DVec3::splat(0.5)) * self.h
    }
}

/// Extracts the `opts.iso` level of the `f32` channel `name` as a watertight triangle mesh
/// oriented along +∇φ (outward for a level set negative inside). Only cells near the level
/// set are visited: the finest tiles and the coarser leaf voxels whose neighbourhood changes
/// sign or lies within a few voxels of the iso value. The output is identical at any thread
/// count. An iso value never crossed gives an empty mesh.
pub fn extract_surface(
    tree: &TileTree,
    name: &str,
    opts: &MeshOptions,
) -> Result<TriMesh, MeshError> {
    if !opts.iso.is_finite() {
        return Err(MeshError::BadParameter {
            name: "iso",
            why: format!("must be finite, got {}", opts.iso),
        });
    }
    let ch = tree.channel::<f32>(name)?;
    let topo = tree.topology();
    let Some(finest) = (0..topo.num_levels()).rev().find(|&l| topo.tiles_at(l) > 0) else {
        return Ok(empty(opts));
    };
    let spec = *topo.spec();
    let lat = Lattice {
        origin: spec.origin,
        h: spec.voxel_size(finest),
        signs: TETS.map(|t| tet_sign(&t)),
    };
    let iso = opts.iso;
    let bg = ch.spec.background;

    // Finest tiles: each owns the cells with a corner in it whose first such corner (in
    // corner order) lies in it; the halo holds every corner those cells need.
    let fine: Vec<Patch> = (0..topo.tiles_at(finest) as u32)
        .into_par_iter()
        .map_init(
            || Box::new(Halo::new(bg)),
            |h, i| {
                let id = TileId::new(finest, i);
                build_halo(topo, ch, id, Interp::Linear, h).expect("tile of the level itself");
                let tc = topo.tile_coord(id).expect("tile of the level itself");
                fine_tile(topo, &lat, finest, tc, h, iso)
            },
        )
        .collect();

    // Coarser leaf voxels near the level set: their footprint's cells with no corner in a
    // finest tile.
    let mut coarse_units = Vec::new();
    for l in 0..finest {
        let units: Vec<Vec<(u8, I64Vec3)>> = (0..topo.tiles_at(l) as u32)
            .into_par_iter()
            .map_init(
                || tree.accessor::<f32>(name).expect("channel checked"),
                |acc, i| {
                    let id = TileId::new(l, i);
                    let mask = topo.child_mask(id).expect("tile of the level itself");
                    let o = topo
                        .tile_origin_voxel(id)
                        .expect("tile of the level itself");
                    let margin = 3f64.sqrt() * spec.voxel_size(l);
                    let mut out = Vec::new();
                    for vi in 0..125 {
                        if mask >> vi & 1 == 1 {
                            continue;
                        }
                        let v = o + voxel_local(vi);
                        if near_surface(acc, l, v, iso, margin) {
                            out.push((l, v));
                        }
                    }
                    out
                },
            )
            .collect();
        coarse_units.extend(units.into_iter().flatten());
    }
    let coarse: Vec<Patch> = coarse_units
        .par_iter()
        .map_init(
            || tree.accessor::<f32>(name).expect("channel checked"),
            |acc, &(l, v)| coarse_voxel(ch, topo, &lat, finest, l, v, acc, iso),
        )
        .collect();

    // Fixed-order merge: units in order, vertices in first-use order.
    let mut map = EdgeMap::default();
    let mut positions: Vec<DVec3> = Vec::new();
    let mut triangles = Vec::new();
    let mut remap = Vec::new();
    for p in fine.iter().chain(coarse.iter()) {
        remap.clear();
        for (k, x) in p.keys.iter().zip(&p.positions) {
            let n = positions.len() as u32;
            let g = *map.entry(*k).or_insert(n);
            if g == n {
                positions.push(*x);
            }
            remap.push(g);
        }
        triangles.extend(p.triangles.iter().map(|t| {
            [
                remap[t[0] as usize],
                remap[t[1] as usize],
                remap[t[2] as usize],
            ]
        }));
    }

    let normals = if opts.normals {
        let h = lat.h;
        Some(
            positions
                .par_iter()
                .map_init(
                    || tree.accessor::<f32>(name).expect("channel checked"),
                    |acc, &p| {
                        let mut g = DVec3::ZERO;
                        for a in 0..3 {
                            let mut e = DVec3::ZERO;
                            e[a] = h;
                            g[a] = (acc.sample(p + e, Interp::Linear) as f64
                                - acc.sample(p - e, Interp::Linear) as f64)
                                / (2.0 * h);
                        }
                        g.normalize_or_zero().as_vec3()
                    },
                )
                .collect(),
        )
    } else {
        None
    };
    Ok(TriMesh {
        positions: positions.iter().map(|p| p.as_vec3()).collect::<Vec<Vec3>>(),
        normals,
        triangles,
    })
}

fn empty(opts: &MeshOptions) -> TriMesh {
    TriMesh {
        positions: Vec::new(),
        normals: opts.normals.then(Vec::new),
        triangles: Vec::new(),
    }
}

/// Can the finest cells in the footprint of leaf voxel `v` at level `l` (and one cell beyond)
/// cross the iso value? Yes when its 3³ neighbourhood changes sign, or its value is within
/// `margin` (a Lipschitz bound for a distance-like φ over the footprint) of the iso value.
fn near_surface(
    acc: &mut crate::tree::Accessor<'_, f32>,
    l: u8,
    v: I64Vec3,
    iso: f32,
    margin: f64,
) -> bool {
    let c = acc.value_at(l, v, Interp::Linear) - iso;
    if (c.abs() as f64) <= margin {
        return true;
    }
    for z in -1..=1 {
        for y in -1..=1 {
            for x in -1..=1 {
                let f = acc.value_at(l, v + I64Vec3::new(x, y, z), Interp::Linear) - iso;
                if (f < 0.0) != (c < 0.0) {
                    return true;
                }
            }
        }
    }
    false
}

fn fine_tile(
    topo: &Topology,
    lat: &Lattice,
    finest: u8,
    tc: I64Vec3,
    h: &Halo<f32>,
    iso: f32,
) -> Patch {
    let mut patch = Patch::default();
    let o = tc * TILE;
    let mut f = [0f32; 8];
    for z in -1..5i64 {
        for y in -1..5i64 {
            for x in -1..5i64 {
                let l = I64Vec3::new(x, y, z);
                if l.min_element() < 0 && !owns(topo, finest, tc, o + l) {
                    continue;
                }
                for (c, fc) in f.iter_mut().enumerate() {
                    let q = l + corner(c);
                    *fc = h.get(q.x as i32, q.y as i32, q.z as i32) - iso;
                }
                patch.cell(lat, o + l, &f);
            }
        }
    }
    patch
}

/// Is tile `tc` the first finest tile (in corner order) holding a corner of cell `m`?
fn owns(topo: &Topology, finest: u8, tc: I64Vec3, m: I64Vec3) -> bool {
    for c in 0..8 {
        let t = floor_div3(m + corner(c), TILE);
        if t == tc {
            return true;
        }
        if topo.find_tile(finest, t).is_some() {
            return false;
        }
    }
    false
}

/// The level-`k` field (`Accessor::value_at(k, p, Linear)`, bit for bit) on the box
/// `lo..=hi` of level-`k` voxels, for boxes in or next to the footprint of a level-`l` leaf:
/// stored values where a level-`k` tile exists, otherwise the linear prolongation of the
/// level-`k − 1` box around it (computed once for the whole box), and `value_at` at level `l`
/// itself. This replaces one recursive `value_at` per footprint corner (8 coarser lookups per
/// level, each a hash) by one pass per level.
struct FieldBox {
    lo: I64Vec3,
    dim: I64Vec3,
    vals: Vec<f32>,
}

impl FieldBox {
    #[inline]
    fn get(&self, p: I64Vec3) -> f32 {
        let r = p - self.lo;
        self.vals[((r.z * self.dim.y + r.y) * self.dim.x + r.x) as usize]
    }

    fn new(
        ch: &Channel<f32>,
        topo: &Topology,
        acc: &mut crate::tree::Accessor<'_, f32>,
        l: u8,
        k: u8,
        lo: I64Vec3,
        hi: I64Vec3,
    ) -> Self {
        let dim = hi - lo + I64Vec3::ONE;
        let mut vals = Vec::with_capacity((dim.x * dim.y * dim.z) as usize);
        if k == l {
            for z in lo.z..=hi.z {
                for y in lo.y..=hi.y {
                    for x in lo.x..=hi.x {
                        vals.push(acc.value_at(l, I64Vec3::new(x, y, z), Interp::Linear));
                    }
                }
            }
            return Self { lo, dim, vals };
        }
        let (tlo, thi) = (floor_div3(lo, TILE), floor_div3(hi, TILE));
        let parent = Self::new(
            ch,
            topo,
            acc,
            l,
            k - 1,
            tlo - I64Vec3::ONE,
            thi + I64Vec3::ONE,
        );
        let tdim = thi - tlo + I64Vec3::ONE;
        let mut tiles = Vec::with_capacity((tdim.x * tdim.y * tdim.z) as usize);
        for z in tlo.z..=thi.z {
            for y in tlo.y..=thi.y {
                for x in tlo.x..=thi.x {
                    tiles.push(topo.find_tile(k, I64Vec3::new(x, y, z)).map(|t| t.index));
                }
            }
        }
        let level = ch.level(k);
        for z in lo.z..=hi.z {
            for y in lo.y..=hi.y {
                for x in lo.x..=hi.x {
                    let p = I64Vec3::new(x, y, z);
                    let tc = floor_div3(p, TILE);
                    let r = tc - tlo;
                    let s = p - tc * TILE;
                    vals.push(
                        match tiles[((r.z * tdim.y + r.y) * tdim.x + r.x) as usize] {
                            Some(i) => level[i as usize][voxel_index(s.x, s.y, s.z)],
                            None => prolong_linear(s, |d| parent.get(tc + d)),
                        },
                    );
                }
            }
        }
        Self { lo, dim, vals }
    }
}

/// The linear prolongation of `tree::halo` (same weights, same order of operations, so the
/// same bits): fine voxel at local position `s` from the 3³ coarse values around its parent.
#[inline]
fn prolong_linear(s: I64Vec3, get: impl Fn(I64Vec3) -> f32) -> f32 {
    let wx = prolongation_weights(Interp::Linear, s.x as usize);
    let wy = prolongation_weights(Interp::Linear, s.y as usize);
    let wz = prolongation_weights(Interp::Linear, s.z as usize);
    let mut a = 0.0f32;
    for (k, &z) in wz.iter().enumerate() {
        if z == 0.0 {
            continue;
        }
        for (j, &y) in wy.iter().enumerate() {
            if y == 0.0 {
                continue;
            }
            for (i, &x) in wx.iter().enumerate() {
                if x == 0.0 {
                    continue;
                }
                let d = I64Vec3::new(i as i64 - 1, j as i64 - 1, k as i64 - 1);
                a += z * y * x * get(d);
            }
        }
    }
    a
}

#[allow(clippy::too_many_arguments)]
fn coarse_voxel(
    ch: &Channel<f32>,
    topo: &Topology,
    lat: &Lattice,
    finest: u8,
    l: u8,
    v: I64Vec3,
    acc: &mut crate::tree::Accessor<'_, f32>,
    iso: f32,
) -> Patch {
    let mut patch = Patch::default();
    let n = pow5((finest - l) as u32);
    let o = v * n;
    // Every lattice corner of the footprint (plus one layer), prolonged level by level once.
    let field = FieldBox::new(ch, topo, acc, l, finest, o, o + I64Vec3::splat(n));
    let (mut below, mut above) = (false, false);
    for &x in &field.vals {
        let inside = x - iso < 0.0;
        below |= inside;
        above |= !inside;
    }
    if !(below && above) {
        return patch;
    }
    // Only the corners of the upper layer can lie in a finest tile (the leaf's own footprint
    // holds none); a tile table over that layer replaces a hash per corner.
    let (tlo, thi) = (floor_div3(o, TILE), floor_div3(o + I64Vec3::splat(n), TILE));
    let tdim = thi - tlo + I64Vec3::ONE;
    let mut fine_tiles = Vec::with_capacity((tdim.x * tdim.y * tdim.z) as usize);
    for z in tlo.z..=thi.z {
        for y in tlo.y..=thi.y {
            for x in tlo.x..=thi.x {
                fine_tiles.push(topo.find_tile(finest, I64Vec3::new(x, y, z)).is_some());
            }
        }
    }
    let in_fine = |p: I64Vec3| {
        let r = floor_div3(p, TILE) - tlo;
        fine_tiles[((r.z * tdim.y + r.y) * tdim.x + r.x) as usize]
    };
    let mut f = [0f32; 8];
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                let m = o + I64Vec3::new(x, y, z);
                let boundary = x == n - 1 || y == n - 1 || z == n - 1;
                if boundary && (0..8).any(|c| in_fine(m + corner(c))) {
                    continue;
                }
                for (c, fc) in f.iter_mut().enumerate() {
                    *fc = field.get(m + corner(c)) - iso;
                }
                patch.cell(lat, m, &f);
            }
        }
    }
    patch
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tree::{ChannelSpec, Restriction, TreeSpec};

    /// The footprint fields equal `value_at` bit for bit on coarse leaves of levels 1 and 2 of
    /// a 4-level narrow band (next to finer tiles, so level 1's boxes mix stored level-2 values
    /// of refined neighbours with prolonged ones), which is what keeps the corner values one
    /// global function. (Level 0's 126³ footprints would make the test slow.)
    #[test]
    fn footprint_field_is_value_at() {
        let spec = TreeSpec::new(DVec3::ZERO, 1.0, 4).unwrap();
        let roots: Vec<I64Vec3> = (0..8)
            .map(|i| I64Vec3::new(i & 1, i >> 1 & 1, i >> 2 & 1))
            .collect();
        let c = DVec3::new(5.1, 4.9, 5.2);
        let sdf = move |p: DVec3| (p - c).length() - 2.7;
        let tree = {
            let mut t =
                TileTree::build(spec, &roots, |v| sdf(v.centre).abs() < 1.1 * v.size).unwrap();
            t.add_channel(ChannelSpec::new(
                "phi",
                3.0f32,
                Restriction::Mean,
                Interp::Linear,
            ))
            .unwrap();
            t.fill(|p| (sdf(p) + 0.01 * (7.0 * p.x).sin()) as f32, "phi")
                .unwrap();
            t.restrict::<f32>("phi").unwrap();
            t
        };
        let topo = tree.topology();
        let ch = tree.channel::<f32>("phi").unwrap();
        let finest = 3;
        let mut acc = tree.accessor::<f32>("phi").unwrap();
        let mut reference = tree.accessor::<f32>("phi").unwrap();
        let mut checked = [0usize; 3];
        for l in 1..finest {
            for id in topo.level_tiles(l) {
                let mask = topo.child_mask(id).unwrap();
                let o = topo.tile_origin_voxel(id).unwrap();
                for vi in (0..125).filter(|&vi| mask >> vi & 1 == 0) {
                    if checked[l as usize] >= 150 {
                        break;
                    }
                    let v = o + voxel_local(vi);
                    let margin = 3f64.sqrt() * spec.voxel_size(l);
                    // Leaves next to a refined voxel or near the surface, as the mesher visits.
                    if !near_surface(&mut acc, l, v, 0.0, margin)
                        && topo.near_finer(id).unwrap() >> vi & 1 == 0
                    {
                        continue;
                    }
                    let n = pow5((finest - l) as u32);
                    let lo = v * n;
                    let hi = lo + I64Vec3::splat(n);
                    let field = FieldBox::new(ch, topo, &mut acc, l, finest, lo, hi);
                    for z in lo.z..=hi.z {
                        for y in lo.y..=hi.y {
                            for x in lo.x..=hi.x {
                                let p = I64Vec3::new(x, y, z);
                                let want = reference.value_at(finest, p, Interp::Linear);
                                assert_eq!(
                                    field.get(p).to_bits(),
                                    want.to_bits(),
                                    "level {l} leaf {v} corner {p}"
                                );
                            }
                        }
                    }
                    checked[l as usize] += 1;
                }
            }
        }
        assert!(checked[1..].iter().all(|&c| c >= 150), "{checked:?}");
    }
}
