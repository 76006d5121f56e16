//! Loading and validating a Lua node description.

use super::error::{headline, line_in, ScriptError};
use super::sandbox::{arm_budget, budget_tripped, new_state, Limits};
use super::types::{describe, is_engine, parse_port_type, port_types, PortType, ScriptValue};
use super::PRELUDE;

/// Luau's message for a failed allocation; the sandbox's `pcall` rethrows it.
const MEMORY_ERROR: &str = "not enough memory";
use mlua::{Function, Lua, Table, Value};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// One declared input, output or parameter.
#[derive(Clone, Debug, PartialEq)]
pub struct PortSpec {
    pub name: String,
    pub ty: PortType,
    /// Used when the graph leaves the port unconnected / the parameter unset.
    pub default: Option<ScriptValue>,
    /// Inclusive `[min, max]`, only for `int` and `float`.
    pub range: Option<(f64, f64)>,
    pub doc: String,
    /// A required port without a value fails the node; defaults to "no default given".
    pub required: bool,
}

/// The per-element function a node declares in `kernel = { kind = ..., fn = ... }`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KernelKind {
    /// `fn(px, py, pz, vx, vy, vz, t, params) -> ax, ay, az`, per particle. Every kind may
    /// instead give `make(params) -> fn`, called once per batch.
    Force,
    /// `fn(px, py, pz, t, params) -> vx, vy, vz`, per particle (emitters).
    Velocity,
    /// `fn(px, py, pz, level, sdf, params, t) -> COARSEN | KEEP | REFINE`, per voxel (`t`,
    /// the simulation time, came last so that kernels written without it still run).
    Refine,
}

/// How a node gives its kernel function.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KernelForm {
    /// `fn = function(<element>, params)`, called per element by the host loop.
    Element,
    /// `make = function(params) return function(<element>) end`, called once per batch.
    Factory,
    /// `batch = function(n, <buffers>, ...)`: the node loops over the batch's buffers itself
    /// (no call per element; the fastest form).
    Batch,
}

impl KernelKind {
    pub fn parse(s: &str) -> Option<KernelKind> {
        match s {
            "force" => Some(KernelKind::Force),
            "velocity" => Some(KernelKind::Velocity),
            "refine" => Some(KernelKind::Refine),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            KernelKind::Force => "force",
            KernelKind::Velocity => "velocity",
            KernelKind::Refine => "refine",
        }
    }
}

/// A validated Lua node: its declaration and source. Cheap to clone and `Send + Sync`; the Lua
/// states that run it are created per worker thread on first use.
#[derive(Clone, Debug)]
pub struct LuaNode {
    /// The node type name, unique in the registry.
    pub type_name: String,
    pub category: String,
    pub doc: String,
    /// The file as given (used in every error).
    pub file: String,
    pub inputs: Vec<PortSpec>,
    pub outputs: Vec<PortSpec>,
    pub params: Vec<PortSpec>,
    pub has_evaluate: bool,
    pub kernel: Option<KernelKind>,
    /// Line where the kernel function is defined (for errors about its return values).
    pub kernel_line: Option<u32>,
    /// How the kernel function is given (`fn`, `make` or `batch`).
    pub kernel_form: KernelForm,
    pub limits: Limits,
    pub(crate) source: Arc<str>,
    /// Identifies this load in the per-thread state caches.
    pub(crate) uid: u64,
}

static NEXT_UID: AtomicU64 = AtomicU64::new(1);

const TOP_KEYS: &[&str] = &[
    "name", "category", "doc", "inputs", "outputs", "params", "evaluate", "kernel",
];
const PORT_KEYS: &[&str] = &["name", "type", "default", "range", "doc", "required"];

impl LuaNode {
    /// Loads and validates a node file.
    pub fn load(path: &Path) -> Result<LuaNode, ScriptError> {
        LuaNode::load_with(path, Limits::default())
    }

    pub fn load_with(path: &Path, limits: Limits) -> Result<LuaNode, ScriptError> {
        let file = path.display().to_string();
        let source = std::fs::read_to_string(path).map_err(|e| ScriptError::Io {
            file: file.clone(),
            message: e.to_string(),
        })?;
        LuaNode::from_source(&file, &source, limits)
    }

    /// Validates a node given as source text; `file` names it in errors.
    pub fn from_source(file: &str, source: &str, limits: Limits) -> Result<LuaNode, ScriptError> {
        let decl_err = |line: Option<u32>, message: String| ScriptError::Declaration {
            file: file.to_string(),
            line,
            message,
        };
        let lua = new_state(&limits, PRELUDE)
            .map_err(|e| decl_err(None, format!("cannot create a Lua state: {e}")))?;
        let table = run_file(&lua, file, source, &limits, "(loading)")?;
        let find = |needle: &str| find_line(source, needle);
        for pair in table.pairs::<Value, Value>() {
            let (k, _) = pair.map_err(|e| decl_err(None, e.to_string()))?;
            let key = match &k {
                Value::String(s) => s.to_string_lossy(),
                other => {
                    return Err(decl_err(
                        None,
                        format!("the description has a non-name key ({})", describe(other)),
                    ))
                }
            };
            if !TOP_KEYS.contains(&key.as_str()) {
                return Err(decl_err(
                    find(&key),
                    format!(
                        "unknown field '{key}' (expected one of: {})",
                        TOP_KEYS.join(", ")
                    ),
                ));
            }
        }
        let string_field = |key: &str, required: bool| -> Result<String, ScriptError> {
            match table
                .raw_get::<Value>(key)
                .map_err(|e| decl_err(None, e.to_string()))?
            {
                Value::String(s) => Ok(s.to_string_lossy()),
                Value::Nil if !required => Ok(String::new()),
                Value::Nil => Err(decl_err(None, format!("missing field '{key}' (a string)"))),
                other => Err(decl_err(
                    find(key),
                    format!("field '{key}' must be a string, found {}", describe(&other)),
                )),
            }
        };
        let type_name = string_field("name", true)?;
        if !type_name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '.' || c == '/')
            || !type_name.starts_with(|c: char| c.is_ascii_alphabetic())
        {
            return Err(decl_err(find("name"), format!("node name {type_name:?} must start with a letter and contain only letters, digits, '_', '.', '/'")));
        }
        let category = match string_field("category", false)? {
            c if c.is_empty() => "lua".to_string(),
            c => c,
        };
        let doc = string_field("doc", false)?;
        let inputs = ports(&table, "inputs", source, file)?;
        let outputs = ports(&table, "outputs", source, file)?;
        let params = ports(&table, "params", source, file)?;
        let mut seen = std::collections::HashSet::new();
        for p in inputs.iter().chain(&params) {
            if !seen.insert(p.name.clone()) {
                return Err(decl_err(
                    find_port_line(source, &p.name),
                    format!(
                        "port name '{}' is declared twice among inputs and params",
                        p.name
                    ),
                ));
            }
        }
        let mut seen_out = std::collections::HashSet::new();
        for p in &outputs {
            if !seen_out.insert(p.name.clone()) {
                return Err(decl_err(
                    find_port_line(source, &p.name),
                    format!("output '{}' is declared twice", p.name),
                ));
            }
        }
        for p in &params {
            if is_engine(p.ty) {
                return Err(decl_err(
                    find_port_line(source, &p.name),
                    format!(
                        "parameter '{}' has engine type '{}'; parameters must be plain values",
                        p.name, p.ty
                    ),
                ));
            }
        }
        let has_evaluate = match table
            .raw_get::<Value>("evaluate")
            .map_err(|e| decl_err(None, e.to_string()))?
        {
            Value::Function(_) => true,
            Value::Nil => false,
            other => {
                return Err(decl_err(
                    find("evaluate"),
                    format!("'evaluate' must be a function, found {}", describe(&other)),
                ))
            }
        };
        let mut kernel_form = KernelForm::Element;
        let (kernel, kernel_line) = match table
            .raw_get::<Value>("kernel")
            .map_err(|e| decl_err(None, e.to_string()))?
        {
            Value::Nil => (None, None),
            Value::Table(k) => {
                let kind = match k
                    .raw_get::<Value>("kind")
                    .map_err(|e| decl_err(None, e.to_string()))?
                {
                    Value::String(s) => {
                        KernelKind::parse(&s.to_string_lossy()).ok_or_else(|| {
                            decl_err(
                                find("kind"),
                                format!(
                                    "unknown kernel kind {:?} (expected force, velocity or refine)",
                                    s.to_string_lossy()
                                ),
                            )
                        })?
                    }
                    other => {
                        return Err(decl_err(
                            find("kernel"),
                            format!(
                            "kernel.kind must be \"force\", \"velocity\" or \"refine\", found {}",
                            describe(&other)
                        ),
                        ))
                    }
                };
                let get = |key: &str| {
                    k.raw_get::<Value>(key)
                        .map_err(|e| decl_err(None, e.to_string()))
                };
                let mut given = Vec::new();
                for (key, form) in [
                    ("fn", KernelForm::Element),
                    ("make", KernelForm::Factory),
                    ("batch", KernelForm::Batch),
                ] {
                    match get(key)? {
                        Value::Function(f) => given.push((key, form, f)),
                        Value::Nil => {}
                        other => {
                            return Err(decl_err(
                                find(key),
                                format!(
                                    "kernel.{key} must be a function, found {}",
                                    describe(&other)
                                ),
                            ))
                        }
                    }
                }
                if given.len() > 1 {
                    let keys: Vec<&str> = given.iter().map(|g| g.0).collect();
                    return Err(decl_err(
                        find("kernel"),
                        format!(
                            "the kernel declares {}; give exactly one of fn, make, batch",
                            keys.join(" and ")
                        ),
                    ));
                }
                let Some((_, form, f)) = given.pop() else {
                    return Err(decl_err(
                        find("kernel"),
                        "the kernel needs a function: fn (per element), make (returns the per-element function) or batch".into(),
                    ));
                };
                kernel_form = form;
                let line = f.info().line_defined.map(|l| l as u32);
                (Some(kind), line)
            }
            other => {
                return Err(decl_err(
                    find("kernel"),
                    format!(
                        "'kernel' must be a table {{ kind = ..., fn = ... }}, found {}",
                        describe(&other)
                    ),
                ))
            }
        };
        if !has_evaluate && kernel.is_none() {
            return Err(decl_err(
                None,
                "the node declares neither an 'evaluate' function nor a 'kernel'".into(),
            ));
        }
        if !has_evaluate {
            for p in &outputs {
                if !is_engine(p.ty) {
                    return Err(decl_err(
                        find_port_line(source, &p.name),
                        format!(
                            "output '{}' of type '{}' needs an 'evaluate' function to produce it",
                            p.name, p.ty
                        ),
                    ));
                }
            }
        }
        Ok(LuaNode {
            type_name,
            category,
            doc,
            file: file.to_string(),
            inputs,
            outputs,
            params,
            has_evaluate,
            kernel,
            kernel_line,
            kernel_form,
            limits,
            source: source.into(),
            uid: NEXT_UID.fetch_add(1, Ordering::Relaxed),
        })
    }

    /// The declared parameter named `name`.
    pub fn param(&self, name: &str) -> Option<&PortSpec> {
        self.params.iter().find(|p| p.name == name)
    }
}

/// Loads every `*.lua` file of `dir` except `prelude.lua`, in file-name order. Returns the nodes
/// that validated and one error per file that did not (including duplicate type names).
pub fn load_dir(dir: &Path) -> (Vec<LuaNode>, Vec<ScriptError>) {
    let mut nodes: Vec<LuaNode> = Vec::new();
    let mut errors = Vec::new();
    let mut files: Vec<_> = match std::fs::read_dir(dir) {
        Ok(rd) => rd.filter_map(|e| e.ok().map(|e| e.path())).collect(),
        Err(e) => {
            errors.push(ScriptError::Io {
                file: dir.display().to_string(),
                message: e.to_string(),
            });
            return (nodes, errors);
        }
    };
    files.sort();
    for path in files {
        if path.extension().is_none_or(|e| e != "lua")
            || path.file_name().is_some_and(|n| n == "prelude.lua")
        {
            continue;
        }
        match LuaNode::load(&path) {
            Ok(node) => {
                if let Some(first) = nodes.iter().find(|n| n.type_name == node.type_name) {
                    errors.push(ScriptError::Declaration {
                        file: node.file.clone(),
                        line: find_line(&node.source, "name"),
                        message: format!(
                            "node name '{}' is already declared in {}",
                            node.type_name, first.file
                        ),
                    });
                } else {
                    nodes.push(node);
                }
            }
            Err(e) => errors.push(e),
        }
    }
    (nodes, errors)
}

/// Compiles and runs a node file in `lua`, returning the description table.
pub(crate) fn run_file(
    lua: &Lua,
    file: &str,
    source: &str,
    limits: &Limits,
    node: &str,
) -> Result<Table, ScriptError> {
    let func: Function = lua
        .load(source)
        .set_name(format!("={file}"))
        .into_function()
        .map_err(|e| {
            let msg = e.to_string();
            ScriptError::Syntax {
                file: file.to_string(),
                line: line_in(&msg, file),
                message: headline(&msg),
            }
        })?;
    arm_budget(limits.call_budget);
    let value: Value = func
        .call(())
        .map_err(|e| lua_error(e, file, node, limits.call_budget, limits))?;
    // A node keeps no state between calls that would make results depend on which worker ran
    // which batch: its globals freeze once the file has run.
    lua.globals().set_readonly(true);
    match value {
        Value::Table(t) => Ok(t),
        other => Err(ScriptError::Declaration {
            file: file.to_string(),
            line: find_line(source, "return"),
            message: format!(
                "the file must return a node description table, it returned {}",
                describe(&other)
            ),
        }),
    }
}

/// Classifies an error raised while running Lua code of `file` for node `node`.
pub(crate) fn lua_error(
    e: mlua::Error,
    file: &str,
    node: &str,
    budget: u64,
    limits: &Limits,
) -> ScriptError {
    let mut e = e;
    while let mlua::Error::CallbackError { cause, .. } = e {
        e = (*cause).clone();
    }
    let msg = e.to_string();
    let head = headline(&msg);
    // The message's own location first; the traceback's only when the message has none.
    let line = line_in(&head, file).or_else(|| line_in(&msg, file));
    if budget_tripped() {
        return ScriptError::Budget {
            node: node.to_string(),
            file: file.to_string(),
            line,
            budget,
        };
    }
    match e {
        _ if head.ends_with(MEMORY_ERROR) => ScriptError::Memory {
            node: node.to_string(),
            file: file.to_string(),
            limit: limits.memory_bytes,
        },
        mlua::Error::MemoryError(_) => ScriptError::Memory {
            node: node.to_string(),
            file: file.to_string(),
            limit: limits.memory_bytes,
        },
        mlua::Error::SyntaxError { .. } => ScriptError::Syntax {
            file: file.to_string(),
            line,
            message: head,
        },
        _ => ScriptError::Runtime {
            node: node.to_string(),
            file: file.to_string(),
            line,
            message: head,
        },
    }
}

fn ports(table: &Table, key: &str, source: &str, file: &str) -> Result<Vec<PortSpec>, ScriptError> {
    let decl_err = |line: Option<u32>, message: String| ScriptError::Declaration {
        file: file.to_string(),
        line,
        message,
    };
    let list = match table
        .raw_get::<Value>(key)
        .map_err(|e| decl_err(None, e.to_string()))?
    {
        Value::Nil => return Ok(Vec::new()),
        Value::Table(t) => t,
        other => {
            return Err(decl_err(
                find_line(source, key),
                format!(
                    "'{key}' must be a list of port tables, found {}",
                    describe(&other)
                ),
            ))
        }
    };
    let n = list.raw_len();
    let mut out = Vec::with_capacity(n);
    let mut count = 0;
    for pair in list.pairs::<Value, Value>() {
        let (k, _) = pair.map_err(|e| decl_err(None, e.to_string()))?;
        count += 1;
        if !matches!(k, Value::Integer(_) | Value::Number(_)) {
            return Err(decl_err(find_line(source, key), format!("'{key}' must be a list {{ {{ name = ..., type = ... }}, ... }}, found the key {}", describe(&k))));
        }
    }
    if count != n {
        return Err(decl_err(
            find_line(source, key),
            format!("'{key}' must be a list without holes"),
        ));
    }
    for i in 1..=n {
        let entry = match list
            .raw_get::<Value>(i)
            .map_err(|e| decl_err(None, e.to_string()))?
        {
            Value::Table(t) => t,
            other => {
                return Err(decl_err(
                    find_line(source, key),
                    format!(
                        "{key}[{i}] must be a table {{ name = ..., type = ... }}, found {}",
                        describe(&other)
                    ),
                ))
            }
        };
        let name = match entry
            .raw_get::<Value>("name")
            .map_err(|e| decl_err(None, e.to_string()))?
        {
            Value::String(s) => s.to_string_lossy(),
            other => {
                return Err(decl_err(
                    find_line(source, key),
                    format!(
                        "{key}[{i}].name must be a string, found {}",
                        describe(&other)
                    ),
                ))
            }
        };
        let line = find_port_line(source, &name).or_else(|| find_line(source, key));
        let perr = |message: String| decl_err(line, format!("{key} '{name}': {message}"));
        if name.is_empty()
            || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
            || name.starts_with(|c: char| c.is_ascii_digit())
        {
            return Err(perr(
                "a port name must be an identifier (letters, digits, '_')".into(),
            ));
        }
        for pair in entry.pairs::<Value, Value>() {
            let (k, _) = pair.map_err(|e| decl_err(None, e.to_string()))?;
            let known =
                matches!(&k, Value::String(s) if PORT_KEYS.contains(&&*s.to_string_lossy()));
            if !known {
                return Err(perr(format!(
                    "unknown field {} (expected one of: {})",
                    describe(&k),
                    PORT_KEYS.join(", ")
                )));
            }
        }
        let ty = match entry
            .raw_get::<Value>("type")
            .map_err(|e| decl_err(None, e.to_string()))?
        {
            Value::String(s) => {
                let s = s.to_string_lossy();
                parse_port_type(&s).ok_or_else(|| {
                    let names: Vec<&str> = port_types().iter().map(|t| t.name()).collect();
                    perr(format!(
                        "unknown type name {s:?} (known: {})",
                        names.join(", ")
                    ))
                })?
            }
            other => {
                return Err(perr(format!(
                    "'type' must be a type name string, found {}",
                    describe(&other)
                )))
            }
        };
        let doc = match entry
            .raw_get::<Value>("doc")
            .map_err(|e| decl_err(None, e.to_string()))?
        {
            Value::String(s) => s.to_string_lossy(),
            Value::Nil => String::new(),
            other => {
                return Err(perr(format!(
                    "'doc' must be a string, found {}",
                    describe(&other)
                )))
            }
        };
        let range = match entry
            .raw_get::<Value>("range")
            .map_err(|e| decl_err(None, e.to_string()))?
        {
            Value::Nil => None,
            Value::Table(r) if ty.is_numeric() => {
                let lo: Value = r.raw_get(1).map_err(|e| decl_err(None, e.to_string()))?;
                let hi: Value = r.raw_get(2).map_err(|e| decl_err(None, e.to_string()))?;
                match (number(&lo), number(&hi)) {
                    (Some(a), Some(b)) if a <= b => Some((a, b)),
                    _ => {
                        return Err(perr(format!(
                            "'range' must be {{min, max}} with min <= max, found {{{}, {}}}",
                            describe(&lo),
                            describe(&hi)
                        )))
                    }
                }
            }
            Value::Table(_) => {
                return Err(perr(format!(
                    "'range' is only allowed for int and float, not '{ty}'"
                )))
            }
            other => {
                return Err(perr(format!(
                    "'range' must be {{min, max}}, found {}",
                    describe(&other)
                )))
            }
        };
        let default =
            match entry
                .raw_get::<Value>("default")
                .map_err(|e| decl_err(None, e.to_string()))?
            {
                Value::Nil => None,
                v if is_engine(ty) => {
                    return Err(perr(format!(
                        "engine type '{ty}' cannot have a default (found {})",
                        describe(&v)
                    )))
                }
                v => Some(ScriptValue::from_lua(&v, ty).map_err(|found| {
                    perr(format!("default must be of type '{ty}', found {found}"))
                })?),
            };
        if let (Some((lo, hi)), Some(d)) = (range, default.as_ref().and_then(|d| d.as_f64())) {
            if d < lo || d > hi {
                return Err(perr(format!(
                    "default {d} is outside the range [{lo}, {hi}]"
                )));
            }
        }
        let required = match entry
            .raw_get::<Value>("required")
            .map_err(|e| decl_err(None, e.to_string()))?
        {
            Value::Boolean(b) => b,
            Value::Nil => default.is_none(),
            other => {
                return Err(perr(format!(
                    "'required' must be a boolean, found {}",
                    describe(&other)
                )))
            }
        };
        out.push(PortSpec {
            name,
            ty,
            default,
            range,
            doc,
            required,
        });
    }
    Ok(out)
}

fn number(v: &Value) -> Option<f64> {
    match v {
        Value::Number(x) => Some(*x),
        Value::Integer(i) => Some(*i as f64),
        _ => None,
    }
}

/// The first line of `source` that assigns `key` (`key =` at the start of the trimmed line);
/// for `return`, the last unindented `return` (the file's description).
pub(crate) fn find_line(source: &str, key: &str) -> Option<u32> {
    if key == "return" {
        let lines: Vec<&str> = source.lines().collect();
        return lines
            .iter()
            .rposition(|l| *l == "return" || l.starts_with("return ") || l.starts_with("return{"))
            .map(|i| i as u32 + 1);
    }
    let assigns = |l: &str| {
        l.match_indices(key).any(|(i, _)| {
            let before_ok = l[..i]
                .chars()
                .next_back()
                .is_none_or(|c| !(c.is_alphanumeric() || c == '_' || c == '.'));
            let r = l[i + key.len()..].trim_start();
            before_ok && r.starts_with('=') && !r.starts_with("==")
        })
    };
    source.lines().position(assigns).map(|i| i as u32 + 1)
}

/// The line declaring a port named `name` (`name = "NAME"` anywhere on the line).
pub(crate) fn find_port_line(source: &str, name: &str) -> Option<u32> {
    source
        .lines()
        .position(|l| {
            let compact: String = l.chars().filter(|c| !c.is_whitespace()).collect();
            compact.contains(&format!("name=\"{name}\""))
                || compact.contains(&format!("name='{name}'"))
        })
        .map(|i| i as u32 + 1)
}
