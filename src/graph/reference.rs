//! The node reference, generated from the registry (`graphrun nodes`, docs/nodes.md).
//!
//! ```
//! let mut reg = floe::graph::Registry::new();
//! floe::ops::register_builtins(&mut reg);
//! let md = floe::graph::reference_markdown(&reg);
//! assert!(md.contains("### `math.add`"));
//! ```

use std::collections::BTreeMap;
use std::fmt::Write as _;

use super::registry::{Entry, Registry};
use super::spec::{NodeSpec, PortSpec};

fn port_row(s: &mut String, p: &PortSpec) {
    let default = match &p.default {
        Some(v) => format!("`{}`", v.to_plain_json()),
        None if p.required => "required".to_string(),
        None if matches!(p.ty, super::types::PortType::Engine(_)) => "optional".to_string(),
        None => "—".to_string(),
    };
    let range = p
        .range
        .map_or("—".to_string(), |(lo, hi)| format!("[{lo}, {hi}]"));
    let _ = writeln!(
        s,
        "| `{}` | `{}` | {default} | {range} | {} |",
        p.name,
        p.ty,
        p.doc.replace('|', "\\|")
    );
}

fn table(s: &mut String, title: &str, ports: &[PortSpec], with_default: bool) {
    if ports.is_empty() {
        return;
    }
    let _ = writeln!(s, "\n{title}:\n");
    if with_default {
        s.push_str("| name | type | default | range | doc |\n| --- | --- | --- | --- | --- |\n");
        for p in ports {
            port_row(s, p);
        }
    } else {
        s.push_str("| name | type | doc |\n| --- | --- | --- |\n");
        for p in ports {
            let _ = writeln!(
                s,
                "| `{}` | `{}` | {} |",
                p.name,
                p.ty,
                p.doc.replace('|', "\\|")
            );
        }
    }
}

/// One node type's reference section in Markdown.
pub fn node_markdown(spec: &NodeSpec, kind: &str) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "### `{}`\n", spec.name);
    let mut flags = vec![kind.to_string()];
    if spec.side_effect {
        flags.push("side effect (runs only for a requested terminal, every frame)".into());
    }
    if spec.time_dependent {
        flags.push("reads frame/time".into());
    }
    let _ = writeln!(s, "{} *({})*", spec.doc, flags.join("; "));
    table(&mut s, "Inputs", &spec.inputs, true);
    table(&mut s, "Parameters", &spec.params, true);
    table(&mut s, "Outputs", &spec.outputs, false);
    s
}

fn kind(e: &Entry) -> &'static str {
    match e {
        Entry::Op(_) => "operator",
        Entry::Compound(_) => "compound",
    }
}

/// The whole reference, grouped by category.
pub fn reference_markdown(reg: &Registry) -> String {
    let mut by_cat: BTreeMap<&str, Vec<&Entry>> = BTreeMap::new();
    for e in reg.entries() {
        by_cat
            .entry(e.spec().category.as_str())
            .or_default()
            .push(e);
    }
    let mut s = String::from(
        "# Node reference\n\nGenerated from the registry by `graphrun nodes` (built-in operators, the Lua nodes in `lua/` and the \
         compounds in `nodes/`); do not edit by hand. Any input can also be given a literal value in a \
         node's `\"params\"`. Port types and implicit conversions: docs/graph-format.md.\n",
    );
    for (cat, entries) in &by_cat {
        let _ = writeln!(s, "\n## {cat}\n");
        for e in entries {
            s.push_str(&node_markdown(e.spec(), kind(e)));
            s.push('\n');
        }
    }
    while s.ends_with("\n\n") {
        s.pop();
    }
    s
}
