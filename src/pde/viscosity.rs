//! Implicit (backward Euler) viscosity on the tile tree: the variational discretisation of
//! Batty & Bridson (2008) on face velocities ([`FaceChannel`]), extended to 5:1 resolution
//! jumps, assembled as a [`SegmentedMatrix`] and solved with PCG (Jacobi by default, or the
//! aggregation multigrid for steps far beyond the viscous time scale).
//!
//! The new velocity minimises
//! `Σ ρ/2 |u − u*|² V + Δt Σ μ |ε(u)|² V` over the liquid faces, with the strain rate's
//! diagonal sampled at leaf-voxel centres and its off-diagonal at voxel edges, every sample
//! weighted by its liquid volume fraction (which makes the free surface traction-free) and
//! computed from faces of its own level (faces next to finer voxels are the mean of their 25
//! fine faces). Writing every sample as a row of one matrix `B` (plus a constant), the system
//! is `BᵀB u = −Bᵀc`: symmetric positive definite by construction for any `μ ≥ 0` and `Δt`.
//! Faces inside a solid (solid φ ≤ 0) are Dirichlet with the solid velocity (no-slip).
//! See `docs/viscosity.md` for the derivation, the rules at jumps and the measured accuracy.
//!
//! ```
//! use floe::math::{DVec3, I64Vec3, Interp};
//! use floe::pde::viscosity::{solve_viscosity, Viscosity, ViscosityParams};
//! use floe::tree::{face::FaceChannel, ChannelSpec, Restriction, TileTree, TreeSpec};
//!
//! let spec = TreeSpec::new(DVec3::ZERO, 0.1, 2).unwrap();
//! let mut tree = TileTree::build(spec, &[I64Vec3::ZERO], |_| false).unwrap();
//! tree.add_channel(ChannelSpec::new("phi", -1.0f32, Restriction::Mean, Interp::Linear))
//!     .unwrap();
//! let mut u = FaceChannel::new("u", tree.topology(), 0.0);
//! u.fill(tree.topology(), |axis, p| if axis == 0 { p.y as f32 } else { 0.0 });
//! let params = ViscosityParams::new(0.01, 1000.0, Viscosity::Constant(1.0), "phi");
//! let report = solve_viscosity(&tree, &mut u, &params).unwrap();
//! assert!(report.solved && report.kinetic_energy_after < report.kinetic_energy_before);
//! ```

use super::error::{check_faces, PdeError};
use super::rows::RowMajor;
use crate::math::{floor_div3, voxel_local, I64Vec3, Interp, TILE};
use crate::sparse::{
    pcg, AmgOptions, AmgPreconditioner, BlockPartition, Jacobi, PcgOptions, SegmentedMatrix,
    SparseError, MAX_BLOCK,
};
use crate::tree::face::{face_index, face_local, owns_upper, FaceBlock, FaceChannel, FACE_BLOCK};
use crate::tree::{neighbor_slot, Accessor, Channel, TileId, TileTree, Topology, TreeError, NONE};
use std::time::Instant;

/// Where the dynamic viscosity μ (Pa·s) comes from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Viscosity<'a> {
    /// One value everywhere.
    Constant(f64),
    /// An f32 voxel channel of the tree (read at each sample's level).
    Channel(&'a str),
}

/// Solids: faces with solid φ ≤ 0 are Dirichlet (no-slip) with the solid velocity.
#[derive(Clone, Copy, Debug)]
pub struct SolidBoundary<'a> {
    /// f32 voxel channel of the solid level set (negative inside the solid).
    pub phi: &'a str,
    /// The solid's face velocities (same topology); `None`: solids at rest.
    pub velocity: Option<&'a FaceChannel>,
}

/// Which preconditioner PCG uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ViscosityPreconditioner {
    /// Aggregation multigrid V-cycle ([`AmgPreconditioner`]).
    Amg,
    /// Diagonal scaling ([`Jacobi`]).
    Jacobi,
}

/// Inputs of one viscosity solve.
#[derive(Clone, Copy, Debug)]
pub struct ViscosityParams<'a> {
    /// Time step (s), finite and > 0.
    pub dt: f64,
    /// Liquid density ρ (kg/m³), finite and > 0.
    pub density: f64,
    pub viscosity: Viscosity<'a>,
    /// f32 voxel channel of the liquid level set (liquid where φ < 0).
    pub liquid_phi: &'a str,
    pub solid: Option<SolidBoundary<'a>>,
    /// PCG stops at ‖b − A x‖ ≤ rel_tol ‖b‖.
    pub rel_tol: f64,
    pub max_iter: usize,
    pub preconditioner: ViscosityPreconditioner,
}

impl<'a> ViscosityParams<'a> {
    /// Defaults: no solid, tolerance 1e-6, at most 500 iterations, Jacobi (the mass term
    /// makes the matrix diagonally dominant at practical steps: 9 Jacobi-PCG iterations on the
    /// 64³ benchmark, whose solve is 19–30× faster than the multigrid's; docs/viscosity.md).
    pub fn new(dt: f64, density: f64, viscosity: Viscosity<'a>, liquid_phi: &'a str) -> Self {
        Self {
            dt,
            density,
            viscosity,
            liquid_phi,
            solid: None,
            rel_tol: 1e-6,
            max_iter: 500,
            preconditioner: ViscosityPreconditioner::Jacobi,
        }
    }
}

/// What a solve did. `solved == false` means μ is zero everywhere: nothing was assembled.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ViscosityReport {
    pub solved: bool,
    /// Liquid faces solved for.
    pub unknowns: usize,
    /// Non-zeros of the assembled matrix.
    pub nonzeros: usize,
    pub iterations: usize,
    pub relative_residual: f64,
    /// Building the sample rows and the matrix `BᵀB`.
    pub assembly_seconds: f64,
    /// Preconditioner setup and PCG.
    pub solve_seconds: f64,
    /// The whole call.
    pub seconds: f64,
    /// `½ uᵀ M u` of the liquid faces before (u*) and after the solve (J).
    pub kinetic_energy_before: f64,
    pub kinetic_energy_after: f64,
}

/// One implicit viscosity step in place: `velocity` holds u* on entry and the new velocity on
/// return (liquid faces solved, solid faces set to the solid velocity, faces next to finer
/// voxels restricted, mirrors refreshed; air faces untouched). Returns at once, without
/// assembling, when μ is zero everywhere.
pub fn solve_viscosity(
    tree: &TileTree,
    velocity: &mut FaceChannel,
    params: &ViscosityParams,
) -> Result<ViscosityReport, PdeError> {
    let start = Instant::now();
    let Some(system) = ViscositySystem::assemble(tree, velocity, params)? else {
        return Ok(ViscosityReport::default());
    };
    let assembly_seconds = start.elapsed().as_secs_f64();
    let t = Instant::now();
    let mut x = system.initial_guess();
    let solve = system.solve(&mut x, params)?;
    let solve_seconds = t.elapsed().as_secs_f64();
    let kinetic_energy_before = system.kinetic_energy(&system.initial_guess())?;
    let kinetic_energy_after = system.kinetic_energy(&x)?;
    system.write(tree, &x, velocity)?;
    Ok(ViscosityReport {
        solved: true,
        unknowns: system.len(),
        nonzeros: system.matrix.nnz(),
        iterations: solve.iterations,
        relative_residual: solve.relative_residual,
        assembly_seconds,
        solve_seconds,
        seconds: start.elapsed().as_secs_f64(),
        kinetic_energy_before,
        kinetic_energy_after,
    })
}

/// Face kinds stored per owned slot: an unknown's index inside its block, or one of these.
const INACTIVE: u32 = u32::MAX;
const DERIVED: u32 = u32::MAX - 1;
const SOLID: u32 = u32::MAX - 2;

/// Blocks of unknowns per tile: the x, y and z faces of slots 0..=4 (≤ 125 each) and the
/// owned upper-boundary faces of all three axes (≤ 75).
const BLOCKS_PER_TILE: usize = 4;

/// Smallest mass fraction of a face's own-level control volume (see docs/viscosity.md).
const MIN_MASS_FRACTION: f64 = 0.25;

#[inline]
fn block_of_slot(slot: usize) -> usize {
    let (axis, c) = face_local(slot);
    if c[axis] == 5 {
        3
    } else {
        axis
    }
}

#[inline]
fn unit(axis: usize) -> I64Vec3 {
    let mut d = I64Vec3::ZERO;
    d[axis] = 1;
    d
}

/// Liquid volume fraction of a control volume of size h centred where the level set is φ
/// (exact for planes aligned with the grid).
#[inline]
fn fraction(phi: f64, h: f64) -> f64 {
    (0.5 - phi / h).clamp(0.0, 1.0)
}

/// The assembled system of one viscosity step: unknowns, `A = BᵀB`, `b = −Bᵀc`.
pub struct ViscositySystem {
    /// Per level, per tile: the kind of every owned face slot.
    kinds: Vec<Vec<[u32; FACE_BLOCK]>>,
    /// First global tile index of each level.
    level_offset: Vec<usize>,
    /// Partition of the unknowns: four blocks per tile, global tile order.
    columns: BlockPartition,
    /// `A = BᵀB` (f32 values, f64 products).
    matrix: SegmentedMatrix<f32>,
    rhs: Vec<f64>,
    /// `B` and which of its rows are mass rows (for the kinetic energy).
    samples: SegmentedMatrix<f64>,
    mass_row: Vec<bool>,
    /// u* at the unknowns and the solid velocity per solid slot (written back).
    ustar: Vec<f64>,
    solid_values: Vec<Vec<Vec<(u16, f32)>>>,
}

/// Read-only inputs shared by the per-tile passes.
struct Inputs<'a> {
    topo: &'a Topology,
    phi: &'a Channel<f32>,
    mu: Option<&'a Channel<f32>>,
    mu_const: f64,
    solid_phi: Option<&'a Channel<f32>>,
    solid_vel: Option<&'a FaceChannel>,
    ustar: &'a FaceChannel,
    dt: f64,
    rho: f64,
}

/// Status of a voxel at a level.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Vox {
    /// Outside the tree at this level and the next coarser one.
    Absent,
    /// Not at this level, inside a leaf of the next coarser level (the other side of a jump).
    Coarse,
    Leaf,
    Refined,
}

/// Side of the per-tile neighbourhood boxes: local coordinates −2..=6.
const NB: i64 = 9;
const NB_LO: i64 = -2;

#[inline]
fn nb_index(c: I64Vec3) -> usize {
    let r = c - I64Vec3::splat(NB_LO);
    ((r.z * NB + r.y) * NB + r.x) as usize
}

/// One tile's view: voxel status, φ, μ and solid φ on local −2..=6 at the tile's level.
struct Local {
    level: u8,
    origin: I64Vec3,
    /// The tile's coordinate and its same-level neighbour table.
    tile_coord: I64Vec3,
    neighbors: [u32; 27],
    h: f64,
    status: Vec<Vox>,
    phi: Vec<f64>,
    mu: Vec<f64>,
    solid: Vec<f64>,
}

impl<'a> Inputs<'a> {
    fn tile(&self, level: u8, tc: I64Vec3) -> Option<u32> {
        self.topo.find_tile(level, tc).map(|t| t.index)
    }

    fn vox(&self, level: u8, g: I64Vec3) -> Vox {
        let tc = floor_div3(g, TILE);
        match self.tile(level, tc) {
            None => {
                let parent = floor_div3(tc, TILE);
                if level > 0 && self.tile(level - 1, parent).is_some() {
                    Vox::Coarse
                } else {
                    Vox::Absent
                }
            }
            Some(t) => {
                let l = g - tc * TILE;
                let v = crate::math::voxel_index(l.x, l.y, l.z);
                let mask = self
                    .topo
                    .child_mask(TileId::new(level, t))
                    .unwrap_or_default();
                if mask >> v & 1 == 1 {
                    Vox::Refined
                } else {
                    Vox::Leaf
                }
            }
        }
    }

    /// The tile's 9³ neighbourhood. Voxels of the tile and its 26 same-level neighbours (all
    /// of −2..=6 lies in them) are read directly through the neighbour table; only positions
    /// in no same-level tile (the other side of a jump, or outside the domain) go through the
    /// hashed lookups and the accessor's prolongation.
    fn local(&self, id: TileId) -> Local {
        let origin = self.topo.tile_origin_voxel(id).unwrap_or_default();
        let n = (NB * NB * NB) as usize;
        let mut status = vec![Vox::Absent; n];
        let mut phi = vec![0.0; n];
        let mut mu = vec![self.mu_const; n];
        let mut solid = vec![f64::INFINITY; n];
        let level = id.level;
        let none = [NONE; 27];
        let nb = self.topo.neighbors(id).unwrap_or(&none);
        let masks: [u128; 27] = std::array::from_fn(|k| {
            if nb[k] == NONE {
                0
            } else {
                self.topo
                    .child_mask(TileId::new(level, nb[k]))
                    .unwrap_or_default()
            }
        });
        let (phi_l, mu_l, solid_l) = (
            self.phi.level(level),
            self.mu.map(|c| c.level(level)),
            self.solid_phi.map(|c| c.level(level)),
        );
        let mut acc_phi = Accessor::new(self.topo, self.phi);
        let mut acc_mu = self.mu.map(|c| Accessor::new(self.topo, c));
        let mut acc_solid = self.solid_phi.map(|c| Accessor::new(self.topo, c));
        // Tile offset (0..3) and local coordinate of box coordinate −2..=6.
        let split = |c: i64| -> (i64, i64) {
            if c < 0 {
                (0, c + TILE)
            } else if c >= TILE {
                (2, c - TILE)
            } else {
                (1, c)
            }
        };
        for z in NB_LO..NB_LO + NB {
            let (tz, lz) = split(z);
            for y in NB_LO..NB_LO + NB {
                let (ty, ly) = split(y);
                for x in NB_LO..NB_LO + NB {
                    let (tx, lx) = split(x);
                    let c = I64Vec3::new(x, y, z);
                    let i = nb_index(c);
                    let k = ((tz * 3 + ty) * 3 + tx) as usize;
                    let t = nb[k];
                    if t != NONE {
                        let v = crate::math::voxel_index(lx, ly, lz);
                        let t = t as usize;
                        status[i] = if masks[k] >> v & 1 == 1 {
                            Vox::Refined
                        } else {
                            Vox::Leaf
                        };
                        phi[i] = phi_l[t][v] as f64;
                        if let Some(m) = mu_l {
                            mu[i] = m[t][v] as f64;
                        }
                        if let Some(sl) = solid_l {
                            solid[i] = sl[t][v] as f64;
                        }
                        continue;
                    }
                    let g = origin + c;
                    status[i] = self.vox(level, g);
                    phi[i] = acc_phi.value_at(level, g, Interp::Linear) as f64;
                    if let Some(a) = acc_mu.as_mut() {
                        mu[i] = a.value_at(level, g, Interp::Linear) as f64;
                    }
                    if let Some(a) = acc_solid.as_mut() {
                        solid[i] = a.value_at(level, g, Interp::Linear) as f64;
                    }
                }
            }
        }
        Local {
            level,
            origin,
            tile_coord: self.topo.tile_coord(id).unwrap_or_default(),
            neighbors: *nb,
            h: self.topo.voxel_size(level),
            status,
            phi,
            mu,
            solid,
        }
    }

    /// The kinds of the owned face slots of one tile and the sizes of its four blocks.
    fn classify(
        &self,
        id: TileId,
        loc: &Local,
    ) -> Result<([u32; FACE_BLOCK], [usize; 4]), TreeError> {
        let mut kinds = [INACTIVE; FACE_BLOCK];
        let mut counts = [0usize; BLOCKS_PER_TILE];
        let upper = [
            owns_upper(self.topo, id, 0)?,
            owns_upper(self.topo, id, 1)?,
            owns_upper(self.topo, id, 2)?,
        ];
        for (slot, kind) in kinds.iter_mut().enumerate() {
            let (axis, c) = face_local(slot);
            if c[axis] == 5 && !upper[axis] {
                continue;
            }
            let hi = nb_index(c);
            let lo = nb_index(c - unit(axis));
            let (s_lo, s_hi) = (loc.status[lo], loc.status[hi]);
            if s_lo == Vox::Refined || s_hi == Vox::Refined {
                *kind = DERIVED;
                continue;
            }
            let exists = |s| s == Vox::Leaf || s == Vox::Refined;
            if !exists(s_lo) && !exists(s_hi) {
                continue;
            }
            if 0.5 * (loc.solid[lo] + loc.solid[hi]) <= 0.0 {
                *kind = SOLID;
                continue;
            }
            if loc.phi[lo] < 0.0 || loc.phi[hi] < 0.0 {
                let b = block_of_slot(slot);
                *kind = counts[b] as u32;
                counts[b] += 1;
            }
        }
        Ok((kinds, counts))
    }
}

/// A linear combination of unknowns plus constants, built face by face for one sample.
#[derive(Default)]
struct Terms {
    /// (column block, local column) of each coefficient.
    cols: Vec<(u32, u8)>,
    coeffs: Vec<f64>,
    /// Dirichlet (solid) part.
    constant: f64,
    /// The same combination applied to u* (unknowns) and the solid values.
    star: f64,
}

impl Terms {
    fn clear(&mut self) {
        self.cols.clear();
        self.coeffs.clear();
        self.constant = 0.0;
        self.star = 0.0;
    }
}

/// The sample rows of one tile.
#[derive(Default)]
struct TileRows {
    ptr: Vec<u32>,
    cols: Vec<(u32, u8)>,
    vals: Vec<f64>,
    consts: Vec<f64>,
    mass: Vec<bool>,
}

impl TileRows {
    fn push(&mut self, t: &Terms, weight: f64, constant: f64, mass: bool) {
        if t.cols.is_empty() || weight <= 0.0 {
            return;
        }
        let s = weight.sqrt();
        if self.ptr.is_empty() {
            self.ptr.push(0);
        }
        self.cols.extend_from_slice(&t.cols);
        self.vals.extend(t.coeffs.iter().map(|c| c * s));
        self.ptr.push(self.cols.len() as u32);
        self.consts.push(constant * s);
        self.mass.push(mass);
    }
    fn len(&self) -> usize {
        self.consts.len()
    }
}

/// The per-tile sample builder: reads face kinds of every tile, u* and the solid velocity.
struct Builder<'a> {
    inp: &'a Inputs<'a>,
    kinds: &'a [Vec<[u32; FACE_BLOCK]>],
    level_offset: &'a [usize],
    columns: &'a BlockPartition,
}

impl Builder<'_> {
    /// Owner (tile index, slot) of the lower `axis` face of level-`level` voxel `g`.
    /// At the level of `loc`'s tile the tile and its 26 neighbours are looked up in its
    /// neighbour table; other levels (the fine faces at a jump) by hash.
    fn owner(&self, loc: &Local, level: u8, axis: usize, g: I64Vec3) -> Option<(u32, usize)> {
        let tile = |tc: I64Vec3| -> Option<u32> {
            let d = tc - loc.tile_coord;
            if level == loc.level && d.abs().max_element() <= 1 {
                let t = loc.neighbors[neighbor_slot(d)];
                (t != NONE).then_some(t)
            } else {
                self.inp.tile(level, tc)
            }
        };
        let tc = floor_div3(g, TILE);
        let mut local = g - tc * TILE;
        if let Some(t) = tile(tc) {
            return Some((t, face_index(axis, local.x, local.y, local.z)));
        }
        if local[axis] != 0 {
            return None;
        }
        let below = tc - unit(axis);
        let t = tile(below)?;
        local[axis] = 5;
        Some((t, face_index(axis, local.x, local.y, local.z)))
    }

    fn unknown(&self, level: u8, tile: u32, slot: usize, local: u32) -> usize {
        let gt = self.level_offset[level as usize] + tile as usize;
        self.columns
            .offset(gt * BLOCKS_PER_TILE + block_of_slot(slot))
            + local as usize
    }

    /// The 25 level-(l+1) faces covering the lower `axis` face of level-l voxel `g`.
    fn fine_faces(axis: usize, g: I64Vec3) -> impl Iterator<Item = I64Vec3> {
        let (b, c) = ((axis + 1) % 3, (axis + 2) % 3);
        (0..25).map(move |k| {
            let mut f = g * TILE;
            f[b] += k % 5;
            f[c] += k / 5;
            f
        })
    }

    fn active(&self, loc: &Local, level: u8, axis: usize, g: I64Vec3) -> bool {
        let Some((t, slot)) = self.owner(loc, level, axis, g) else {
            return false;
        };
        match self.kinds[level as usize][t as usize][slot] {
            INACTIVE => false,
            DERIVED => Self::fine_faces(axis, g).all(|f| self.active(loc, level + 1, axis, f)),
            _ => true,
        }
    }

    /// Adds `scale` × (the value of the face) to `out`; false when the face is not active.
    fn add_face(
        &self,
        loc: &Local,
        level: u8,
        axis: usize,
        g: I64Vec3,
        scale: f64,
        out: &mut Terms,
    ) -> bool {
        let Some((t, slot)) = self.owner(loc, level, axis, g) else {
            return false;
        };
        match self.kinds[level as usize][t as usize][slot] {
            INACTIVE => false,
            DERIVED => {
                // The mean of all 25 fine faces (exact for linear fields), or nothing when one
                // of them is not liquid: a partial mean would see strain in a rigid motion.
                if !Self::fine_faces(axis, g).all(|f| self.active(loc, level + 1, axis, f)) {
                    return false;
                }
                for f in Self::fine_faces(axis, g) {
                    self.add_face(loc, level + 1, axis, f, scale / 25.0, out);
                }
                true
            }
            SOLID => {
                let v = self
                    .inp
                    .solid_vel
                    .map_or(0.0, |c| c.level(level)[t as usize][slot] as f64);
                out.constant += scale * v;
                out.star += scale * v;
                true
            }
            local => {
                let gt = self.level_offset[level as usize] + t as usize;
                out.cols.push((
                    (gt * BLOCKS_PER_TILE + block_of_slot(slot)) as u32,
                    local as u8,
                ));
                out.coeffs.push(scale);
                out.star += scale * self.inp.ustar.level(level)[t as usize][slot] as f64;
                true
            }
        }
    }

    /// Number of the four edges of orientation (a, b) around voxel `q` (local coordinates)
    /// that take a share of its volume: those inside the domain. An edge whose other voxels
    /// all exist at this level is sampled here; one reaching into a coarser leaf is covered
    /// by the coarser level's transition edge (see [`Self::rows`]); the share of an edge
    /// reaching outside the domain goes to the voxel's other edges.
    fn good_edges(loc: &Local, q: I64Vec3, a: usize, b: usize) -> usize {
        let ex = |c: I64Vec3| loc.status[nb_index(c)] != Vox::Absent;
        let mut n = 0;
        for da in [-1, 1] {
            for db in [-1, 1] {
                let pa = q + unit(a) * da;
                let pb = q + unit(b) * db;
                if ex(pa) && ex(pb) && ex(pa + unit(b) * db) {
                    n += 1;
                }
            }
        }
        n
    }

    /// Whether the face is a Dirichlet (solid) face.
    fn is_solid(&self, loc: &Local, level: u8, axis: usize, g: I64Vec3) -> bool {
        self.owner(loc, level, axis, g)
            .is_some_and(|(t, slot)| self.kinds[level as usize][t as usize][slot] == SOLID)
    }

    /// Adds `scale` × the mean of 5 × 5 level-(l+1) faces in fine row `fine` along `across`,
    /// centred on the lower `axis` face of level-l voxel `g` (which lies between two refined
    /// voxels): the fine faces next to a resolution jump, used instead of the 25-face mean of
    /// the coarse face by the edge that straddles the jump. Exact for linear fields; adjacent
    /// coarse edges cover disjoint patches, so every fine face of the row is coupled once.
    /// `solid`: the coarse face at the other end of the difference is a solid (Dirichlet)
    /// face; the patch is used only when all its faces agree (a wall through the coarse
    /// face's centre has liquid fine faces on one side of it and solid ones on the other, so
    /// their mean is no value at the wall and the difference would shear a flow along it).
    #[allow(clippy::too_many_arguments)]
    fn add_near_row(
        &self,
        loc: &Local,
        level: u8,
        axis: usize,
        g: I64Vec3,
        across: usize,
        fine: i64,
        solid: bool,
        scale: f64,
        out: &mut Terms,
    ) -> bool {
        let along = 3 - axis - across;
        let faces = (0..25).map(|m| {
            let mut f = g * TILE;
            f[across] = fine;
            f[along] += m % 5;
            f[axis] += m / 5 - 2;
            f
        });
        if !faces.clone().all(|f| {
            self.active(loc, level + 1, axis, f) && self.is_solid(loc, level + 1, axis, f) == solid
        }) {
            return false;
        }
        for f in faces {
            self.add_face(loc, level + 1, axis, f, scale / 25.0, out);
        }
        true
    }

    /// Adds `∂u_a/∂x_b` at the edge with corner voxel `k` (the edge at the (−a, −b) corner of
    /// k); `hi_rr` / `lo_rr`: the upper / lower a-face lies between two refined voxels (so
    /// the difference runs from the coarse face to the fine row next to the jump).
    #[allow(clippy::too_many_arguments)]
    fn add_derivative(
        &self,
        loc: &Local,
        level: u8,
        h: f64,
        a: usize,
        b: usize,
        k: I64Vec3,
        hi_rr: bool,
        lo_rr: bool,
        out: &mut Terms,
    ) -> bool {
        let lo = k - unit(b);
        if hi_rr == lo_rr {
            return self.add_face(loc, level, a, k, 1.0 / h, out)
                && self.add_face(loc, level, a, lo, -1.0 / h, out);
        }
        // Coarse face centre to fine face centre: h/2 + h/10.
        let d = 0.6 * h;
        if hi_rr {
            let solid = self.is_solid(loc, level, a, lo);
            self.add_near_row(loc, level, a, k, b, k[b] * TILE, solid, 1.0 / d, out)
                && self.add_face(loc, level, a, lo, -1.0 / d, out)
        } else {
            let solid = self.is_solid(loc, level, a, k);
            self.add_face(loc, level, a, k, 1.0 / d, out)
                && self.add_near_row(loc, level, a, lo, b, k[b] * TILE - 1, solid, -1.0 / d, out)
        }
    }

    fn rows(&self, id: TileId, loc: &Local) -> TileRows {
        let mut rows = TileRows::default();
        let mut t = Terms::default();
        let (l, h) = (loc.level, loc.h);
        let vol = h * h * h;
        let (dt, rho) = (self.inp.dt, self.inp.rho);
        let kinds = &self.kinds[l as usize][id.index as usize];
        for v in 0..125 {
            let c = voxel_local(v);
            let i = nb_index(c);
            let g = loc.origin + c;
            if loc.status[i] == Vox::Leaf {
                let f = fraction(loc.phi[i], h);
                for a in 0..3 {
                    // Mass: half the voxel's liquid volume on each of its two faces.
                    for side in [g, g + unit(a)] {
                        t.clear();
                        if self.add_face(loc, l, a, side, 1.0, &mut t) {
                            rows.push(&t, 0.5 * rho * vol * f, t.constant - t.star, true);
                        }
                    }
                    // Diagonal strain rate ε_aa at the voxel centre.
                    t.clear();
                    if self.add_face(loc, l, a, g + unit(a), 1.0 / h, &mut t)
                        && self.add_face(loc, l, a, g, -1.0 / h, &mut t)
                    {
                        let w = 2.0 * dt * loc.mu[i] * vol * f;
                        rows.push(&t, w, t.constant, false);
                    }
                }
            }
            // Off-diagonal strain rates γ_ab on the edges at the (+a, +b) corner of voxel v.
            for (a, b) in [(0usize, 1usize), (0, 2), (1, 2)] {
                let quad = [c, c + unit(a), c + unit(b), c + unit(a) + unit(b)];
                let exists =
                    |q: &I64Vec3| matches!(loc.status[nb_index(*q)], Vox::Leaf | Vox::Refined);
                if !quad.iter().all(exists) {
                    continue;
                }
                let mut owners = 0.0;
                let (mut phi, mut mu) = (0.0, 0.0);
                let mut refined = [false; 4];
                for (r, &q) in refined.iter_mut().zip(&quad) {
                    let j = nb_index(q);
                    phi += 0.25 * loc.phi[j];
                    mu += 0.25 * loc.mu[j];
                    match loc.status[j] {
                        Vox::Leaf => owners += 1.0 / Self::good_edges(loc, q, a, b) as f64,
                        // The fine voxels' half-cell next to the jump (h² · h/5 / 4 each).
                        Vox::Refined => {
                            owners += 0.05;
                            *r = true;
                        }
                        _ => {}
                    }
                }
                if refined.iter().all(|&r| r) {
                    continue;
                }
                let w = dt * mu * vol * owners * fraction(phi, h);
                if w <= 0.0 {
                    continue;
                }
                let k = g + unit(a) + unit(b);
                t.clear();
                let (r0, r1, r2, r3) = (refined[0], refined[1], refined[2], refined[3]);
                if self.add_derivative(loc, l, h, a, b, k, r2 && r3, r0 && r1, &mut t)
                    && self.add_derivative(loc, l, h, b, a, k, r1 && r3, r0 && r2, &mut t)
                {
                    rows.push(&t, w, t.constant, false);
                }
            }
        }
        // A floor on each unknown's own-level mass keeps M positive where its liquid side is
        // a coarser voxel (whose mass reaches the face only through the 25-face mean).
        for (slot, &kind) in kinds.iter().enumerate() {
            if kind >= SOLID {
                continue;
            }
            let (axis, c) = face_local(slot);
            let mut m = 0.0;
            for q in [c - unit(axis), c] {
                let j = nb_index(q);
                if loc.status[j] == Vox::Leaf {
                    m += 0.5 * fraction(loc.phi[j], h);
                }
            }
            if m < MIN_MASS_FRACTION {
                t.clear();
                self.add_face(loc, l, axis, loc.origin + c, 1.0, &mut t);
                let w = rho * vol * (MIN_MASS_FRACTION - m);
                rows.push(&t, w, t.constant - t.star, true);
            }
        }
        rows
    }
}

impl ViscositySystem {
    /// Builds the system of one step, or `None` when μ is zero everywhere.
    pub fn assemble(
        tree: &TileTree,
        velocity: &FaceChannel,
        params: &ViscosityParams,
    ) -> Result<Option<Self>, PdeError> {
        check_params(params)?;
        let topo = tree.topology();
        check_faces(topo, velocity)?;
        let phi = tree.channel::<f32>(params.liquid_phi)?;
        let (mu, mu_const) = match params.viscosity {
            Viscosity::Constant(m) => (None, m),
            Viscosity::Channel(name) => (Some(tree.channel::<f32>(name)?), 0.0),
        };
        check_voxels(tree, phi, false)?;
        let mu_max = match mu {
            Some(c) => check_voxels(tree, c, true)?,
            None => mu_const,
        };
        if mu_max == 0.0 {
            return Ok(None);
        }
        let (solid_phi, solid_vel) = match params.solid {
            Some(s) => {
                let c = tree.channel::<f32>(s.phi)?;
                check_voxels(tree, c, false)?;
                if let Some(v) = s.velocity {
                    check_faces(topo, v)?;
                }
                (Some(c), s.velocity)
            }
            None => (None, None),
        };
        let inp = Inputs {
            topo,
            phi,
            mu,
            mu_const,
            solid_phi,
            solid_vel,
            ustar: velocity,
            dt: params.dt,
            rho: params.density,
        };

        // Pass 1: face kinds and block sizes, per tile.
        let nl = topo.num_levels();
        let mut kinds = Vec::with_capacity(nl as usize);
        let mut sizes = Vec::new();
        let mut level_offset = Vec::with_capacity(nl as usize + 1);
        for l in 0..nl {
            level_offset.push(sizes.len() / BLOCKS_PER_TILE);
            let out = tree.map_tiles(l, |id| {
                let loc = inp.local(id);
                inp.classify(id, &loc)
            })?;
            let mut level = Vec::with_capacity(out.len());
            for r in out {
                let (k, c) = r?;
                level.push(k);
                sizes.extend_from_slice(&c);
            }
            kinds.push(level);
        }
        level_offset.push(sizes.len() / BLOCKS_PER_TILE);
        let columns = BlockPartition::from_sizes(&sizes).map_err(PdeError::Assembly)?;

        // Pass 2: the sample rows of every tile.
        let builder = Builder {
            inp: &inp,
            kinds: &kinds,
            level_offset: &level_offset,
            columns: &columns,
        };
        let mut tile_rows = Vec::new();
        for l in 0..nl {
            tile_rows.extend(tree.map_tiles(l, |id| {
                let loc = inp.local(id);
                builder.rows(id, &loc)
            })?);
        }
        // Rows in blocks of at most 125, tile by tile.
        let mut row_sizes = Vec::new();
        for r in &tile_rows {
            let mut s = 0;
            while s < r.len() {
                let n = (r.len() - s).min(MAX_BLOCK);
                row_sizes.push(n);
                s += n;
            }
        }
        let rows = BlockPartition::from_sizes(&row_sizes).map_err(PdeError::Assembly)?;
        // The tiles' rows concatenated (row order = the row blocks' order), written block by
        // block into B; A = BᵀB per block row from Bᵀ and these rows.
        let entries: usize = tile_rows.iter().map(|r| r.cols.len()).sum();
        let mut samples_rm = RowMajor::with_capacity(rows.len(), entries);
        for r in &tile_rows {
            for k in 0..r.len() {
                let (a, b) = (r.ptr[k] as usize, r.ptr[k + 1] as usize);
                samples_rm.push_row(&r.cols[a..b], &r.vals[a..b]);
            }
        }
        let consts: Vec<f64> = tile_rows
            .iter()
            .flat_map(|r| r.consts.iter().copied())
            .collect();
        let mass_row: Vec<bool> = tile_rows
            .iter()
            .flat_map(|r| r.mass.iter().copied())
            .collect();
        drop(tile_rows);
        let samples = samples_rm
            .to_matrix::<f64>(&rows, &columns)
            .map_err(PdeError::Assembly)?;
        let bt = samples.transpose();
        let matrix = samples_rm
            .gram::<f32>(&bt, None)
            .map_err(PdeError::Assembly)?;
        drop(samples_rm);
        let mut rhs = vec![0.0; columns.len()];
        bt.spmv(&consts, &mut rhs).map_err(PdeError::Assembly)?;
        rhs.iter_mut().for_each(|r| *r = -*r);

        // u* at the unknowns (for the initial guess) and the solid values to write back.
        let mut ustar = vec![0.0; columns.len()];
        let mut solid_values = Vec::with_capacity(nl as usize);
        for l in 0..nl {
            let per_tile = tree.map_tiles(l, |id| {
                let k = &kinds[l as usize][id.index as usize];
                let u = &velocity.level(l)[id.index as usize];
                let mut unknowns = Vec::new();
                let mut solids = Vec::new();
                for (slot, &kind) in k.iter().enumerate() {
                    if kind == SOLID {
                        let v = solid_vel.map_or(0.0, |c| c.level(l)[id.index as usize][slot]);
                        if !v.is_finite() {
                            return Err(PdeError::NonFinite {
                                channel: solid_vel.map_or("", |c| c.name()).to_string(),
                                tile: id,
                                index: slot,
                                value: v,
                            });
                        }
                        solids.push((slot as u16, v));
                    } else if kind < SOLID {
                        if !u[slot].is_finite() {
                            return Err(PdeError::NonFinite {
                                channel: velocity.name().to_string(),
                                tile: id,
                                index: slot,
                                value: u[slot],
                            });
                        }
                        unknowns.push((builder.unknown(l, id.index, slot, kind), u[slot]));
                    }
                }
                Ok((unknowns, solids))
            })?;
            let mut level = Vec::with_capacity(per_tile.len());
            for r in per_tile {
                let (unknowns, solids) = r?;
                for (i, v) in unknowns {
                    ustar[i] = v as f64;
                }
                level.push(solids);
            }
            solid_values.push(level);
        }
        Ok(Some(Self {
            kinds,
            level_offset,
            columns,
            matrix,
            rhs,
            samples,
            mass_row,
            ustar,
            solid_values,
        }))
    }

    /// Number of unknowns (liquid faces).
    pub fn len(&self) -> usize {
        self.columns.len()
    }

    pub fn is_empty(&self) -> bool {
        self.columns.is_empty()
    }

    /// The matrix `M + Δt EᵀWE` (= `BᵀB`).
    pub fn matrix(&self) -> &SegmentedMatrix<f32> {
        &self.matrix
    }

    /// The right-hand side `M u* − Δt EᵀW c` (c: the solid values' contribution).
    pub fn rhs(&self) -> &[f64] {
        &self.rhs
    }

    /// The unknown of face `slot` of tile `tile` (`None`: not a liquid face, or not owned).
    pub fn unknown(&self, tile: TileId, slot: usize) -> Option<usize> {
        let kind = *self
            .kinds
            .get(tile.level as usize)?
            .get(tile.index as usize)?
            .get(slot)?;
        (kind < SOLID).then(|| {
            let gt = self.level_offset[tile.level as usize] + tile.index as usize;
            self.columns
                .offset(gt * BLOCKS_PER_TILE + block_of_slot(slot))
                + kind as usize
        })
    }

    /// u* at the unknowns.
    pub fn initial_guess(&self) -> Vec<f64> {
        self.ustar.clone()
    }

    /// Solves `A x = b` by PCG from `x`.
    pub fn solve(
        &self,
        x: &mut [f64],
        params: &ViscosityParams,
    ) -> Result<crate::sparse::SolveReport, PdeError> {
        let opts = PcgOptions {
            rel_tol: params.rel_tol,
            max_iter: params.max_iter,
        };
        if self.is_empty() {
            return Ok(crate::sparse::SolveReport {
                iterations: 0,
                relative_residual: 0.0,
                converged: true,
            });
        }
        let solver = |error| PdeError::Solver {
            system: "viscosity",
            unknowns: self.len(),
            error,
        };
        match params.preconditioner {
            ViscosityPreconditioner::Amg => {
                let mut p =
                    AmgPreconditioner::new(&self.matrix, &AmgOptions::default()).map_err(solver)?;
                pcg(&self.matrix, &self.rhs, x, &mut p, &opts)
            }
            ViscosityPreconditioner::Jacobi => {
                let mut p = Jacobi::new(&self.matrix).map_err(solver)?;
                pcg(&self.matrix, &self.rhs, x, &mut p, &opts)
            }
        }
        .map_err(solver)
    }

    /// `½ uᵀ M u` over the liquid faces (the mass rows of `B`).
    pub fn kinetic_energy(&self, x: &[f64]) -> Result<f64, PdeError> {
        let mut y = vec![0.0f64; self.samples.num_rows()];
        self.samples.spmv(x, &mut y).map_err(PdeError::Assembly)?;
        Ok(0.5
            * y.iter()
                .zip(&self.mass_row)
                .filter(|(_, &m)| m)
                .map(|(v, _)| v * v)
                .sum::<f64>())
    }

    /// Writes a solution into `velocity`: unknown faces, solid faces (the solid velocity),
    /// then restriction to the faces next to finer voxels and the mirrors.
    pub fn write(
        &self,
        tree: &TileTree,
        x: &[f64],
        velocity: &mut FaceChannel,
    ) -> Result<(), PdeError> {
        if x.len() != self.len() {
            return Err(PdeError::Assembly(SparseError::DimensionMismatch {
                what: "viscosity solution",
                expected: self.len(),
                got: x.len(),
            }));
        }
        let topo = tree.topology();
        check_faces(topo, velocity)?;
        for l in 0..topo.num_levels() {
            let blocks = velocity.level(l);
            let new: Vec<FaceBlock> = tree.map_tiles(l, |id| {
                let t = id.index as usize;
                let mut b = blocks[t];
                let gt = self.level_offset[l as usize] + t;
                for (slot, &kind) in self.kinds[l as usize][t].iter().enumerate() {
                    if kind < SOLID {
                        let i = self
                            .columns
                            .offset(gt * BLOCKS_PER_TILE + block_of_slot(slot))
                            + kind as usize;
                        b[slot] = x[i] as f32;
                    }
                }
                for &(slot, v) in &self.solid_values[l as usize][t] {
                    b[slot as usize] = v;
                }
                b
            })?;
            velocity.level_mut(l).copy_from_slice(&new);
        }
        velocity.restrict(topo);
        Ok(())
    }
}

fn check_params(p: &ViscosityParams) -> Result<(), PdeError> {
    let bad = |name, value: f64, expected| {
        Err(PdeError::BadParameter {
            name,
            value,
            expected,
        })
    };
    if !(p.dt.is_finite() && p.dt > 0.0) {
        return bad("dt", p.dt, "a finite time step > 0");
    }
    if !(p.density.is_finite() && p.density > 0.0) {
        return bad("density", p.density, "a finite density > 0");
    }
    if let Viscosity::Constant(m) = p.viscosity {
        if !(m.is_finite() && m >= 0.0) {
            return bad("viscosity", m, "a finite viscosity >= 0");
        }
    }
    if !(p.rel_tol.is_finite() && p.rel_tol > 0.0) {
        return bad("rel_tol", p.rel_tol, "a finite tolerance > 0");
    }
    if p.max_iter == 0 {
        return bad("max_iter", 0.0, "at least one iteration");
    }
    Ok(())
}

/// Checks that a voxel channel is finite (and ≥ 0 if `non_negative`) at every leaf voxel;
/// returns its maximum over the leaves.
fn check_voxels(tree: &TileTree, c: &Channel<f32>, non_negative: bool) -> Result<f64, PdeError> {
    let topo = tree.topology();
    let mut max = 0.0f64;
    for l in 0..topo.num_levels() {
        let per_tile = tree.map_tiles(l, |id| {
            let mask = topo.child_mask(id).unwrap_or_default();
            let b = &c.level(l)[id.index as usize];
            let mut m = f64::NEG_INFINITY;
            for (v, &x) in b.iter().enumerate() {
                if mask >> v & 1 == 1 {
                    continue;
                }
                if !x.is_finite() {
                    return Err(PdeError::NonFinite {
                        channel: c.spec.name.clone(),
                        tile: id,
                        index: v,
                        value: x,
                    });
                }
                if non_negative && x < 0.0 {
                    return Err(PdeError::OutOfRange {
                        channel: c.spec.name.clone(),
                        tile: id,
                        index: v,
                        value: x,
                        expected: "a value >= 0",
                    });
                }
                m = m.max(x as f64);
            }
            Ok(m)
        })?;
        for r in per_tile {
            max = max.max(r?);
        }
    }
    Ok(max)
}
