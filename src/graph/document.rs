//! The graph document: the versioned JSON format of graphs and compounds (serde), and the
//! source positions of its parts for error messages. The format is described in
//! docs/graph-format.md.
//!
//! ```
//! use floe::graph::Document;
//! let doc = Document::parse(r#"{
//!   "format": "floe-graph", "version": 1,
//!   "nodes": [{"id": "one", "type": "const.float", "params": {"value": 1.0}}],
//!   "terminals": {"one": "one.out"}
//! }"#).unwrap();
//! assert_eq!(doc.nodes[0].id, "one");
//! ```

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::error::{ErrorKind, GraphError};

/// The `format` value every document carries.
pub const FORMAT: &str = "floe-graph";
/// The document version this build reads and writes.
pub const VERSION: u32 = 1;

/// A graph or compound document.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Document {
    /// Always `"floe-graph"`.
    pub format: String,
    /// Format version (1).
    pub version: u32,
    /// Free text about the graph.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub doc: String,
    /// Frames per second (time = frame / fps); default 24.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fps: Option<f64>,
    /// Default frame range `[first, last]` (inclusive) for `graphrun run`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frames: Option<[i64; 2]>,
    /// Seed mixed into every node's per-frame seed.
    #[serde(default)]
    pub seed: u64,
    /// Present when this document defines a compound node type.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub compound: Option<CompoundHeader>,
    /// The nodes.
    #[serde(default)]
    pub nodes: Vec<NodeDoc>,
    /// Connections within a frame.
    #[serde(default)]
    pub connections: Vec<Connection>,
    /// Connections from frame f to frame f+1.
    #[serde(default)]
    pub feedback: Vec<Feedback>,
    /// Named results of a run: name → `"node.port"`, or `"node"` for a node's first output.
    #[serde(default)]
    pub terminals: BTreeMap<String, String>,
}

/// One node instance.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NodeDoc {
    /// Unique id within the document (letters, digits, `_`, `-`; no `.` or `/`).
    pub id: String,
    /// Node type name in the registry.
    #[serde(rename = "type")]
    pub ty: String,
    /// Free text.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub doc: String,
    /// Values of parameters and of unconnected inputs; a value is a literal or
    /// `{"keyframes": [[frame, value], ...]}`.
    #[serde(default)]
    pub params: BTreeMap<String, serde_json::Value>,
}

/// A connection `from` (an output) → `to` (an input).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Connection {
    /// `"node.port"` of an output.
    pub from: String,
    /// `"node.port"` of an input.
    pub to: String,
}

/// A feedback connection: the value of `from` at frame f feeds `to` at frame f+1; on the
/// first frame of a run `to` receives `initial` (an output) or `initial_value` (a literal),
/// or the input's default if neither is given.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Feedback {
    /// `"node.port"` of an output.
    pub from: String,
    /// `"node.port"` of an input.
    pub to: String,
    /// `"node.port"` of an output giving the first frame's value.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial: Option<String>,
    /// A literal for the first frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_value: Option<serde_json::Value>,
}

/// The header that makes a document a compound node type.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CompoundHeader {
    /// Type name in the registry.
    #[serde(rename = "type")]
    pub ty: String,
    /// Category for the reference.
    #[serde(default = "default_category")]
    pub category: String,
    /// What the compound does.
    #[serde(default)]
    pub doc: String,
    /// Exposed inputs.
    #[serde(default)]
    pub inputs: Vec<ExposedInput>,
    /// Exposed outputs.
    #[serde(default)]
    pub outputs: Vec<ExposedOutput>,
}

fn default_category() -> String {
    "compound".to_string()
}

/// An input of a compound, forwarded to inner inputs.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExposedInput {
    /// Port name.
    pub name: String,
    /// Port type name.
    #[serde(rename = "type")]
    pub ty: String,
    /// Default literal.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub default: Option<serde_json::Value>,
    /// Inclusive numeric range.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range: Option<[f64; 2]>,
    /// Must be connected or set.
    #[serde(default)]
    pub required: bool,
    /// Documentation line.
    #[serde(default)]
    pub doc: String,
    /// Inner inputs (`"node.port"`) that receive this value.
    pub to: Vec<String>,
}

/// An output of a compound, taken from an inner output.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExposedOutput {
    /// Port name.
    pub name: String,
    /// Port type name.
    #[serde(rename = "type")]
    pub ty: String,
    /// Documentation line.
    #[serde(default)]
    pub doc: String,
    /// Inner output (`"node.port"`).
    pub from: String,
}

impl Document {
    /// Parses and checks the header. Malformed JSON reports line and column.
    pub fn parse(text: &str) -> Result<Document, GraphError> {
        let doc: Document = serde_json::from_str(text).map_err(|e| {
            GraphError::new(ErrorKind::MalformedJson, e.to_string())
                .at(Some((e.line().max(1), e.column().max(1))))
        })?;
        if doc.format != FORMAT {
            return Err(GraphError::new(
                ErrorKind::UnsupportedVersion,
                format!("\"format\" is \"{}\", expected \"{FORMAT}\"", doc.format),
            )
            .at(locate_field(text, "format", &doc.format)));
        }
        if doc.version != VERSION {
            return Err(GraphError::new(
                ErrorKind::UnsupportedVersion,
                format!(
                    "version {} is not supported (this build reads version {VERSION})",
                    doc.version
                ),
            ));
        }
        Ok(doc)
    }

    /// Frames per second (default 24).
    pub fn fps(&self) -> f64 {
        self.fps
            .filter(|f| f.is_finite() && *f > 0.0)
            .unwrap_or(24.0)
    }
}

/// Splits `"node.port"` at its last dot.
pub fn split_endpoint(s: &str) -> Option<(&str, &str)> {
    let (n, p) = s.rsplit_once('.')?;
    (!n.is_empty() && !p.is_empty()).then_some((n, p))
}

/// Line and column (1-based) of byte offset `off` in `text`.
pub fn line_col(text: &str, off: usize) -> (usize, usize) {
    let before = &text[..off.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, col)
}

/// Position of `"field": "value"` in `text` (the first occurrence), for locating nodes,
/// connections and terminals in the source.
pub fn locate_field(text: &str, field: &str, value: &str) -> Option<(usize, usize)> {
    find_field(text, field, value, 0).map(|o| line_col(text, o))
}

/// Byte offset of the first `"field": "value"` at or after byte `from`.
pub fn find_field(text: &str, field: &str, value: &str, from: usize) -> Option<usize> {
    let key = serde_json::to_string(field).ok()?;
    let val = serde_json::to_string(value).ok()?;
    let mut start = from;
    while let Some(i) = text.get(start..)?.find(&key) {
        let at = start + i;
        let rest = text[at + key.len()..].trim_start();
        if let Some(rest) = rest.strip_prefix(':') {
            if rest.trim_start().starts_with(&val) {
                return Some(at);
            }
        }
        start = at + key.len();
    }
    None
}

/// Position of the first occurrence of `value` as a JSON string in `text`.
pub fn locate_string(text: &str, value: &str) -> Option<(usize, usize)> {
    let val = serde_json::to_string(value).ok()?;
    text.find(&val).map(|i| line_col(text, i))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn malformed_json_has_line_and_column() {
        let e =
            Document::parse("{\n  \"format\": \"floe-graph\",\n  \"version\": 1,\n  nodes: []\n}")
                .unwrap_err();
        assert_eq!(e.kind, ErrorKind::MalformedJson);
        assert_eq!(e.pos, Some((4, 3)));
    }

    #[test]
    fn index_agrees_with_search() {
        let t = "{\n \"nodes\": [\n  {\"id\": \"a\", \"t\": \"é\"},\n  {\"id\" : \"b\"}, {\"id\": \"b\"}]}";
        let idx = SourceIndex::new(t);
        assert_eq!(idx.field("id", "b", 0), locate_field(t, "id", "b"));
        assert_eq!(idx.field("id", "b", 1), Some((4, 18)));
        assert_eq!(idx.string("a"), locate_string(t, "a"));
        assert_eq!(idx.field("id", "a", 0), Some((3, 4)));
        assert_eq!(idx.string("é"), Some((3, 20)));
        SourceIndex::new("\"unterminated \\");
    }

    #[test]
    fn fields_are_located() {
        let t = "{\n \"nodes\": [\n  {\"id\": \"a\"},\n  {\"id\" : \"b\"}]}";
        assert_eq!(locate_field(t, "id", "b"), Some((4, 4)));
        assert_eq!(locate_string(t, "a"), Some((3, 10)));
        assert_eq!(split_endpoint("x.y.z"), Some(("x.y", "z")));
        assert_eq!(split_endpoint("x."), None);
    }
}

/// Positions of the strings of a document, found in one pass: where `"key": "value"` pairs
/// and string values occur. Locating every node and connection of a large graph this way is
/// linear in the text, where searching the text per node would be quadratic.
#[derive(Debug, Default)]
pub struct SourceIndex {
    fields: std::collections::HashMap<(String, String), Vec<(usize, usize)>>,
    strings: std::collections::HashMap<String, (usize, usize)>,
}

impl SourceIndex {
    /// Scans `text` (which need not be valid JSON).
    pub fn new(text: &str) -> Self {
        let mut idx = SourceIndex::default();
        let bytes = text.as_bytes();
        let (mut line, mut col) = (1usize, 1usize);
        let mut i = 0;
        let mut last_sig = 0u8;
        let mut pending_key: Option<(String, (usize, usize))> = None;
        while i < bytes.len() {
            let b = bytes[i];
            if b == b'"' {
                let start = i;
                let pos = (line, col);
                let mut j = i + 1;
                while j < bytes.len() && bytes[j] != b'"' {
                    j += if bytes[j] == b'\\' { 2 } else { 1 };
                }
                let end = j.min(bytes.len() - 1);
                let raw = text.get(start..=end).unwrap_or("");
                let value: String =
                    serde_json::from_str(raw).unwrap_or_else(|_| raw.trim_matches('"').to_string());
                // Advance line/column over the string (strings hold no raw newlines in JSON).
                let consumed = text.get(start..=end).map_or(1, |s| s.chars().count());
                col += consumed;
                i = end + 1;
                let next = bytes[i.min(bytes.len())..]
                    .iter()
                    .find(|c| !c.is_ascii_whitespace())
                    .copied();
                if last_sig == b':' {
                    if let Some((k, kpos)) = pending_key.take() {
                        idx.fields.entry((k, value.clone())).or_default().push(kpos);
                    }
                }
                idx.strings.entry(value.clone()).or_insert(pos);
                pending_key = (next == Some(b':')).then_some((value, pos));
                last_sig = b'"';
                continue;
            }
            if b == b'\n' {
                line += 1;
                col = 1;
            } else if (b & 0xC0) != 0x80 {
                col += 1;
            }
            if !b.is_ascii_whitespace() {
                last_sig = b;
            }
            i += 1;
        }
        idx
    }

    /// Position of the `nth` (0-based) `"field": "value"` pair.
    pub fn field(&self, field: &str, value: &str, nth: usize) -> Option<(usize, usize)> {
        self.fields
            .get(&(field.to_string(), value.to_string()))?
            .get(nth)
            .copied()
    }

    /// Position of the first string equal to `value`.
    pub fn string(&self, value: &str) -> Option<(usize, usize)> {
        self.strings.get(value).copied()
    }
}
