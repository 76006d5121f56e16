//! One frame of the liquid: steps at the step CFL, each a sequence of named, timed stages.
//!
//! Per step of length `dt` (docs/liquid-step.md has the reasons for the order):
//! advect (through the last step's grid velocity, substeps at the advection CFL, out of
//! solids) → kill → re-block → refine/coarsen (with the last level set, its band grown by the
//! step's largest displacement) → reseed/delete (where the last level set is liquid by more
//! than that displacement) → emit → surface level set → P2G → forces → colliders → pressure →
//! viscosity (only if the scene has it) → extrapolate → G2P → reseed/delete (with the new
//! surface, one finest voxel inside it).

use std::time::Instant;

use super::extrapolate::{
    extrapolate_faces, extrapolate_faces_many, known_faces, mark_spray_faces, ExtrapolateOptions,
};
use super::refine::{refine_tree_with, ColliderRefine, VoxelVote};

/// Faces reached by particles away from the liquid and the solids keep the particles'
/// velocity: spray flies ballistically (see [`mark_spray_faces`]); this is the distance to the
/// solids in finest voxels.
const SPRAY_DISTANCE: f32 = 1.0;
use super::state::{
    collider_channel, ensure_collider_channel, merge_into, surface, volume_expansion,
    wall_distance, with_colliders, FrameReport, LiquidState, StageTimes, TransferKind, COLLIDER,
    EXPANSION, FREE_SURFACE, LIQUID, PRESSURE, SOLID, WALLS_LIPSCHITZ,
};
use super::FlipError;
use crate::levelset::{Collider, Placed};
use crate::math::{Aabb, DVec3, Vec3, TILE};
use crate::particles::{
    advect, g2p_with_pic, max_face_speed, p2g, reseed, Liquid, ReseedOptions, Sdf, Transfer,
};
use crate::pde::{
    project,
    viscosity::{solve_viscosity, SolidBoundary, Viscosity, ViscosityParams},
    PressureProblem,
};
use crate::tree::face::{face_centre, face_local, FaceChannel};
use crate::tree::{Action, TileTree};
use rayon::prelude::*;

/// A continuous source: every step, the leaf voxels inside `shape` are filled up to the
/// particle target and every particle inside moves at `velocity`.
#[derive(Clone, Debug)]
pub struct Emitter {
    pub shape: Collider,
    pub velocity: DVec3,
}

/// The optional effects of a step: each costs only when given.
#[derive(Clone, Copy, Default)]
pub struct Effects<'a> {
    /// Solids besides the box walls (moving ones impose their velocity on the faces they
    /// cover, the nearest one where several are near).
    pub colliders: &'a [Collider],
    /// How each collider attracts resolution, in `colliders` order; empty: every collider
    /// [`ColliderRefine::Default`] (the criterion's collider bands).
    pub collider_refine: &'a [ColliderRefine],
    /// Dynamic viscosity (Pa·s); `None` or 0: the viscosity solve never runs.
    pub viscosity: Option<f64>,
    pub emitters: &'a [Emitter],
    /// Particles inside these shapes are deleted.
    pub kill: &'a [Collider],
    /// An extra acceleration per particle (m/s², in the state's particle order, applied once
    /// per frame before the first step).
    pub accel: Option<&'a [Vec3]>,
    /// A user refinement vote combined into the criterion at every step's refinement, asked
    /// at the step's end time (see [`super::refine::refine_tree_with`]).
    pub refine: Option<&'a dyn VoxelVote>,
}

/// The solids of a step at one time: the walls and the colliders placed at that time, as one
/// signed distance.
struct Solids<'a> {
    bounds: Aabb,
    colliders: Vec<Placed<'a>>,
}

impl Solids<'_> {
    fn distance(&self, p: DVec3) -> f64 {
        self.colliders
            .iter()
            .fold(wall_distance(&self.bounds, p), |d, c| d.min(c.distance(p)))
    }
}

fn timed<T>(slot: &mut f64, f: impl FnOnce() -> T) -> T {
    let t0 = Instant::now();
    let r = f();
    *slot += t0.elapsed().as_secs_f64();
    r
}

impl LiquidState {
    /// Advances the liquid by `frame_dt` seconds in steps of at most `params.step_cfl` finest
    /// voxels at the maximum grid speed and at most `params.wave_cfl · √(h/|g|)` seconds (one
    /// step when both are infinite), applying `effects`.
    /// Returns what the frame did (also kept in `self.last`).
    pub fn advance(
        &mut self,
        frame_dt: f64,
        effects: &Effects<'_>,
    ) -> Result<&FrameReport, FlipError> {
        if !(frame_dt.is_finite() && frame_dt > 0.0) {
            return Err(FlipError::BadParameter {
                name: "dt",
                why: format!("the frame length must be > 0 s, got {frame_dt}"),
            });
        }
        self.params.validate()?;
        if let Some(mu) = effects.viscosity {
            if !(mu.is_finite() && mu >= 0.0) {
                return Err(FlipError::BadParameter {
                    name: "viscosity",
                    why: format!("must be ≥ 0 Pa·s, got {mu}"),
                });
            }
        }
        for (what, list) in [("collider", effects.colliders), ("kill", effects.kill)] {
            for c in list {
                c.validate(self.time).map_err(|e| {
                    FlipError::stage(if what == "kill" { "kill" } else { "colliders" }, e)
                })?;
            }
        }
        let n = effects.colliders.len();
        if !effects.collider_refine.is_empty() && effects.collider_refine.len() != n {
            return Err(FlipError::BadParameter {
                name: "collider_refine",
                why: format!(
                    "{} refinement settings for {n} colliders (give one per collider, or none)",
                    effects.collider_refine.len()
                ),
            });
        }
        let levels = self.tree.spec().levels;
        for (i, r) in effects.collider_refine.iter().enumerate() {
            if let ColliderRefine::Band { band, finest_level } = *r {
                if !(band.is_finite() && band > 0.0) {
                    return Err(FlipError::BadParameter {
                        name: "collider_refine",
                        why: format!(
                            "collider {i}: the band must be finite and > 0 voxels, got {band}"
                        ),
                    });
                }
                if finest_level >= levels {
                    return Err(FlipError::BadParameter {
                        name: "collider_refine",
                        why: format!(
                            "collider {i}: finest level {finest_level} is past the tree's \
                             finest level {}",
                            levels - 1
                        ),
                    });
                }
            }
        }
        for e in effects.emitters {
            e.shape
                .validate(self.time)
                .map_err(|err| FlipError::stage("emit", err))?;
            if !e.velocity.is_finite() {
                return Err(FlipError::BadParameter {
                    name: "emit velocity",
                    why: format!("must be finite, got {}", e.velocity),
                });
            }
        }
        let mut report = FrameReport::default();
        if let Some(a) = effects.accel {
            if a.len() != self.particles.len() {
                return Err(FlipError::BadParameter {
                    name: "accel",
                    why: format!(
                        "{} accelerations for {} particles (connect the particles of this \
                         state, in their order)",
                        a.len(),
                        self.particles.len()
                    ),
                });
            }
            if let Some(i) = a.iter().position(|x| !x.is_finite()) {
                return Err(FlipError::BadParameter {
                    name: "accel",
                    why: format!("particle {i} has acceleration {}", a[i]),
                });
            }
            let s = frame_dt as f32;
            self.particles
                .velocities_mut()
                .par_iter_mut()
                .zip(a.par_iter())
                .for_each(|(v, a)| *v += *a * s);
        }
        let h = self.finest_voxel();
        let g = self.params.gravity.length();
        let wave_dt = if g > 0.0 {
            self.params.wave_cfl * (h / g).sqrt()
        } else {
            f64::INFINITY
        };
        let t_end = self.time + frame_dt;
        let mut steps = 0u32;
        while self.time < t_end - 1e-9 * frame_dt {
            let remaining = t_end - self.time;
            let speed = max_face_speed(self.tree.topology(), &self.velocity)
                .map_err(|e| FlipError::stage("advect", e))?;
            report.max_speed = report.max_speed.max(speed);
            let dt = if steps + 1 >= self.params.max_steps {
                report.capped =
                    remaining * speed > self.params.step_cfl * h || remaining > wave_dt * 1.000001;
                remaining
            } else {
                let cfl = if self.params.step_cfl.is_finite() && speed > 0.0 {
                    remaining * speed / (self.params.step_cfl * h)
                } else {
                    0.0
                };
                // A tiny relative slack, so a frame that is a whole number of wave steps is not
                // split once more by rounding.
                let n = cfl.max(remaining / wave_dt * (1.0 - 1e-9)).ceil().max(1.0);
                remaining / n
            };
            self.step(dt, effects, &mut report)?;
            steps += 1;
        }
        report.steps = steps;
        report.particles = self.particles.len();
        report.leaf_voxels = self
            .tree
            .level_stats()
            .iter()
            .map(|s| s.leaf_voxels)
            .collect();
        report.tiles = self.tree.topology().tile_count();
        self.counters.frames += 1;
        self.last = report;
        Ok(&self.last)
    }

    /// One step of length `dt`.
    fn step(
        &mut self,
        dt: f64,
        effects: &Effects<'_>,
        report: &mut FrameReport,
    ) -> Result<(), FlipError> {
        let mut times = StageTimes::default();
        let t1 = self.time + dt;
        let solids = Solids {
            bounds: self.bounds,
            colliders: effects.colliders.iter().map(|c| c.at(t1)).collect(),
        };
        let solid_fn = |p: DVec3| solids.distance(p);
        let solid_sdf: [Sdf<'_>; 1] = [&solid_fn];
        // The walls and the analytic colliders are exact distances (1-Lipschitz, and so is
        // their minimum): a particle far from them skips the collider test in advection, a
        // voxel far from them the per-candidate test in reseeding. A mesh has no bound
        // (`Collider::lipschitz`), and then neither has the minimum.
        let lipschitz = WALLS_LIPSCHITZ.and_then(|walls| {
            effects
                .colliders
                .iter()
                .try_fold(walls, |l, c| Some(l.max(c.lipschitz()?)))
        });
        let params = self.params.clone();

        // Advect through the last step's velocity; the largest displacement grows the
        // refinement band below.
        let speed = max_face_speed(self.tree.topology(), &self.velocity)
            .map_err(|e| FlipError::stage("advect", e))?;
        let mut advect_opts = params.advect;
        advect_opts.sdf_lipschitz = lipschitz;
        let a = timed(&mut times.advect, || {
            advect(
                &mut self.particles,
                self.tree.topology(),
                &self.velocity,
                dt,
                &solid_sdf,
                &advect_opts,
            )
        })
        .map_err(|e| FlipError::stage("advect", e))?;
        report.advect_substeps += a.substeps;
        report.particle_substeps += a.particle_substeps;

        // Kill: a non-finite position is dropped by the re-block.
        if !effects.kill.is_empty() {
            let kill: Vec<Placed<'_>> = effects.kill.iter().map(|k| k.at(t1)).collect();
            timed(&mut times.emit, || {
                self.particles.positions_mut().par_iter_mut().for_each(|p| {
                    let x = p.as_dvec3();
                    if kill.iter().any(|k| k.distance(x) < 0.0) {
                        *p = Vec3::NAN;
                    }
                })
            });
        }
        let before = self.particles.len();
        timed(&mut times.reblock, || {
            self.particles.reblock(self.tree.topology())
        })
        .map_err(|e| FlipError::stage("reblock", e))?;
        report.dropped += before - self.particles.len();

        // Refine with the last level set, grown by the displacement of this step; then
        // particles and velocity follow the tree, and voxels deep enough in the liquid are
        // reseeded or thinned (before the surface is rebuilt, so newly refined voxels have
        // their density).
        let t0 = Instant::now();
        let slack = speed * dt + h_of(&self.tree);
        self.criterion.liquid_slack = slack;
        self.collider_refine = match effects.collider_refine {
            [] => vec![ColliderRefine::Default; effects.colliders.len()],
            given => given.to_vec(),
        };
        let criterion = with_colliders(&self.criterion, &self.collider_refine);
        ensure_collider_channel(&mut self.tree, &criterion)?;
        self.fill_collider_channels(&criterion, effects.colliders, t1)?;
        let old_topo = self.tree.topology().clone();
        let user = self.vote_at(effects.refine, t1);
        let emitting = EmitterVote {
            emitters: effects.emitters.iter().map(|e| e.shape.at(t1)).collect(),
            user: user.map(|(v, _)| v),
            h0: self.tree.topology().voxel_size(0),
        };
        let vote = if effects.emitters.is_empty() {
            user
        } else {
            Some((&emitting as &dyn VoxelVote, t1))
        };
        let r = refine_tree_with(&mut self.tree, &criterion, vote)
            .map_err(|e| FlipError::stage("refine", e))?;
        self.criterion.liquid_slack = 0.0;
        times.refine += t0.elapsed().as_secs_f64();
        let t0 = Instant::now();
        let rs = if r.refined + r.coarsened + r.graded > 0 {
            self.refit(&old_topo, slack, Some(dt), &solid_sdf, lipschitz)?
        } else {
            let insets = self.local_insets(dt, slack);
            self.reseed(slack, Some(&insets), &solid_sdf, lipschitz, FREE_SURFACE)?
        };
        drop(old_topo);
        report.added += rs.added;
        report.deleted += rs.deleted;
        times.reseed += t0.elapsed().as_secs_f64();

        // Emit: fill the emitters' voxels and set the velocity inside them.
        if !effects.emitters.is_empty() {
            let t0 = Instant::now();
            self.emit(effects.emitters, t1, &solid_sdf, lipschitz, report)?;
            self.counters.emissions += 1;
            times.emit += t0.elapsed().as_secs_f64();
        }

        // The surface of the particles where they are now.
        let wetted: Vec<(Placed<'_>, f64)> = effects
            .colliders
            .iter()
            .filter_map(|c| Some((c.at(t1), c.lipschitz()?)))
            .collect();
        timed(&mut times.surface, || {
            surface(
                &mut self.tree,
                &self.particles,
                &params,
                &self.bounds,
                &wetted,
            )
        })?;

        let topo = self.tree.topology();
        let apic = params.transfer == TransferKind::Apic;
        let grid = timed(&mut times.p2g, || p2g(&self.particles, topo, apic))
            .map_err(|e| FlipError::stage("p2g", e))?;
        let mut u = grid.velocity;

        // Body forces on every face (air faces are overwritten by the extrapolation).
        let g = params.gravity * dt;
        timed(&mut times.forces, || {
            for l in 0..topo.num_levels() {
                u.level_mut(l).par_iter_mut().for_each(|b| {
                    for a in 0..3 {
                        let ga = g[a] as f32;
                        b[a * 150..(a + 1) * 150].iter_mut().for_each(|x| *x += ga);
                    }
                });
            }
        });

        // Solids: the wall and collider distance, and the colliders' velocity on faces.
        let t0 = Instant::now();
        self.tree.fill(|p| solids.distance(p) as f32, SOLID)?;
        if !wetted.is_empty() {
            // The liquid ends at the colliders as it does at the walls (the surface continued
            // into them only for the averaged spheres): volumes and the pressure's liquid
            // voxels stay outside the solids.
            merge_into(&mut self.tree, SOLID, LIQUID, |x, d| *x = x.max(-d))?;
        }
        let solid_velocity = if effects.colliders.is_empty() {
            None
        } else {
            Some(collider_velocity(
                &self.tree,
                &self.bounds,
                effects.colliders,
                t1,
            )?)
        };
        times.colliders += t0.elapsed().as_secs_f64();
        // The density control reads the particles as P2G saw them; its time is the pressure's.
        let t0 = Instant::now();
        let density_channel = match params.density_control {
            Some(tau) => {
                self.density_expansion(tau.max(dt))?;
                Some(EXPANSION)
            }
            None => None,
        };
        times.pressure += t0.elapsed().as_secs_f64();

        // The velocity before the update, extrapolated like the new one (FLIP's difference
        // must be taken between two fields defined at the same places).
        let ext = ExtrapolateOptions {
            layers: params.extrapolate_layers,
        };
        let t0 = Instant::now();
        let mut known = known_faces(&self.tree, LIQUID)?;
        mark_spray_faces(&self.tree, SOLID, &grid.weight, &mut known, SPRAY_DISTANCE)?;
        let mut old = if matches!(params.transfer, TransferKind::Flip { .. }) {
            // Undo gravity: `old` is P2G's field (the same subtraction as on a copy of `u`).
            let ga = [0, 1, 2].map(|a| g[a] as f32);
            Some(u.map_blocks("old velocity", |b, o| {
                for (a, &ga) in ga.iter().enumerate() {
                    let r = a * 150..(a + 1) * 150;
                    o[r.clone()]
                        .iter_mut()
                        .zip(&b[r])
                        .for_each(|(o, &x)| *o = x - ga);
                }
            }))
        } else {
            None
        };
        times.extrapolate += t0.elapsed().as_secs_f64();

        // Pressure, with the volume control's uniform divergence.
        let t0 = Instant::now();
        let volume = self.volume()?;
        let changes_volume = !effects.emitters.is_empty() || !effects.kill.is_empty();
        let expansion = match params.volume_control {
            Some(tau) if !changes_volume && self.target_volume > 0.0 => {
                let x = (volume - self.target_volume) / self.target_volume;
                let integral = params
                    .volume_integral
                    .then_some(&mut self.volume_error_integral);
                volume_expansion(x, dt, tau, integral)
            }
            _ => {
                self.volume_error_integral = 0.0;
                0.0
            }
        };
        report.volume_error =
            (volume - self.target_volume) / self.target_volume.max(f64::MIN_POSITIVE);
        let problem = PressureProblem {
            tree: &self.tree,
            liquid_phi: LIQUID,
            solid_phi: Some(SOLID),
            solid_velocity: solid_velocity.as_ref(),
            density: params.density,
            dt,
            expansion,
            expansion_channel: density_channel,
            initial_pressure: Some(PRESSURE).filter(|&p| self.tree.channel::<f32>(p).is_ok()),
        };
        let pr = project(&problem, &mut u, &params.pressure)
            .map_err(|e| FlipError::stage("pressure", e))?;
        // The next step starts its solve from this pressure.
        if params.pressure.warm_start {
            self.keep_pressure(&pr)?;
        }
        let topo = self.tree.topology();
        self.counters.pressure_solves += 1;
        report.pressure_iterations += pr.iterations;
        report.pressure_iterations_max = report.pressure_iterations_max.max(pr.iterations);
        report.pressure_residual = report.pressure_residual.max(pr.relative_residual);
        report.pressure_unknowns = report.pressure_unknowns.max(pr.unknowns);
        times.pressure += t0.elapsed().as_secs_f64();

        // Where the projection imposed the solids' velocity (closed faces), the old field takes
        // it too, before it is extrapolated, so FLIP's change is zero there, and G2P leans to
        // PIC by the closed faces' weight at each particle (`pic`), so a particle beside a
        // solid takes the solid's velocity instead of adding it to its own. With P2G's value
        // on the closed faces (the mean of the particles near them), the particles ahead of a
        // ball moving at 3 m/s gained the ball's lead over that mean in every step and reached
        // 4-5 m/s within two frames (tests/flip_splash.rs).
        let pic = if let Some(old) = old.as_mut() {
            let t0 = Instant::now();
            let mut pic = FaceChannel::new("pic", topo, 0.0);
            for &(tile, slot) in &pr.closed {
                let (l, i, s) = (tile.level, tile.index as usize, slot as usize);
                old.level_mut(l)[i][s] = u.level(l)[i][s];
                pic.level_mut(l)[i][s] = 1.0;
            }
            pic.restrict(topo);
            times.extrapolate += t0.elapsed().as_secs_f64();
            Some(pic)
        } else {
            None
        };

        // Viscosity, only when the scene has it.
        if let Some(mu) = effects.viscosity.filter(|&m| m > 0.0) {
            let t0 = Instant::now();
            let mut vp = ViscosityParams::new(dt, params.density, Viscosity::Constant(mu), LIQUID);
            vp.solid = Some(SolidBoundary {
                phi: SOLID,
                velocity: solid_velocity.as_ref(),
            });
            let vr = solve_viscosity(&self.tree, &mut u, &vp)
                .map_err(|e| FlipError::stage("viscosity", e))?;
            if vr.solved {
                self.counters.viscosity_solves += 1;
            }
            report.viscosity_iterations += vr.iterations;
            times.viscosity += t0.elapsed().as_secs_f64();
        }

        // The new and the old field share the known faces: one pass fills both.
        let t0 = Instant::now();
        let mut k = known;
        match old.as_mut() {
            Some(old) => extrapolate_faces_many(topo, &mut [&mut u, old], &mut k, &ext)?,
            None => extrapolate_faces(topo, &mut u, &mut k, &ext)?,
        };
        times.extrapolate += t0.elapsed().as_secs_f64();

        let transfer = match params.transfer {
            TransferKind::Flip { ratio } => Transfer::Flip { ratio },
            TransferKind::Apic => Transfer::Apic,
        };
        timed(&mut times.g2p, || {
            g2p_with_pic(
                &mut self.particles,
                topo,
                &u,
                old.as_ref(),
                transfer,
                pic.as_ref(),
            )
        })
        .map_err(|e| FlipError::stage("g2p", e))?;

        // Reseed and thin with the current surface, away from it by one finest voxel: surface
        // voxels are legitimately part full, and filling them would grow thin sheets and
        // spray step after step.
        self.velocity = u;
        let t0 = Instant::now();
        let rs = self.reseed(h_of(&self.tree), None, &solid_sdf, lipschitz, FREE_SURFACE)?;
        report.added += rs.added;
        report.deleted += rs.deleted;
        times.reseed += t0.elapsed().as_secs_f64();
        if changes_volume || self.target_volume <= 0.0 {
            self.target_volume = volume;
        }
        self.time = t1;
        self.counters.steps += 1;
        report.times.add(&times);
        Ok(())
    }

    /// The distance of every collider that `criterion` refines around into its channel (each
    /// collider's own, see [`collider_channel`]) at time `t`; without colliders a default
    /// collider channel holds "far" (1e30).
    fn fill_collider_channels(
        &mut self,
        criterion: &super::RefineCriterion,
        colliders: &[Collider],
        t: f64,
    ) -> Result<(), FlipError> {
        if colliders.is_empty() {
            if self.tree.channel_names().contains(&COLLIDER) {
                self.tree.fill(|_| 1e30f32, COLLIDER)?;
            }
            return Ok(());
        }
        let super::Adaptivity::Adaptive {
            colliders: bands, ..
        } = &criterion.adaptivity
        else {
            return Ok(());
        };
        for (i, c) in colliders.iter().enumerate() {
            let name = collider_channel(i);
            if bands.iter().any(|b| b.channel == name) {
                let c = c.at(t);
                self.tree.fill(|p| c.distance(p) as f32, &name)?;
            }
        }
        Ok(())
    }

    fn emit(
        &mut self,
        emitters: &[Emitter],
        t: f64,
        solids: &[Sdf<'_>],
        lipschitz: Option<f64>,
        report: &mut FrameReport,
    ) -> Result<(), FlipError> {
        let topo = self.tree.topology();
        let fill = ReseedOptions {
            min: self.params.reseed.target,
            max: u32::MAX,
            solid_lipschitz: lipschitz,
            ..self.params.reseed
        };
        for e in emitters {
            let v = e.velocity;
            let mut field = FaceChannel::new("emit", topo, 0.0);
            field.fill(topo, |axis, _| v[axis] as f32);
            let placed = e.shape.at(t);
            let shape = |p: DVec3| placed.distance(p);
            let rs = reseed(
                &mut self.particles,
                topo,
                &field,
                &Liquid::Sdf(&shape),
                solids,
                &fill,
            )
            .map_err(|err| FlipError::stage("emit", err))?;
            report.added += rs.added;
            let vf = v.as_vec3();
            let inside: Vec<bool> = self
                .particles
                .positions()
                .par_iter()
                .map(|p| shape(p.as_dvec3()) < 0.0)
                .collect();
            self.particles
                .velocities_mut()
                .par_iter_mut()
                .zip(inside.par_iter())
                .for_each(|(u, &i)| {
                    if i {
                        *u = vf;
                    }
                });
        }
        Ok(())
    }
}

/// The refinement vote of a step with emitters: every leaf voxel an emitter reaches (its
/// distance at the centre below the voxel's half-diagonal) refines, down to the finest level,
/// over the user's vote (if any) and the criterion. An emitter fills the leaf voxels whose
/// centres it covers, so a small nozzle over coarse, empty voxels (`graphs/honey_coil.json`: a
/// 2 cm sphere among voxels of 0.25 m) emitted nothing, ever: no liquid, no surface band, no
/// refinement.
struct EmitterVote<'a> {
    emitters: Vec<Placed<'a>>,
    user: Option<&'a dyn VoxelVote>,
    /// The level-0 voxel size (each level is 5× finer).
    h0: f64,
}

impl VoxelVote for EmitterVote<'_> {
    fn vote(
        &self,
        time: f64,
        pos: &[Vec3],
        level: &[u8],
        sdf: &[f32],
        out: &mut [Action],
    ) -> Result<(), String> {
        if let Some(u) = self.user {
            u.vote(time, pos, level, sdf, out)?;
        }
        for ((p, &l), o) in pos.iter().zip(level).zip(out.iter_mut()) {
            let reach = 0.5 * 3f64.sqrt() * self.h0 / 5f64.powi(l as i32);
            let x = p.as_dvec3();
            if self.emitters.iter().any(|e| e.distance(x) < reach) {
                *o = Action::Refine;
            }
        }
        Ok(())
    }
}

fn h_of(tree: &TileTree) -> f64 {
    tree.topology().voxel_size(tree.spec().levels - 1)
}

/// The colliders' material velocity on every face near them (the nearest solid's, the box
/// walls being a solid at rest), zero elsewhere. The walls compete: a face nearer to a wall
/// (or inside it) than to every collider takes the wall's zero velocity, so a collider near
/// the floor does not impose its velocity on the floor's faces and drain the liquid through
/// them (the deep pool lost 24% of its volume once its ball neared the floor). `solid` (the
/// [`SOLID`] channel, filled at the same time) skips the tiles that every collider is far
/// from: each face of a tile lies within half a voxel of one of the tile's voxel centres and
/// distances are 1-Lipschitz, so a tile whose smallest solid distance is at least 3 voxels has
/// no face within the 2 voxels that take a collider's velocity.
fn collider_velocity(
    tree: &TileTree,
    bounds: &Aabb,
    colliders: &[Collider],
    t: f64,
) -> Result<FaceChannel, FlipError> {
    let topo = tree.topology();
    let spec = *topo.spec();
    let solid = tree.channel::<f32>(SOLID)?;
    let placed: Vec<Placed<'_>> = colliders.iter().map(|c| c.at(t)).collect();
    let mut u = FaceChannel::new("collider_velocity", topo, 0.0);
    for l in 0..topo.num_levels() {
        let h = spec.voxel_size(l);
        let far = (3.0 * h) as f32;
        u.level_mut(l)
            .par_iter_mut()
            .zip(topo.tile_coords(l).par_iter())
            .zip(solid.level(l).par_iter())
            .for_each(|((b, &tc), d)| {
                if d.iter().all(|&d| d >= far) {
                    return;
                }
                let o = tc * TILE;
                for (f, x) in b.iter_mut().enumerate() {
                    let (axis, c) = face_local(f);
                    let p = face_centre(&spec, l, axis, o + c);
                    let mut best = ((2.0 * h).min(wall_distance(bounds, p)), 0.0);
                    for (col, at) in colliders.iter().zip(&placed) {
                        let d = at.distance(p);
                        if d < best.0 {
                            best = (d, col.velocity(p, t)[axis]);
                        }
                    }
                    *x = best.1 as f32;
                }
            });
    }
    Ok(u)
}
