//! Lua nodes as graph node types: the adapter from a loaded [`LuaNode`] to the graph engine's
//! [`NodeType`], the one place where graph values and script values are mapped, and loading a
//! folder of Lua files into a [`Registry`].
//!
//! A node with `evaluate` keeps its declared ports. A kernel-only node gets ports derived from
//! its kernel kind (the declared engine ports are for the FLIP step, which calls the same
//! kernel on particle channels); a node with both is registered twice, the kernel form as
//! `<name>.kernel`:
//!
//! | kind | inputs | outputs |
//! | --- | --- | --- |
//! | `force` | `positions: vec3[]`, `velocities: vec3[]`, `time: float` | `accel: vec3[]` |
//! | `velocity` | `positions: vec3[]`, `time: float` | `velocities: vec3[]` |
//! | `refine` | `positions: vec3[]`, `levels: int[]`, `sdf: float[]` | `decisions: int[]`, `coarsen: int`, `keep: int`, `refine: int` |
//!
//! A `refine` kernel is also registered as `<name>.criterion`: no inputs, the node's
//! parameters, and one output `criterion` (engine kind `criterion`, a [`LuaCriterion`]) for
//! `liquid.step`'s and `liquid.source`'s `criterion` input, which ask the kernel about the
//! liquid's leaf voxels at every refinement.
//!
//! ```
//! use floe::graph::Registry;
//! let mut reg = Registry::new();
//! floe::ops::register_builtins(&mut reg);
//! let failures = floe::script::register_lua_dir(&mut reg, "lua".as_ref());
//! assert!(failures.is_empty());
//! let force = reg.get("vortex_force").unwrap().spec();
//! assert_eq!(force.inputs[0].name, "positions");
//! assert_eq!(force.outputs[0].ty.to_string(), "vec3[]");
//! ```

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use glam::{DVec3, Vec3};
use rayon::prelude::*;

use super::criterion::LuaCriterion;
use super::error::ScriptError;
use super::run::{CallContext, RefineDecision};
use super::spec::{load_dir, KernelKind, LuaNode, PortSpec};
use super::types::{is_engine, PortType, ScriptValue};
use crate::graph::{
    self, EngineKind, EngineValue, EvalContext, Inputs, NodeError, NodeSpec, NodeType, Registry,
    Value,
};

/// How a Lua node runs in a graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GraphMode {
    /// `evaluate` on the declared ports.
    Evaluate,
    /// The kernel on arrays, with ports derived from the kernel kind.
    Kernel(KernelKind),
    /// A `refine` kernel bound to its parameters as a `criterion` value (`<name>.criterion`).
    Criterion,
}

/// A Lua node registered as a graph node type.
pub struct LuaNodeType {
    node: LuaNode,
    mode: GraphMode,
    spec: NodeSpec,
}

impl LuaNodeType {
    /// The graph node types of a loaded Lua node: its `evaluate` form under its name, and its
    /// kernel form (under its name, or `<name>.kernel` when it also has `evaluate`). An
    /// `evaluate` node with engine-typed ports cannot run in a graph yet (engine payloads never
    /// enter Lua): that is a declaration error naming the file and port.
    pub fn from_node(node: &LuaNode) -> Result<Vec<LuaNodeType>, ScriptError> {
        let mut out = Vec::new();
        if node.has_evaluate {
            if let Some(p) = node
                .inputs
                .iter()
                .chain(&node.outputs)
                .find(|p| is_engine(p.ty))
            {
                return Err(ScriptError::Declaration {
                    file: node.file.clone(),
                    line: super::spec::find_port_line(&node.source, &p.name),
                    message: format!(
                        "port '{}' has engine type '{}': an 'evaluate' node cannot take or \
                         produce engine values in a graph (use a kernel for per-element work)",
                        p.name, p.ty
                    ),
                });
            }
            let mut spec = NodeSpec::new(&node.type_name, &node.category, &node.doc);
            spec.inputs = node.inputs.iter().map(graph_port).collect();
            spec.outputs = node.outputs.iter().map(graph_port).collect();
            spec.params = node.params.iter().map(graph_port).collect();
            out.push(LuaNodeType {
                node: node.clone(),
                mode: GraphMode::Evaluate,
                spec: spec.time_dependent(),
            });
        }
        if let Some(kind) = node.kernel {
            let name = if node.has_evaluate {
                format!("{}.kernel", node.type_name)
            } else {
                node.type_name.clone()
            };
            let doc = format!(
                "{} (Lua {} kernel over arrays, from {})",
                node.doc,
                kind.name(),
                node.file
            );
            let mut spec = NodeSpec::new(&name, &node.category, doc.trim_start());
            spec.inputs = kernel_inputs(kind);
            spec.outputs = kernel_outputs(kind);
            spec.params = node.params.iter().map(graph_port).collect();
            out.push(LuaNodeType {
                node: node.clone(),
                mode: GraphMode::Kernel(kind),
                spec: spec.time_dependent(),
            });
            if kind == KernelKind::Refine {
                let doc = format!(
                    "{} (Lua refine kernel from {} as a refinement criterion: connect it to \
                     liquid.step's `criterion` input, and to liquid.source's for the first tree)",
                    node.doc, node.file
                );
                let mut spec = NodeSpec::new(
                    &format!("{}.criterion", node.type_name),
                    &node.category,
                    doc.trim_start(),
                );
                spec.params = node.params.iter().map(graph_port).collect();
                spec.outputs = vec![graph::PortSpec::new(
                    "criterion",
                    PortType::Engine(EngineKind::Criterion),
                )
                .doc("the kernel with these parameters, asked per leaf voxel at every refinement")];
                out.push(LuaNodeType {
                    node: node.clone(),
                    mode: GraphMode::Criterion,
                    spec,
                });
            }
        }
        Ok(out)
    }

    /// The Lua node behind this type.
    pub fn lua_node(&self) -> &LuaNode {
        &self.node
    }

    /// How it runs.
    pub fn mode(&self) -> GraphMode {
        self.mode
    }
}

fn kernel_inputs(kind: KernelKind) -> Vec<graph::PortSpec> {
    let positions = graph::PortSpec::new("positions", PortType::Vec3Array)
        .required()
        .doc("element positions (m)");
    let time = graph::PortSpec::new("time", PortType::Float)
        .required()
        .doc("kernel time t (s); connect time.seconds for the frame's time");
    match kind {
        KernelKind::Force => vec![
            positions,
            graph::PortSpec::new("velocities", PortType::Vec3Array)
                .required()
                .doc("element velocities (m/s), as many as positions"),
            time,
        ],
        KernelKind::Velocity => vec![positions, time],
        KernelKind::Refine => vec![
            positions,
            graph::PortSpec::new("levels", PortType::IntArray)
                .required()
                .doc("tree level of each voxel (0..=255), as many as positions"),
            graph::PortSpec::new("sdf", PortType::FloatArray)
                .required()
                .doc("signed distance at each voxel (m), as many as positions"),
        ],
    }
}

fn kernel_outputs(kind: KernelKind) -> Vec<graph::PortSpec> {
    match kind {
        KernelKind::Force => vec![graph::PortSpec::new("accel", PortType::Vec3Array)
            .doc("acceleration of each element (m/s^2)")],
        KernelKind::Velocity => vec![graph::PortSpec::new("velocities", PortType::Vec3Array)
            .doc("velocity of each element (m/s)")],
        KernelKind::Refine => vec![
            graph::PortSpec::new("decisions", PortType::IntArray)
                .doc("per voxel: -1 coarsen, 0 keep, 1 refine"),
            graph::PortSpec::new("coarsen", PortType::Int).doc("number of voxels to coarsen"),
            graph::PortSpec::new("keep", PortType::Int).doc("number of voxels to keep"),
            graph::PortSpec::new("refine", PortType::Int).doc("number of voxels to refine"),
        ],
    }
}

impl NodeType for LuaNodeType {
    fn spec(&self) -> &NodeSpec {
        &self.spec
    }

    fn evaluate(&self, ctx: &EvalContext<'_>, inputs: Inputs<'_>) -> Result<Vec<Value>, NodeError> {
        let call = CallContext {
            node_id: ctx.node_id.to_string(),
            frame: ctx.frame,
            time: ctx.time,
            seed: ctx.seed,
        };
        let fail = |e: ScriptError| NodeError::new(e.to_string());
        let params = named(&self.spec.params, inputs.params)?;
        match self.mode {
            GraphMode::Evaluate => {
                let ins = named(&self.spec.inputs, &inputs.inputs)?;
                let mut outs = self.node.evaluate(&call, &ins, &params).map_err(fail)?;
                self.spec
                    .outputs
                    .iter()
                    .map(|p| {
                        outs.remove(&p.name).map(to_graph).ok_or_else(|| {
                            NodeError::new(format!(
                                "{}: node '{}': evaluate gave no value for output '{}'",
                                self.node.file, ctx.node_id, p.name
                            ))
                        })
                    })
                    .collect()
            }
            GraphMode::Criterion => {
                let c = LuaCriterion::new(&self.node, ctx.node_id, params).map_err(fail)?;
                Ok(vec![Value::Engine(EngineValue::new(
                    EngineKind::Criterion,
                    c,
                ))])
            }
            GraphMode::Kernel(kind) => {
                let pos = points(inputs.get(0)?, "positions")?;
                // Kernel output always goes to a fresh buffer that is dropped on error, so a
                // failing kernel never leaves a half-written array on any port.
                match kind {
                    KernelKind::Force => {
                        let vel = points(inputs.get(1)?, "velocities")?;
                        let t = inputs.float(2)? as f32;
                        let mut out = vec![Vec3::ZERO; pos.len()];
                        self.node
                            .apply_force(&call, &params, &pos, &vel, t, &mut out)
                            .map_err(fail)?;
                        Ok(vec![from_points(&out)])
                    }
                    KernelKind::Velocity => {
                        let t = inputs.float(1)? as f32;
                        let mut out = vec![Vec3::ZERO; pos.len()];
                        self.node
                            .apply_velocity(&call, &params, &pos, t, &mut out)
                            .map_err(fail)?;
                        Ok(vec![from_points(&out)])
                    }
                    KernelKind::Refine => {
                        let levels = levels(inputs.get(1)?)?;
                        let sdf = floats(inputs.get(2)?, "sdf")?;
                        let mut out = vec![RefineDecision::Keep; pos.len()];
                        self.node
                            .apply_refine(&call, &params, &pos, &levels, &sdf, &mut out)
                            .map_err(fail)?;
                        let count = |d: RefineDecision| {
                            Value::Int(out.iter().filter(|&&x| x == d).count() as i64)
                        };
                        Ok(vec![
                            Value::IntArray(Arc::new(out.iter().map(|&d| d as i64).collect())),
                            count(RefineDecision::Coarsen),
                            count(RefineDecision::Keep),
                            count(RefineDecision::Refine),
                        ])
                    }
                }
            }
        }
    }
}

/// Loads every Lua node file of `dir` (see [`load_dir`]) and registers its graph node types.
/// Returns one error per file that failed (syntax, declaration, duplicate name, ...): the other
/// files are registered all the same, and each failure is noted in the registry under the type
/// name it would have had (see [`Registry::note_broken`]), so a graph using it reports the
/// real cause with file and line.
pub fn register_lua_dir(reg: &mut Registry, dir: &Path) -> Vec<ScriptError> {
    let (nodes, mut errors) = load_dir(dir);
    for node in &nodes {
        let types = match LuaNodeType::from_node(node) {
            Ok(t) => t,
            Err(e) => {
                errors.push(e);
                continue;
            }
        };
        for t in types {
            if let Err(e) = reg.register(Arc::new(t)) {
                errors.push(ScriptError::Declaration {
                    file: node.file.clone(),
                    line: super::spec::find_line(&node.source, "name"),
                    message: e.message,
                });
            }
        }
    }
    for e in &errors {
        for name in guessed_names(e.file()) {
            reg.note_broken(&name, e.to_string());
        }
    }
    errors
}

/// The type names a failed file would have registered: its declared `name = "..."` (found in
/// the text, since the file may not even compile) and its file stem.
fn guessed_names(file: &str) -> Vec<String> {
    let path = Path::new(file);
    let mut names = Vec::new();
    if let Ok(text) = std::fs::read_to_string(path) {
        if let Some(n) = declared_name(&text) {
            names.push(n.to_string());
        }
    }
    if let Some(stem) = path.file_stem().and_then(|s| s.to_str()) {
        if !names.iter().any(|n| n == stem) {
            names.push(stem.to_string());
        }
    }
    names
}

/// The first `name = "..."` (or `'...'`) outside comments.
fn declared_name(text: &str) -> Option<&str> {
    for line in text.lines() {
        let code = line.split("--").next().unwrap_or("");
        let Some(i) = code.find("name") else { continue };
        let rest = code[i + 4..].trim_start();
        let Some(rest) = rest.strip_prefix('=') else {
            continue;
        };
        let rest = rest.trim_start();
        let q = rest.chars().next()?;
        if q != '"' && q != '\'' {
            continue;
        }
        let body = &rest[1..];
        if let Some(end) = body.find(q) {
            return Some(&body[..end]);
        }
    }
    None
}

// ---- The one mapping between graph values and script values. ----

fn graph_port(p: &PortSpec) -> graph::PortSpec {
    graph::PortSpec {
        name: p.name.clone(),
        ty: p.ty,
        default: p.default.clone().map(to_graph),
        range: p.range,
        doc: p.doc.clone(),
        required: p.required,
    }
}

/// A graph value as a script value; `None` for engine values (which never enter Lua).
pub fn to_script(v: &Value) -> Option<ScriptValue> {
    let v3 = |v: &DVec3| v.as_vec3();
    Some(match v {
        Value::Bool(b) => ScriptValue::Bool(*b),
        Value::Int(i) => ScriptValue::Int(*i),
        Value::Float(x) => ScriptValue::Float(*x),
        Value::Vec3(v) => ScriptValue::Vec3(v3(v)),
        Value::String(s) => ScriptValue::Str(s.to_string()),
        Value::BoolArray(a) => ScriptValue::BoolArray(a.to_vec()),
        Value::IntArray(a) => ScriptValue::IntArray(a.to_vec()),
        Value::FloatArray(a) => ScriptValue::FloatArray(a.to_vec()),
        Value::Vec3Array(a) => ScriptValue::Vec3Array(a.iter().map(v3).collect()),
        Value::StringArray(a) => ScriptValue::StrArray(a.to_vec()),
        Value::Engine(_) => return None,
    })
}

/// A script value as a graph value.
pub fn to_graph(v: ScriptValue) -> Value {
    match v {
        ScriptValue::Bool(b) => Value::Bool(b),
        ScriptValue::Int(i) => Value::Int(i),
        ScriptValue::Float(x) => Value::Float(x),
        ScriptValue::Vec3(v) => Value::Vec3(v.as_dvec3()),
        ScriptValue::Str(s) => Value::string(s),
        ScriptValue::BoolArray(a) => Value::BoolArray(Arc::new(a)),
        ScriptValue::IntArray(a) => Value::IntArray(Arc::new(a)),
        ScriptValue::FloatArray(a) => Value::FloatArray(Arc::new(a)),
        ScriptValue::Vec3Array(a) => {
            Value::Vec3Array(Arc::new(a.iter().map(|v| v.as_dvec3()).collect()))
        }
        ScriptValue::StrArray(a) => Value::StringArray(Arc::new(a)),
    }
}

/// Values in declaration order, by name, as script values.
fn named(
    decl: &[graph::PortSpec],
    values: &[Value],
) -> Result<BTreeMap<String, ScriptValue>, NodeError> {
    decl.iter()
        .zip(values)
        .map(|(p, v)| {
            to_script(v).map(|s| (p.name.clone(), s)).ok_or_else(|| {
                NodeError::new(format!("port '{}': engine values cannot enter Lua", p.name))
            })
        })
        .collect()
}

/// A `vec3[]` as the f32 points kernels read (core modules store f32). Element-wise, so the
/// parallel conversion gives the same result at any thread count.
fn points(v: &Value, port: &str) -> Result<Vec<Vec3>, NodeError> {
    match v {
        Value::Vec3Array(a) => Ok(a.par_iter().map(|p| p.as_vec3()).collect()),
        other => Err(NodeError::new(format!(
            "input '{port}': expected vec3[], got {}",
            other.port_type()
        ))),
    }
}

fn from_points(a: &[Vec3]) -> Value {
    Value::Vec3Array(Arc::new(a.par_iter().map(|p| p.as_dvec3()).collect()))
}

fn floats(v: &Value, port: &str) -> Result<Vec<f32>, NodeError> {
    match v {
        Value::FloatArray(a) => Ok(a.par_iter().map(|&x| x as f32).collect()),
        other => Err(NodeError::new(format!(
            "input '{port}': expected float[], got {}",
            other.port_type()
        ))),
    }
}

fn levels(v: &Value) -> Result<Vec<u8>, NodeError> {
    match v {
        Value::IntArray(a) => a
            .iter()
            .enumerate()
            .map(|(i, &l)| {
                u8::try_from(l).map_err(|_| {
                    NodeError::new(format!(
                        "input 'levels': element {i} is {l}, a level must lie in 0..=255"
                    ))
                })
            })
            .collect(),
        other => Err(NodeError::new(format!(
            "input 'levels': expected int[], got {}",
            other.port_type()
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn declared_name_is_found_in_broken_text() {
        assert_eq!(
            declared_name("-- name = \"no\"\nreturn { name = 'swirl', inputs = {"),
            Some("swirl")
        );
        assert_eq!(declared_name("return {"), None);
    }

    #[test]
    fn values_round_trip_through_script() {
        let vals = [
            Value::Int(3),
            Value::Float(0.5),
            Value::Vec3(DVec3::new(1.0, 2.0, 3.0)),
            Value::string("x"),
            Value::Vec3Array(Arc::new(vec![DVec3::new(0.25, 0.5, 1.0)])),
            Value::StringArray(Arc::new(vec!["a".into()])),
        ];
        for v in vals {
            assert_eq!(to_graph(to_script(&v).unwrap()), v);
        }
    }
}
