//! Built-in operators: constants, arithmetic and vector math, frame/time, comparisons,
//! switches, arrays, text, file writers, the tile-tree nodes (`tree.*`), collider SDFs (analytic
//! and triangle meshes) and level-set measures (`collider.*`, `levelset.*`), and surface
//! meshes with their mesh and particle writers (`mesh.*`, `export.*`). Each operator is a plain function with its port
//! declaration beside it; [`register_builtins`] adds them all to a registry (no global state,
//! nothing registered before `main`).
//!
//! ```
//! use floe::graph::{NodeSpec, PortSpec, PortType, Registry, Value};
//! use floe::ops::Op;
//! let mut reg = Registry::new();
//! floe::ops::register_builtins(&mut reg);
//! // A custom operator: a plain closure plus its declaration.
//! let spec = NodeSpec::new("my.double", "my", "2 x")
//!     .input(PortSpec::new("x", PortType::Float).default_value(0.0).doc("value"))
//!     .output(PortSpec::new("out", PortType::Float).doc("2 x"));
//! reg.register(Op::arc(spec, |_, i| Ok(vec![Value::Float(2.0 * i.float(0)?)]))).unwrap();
//! assert!(reg.get("my.double").is_some());
//! ```

mod arrays;
mod collider;
mod compare;
mod constants;
mod export;
mod liquid;
mod math;
mod preview;
mod text;
mod time;
mod tree;
mod vector;
mod write;

use std::sync::Arc;

use crate::graph::{EvalContext, Inputs, NodeError, NodeSpec, NodeType, Registry, Value};

/// Input `idx` as an engine payload of type `T` (`what` names it in the error).
fn engine_input<'a, T: std::any::Any + Send + Sync>(
    i: &'a Inputs<'_>,
    idx: usize,
    what: &str,
) -> Result<&'a T, NodeError> {
    match i.get(idx)? {
        Value::Engine(e) => e.get::<T>().ok_or_else(|| {
            NodeError::new(format!(
                "input {idx}: expected {what}, got a {} value",
                e.kind().name()
            ))
        }),
        other => Err(NodeError::new(format!(
            "input {idx}: expected {what}, got {}",
            other.port_type()
        ))),
    }
}

/// An optional engine input: `None` when it is left unconnected (the compiler passes an absent
/// value of the port's kind), otherwise as [`engine_input`].
fn engine_opt<'a, T: std::any::Any + Send + Sync>(
    i: &'a Inputs<'_>,
    idx: usize,
    what: &str,
) -> Result<Option<&'a T>, NodeError> {
    match i.get(idx)? {
        Value::Engine(e) if e.is_absent() => Ok(None),
        _ => engine_input(i, idx, what).map(Some),
    }
}

pub use self::tree::sphere_band_tree;
pub use crate::io::write_atomic;

type EvalFn = dyn Fn(&EvalContext<'_>, Inputs<'_>) -> Result<Vec<Value>, NodeError> + Send + Sync;

/// A Rust operator: a declaration and the function that evaluates it.
pub struct Op {
    spec: NodeSpec,
    eval: Box<EvalFn>,
}

impl Op {
    /// An operator from its declaration and evaluate function.
    pub fn new(
        spec: NodeSpec,
        eval: impl Fn(&EvalContext<'_>, Inputs<'_>) -> Result<Vec<Value>, NodeError>
            + Send
            + Sync
            + 'static,
    ) -> Self {
        Self {
            spec,
            eval: Box::new(eval),
        }
    }

    /// Same as [`Op::new`], ready for [`Registry::register`].
    pub fn arc(
        spec: NodeSpec,
        eval: impl Fn(&EvalContext<'_>, Inputs<'_>) -> Result<Vec<Value>, NodeError>
            + Send
            + Sync
            + 'static,
    ) -> Arc<dyn NodeType> {
        Arc::new(Self::new(spec, eval))
    }
}

impl NodeType for Op {
    fn spec(&self) -> &NodeSpec {
        &self.spec
    }
    fn evaluate(&self, ctx: &EvalContext<'_>, inputs: Inputs<'_>) -> Result<Vec<Value>, NodeError> {
        (self.eval)(ctx, inputs)
    }
}

/// Every built-in operator.
pub fn builtins() -> Vec<Op> {
    let mut ops = Vec::new();
    constants::ops(&mut ops);
    math::ops(&mut ops);
    vector::ops(&mut ops);
    time::ops(&mut ops);
    compare::ops(&mut ops);
    arrays::ops(&mut ops);
    text::ops(&mut ops);
    tree::ops(&mut ops);
    collider::ops(&mut ops);
    export::ops(&mut ops);
    write::ops(&mut ops);
    preview::ops(&mut ops);
    liquid::ops(&mut ops);
    ops
}

/// Adds every built-in operator to `reg`. Names already taken are skipped (so a registry can be
/// prepared with overrides first).
pub fn register_builtins(reg: &mut Registry) {
    for op in builtins() {
        if reg.get(&op.spec.name).is_none() {
            // Cannot fail: the name is free.
            let _ = reg.register(Arc::new(op));
        }
    }
}
