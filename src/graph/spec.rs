//! What a node type is: its declared ports and parameters ([`NodeSpec`]) and its evaluate
//! function ([`NodeType`]), with the context and the input bundle it receives.
//!
//! ```
//! use floe::graph::{NodeSpec, PortSpec, PortType};
//! let spec = NodeSpec::new("math.add", "math", "a + b")
//!     .input(PortSpec::new("a", PortType::Float).default_value(0.0).doc("first term"))
//!     .input(PortSpec::new("b", PortType::Float).default_value(0.0).doc("second term"))
//!     .output(PortSpec::new("out", PortType::Float).doc("the sum"));
//! assert_eq!(spec.input_index("b"), Some(1));
//! ```

use std::fmt;
use std::path::Path;

use glam::DVec3;

use super::types::PortType;
use super::value::Value;

/// One port or parameter of a node type.
#[derive(Clone, Debug)]
pub struct PortSpec {
    /// Port name, unique among the node's inputs (or outputs, or parameters).
    pub name: String,
    /// Port type.
    pub ty: PortType,
    /// Value used when nothing is connected or set.
    pub default: Option<Value>,
    /// Inclusive numeric range (int and float only), checked for literals.
    pub range: Option<(f64, f64)>,
    /// One line of documentation.
    pub doc: String,
    /// An input that must be connected or set (no default applies).
    pub required: bool,
}

impl PortSpec {
    /// A port with no default, no range and no doc.
    pub fn new(name: &str, ty: PortType) -> Self {
        Self {
            name: name.to_string(),
            ty,
            default: None,
            range: None,
            doc: String::new(),
            required: false,
        }
    }

    /// Sets the default value.
    pub fn default_value(mut self, v: impl Into<Value>) -> Self {
        self.default = Some(v.into());
        self
    }

    /// Sets the inclusive numeric range.
    pub fn range(mut self, lo: f64, hi: f64) -> Self {
        self.range = Some((lo, hi));
        self
    }

    /// Sets the documentation line.
    pub fn doc(mut self, doc: &str) -> Self {
        self.doc = doc.to_string();
        self
    }

    /// Marks the input as required.
    pub fn required(mut self) -> Self {
        self.required = true;
        self
    }

    /// Checks a literal against the declared range; the message names the range.
    pub fn check_range(&self, v: &Value) -> Result<(), String> {
        if let (Some((lo, hi)), Some(x)) = (self.range, v.as_f64()) {
            if !(x >= lo && x <= hi) {
                return Err(format!("{x} is outside the range [{lo}, {hi}]"));
            }
        }
        Ok(())
    }
}

impl From<bool> for Value {
    fn from(v: bool) -> Self {
        Value::Bool(v)
    }
}
impl From<i64> for Value {
    fn from(v: i64) -> Self {
        Value::Int(v)
    }
}
impl From<f64> for Value {
    fn from(v: f64) -> Self {
        Value::Float(v)
    }
}
impl From<DVec3> for Value {
    fn from(v: DVec3) -> Self {
        Value::Vec3(v)
    }
}
impl From<&str> for Value {
    fn from(v: &str) -> Self {
        Value::string(v)
    }
}

/// The declaration of a node type: name, category, doc, ports, parameters and flags.
#[derive(Clone, Debug)]
pub struct NodeSpec {
    /// Type name used in documents (`math.add`).
    pub name: String,
    /// Category for the reference (`math`, `vector`, `io`, ...).
    pub category: String,
    /// What the node does.
    pub doc: String,
    /// Connectable inputs, in evaluation order.
    pub inputs: Vec<PortSpec>,
    /// Outputs, in the order `evaluate` returns them.
    pub outputs: Vec<PortSpec>,
    /// Parameters: set in the document, from `--set`, or keyframed; never connected.
    pub params: Vec<PortSpec>,
    /// The node writes files (or has another effect): it runs only when a requested
    /// terminal needs it, every frame, and its outputs are never cached.
    pub side_effect: bool,
    /// The node reads `frame` or `time` from its context, so its output varies per frame.
    pub time_dependent: bool,
}

impl NodeSpec {
    /// A node type with no ports yet.
    pub fn new(name: &str, category: &str, doc: &str) -> Self {
        Self {
            name: name.to_string(),
            category: category.to_string(),
            doc: doc.to_string(),
            inputs: Vec::new(),
            outputs: Vec::new(),
            params: Vec::new(),
            side_effect: false,
            time_dependent: false,
        }
    }
    /// Adds an input.
    pub fn input(mut self, p: PortSpec) -> Self {
        self.inputs.push(p);
        self
    }
    /// Adds an output.
    pub fn output(mut self, p: PortSpec) -> Self {
        self.outputs.push(p);
        self
    }
    /// Adds a parameter.
    pub fn param(mut self, p: PortSpec) -> Self {
        self.params.push(p);
        self
    }
    /// Marks the node as having a side effect.
    pub fn side_effect(mut self) -> Self {
        self.side_effect = true;
        self
    }
    /// Marks the node as reading frame/time.
    pub fn time_dependent(mut self) -> Self {
        self.time_dependent = true;
        self
    }
    /// Index of an input by name.
    pub fn input_index(&self, name: &str) -> Option<usize> {
        self.inputs.iter().position(|p| p.name == name)
    }
    /// Index of an output by name.
    pub fn output_index(&self, name: &str) -> Option<usize> {
        self.outputs.iter().position(|p| p.name == name)
    }
    /// Index of a parameter by name.
    pub fn param_index(&self, name: &str) -> Option<usize> {
        self.params.iter().position(|p| p.name == name)
    }
}

/// What a node sees of the run besides its inputs.
#[derive(Clone, Copy, Debug)]
pub struct EvalContext<'a> {
    /// Frame number.
    pub frame: i64,
    /// Time in seconds (`frame / fps`).
    pub time: f64,
    /// Frames per second of the document.
    pub fps: f64,
    /// Deterministic per-node, per-frame seed (independent of threads and scheduling).
    pub seed: u64,
    /// Id of the node being evaluated (a compound's inner nodes are `outer/inner`).
    pub node_id: &'a str,
    /// Folder for writers.
    pub out_dir: &'a Path,
    /// Folder of the document the node was declared in (a compound's file for its inner
    /// nodes); relative input file paths resolve against it. `None` for a graph compiled from
    /// text without a file (paths then stay relative to the working directory).
    pub doc_dir: Option<&'a Path>,
}

impl EvalContext<'_> {
    /// `file` resolved against [`Self::doc_dir`] when it is relative.
    pub fn resolve(&self, file: &Path) -> std::path::PathBuf {
        match self.doc_dir {
            Some(dir) if file.is_relative() => dir.join(file),
            _ => file.to_path_buf(),
        }
    }
}

/// A node's failure, reported with the node id and type by the executor.
#[derive(Clone, Debug, PartialEq)]
pub struct NodeError(pub String);

impl NodeError {
    /// An error with a message.
    pub fn new(msg: impl Into<String>) -> Self {
        NodeError(msg.into())
    }
}

impl fmt::Display for NodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl From<std::io::Error> for NodeError {
    fn from(e: std::io::Error) -> Self {
        NodeError(e.to_string())
    }
}

/// The inputs (owned, already converted to the declared types) and parameters of one
/// evaluation. Accessors return a typed error instead of panicking, though the compiler has
/// already checked every type.
#[derive(Debug)]
pub struct Inputs<'a> {
    /// Input values in declaration order.
    pub inputs: Vec<Value>,
    /// Parameter values (at this frame) in declaration order.
    pub params: &'a [Value],
}

macro_rules! accessor {
    ($name:ident, $pname:ident, $variant:ident, $t:ty) => {
        /// Input `i` of this type.
        pub fn $name(&self, i: usize) -> Result<$t, NodeError> {
            match self.inputs.get(i) {
                Some(Value::$variant(v)) => Ok(v.clone()),
                other => Err(mismatch("input", i, stringify!($variant), other)),
            }
        }
        /// Parameter `i` of this type.
        pub fn $pname(&self, i: usize) -> Result<$t, NodeError> {
            match self.params.get(i) {
                Some(Value::$variant(v)) => Ok(v.clone()),
                other => Err(mismatch("parameter", i, stringify!($variant), other)),
            }
        }
    };
}

fn mismatch(what: &str, i: usize, want: &str, got: Option<&Value>) -> NodeError {
    match got {
        Some(v) => NodeError(format!(
            "{what} {i}: expected {want}, got {}",
            v.port_type()
        )),
        None => NodeError(format!("{what} {i} is missing")),
    }
}

impl Inputs<'_> {
    accessor!(bool, param_bool, Bool, bool);
    accessor!(int, param_int, Int, i64);
    accessor!(float, param_float, Float, f64);
    accessor!(vec3, param_vec3, Vec3, DVec3);
    accessor!(string, param_string, String, std::sync::Arc<str>);

    /// Takes input `i` by value (leaving a `false` behind), so a uniquely owned `Arc` payload
    /// can be mutated in place.
    pub fn take(&mut self, i: usize) -> Result<Value, NodeError> {
        match self.inputs.get_mut(i) {
            Some(v) => Ok(std::mem::replace(v, Value::Bool(false))),
            None => Err(NodeError(format!("input {i} is missing"))),
        }
    }

    /// Input `i` by reference.
    pub fn get(&self, i: usize) -> Result<&Value, NodeError> {
        self.inputs
            .get(i)
            .ok_or_else(|| NodeError(format!("input {i} is missing")))
    }

    /// Parameter `i` by reference.
    pub fn param(&self, i: usize) -> Result<&Value, NodeError> {
        self.params
            .get(i)
            .ok_or_else(|| NodeError(format!("parameter {i} is missing")))
    }
}

/// A node type: its spec and its evaluate function. Rust operators, Lua nodes and test
/// nodes all implement this; compounds are expanded by the compiler instead.
pub trait NodeType: Send + Sync {
    /// The declaration.
    fn spec(&self) -> &NodeSpec;
    /// Computes the outputs (one per declared output, in order) from the inputs.
    fn evaluate(&self, ctx: &EvalContext<'_>, inputs: Inputs<'_>) -> Result<Vec<Value>, NodeError>;
}
