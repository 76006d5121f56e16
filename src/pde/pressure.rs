//! Pressure projection on the tile tree: the variational (Gᵀ W G) Poisson discretisation with
//! interpolated coarse values across resolution jumps, ghost-fluid free surfaces and cut-cell
//! solids, assembled as segmented matrices and solved by AMG-preconditioned CG.
//!
//! The derivation and the measured orders are in `docs/numerical-methods.md`. In short:
//! unknowns are the pressures at liquid leaf voxel centres; every face that touches a liquid
//! voxel is a row of the face-to-cell operator `B`, whose row `β_f` is the value stencil of
//! the lower side minus that of the upper side (a same-level side is its unknown; a coarse side
//! across a jump is the coarse pressure interpolated to the fine face's lateral position; an air
//! side is the ghost value 0). The gradient on a face is `−c_f β_f·p`, the divergence of a cell
//! is `(Bᵀ (A F u))` and the matrix is `A = Bᵀ diag(A_f F_f c_f) B` — symmetric positive
//! semi-definite by construction, positive definite once a Dirichlet (air) face touches every
//! liquid component.

use super::cells::{cover, voxel_coord, voxel_near, Cover};
use super::error::{check_faces, PdeError};
use super::rows::{Col, RowMajor};
use crate::math::{
    floor_div, floor_div3, voxel_index, DVec3, I64Vec3, Interp, HALO, HALO_VOXELS, TILE,
    TILE_VOXELS,
};
use crate::sparse::{
    pcg, AmgOptions, AmgPreconditioner, BlockPartition, Jacobi, PcgOptions, SegmentedMatrix,
    SolveReport, TreePartition,
};
use crate::tree::face::{face_centre, face_index, face_local, owns_upper, FaceChannel};
use crate::tree::{neighbor_slot, Accessor, Channel, TileId, TileTree, Topology, NONE};
use rayon::prelude::*;
use std::time::Instant;

/// One pressure projection's input: the tree, its channels and the physical constants.
#[derive(Clone, Copy)]
pub struct PressureProblem<'a> {
    pub tree: &'a TileTree,
    /// f32 channel of the liquid level set (negative in the liquid).
    pub liquid_phi: &'a str,
    /// Optional f32 channel of the solid level set (negative inside solids).
    pub solid_phi: Option<&'a str>,
    /// Optional velocity of the solids on the faces (same layout as the velocity); zero when
    /// absent. Faces closed by a solid take this velocity; partly open faces see it through
    /// their closed fraction.
    pub solid_velocity: Option<&'a FaceChannel>,
    /// Liquid density (kg/m³).
    pub density: f64,
    /// Time step (s).
    pub dt: f64,
    /// Target divergence (1/s) of every liquid voxel after the projection: 0 for
    /// incompressible flow. The liquid step's volume control sets it to undo volume drift
    /// (`−(V − V₀) / (V₀ τ)`: the liquid expands or contracts uniformly).
    pub expansion: f64,
    /// Optional f32 channel of a per-voxel target divergence (1/s), added to `expansion` in
    /// every liquid voxel: the liquid step's density control asks voxels whose particles are
    /// packed closer than the target for the divergence that spreads them.
    pub expansion_channel: Option<&'a str>,
    /// Optional f32 channel of a pressure (Pa) to start CG from when
    /// [`PressureOptions::warm_start`] is on, such as the previous step's (the liquid step
    /// keeps it in a tree channel, which refinement resamples like the others). CG's
    /// tolerance is relative to `|b|`, so a guess close to the solution saves iterations; it
    /// is read at the unknowns only, scaled to the unknown `p · dt / ρ` of this step.
    pub initial_pressure: Option<&'a str>,
}

/// Which preconditioner the conjugate gradients use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PressurePreconditioner {
    /// Aggregation multigrid V-cycle (`sparse::AmgPreconditioner`), the default: plain
    /// aggregation with over-correction (`AmgOptions::plain_over_corrected`): 2.5-3× faster
    /// than smoothed aggregation on a pool, a few percent on the 128³ dam-break block, whose
    /// walls double its iterations (docs/sparse.md, docs/liquid-step.md "Speed").
    Amg,
    /// Diagonal scaling (cheap setup, many more iterations).
    Jacobi,
}

/// Solver settings of the projection.
#[derive(Clone, Copy, Debug)]
pub struct PressureOptions {
    /// Relative residual `‖b − A p‖ / ‖b‖` at which CG stops.
    pub rel_tol: f64,
    /// CG iteration cap (reaching it is a [`PdeError::Solver`]).
    pub max_iter: usize,
    /// Smallest ghost-fluid interface fraction θ (keeps `1/θ` bounded; 0 < θ_min ≤ 1).
    pub theta_min: f64,
    pub preconditioner: PressurePreconditioner,
    /// Across a resolution jump, interpolate the coarse pressures to each fine face's lateral
    /// position (true, the default: consistent in ∇p), or take the coarse voxel's own value
    /// (false: the plain Losasso et al. 2004 coupling, kept for comparison).
    pub jump_interpolation: bool,
    /// Start CG from the problem's [`PressureProblem::initial_pressure`] when it names one
    /// (true, the default), or from zero (false).
    pub warm_start: bool,
}

impl Default for PressureOptions {
    fn default() -> Self {
        Self {
            rel_tol: 1e-6,
            max_iter: 500,
            theta_min: 0.01,
            preconditioner: PressurePreconditioner::Amg,
            jump_interpolation: true,
            warm_start: true,
        }
    }
}

/// What one projection did.
#[derive(Clone, Debug)]
pub struct PressureReport {
    /// Pressure unknowns (liquid leaf voxels).
    pub unknowns: usize,
    /// Non-zeros of the pressure matrix.
    pub nonzeros: usize,
    /// Faces in the system (rows of the face operator).
    pub faces: usize,
    pub iterations: usize,
    pub relative_residual: f64,
    /// Largest |discrete divergence per unit volume − expansion| (1/s) over liquid voxels,
    /// before and after the projection.
    pub max_divergence_before: f64,
    pub max_divergence_after: f64,
    pub assembly_seconds: f64,
    pub solve_seconds: f64,
    /// Pressure (Pa) per unknown, in the order of `partition`.
    pub pressure: Vec<f32>,
    /// The unknowns: `partition.scatter(&pressure, channel)` writes them into an f32 channel.
    pub partition: TreePartition,
    /// The faces the projection closed (set to the solids' velocity), as (tile, face slot):
    /// a FLIP update takes its velocity change there as zero (the solid's velocity is imposed,
    /// not a change of the liquid's).
    pub closed: Vec<(TileId, u16)>,
}

/// How a face of the system is coupled.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FaceKind {
    /// Liquid on both sides.
    Liquid,
    /// Liquid on one side, air on the other (ghost-fluid Dirichlet).
    Surface,
    /// Closed by a solid or the domain boundary: it carries the solid's velocity.
    Closed,
}

/// One face of the system (a row of the face operator).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FaceRow {
    /// The tile whose face slot holds the value (the finer side across a jump).
    pub tile: TileId,
    /// Index in the tile's `FaceBlock`.
    pub slot: u16,
    pub kind: FaceKind,
    /// Face area (m²).
    pub area: f64,
    /// Open (non-solid) fraction of the face.
    pub fraction: f64,
    /// `c_f`: 1 / (distance between the two pressure samples, times θ at the surface).
    pub coefficient: f64,
}

impl FaceRow {
    /// Axis of the face normal.
    pub fn axis(&self) -> usize {
        face_local(self.slot as usize).0
    }

    /// World position of the face centre.
    pub fn centre(&self, topo: &Topology) -> DVec3 {
        let (axis, c) = face_local(self.slot as usize);
        let g = topo.tile_origin_voxel(self.tile).unwrap_or(I64Vec3::ZERO) + c;
        face_centre(topo.spec(), self.tile.level, axis, g)
    }
}

/// The assembled discretisation of one tree state: unknowns, face rows and operators.
pub struct PressureSystem {
    partition: TreePartition,
    faces: BlockPartition,
    rows: Vec<FaceRow>,
    /// Face-to-cell operator (faces × unknowns): row f is `β_f`.
    b: SegmentedMatrix<f64>,
    bt: SegmentedMatrix<f64>,
    a: SegmentedMatrix<f64>,
    volume: Vec<f64>,
    /// Global index of the first tile of every level.
    level_first: Vec<usize>,
}

/// Face blocks per tile: the lower faces of each axis (slots 0..=4, 125 each), then the
/// owned upper boundary faces of all axes (slot 5, at most 75).
const FACE_BLOCKS_PER_TILE: usize = 4;

/// The face rows of one tile in the order of its face blocks, with their stencils packed
/// (a fixed-size stencil per row made the rows of a 128³ block 140 MB to write and copy).
#[derive(Default)]
struct TileRows {
    rows: Vec<FaceRow>,
    /// Rows per face block.
    counts: [usize; FACE_BLOCKS_PER_TILE],
    /// Stencil entries per row; the entries of all rows, in row order.
    lens: Vec<u8>,
    stencils: Vec<(Col, f64)>,
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum SideKind {
    Liquid,
    Air,
    Closed,
}

/// One side of a face: its kind, φ at its pressure sample and its value stencil.
#[derive(Clone, Copy)]
struct Side {
    kind: SideKind,
    phi: f64,
    coarse: bool,
    len: u8,
    stencil: [(Col, f64); 5],
}

impl Side {
    fn closed() -> Self {
        Self {
            kind: SideKind::Closed,
            phi: 0.0,
            coarse: false,
            len: 0,
            stencil: [((0, 0), 0.0); 5],
        }
    }
    fn push(&mut self, unknown: Col, w: f64) {
        self.stencil[self.len as usize] = (unknown, w);
        self.len += 1;
    }
}

/// The solid level set on the 7³ voxels around one tile at its level (its own and a one-voxel
/// layer of its same-level neighbours), gathered once per tile, so that the faces far from
/// every solid skip the open fraction's four interpolated samples, which are most of the
/// assembly's time (docs/liquid-step.md "Speed").
///
/// A face whose two sides are same-level leaves with no refined 26-neighbour is sampled by
/// [`Accessor::sample`] at this level, from the 2×3×3 voxels around it (the two sides times
/// their lateral neighbours): the sample is their blend with non-negative weights summing to
/// 1, so when all of them are at least `3h/8` (`h/4` would do; the margin covers the blend's
/// rounding) every quarter's `1/2 + φ/(h/2)` exceeds 1 and the fraction is exactly 1, the
/// value the samples would give.
struct SolidHalo {
    /// φ of the solid per halo voxel; NaN where the neighbour tile is absent at this level
    /// (so that no comparison passes there).
    phi: [f32; HALO_VOXELS],
    /// Halo voxels that are leaves sampled at this level: present, with no refined
    /// 26-neighbour.
    flat: [bool; HALO_VOXELS],
    /// Every halo voxel is flat and open by at least `3h/8`: every face of the tile is open.
    all_open: bool,
    /// `3h/8`.
    open: f64,
}

impl SolidHalo {
    fn new(topo: &Topology, solid: &Channel<f32>, tile: TileId) -> Option<Self> {
        let nb = topo.neighbors(tile).ok()?;
        let data = solid.level(tile.level);
        let open = 0.375 * topo.voxel_size(tile.level);
        let mut halo = Self {
            phi: [f32::NAN; HALO_VOXELS],
            flat: [false; HALO_VOXELS],
            all_open: true,
            open,
        };
        for (h, (phi, flat)) in halo.phi.iter_mut().zip(halo.flat.iter_mut()).enumerate() {
            let q = I64Vec3::new(
                (h % HALO) as i64 - 1,
                (h / HALO % HALO) as i64 - 1,
                (h / (HALO * HALO)) as i64 - 1,
            );
            let tq = floor_div3(q, TILE);
            let n = nb[neighbor_slot(tq)];
            if n != NONE {
                let t = TileId::new(tile.level, n);
                let l = q - tq * TILE;
                let v = voxel_index(l.x, l.y, l.z);
                *phi = data[n as usize][v];
                *flat = topo.near_finer(t).unwrap_or(u128::MAX) >> v & 1 == 0;
            }
            halo.all_open &= *flat && *phi as f64 >= open;
        }
        Some(halo)
    }

    fn index(c: I64Vec3) -> usize {
        ((c.z + 1) as usize * HALO + (c.y + 1) as usize) * HALO + (c.x + 1) as usize
    }

    /// Whether the face below tile-local voxel `c` along `axis` is known to be fully open.
    fn open(&self, c: I64Vec3, axis: usize) -> bool {
        if self.all_open {
            return true;
        }
        let mut lo = c;
        lo[axis] -= 1;
        if !self.flat[Self::index(lo)] || !self.flat[Self::index(c)] {
            return false;
        }
        let (b1, b2) = ((axis + 1) % 3, (axis + 2) % 3);
        [lo, c].into_iter().all(|side| {
            (-1..=1).all(|d2| {
                (-1..=1).all(|d1| {
                    let mut q = side;
                    q[b1] += d1;
                    q[b2] += d2;
                    self.phi[Self::index(q)] as f64 >= self.open
                })
            })
        })
    }
}

/// Read-only context of the assembly.
struct Ctx<'a> {
    topo: &'a Topology,
    liquid: &'a Channel<f32>,
    solid: Option<&'a Channel<f32>>,
    partition: &'a TreePartition,
    theta_min: f64,
    jump_interpolation: bool,
}

impl Ctx<'_> {
    fn phi(&self, t: TileId, v: u8) -> f64 {
        self.liquid.level(t.level)[t.index as usize][v as usize] as f64
    }
    fn in_solid(&self, t: TileId, v: u8) -> bool {
        self.solid
            .is_some_and(|s| s.level(t.level)[t.index as usize][v as usize] < 0.0)
    }
    /// The unknown of a voxel as a matrix column (tile block, rank in the tile).
    fn unknown(&self, t: TileId, v: u8) -> Option<Col> {
        let b = self.partition.block(t)?;
        let u = self.partition.unknown(t, v)?;
        Some((b as u32, (u - self.partition.partition().offset(b)) as u8))
    }
    fn refined(&self, t: TileId, v: u8) -> bool {
        self.topo.child_mask(t).unwrap_or(0) >> v & 1 == 1
    }
    fn theta(&self, phi_liquid: f64, phi_air: f64) -> f64 {
        let d = phi_liquid - phi_air;
        let t = if d < 0.0 { phi_liquid / d } else { 1.0 };
        t.clamp(self.theta_min, 1.0)
    }

    /// The side of a face at level-`tile.level` coordinate `g`; `None` when that voxel is
    /// refined (the face is then represented at the finer level). `g` also gives the fine face's
    /// lateral position for the interpolation on a coarse side; `axis` is the face normal.
    fn side(&self, tile: TileId, g: I64Vec3, axis: usize) -> Option<Side> {
        match cover(self.topo, tile, g) {
            Cover::Same { refined: true, .. } => None,
            Cover::Same { tile, voxel, .. } => {
                if self.in_solid(tile, voxel) {
                    return Some(Side::closed());
                }
                let phi = self.phi(tile, voxel);
                let mut s = Side {
                    kind: SideKind::Air,
                    phi,
                    coarse: false,
                    len: 0,
                    stencil: [((0, 0), 0.0); 5],
                };
                if let Some(u) = self.unknown(tile, voxel) {
                    s.kind = SideKind::Liquid;
                    s.push(u, 1.0);
                }
                Some(s)
            }
            Cover::Coarser { tile, voxel } => self.coarse_side(tile, voxel, g, axis),
            Cover::Outside => Some(Side::closed()),
        }
    }

    /// A coarse side across a jump: the coarse pressure interpolated (linearly, one lateral
    /// axis at a time) to the fine face's lateral position on the coarse centre's plane. A
    /// lateral neighbour in air enters through its ghost value (linear extrapolation to p = 0 at
    /// the interface); a missing, solid or refined one is replaced by the opposite neighbour
    /// (one-sided linear extrapolation), or dropped when that is missing too.
    fn coarse_side(&self, ct: TileId, cv: u8, g_fine: I64Vec3, axis: usize) -> Option<Side> {
        if self.refined(ct, cv) {
            return None;
        }
        if self.in_solid(ct, cv) {
            return Some(Side::closed());
        }
        let gc = voxel_coord(self.topo, ct, cv);
        let phi_c = self.phi(ct, cv);
        let mut laterals = [(0usize, 0.0f64, 0i64); 2];
        let mut nl = 0;
        for b in [(axis + 1) % 3, (axis + 2) % 3] {
            let o = g_fine[b] - 5 * floor_div(g_fine[b], 5) - 2;
            if o != 0 && self.jump_interpolation {
                laterals[nl] = (b, o.unsigned_abs() as f64 / 5.0, o.signum());
                nl += 1;
            }
        }
        let step = |b: usize, sign: i64| {
            let mut q = gc;
            q[b] += sign;
            voxel_near(self.topo, ct, q)
        };
        // The liquid level set means nothing inside a solid (a liquid clipped to its walls is
        // even positive there): a solid lateral neighbour is replaced like a missing one, for φ̃
        // as for the stencil. Reading it put the interpolated point of the fine faces next to a
        // corner (two solid laterals, weights 0.4 each) in "air" 1.5 coarse voxels deep, and
        // p = 0 there drove 11.7 m/s in the first step of still water (tests/pressure.rs,
        // `still_water_stays_still_where_a_jump_meets_two_walls`).
        let fluid = |n: Option<(TileId, u8)>| n.filter(|&(t, v)| !self.in_solid(t, v));
        let mut phi = phi_c;
        for &(b, w, sg) in &laterals[..nl] {
            if let Some((t, v)) = fluid(step(b, sg)) {
                phi += w * (self.phi(t, v) - phi_c);
            } else if let Some((t, v)) = fluid(step(b, -sg)) {
                phi += w * (phi_c - self.phi(t, v));
            }
        }
        let uc = self.unknown(ct, cv);
        let mut s = Side {
            kind: SideKind::Air,
            phi,
            coarse: true,
            len: 0,
            stencil: [((0, 0), 0.0); 5],
        };
        let leaf = |n: Option<(TileId, u8)>| {
            n.filter(|&(t, v)| !self.refined(t, v) && !self.in_solid(t, v))
        };
        if phi >= 0.0 {
            // The interpolated point lies in air: a Dirichlet side at that point.
            s.phi = phi;
            return Some(s);
        }
        let unknown = |n: Option<(TileId, u8)>| {
            leaf(n).and_then(|(t, v)| self.unknown(t, v).map(|u| (t, v, u)))
        };
        let Some(uc) = uc else {
            // The coarse centre is in air but the interpolated point is liquid: the linear
            // interpolant is based on the liquid lateral neighbour b of largest weight instead
            // (the point lies at fraction 1 − w_b from b towards c, and w_o along the other
            // lateral axis), with c's ghost value (linear extrapolation from b to p = 0 at the
            // interface) in place of its pressure. The other axis' correction is taken from b's
            // own lateral neighbour (its ghost value when in air, one-sided when missing).
            let mut best: Option<(usize, TileId, u8, Col)> = None;
            for (k, &(b, w, sg)) in laterals[..nl].iter().enumerate() {
                if let Some((t, v, un)) = unknown(step(b, sg)) {
                    if best.is_none_or(|(bk, ..)| w > laterals[bk].1) {
                        best = Some((k, t, v, un));
                    }
                }
            }
            let Some((k, bt, bv, ub)) = best else {
                s.phi = phi_c.max(0.0);
                return Some(s);
            };
            let phi_b = self.phi(bt, bv);
            let mut wb = 1.0 - (1.0 - laterals[k].1) / self.theta(phi_b, phi_c);
            s.kind = SideKind::Liquid;
            if nl == 2 {
                let (ob, ow, osg) = laterals[1 - k];
                let gb = voxel_coord(self.topo, bt, bv);
                let from_b = |sign: i64| {
                    let mut q = gb;
                    q[ob] += sign;
                    voxel_near(self.topo, ct, q)
                };
                match leaf(from_b(osg)) {
                    Some((t, v)) => match self.unknown(t, v) {
                        Some(un) => {
                            wb -= ow;
                            s.push(un, ow);
                        }
                        None => wb -= ow / self.theta(phi_b, self.phi(t, v)),
                    },
                    None => {
                        if let Some((_, _, uo)) = unknown(from_b(-osg)) {
                            wb += ow;
                            s.push(uo, -ow);
                        }
                    }
                }
            }
            s.push(ub, wb);
            return Some(s);
        };
        s.kind = SideKind::Liquid;
        let mut wc = 1.0;
        for &(b, w, sg) in &laterals[..nl] {
            match leaf(step(b, sg)) {
                Some((t, v)) => match self.unknown(t, v) {
                    Some(un) => {
                        wc -= w;
                        s.push(un, w);
                    }
                    None => wc -= w / self.theta(phi_c, self.phi(t, v)),
                },
                None => {
                    if let Some(uo) = leaf(step(b, -sg)).and_then(|(t, v)| self.unknown(t, v)) {
                        wc += w;
                        s.push(uo, -w);
                    }
                }
            }
        }
        s.push(uc, wc);
        Some(s)
    }

    /// Open fraction of a face from 2×2 samples of the solid level set: each quarter counts
    /// `clamp(1/2 + φ/(h/2), 0, 1)` (exact for a planar wall parallel to the face's edges).
    fn fraction(
        &self,
        acc: &mut Option<Accessor<'_, f32>>,
        centre: DVec3,
        axis: usize,
        h: f64,
    ) -> f64 {
        let Some(acc) = acc.as_mut() else {
            return 1.0;
        };
        let (b1, b2) = ((axis + 1) % 3, (axis + 2) % 3);
        let mut f = 0.0;
        for (s1, s2) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
            let mut p = centre;
            p[b1] += s1 * 0.25 * h;
            p[b2] += s2 * 0.25 * h;
            let phi = acc.sample(p, Interp::Linear) as f64;
            f += (0.5 + 2.0 * phi / h).clamp(0.0, 1.0);
        }
        f / 4.0
    }

    /// The face rows of one tile, block by block: the lower faces of each axis, then the
    /// owned upper boundary faces of all axes.
    fn tile_rows(&self, tile: TileId) -> TileRows {
        let mut out = TileRows::default();
        let topo = self.topo;
        let l = tile.level;
        let h = topo.voxel_size(l);
        let Ok(origin) = topo.tile_origin_voxel(tile) else {
            return out;
        };
        // A tile far from any liquid has no rows: skip it without looking at its faces.
        if !self.near_liquid(tile) {
            return out;
        }
        let mut acc = self.solid.map(|s| Accessor::new(topo, s));
        let halo = self.solid.and_then(|s| SolidHalo::new(topo, s, tile));
        let owns = [0, 1, 2].map(|axis| owns_upper(topo, tile, axis).unwrap_or(false));
        let planes = (0..3)
            .flat_map(|axis| (0..5i64).map(move |k| (axis, k)))
            .chain((0..3).filter(|&axis| owns[axis]).map(|axis| (axis, 5i64)));
        for (axis, k) in planes {
            let (b1, b2) = ((axis + 1) % 3, (axis + 2) % 3);
            let block = if k == 5 { 3 } else { axis };
            for j in 0..5 {
                for i in 0..5 {
                    let mut c = I64Vec3::ZERO;
                    c[axis] = k;
                    c[b1] = i;
                    c[b2] = j;
                    let slot = face_index(axis, c.x, c.y, c.z) as u16;
                    let g_up = origin + c;
                    let mut g_lo = g_up;
                    g_lo[axis] -= 1;
                    let (Some(lo), Some(up)) =
                        (self.side(tile, g_lo, axis), self.side(tile, g_up, axis))
                    else {
                        continue;
                    };
                    if lo.kind != SideKind::Liquid && up.kind != SideKind::Liquid {
                        continue;
                    }
                    let mut row = FaceRow {
                        tile,
                        slot,
                        kind: FaceKind::Closed,
                        area: h * h,
                        fraction: 0.0,
                        coefficient: 0.0,
                    };
                    if lo.kind != SideKind::Closed && up.kind != SideKind::Closed {
                        // Two open sides that are not coarse are same-level leaves.
                        let known_open = !lo.coarse
                            && !up.coarse
                            && halo.as_ref().is_some_and(|s| s.open(c, axis));
                        let f = if known_open {
                            1.0
                        } else {
                            let centre = face_centre(topo.spec(), l, axis, g_up);
                            self.fraction(&mut acc, centre, axis, h)
                        };
                        if f > 0.0 {
                            let d = if lo.coarse || up.coarse { 3.0 * h } else { h };
                            row.fraction = f;
                            if lo.kind == SideKind::Liquid && up.kind == SideKind::Liquid {
                                row.kind = FaceKind::Liquid;
                                row.coefficient = 1.0 / d;
                            } else {
                                let theta = if lo.kind == SideKind::Liquid {
                                    self.theta(lo.phi, up.phi)
                                } else {
                                    self.theta(up.phi, lo.phi)
                                };
                                row.kind = FaceKind::Surface;
                                row.coefficient = 1.0 / (theta * d);
                            }
                        }
                    }
                    for (side, sign) in [(&lo, 1.0), (&up, -1.0)] {
                        for &(u, w) in &side.stencil[..side.len as usize] {
                            out.stencils.push((u, sign * w));
                        }
                    }
                    out.lens.push(lo.len + up.len);
                    out.rows.push(row);
                    out.counts[block] += 1;
                }
            }
        }
        out
    }

    /// Whether the tile, one of its 26 same-level neighbours (slot 13 is the tile itself) or a
    /// tile around its parent holds an unknown; otherwise none of its faces has a liquid side.
    fn near_liquid(&self, tile: TileId) -> bool {
        let has = |t: TileId| {
            self.partition
                .block(t)
                .is_some_and(|b| self.partition.mask(b) != 0)
        };
        let Ok(nb) = self.topo.neighbors(tile) else {
            return false;
        };
        if nb
            .iter()
            .any(|&n| n != crate::tree::NONE && has(TileId::new(tile.level, n)))
        {
            return true;
        }
        if let Ok(Some((p, _))) = self.topo.parent(tile) {
            if let Ok(pn) = self.topo.neighbors(p) {
                if pn
                    .iter()
                    .any(|&n| n != crate::tree::NONE && has(TileId::new(p.level, n)))
                {
                    return true;
                }
            }
        }
        false
    }
}

fn check_param(
    name: &'static str,
    value: f64,
    ok: bool,
    expected: &'static str,
) -> Result<(), PdeError> {
    if ok {
        Ok(())
    } else {
        Err(PdeError::BadParameter {
            name,
            value,
            expected,
        })
    }
}

/// The first non-finite leaf value of a channel, as an error.
fn check_finite(topo: &Topology, ch: &Channel<f32>, name: &str) -> Result<(), PdeError> {
    for l in 0..topo.num_levels() {
        let bad = ch.level(l).par_iter().enumerate().find_first(|(i, b)| {
            let mask = topo.child_mask(TileId::new(l, *i as u32)).unwrap_or(0);
            b.iter()
                .enumerate()
                .any(|(v, x)| mask >> v & 1 == 0 && !x.is_finite())
        });
        if let Some((i, b)) = bad {
            let tile = TileId::new(l, i as u32);
            let mask = topo.child_mask(tile).unwrap_or(0);
            let v = (0..TILE_VOXELS)
                .find(|&v| mask >> v & 1 == 0 && !b[v].is_finite())
                .unwrap_or(0);
            return Err(PdeError::NonFinite {
                channel: name.to_string(),
                tile,
                index: v,
                value: b[v],
            });
        }
    }
    Ok(())
}

impl PressureSystem {
    /// Classifies the voxels, builds the face rows and assembles `B`, `Bᵀ` and
    /// `A = Bᵀ diag(A_f F_f c_f) B`, in parallel over tiles.
    pub fn assemble(
        problem: &PressureProblem<'_>,
        options: &PressureOptions,
    ) -> Result<Self, PdeError> {
        check_param(
            "theta_min",
            options.theta_min,
            options.theta_min > 0.0 && options.theta_min <= 1.0,
            "0 < theta_min <= 1",
        )?;
        let tree = problem.tree;
        let topo = tree.topology();
        let liquid = tree.channel::<f32>(problem.liquid_phi)?;
        check_finite(topo, liquid, problem.liquid_phi)?;
        let solid = match problem.solid_phi {
            Some(name) => {
                let s = tree.channel::<f32>(name)?;
                check_finite(topo, s, name)?;
                Some(s)
            }
            None => None,
        };
        let partition = TreePartition::from_voxels(topo, |t, v| {
            let m = topo.child_mask(t).unwrap_or(u128::MAX);
            m >> v & 1 == 0
                && liquid.level(t.level)[t.index as usize][v as usize] < 0.0
                && solid.is_none_or(|s| s.level(t.level)[t.index as usize][v as usize] >= 0.0)
        });
        let ctx = Ctx {
            topo,
            liquid,
            solid,
            partition: &partition,
            theta_min: options.theta_min,
            jump_interpolation: options.jump_interpolation,
        };
        let tiles = partition.num_blocks();
        let built: Vec<TileRows> = (0..tiles)
            .into_par_iter()
            .map(|b| match partition.tile(b) {
                Some(t) => ctx.tile_rows(t),
                None => TileRows::default(),
            })
            .collect();
        let sizes: Vec<usize> = built.iter().flat_map(|t| t.counts).collect();
        let faces = BlockPartition::from_sizes(&sizes).map_err(PdeError::Assembly)?;
        let rows: Vec<FaceRow> = built.iter().flat_map(|t| t.rows.iter().copied()).collect();
        // B's rows in row-major order (the tiles' face stencils, concatenated) and the face
        // weights A_f F_f c_f; B is written block by block from them, and A = Bᵀ W B is formed
        // per block row from Bᵀ and these rows.
        let entries: usize = built.iter().map(|t| t.stencils.len()).sum();
        let mut stencils = RowMajor::with_capacity(rows.len(), entries);
        for t in &built {
            stencils.push_rows(&t.lens, &t.stencils);
        }
        drop(built);
        let weights: Vec<f64> = rows
            .iter()
            .map(|r| r.area * r.fraction * r.coefficient)
            .collect();
        let b = stencils
            .to_matrix::<f64>(&faces, partition.partition())
            .map_err(PdeError::Assembly)?;
        let bt = b.transpose();
        let a = stencils
            .gram::<f64>(&bt, Some(&weights))
            .map_err(PdeError::Assembly)?;
        let volume: Vec<f64> = (0..partition.len())
            .into_par_iter()
            .map(|i| {
                let level = partition.voxel(i).map_or(0, |(t, _)| t.level);
                topo.voxel_size(level).powi(3)
            })
            .collect();
        let mut level_first = Vec::with_capacity(topo.num_levels() as usize + 1);
        let mut acc = 0;
        for l in 0..topo.num_levels() {
            level_first.push(acc);
            acc += topo.tiles_at(l);
        }
        level_first.push(acc);
        Ok(Self {
            partition,
            faces,
            rows,
            b,
            bt,
            a,
            volume,
            level_first,
        })
    }

    /// The pressure matrix `A` (unknowns × unknowns), scaled so that `A p = −(net outflow)`
    /// with `p` = pressure · dt / ρ. Where resolution is uniform and away from boundaries a
    /// row is the 7-point stencil `h (6 p_i − Σ p_j)`.
    pub fn matrix(&self) -> &SegmentedMatrix<f64> {
        &self.a
    }

    /// The face-to-cell operator `B` (faces × unknowns).
    pub fn face_operator(&self) -> &SegmentedMatrix<f64> {
        &self.b
    }

    /// The unknowns (liquid leaf voxels), one block per tile.
    pub fn partition(&self) -> &TreePartition {
        &self.partition
    }

    /// The faces of the system, in row order.
    pub fn faces(&self) -> &[FaceRow] {
        &self.rows
    }

    /// Volume (m³) of the voxel of every unknown.
    pub fn volumes(&self) -> &[f64] {
        &self.volume
    }

    /// Net volume outflow (m³/s) of every unknown's voxel for the face velocities `u` (and
    /// the solids' velocity on the closed part of every face): `Bᵀ (A (F u + (1 − F) u_s))`.
    pub fn net_outflow(
        &self,
        u: &FaceChannel,
        u_solid: Option<&FaceChannel>,
    ) -> Result<Vec<f64>, PdeError> {
        let mut q = vec![0.0f64; self.rows.len()];
        let bad = q
            .par_iter_mut()
            .zip(self.rows.par_iter())
            .map(|(q, r)| {
                let value = |c: &FaceChannel| {
                    c.level(r.tile.level)
                        .get(r.tile.index as usize)
                        .map_or(0.0, |b| b[r.slot as usize])
                };
                let v = value(u);
                let vs = u_solid.map_or(0.0, value);
                if !v.is_finite() || !vs.is_finite() {
                    return Some((r, if v.is_finite() { vs } else { v }, v.is_finite()));
                }
                *q = r.area * (r.fraction * v as f64 + (1.0 - r.fraction) * vs as f64);
                None
            })
            .find_first(Option::is_some)
            .flatten();
        if let Some((r, value, solid)) = bad {
            let name = if solid {
                u_solid.map_or("", |c| c.name())
            } else {
                u.name()
            };
            return Err(PdeError::NonFinite {
                channel: name.to_string(),
                tile: r.tile,
                index: r.slot as usize,
                value,
            });
        }
        let mut d = vec![0.0f64; self.partition.len()];
        self.bt.spmv(&q, &mut d).map_err(PdeError::Assembly)?;
        Ok(d)
    }

    /// Discrete divergence (1/s) of every unknown's voxel: net outflow / volume.
    pub fn divergence(
        &self,
        u: &FaceChannel,
        u_solid: Option<&FaceChannel>,
    ) -> Result<Vec<f64>, PdeError> {
        let mut d = self.net_outflow(u, u_solid)?;
        d.iter_mut().zip(&self.volume).for_each(|(d, v)| *d /= v);
        Ok(d)
    }

    /// Solves `A x = rhs` from x = 0 (CG with the chosen preconditioner).
    pub fn solve(
        &self,
        rhs: &[f64],
        options: &PressureOptions,
    ) -> Result<(Vec<f64>, SolveReport), PdeError> {
        self.solve_from(rhs, vec![0.0; self.partition.len()], options)
    }

    /// Solves `A x = rhs` by CG from the initial guess `x` (one value per unknown).
    pub fn solve_from(
        &self,
        rhs: &[f64],
        mut x: Vec<f64>,
        options: &PressureOptions,
    ) -> Result<(Vec<f64>, SolveReport), PdeError> {
        let n = self.partition.len();
        if x.len() != n {
            return Err(PdeError::Solver {
                system: "pressure",
                unknowns: n,
                error: crate::sparse::SparseError::DimensionMismatch {
                    what: "initial guess",
                    expected: n,
                    got: x.len(),
                },
            });
        }
        let solver = |error| PdeError::Solver {
            system: "pressure",
            unknowns: n,
            error,
        };
        if n == 0 {
            return Ok((
                x,
                SolveReport {
                    iterations: 0,
                    relative_residual: 0.0,
                    converged: true,
                },
            ));
        }
        let opts = PcgOptions {
            rel_tol: options.rel_tol,
            max_iter: options.max_iter,
        };
        let report = match options.preconditioner {
            PressurePreconditioner::Amg => {
                // The hierarchy in f32 (CG keeps the f64 matrix): see `AmgPreconditioner::converted`.
                let mut m = AmgPreconditioner::<f32>::converted(
                    &self.a,
                    &AmgOptions::plain_over_corrected(),
                )
                .map_err(solver)?;
                pcg(&self.a, rhs, &mut x, &mut m, &opts)
            }
            PressurePreconditioner::Jacobi => {
                let mut m = Jacobi::new(&self.a).map_err(solver)?;
                pcg(&self.a, rhs, &mut x, &mut m, &opts)
            }
        }
        .map_err(solver)?;
        Ok((x, report))
    }

    /// The gradient of `x` normal to every face row (`−c_f β_f·x`), in units of x per metre.
    /// Closed faces get 0.
    pub fn face_gradient(&self, x: &[f64]) -> Result<Vec<f64>, PdeError> {
        let mut bx = vec![0.0f64; self.rows.len()];
        self.b.spmv(x, &mut bx).map_err(PdeError::Assembly)?;
        bx.par_iter_mut()
            .zip(self.rows.par_iter())
            .for_each(|(g, r)| *g *= -r.coefficient);
        Ok(bx)
    }

    /// Subtracts the gradient `g` (one value per face row, from [`Self::face_gradient`]) from
    /// the open faces of `u` and sets closed faces to the solid velocity; then refreshes the
    /// mirrors and the level of detail of `u`.
    fn apply_gradient(
        &self,
        topo: &Topology,
        g: &[f64],
        u: &mut FaceChannel,
        u_solid: Option<&FaceChannel>,
    ) {
        for l in 0..topo.num_levels() {
            let first = self.level_first[l as usize];
            u.level_mut(l)
                .par_iter_mut()
                .enumerate()
                .for_each(|(i, block)| {
                    let t = first + i;
                    let lo = self.faces.offset(t * FACE_BLOCKS_PER_TILE);
                    let hi = self.faces.offset((t + 1) * FACE_BLOCKS_PER_TILE);
                    for (row, &g) in self.rows[lo..hi].iter().zip(&g[lo..hi]) {
                        let s = row.slot as usize;
                        if row.kind == FaceKind::Closed {
                            block[s] = u_solid
                                .and_then(|c| c.level(l).get(i))
                                .map_or(0.0, |b| b[s]);
                        } else {
                            block[s] = (block[s] as f64 - g) as f32;
                        }
                    }
                });
        }
        u.restrict(topo);
    }
}

/// Makes the face velocities `u` discretely divergence-free in every liquid voxel: assembles
/// the pressure system, solves `A p = −(net outflow of u)` and subtracts `dt/ρ ∇p` from the
/// open faces (closed faces take the solids' velocity). `u` must be a face channel of
/// `problem.tree`'s topology.
///
/// ```
/// use floe::math::{DVec3, I64Vec3, Interp};
/// use floe::pde::{project, PressureOptions, PressureProblem};
/// use floe::tree::{face::FaceChannel, ChannelSpec, Restriction, TileTree, TreeSpec};
/// let spec = TreeSpec::new(DVec3::ZERO, 0.1, 2).unwrap();
/// let mut tree = TileTree::new(spec, &[I64Vec3::ZERO, I64Vec3::Z]).unwrap();
/// tree.add_channel(ChannelSpec::new("phi", 1.0f32, Restriction::Mean, Interp::Linear)).unwrap();
/// tree.fill(|p| (p.z - 0.6) as f32, "phi").unwrap(); // water below z = 0.6
/// let mut u = FaceChannel::new("u", tree.topology(), 0.0);
/// u.fill(tree.topology(), |axis, p| if axis == 0 { p.y as f32 } else { 0.1 });
/// let problem = PressureProblem {
///     tree: &tree, liquid_phi: "phi", solid_phi: None, solid_velocity: None,
///     density: 1000.0, dt: 0.01, expansion: 0.0, expansion_channel: None,
///     initial_pressure: None,
/// };
/// let report = project(&problem, &mut u, &PressureOptions::default()).unwrap();
/// assert!(report.max_divergence_after <= 1e-5 * report.max_divergence_before);
/// ```
pub fn project(
    problem: &PressureProblem<'_>,
    u: &mut FaceChannel,
    options: &PressureOptions,
) -> Result<PressureReport, PdeError> {
    check_param(
        "density",
        problem.density,
        problem.density.is_finite() && problem.density > 0.0,
        "a finite density > 0",
    )?;
    check_param(
        "dt",
        problem.dt,
        problem.dt.is_finite() && problem.dt > 0.0,
        "a finite time step > 0",
    )?;
    check_param(
        "expansion",
        problem.expansion,
        problem.expansion.is_finite(),
        "a finite divergence (1/s)",
    )?;
    let topo = problem.tree.topology();
    check_faces(topo, u)?;
    if let Some(us) = problem.solid_velocity {
        check_faces(topo, us)?;
    }
    let t0 = Instant::now();
    let system = PressureSystem::assemble(problem, options)?;
    let outflow = system.net_outflow(u, problem.solid_velocity)?;
    let assembly_seconds = t0.elapsed().as_secs_f64();
    let mut target = vec![0.0f64; system.partition.len()];
    if let Some(name) = problem.expansion_channel {
        system
            .partition
            .gather_from(problem.tree, name, &mut target)
            .map_err(PdeError::Assembly)?;
        if let Some(i) = target.iter().position(|x| !x.is_finite()) {
            let (tile, voxel) = system.partition.voxel(i).unwrap_or((TileId::new(0, 0), 0));
            return Err(PdeError::NonFinite {
                channel: name.to_string(),
                tile,
                index: voxel as usize,
                value: target[i] as f32,
            });
        }
    }
    target.iter_mut().for_each(|t| *t += problem.expansion);
    let max_div = |d: &[f64]| {
        d.iter()
            .zip(&system.volume)
            .zip(&target)
            .fold(0.0f64, |m, ((d, v), t)| m.max((d / v - t).abs()))
    };
    let max_divergence_before = max_div(&outflow);
    let t1 = Instant::now();
    let rhs: Vec<f64> = outflow
        .iter()
        .zip(&system.volume)
        .zip(&target)
        .map(|((d, v), t)| t * v - d)
        .collect();
    // The initial guess in the unknown p · dt / ρ; zero at the unknowns the channel gives no
    // finite value (there are none in a channel the step wrote, but a guess is only a guess).
    let mut x0 = vec![0.0f64; system.partition.len()];
    if let Some(name) = problem.initial_pressure.filter(|_| options.warm_start) {
        system
            .partition
            .gather_from(problem.tree, name, &mut x0)
            .map_err(PdeError::Assembly)?;
        let scale = problem.dt / problem.density;
        x0.par_iter_mut().for_each(|x| {
            *x = if x.is_finite() { *x * scale } else { 0.0 };
        });
    }
    let (p, report) = system.solve_from(&rhs, x0, options)?;
    let g = system.face_gradient(&p)?;
    let solve_seconds = t1.elapsed().as_secs_f64();
    system.apply_gradient(topo, &g, u, problem.solid_velocity);
    let after = system.net_outflow(u, problem.solid_velocity)?;
    let scale = problem.density / problem.dt;
    Ok(PressureReport {
        unknowns: system.partition.len(),
        nonzeros: system.a.nnz(),
        faces: system.rows.len(),
        iterations: report.iterations,
        relative_residual: report.relative_residual,
        max_divergence_before,
        max_divergence_after: max_div(&after),
        assembly_seconds,
        solve_seconds,
        pressure: p.iter().map(|&x| (x * scale) as f32).collect(),
        closed: system
            .rows
            .iter()
            .filter(|r| r.kind == FaceKind::Closed)
            .map(|r| (r.tile, r.slot))
            .collect(),
        partition: system.partition,
    })
}
