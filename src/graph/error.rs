//! Errors of loading, checking and running a graph: one kind per failure, each with the node,
//! port and file position where they are known.
//!
//! ```
//! use floe::graph::{ErrorKind, GraphError};
//! let e = GraphError::new(ErrorKind::UnknownPort, "no input \"c\" on math.add").node("sum").port("c");
//! assert_eq!(e.to_string(), "error[unknown-port]: node \"sum\", port \"c\": no input \"c\" on math.add");
//! ```

use std::fmt;
use std::path::PathBuf;

/// The kinds of graph errors (documented in docs/graph-format.md).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ErrorKind {
    /// The file is not valid JSON or does not match the document shape.
    MalformedJson,
    /// The `format`/`version` header is missing or not supported.
    UnsupportedVersion,
    /// A node's `type` is not in the registry.
    UnknownNodeType,
    /// Two nodes share an id, or an id contains a reserved character.
    DuplicateId,
    /// A connection, feedback or terminal names a node that does not exist.
    UnknownNode,
    /// A connection names a port the node type does not have.
    UnknownPort,
    /// A connection endpoint is not of the form `node.port`.
    BadEndpoint,
    /// Connected types differ and no implicit conversion applies.
    TypeMismatch,
    /// An input is connected twice, or both connected and set as a literal.
    InputConflict,
    /// A required input is neither connected nor set.
    MissingInput,
    /// A parameter name the node type does not declare.
    UnknownParameter,
    /// A parameter (or input literal) value of the wrong type, or malformed keyframes.
    BadParameter,
    /// A numeric parameter outside its declared range.
    OutOfRange,
    /// The connections form a cycle (feedback connections excepted).
    Cycle,
    /// A requested terminal is not declared by the document.
    UnknownTerminal,
    /// Two node types registered under one name.
    DuplicateType,
    /// A compound file is malformed or refers to itself.
    BadCompound,
    /// A node failed while running.
    NodeFailed,
    /// Reading the document or writing outputs failed.
    Io,
}

impl ErrorKind {
    /// Short kebab-case name shown in messages.
    pub fn name(self) -> &'static str {
        match self {
            ErrorKind::MalformedJson => "malformed-json",
            ErrorKind::UnsupportedVersion => "unsupported-version",
            ErrorKind::UnknownNodeType => "unknown-node-type",
            ErrorKind::DuplicateId => "duplicate-id",
            ErrorKind::UnknownNode => "unknown-node",
            ErrorKind::UnknownPort => "unknown-port",
            ErrorKind::BadEndpoint => "bad-endpoint",
            ErrorKind::TypeMismatch => "type-mismatch",
            ErrorKind::InputConflict => "input-conflict",
            ErrorKind::MissingInput => "missing-input",
            ErrorKind::UnknownParameter => "unknown-parameter",
            ErrorKind::BadParameter => "bad-parameter",
            ErrorKind::OutOfRange => "out-of-range",
            ErrorKind::Cycle => "cycle",
            ErrorKind::UnknownTerminal => "unknown-terminal",
            ErrorKind::DuplicateType => "duplicate-type",
            ErrorKind::BadCompound => "bad-compound",
            ErrorKind::NodeFailed => "node-failed",
            ErrorKind::Io => "io",
        }
    }
}

/// One error with its location.
#[derive(Clone, Debug, PartialEq)]
pub struct GraphError {
    /// What went wrong.
    pub kind: ErrorKind,
    /// Human-readable detail.
    pub message: String,
    /// The node id, if the error belongs to a node.
    pub node: Option<String>,
    /// The port or parameter name, if any.
    pub port: Option<String>,
    /// The file, if known.
    pub file: Option<PathBuf>,
    /// 1-based line and column in the file, if known.
    pub pos: Option<(u32, u32)>,
}

impl GraphError {
    /// An error with no location yet.
    pub fn new(kind: ErrorKind, message: impl Into<String>) -> Self {
        Self {
            kind,
            message: message.into(),
            node: None,
            port: None,
            file: None,
            pos: None,
        }
    }
    /// Sets the node id.
    pub fn node(mut self, id: &str) -> Self {
        self.node = Some(id.to_string());
        self
    }
    /// Sets the port or parameter.
    pub fn port(mut self, port: &str) -> Self {
        self.port = Some(port.to_string());
        self
    }
    /// Sets the file.
    pub fn file(mut self, file: impl Into<PathBuf>) -> Self {
        self.file = Some(file.into());
        self
    }
    /// Sets the line/column.
    pub fn at(mut self, pos: Option<(usize, usize)>) -> Self {
        if let Some((l, c)) = pos {
            let narrow = |x: usize| u32::try_from(x).unwrap_or(u32::MAX);
            self.pos = Some((narrow(l), narrow(c)));
        }
        self
    }
}

impl fmt::Display for GraphError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "error[{}]: ", self.kind.name())?;
        match (&self.file, self.pos) {
            (Some(file), Some((l, c))) => write!(f, "{}:{l}:{c}: ", file.display())?,
            (Some(file), None) => write!(f, "{}: ", file.display())?,
            (None, Some((l, c))) => write!(f, "{l}:{c}: ")?,
            (None, None) => {}
        }
        let mut place = Vec::new();
        if let Some(n) = &self.node {
            place.push(format!("node \"{n}\""));
        }
        if let Some(p) = &self.port {
            place.push(format!("port \"{p}\""));
        }
        if !place.is_empty() {
            write!(f, "{}: ", place.join(", "))?;
        }
        f.write_str(&self.message)
    }
}

impl std::error::Error for GraphError {}

/// Levenshtein distance, for "did you mean" suggestions.
pub fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    let mut cur = vec![0; b.len() + 1];
    for (i, ca) in a.chars().enumerate() {
        cur[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let sub = prev[j] + usize::from(ca != cb);
            cur[j + 1] = sub.min(prev[j + 1] + 1).min(cur[j] + 1);
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    prev[b.len()]
}

/// The candidate nearest to `name` by edit distance, if it is reasonably close.
pub fn nearest<'a>(name: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    let limit = (name.chars().count() / 2).max(2);
    candidates
        .into_iter()
        .map(|c| (edit_distance(name, c), c))
        .filter(|&(d, _)| d <= limit)
        .min()
        .map(|(_, c)| c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edit_distance_basics() {
        assert_eq!(edit_distance("kitten", "sitting"), 3);
        assert_eq!(edit_distance("", "abc"), 3);
        assert_eq!(
            nearest("math.ad", ["math.add", "math.sub", "vec3.add"]),
            Some("math.add")
        );
        assert_eq!(nearest("zzzzzzzz", ["math.add"]), None);
    }
}
