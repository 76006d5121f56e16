//! The liquid nodes (`liquid.*`): create a liquid in a closed box (`liquid.source`), set its
//! refinement criterion (`liquid.refine`), advance it by one frame with optional effects
//! (`liquid.step`; a Lua refine kernel's `<name>.criterion` node adds a criterion of the
//! user's own, on its `criterion` input), and read it out (`liquid.stats`, `liquid.particles`, `liquid.tree`). They
//! adapt graph values to `crate::flip` calls; a liquid travels between nodes as an engine value
//! of kind `liquid` holding a `flip::LiquidState`, stepped in place when uniquely owned.

use std::sync::Arc;

use super::collider::{colliders_input, EntryRefine, GroupEntry};
use super::{engine_input, engine_opt, Op};
use crate::flip::{
    Adaptivity, ColliderBand, ColliderRefine, Effects, Emitter, LiquidParams, LiquidSetup,
    LiquidState, TransferKind, VoxelVote, COLLIDER,
};
use crate::graph::{
    EngineKind, EngineValue, EvalContext, Inputs, NodeError, NodeSpec, PortSpec, PortType, Value,
};
use crate::levelset::Collider;
use crate::math::{Aabb, DVec3, Vec3};
use crate::script::{LuaCriterion, RefineDecision};
use crate::tree::Action;
use rayon::prelude::*;

fn liquid_port(doc: &str) -> PortSpec {
    PortSpec::new("liquid", PortType::Engine(EngineKind::Liquid))
        .required()
        .doc(doc)
}

fn liquid_input<'a>(i: &'a Inputs<'_>, idx: usize) -> Result<&'a LiquidState, NodeError> {
    engine_input::<LiquidState>(i, idx, "a liquid")
}

fn err(e: impl std::fmt::Display) -> NodeError {
    NodeError::new(e.to_string())
}

/// The refinement criterion's parameters (shared by `liquid.source` and `liquid.refine`),
/// added after the node's own parameters.
fn criterion_ports(spec: NodeSpec) -> NodeSpec {
    spec.param(
        PortSpec::new("adaptive", PortType::Bool)
            .default_value(true)
            .doc("refine around the surface (true) or put every voxel at the finest level (false: the uniform comparison)"),
    )
    .param(
        PortSpec::new("surface_band", PortType::Float)
            .default_value(3.0)
            .range(0.5, 50.0)
            .doc("half-width of the band around the liquid surface kept at each level, in voxels of that level"),
    )
    .param(
        PortSpec::new("depth_level", PortType::Int)
            .default_value(0i64)
            .range(0.0, 6.0)
            .doc("inside the liquid no voxel is coarser than this level (0: no floor)"),
    )
    .param(
        PortSpec::new("collider_band", PortType::Float)
            .default_value(0.0)
            .range(0.0, 50.0)
            .doc("band around every collider of liquid.step refined to `collider_level`, in voxels of each level (0: colliders do not attract resolution); collider.refine gives a collider its own"),
    )
    .param(
        PortSpec::new("collider_level", PortType::Int)
            .default_value(-1i64)
            .range(-1.0, 6.0)
            .doc("finest level near the colliders (-1: the finest level)"),
    )
}

/// The criterion from the parameters starting at `p0` (see [`criterion_ports`]).
fn criterion(i: &Inputs<'_>, p0: usize, levels: u8) -> Result<Adaptivity, NodeError> {
    let finest = levels - 1;
    if !i.param_bool(p0)? {
        return Ok(Adaptivity::Uniform { level: finest });
    }
    let depth = i.param_int(p0 + 2)?;
    if depth > finest as i64 {
        return Err(NodeError::new(format!(
            "parameter depth_level {depth}: the tree has levels 0..={finest}"
        )));
    }
    let band = i.param_float(p0 + 3)?;
    let level = i.param_int(p0 + 4)?;
    if level > finest as i64 {
        return Err(NodeError::new(format!(
            "parameter collider_level {level}: the tree has levels 0..={finest}"
        )));
    }
    let colliders = if band > 0.0 {
        vec![ColliderBand {
            channel: COLLIDER.into(),
            band,
            finest_level: if level < 0 { finest } else { level as u8 },
        }]
    } else {
        Vec::new()
    };
    Ok(Adaptivity::Adaptive {
        surface_band: i.param_float(p0 + 1)?,
        finest_level: finest,
        min_liquid_level: depth as u8,
        colliders,
    })
}

/// The optional `criterion` input of `liquid.source` and `liquid.step`.
fn criterion_port() -> PortSpec {
    PortSpec::new("criterion", PortType::Engine(EngineKind::Criterion)).doc(
        "a refinement criterion of your own (a Lua refine kernel's `<name>.criterion` node), \
         asked about every leaf voxel at every refinement and combined with the built-in one: \
         refine wins over keep, keep over coarsen (optional)",
    )
}

/// A Lua criterion as the liquid step's vote: its decisions as tree actions, and its errors
/// naming the input and the kernel.
struct LuaVote<'a> {
    criterion: &'a LuaCriterion,
    frame: i64,
}

impl VoxelVote for LuaVote<'_> {
    fn vote(
        &self,
        time: f64,
        pos: &[Vec3],
        level: &[u8],
        sdf: &[f32],
        out: &mut [Action],
    ) -> Result<(), String> {
        let c = self.criterion;
        let mut d = vec![RefineDecision::Keep; pos.len()];
        c.apply(self.frame, time, pos, level, sdf, &mut d)
            .map_err(|e| {
                format!(
                    "input criterion: refine kernel \"{}\" (node \"{}\") failed: {e}",
                    c.kernel().type_name,
                    c.node_id()
                )
            })?;
        out.par_iter_mut().zip(d.par_iter()).for_each(|(a, d)| {
            *a = match d {
                RefineDecision::Coarsen => Action::Coarsen,
                RefineDecision::Keep => Action::Keep,
                RefineDecision::Refine => Action::Refine,
            }
        });
        Ok(())
    }
}

fn source_op() -> Op {
    let spec = NodeSpec::new(
        "liquid.source",
        "liquid",
        "Creates a liquid in a closed box (its six walls are solid): an adaptive tile tree \
         whose finest voxels are `voxel` and whose levels are each 5× coarser, the `shape` \
         filled with particles (one per sub-cell of every leaf voxel it covers, jittered) moving \
         at `velocity`, their surface level set and grid velocity. Connect it as the initial \
         value of the feedback loop through `liquid.step`.",
    )
    .input(
        PortSpec::new("shape", PortType::Engine(EngineKind::Collider))
            .doc(
                "the shape filled with liquid at the start (its inside), or a collider.group of \
                 shapes (their union); none: an empty box",
            ),
    )
    .input(criterion_port())
    .param(
        PortSpec::new("min", PortType::Vec3)
            .default_value(DVec3::ZERO)
            .doc("lower corner of the box (m)"),
    )
    .param(
        PortSpec::new("max", PortType::Vec3)
            .default_value(DVec3::ONE)
            .doc("upper corner of the box (m)"),
    )
    .param(
        PortSpec::new("voxel", PortType::Float)
            .default_value(1.0 / 32.0)
            .range(1e-5, 1e3)
            .doc("voxel size at the finest level (m)"),
    )
    .param(
        PortSpec::new("levels", PortType::Int)
            .default_value(3i64)
            .range(1.0, 7.0)
            .doc("levels of the tree; level-0 voxels are voxel · 5^(levels-1)"),
    )
    .param(
        PortSpec::new("particles_per_voxel", PortType::Int)
            .default_value(8i64)
            .range(1.0, 64.0)
            .doc("particles per leaf voxel at every level (reseeding keeps voxels between half and twice this)"),
    )
    .param(
        PortSpec::new("velocity", PortType::Vec3)
            .default_value(DVec3::ZERO)
            .doc("initial velocity of the liquid (m/s)"),
    );
    let spec = criterion_ports(spec).output(
        PortSpec::new("liquid", PortType::Engine(EngineKind::Liquid)).doc("the liquid at time 0"),
    );
    Op::new(spec, |ctx: &EvalContext<'_>, i| {
        let shapes: Vec<Collider> = colliders_input(&i, 0, "shape", "shape")?
            .into_iter()
            .map(|e| e.collider)
            .collect();
        let (lo, hi) = (i.param_vec3(0)?, i.param_vec3(1)?);
        if !lo.cmplt(hi).all() {
            return Err(NodeError::new(format!(
                "parameters min {lo} and max {hi}: min must be below max on every axis"
            )));
        }
        let levels = i.param_int(3)? as u8;
        let params = LiquidParams {
            reseed: crate::particles::ReseedOptions::with_target(i.param_int(4)? as u32),
            ..LiquidParams::default()
        };
        let setup = LiquidSetup {
            bounds: Aabb::new(lo, hi),
            finest_voxel: i.param_float(2)?,
            levels,
            adaptivity: criterion(&i, 6, levels)?,
            fill: shapes,
            fill_velocity: i.param_vec3(5)?,
        };
        let mut state = LiquidState::new(&setup, params).map_err(err)?;
        if let Some(criterion) = engine_opt::<LuaCriterion>(&i, 1, "a criterion")? {
            let vote = LuaVote {
                criterion,
                frame: ctx.frame,
            };
            state.adapt_with(Some(&vote)).map_err(err)?;
        }
        Ok(vec![Value::Engine(EngineValue::new(
            EngineKind::Liquid,
            state,
        ))])
    })
}

/// Takes input `idx` as a liquid to change in place (cloned once if it is shared).
fn take_liquid(i: &mut Inputs<'_>, idx: usize) -> Result<EngineValue, NodeError> {
    match i.take(idx)? {
        Value::Engine(e) if e.get::<LiquidState>().is_some() => Ok(e),
        other => Err(NodeError::new(format!(
            "input {idx}: expected a liquid, got {}",
            other.port_type()
        ))),
    }
}

fn refine_op() -> Op {
    let spec = NodeSpec::new(
        "liquid.refine",
        "liquid",
        "Sets the liquid's refinement criterion (what the tile tree resolves, and where) and \
         refines or coarsens its tree to it now; every later step of `liquid.step` keeps the \
         tree to this criterion as the liquid moves.",
    )
    .input(liquid_port("the liquid"));
    let spec = criterion_ports(spec)
        .output(PortSpec::new("liquid", PortType::Engine(EngineKind::Liquid)).doc("the liquid"));
    Op::new(spec, |_, mut i| {
        let mut e = take_liquid(&mut i, 0)?;
        let state = e
            .make_mut::<LiquidState>()
            .ok_or_else(|| NodeError::new("input liquid: expected a liquid"))?;
        let adaptivity = criterion(&i, 0, state.tree.spec().levels)?;
        state.set_adaptivity(adaptivity).map_err(err)?;
        Ok(vec![Value::Engine(e)])
    })
}

fn step_op() -> Op {
    let spec = NodeSpec::new(
        "liquid.step",
        "liquid",
        "Advances the liquid by one frame (1/fps s) of the adaptive FLIP step: advect → \
         re-block → refine → emit → surface → P2G → forces → colliders → pressure → viscosity → \
         G2P → reseed, in steps of at most `step_cfl` finest voxels at the largest grid speed \
         and at most `wave_cfl`·√(h/|g|) s (both 0: one step per frame). Effects are optional inputs; a scene pays only for those it \
         connects (no viscosity solve without `viscosity`, no collider sampling without \
         `collider`). Several colliders: connect a collider.group; each of its entries is a \
         solid that keeps particles out, imposes its own velocity on the faces it covers (the \
         nearest entry's where several are near) and refines the tree around itself with \
         liquid.refine's collider_band and collider_level, or with its own band and level from \
         collider.refine.",
    )
    .input(liquid_port("the liquid (feed it back from this node's output)"))
    .input(
        PortSpec::new("collider", PortType::Engine(EngineKind::Collider))
            .doc("a solid obstacle, moving or not, or a collider group of several (optional; the box walls are always solid)"),
    )
    .input(
        PortSpec::new("emitter", PortType::Engine(EngineKind::Collider))
            .doc("a continuous source: its inside is kept full of liquid moving at `emit_velocity` (optional; a group: every entry emits)"),
    )
    .input(
        PortSpec::new("kill", PortType::Engine(EngineKind::Collider))
            .doc("particles inside this shape are deleted (optional; a group: inside any entry)"),
    )
    .input(
        PortSpec::new("viscosity", PortType::Float)
            .default_value(0.0)
            .range(0.0, 1e7)
            .doc("dynamic viscosity (Pa·s; water 0.001, honey ~5); 0 skips the viscosity solve"),
    )
    .input(
        PortSpec::new("accel", PortType::Vec3Array)
            .default_value(Value::Vec3Array(Arc::default()))
            .doc("extra acceleration per particle (m/s², in the order of liquid.particles), applied once per frame; empty for none"),
    )
    .input(criterion_port())
    .param(
        PortSpec::new("gravity", PortType::Vec3)
            .default_value(DVec3::new(0.0, -9.81, 0.0))
            .doc("body force (m/s²)"),
    )
    .param(
        PortSpec::new("density", PortType::Float)
            .default_value(1000.0)
            .range(1e-3, 1e6)
            .doc("liquid density (kg/m³)"),
    )
    .param(
        PortSpec::new("transfer", PortType::String)
            .default_value("flip")
            .doc("particle update: \"flip\" (blended with PIC by flip_ratio) or \"apic\""),
    )
    .param(
        PortSpec::new("flip_ratio", PortType::Float)
            .default_value(0.97)
            .range(0.0, 1.0)
            .doc("share of FLIP in the FLIP/PIC blend (1: pure FLIP, 0: PIC)"),
    )
    .param(
        PortSpec::new("cfl", PortType::Float)
            .default_value(1.0)
            .range(0.01, 50.0)
            .doc("advection substeps: at most this many finest voxels per substep"),
    )
    .param(
        PortSpec::new("step_cfl", PortType::Float)
            .default_value(0.0)
            .range(0.0, 1000.0)
            .doc("split a frame into steps of at most this many finest voxels at the largest grid speed (0: one step per frame)"),
    )
    .param(
        PortSpec::new("max_steps", PortType::Int)
            .default_value(64i64)
            .range(1.0, 10000.0)
            .doc("most steps in one frame"),
    )
    .param(
        PortSpec::new("particles_per_voxel", PortType::Int)
            .default_value(8i64)
            .range(1.0, 64.0)
            .doc("reseeding target per leaf voxel (voxels are kept between half and twice this)"),
    )
    .param(
        PortSpec::new("pressure_tolerance", PortType::Float)
            .default_value(1e-6)
            .range(1e-12, 0.5)
            .doc("relative residual at which the pressure solve stops"),
    )
    .param(
        PortSpec::new("emit_velocity", PortType::Vec3)
            .default_value(DVec3::ZERO)
            .doc("velocity of the liquid the emitter makes (m/s)"),
    )
    .param(
        PortSpec::new("volume_control", PortType::Float)
            .default_value(0.0)
            .range(0.0, 1e6)
            .doc("time (s) over which a drift of the liquid's volume is undone by a uniform divergence in the pressure solve (0: off, plain incompressible flow; for scenes without colliders: with cut-cell colliders it drives spurious currents)"),
    )
    .param(
        PortSpec::new("wave_cfl", PortType::Float)
            .default_value(0.0)
            .range(0.0, 1000.0)
            .doc("split a frame into steps of at most wave_cfl·√(h/|g|) s, h the finest voxel: longer steps let the grid-scale waves of a resting surface grow; 0.3 keeps resting water calm (0: off, the default)"),
    )
    .param(
        PortSpec::new("density_control", PortType::Float)
            .default_value(0.0)
            .range(0.0, 1e6)
            .doc("time (s) over which liquid voxels whose particles pack more than 25% above particles_per_voxel are spread by a divergence in the pressure solve (0: off, the default; the effect is sensitive to the time, and a scene whose particles do not pack gains volume with it: reseeding fills the voxels it spreads)"),
    )
    .param(
        PortSpec::new("volume_integral", PortType::Bool)
            .default_value(false)
            .doc("add the integral term to volume_control (proportional-integral control): removes the steady offset a steady loss leaves (the main job's 1-2%); for short times (about one frame); with long ones it overshoots a drift that reverses"),
    )
    .param(
        PortSpec::new("pressure_warm_start", PortType::Bool)
            .default_value(true)
            .doc("start the pressure solve from the last step's pressure (the default; fewer iterations, the same tolerance); off: from zero, each step's solve independent of the last"),
    )
    .output(PortSpec::new("liquid", PortType::Engine(EngineKind::Liquid)).doc("the liquid one frame later"))
    .time_dependent();
    Op::new(spec, |ctx: &EvalContext<'_>, mut i| {
        let collider = colliders_input(&i, 1, "collider", "input collider")?;
        let emitter = colliders_input(&i, 2, "emitter", "input emitter")?;
        let kill = colliders_input(&i, 3, "kill", "input kill")?;
        let viscosity = i.float(4)?;
        let accel: Vec<Vec3> = match i.get(5)? {
            Value::Vec3Array(a) => a.iter().map(|v| v.as_vec3()).collect(),
            other => {
                return Err(NodeError::new(format!(
                    "input accel: expected vec3[], got {}",
                    other.port_type()
                )))
            }
        };
        let transfer = match &*i.param_string(2)? {
            "flip" => TransferKind::Flip {
                ratio: i.param_float(3)? as f32,
            },
            "apic" => TransferKind::Apic,
            other => {
                return Err(NodeError::new(format!(
                    "parameter transfer: expected \"flip\" or \"apic\", got \"{other}\""
                )))
            }
        };
        let step_cfl = match i.param_float(5)? {
            c if c > 0.0 => c,
            _ => f64::INFINITY,
        };
        let gravity = i.param_vec3(0)?;
        let density = i.param_float(1)?;
        let cfl = i.param_float(4)?;
        let max_steps = i.param_int(6)? as u32;
        let target = i.param_int(7)? as u32;
        let tol = i.param_float(8)?;
        let emit_velocity = i.param_vec3(9)?;
        let volume_control = i.param_float(10)?;
        let wave_cfl = match i.param_float(11)? {
            c if c > 0.0 => c,
            _ => f64::INFINITY,
        };
        let density_control = i.param_float(12)?;
        let volume_integral = i.param_bool(13)?;
        let warm_start = i.param_bool(14)?;
        let mut e = take_liquid(&mut i, 0)?;
        let vote = engine_opt::<LuaCriterion>(&i, 6, "a criterion")?.map(|criterion| LuaVote {
            criterion,
            frame: ctx.frame,
        });
        let state = e
            .make_mut::<LiquidState>()
            .ok_or_else(|| NodeError::new("input liquid: expected a liquid"))?;
        let p = &mut state.params;
        p.gravity = gravity;
        p.density = density;
        p.transfer = transfer;
        p.advect.cfl = cfl;
        p.step_cfl = step_cfl;
        p.max_steps = max_steps;
        p.wave_cfl = wave_cfl;
        p.reseed = crate::particles::ReseedOptions {
            seed: p.reseed.seed,
            ..crate::particles::ReseedOptions::with_target(target)
        };
        p.pressure.rel_tol = tol;
        p.pressure.warm_start = warm_start;
        p.volume_control = (volume_control > 0.0).then_some(volume_control);
        p.volume_integral = volume_integral;
        p.density_control = (density_control > 0.0).then_some(density_control);
        let collider_refine = entry_refinement(&collider, state.tree.spec().levels)?;
        let colliders: Vec<Collider> = collider.into_iter().map(|e| e.collider).collect();
        let emitters: Vec<Emitter> = emitter
            .into_iter()
            .map(|e| Emitter {
                shape: e.collider,
                velocity: emit_velocity,
            })
            .collect();
        let kills: Vec<Collider> = kill.into_iter().map(|e| e.collider).collect();
        let effects = Effects {
            colliders: &colliders,
            collider_refine: &collider_refine,
            viscosity: (viscosity > 0.0).then_some(viscosity),
            emitters: &emitters,
            kill: &kills,
            accel: (!accel.is_empty()).then_some(&accel[..]),
            refine: vote.as_ref().map(|v| v as &dyn VoxelVote),
        };
        if !(ctx.fps.is_finite() && ctx.fps > 0.0) {
            return Err(NodeError::new(format!(
                "the document's fps is {}; a frame needs a positive length",
                ctx.fps
            )));
        }
        state.advance(1.0 / ctx.fps, &effects).map_err(err)?;
        Ok(vec![Value::Engine(e)])
    })
}

/// The refinement of each collider entry of `liquid.step` on a tree of `levels` levels; the
/// error names the entry (and the node that set it).
fn entry_refinement(entries: &[GroupEntry], levels: u8) -> Result<Vec<ColliderRefine>, NodeError> {
    let finest = levels - 1;
    entries
        .iter()
        .enumerate()
        .map(|(k, e)| match e.refine {
            EntryRefine::Default => Ok(ColliderRefine::Default),
            EntryRefine::Off => Ok(ColliderRefine::Off),
            EntryRefine::Band { band, level } => {
                if level > finest as i64 {
                    return Err(NodeError::new(format!(
                        "input collider: entry {k} ({}) asks for level {level}, but the \
                         liquid's tree has levels 0..={finest}",
                        e.label
                    )));
                }
                Ok(ColliderRefine::Band {
                    band,
                    finest_level: if level < 0 { finest } else { level as u8 },
                })
            }
        })
        .collect()
}

fn stats_op() -> Op {
    let spec = NodeSpec::new(
        "liquid.stats",
        "liquid",
        "Statistics of the liquid's last frame, as named values for io.write_csv (simulated time, steps, \
         advection substeps, particles, leaf voxels in all and per level, tiles, volume, \
         largest grid speed, pressure iterations, viscosity iterations, seconds in all and per \
         stage, advection substeps summed over the particles) and as separate outputs.",
    )
    .input(liquid_port("the liquid"))
    .output(PortSpec::new("columns", PortType::StringArray).doc("the column names"))
    .output(PortSpec::new("values", PortType::FloatArray).doc("the values, one per column"))
    .output(PortSpec::new("particles", PortType::Int).doc("particles"))
    .output(PortSpec::new("voxels", PortType::Int).doc("leaf voxels"))
    .output(PortSpec::new("volume", PortType::Float).doc("liquid volume (m³)"))
    .output(PortSpec::new("max_speed", PortType::Float).doc("largest grid speed of the frame (m/s)"))
    .output(PortSpec::new("pressure_solves", PortType::Int).doc("pressure solves since the start"))
    .output(PortSpec::new("viscosity_solves", PortType::Int).doc("viscosity solves since the start"))
    .output(PortSpec::new("seconds", PortType::Float).doc("seconds the frame's stages took"));
    Op::new(spec, |_, i| {
        let s = liquid_input(&i, 0)?;
        let r = &s.last;
        let volume = s.volume().map_err(err)?;
        let voxels: usize = r.leaf_voxels.iter().sum();
        let mut cols: Vec<String> = [
            "sim_time",
            "volume_error",
            "steps",
            "substeps",
            "particles",
            "voxels",
            "tiles",
            "volume",
            "max_speed",
            "pressure_iterations",
            "viscosity_iterations",
            "seconds",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let mut vals = vec![
            s.time,
            r.volume_error,
            r.steps as f64,
            r.advect_substeps as f64,
            r.particles as f64,
            voxels as f64,
            r.tiles as f64,
            volume,
            r.max_speed,
            r.pressure_iterations as f64,
            r.viscosity_iterations as f64,
            r.times.total(),
        ];
        for (l, n) in r.leaf_voxels.iter().enumerate() {
            cols.push(format!("voxels_level{l}"));
            vals.push(*n as f64);
        }
        for (name, secs) in r.times.named() {
            cols.push(format!("seconds_{name}"));
            vals.push(secs);
        }
        cols.push("particle_substeps".to_string());
        vals.push(r.particle_substeps as f64);
        Ok(vec![
            Value::StringArray(Arc::new(cols)),
            Value::FloatArray(Arc::new(vals)),
            Value::Int(r.particles as i64),
            Value::Int(voxels as i64),
            Value::Float(volume),
            Value::Float(r.max_speed),
            Value::Int(s.counters.pressure_solves as i64),
            Value::Int(s.counters.viscosity_solves as i64),
            Value::Float(r.times.total()),
        ])
    })
}

fn particles_op() -> Op {
    let spec = NodeSpec::new(
        "liquid.particles",
        "liquid",
        "The liquid's particles: positions and velocities in storage order (the order \
         `liquid.step`'s `accel` input expects), for export.particles or a force kernel.",
    )
    .input(liquid_port("the liquid"))
    .output(PortSpec::new("positions", PortType::Vec3Array).doc("positions (m)"))
    .output(PortSpec::new("velocities", PortType::Vec3Array).doc("velocities (m/s)"))
    .output(PortSpec::new("count", PortType::Int).doc("number of particles"));
    Op::new(spec, |_, i| {
        let s = liquid_input(&i, 0)?;
        let p: Vec<DVec3> = s
            .particles
            .positions()
            .iter()
            .map(|v| v.as_dvec3())
            .collect();
        let v: Vec<DVec3> = s
            .particles
            .velocities()
            .iter()
            .map(|v| v.as_dvec3())
            .collect();
        let n = p.len() as i64;
        Ok(vec![
            Value::Vec3Array(Arc::new(p)),
            Value::Vec3Array(Arc::new(v)),
            Value::Int(n),
        ])
    })
}

fn tree_op() -> Op {
    let spec = NodeSpec::new(
        "liquid.tree",
        "liquid",
        "The liquid's tile tree (a copy), with the channels `liquid` (the surface level set, \
         negative inside) and `solid` (walls and colliders, negative inside): for mesh.surface, \
         preview.slice and the tree.* nodes.",
    )
    .input(liquid_port("the liquid"))
    .output(PortSpec::new("tree", PortType::Engine(EngineKind::Tree)).doc("the tree"));
    Op::new(spec, |_, i| {
        let s = liquid_input(&i, 0)?;
        Ok(vec![Value::Engine(EngineValue::new(
            EngineKind::Tree,
            s.tree.clone(),
        ))])
    })
}

pub(super) fn ops(out: &mut Vec<Op>) {
    out.push(source_op());
    out.push(refine_op());
    out.push(step_op());
    out.push(stats_op());
    out.push(particles_op());
    out.push(tree_op());
}
