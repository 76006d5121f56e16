//! Collider SDF operators: analytic primitives and triangle meshes read from OBJ/PLY with an
//! animated rigid motion (the `collider` engine value), groups of several colliders with their
//! own refinement settings (`collider.group`, `collider.refine`), their distance and velocity
//! at points, their band tree, and level-set measures. Adapters over `crate::levelset`; no
//! geometry is computed here.
//!
//! A `collider` engine value holds either one [`Collider`] or a [`ColliderGroup`] (entries in
//! order, each a collider with how it attracts the liquid's resolution). Inputs that take
//! several solids or shapes (`liquid.step`'s `collider`, `emitter` and `kill`,
//! `liquid.source`'s `shape`, `preview.slice`, `collider.distance`) read both through
//! [`colliders_input`]; an input that needs one shape (`collider.to_tree`) reads
//! [`single_collider`], which names a group as the wrong thing.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::SystemTime;

use glam::EulerRot;

use super::tree::{band_tree_ports, level_set_ports, roots_covering, tree_input};
use super::{engine_input, Op};
use crate::graph::{
    EngineKind, EngineValue, EvalContext, Inputs, NodeError, NodeSpec, PortSpec, PortType, Value,
};
use crate::io::{read_obj, read_ply_mesh, TriMesh};
use crate::levelset::{
    collider_tree, measure, Collider, DQuat, MeshSdf, Motion, Primitive, Transform,
};
use crate::math::DVec3;
use crate::tree::TreeSpec;

fn err(e: impl std::fmt::Display) -> NodeError {
    NodeError::new(e.to_string())
}

/// How a group entry attracts the liquid's resolution (resolved against the liquid's levels by
/// `liquid.step`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum EntryRefine {
    /// `liquid.refine`'s `collider_band` and `collider_level` (the liquid's criterion).
    Default,
    /// No refinement around it.
    Off,
    /// Its own band (voxels of each level) and finest level (-1: the tree's finest).
    Band { band: f64, level: i64 },
}

/// One collider of a group, with where it came from (for messages).
#[derive(Clone, Debug, PartialEq)]
pub(super) struct GroupEntry {
    pub collider: Collider,
    pub refine: EntryRefine,
    /// Who set the entry up, e.g. `collider.refine "paddle_res"` or `collider.group "solids"
    /// input b`.
    pub label: String,
}

/// Several colliders as one `collider` engine value (`collider.group`, `collider.refine`).
#[derive(Clone, Debug, PartialEq)]
pub(super) struct ColliderGroup {
    pub entries: Vec<GroupEntry>,
}

/// Optional input `idx` (port `port`) as a list of colliders: none when unconnected, one
/// entry (default refinement, labelled `label`) for a plain collider, a group's entries in
/// order.
pub(super) fn colliders_input(
    i: &Inputs<'_>,
    idx: usize,
    port: &str,
    label: &str,
) -> Result<Vec<GroupEntry>, NodeError> {
    match i.get(idx)? {
        Value::Engine(e) if e.is_absent() => Ok(Vec::new()),
        Value::Engine(e) => {
            if let Some(c) = e.get::<Collider>() {
                Ok(vec![GroupEntry {
                    collider: c.clone(),
                    refine: EntryRefine::Default,
                    label: label.to_string(),
                }])
            } else if let Some(g) = e.get::<ColliderGroup>() {
                Ok(g.entries.clone())
            } else {
                Err(NodeError::new(format!(
                    "input {port}: expected a collider or a collider group, got a {} value",
                    e.kind().name()
                )))
            }
        }
        other => Err(NodeError::new(format!(
            "input {port}: expected a collider, got {}",
            other.port_type()
        ))),
    }
}

/// Optional input `idx` (port `port`) as one collider: a group is refused by name (this input
/// takes one shape).
pub(super) fn single_collider<'a>(
    i: &'a Inputs<'_>,
    idx: usize,
    port: &str,
) -> Result<Option<&'a Collider>, NodeError> {
    match i.get(idx)? {
        Value::Engine(e) if e.is_absent() => Ok(None),
        Value::Engine(e) => match (e.get::<Collider>(), e.get::<ColliderGroup>()) {
            (Some(c), _) => Ok(Some(c)),
            (None, Some(g)) => Err(NodeError::new(format!(
                "input {port}: expected one collider, got a group of {} (groups are for \
                 liquid.step, liquid.source, preview.slice and collider.distance)",
                g.entries.len()
            ))),
            (None, None) => engine_input::<Collider>(i, idx, "a collider").map(Some),
        },
        _ => engine_input::<Collider>(i, idx, "a collider").map(Some),
    }
}

fn collider_input<'a>(i: &'a Inputs<'_>, idx: usize) -> Result<&'a Collider, NodeError> {
    single_collider(i, idx, "collider")?
        .ok_or_else(|| NodeError::new("input collider: expected a collider, got none"))
}

/// The group inputs of `collider.group`.
const GROUP_INPUTS: [&str; 8] = ["a", "b", "c", "d", "e", "f", "g", "h"];

fn group_ops(out: &mut Vec<Op>) {
    let mut spec = NodeSpec::new(
        "collider.group",
        "collider",
        "Several colliders as one: connect up to eight colliders (or groups, which are \
         flattened) to a..h; the output is a collider group for liquid.step's collider, \
         emitter and kill inputs, liquid.source's shape (filled as one union), preview.slice \
         and collider.distance (their union: the smallest distance, the nearest one's \
         velocity). In liquid.step every entry is a solid \
         that imposes its own velocity and, by default, attracts resolution with \
         liquid.refine's collider_band and collider_level; wrap a collider in collider.refine \
         first to give it its own band and level or none. Entries keep the order a..h.",
    );
    for name in GROUP_INPUTS {
        spec = spec.input(
            PortSpec::new(name, PortType::Engine(EngineKind::Collider))
                .doc("a collider or a collider group (optional; at least one of a..h)"),
        );
    }
    let spec = spec.output(
        PortSpec::new("collider", PortType::Engine(EngineKind::Collider))
            .doc("the group: the connected entries in the order a..h"),
    );
    out.push(Op::new(spec, |ctx: &EvalContext<'_>, i| {
        let mut entries = Vec::new();
        for (idx, name) in GROUP_INPUTS.iter().enumerate() {
            let label = format!("collider.group \"{}\" input {name}", ctx.node_id);
            entries.extend(colliders_input(&i, idx, name, &label)?);
        }
        if entries.is_empty() {
            return Err(NodeError::new(
                "inputs a..h: no collider connected (expected at least one)",
            ));
        }
        Ok(vec![Value::Engine(EngineValue::new(
            EngineKind::Collider,
            ColliderGroup { entries },
        ))])
    }));

    let spec = NodeSpec::new(
        "collider.refine",
        "collider",
        "Gives a collider (or every entry of a group) its own refinement in liquid.step: the \
         liquid's tile tree is refined to `level` within `band` voxels (of each level's own \
         size) of its surface, in place of liquid.refine's collider_band and collider_level; \
         band 0: it does not attract resolution at all (it is still a solid). The output is a \
         collider group of one entry (or of the group's entries); connect it to liquid.step's \
         collider input directly or through collider.group.",
    )
    .input(
        PortSpec::new("collider", PortType::Engine(EngineKind::Collider))
            .required()
            .doc("the collider (or group) whose refinement this sets"),
    )
    .param(
        PortSpec::new("band", PortType::Float)
            .default_value(2.0)
            .range(0.0, 50.0)
            .doc("band around the collider's surface refined to `level`, in voxels of each level (0: no refinement around it)"),
    )
    .param(
        PortSpec::new("level", PortType::Int)
            .default_value(-1i64)
            .range(-1.0, 6.0)
            .doc("finest level near the collider (-1: the liquid's finest level; checked against the liquid's levels in liquid.step)"),
    )
    .output(
        PortSpec::new("collider", PortType::Engine(EngineKind::Collider))
            .doc("the collider with its refinement, as a collider group"),
    );
    out.push(Op::new(spec, |ctx: &EvalContext<'_>, i| {
        let band = i.param_float(0)?;
        let level = i.param_int(1)?;
        if !(band.is_finite() && band >= 0.0) {
            return Err(NodeError::new(format!(
                "parameter band: expected a finite band ≥ 0 voxels, got {band}"
            )));
        }
        if level < -1 {
            return Err(NodeError::new(format!(
                "parameter level: expected -1 (the finest) or a level ≥ 0, got {level}"
            )));
        }
        let label = format!("collider.refine \"{}\"", ctx.node_id);
        let mut entries = colliders_input(&i, 0, "collider", &label)?;
        if entries.is_empty() {
            return Err(NodeError::new(
                "input collider: expected a collider, got none",
            ));
        }
        let refine = if band > 0.0 {
            EntryRefine::Band { band, level }
        } else {
            EntryRefine::Off
        };
        for e in &mut entries {
            e.refine = refine;
            e.label = label.clone();
        }
        Ok(vec![Value::Engine(EngineValue::new(
            EngineKind::Collider,
            ColliderGroup { entries },
        ))])
    }));
}

fn points_input(i: &Inputs<'_>, idx: usize) -> Result<Arc<Vec<DVec3>>, NodeError> {
    match i.get(idx)? {
        Value::Vec3Array(p) => Ok(p.clone()),
        other => Err(NodeError::new(format!(
            "input {idx}: expected vec3[], got {}",
            other.port_type()
        ))),
    }
}

/// The motion inputs every primitive node shares, in this order after its shape inputs.
fn with_motion(spec: NodeSpec) -> NodeSpec {
    spec.input(
        PortSpec::new("translation", PortType::Vec3)
            .default_value(DVec3::ZERO)
            .doc("position of the shape's centre at time 0 (m)"),
    )
    .input(
        PortSpec::new("rotation", PortType::Vec3)
            .default_value(DVec3::ZERO)
            .doc("orientation at time 0: Euler angles X, Y, Z in degrees"),
    )
    .input(
        PortSpec::new("scale", PortType::Float)
            .default_value(1.0)
            .range(1e-6, 1e6)
            .doc("uniform scale at time 0 (distances stay exact)"),
    )
    .input(
        PortSpec::new("velocity", PortType::Vec3)
            .default_value(DVec3::ZERO)
            .doc("linear velocity (m/s): the shape moves, and boundary conditions see it"),
    )
    .input(
        PortSpec::new("angular_velocity", PortType::Vec3)
            .default_value(DVec3::ZERO)
            .doc("angular velocity about the centre (rad/s, world axes)"),
    )
    .output(
        PortSpec::new("collider", PortType::Engine(EngineKind::Collider))
            .doc("the shape and its motion"),
    )
}

fn motion(i: &Inputs<'_>, first: usize) -> Result<Motion, NodeError> {
    let r = i.vec3(first + 1)?;
    let rotation = DQuat::from_euler(
        EulerRot::XYZ,
        r.x.to_radians(),
        r.y.to_radians(),
        r.z.to_radians(),
    );
    Ok(Motion {
        base: Transform {
            translation: i.vec3(first)?,
            rotation,
            scale: i.float(first + 2)?,
        },
        velocity: i.vec3(first + 3)?,
        angular_velocity: i.vec3(first + 4)?,
        scale_rate: 0.0,
    })
}

fn primitive_op(
    name: &str,
    doc: &str,
    shape_ports: Vec<PortSpec>,
    shape: impl Fn(&Inputs<'_>) -> Result<Primitive, NodeError> + Send + Sync + 'static,
) -> Op {
    let mut spec = NodeSpec::new(name, "collider", doc);
    let n = shape_ports.len();
    for p in shape_ports {
        spec = spec.input(p);
    }
    Op::new(with_motion(spec), move |_: &EvalContext<'_>, i| {
        let collider = Collider {
            shape: shape(&i)?,
            motion: motion(&i, n)?,
        };
        collider.validate(0.0).map_err(err)?;
        Ok(vec![Value::Engine(EngineValue::new(
            EngineKind::Collider,
            collider,
        ))])
    })
}

/// Reads an OBJ or PLY mesh by its extension; errors name the parameter and the file.
pub(super) fn read_mesh_file(path: &Path) -> Result<TriMesh, NodeError> {
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    let read = match ext.as_str() {
        "obj" => read_obj(path),
        "ply" => read_ply_mesh(path),
        _ => {
            return Err(NodeError::new(format!(
                "parameter file \"{}\": expected a .obj or .ply file",
                path.display()
            )))
        }
    };
    read.map_err(|e| NodeError::new(format!("parameter file: cannot read the mesh: {e}")))
}

/// Prepared meshes by file, reused while the file's length and modification time are
/// unchanged: an animated `collider.mesh` re-evaluates every frame, but reads its file once.
#[derive(Default)]
struct MeshCache {
    entries: Mutex<HashMap<PathBuf, CachedMesh>>,
}

/// A prepared mesh with the file length and modification time it was read at.
type CachedMesh = (u64, Option<SystemTime>, Arc<MeshSdf>);

/// Files remembered at once (a graph rarely reads more meshes than this).
const MESH_CACHE_FILES: usize = 16;

impl MeshCache {
    fn get(&self, path: &Path) -> Result<Arc<MeshSdf>, NodeError> {
        let meta = std::fs::metadata(path).map_err(|e| {
            NodeError::new(format!(
                "parameter file \"{}\": cannot read the mesh: {e}",
                path.display()
            ))
        })?;
        let stamp = (meta.len(), meta.modified().ok());
        if let Ok(map) = self.entries.lock() {
            if let Some((len, time, sdf)) = map.get(path) {
                if (*len, *time) == stamp && stamp.1.is_some() {
                    return Ok(sdf.clone());
                }
            }
        }
        let mesh = read_mesh_file(path)?;
        let sdf = Arc::new(MeshSdf::new(&mesh.positions, &mesh.triangles).map_err(|e| {
            let why = match e {
                crate::levelset::LevelSetError::BadParameter { why, .. } => why,
                other => other.to_string(),
            };
            NodeError::new(format!("parameter file \"{}\": {why}", path.display()))
        })?);
        if let Ok(mut map) = self.entries.lock() {
            if map.len() >= MESH_CACHE_FILES {
                map.clear();
            }
            map.insert(path.to_path_buf(), (stamp.0, stamp.1, sdf.clone()));
        }
        Ok(sdf)
    }
}

fn length(name: &str, default: f64, doc: &str) -> PortSpec {
    PortSpec::new(name, PortType::Float)
        .default_value(default)
        .range(1e-6, 1e6)
        .doc(doc)
}

pub(super) fn ops(out: &mut Vec<Op>) {
    out.push(primitive_op(
        "collider.sphere",
        "A sphere collider with exact signed distance (negative inside).",
        vec![length("radius", 0.5, "radius (m)")],
        |i| {
            Ok(Primitive::Sphere {
                radius: i.float(0)?,
            })
        },
    ));
    out.push(primitive_op(
        "collider.box",
        "A box collider with exact signed distance (negative inside).",
        vec![PortSpec::new("size", PortType::Vec3)
            .default_value(DVec3::ONE)
            .doc("edge lengths along the local x, y, z axes (m)")],
        |i| {
            Ok(Primitive::Box {
                half: i.vec3(0)? * 0.5,
            })
        },
    ));
    out.push(primitive_op(
        "collider.capsule",
        "A capsule collider (a segment along local y swept by a radius), exact distance.",
        vec![
            length(
                "height",
                1.0,
                "length of the axis segment (m), caps excluded",
            ),
            length("radius", 0.25, "radius (m)"),
        ],
        |i| {
            Ok(Primitive::Capsule {
                half_height: 0.5 * i.float(0)?,
                radius: i.float(1)?,
            })
        },
    ));
    out.push(primitive_op(
        "collider.cylinder",
        "A capped cylinder collider around local y, exact distance.",
        vec![
            length("height", 1.0, "height (m)"),
            length("radius", 0.25, "radius (m)"),
        ],
        |i| {
            Ok(Primitive::Cylinder {
                half_height: 0.5 * i.float(0)?,
                radius: i.float(1)?,
            })
        },
    ));
    out.push(primitive_op(
        "collider.torus",
        "A torus collider: a ring in the local xz plane, exact distance.",
        vec![
            length("major_radius", 0.5, "radius of the ring (m)"),
            length("minor_radius", 0.15, "radius of the tube (m)"),
        ],
        |i| {
            Ok(Primitive::Torus {
                major: i.float(0)?,
                minor: i.float(1)?,
            })
        },
    ));
    out.push(primitive_op(
        "collider.plane",
        "A half-space collider: inside is where (p - translation) · normal < 0 (a floor with \
         the default normal).",
        vec![PortSpec::new("normal", PortType::Vec3)
            .default_value(DVec3::Y)
            .doc("outward normal in the local frame (normalised on use)")],
        |i| Ok(Primitive::Plane { normal: i.vec3(0)? }),
    ));

    let mesh = NodeSpec::new(
        "collider.mesh",
        "collider",
        "A triangle-mesh collider read from an OBJ or PLY file (a relative path is relative to \
         the folder of the graph file that declares the node): exact distance to the nearest triangle, negative where the generalised \
         winding number exceeds ½, so meshes with holes still have an inside. The file is read \
         once and reused while it is unchanged.",
    )
    .param(
        PortSpec::new("file", PortType::String)
            .required()
            .doc("path of a .obj or .ply triangle mesh (in the collider's local frame), relative to the graph file's folder"),
    );
    let cache = MeshCache::default();
    out.push(Op::new(with_motion(mesh), move |ctx, i| {
        let file = ctx.resolve(Path::new(&*i.param_string(0)?));
        let collider = Collider {
            shape: Primitive::Mesh(cache.get(&file)?),
            motion: motion(&i, 0)?,
        };
        collider.validate(0.0).map_err(err)?;
        Ok(vec![Value::Engine(EngineValue::new(
            EngineKind::Collider,
            collider,
        ))])
    }));

    let distance = NodeSpec::new(
        "collider.distance",
        "collider",
        "The collider's signed distance (negative inside) and material velocity at points, at \
         the current time; of a collider group, the union's: the smallest distance and the \
         velocity of the entry it belongs to.",
    )
    .input(
        PortSpec::new("collider", PortType::Engine(EngineKind::Collider))
            .required()
            .doc("the collider or collider group"),
    )
    .input(
        PortSpec::new("points", PortType::Vec3Array)
            .required()
            .doc("query positions (m)"),
    )
    .output(
        PortSpec::new("distance", PortType::FloatArray)
            .doc("signed distance per point (m; of a group: the smallest)"),
    )
    .output(PortSpec::new("velocity", PortType::Vec3Array).doc("velocity per point (m/s)"))
    .time_dependent();
    out.push(Op::new(distance, |ctx, i| {
        let entries = colliders_input(&i, 0, "collider", "input collider")?;
        let points = points_input(&i, 1)?;
        for e in &entries {
            e.collider.validate(ctx.time).map_err(err)?;
        }
        // A group's union: the smallest distance, and the velocity of the collider it is to.
        let (d, v): (Vec<f64>, Vec<DVec3>) = points
            .iter()
            .map(|&p| {
                entries
                    .iter()
                    .map(|e| (e.collider.distance(p, ctx.time), &e.collider))
                    .fold(None, |best: Option<(f64, &Collider)>, (d, c)| match best {
                        Some((bd, _)) if bd <= d => best,
                        _ => Some((d, c)),
                    })
                    .map_or((f64::INFINITY, DVec3::ZERO), |(d, c)| {
                        (d, c.velocity(p, ctx.time))
                    })
            })
            .unzip();
        Ok(vec![
            Value::FloatArray(Arc::new(d)),
            Value::Vec3Array(Arc::new(v)),
        ])
    }));

    let to_tree = NodeSpec::new(
        "collider.to_tree",
        "collider",
        "Samples the collider at the current time into an adaptive tile tree over a box: \
         refined in a band around its surface down to the finest level, with the exact signed \
         distance in the f32 channel `sdf` at every voxel of every level.",
    )
    .input(
        PortSpec::new("collider", PortType::Engine(EngineKind::Collider))
            .required()
            .doc("the collider"),
    )
    .param(
        PortSpec::new("min", PortType::Vec3)
            .default_value(DVec3::splat(-1.0))
            .doc("lower corner of the domain (m)"),
    )
    .param(
        PortSpec::new("max", PortType::Vec3)
            .default_value(DVec3::splat(1.0))
            .doc("upper corner of the domain (m)"),
    )
    .time_dependent();
    let to_tree = band_tree_ports(to_tree, 0.2, 0.1);
    out.push(Op::new(to_tree, |ctx, i| {
        let c = collider_input(&i, 0)?;
        let (lo, hi) = (i.param_vec3(0)?, i.param_vec3(1)?);
        if !(lo.cmplt(hi).all()) {
            return Err(NodeError::new(format!(
                "parameters min {lo} and max {hi}: min must be below max on every axis"
            )));
        }
        let h0 = i.param_float(2)?;
        let spec = TreeSpec::new(DVec3::ZERO, h0, i.param_int(3)? as u8).map_err(err)?;
        let roots = roots_covering(lo, hi, h0)?;
        let tree =
            collider_tree(spec, &roots, c, ctx.time, i.param_float(4)?, "sdf").map_err(err)?;
        Ok(vec![Value::Engine(EngineValue::new(
            EngineKind::Tree,
            tree,
        ))])
    }));

    let measures = level_set_ports(NodeSpec::new(
        "levelset.measure",
        "levelset",
        "Enclosed volume and surface area of the level set in an f32 channel of a tree \
         (negative inside), summed over leaf voxels with a smoothed Heaviside and delta.",
    ))
    .output(PortSpec::new("volume", PortType::Float).doc("enclosed volume (m³)"))
    .output(PortSpec::new("area", PortType::Float).doc("surface area (m²)"));
    out.push(Op::new(measures, |_, i| {
        let tree = tree_input(&i, 0)?;
        let channel = i.param_string(0)?;
        let m = measure(tree, &channel)
            .map_err(|e| NodeError::new(format!("parameter channel \"{channel}\": {e}")))?;
        Ok(vec![Value::Float(m.volume), Value::Float(m.area)])
    }));
    group_ops(out);
}
