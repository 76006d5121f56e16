//! The explicit state of the liquid step and its set-up: the tile tree over a closed
//! simulation box (with the liquid and solid level sets as channels), the particles, the grid
//! velocity of the last step, the refinement criterion, the clock, and counters and reports
//! of what the steps did.

use super::extrapolate::{extrapolate_faces, known_faces, ExtrapolateOptions};
use super::refine::{
    refine_tree, refine_tree_with, Adaptivity, ColliderBand, ColliderRefine, RefineCriterion,
    VoxelVote,
};
use super::FlipError;
use crate::levelset::{
    mirror_through_walls, particles_to_levelset, redistance, CoarseSpheres, Collider,
    ParticleOptions, Placed, RedistanceOptions,
};
use crate::math::{
    central_differences, voxel_local, Aabb, DVec3, I64Vec3, Interp, Vec3, TILE, TILE_VOXELS,
};
use crate::particles::{
    p2g, reseed, AdvectOptions, FaceField, Liquid, Particles, ReseedOptions, Sdf,
};
use crate::pde::{PressureOptions, PressureReport};
use crate::tree::face::FaceChannel;
use crate::tree::{ChannelSpec, Restriction, TileId, TileTree, Topology, TreeSpec};
use rayon::prelude::*;

/// The f32 channel of the liquid level set (negative in the liquid).
pub const LIQUID: &str = "liquid";
/// Packing above the reseeding target the density control tolerates (a fraction of it): the
/// counts of a well-mixed liquid scatter around the target, and spreading every voxel above it
/// would grow the liquid (measured before the closed-face FLIP change, τ = 0.1 s: the main dam
/// break ended within 0.3% of its volume with 0.25, at −15% with 0.5).
pub const DENSITY_SLACK: f64 = 0.25;
/// The f32 channel of the density control's target divergence (1/s) per leaf voxel (see
/// [`LiquidParams::density_control`]); made on the first step that uses it.
pub const EXPANSION: &str = "expansion";
/// The f32 channel of the particles' level set continued through the box walls by reflection
/// (negative in the liquid): its zero set is the free surface alone, so the refinement band
/// follows the free surface and not the wetted walls. [`LIQUID`] is this clipped to the box.
pub const FREE_SURFACE: &str = "free_surface";
/// The f32 channel of the solid level set: the box walls and the colliders (negative inside).
pub const SOLID: &str = "solid";
/// The f32 channel of the last pressure projection's pressure (Pa) at the liquid leaf voxels
/// (0 elsewhere, parents the mean of their children): the next step's pressure solve starts
/// from it ([`crate::pde::PressureOptions::warm_start`]); refinement resamples it with the
/// other channels. Made on the first step that keeps it.
pub const PRESSURE: &str = "pressure";
/// The f32 channel of the first collider's signed distance, for collider-driven refinement;
/// a criterion's [`super::ColliderBand`]s on this channel are the default bands of every
/// collider of a step (see [`ColliderRefine::Default`]).
pub const COLLIDER: &str = "collider";

/// The f32 channel holding the distance of collider `i` of a step ([`COLLIDER`] for the
/// first, `collider.<i>` for the others), present while the collider attracts resolution.
pub fn collider_channel(i: usize) -> String {
    if i == 0 {
        COLLIDER.to_string()
    } else {
        format!("{COLLIDER}.{i}")
    }
}

/// Whether `name` is a channel of [`collider_channel`].
fn is_collider_channel(name: &str) -> bool {
    name == COLLIDER
        || name
            .strip_prefix(COLLIDER)
            .and_then(|r| r.strip_prefix('.'))
            .is_some_and(|i| !i.is_empty() && i.bytes().all(|b| b.is_ascii_digit()))
}

/// Most level-0 tiles a simulation box may need (keeps a typo in the box from allocating the
/// machine away).
pub const MAX_ROOTS: usize = 4096;

/// How the grid velocity updates the particles.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TransferKind {
    /// FLIP blended with PIC: `ratio` of FLIP (0.95–0.99 is usual; 1 is pure FLIP).
    Flip { ratio: f32 },
    /// Affine particle-in-cell (no noise, little dissipation).
    Apic,
}

/// Physical and numerical parameters of the step.
#[derive(Clone, Debug)]
pub struct LiquidParams {
    /// Body force (m/s²).
    pub gravity: DVec3,
    /// Liquid density (kg/m³).
    pub density: f64,
    pub transfer: TransferKind,
    /// Particle advection (substeps at `advect.cfl` finest voxels of the maximum grid speed).
    pub advect: AdvectOptions,
    /// A frame is split into steps of at most `step_cfl` finest voxels at the maximum grid
    /// speed; infinity (the default) is one step per frame, the seed's setting.
    pub step_cfl: f64,
    /// A step is at most `wave_cfl · √(h / |g|)` seconds (h the finest voxel): the free
    /// surface moves with the velocity the pressure computed from the previous surface, and
    /// that explicit coupling amplifies the grid-scale gravity waves of a resting surface when
    /// the step is longer (water on a shelf at 16 voxels per metre reaches 0.5–0.9 m/s in 5 s
    /// at 10 steps per second, and stays below 0.2 m/s at 0.3, see docs/liquid-step.md).
    /// Infinity (the default, the seed's one step per frame) turns the limit off: the extra
    /// steps also double the volume an uncontrolled dam break gains, so the limit is opt-in
    /// until the volume drift is fixed.
    pub wave_cfl: f64,
    /// Upper bound on the steps of one frame.
    pub max_steps: u32,
    /// Particles per leaf voxel (the target of reseeding and deletion).
    pub reseed: ReseedOptions,
    pub pressure: PressureOptions,
    /// Layers of faces the grid velocity is extrapolated into air.
    pub extrapolate_layers: u32,
    /// Particle radius for the surface level set, in voxels of each particle's own leaf.
    pub radius: f32,
    /// Kernel radius of the surface's averaged spheres, in finest voxels.
    pub kernel: f32,
    /// Redistancing passes of the surface level set (a narrow band is all the step needs).
    pub redistance_passes: usize,
    /// Volume control: when the liquid's volume drifts from its target, the pressure solve
    /// asks every liquid voxel for the uniform divergence `−(V − V₀) / (V₀ τ)` that undoes it
    /// over `τ` seconds (Kim et al. 2007, proportional term; with [`Self::volume_integral`]
    /// also their integral term, see [`volume_expansion`]). `None`: incompressible, no
    /// control.
    pub volume_control: Option<f64>,
    /// Adds the integral term to the volume control (see [`volume_expansion`]); off: the
    /// proportional term alone.
    pub volume_integral: bool,
    /// Density control: a liquid leaf voxel holding `n` particles, more than
    /// `(1 + DENSITY_SLACK) · n₀` (`n₀ = reseed.target` times the voxel's open fraction next
    /// to solids), asks the pressure solve for the divergence `(n / n₀ − 1 − DENSITY_SLACK) / τ`
    /// (at most 1/τ) that spreads them over `τ` seconds. FLIP lets particles drift closer after impacts, and
    /// the level set of packed particles holds less volume than they carry (the main dam
    /// break lost half its volume that way). Expansion only: surface voxels are legitimately
    /// part full. `None`: off (the default): it also feeds reseeding, which fills the voxels
    /// the spread particles leave, so a scene that does not pack gains volume with it (see
    /// docs/liquid-step.md, "Density control").
    pub density_control: Option<f64>,
}

impl Default for LiquidParams {
    fn default() -> Self {
        Self {
            gravity: DVec3::new(0.0, -9.81, 0.0),
            density: 1000.0,
            transfer: TransferKind::Flip { ratio: 0.97 },
            advect: AdvectOptions::default(),
            step_cfl: f64::INFINITY,
            wave_cfl: f64::INFINITY,
            max_steps: 64,
            reseed: ReseedOptions::default(),
            pressure: PressureOptions::default(),
            extrapolate_layers: 4,
            radius: 0.5,
            kernel: 2.0,
            redistance_passes: 4,
            volume_control: None,
            volume_integral: false,
            density_control: None,
        }
    }
}

impl LiquidParams {
    /// Checks every value; the error names the parameter.
    pub fn validate(&self) -> Result<(), FlipError> {
        let bad = |name: &'static str, why: String| Err(FlipError::BadParameter { name, why });
        if !self.gravity.is_finite() {
            return bad("gravity", format!("must be finite, got {}", self.gravity));
        }
        if !(self.density.is_finite() && self.density > 0.0) {
            return bad("density", format!("must be > 0, got {}", self.density));
        }
        if let TransferKind::Flip { ratio } = self.transfer {
            if !(0.0..=1.0).contains(&ratio) {
                return bad("flip_ratio", format!("must be in [0, 1], got {ratio}"));
            }
        }
        if self.step_cfl.is_nan() || self.step_cfl <= 0.0 {
            return bad("step_cfl", format!("must be > 0, got {}", self.step_cfl));
        }
        if self.wave_cfl.is_nan() || self.wave_cfl <= 0.0 {
            return bad("wave_cfl", format!("must be > 0, got {}", self.wave_cfl));
        }
        if self.max_steps == 0 {
            return bad("max_steps", "must be at least 1".into());
        }
        if !(self.advect.cfl.is_finite() && self.advect.cfl > 0.0) {
            return bad("cfl", format!("must be > 0, got {}", self.advect.cfl));
        }
        let r = &self.reseed;
        if r.target == 0 || r.min > r.target || r.max < r.target {
            return bad(
                "particles_per_voxel",
                format!(
                    "expected 1 ≤ target and min ≤ target ≤ max, got min {} target {} max {}",
                    r.min, r.target, r.max
                ),
            );
        }
        if !(self.pressure.rel_tol > 0.0 && self.pressure.rel_tol < 1.0) {
            return bad(
                "pressure_tolerance",
                format!("must be in (0, 1), got {}", self.pressure.rel_tol),
            );
        }
        if self.extrapolate_layers == 0 {
            return bad("extrapolate_layers", "must be at least 1".into());
        }
        if !(self.radius.is_finite() && self.radius > 0.0) {
            return bad("radius", format!("must be > 0 voxels, got {}", self.radius));
        }
        if !(self.kernel.is_finite() && self.kernel > 0.0) {
            return bad("kernel", format!("must be > 0 voxels, got {}", self.kernel));
        }
        if let Some(tau) = self.volume_control {
            if !(tau.is_finite() && tau > 0.0) {
                return bad("volume_control", format!("τ must be > 0 s, got {tau}"));
            }
        }
        if let Some(tau) = self.density_control {
            if !(tau.is_finite() && tau > 0.0) {
                return bad("density_control", format!("τ must be > 0 s, got {tau}"));
            }
        }
        if self.redistance_passes == 0 {
            return bad("redistance_passes", "must be at least 1".into());
        }
        Ok(())
    }
}

/// Where and how finely the liquid lives, and the liquid it starts with.
#[derive(Clone, Debug)]
pub struct LiquidSetup {
    /// The closed simulation box (its walls are solid).
    pub bounds: Aabb,
    /// Voxel size at the finest level (m).
    pub finest_voxel: f64,
    /// Levels of the tree (level 0 voxels are `finest_voxel · 5^(levels − 1)`).
    pub levels: u8,
    /// The refinement criterion's adaptivity (its channels are named by this module).
    pub adaptivity: Adaptivity,
    /// The shapes filled with liquid at the start: their union, each clipped to the box
    /// (empty: an empty domain). Their motions are read at time 0 only.
    pub fill: Vec<Collider>,
    pub fill_velocity: DVec3,
}

/// Seconds spent in each stage (summed over the steps of a frame).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTimes {
    pub advect: f64,
    pub reblock: f64,
    pub refine: f64,
    pub emit: f64,
    pub surface: f64,
    pub p2g: f64,
    pub forces: f64,
    pub colliders: f64,
    pub pressure: f64,
    pub viscosity: f64,
    pub extrapolate: f64,
    pub g2p: f64,
    pub reseed: f64,
}

impl StageTimes {
    /// Stage names in step order, with their seconds.
    pub fn named(&self) -> [(&'static str, f64); 13] {
        [
            ("advect", self.advect),
            ("reblock", self.reblock),
            ("refine", self.refine),
            ("emit", self.emit),
            ("surface", self.surface),
            ("p2g", self.p2g),
            ("forces", self.forces),
            ("colliders", self.colliders),
            ("pressure", self.pressure),
            ("viscosity", self.viscosity),
            ("extrapolate", self.extrapolate),
            ("g2p", self.g2p),
            ("reseed", self.reseed),
        ]
    }

    pub fn total(&self) -> f64 {
        self.named().iter().map(|(_, s)| s).sum()
    }

    pub(super) fn add(&mut self, o: &StageTimes) {
        self.advect += o.advect;
        self.reblock += o.reblock;
        self.refine += o.refine;
        self.emit += o.emit;
        self.surface += o.surface;
        self.p2g += o.p2g;
        self.forces += o.forces;
        self.colliders += o.colliders;
        self.pressure += o.pressure;
        self.viscosity += o.viscosity;
        self.extrapolate += o.extrapolate;
        self.g2p += o.g2p;
        self.reseed += o.reseed;
    }
}

/// How often the expensive optional stages ran since the state was made (so tests and users
/// can check that a scene pays only for what it asks).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    pub frames: u64,
    pub steps: u64,
    pub pressure_solves: u64,
    pub viscosity_solves: u64,
    pub emissions: u64,
    /// Refinement passes that asked a user vote (`Effects::refine`, `adapt_with`).
    pub user_votes: u64,
}

/// What one frame (`LiquidState::advance`) did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FrameReport {
    /// Steps the frame was split into.
    pub steps: u32,
    /// Whether `max_steps` cut the frame short of the step CFL.
    pub capped: bool,
    /// Advection substeps, summed over the steps.
    pub advect_substeps: u32,
    /// Advection substeps summed over the particles and the steps (below `advect_substeps`
    /// times the particles where tiles in slow flow took fewer, see `AdvectOptions::cfl`).
    pub particle_substeps: u64,
    /// Largest grid speed seen at the start of a step (m/s).
    pub max_speed: f64,
    pub particles: usize,
    /// Leaf voxels per level at the end of the frame.
    pub leaf_voxels: Vec<usize>,
    pub tiles: usize,
    /// Pressure CG iterations, summed over the steps, and the largest of one step.
    pub pressure_iterations: usize,
    pub pressure_iterations_max: usize,
    pub pressure_residual: f64,
    pub pressure_unknowns: usize,
    /// Relative volume error `(V − V₀) / V₀` the volume control saw at the last step.
    pub volume_error: f64,
    pub viscosity_iterations: usize,
    pub added: usize,
    pub deleted: usize,
    /// Particles dropped (left the tree, killed, or non-finite).
    pub dropped: usize,
    pub times: StageTimes,
}

/// The liquid: everything the next step needs, and nothing it can recompute.
#[derive(Clone, Debug)]
pub struct LiquidState {
    pub tree: TileTree,
    pub particles: Particles,
    /// The grid velocity of the last step (projected, extrapolated into air), on `tree`'s
    /// topology; the next step advects the particles through it.
    pub velocity: FaceChannel,
    pub criterion: RefineCriterion,
    pub bounds: Aabb,
    pub params: LiquidParams,
    /// Simulated time (s).
    pub time: f64,
    /// The volume the volume control holds (m³): the initial volume, moved to the measured
    /// one after every step that emits or kills liquid.
    pub target_volume: f64,
    /// The volume control's integral term: ∫ (V − V₀)/V₀ dt over the steps since the target
    /// last moved (s).
    pub volume_error_integral: f64,
    pub counters: Counters,
    pub last: FrameReport,
    /// How each collider of the last step attracted resolution (one entry per collider, in
    /// `Effects::colliders` order; empty before the first step or without colliders). The
    /// refinement of `set_adaptivity` and `adapt_with` between steps uses these, with the
    /// distances the step left in the collider channels.
    pub collider_refine: Vec<ColliderRefine>,
}

/// The level-0 tiles of a tree whose level-0 voxels are `h0` and whose origin is one level-0
/// voxel below `bounds.min`, covering the box with at least one level-0 voxel to spare on
/// every side past the last voxel that overlaps it (so refinement inside the box never needs a
/// new level-0 tile).
fn roots(bounds: &Aabb, h0: f64) -> Result<Vec<I64Vec3>, FlipError> {
    let n = ((bounds.max - bounds.min + 3.0 * h0) / (5.0 * h0)).ceil();
    let total = n.x * n.y * n.z;
    if !(total.is_finite() && total >= 1.0 && total <= MAX_ROOTS as f64) {
        return Err(FlipError::BadParameter {
            name: "levels",
            why: format!(
                "the box {}..{} needs {total:.0} level-0 tiles of {:.4} m (limit {MAX_ROOTS}): \
                 use more levels or a coarser finest voxel",
                bounds.min,
                bounds.max,
                5.0 * h0
            ),
        });
    }
    let n = n.as_i64vec3();
    let mut out = Vec::with_capacity(total as usize);
    for z in 0..n.z {
        for y in 0..n.y {
            for x in 0..n.x {
                out.push(I64Vec3::new(x, y, z));
            }
        }
    }
    Ok(out)
}

/// The Lipschitz bound of [`wall_distance`] (see [`ReseedOptions::solid_lipschitz`]).
pub const WALLS_LIPSCHITZ: Option<f64> = Some(1.0);

/// The wall distance of the box: negative outside the box (in the walls), positive inside.
/// It is the exact Euclidean distance to the box's surface, so it changes by at most its
/// path length ([`WALLS_LIPSCHITZ`]).
pub fn wall_distance(bounds: &Aabb, p: DVec3) -> f64 {
    -bounds.signed_distance(p)
}

/// The volume control's divergence (1/s) for a step of `dt` seconds at relative volume error
/// `x = (V − V₀)/V₀`, with time constant `tau`; `integral` (∫ x dt) is advanced by the step.
///
/// Proportional-integral (Kim et al. 2007): `−(x/τ' + ∫x dt / (4τ'²))`, τ' = max(τ, dt), the
/// critically damped gains for a volume that follows the divergence. The proportional term
/// alone leaves an offset of (loss rate × τ') against a steady loss (the main job's particles
/// pack in thin layers and its volume sat 1-2% low); the integral term removes it. The
/// integral is clamped to `|∫x dt| ≤ 0.1 τ'` (at most 2.5% per τ' of integral action; a
/// steady loss of 0.75/s needs all of it at τ = 0.033 s), so a transient (an impact's
/// splash) cannot wind it up into a long overshoot.
///
/// Without the integral (`integral = None`) it is the proportional term alone, `−x/τ'`. The
/// integral suits short times (about a step): with τ = 0.5 s the small dam break of
/// tests/flip.rs, whose volume first gains and then settles, overshoots to −4.1% with it
/// (+0.3% without), since the integral still holds the early gain when the drift reverses.
pub fn volume_expansion(x: f64, dt: f64, tau: f64, integral: Option<&mut f64>) -> f64 {
    let t = tau.max(dt);
    match integral {
        Some(i) => {
            let cap = 0.1 * t;
            *i = (*i + x * dt).clamp(-cap, cap);
            -(x / t + *i / (4.0 * t * t))
        }
        None => -x / t,
    }
}

/// One radius per particle: `radius` voxels of the particle's leaf level.
pub(super) fn particle_radii(
    particles: &Particles,
    tree: &TileTree,
    radius: f32,
) -> Result<Vec<f32>, FlipError> {
    let topo = tree.topology();
    let mut radii = vec![0.0f32; particles.len()];
    for l in 0..topo.num_levels() {
        let r = radius * topo.voxel_size(l) as f32;
        for t in 0..topo.tiles_at(l) as u32 {
            let range = particles
                .tile_range(topo, TileId::new(l, t))
                .map_err(|e| FlipError::stage("surface", e))?;
            radii[range].fill(r);
        }
    }
    Ok(radii)
}

/// The redistancing of the step's level sets: `params.redistance_passes` passes to a
/// thousandth of a voxel. The step reads only the refinement band and the sign (a pass moves
/// the distance a tile, five voxels, past the interface), so it stops long before the whole
/// domain holds its distance. In `P` passes the interface's distances reach the tiles within
/// `P − 1` tiles of it; only those are kept exact (the band), and only the tiles they read are
/// swept, the same values there as sweeping every tile (the others keep their sign and the
/// prolonged coarser distance they would have been swept from).
pub(super) fn narrow_band(params: &LiquidParams) -> RedistanceOptions {
    RedistanceOptions {
        max_passes: params.redistance_passes,
        tolerance: 1e-3,
        band: Some(params.redistance_passes - 1),
        ..RedistanceOptions::default()
    }
}

/// The surface level set of the particles into [`LIQUID`]: Zhu & Bridson's averaged spheres
/// (kernel radius `params.kernel` finest voxels, particle radius `params.radius` voxels of each
/// particle's leaf), continued through the walls by reflection and redistanced in a narrow
/// band (the step only needs the band and the sign) into [`FREE_SURFACE`], and that clipped to
/// the box into [`LIQUID`] (liquid never lies in the walls, so volumes and the pressure's
/// liquid voxels stay inside). The colliders given with a Lipschitz bound of their distance
/// are wetted the same way: see [`collider_images`]; the step clips [`LIQUID`] to them once
/// it has filled [`SOLID`].
pub(super) fn surface(
    tree: &mut TileTree,
    particles: &Particles,
    params: &LiquidParams,
    bounds: &Aabb,
    colliders: &[(Placed<'_>, f64)],
) -> Result<(), FlipError> {
    let mut radii = particle_radii(particles, tree, params.radius)?;
    let finest = tree.topology().voxel_size(tree.spec().levels - 1) as f32;
    let mut opts = ParticleOptions::with_radius(params.radius * finest);
    opts.kernel = params.kernel * finest;
    opts.skip_interior = true;
    opts.redistance = narrow_band(params);
    opts.mirror = Some(*bounds);
    opts.coarse = CoarseSpheres::Volume;
    // Mirror images of the particles within a kernel radius of a wall: the averaged spheres
    // then see liquid continue into the wall, as a wetted wall should, instead of pulling the
    // surface away from it.
    let reach = opts.kernel.max(2.0 * opts.radius);
    let (lo, hi) = (bounds.min.as_vec3(), bounds.max.as_vec3());
    let images = |(&p, &r): (&Vec3, &f32)| {
        let mut out = [None; 6];
        for a in 0..3 {
            if p[a] - lo[a] < reach {
                let mut q = p;
                q[a] = 2.0 * lo[a] - p[a];
                out[2 * a] = Some((q, r));
            }
            if hi[a] - p[a] < reach {
                let mut q = p;
                q[a] = 2.0 * hi[a] - p[a];
                out[2 * a + 1] = Some((q, r));
            }
        }
        out.into_iter().flatten()
    };
    // In particle order, each particle's images in axis order (rayon's collect keeps the
    // order, so the spheres and their sums do not depend on the thread count).
    const CHUNK: usize = 1 << 14;
    let chunks: Vec<(Vec<Vec3>, Vec<f32>)> = particles
        .positions()
        .par_chunks(CHUNK)
        .zip(radii.par_chunks(CHUNK))
        .map(|(p, r)| p.iter().zip(r).flat_map(images).unzip())
        .collect();
    let extra: usize = chunks.iter().map(|c| c.0.len()).sum();
    let mut positions = Vec::with_capacity(particles.len() + extra);
    positions.extend_from_slice(particles.positions());
    radii.reserve(extra);
    for (p, r) in &chunks {
        positions.extend_from_slice(p);
        radii.extend_from_slice(r);
    }
    if !colliders.is_empty() {
        let h = tree.topology().voxel_size(tree.spec().levels - 1);
        let (p, r) = collider_images(tree.topology(), particles, &radii, colliders, reach, h)?;
        positions.extend_from_slice(&p);
        radii.extend_from_slice(&r);
    }
    particles_to_levelset(tree, FREE_SURFACE, &positions, Some(&radii), &opts)
        .map_err(|e| FlipError::stage("surface", e))?;
    let (topo, free, liquid) = tree.split_pair::<f32, f32>(FREE_SURFACE, LIQUID)?;
    for l in 0..topo.num_levels() {
        liquid.level_mut(l).copy_from_slice(free.level(l));
    }
    // Clipped to the whole box (the liquid ends at the walls). Clipping only the voxels
    // centred in the walls let resting water drift (0.5 m/s against 0.1 m/s in tests/flip.rs).
    map_box(tree, bounds, |x, d| x.max(d))?;
    Ok(())
}

/// Mirror images of the particles within `reach` of a collider, reflected through its
/// surface (`x − 2 d ∇d`, the gradient by central differences 0.1 `h` wide), so that the
/// averaged spheres see the liquid continue into a submerged collider as they do into the
/// walls. Without them the kernel's mean moves away from the solid and leaves a film of "air"
/// around it: the pressure then holds `p = 0` a fraction of a voxel from the solid under the
/// full depth of water, and the faces beside that film took 9–11 m/s around a ball moving at
/// 3 m/s in `graphs/deep_pool_drop.json`. An image is kept only where the collider is still
/// solid `reach` past it, so no image reaches through a thin solid to its other side.
/// `colliders` pairs each collider with a bound `L` of how fast its distance changes: a
/// tile whose centre is more than `reach + L · (half-diagonal)` away has no particle within
/// reach and is skipped. `radii` are the particles' own (the images keep them). In particle
/// order, colliders in order within a particle: the same spheres at any thread count.
fn collider_images(
    topo: &Topology,
    particles: &Particles,
    radii: &[f32],
    colliders: &[(Placed<'_>, f64)],
    reach: f32,
    h: f64,
) -> Result<(Vec<Vec3>, Vec<f32>), FlipError> {
    let reach = reach as f64;
    let e = 0.1 * h;
    let spec = *topo.spec();
    let tiles: Vec<TileId> = (0..topo.num_levels())
        .flat_map(|l| topo.level_tiles(l))
        .collect();
    let per_tile: Vec<(Vec<Vec3>, Vec<f32>)> = tiles
        .par_iter()
        .map(|&id| {
            let range = particles
                .tile_range(topo, id)
                .map_err(|e| FlipError::stage("surface", e))?;
            let mut out = (Vec::new(), Vec::new());
            if range.is_empty() {
                return Ok(out);
            }
            let hl = topo.voxel_size(id.level);
            let centre =
                spec.voxel_centre(id.level, topo.tile_origin_voxel(id)?) + DVec3::splat(2.0 * hl);
            let half_diagonal = 2.5 * hl * 3f64.sqrt();
            let near: Vec<&Placed<'_>> = colliders
                .iter()
                .filter(|(c, l)| {
                    let d = c.distance(centre);
                    d - l * half_diagonal < reach && d + l * half_diagonal > 0.0
                })
                .map(|(c, _)| c)
                .collect();
            if near.is_empty() {
                return Ok(out);
            }
            let positions = &particles.positions()[range.clone()];
            for (p, &r) in positions.iter().zip(&radii[range]) {
                let x = p.as_dvec3();
                for c in &near {
                    let d = c.distance(x);
                    if !(d >= 0.0 && d < reach) {
                        continue;
                    }
                    let n = central_differences(|p| c.distance(p), x, e).normalize_or_zero();
                    if n == DVec3::ZERO || c.distance(x - (2.0 * d + reach) * n) >= 0.0 {
                        continue;
                    }
                    out.0.push((x - 2.0 * d * n).as_vec3());
                    out.1.push(r);
                }
            }
            Ok(out)
        })
        .collect::<Result<_, FlipError>>()?;
    let n = per_tile.iter().map(|t| t.0.len()).sum();
    let (mut p, mut r) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for (tp, tr) in per_tile {
        p.extend(tp);
        r.extend(tr);
    }
    Ok((p, r))
}

/// Applies `f(value, signed distance to the box)` to every voxel of [`LIQUID`].
fn map_box(
    tree: &mut TileTree,
    bounds: &Aabb,
    f: impl Fn(f32, f32) -> f32 + Sync,
) -> Result<(), FlipError> {
    let (topo, ch) = tree.split_mut::<f32>(LIQUID)?;
    let spec = *topo.spec();
    for l in 0..topo.num_levels() {
        ch.level_mut(l)
            .par_iter_mut()
            .zip(topo.tile_coords(l).par_iter())
            .for_each(|(b, &tc)| {
                let o = tc * TILE;
                for (v, x) in b.iter_mut().enumerate() {
                    let c = spec.voxel_centre(l, o + voxel_local(v));
                    *x = f(*x, bounds.signed_distance(c) as f32);
                }
            });
    }
    Ok(())
}

impl LiquidState {
    /// A tree over the box refined around the fill shape, the shape filled with
    /// `params.reseed.target` particles per leaf voxel (one per sub-cell, jittered) moving at
    /// `fill_velocity`, their level set, and their grid velocity.
    pub fn new(setup: &LiquidSetup, params: LiquidParams) -> Result<Self, FlipError> {
        params.validate()?;
        let bad = |name: &'static str, why: String| Err(FlipError::BadParameter { name, why });
        let b = setup.bounds;
        if !(b.min.is_finite() && b.max.is_finite() && b.min.cmplt(b.max).all()) {
            return bad(
                "bounds",
                format!("min {} must be below max {} on every axis", b.min, b.max),
            );
        }
        if !(setup.finest_voxel.is_finite() && setup.finest_voxel > 0.0) {
            return bad(
                "finest_voxel",
                format!("must be > 0, got {}", setup.finest_voxel),
            );
        }
        if !(1..=7).contains(&setup.levels) {
            return bad("levels", format!("must be in 1..=7, got {}", setup.levels));
        }
        if !setup.fill_velocity.is_finite() {
            return bad(
                "fill_velocity",
                format!("must be finite, got {}", setup.fill_velocity),
            );
        }
        let h0 = setup.finest_voxel * 5f64.powi(setup.levels as i32 - 1);
        let spec = TreeSpec::new(b.min - DVec3::splat(h0), h0, setup.levels).map_err(|e| {
            FlipError::BadParameter {
                name: "finest_voxel",
                why: e.to_string(),
            }
        })?;
        let mut tree = TileTree::new(spec, &roots(&b, h0)?)?;
        for name in [LIQUID, FREE_SURFACE, SOLID] {
            tree.add_channel(ChannelSpec::new(
                name,
                1e30f32,
                Restriction::Mean,
                Interp::Linear,
            ))?;
        }
        let criterion = RefineCriterion {
            liquid_channel: FREE_SURFACE.into(),
            adaptivity: setup.adaptivity.clone(),
            domain: Some(b),
            liquid_slack: 0.0,
        };
        let fill = setup.fill.clone();
        for f in &fill {
            f.validate(0.0).map_err(|e| FlipError::stage("source", e))?;
        }
        // The union's distance is exact outside the shapes and a bound inside where two
        // overlap, which is all refinement and seeding read (the surface is rebuilt from the
        // particles below).
        let placed: Vec<_> = fill.iter().map(|f| f.at(0.0)).collect();
        let shape = |p: DVec3| -> f64 {
            let d = placed
                .iter()
                .fold(f64::INFINITY, |d, f| d.min(f.distance(p)));
            if d.is_finite() {
                d.max(-wall_distance(&b, p))
            } else {
                1e30
            }
        };
        // Refine around the shape's free surface, one level per pass: its exact distance
        // continued through the walls by reflection and redistanced, so that where the shape
        // meets a wall there is no surface to refine (as in the step's level set). The
        // criterion reads the distance within its band (a few voxels of each level) and the
        // sign, so the step's narrow band serves: full redistancing (500 passes to 1e-4)
        // took 75 CPU s of the 64³ bench scene's set-up for the same tree.
        // Where a level has no zero crossing at all (a shape smaller than its voxels),
        // redistancing leaves the far value: the shape's own distance stands there
        // (`LIQUID` holds it meanwhile; `surface` fills it from the particles below).
        // Several shapes: each one's continued level set on its own, then their minimum, so
        // that a shape smaller than the voxels keeps its own distance next to a larger one
        // whose surface would otherwise be the only zero crossing of the level.
        let continued = |tree: &mut TileTree, f: &(dyn Fn(DVec3) -> f64 + Sync)| {
            tree.fill(|p| f(p) as f32, FREE_SURFACE)?;
            // The same values: a copy, not a second evaluation of the shapes.
            merge_into(tree, FREE_SURFACE, LIQUID, |x, y| *x = y)?;
            mirror_through_walls(tree, FREE_SURFACE, &b)
                .and_then(|()| redistance(tree, FREE_SURFACE, &narrow_band(&params)).map(|_| ()))
                .map_err(|e| FlipError::stage("source", e))?;
            merge_into(tree, LIQUID, FREE_SURFACE, |x, y| {
                if x.abs() >= 1e29 {
                    *x = y;
                }
            })
        };
        const UNION: &str = "__fill_union";
        let free_surface = |tree: &mut TileTree| -> Result<(), FlipError> {
            match fill.len() {
                0 => tree.fill(|p| shape(p) as f32, FREE_SURFACE)?,
                1 => continued(tree, &shape)?,
                _ => {
                    tree.add_channel(ChannelSpec::new(
                        UNION,
                        f32::INFINITY,
                        Restriction::Mean,
                        Interp::Linear,
                    ))?;
                    for f in &placed {
                        continued(tree, &|p| f.distance(p).max(-wall_distance(&b, p)))?;
                        merge_into(tree, FREE_SURFACE, UNION, |x, y| *x = x.min(y))?;
                    }
                    merge_into(tree, UNION, FREE_SURFACE, |x, y| *x = y)?;
                    tree.remove_channel(UNION)?;
                    tree.fill(|p| shape(p) as f32, LIQUID)?;
                }
            }
            Ok(())
        };
        free_surface(&mut tree)?;
        ensure_collider_channel(&mut tree, &criterion)?;
        for _ in 0..setup.levels {
            let s =
                refine_tree(&mut tree, &criterion).map_err(|e| FlipError::stage("refine", e))?;
            free_surface(&mut tree)?;
            if s.refined == 0 && s.coarsened == 0 {
                break;
            }
        }
        let topo = tree.topology();
        let mut particles = Particles::new();
        particles
            .reblock(topo)
            .map_err(|e| FlipError::stage("source", e))?;
        let v0 = setup.fill_velocity;
        let mut seed_velocity = FaceChannel::new("fill_velocity", topo, 0.0);
        seed_velocity.fill(topo, |axis, _| v0[axis] as f32);
        let walls = |p: DVec3| wall_distance(&b, p);
        let solids: [Sdf<'_>; 1] = [&walls];
        let fill_opts = ReseedOptions {
            min: params.reseed.target,
            max: u32::MAX,
            solid_lipschitz: WALLS_LIPSCHITZ,
            ..params.reseed
        };
        if !fill.is_empty() {
            reseed(
                &mut particles,
                topo,
                &seed_velocity,
                &Liquid::Sdf(&shape),
                &solids,
                &fill_opts,
            )
            .map_err(|e| FlipError::stage("source", e))?;
        }
        drop(seed_velocity);
        tree.fill(|p| walls(p) as f32, SOLID)?;
        surface(&mut tree, &particles, &params, &b, &[])?;
        let velocity = grid_velocity(&tree, &particles, &params)?;
        let last = FrameReport {
            particles: particles.len(),
            leaf_voxels: tree.level_stats().iter().map(|s| s.leaf_voxels).collect(),
            tiles: tree.topology().tile_count(),
            ..FrameReport::default()
        };
        let mut state = Self {
            tree,
            particles,
            velocity,
            criterion,
            bounds: b,
            params,
            time: 0.0,
            target_volume: 0.0,
            volume_error_integral: 0.0,
            counters: Counters::default(),
            last,
            collider_refine: Vec::new(),
        };
        // The shape's exact distance treats faces on the walls as surfaces; the particles'
        // surface does not (the walls are wet), so adapt once more to it.
        state.adapt()?;
        state.last.leaf_voxels = state
            .tree
            .level_stats()
            .iter()
            .map(|s| s.leaf_voxels)
            .collect();
        state.last.tiles = state.tree.topology().tile_count();
        state.last.particles = state.particles.len();
        state.target_volume = state.volume()?;
        Ok(state)
    }

    /// The finest voxel size of the tree (m).
    pub fn finest_voxel(&self) -> f64 {
        self.tree.topology().voxel_size(self.tree.spec().levels - 1)
    }

    /// Whether every face of the grid velocity is finite.
    pub fn velocity_is_finite(&self) -> bool {
        crate::particles::max_face_speed(self.tree.topology(), &self.velocity).is_ok()
    }

    /// The particle positions (m), in storage order.
    pub fn positions(&self) -> &[Vec3] {
        self.particles.positions()
    }

    /// The liquid volume (m³): every leaf voxel contributes its volume times its liquid
    /// fraction from the signed distance at its centre, `clamp(1/2 − φ/h, 0, 1)` (exact for a
    /// plane through a voxel along an axis), summed in f64 in tile order.
    pub fn volume(&self) -> Result<f64, FlipError> {
        let topo = self.tree.topology();
        let ch = self.tree.channel::<f32>(LIQUID)?;
        let mut total = 0.0f64;
        for l in 0..topo.num_levels() {
            let h = topo.voxel_size(l);
            let parts: Vec<f64> = (0..topo.tiles_at(l) as u32)
                .into_par_iter()
                .map(|t| {
                    let id = TileId::new(l, t);
                    let (Ok(mask), Ok(b)) = (topo.child_mask(id), ch.block(id)) else {
                        return 0.0;
                    };
                    (0..125)
                        .filter(|v| mask >> v & 1 == 0)
                        .map(|v| (0.5 - b[v] as f64 / h).clamp(0.0, 1.0))
                        .sum::<f64>()
                        * h
                        * h
                        * h
                })
                .collect();
            total += parts.iter().sum::<f64>();
        }
        Ok(total)
    }
}

/// The face velocities `old` (on `old_topo`) carried to `new_topo`: every face takes the value
/// of the old face field at the same level and place (the same face where it existed, else
/// interpolated from coarser faces, as the particles' interpolant reads it).
pub(super) fn resample(
    old_topo: &Topology,
    old: &FaceChannel,
    new_topo: &Topology,
) -> Result<FaceChannel, FlipError> {
    let field = FaceField::new(old_topo, old).map_err(|e| FlipError::stage("refine", e))?;
    let mut u = FaceChannel::new(old.name(), new_topo, 0.0);
    for l in 0..new_topo.num_levels() {
        u.level_mut(l)
            .par_iter_mut()
            .zip(new_topo.tile_coords(l).par_iter())
            .for_each_init(|| field.sampler(), |s, (b, &tc)| s.tile_faces(l, tc, b));
    }
    u.restrict(new_topo);
    Ok(u)
}

impl LiquidState {
    /// Brings particles and velocity to the tree after a restructure from `old_topo`:
    /// re-blocks the particles, resamples the grid velocity, and reseeds and thins the leaf
    /// voxels that are liquid by more than `inset` in the (prolonged) level set, so voxels that
    /// just became finer get their particle density before the surface is rebuilt. With
    /// `step = Some(dt)` (the level set is a step of `dt` through the grid velocity out of
    /// date) each tile takes its [`Self::local_insets`] instead, `inset` where no local bound
    /// holds.
    pub(super) fn refit(
        &mut self,
        old_topo: &Topology,
        inset: f64,
        step: Option<f64>,
        solids: &[Sdf<'_>],
        lipschitz: Option<f64>,
    ) -> Result<crate::particles::ReseedStats, FlipError> {
        let topo = self.tree.topology();
        self.particles
            .reblock(topo)
            .map_err(|e| FlipError::stage("reblock", e))?;
        self.velocity = resample(old_topo, &self.velocity, topo)?;
        let insets = step.map(|dt| self.local_insets(dt, inset));
        self.reseed(inset, insets.as_deref(), solids, lipschitz, FREE_SURFACE)
    }

    /// Per level and tile, how deep below the level set a step of `dt` ago a leaf voxel must
    /// lie to be liquid still: `dt · b + h` (`h` the finest voxel), `b` the speed bound of the
    /// grid velocity within three of the tile's voxels around it
    /// ([`crate::particles::tile_speed_bounds`]), where `dt · b` is within those three voxels
    /// (no surface point can have come from farther); `global` elsewhere. With the largest
    /// grid speed for every tile, one fast face (a splash, a spike at the ghost-fluid
    /// boundary) kept tiles just refined near a slow surface from being filled: their voxels
    /// stayed at the coarser level's density, the averaged spheres left holes there, and the
    /// holes' `p = 0` made the next spikes (docs/liquid-step.md, "Submerged colliders").
    pub(super) fn local_insets(&self, dt: f64, global: f64) -> Vec<Vec<f32>> {
        const REACH: i64 = 3;
        let topo = self.tree.topology();
        let h = topo.voxel_size(self.tree.spec().levels - 1);
        let bounds = crate::particles::tile_speed_bounds(topo, &self.velocity, REACH + 1);
        bounds
            .iter()
            .enumerate()
            .map(|(l, level)| {
                let hl = topo.voxel_size(l as u8);
                level
                    .iter()
                    .map(|&b| {
                        let d = dt * b;
                        if d.is_finite() && d <= REACH as f64 * hl {
                            (d + h).min(global) as f32
                        } else {
                            global as f32
                        }
                    })
                    .collect()
            })
            .collect()
    }

    /// Keeps the pressure of a projection in [`PRESSURE`] for the next step's initial guess.
    pub(super) fn keep_pressure(&mut self, pr: &PressureReport) -> Result<(), FlipError> {
        self.ensure_channel(PRESSURE)?;
        let levels = self.tree.topology().num_levels();
        let ch = self.tree.channel_mut::<f32>(PRESSURE)?;
        for l in 0..levels {
            ch.level_mut(l).par_iter_mut().for_each(|b| b.fill(0.0));
        }
        pr.partition
            .scatter(&pr.pressure, ch)
            .map_err(|e| FlipError::stage("pressure", e))?;
        self.tree.restrict::<f32>(PRESSURE)?;
        Ok(())
    }

    /// Adds the f32 channel `name` (background 0, parents the mean, linear) unless the tree
    /// already has it.
    fn ensure_channel(&mut self, name: &str) -> Result<(), FlipError> {
        if self.tree.channel::<f32>(name).is_err() {
            self.tree.add_channel(ChannelSpec::new(
                name,
                0.0f32,
                Restriction::Mean,
                Interp::Linear,
            ))?;
        }
        Ok(())
    }

    /// Fills [`EXPANSION`] with the density control's divergence (see
    /// [`LiquidParams::density_control`]) for the particles as they are blocked now.
    pub(super) fn density_expansion(&mut self, tau: f64) -> Result<(), FlipError> {
        self.ensure_channel(EXPANSION)?;
        let target = self.params.reseed.target as f64;
        let limit = 1.0 / tau;
        let tree = &self.tree;
        let topo = tree.topology();
        let free = tree.channel::<f32>(FREE_SURFACE)?;
        let solid = tree.channel::<f32>(SOLID)?;
        let particles = &self.particles;
        let mut levels = Vec::with_capacity(topo.num_levels() as usize);
        for l in 0..topo.num_levels() {
            let h = topo.voxel_size(l);
            let tiles: Vec<TileId> = topo.level_tiles(l).collect();
            let blocks: Result<Vec<[f32; TILE_VOXELS]>, FlipError> = tiles
                .par_iter()
                .map(|&id| {
                    let mut out = [0.0f32; TILE_VOXELS];
                    let mask = topo.child_mask(id)?;
                    let (f, s) = (free.block(id)?, solid.block(id)?);
                    for (v, o) in out.iter_mut().enumerate() {
                        if mask >> v & 1 == 1 || f[v] >= 0.0 {
                            continue;
                        }
                        // A voxel cut by a solid holds its open part's share.
                        let open = (s[v] as f64 / h + 0.5).min(1.0);
                        if open < 0.5 {
                            continue;
                        }
                        let n = particles
                            .voxel_range(topo, id, v as u8)
                            .map_err(|e| FlipError::stage("density", e))?
                            .len() as f64;
                        *o = ((n / (target * open) - 1.0 - DENSITY_SLACK) / tau).clamp(0.0, limit)
                            as f32;
                    }
                    Ok(out)
                })
                .collect();
            levels.push(blocks?);
        }
        let ch = self.tree.channel_mut::<f32>(EXPANSION)?;
        for (l, blocks) in levels.into_iter().enumerate() {
            ch.level_mut(l as u8).copy_from_slice(&blocks);
        }
        Ok(())
    }

    /// `lipschitz`: see [`ReseedOptions::solid_lipschitz`] (`Some(1.0)` when `solids` are
    /// the walls and analytic colliders).
    pub(super) fn reseed(
        &mut self,
        inset: f64,
        tile_insets: Option<&[Vec<f32>]>,
        solids: &[Sdf<'_>],
        lipschitz: Option<f64>,
        channel: &str,
    ) -> Result<crate::particles::ReseedStats, FlipError> {
        // The free surface, not the liquid clipped to the box: a voxel at a wall is as deep
        // as the free surface is far, and the walls keep particles out of the walls.
        let liquid = Liquid::ChannelInset {
            tree: &self.tree,
            name: channel,
            inset: inset as f32,
            tile_insets,
        };
        reseed(
            &mut self.particles,
            self.tree.topology(),
            &self.velocity,
            &liquid,
            solids,
            &ReseedOptions {
                solid_lipschitz: lipschitz,
                // Clumps the level set calls air (behind moving colliders) are thinned too.
                thin_dry: true,
                ..self.params.reseed
            },
        )
        .map_err(|e| FlipError::stage("reseed", e))
    }

    /// Sets the adaptivity of the refinement criterion and refines or coarsens the tree to it
    /// (one level per pass, until nothing changes), then refits particles, surface and grid
    /// velocity. Returns the passes that changed the tree; an unchanged criterion changes
    /// nothing (the steps keep the tree to it).
    pub fn set_adaptivity(&mut self, adaptivity: Adaptivity) -> Result<usize, FlipError> {
        if self.criterion.adaptivity == adaptivity {
            return Ok(0);
        }
        self.criterion.adaptivity = adaptivity;
        self.adapt()
    }

    /// Refines or coarsens the tree to the criterion with the current surface, one level per
    /// pass until nothing changes, refitting particles, surface and velocity.
    fn adapt(&mut self) -> Result<usize, FlipError> {
        self.adapt_with(None)
    }

    /// Like [`LiquidState::set_adaptivity`] with the criterion unchanged, but with a user vote
    /// combined into the criterion (see [`super::refine::refine_tree_with`]), asked at the
    /// state's time: refines or coarsens the tree until nothing changes, then refits particles,
    /// surface and grid velocity. Returns the passes that changed the tree.
    pub fn adapt_with(&mut self, vote: Option<&dyn VoxelVote>) -> Result<usize, FlipError> {
        self.criterion.liquid_slack = 0.0;
        let criterion = with_colliders(&self.criterion, &self.collider_refine);
        ensure_collider_channel(&mut self.tree, &criterion)?;
        let b = self.bounds;
        let walls = move |p: DVec3| wall_distance(&b, p);
        let solids: [Sdf<'_>; 1] = [&walls];
        let mut changed = 0;
        for _ in 0..self.tree.spec().levels {
            let old = self.tree.topology().clone();
            let asked = self.vote_at(vote, self.time);
            let r = refine_tree_with(&mut self.tree, &criterion, asked)
                .map_err(|e| FlipError::stage("refine", e))?;
            if r.refined + r.coarsened + r.graded == 0 {
                break;
            }
            changed += 1;
            self.refit(&old, 0.0, None, &solids, WALLS_LIPSCHITZ)?;
        }
        if changed > 0 {
            self.tree.fill(|p| walls(p) as f32, SOLID)?;
            surface(&mut self.tree, &self.particles, &self.params, &b, &[])?;
            self.velocity = grid_velocity(&self.tree, &self.particles, &self.params)?;
        }
        Ok(changed)
    }
}

impl LiquidState {
    /// A user vote with the time it is asked at, counted in `counters.user_votes`.
    pub(super) fn vote_at<'a>(
        &mut self,
        vote: Option<&'a dyn VoxelVote>,
        time: f64,
    ) -> Option<(&'a dyn VoxelVote, f64)> {
        let v = vote?;
        self.counters.user_votes += 1;
        Some((v, time))
    }
}

/// Updates every voxel (level of detail included) of the f32 channel `dst` from the same
/// voxel of `src` with `op(dst, src)`.
pub(super) fn merge_into(
    tree: &mut TileTree,
    src: &str,
    dst: &str,
    op: impl Fn(&mut f32, f32) + Sync,
) -> Result<(), FlipError> {
    let (topo, from, to) = tree.split_pair::<f32, f32>(src, dst)?;
    for l in 0..topo.num_levels() {
        to.level_mut(l)
            .par_iter_mut()
            .zip(from.level(l).par_iter())
            .for_each(|(t, f)| {
                for (x, &y) in t.iter_mut().zip(f.iter()) {
                    op(x, y);
                }
            });
    }
    Ok(())
}

/// Every collider channel ([`collider_channel`]) that the criterion's bands read exists
/// (background 1e30: far from every collider).
pub(super) fn ensure_collider_channel(
    tree: &mut TileTree,
    criterion: &RefineCriterion,
) -> Result<(), FlipError> {
    let Adaptivity::Adaptive { colliders, .. } = &criterion.adaptivity else {
        return Ok(());
    };
    for c in colliders {
        if is_collider_channel(&c.channel) && !tree.channel_names().contains(&c.channel.as_str()) {
            tree.add_channel(ChannelSpec::new(
                &c.channel,
                1e30f32,
                Restriction::Mean,
                Interp::Linear,
            ))?;
        }
    }
    Ok(())
}

/// The criterion a step with colliders refined as `refine` uses: its bands on [`COLLIDER`]
/// (the defaults) are replaced by one band per collider on the collider's own channel
/// ([`collider_channel`]): the defaults for [`ColliderRefine::Default`], none for
/// [`ColliderRefine::Off`], its own for [`ColliderRefine::Band`]; bands on other channels stay.
/// Without colliders (`refine` empty) the criterion is used as it is. Votes combine
/// commutatively (refine > keep > coarsen), so the order of the bands does not matter.
pub(super) fn with_colliders(
    criterion: &RefineCriterion,
    refine: &[ColliderRefine],
) -> RefineCriterion {
    let mut out = criterion.clone();
    let Adaptivity::Adaptive { colliders, .. } = &mut out.adaptivity else {
        return out;
    };
    if refine.is_empty() {
        return out;
    }
    let (defaults, mut bands): (Vec<ColliderBand>, Vec<ColliderBand>) = std::mem::take(colliders)
        .into_iter()
        .partition(|c| c.channel == COLLIDER);
    for (i, r) in refine.iter().enumerate() {
        match *r {
            ColliderRefine::Default => bands.extend(defaults.iter().map(|d| ColliderBand {
                channel: collider_channel(i),
                ..d.clone()
            })),
            ColliderRefine::Off => {}
            ColliderRefine::Band { band, finest_level } => bands.push(ColliderBand {
                channel: collider_channel(i),
                band,
                finest_level,
            }),
        }
    }
    *colliders = bands;
    out
}

/// P2G of the particles' velocities, extrapolated into air (the velocity the next advection
/// reads when a state is made).
pub(super) fn grid_velocity(
    tree: &TileTree,
    particles: &Particles,
    params: &LiquidParams,
) -> Result<FaceChannel, FlipError> {
    let topo = tree.topology();
    let grid = p2g(particles, topo, params.transfer == TransferKind::Apic)
        .map_err(|e| FlipError::stage("p2g", e))?;
    let mut u = grid.velocity;
    let mut known = known_faces(tree, LIQUID)?;
    extrapolate_faces(
        topo,
        &mut u,
        &mut known,
        &ExtrapolateOptions {
            layers: params.extrapolate_layers,
        },
    )?;
    Ok(u)
}
