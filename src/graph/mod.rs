//! The graph engine: the JSON document, port types and values, the registry of node types,
//! the compiler (check + plan on petgraph) and the demand-driven, cached, parallel executor
//! with frames and feedback. It knows no core module; engine values are opaque payloads.
//!
//! ```
//! use floe::graph::{compile_str, ExecOptions, Executor, Registry, Value};
//! let mut reg = Registry::new();
//! floe::ops::register_builtins(&mut reg);
//! let text = r#"{"format": "floe-graph", "version": 1,
//!   "nodes": [{"id": "x", "type": "const.float", "params": {"value": 1.5}},
//!             {"id": "twice", "type": "math.mul", "params": {"b": 2}}],
//!   "connections": [{"from": "x.out", "to": "twice.a"}],
//!   "terminals": {"y": "twice.out"}}"#;
//! let plan = compile_str(text, None, &reg).unwrap();
//! let mut ex = Executor::new(&plan, ExecOptions::default()).unwrap();
//! let report = ex.run_frame(0).unwrap();
//! assert_eq!(report.terminals[0].1, Some(Value::Float(3.0)));
//! ```

mod compile;
mod document;
mod error;
mod execute;
mod hash;
mod reference;
mod registry;
mod spec;
mod types;
mod value;

pub use self::compile::{
    compile, compile_str, Initial, InputSource, Param, Plan, PlanFeedback, PlanNode, Terminal,
};
pub use self::document::{
    locate_field, locate_string, split_endpoint, CompoundHeader, Connection, Document,
    ExposedInput, ExposedOutput, Feedback, NodeDoc, FORMAT, VERSION,
};
pub use self::error::{edit_distance, nearest, ErrorKind, GraphError};
pub use self::execute::{ExecOptions, Executor, FrameReport, NodeRecord};
pub use self::hash::{hash_str, StableHasher};
pub use self::reference::{node_markdown, reference_markdown};
pub use self::registry::{Compound, Entry, Registry};
pub use self::spec::{EvalContext, Inputs, NodeError, NodeSpec, NodeType, PortSpec};
pub use self::types::{Conversion, EngineKind, PortType};
pub use self::value::{EngineValue, Value};

impl Document {
    /// Applies `--set node.param=value`: the value is read as JSON, or taken as a string if it
    /// is not valid JSON. The node must be a top-level node of the document.
    pub fn set_param(&mut self, assignment: &str) -> Result<(), GraphError> {
        let bad = |m: String| GraphError::new(ErrorKind::BadParameter, m);
        let (target, value) = assignment.split_once('=').ok_or_else(|| {
            bad(format!(
                "--set \"{assignment}\" is not of the form node.param=value"
            ))
        })?;
        let (node, param) = split_endpoint(target.trim()).ok_or_else(|| {
            bad(format!(
                "--set \"{assignment}\": \"{target}\" is not of the form node.param"
            ))
        })?;
        let json = serde_json::from_str(value.trim())
            .unwrap_or_else(|_| serde_json::Value::String(value.to_string()));
        let ids: Vec<String> = self.nodes.iter().map(|n| n.id.clone()).collect();
        match self.nodes.iter_mut().find(|n| n.id == node) {
            Some(n) => {
                n.params.insert(param.to_string(), json);
                Ok(())
            }
            None => {
                let hint = nearest(node, ids.iter().map(String::as_str))
                    .map(|s| format!(" (did you mean \"{s}\"?)"))
                    .unwrap_or_default();
                Err(GraphError::new(
                    ErrorKind::UnknownNode,
                    format!("--set: no node \"{node}\"{hint}"),
                )
                .node(node))
            }
        }
    }
}
