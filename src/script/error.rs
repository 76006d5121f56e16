//! Errors of Lua nodes: every variant names the file, and the line and node where known.

use std::fmt;

/// An error from loading, validating or running a Lua node. It fails that node only.
#[derive(Clone, Debug, PartialEq)]
pub enum ScriptError {
    /// The file could not be read.
    Io { file: String, message: String },
    /// The Luau compiler rejected the file.
    Syntax {
        file: String,
        line: Option<u32>,
        message: String,
    },
    /// The file ran but its node description is wrong (missing field, unknown type name,
    /// default outside the range, ...).
    Declaration {
        file: String,
        line: Option<u32>,
        message: String,
    },
    /// A Lua error while running the node (including a kernel returning the wrong values).
    Runtime {
        node: String,
        file: String,
        line: Option<u32>,
        message: String,
    },
    /// The instruction budget of one call ran out: a runaway loop.
    Budget {
        node: String,
        file: String,
        line: Option<u32>,
        budget: u64,
    },
    /// The state's memory limit was reached: an allocation bomb.
    Memory {
        node: String,
        file: String,
        limit: usize,
    },
    /// A value handed to the node or returned by it does not match the declared port.
    Port {
        node: String,
        file: String,
        port: String,
        message: String,
    },
    /// Kernel inputs of different lengths.
    Length {
        node: String,
        file: String,
        message: String,
    },
}

impl ScriptError {
    /// The file the error is in.
    pub fn file(&self) -> &str {
        match self {
            ScriptError::Io { file, .. }
            | ScriptError::Syntax { file, .. }
            | ScriptError::Declaration { file, .. }
            | ScriptError::Runtime { file, .. }
            | ScriptError::Budget { file, .. }
            | ScriptError::Memory { file, .. }
            | ScriptError::Port { file, .. }
            | ScriptError::Length { file, .. } => file,
        }
    }

    /// The line in [`ScriptError::file`], where known.
    pub fn line(&self) -> Option<u32> {
        match self {
            ScriptError::Syntax { line, .. }
            | ScriptError::Declaration { line, .. }
            | ScriptError::Runtime { line, .. }
            | ScriptError::Budget { line, .. } => *line,
            _ => None,
        }
    }
}

fn at(file: &str, line: &Option<u32>) -> String {
    match line {
        Some(l) => format!("{file}:{l}"),
        None => file.to_string(),
    }
}

/// Luau starts its messages with `file:line: `; shown once, in front, not twice.
fn unprefixed<'a>(message: &'a str, here: &str) -> &'a str {
    message
        .strip_prefix(here)
        .and_then(|m| m.strip_prefix(": "))
        .unwrap_or(message)
}

impl fmt::Display for ScriptError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ScriptError::Io { file, message } => {
                write!(f, "{file}: cannot read Lua node: {message}")
            }
            ScriptError::Syntax {
                file,
                line,
                message,
            } => {
                let here = at(file, line);
                write!(f, "{here}: syntax error: {}", unprefixed(message, &here))
            }
            ScriptError::Declaration {
                file,
                line,
                message,
            } => {
                write!(f, "{}: bad node declaration: {message}", at(file, line))
            }
            ScriptError::Runtime {
                node,
                file,
                line,
                message,
            } => {
                let here = at(file, line);
                write!(f, "{here}: node '{node}': {}", unprefixed(message, &here))
            }
            ScriptError::Budget {
                node,
                file,
                line,
                budget,
            } => write!(
                f,
                "{}: node '{node}': instruction budget of {budget} exceeded (runaway loop?)",
                at(file, line)
            ),
            ScriptError::Memory { node, file, limit } => write!(
                f,
                "{file}: node '{node}': memory limit of {} MiB reached",
                limit / (1024 * 1024)
            ),
            ScriptError::Port {
                node,
                file,
                port,
                message,
            } => {
                write!(f, "{file}: node '{node}', port '{port}': {message}")
            }
            ScriptError::Length {
                node,
                file,
                message,
            } => write!(f, "{file}: node '{node}': {message}"),
        }
    }
}

impl std::error::Error for ScriptError {}

/// Finds `file:LINE:` in a Lua error message; Luau prefixes runtime and syntax errors this way.
pub(crate) fn line_in(message: &str, file: &str) -> Option<u32> {
    let pat = format!("{file}:");
    let mut rest = message;
    while let Some(i) = rest.find(&pat) {
        let after = &rest[i + pat.len()..];
        let digits: String = after.chars().take_while(|c| c.is_ascii_digit()).collect();
        if !digits.is_empty() && after[digits.len()..].starts_with(':') {
            return digits.parse().ok();
        }
        rest = &rest[i + pat.len()..];
    }
    None
}

/// The first line of a Lua error message without mlua's "runtime error: " prefix and without
/// the traceback.
pub(crate) fn headline(message: &str) -> String {
    let first = message.lines().next().unwrap_or("").trim();
    let first = first
        .strip_prefix("runtime error: ")
        .or_else(|| first.strip_prefix("syntax error: "))
        .unwrap_or(first);
    first.to_string()
}
