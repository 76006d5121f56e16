//! Compile: document → flat, type-checked [`Plan`]. Compounds are expanded (inner ids become
//! `outer/inner`), every connection, parameter and literal is checked, cycles are rejected,
//! and the nodes are put in topological order (petgraph). All errors are collected.
//!
//! ```
//! use floe::graph::{compile_str, Registry};
//! let mut reg = Registry::new();
//! floe::ops::register_builtins(&mut reg);
//! let plan = compile_str(r#"{"format": "floe-graph", "version": 1,
//!   "nodes": [{"id": "a", "type": "const.int", "params": {"value": 2}},
//!             {"id": "b", "type": "math.add", "params": {"b": 0.5}}],
//!   "connections": [{"from": "a.out", "to": "b.a"}],
//!   "terminals": {"sum": "b.out"}}"#, None, &reg).unwrap();
//! assert_eq!(plan.nodes.len(), 2);
//! ```

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use petgraph::graph::{DiGraph, NodeIndex};

use super::document::{split_endpoint, Document, SourceIndex};
use super::error::{nearest, ErrorKind, GraphError};
use super::hash::StableHasher;
use super::registry::{Entry, Registry};
use super::spec::{NodeSpec, NodeType, PortSpec};
use super::types::{Conversion, PortType};
use super::value::{EngineValue, Value};

/// A parameter or literal value: constant, or keyframed per frame.
#[derive(Clone, Debug)]
pub enum Param {
    /// A constant value and its hash.
    Const(Value, u64),
    /// Keys `(frame, value)` sorted by frame; floats and vec3 interpolate linearly, other
    /// types hold the previous key; frames outside the keys clamp to the ends.
    Keyed(Vec<(i64, Value)>),
}

impl Param {
    fn constant(v: Value) -> Self {
        let h = v.content_hash();
        Param::Const(v, h)
    }

    /// The value at `frame`.
    pub fn at(&self, frame: i64) -> Value {
        match self {
            Param::Const(v, _) => v.clone(),
            Param::Keyed(keys) => keyframe_value(keys, frame),
        }
    }

    /// True for keyframed values.
    pub fn is_keyed(&self) -> bool {
        matches!(self, Param::Keyed(_))
    }
}

fn keyframe_value(keys: &[(i64, Value)], frame: i64) -> Value {
    let Some(first) = keys.first() else {
        return Value::Bool(false);
    };
    if frame <= first.0 {
        return first.1.clone();
    }
    for w in keys.windows(2) {
        let ((f0, v0), (f1, v1)) = (&w[0], &w[1]);
        if frame < *f1 {
            let t = (frame as f64 - *f0 as f64) / (*f1 as f64 - *f0 as f64);
            return match (v0, v1) {
                (Value::Float(a), Value::Float(b)) => Value::Float(a + (b - a) * t),
                (Value::Vec3(a), Value::Vec3(b)) => Value::Vec3(a.lerp(*b, t)),
                _ => v0.clone(),
            };
        }
    }
    keys[keys.len() - 1].1.clone()
}

/// Where an input's value comes from.
#[derive(Clone, Debug)]
pub enum InputSource {
    /// An output of an earlier node in the plan.
    Node {
        /// Plan index of the producer.
        node: usize,
        /// Output index.
        port: usize,
        /// Implicit conversion, if any.
        conv: Option<Conversion>,
    },
    /// A literal (from the document, or the port default).
    Value(Param),
    /// A feedback connection (index into [`Plan::feedback`]).
    Feedback(usize),
}

/// The first frame's value of a feedback connection.
#[derive(Clone, Debug)]
pub enum Initial {
    /// An output evaluated on the first frame.
    Node {
        /// Plan index of the producer.
        node: usize,
        /// Output index.
        port: usize,
        /// Implicit conversion, if any.
        conv: Option<Conversion>,
    },
    /// A literal.
    Value(Value),
}

/// A feedback connection in the plan.
#[derive(Clone, Debug)]
pub struct PlanFeedback {
    /// Producer (node, output) at frame f.
    pub from: (usize, usize),
    /// Conversion from the producer's type to the input's.
    pub conv: Option<Conversion>,
    /// Consumer (node, input) at frame f+1.
    pub to: (usize, usize),
    /// Value on the first frame of a run.
    pub initial: Initial,
}

/// A named result of a run.
#[derive(Clone, Debug)]
pub struct Terminal {
    /// Name from the document.
    pub name: String,
    /// Plan index of the node.
    pub node: usize,
    /// Output index (`None` for a node without outputs).
    pub port: Option<usize>,
}

/// One node of the plan.
#[derive(Clone)]
pub struct PlanNode {
    /// Flat id (`outer/inner` inside compounds).
    pub id: String,
    /// The operator.
    pub op: Arc<dyn NodeType>,
    /// One source per declared input.
    pub inputs: Vec<InputSource>,
    /// One value per declared parameter.
    pub params: Vec<Param>,
    /// Not downstream of frame/time, feedback, keyframes or side effects: its output is the
    /// same every frame, so it is computed once and kept.
    pub is_static: bool,
    /// Longest path from a source (nodes of equal depth are independent).
    pub depth: usize,
    /// File the node was declared in.
    pub file: Option<PathBuf>,
    /// Line/column of its declaration.
    pub pos: Option<(usize, usize)>,
}

impl std::fmt::Debug for PlanNode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PlanNode")
            .field("id", &self.id)
            .field("type", &self.spec().name)
            .field("inputs", &self.inputs)
            .field("params", &self.params)
            .field("is_static", &self.is_static)
            .field("depth", &self.depth)
            .finish()
    }
}

impl PlanNode {
    /// The node type's declaration.
    pub fn spec(&self) -> &NodeSpec {
        self.op.spec()
    }
}

/// The compiled graph: nodes in topological order, feedback, terminals.
#[derive(Clone, Debug)]
pub struct Plan {
    /// Nodes in topological order; sources refer to lower indices only.
    pub nodes: Vec<PlanNode>,
    /// Feedback connections.
    pub feedback: Vec<PlanFeedback>,
    /// Terminals in name order.
    pub terminals: Vec<Terminal>,
    /// Frames per second.
    pub fps: f64,
    /// Document seed.
    pub seed: u64,
    /// Default frame range.
    pub frames: Option<[i64; 2]>,
    /// Stable hash of the flat graph (types, parameters, connections).
    pub hash: u64,
}

impl Plan {
    /// Index of a terminal by name.
    pub fn terminal(&self, name: &str) -> Option<usize> {
        self.terminals.iter().position(|t| t.name == name)
    }

    /// The nodes the given terminals need on the first frame of a run (`first`) or on later
    /// frames: upstream of the terminals through connections, feedback producers of needed
    /// nodes, and (first frame only) the producers of feedback initial values.
    pub fn needed(&self, terminals: &[usize], first: bool) -> Vec<bool> {
        let mut need = vec![false; self.nodes.len()];
        let mut stack: Vec<usize> = terminals
            .iter()
            .filter_map(|&t| self.terminals.get(t).map(|t| t.node))
            .collect();
        while let Some(n) = stack.pop() {
            if std::mem::replace(&mut need[n], true) {
                continue;
            }
            for src in &self.nodes[n].inputs {
                match src {
                    InputSource::Node { node, .. } => stack.push(*node),
                    InputSource::Feedback(f) => {
                        let fb = &self.feedback[*f];
                        stack.push(fb.from.0);
                        if let (true, Initial::Node { node, .. }) = (first, &fb.initial) {
                            stack.push(*node);
                        }
                    }
                    InputSource::Value(_) => {}
                }
            }
        }
        need
    }

    /// Side-effect nodes (writers) that no terminal needs: they never run.
    pub fn idle_side_effects(&self) -> Vec<usize> {
        let all: Vec<usize> = (0..self.terminals.len()).collect();
        let need = self.needed(&all, true);
        (0..self.nodes.len())
            .filter(|&i| self.nodes[i].spec().side_effect && !need[i])
            .collect()
    }

    /// A text description of the plan (for `graphrun check`).
    pub fn describe(&self) -> String {
        let mut s = String::new();
        for i in self.idle_side_effects() {
            let n = &self.nodes[i];
            let _ = writeln!(
                s,
                "warning: node \"{}\" ({}) has a side effect but no terminal needs it, so it never runs",
                n.id,
                n.spec().name
            );
        }
        let _ = writeln!(
            s,
            "plan {:016x}: {} nodes, {} feedback connections, {} terminals",
            self.hash,
            self.nodes.len(),
            self.feedback.len(),
            self.terminals.len()
        );
        let _ = writeln!(s, "order (depth, id, type, static/per-frame):");
        for (i, n) in self.nodes.iter().enumerate() {
            let _ = writeln!(
                s,
                "  {i:>4}  d{:<3} {:<28} {:<20} {}",
                n.depth,
                n.id,
                n.spec().name,
                if n.is_static { "static" } else { "per-frame" }
            );
        }
        for f in &self.feedback {
            let _ = writeln!(
                s,
                "feedback: {}.{} -> {}.{} (next frame)",
                self.nodes[f.from.0].id,
                self.nodes[f.from.0].spec().outputs[f.from.1].name,
                self.nodes[f.to.0].id,
                self.nodes[f.to.0].spec().inputs[f.to.1].name
            );
        }
        for (ti, t) in self.terminals.iter().enumerate() {
            let need = self.needed(&[ti], true);
            let ids: Vec<&str> = (0..self.nodes.len())
                .filter(|&i| need[i])
                .map(|i| self.nodes[i].id.as_str())
                .collect();
            let _ = writeln!(
                s,
                "terminal {}: needs {} nodes: {}",
                t.name,
                ids.len(),
                ids.join(", ")
            );
        }
        s
    }

    /// Graphviz text of the flat graph (feedback dashed).
    pub fn to_dot(&self) -> String {
        let q = |s: &str| serde_json::to_string(s).unwrap_or_default();
        let mut s = String::from("digraph floe {\n  rankdir=LR;\n  node [shape=record];\n");
        for (i, n) in self.nodes.iter().enumerate() {
            let label = format!("{}\\n{}", n.id, n.spec().name);
            let style = if n.spec().side_effect {
                ", style=bold"
            } else {
                ""
            };
            let _ = writeln!(s, "  n{i} [label={}{style}];", q(&label));
        }
        for (i, n) in self.nodes.iter().enumerate() {
            for (p, src) in n.inputs.iter().enumerate() {
                if let InputSource::Node { node, port, .. } = src {
                    let _ = writeln!(
                        s,
                        "  n{node} -> n{i} [label={}];",
                        q(&format!(
                            "{}→{}",
                            self.nodes[*node].spec().outputs[*port].name,
                            n.spec().inputs[p].name
                        ))
                    );
                }
            }
        }
        for f in &self.feedback {
            let _ = writeln!(
                s,
                "  n{} -> n{} [style=dashed, label=\"next frame\"];",
                f.from.0, f.to.0
            );
            if let Initial::Node { node, .. } = f.initial {
                let _ = writeln!(
                    s,
                    "  n{node} -> n{} [style=dotted, label=\"initial\"];",
                    f.to.0
                );
            }
        }
        for (i, t) in self.terminals.iter().enumerate() {
            let _ = writeln!(s, "  t{i} [shape=doubleoctagon, label={}];", q(&t.name));
            let _ = writeln!(s, "  n{} -> t{i};", t.node);
        }
        s.push_str("}\n");
        s
    }
}

/// Parses and compiles document text.
pub fn compile_str(
    text: &str,
    file: Option<&Path>,
    reg: &Registry,
) -> Result<Plan, Vec<GraphError>> {
    let doc = Document::parse(text).map_err(|e| {
        vec![match file {
            Some(f) => e.file(f),
            None => e,
        }]
    })?;
    compile(&doc, text, file, reg)
}

/// Compiles a parsed document; `text` (the source) is used only to locate errors.
pub fn compile(
    doc: &Document,
    text: &str,
    file: Option<&Path>,
    reg: &Registry,
) -> Result<Plan, Vec<GraphError>> {
    let mut ex = Expander {
        reg,
        nodes: Vec::new(),
        feedback: Vec::new(),
        errors: Vec::new(),
    };
    let top_index = SourceIndex::new(text);
    let top = Ctx {
        index: &top_index,
        file,
    };
    if doc.compound.is_some() {
        ex.errors.push(top.err(
            ErrorKind::BadCompound,
            "this document is a compound; run a graph that uses it".to_string(),
            None,
        ));
    }
    let mut stack = Vec::new();
    let map = ex.expand(doc, &top, "", &mut stack);
    let mut terminals = Vec::new();
    for (name, target) in &doc.terminals {
        let pos = top.index.string(target).or_else(|| top.index.string(name));
        let found = if target.contains('.') {
            ex.resolve_out(target, &map, &top, pos)
                .map(|(n, p, _)| (n, Some(p)))
        } else {
            match map.get(target.as_str()) {
                Some(Resolved::Op(n)) => Some((
                    *n,
                    (!ex.nodes[*n].op.spec().outputs.is_empty()).then_some(0),
                )),
                Some(Resolved::Compound { outs, .. }) => match outs.first() {
                    Some(Some((n, p, _))) => Some((*n, Some(*p))),
                    _ => None,
                },
                Some(Resolved::Unknown) => None,
                None => {
                    ex.errors.push(unknown_node(&top, target, &map, pos));
                    None
                }
            }
        };
        if let Some((node, port)) = found {
            terminals.push((name.clone(), node, port));
        }
    }
    ex.finish(doc, terminals)
}

#[derive(Clone, Copy)]
struct Ctx<'a> {
    index: &'a SourceIndex,
    file: Option<&'a Path>,
}

impl Ctx<'_> {
    fn err(&self, kind: ErrorKind, msg: String, pos: Option<(usize, usize)>) -> GraphError {
        let e = GraphError::new(kind, msg).at(pos);
        match self.file {
            Some(f) => e.file(f),
            None => e,
        }
    }
}

#[derive(Clone, Debug)]
enum Src {
    Conn {
        from: (usize, usize),
        pos: Option<(usize, usize)>,
        file: Option<PathBuf>,
    },
    Feedback(usize),
    Literal {
        json: serde_json::Value,
        pos: Option<(usize, usize)>,
        file: Option<PathBuf>,
        /// A compound's default: applies only if nothing else feeds the input; the outermost
        /// compound's default (pushed last) wins.
        weak: bool,
    },
}

impl Src {
    fn is_weak(&self) -> bool {
        matches!(self, Src::Literal { weak: true, .. })
    }
}

struct FlatNode {
    id: String,
    op: Arc<dyn NodeType>,
    params: BTreeMap<String, serde_json::Value>,
    srcs: Vec<Vec<Src>>,
    file: Option<PathBuf>,
    pos: Option<(usize, usize)>,
}

struct FlatFeedback {
    from: (usize, usize),
    to: (usize, usize),
    initial: Option<FlatInitial>,
    file: Option<PathBuf>,
    pos: Option<(usize, usize)>,
}

enum FlatInitial {
    Node(usize, usize),
    Json(serde_json::Value),
}

enum Resolved {
    Op(usize),
    Compound {
        spec: NodeSpec,
        ins: Vec<Vec<(usize, usize)>>,
        outs: Vec<Option<(usize, usize, PortType)>>,
    },
    Unknown,
}

struct Expander<'r> {
    reg: &'r Registry,
    nodes: Vec<FlatNode>,
    feedback: Vec<FlatFeedback>,
    errors: Vec<GraphError>,
}

fn unknown_node(
    ctx: &Ctx,
    endpoint: &str,
    map: &BTreeMap<String, Resolved>,
    pos: Option<(usize, usize)>,
) -> GraphError {
    let id = split_endpoint(endpoint).map_or(endpoint, |(n, _)| n);
    let hint = nearest(id, map.keys().map(String::as_str))
        .map(|s| format!(" (did you mean \"{s}\"?)"))
        .unwrap_or_default();
    ctx.err(
        ErrorKind::UnknownNode,
        format!("\"{endpoint}\" refers to no node \"{id}\"{hint}"),
        pos,
    )
    .node(id)
}

fn port_names(ports: &[PortSpec]) -> String {
    if ports.is_empty() {
        "none".to_string()
    } else {
        ports
            .iter()
            .map(|p| p.name.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    }
}

impl Expander<'_> {
    fn expand(
        &mut self,
        doc: &Document,
        ctx: &Ctx,
        prefix: &str,
        stack: &mut Vec<String>,
    ) -> BTreeMap<String, Resolved> {
        // Inner inputs that the enclosing compound's exposed inputs feed.
        let fed_from_outside: BTreeSet<String> = doc
            .compound
            .iter()
            .flat_map(|h| h.inputs.iter().flat_map(|i| i.to.iter().cloned()))
            .collect();
        let mut map: BTreeMap<String, Resolved> = BTreeMap::new();
        let mut pending = Vec::new();
        for node in &doc.nodes {
            let pos = ctx.index.field("id", &node.id, 0);
            let flat_id = format!("{prefix}{}", node.id);
            if node.id.is_empty()
                || node.id.contains(['.', '/'])
                || node.id.chars().any(char::is_whitespace)
            {
                self.errors.push(
                    ctx.err(
                        ErrorKind::DuplicateId,
                        format!("id \"{}\" is invalid: ids are non-empty and contain no '.', '/' or spaces", node.id),
                        pos,
                    )
                    .node(&flat_id),
                );
                continue;
            }
            if map.contains_key(&node.id) {
                let second = ctx.index.field("id", &node.id, 1).or(pos);
                self.errors.push(
                    ctx.err(
                        ErrorKind::DuplicateId,
                        format!("id \"{}\" is used by more than one node", node.id),
                        second,
                    )
                    .node(&flat_id),
                );
                continue;
            }
            let resolved = match self.reg.get(&node.ty) {
                None => {
                    let hint = match self.reg.broken(&node.ty) {
                        Some(cause) => format!(": it failed to load: {cause}"),
                        None => self
                            .reg
                            .suggest(&node.ty)
                            .map(|s| format!(" (did you mean \"{s}\"?)"))
                            .unwrap_or_default(),
                    };
                    self.errors.push(
                        ctx.err(
                            ErrorKind::UnknownNodeType,
                            format!("unknown node type \"{}\"{hint}", node.ty),
                            pos,
                        )
                        .node(&flat_id),
                    );
                    Resolved::Unknown
                }
                Some(Entry::Op(op)) => {
                    let idx = self.nodes.len();
                    let spec = op.spec();
                    let mut srcs = vec![Vec::new(); spec.inputs.len()];
                    let mut params = BTreeMap::new();
                    for (k, v) in &node.params {
                        if let Some(i) = spec.input_index(k) {
                            srcs[i].push(Src::Literal {
                                json: v.clone(),
                                pos,
                                file: ctx.file.map(Path::to_path_buf),
                                weak: false,
                            });
                        } else if spec.param_index(k).is_some() {
                            params.insert(k.clone(), v.clone());
                        } else {
                            let names = spec
                                .params
                                .iter()
                                .chain(&spec.inputs)
                                .map(|p| p.name.as_str());
                            let hint = nearest(k, names)
                                .map(|s| format!(" (did you mean \"{s}\"?)"))
                                .unwrap_or_default();
                            self.errors.push(
                                ctx.err(
                                    ErrorKind::UnknownParameter,
                                    format!(
                                        "{} has no parameter or input \"{k}\"{hint}",
                                        spec.name
                                    ),
                                    pos,
                                )
                                .node(&flat_id)
                                .port(k),
                            );
                        }
                    }
                    self.nodes.push(FlatNode {
                        id: flat_id.clone(),
                        op: op.clone(),
                        params,
                        srcs,
                        file: ctx.file.map(Path::to_path_buf),
                        pos,
                    });
                    Resolved::Op(idx)
                }
                Some(Entry::Compound(c)) => {
                    if stack.contains(&c.spec.name) || stack.len() >= 32 {
                        let chain = stack.join(" → ");
                        self.errors.push(
                            ctx.err(
                                ErrorKind::BadCompound,
                                format!(
                                    "compound \"{}\" contains itself ({chain} → {})",
                                    c.spec.name, c.spec.name
                                ),
                                pos,
                            )
                            .node(&flat_id),
                        );
                        Resolved::Unknown
                    } else {
                        stack.push(c.spec.name.clone());
                        let inner_index = SourceIndex::new(&c.text);
                        let inner_ctx = Ctx {
                            index: &inner_index,
                            file: Some(&c.file),
                        };
                        let inner = self.expand(&c.doc, &inner_ctx, &format!("{flat_id}/"), stack);
                        stack.pop();
                        let header = c.doc.compound.as_ref();
                        let mut ins = Vec::new();
                        for (i, p) in c.spec.inputs.iter().enumerate() {
                            let mut targets = Vec::new();
                            let tos = header
                                .and_then(|h| h.inputs.get(i))
                                .map(|x| x.to.clone())
                                .unwrap_or_default();
                            for to in tos {
                                let tpos = inner_ctx.index.string(&to);
                                if let Some((list, ty)) =
                                    self.resolve_in(&to, &inner, &inner_ctx, tpos)
                                {
                                    if p.ty.converts_to(ty) {
                                        targets.extend(list);
                                    } else {
                                        self.errors.push(inner_ctx.err(
                                            ErrorKind::TypeMismatch,
                                            format!("compound input \"{}\" ({}) cannot feed {to} ({ty})", p.name, p.ty),
                                            tpos,
                                        ));
                                    }
                                }
                            }
                            ins.push(targets);
                        }
                        let mut outs = Vec::new();
                        for (i, p) in c.spec.outputs.iter().enumerate() {
                            let from = header
                                .and_then(|h| h.outputs.get(i))
                                .map(|x| x.from.clone())
                                .unwrap_or_default();
                            let fpos = inner_ctx.index.string(&from);
                            let r = self.resolve_out(&from, &inner, &inner_ctx, fpos);
                            outs.push(match r {
                                Some((n, port, ty)) if ty.converts_to(p.ty) => Some((n, port, ty)),
                                Some((_, _, ty)) => {
                                    self.errors.push(inner_ctx.err(
                                        ErrorKind::TypeMismatch,
                                        format!(
                                            "{from} ({ty}) cannot be compound output \"{}\" ({})",
                                            p.name, p.ty
                                        ),
                                        fpos,
                                    ));
                                    None
                                }
                                None => None,
                            });
                        }
                        pending.push((node.id.clone(), flat_id.clone(), node.params.clone(), pos));
                        Resolved::Compound {
                            spec: c.spec.clone(),
                            ins,
                            outs,
                        }
                    }
                }
            };
            map.insert(node.id.clone(), resolved);
        }

        let mut connected: BTreeSet<(String, String)> = BTreeSet::new();
        // Occurrences of each "from" value so far: the n-th connection from an output is
        // located at the n-th `"from": ...` in the text.
        let mut seen_from: BTreeMap<String, usize> = BTreeMap::new();
        for c in &doc.connections {
            let pos = ctx
                .index
                .field("from", &c.from, nth_from(&mut seen_from, &c.from))
                .or_else(|| ctx.index.string(&c.to));
            let from = self.resolve_out(&c.from, &map, ctx, pos);
            let to = self.resolve_in(&c.to, &map, ctx, pos);
            let (Some((fn_, fp, fty)), Some((targets, tty))) = (from, to) else {
                continue;
            };
            if !fty.converts_to(tty) {
                self.errors.push(
                    ctx.err(
                        ErrorKind::TypeMismatch,
                        format!("cannot connect {} ({fty}) to {} ({tty})", c.from, c.to),
                        pos,
                    )
                    .node(&format!(
                        "{prefix}{}",
                        split_endpoint(&c.to).map_or("", |x| x.0)
                    ))
                    .port(split_endpoint(&c.to).map_or("", |x| x.1)),
                );
                continue;
            }
            if let Some((n, p)) = split_endpoint(&c.to) {
                connected.insert((n.to_string(), p.to_string()));
            }
            for (n, p) in targets {
                self.nodes[n].srcs[p].push(Src::Conn {
                    from: (fn_, fp),
                    pos,
                    file: ctx.file.map(Path::to_path_buf),
                });
            }
        }

        for f in &doc.feedback {
            let pos = ctx
                .index
                .field("from", &f.from, nth_from(&mut seen_from, &f.from))
                .or_else(|| ctx.index.string(&f.to));
            let from = self.resolve_out(&f.from, &map, ctx, pos);
            let to = self.resolve_in(&f.to, &map, ctx, pos);
            let initial = match (&f.initial, &f.initial_value) {
                (Some(_), Some(_)) => {
                    self.errors.push(ctx.err(
                        ErrorKind::InputConflict,
                        format!(
                            "feedback into {} has both \"initial\" and \"initial_value\"",
                            f.to
                        ),
                        pos,
                    ));
                    continue;
                }
                (Some(i), None) => match self.resolve_out(i, &map, ctx, pos) {
                    Some((n, p, ity)) => Some((FlatInitial::Node(n, p), Some(ity))),
                    None => continue,
                },
                (None, Some(j)) => Some((FlatInitial::Json(j.clone()), None)),
                (None, None) => None,
            };
            let (Some((fn_, fp, fty)), Some((targets, tty))) = (from, to) else {
                continue;
            };
            let mut ok = true;
            for (what, ty) in [
                ("feedback", Some(fty)),
                ("initial value", initial.as_ref().and_then(|x| x.1)),
            ] {
                if let Some(ty) = ty {
                    if !ty.converts_to(tty) {
                        ok = false;
                        self.errors.push(ctx.err(
                            ErrorKind::TypeMismatch,
                            format!("{what} into {} ({tty}) has type {ty}", f.to),
                            pos,
                        ));
                    }
                }
            }
            if !ok {
                continue;
            }
            if let Some((n, p)) = split_endpoint(&f.to) {
                connected.insert((n.to_string(), p.to_string()));
            }
            for (n, p) in targets {
                let fi = self.feedback.len();
                self.feedback.push(FlatFeedback {
                    from: (fn_, fp),
                    to: (n, p),
                    initial: initial.as_ref().map(|(i, _)| match i {
                        FlatInitial::Node(a, b) => FlatInitial::Node(*a, *b),
                        FlatInitial::Json(j) => FlatInitial::Json(j.clone()),
                    }),
                    file: ctx.file.map(Path::to_path_buf),
                    pos,
                });
                self.nodes[n].srcs[p].push(Src::Feedback(fi));
            }
        }

        // Values for the exposed inputs of compound instances: set, connected, default.
        for (local, flat_id, params, pos) in pending {
            let Some(Resolved::Compound { spec, ins, .. }) = map.get(&local) else {
                continue;
            };
            for k in params.keys() {
                if spec.input_index(k).is_none() {
                    let hint = nearest(k, spec.inputs.iter().map(|p| p.name.as_str()))
                        .map(|s| format!(" (did you mean \"{s}\"?)"))
                        .unwrap_or_default();
                    self.errors.push(
                        ctx.err(
                            ErrorKind::UnknownParameter,
                            format!("compound {} has no input \"{k}\"{hint}", spec.name),
                            pos,
                        )
                        .node(&flat_id)
                        .port(k),
                    );
                }
            }
            for (i, p) in spec.inputs.iter().enumerate() {
                let is_connected = connected.contains(&(local.clone(), p.name.clone()));
                let fed = fed_from_outside.contains(&format!("{local}.{}", p.name));
                let (json, weak) = match (params.get(&p.name), is_connected) {
                    (Some(_), true) => {
                        self.errors.push(
                            ctx.err(
                                ErrorKind::InputConflict,
                                "input is both connected and set".to_string(),
                                pos,
                            )
                            .node(&flat_id)
                            .port(&p.name),
                        );
                        continue;
                    }
                    (Some(j), false) => {
                        if let Err(e) = check_literal(j, p) {
                            self.errors
                                .push(ctx.err(e.0, e.1, pos).node(&flat_id).port(&p.name));
                            continue;
                        }
                        (j.clone(), false)
                    }
                    (None, true) => continue,
                    (None, false) => match &p.default {
                        Some(d) => (d.to_plain_json(), true),
                        None if p.required && !fed => {
                            self.errors.push(
                                ctx.err(
                                    ErrorKind::MissingInput,
                                    format!(
                                        "required input \"{}\" ({}) is not connected or set",
                                        p.name, p.ty
                                    ),
                                    pos,
                                )
                                .node(&flat_id)
                                .port(&p.name),
                            );
                            continue;
                        }
                        None => continue,
                    },
                };
                for &(n, port) in &ins[i] {
                    self.nodes[n].srcs[port].push(Src::Literal {
                        json: json.clone(),
                        pos,
                        file: ctx.file.map(Path::to_path_buf),
                        weak,
                    });
                }
            }
        }
        map
    }

    /// Splits `endpoint` and finds its node; reports a malformed endpoint or an unknown node.
    /// `None` also for a node already reported as unknown.
    fn endpoint<'m, 'e>(
        &mut self,
        endpoint: &'e str,
        map: &'m BTreeMap<String, Resolved>,
        ctx: &Ctx,
        pos: Option<(usize, usize)>,
    ) -> Option<(&'e str, &'e str, &'m Resolved)> {
        let Some((id, port)) = split_endpoint(endpoint) else {
            self.errors.push(ctx.err(
                ErrorKind::BadEndpoint,
                format!("\"{endpoint}\" is not of the form \"node.port\""),
                pos,
            ));
            return None;
        };
        match map.get(id) {
            None => {
                self.errors.push(unknown_node(ctx, endpoint, map, pos));
                None
            }
            Some(Resolved::Unknown) => None,
            Some(r) => Some((id, port, r)),
        }
    }

    /// Reports that node `id` (of type `spec`) has no `kind` port named `port`.
    #[allow(clippy::too_many_arguments)]
    fn no_port(
        &mut self,
        ctx: &Ctx,
        pos: Option<(usize, usize)>,
        id: &str,
        spec: &NodeSpec,
        kind: &str,
        port: &str,
        hint: &str,
        ports: &[PortSpec],
    ) {
        let e = ctx
            .err(
                ErrorKind::UnknownPort,
                format!(
                    "{} has no {kind} \"{port}\"{hint} ({kind}s: {})",
                    spec.name,
                    port_names(ports)
                ),
                pos,
            )
            .node(id)
            .port(port);
        self.errors.push(e);
    }

    fn resolve_out(
        &mut self,
        endpoint: &str,
        map: &BTreeMap<String, Resolved>,
        ctx: &Ctx,
        pos: Option<(usize, usize)>,
    ) -> Option<(usize, usize, PortType)> {
        let (id, port, r) = self.endpoint(endpoint, map, ctx, pos)?;
        match r {
            Resolved::Op(n) => {
                let op = self.nodes[*n].op.clone();
                let spec = op.spec();
                match spec.output_index(port) {
                    Some(p) => Some((*n, p, spec.outputs[p].ty)),
                    None => {
                        let flat = self.nodes[*n].id.clone();
                        self.no_port(ctx, pos, &flat, spec, "output", port, "", &spec.outputs);
                        None
                    }
                }
            }
            Resolved::Compound { spec, outs, .. } => match spec.output_index(port) {
                Some(p) => outs[p],
                None => {
                    self.no_port(ctx, pos, id, spec, "output", port, "", &spec.outputs);
                    None
                }
            },
            Resolved::Unknown => None,
        }
    }

    fn resolve_in(
        &mut self,
        endpoint: &str,
        map: &BTreeMap<String, Resolved>,
        ctx: &Ctx,
        pos: Option<(usize, usize)>,
    ) -> Option<(Vec<(usize, usize)>, PortType)> {
        let (id, port, r) = self.endpoint(endpoint, map, ctx, pos)?;
        match r {
            Resolved::Op(n) => {
                let op = self.nodes[*n].op.clone();
                let spec = op.spec();
                match spec.input_index(port) {
                    Some(p) => Some((vec![(*n, p)], spec.inputs[p].ty)),
                    None => {
                        let hint = if spec.param_index(port).is_some() {
                            " (it is a parameter: set it in \"params\")"
                        } else {
                            ""
                        };
                        let flat = self.nodes[*n].id.clone();
                        self.no_port(ctx, pos, &flat, spec, "input", port, hint, &spec.inputs);
                        None
                    }
                }
            }
            Resolved::Compound { spec, ins, .. } => match spec.input_index(port) {
                Some(p) => Some((ins[p].clone(), spec.inputs[p].ty)),
                None => {
                    self.no_port(ctx, pos, id, spec, "input", port, "", &spec.inputs);
                    None
                }
            },
            Resolved::Unknown => None,
        }
    }

    fn finish(
        mut self,
        doc: &Document,
        terminals: Vec<(String, usize, Option<usize>)>,
    ) -> Result<Plan, Vec<GraphError>> {
        let n = self.nodes.len();
        let mut params_out: Vec<Vec<Param>> = Vec::with_capacity(n);
        let mut inputs_out: Vec<Vec<InputSource>> = Vec::with_capacity(n);
        for node in &self.nodes {
            let spec = node.op.spec();
            let at = |e: GraphError| match &node.file {
                Some(f) => e.file(f).at(node.pos),
                None => e.at(node.pos),
            };
            let mut ps = Vec::new();
            for p in &spec.params {
                let r = match node.params.get(&p.name) {
                    Some(j) => parse_param(j, p),
                    None => match &p.default {
                        Some(d) => Ok(Param::constant(d.clone())),
                        None => Err((
                            ErrorKind::MissingInput,
                            format!("parameter \"{}\" ({}) is not set", p.name, p.ty),
                        )),
                    },
                };
                match r {
                    Ok(v) => ps.push(v),
                    Err((k, m)) => {
                        self.errors
                            .push(at(GraphError::new(k, m)).node(&node.id).port(&p.name));
                        ps.push(Param::constant(Value::Bool(false)));
                    }
                }
            }
            params_out.push(ps);
            let mut ins = Vec::new();
            for (i, p) in spec.inputs.iter().enumerate() {
                let strong: Vec<&Src> = node.srcs[i].iter().filter(|s| !s.is_weak()).collect();
                let srcs: Vec<&Src> = if strong.is_empty() {
                    node.srcs[i].last().into_iter().collect()
                } else {
                    strong
                };
                let src = match srcs.as_slice() {
                    [] => match (&p.default, p.ty) {
                        (Some(d), _) if !p.required => {
                            InputSource::Value(Param::constant(d.clone()))
                        }
                        // An optional engine input (a collider, an effect) left unconnected.
                        (None, PortType::Engine(kind)) if !p.required => InputSource::Value(
                            Param::constant(Value::Engine(EngineValue::absent(kind))),
                        ),
                        _ => {
                            self.errors.push(
                                at(GraphError::new(
                                    ErrorKind::MissingInput,
                                    format!(
                                        "required input \"{}\" ({}) is not connected or set",
                                        p.name, p.ty
                                    ),
                                ))
                                .node(&node.id)
                                .port(&p.name),
                            );
                            InputSource::Value(Param::constant(Value::Bool(false)))
                        }
                    },
                    [Src::Conn { from, .. }] => {
                        let fty = self.nodes[from.0].op.spec().outputs[from.1].ty;
                        InputSource::Node {
                            node: from.0,
                            port: from.1,
                            conv: fty.conversion_to(p.ty),
                        }
                    }
                    [Src::Feedback(f)] => InputSource::Feedback(*f),
                    [Src::Literal {
                        json, pos, file, ..
                    }] => match parse_param(json, p) {
                        Ok(v) => InputSource::Value(v),
                        Err((k, m)) => {
                            let mut e = GraphError::new(k, m).node(&node.id).port(&p.name).at(*pos);
                            if let Some(f) = file {
                                e = e.file(f);
                            }
                            self.errors.push(e);
                            InputSource::Value(Param::constant(Value::Bool(false)))
                        }
                    },
                    many => {
                        let what: Vec<String> = many
                            .iter()
                            .map(|s| match s {
                                Src::Conn { from, .. } => format!(
                                    "connection from {}.{}",
                                    self.nodes[from.0].id,
                                    self.nodes[from.0].op.spec().outputs[from.1].name
                                ),
                                Src::Feedback(f) => {
                                    let fb = &self.feedback[*f];
                                    format!("feedback from {}", self.nodes[fb.from.0].id)
                                }
                                Src::Literal { .. } => "a literal value".to_string(),
                            })
                            .collect();
                        let (file, pos) = match &many[1] {
                            Src::Conn { pos, file, .. } | Src::Literal { pos, file, .. } => {
                                (file.clone(), *pos)
                            }
                            Src::Feedback(f) => {
                                (self.feedback[*f].file.clone(), self.feedback[*f].pos)
                            }
                        };
                        let mut e = GraphError::new(
                            ErrorKind::InputConflict,
                            format!("input has {} sources: {}", many.len(), what.join(", ")),
                        )
                        .node(&node.id)
                        .port(&p.name)
                        .at(pos);
                        if let Some(f) = file {
                            e = e.file(f);
                        }
                        self.errors.push(e);
                        InputSource::Value(Param::constant(Value::Bool(false)))
                    }
                };
                ins.push(src);
            }
            inputs_out.push(ins);
        }

        // Feedback initial values.
        let mut fb_out = Vec::new();
        for f in &self.feedback {
            let tspec = &self.nodes[f.to.0].op.spec().inputs[f.to.1];
            let fty = self.nodes[f.from.0].op.spec().outputs[f.from.1].ty;
            let initial = match &f.initial {
                Some(FlatInitial::Node(n, p)) => {
                    let ity = self.nodes[*n].op.spec().outputs[*p].ty;
                    Initial::Node {
                        node: *n,
                        port: *p,
                        conv: ity.conversion_to(tspec.ty),
                    }
                }
                Some(FlatInitial::Json(j)) => match Value::from_json(j, tspec.ty) {
                    Ok(v) => Initial::Value(v),
                    Err(m) => {
                        let mut e =
                            GraphError::new(ErrorKind::BadParameter, format!("initial_value: {m}"))
                                .node(&self.nodes[f.to.0].id)
                                .port(&tspec.name)
                                .at(f.pos);
                        if let Some(file) = &f.file {
                            e = e.file(file);
                        }
                        self.errors.push(e);
                        Initial::Value(Value::Bool(false))
                    }
                },
                None => match &tspec.default {
                    Some(d) => Initial::Value(d.clone()),
                    None => {
                        let mut e = GraphError::new(
                            ErrorKind::MissingInput,
                            "feedback input has no default: give the feedback \"initial\" or \"initial_value\"",
                        )
                        .node(&self.nodes[f.to.0].id)
                        .port(&tspec.name)
                        .at(f.pos);
                        if let Some(file) = &f.file {
                            e = e.file(file);
                        }
                        self.errors.push(e);
                        Initial::Value(Value::Bool(false))
                    }
                },
            };
            fb_out.push(PlanFeedback {
                from: f.from,
                conv: fty.conversion_to(tspec.ty),
                to: f.to,
                initial,
            });
        }

        // Dependency graph: connections and first-frame initial values; feedback excluded.
        let mut g: DiGraph<usize, ()> = DiGraph::with_capacity(n, n);
        let idx: Vec<NodeIndex> = (0..n).map(|i| g.add_node(i)).collect();
        for (i, ins) in inputs_out.iter().enumerate() {
            for src in ins {
                match src {
                    InputSource::Node { node, .. } => {
                        g.add_edge(idx[*node], idx[i], ());
                    }
                    InputSource::Feedback(f) => {
                        if let Initial::Node { node, .. } = fb_out[*f].initial {
                            g.add_edge(idx[node], idx[i], ());
                        }
                    }
                    InputSource::Value(_) => {}
                }
            }
        }
        for scc in petgraph::algo::tarjan_scc(&g) {
            let cyclic = scc.len() > 1 || g.contains_edge(scc[0], scc[0]);
            if cyclic {
                let mut members: Vec<usize> = scc.iter().map(|x| g[*x]).collect();
                members.sort_unstable();
                let ids: Vec<&str> = members.iter().map(|&m| self.nodes[m].id.as_str()).collect();
                let first = &self.nodes[members[0]];
                let mut e = GraphError::new(
                    ErrorKind::Cycle,
                    format!(
                        "the connections form a cycle through {} (use a feedback connection to carry a value to the next frame)",
                        ids.join(", ")
                    ),
                )
                .node(&first.id)
                .at(first.pos);
                if let Some(f) = &first.file {
                    e = e.file(f);
                }
                self.errors.push(e);
            }
        }
        if !self.errors.is_empty() {
            return Err(self.errors);
        }
        let order: Vec<usize> = match petgraph::algo::toposort(&g, None) {
            Ok(o) => o.into_iter().map(|x| g[x]).collect(),
            Err(c) => {
                return Err(vec![GraphError::new(
                    ErrorKind::Cycle,
                    "the connections form a cycle",
                )
                .node(&self.nodes[g[c.node_id()]].id)])
            }
        };
        let mut rank = vec![0usize; n];
        for (r, &i) in order.iter().enumerate() {
            rank[i] = r;
        }
        let remap_src = |s: &InputSource| match s {
            InputSource::Node { node, port, conv } => InputSource::Node {
                node: rank[*node],
                port: *port,
                conv: *conv,
            },
            other => other.clone(),
        };
        let mut flat: Vec<Option<FlatNode>> = self.nodes.into_iter().map(Some).collect();
        let mut nodes: Vec<PlanNode> = Vec::with_capacity(n);
        for &i in &order {
            let Some(f) = flat[i].take() else { continue };
            nodes.push(PlanNode {
                id: f.id,
                op: f.op,
                inputs: inputs_out[i].iter().map(remap_src).collect(),
                params: std::mem::take(&mut params_out[i]),
                is_static: true,
                depth: 0,
                file: f.file,
                pos: f.pos,
            });
        }
        let feedback: Vec<PlanFeedback> = fb_out
            .into_iter()
            .map(|mut f| {
                f.from.0 = rank[f.from.0];
                f.to.0 = rank[f.to.0];
                if let Initial::Node { node, .. } = &mut f.initial {
                    *node = rank[*node];
                }
                f
            })
            .collect();
        // Static analysis and depth, in topological order.
        for i in 0..nodes.len() {
            let spec = nodes[i].op.spec();
            let mut dynamic = spec.time_dependent
                || spec.side_effect
                || nodes[i].params.iter().any(Param::is_keyed);
            let mut depth = 0;
            for src in &nodes[i].inputs {
                match src {
                    InputSource::Node { node, .. } => {
                        dynamic |= !nodes[*node].is_static;
                        depth = depth.max(nodes[*node].depth + 1);
                    }
                    InputSource::Feedback(f) => {
                        dynamic = true;
                        if let Initial::Node { node, .. } = feedback[*f].initial {
                            depth = depth.max(nodes[node].depth + 1);
                        }
                    }
                    InputSource::Value(p) => dynamic |= p.is_keyed(),
                }
            }
            nodes[i].is_static = !dynamic;
            nodes[i].depth = depth;
        }
        let terminals = terminals
            .into_iter()
            .map(|(name, node, port)| Terminal {
                name,
                node: rank[node],
                port,
            })
            .collect();
        let mut plan = Plan {
            nodes,
            feedback,
            terminals,
            fps: doc.fps(),
            seed: doc.seed,
            frames: doc.frames,
            hash: 0,
        };
        plan.hash = plan_hash(&plan);
        Ok(plan)
    }
}

fn nth_from(seen: &mut BTreeMap<String, usize>, from: &str) -> usize {
    let n = seen.entry(from.to_string()).or_insert(0);
    *n += 1;
    *n - 1
}

fn check_literal(json: &serde_json::Value, p: &PortSpec) -> Result<(), (ErrorKind, String)> {
    parse_param(json, p).map(|_| ())
}

/// Parses a literal or `{"keyframes": [[frame, value], ...]}` for port `p`.
fn parse_param(json: &serde_json::Value, p: &PortSpec) -> Result<Param, (ErrorKind, String)> {
    let one = |j: &serde_json::Value| -> Result<Value, (ErrorKind, String)> {
        let v = Value::from_json(j, p.ty)
            .map_err(|m| (ErrorKind::BadParameter, format!("\"{}\": {m}", p.name)))?;
        p.check_range(&v)
            .map_err(|m| (ErrorKind::OutOfRange, format!("\"{}\" = {m}", p.name)))?;
        Ok(v)
    };
    let Some(obj) = json.as_object() else {
        return one(json).map(Param::constant);
    };
    let bad = |m: &str| (ErrorKind::BadParameter, format!("\"{}\": {m}", p.name));
    let keys = match (obj.len(), obj.get("keyframes")) {
        (1, Some(serde_json::Value::Array(k))) if !k.is_empty() => k,
        _ => return Err(bad(
            "an object value must be {\"keyframes\": [[frame, value], ...]} with at least one key",
        )),
    };
    let mut out: Vec<(i64, Value)> = Vec::with_capacity(keys.len());
    for k in keys {
        let pair = k
            .as_array()
            .filter(|a| a.len() == 2)
            .ok_or_else(|| bad("each keyframe is [frame, value]"))?;
        let f = pair[0]
            .as_i64()
            .ok_or_else(|| bad("a keyframe's frame must be an integer"))?;
        if out.last().is_some_and(|(lf, _)| *lf >= f) {
            return Err(bad("keyframe frames must increase"));
        }
        out.push((f, one(&pair[1])?));
    }
    Ok(Param::Keyed(out))
}

fn plan_hash(plan: &Plan) -> u64 {
    let mut h = StableHasher::new();
    h.f64(plan.fps).u64(plan.seed);
    let param = |h: &mut StableHasher, p: &Param| match p {
        Param::Const(_, ph) => {
            h.u64(*ph);
        }
        Param::Keyed(keys) => {
            for (f, v) in keys {
                h.u64(*f as u64).u64(v.content_hash());
            }
        }
    };
    for n in &plan.nodes {
        h.str(&n.id).str(&n.spec().name);
        for p in &n.params {
            param(&mut h, p);
        }
        for s in &n.inputs {
            match s {
                InputSource::Node { node, port, .. } => {
                    h.u64(1).u64(*node as u64).u64(*port as u64)
                }
                InputSource::Feedback(f) => h.u64(2).u64(*f as u64),
                InputSource::Value(p) => {
                    h.u64(3);
                    param(&mut h, p);
                    &mut h
                }
            };
        }
    }
    for f in &plan.feedback {
        h.u64(f.from.0 as u64)
            .u64(f.from.1 as u64)
            .u64(f.to.0 as u64)
            .u64(f.to.1 as u64);
        match &f.initial {
            Initial::Node { node, port, .. } => h.u64(*node as u64).u64(*port as u64),
            Initial::Value(v) => h.u64(v.content_hash()),
        };
    }
    for t in &plan.terminals {
        h.str(&t.name)
            .u64(t.node as u64)
            .u64(t.port.map_or(u64::MAX, |p| p as u64));
    }
    h.finish()
}
