//! The one registry of node types: Rust operators, JSON compounds from `nodes/**.json`, and
//! (with the Lua bridge) Lua nodes. Node types can be added at run time; nothing registers
//! itself before `main`.
//!
//! ```
//! use floe::graph::Registry;
//! let mut reg = Registry::new();
//! floe::ops::register_builtins(&mut reg);
//! assert!(reg.get("math.add").is_some());
//! assert_eq!(reg.suggest("math.ad"), Some("math.add"));
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::document::{locate_field, Document};
use super::error::{nearest, ErrorKind, GraphError};
use super::spec::{NodeSpec, NodeType, PortSpec};
use super::types::PortType;
use super::value::Value;

/// A compound node type: a saved subgraph with exposed ports, expanded by the compiler.
#[derive(Clone, Debug)]
pub struct Compound {
    /// The declaration built from the compound header (inputs, outputs; no parameters).
    pub spec: NodeSpec,
    /// The subgraph.
    pub doc: Document,
    /// The source text (for error positions).
    pub text: Arc<str>,
    /// The file it came from.
    pub file: PathBuf,
}

/// What a registry entry is.
#[derive(Clone)]
pub enum Entry {
    /// An operator evaluated by the executor (Rust, Lua, ...).
    Op(Arc<dyn NodeType>),
    /// A compound expanded at compile time.
    Compound(Arc<Compound>),
}

impl Entry {
    /// The declaration.
    pub fn spec(&self) -> &NodeSpec {
        match self {
            Entry::Op(op) => op.spec(),
            Entry::Compound(c) => &c.spec,
        }
    }
}

/// Node types by name.
#[derive(Clone, Default)]
pub struct Registry {
    types: BTreeMap<String, Entry>,
    /// Why a node type that failed to load is missing (a broken Lua file, ...), so the compiler
    /// can name the real cause instead of only "unknown node type".
    broken: BTreeMap<String, String>,
}

impl Registry {
    /// An empty registry.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds an operator; a name registered twice is an error.
    pub fn register(&mut self, op: Arc<dyn NodeType>) -> Result<(), GraphError> {
        let name = op.spec().name.clone();
        self.insert(name, Entry::Op(op))
    }

    fn insert(&mut self, name: String, entry: Entry) -> Result<(), GraphError> {
        if self.types.contains_key(&name) {
            return Err(GraphError::new(
                ErrorKind::DuplicateType,
                format!("node type \"{name}\" is registered twice"),
            ));
        }
        self.types.insert(name, entry);
        Ok(())
    }

    /// Adds a compound from its document text. Errors name the file.
    pub fn register_compound(&mut self, text: &str, file: &Path) -> Result<(), Vec<GraphError>> {
        let doc = Document::parse(text).map_err(|e| vec![e.file(file)])?;
        let Some(h) = doc.compound.clone() else {
            return Err(vec![GraphError::new(
                ErrorKind::BadCompound,
                "a compound needs a \"compound\" header with its type name and ports",
            )
            .file(file)]);
        };
        let mut errors = Vec::new();
        let bad = |msg: String, pos| {
            GraphError::new(ErrorKind::BadCompound, msg)
                .file(file)
                .at(pos)
        };
        if !doc.terminals.is_empty() {
            errors.push(bad("a compound has outputs, not terminals".into(), None));
        }
        let mut spec = NodeSpec::new(&h.ty, &h.category, &h.doc);
        for i in &h.inputs {
            let pos = locate_field(text, "name", &i.name);
            let ty: PortType = match i.ty.parse() {
                Ok(t) => t,
                Err(e) => {
                    errors.push(bad(format!("input \"{}\": {e}", i.name), pos));
                    continue;
                }
            };
            let mut p = PortSpec::new(&i.name, ty).doc(&i.doc);
            p.required = i.required;
            if let Some([lo, hi]) = i.range {
                p.range = Some((lo, hi));
            }
            if let Some(d) = &i.default {
                match Value::from_json(d, ty) {
                    Ok(v) => p.default = Some(v),
                    Err(e) => {
                        errors.push(bad(format!("default of input \"{}\": {e}", i.name), pos))
                    }
                }
            }
            if spec.input_index(&i.name).is_some() {
                errors.push(bad(format!("input \"{}\" declared twice", i.name), pos));
            }
            spec.inputs.push(p);
        }
        for o in &h.outputs {
            let pos = locate_field(text, "name", &o.name);
            match o.ty.parse::<PortType>() {
                Ok(ty) => {
                    if spec.output_index(&o.name).is_some() {
                        errors.push(bad(format!("output \"{}\" declared twice", o.name), pos));
                    }
                    spec.outputs.push(PortSpec::new(&o.name, ty).doc(&o.doc));
                }
                Err(e) => errors.push(bad(format!("output \"{}\": {e}", o.name), pos)),
            }
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        let compound = Compound {
            spec,
            doc,
            text: text.into(),
            file: file.to_path_buf(),
        };
        self.insert(h.ty.clone(), Entry::Compound(Arc::new(compound)))
            .map_err(|e| vec![e.file(file)])
    }

    /// Loads every `*.json` below `dir` (sorted, recursive) as a compound. Returns the errors of
    /// the files that failed; the others are registered.
    pub fn load_compounds(&mut self, dir: &Path) -> Vec<GraphError> {
        let mut files = Vec::new();
        let mut errors = Vec::new();
        collect_json(dir, &mut files, &mut errors);
        files.sort();
        for f in files {
            match std::fs::read_to_string(&f) {
                Ok(text) => {
                    if let Err(e) = self.register_compound(&text, &f) {
                        errors.extend(e);
                    }
                }
                Err(e) => errors.push(GraphError::new(ErrorKind::Io, e.to_string()).file(&f)),
            }
        }
        errors
    }

    /// The entry of a type name.
    pub fn get(&self, name: &str) -> Option<&Entry> {
        self.types.get(name)
    }

    /// All type names, sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.types.keys().map(String::as_str)
    }

    /// All entries, sorted by name.
    pub fn entries(&self) -> impl Iterator<Item = &Entry> {
        self.types.values()
    }

    /// Records that the node type `name` failed to load and why (the message names the file
    /// and line). The type stays unregistered; a graph using it reports this cause.
    pub fn note_broken(&mut self, name: &str, cause: impl Into<String>) {
        self.broken.insert(name.to_string(), cause.into());
    }

    /// The load failure recorded for an unregistered type name, if any.
    pub fn broken(&self, name: &str) -> Option<&str> {
        if self.types.contains_key(name) {
            return None;
        }
        self.broken.get(name).map(String::as_str)
    }

    /// The registered name nearest to `name` by edit distance.
    pub fn suggest(&self, name: &str) -> Option<&str> {
        nearest(name, self.names())
    }
}

fn collect_json(dir: &Path, out: &mut Vec<PathBuf>, errors: &mut Vec<GraphError>) {
    let rd = match std::fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) => {
            errors.push(GraphError::new(ErrorKind::Io, e.to_string()).file(dir));
            return;
        }
    };
    for entry in rd.flatten() {
        let p = entry.path();
        if p.is_dir() {
            collect_json(&p, out, errors);
        } else if p.extension().is_some_and(|e| e == "json") {
            out.push(p);
        }
    }
}
