//! Collider SDF operators: analytic primitives and triangle meshes read from OBJ/PLY with an
//! animated rigid motion (the `collider` engine value), their distance and velocity at points,
//! their band tree, and level-set measures. Adapters over `crate::levelset`; no geometry is
//! computed here.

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

fn collider_input<'a>(i: &'a Inputs<'_>, idx: usize) -> Result<&'a Collider, NodeError> {
    engine_input::<Collider>(i, idx, "a collider")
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
         the current time.",
    )
    .input(
        PortSpec::new("collider", PortType::Engine(EngineKind::Collider))
            .required()
            .doc("the collider"),
    )
    .input(
        PortSpec::new("points", PortType::Vec3Array)
            .required()
            .doc("query positions (m)"),
    )
    .output(PortSpec::new("distance", PortType::FloatArray).doc("signed distance per point (m)"))
    .output(PortSpec::new("velocity", PortType::Vec3Array).doc("velocity per point (m/s)"))
    .time_dependent();
    out.push(Op::new(distance, |ctx, i| {
        let c = collider_input(&i, 0)?;
        let points = points_input(&i, 1)?;
        c.validate(ctx.time).map_err(err)?;
        let d = points.iter().map(|&p| c.distance(p, ctx.time)).collect();
        let v = points.iter().map(|&p| c.velocity(p, ctx.time)).collect();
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
}
