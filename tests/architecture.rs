//! The import rule of ARCHITECTURE.md, checked on the source: lower layers never import higher
//! ones (`math ← tree ← {sparse, levelset, particles} ← pde ← flip`; `mesh, io ← tree,
//! levelset`; `graph` knows no core module; `script ← graph`; `ops` may use everything).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// Modules each module may import (besides itself).
fn allowed(module: &str) -> Option<&'static [&'static str]> {
    Some(match module {
        "math" => &[],
        "tree" => &["math"],
        "sparse" | "levelset" | "particles" => &["math", "tree", "sparse"],
        "pde" => &["math", "tree", "sparse", "levelset", "particles"],
        "flip" => &[
            "math",
            "tree",
            "sparse",
            "levelset",
            "particles",
            "pde",
            "mesh",
            "io",
        ],
        "mesh" => &["math", "tree", "levelset", "io"],
        "io" => &["math", "tree", "levelset", "mesh"],
        "graph" => &[],
        "script" => &["graph", "math"],
        "ops" => return None,
        _ => return Some(&[]),
    })
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// Top-level module names after each `crate::` in a line of code (`crate::a::b`,
/// `crate::{a, b::c}`).
fn crate_imports(code: &str) -> Vec<String> {
    let mut found = Vec::new();
    let mut rest = code;
    while let Some(at) = rest.find("crate::") {
        rest = &rest[at + "crate::".len()..];
        if let Some(group) = rest.strip_prefix('{') {
            let mut depth = 0;
            let mut item = String::new();
            for c in group.chars() {
                match c {
                    '{' => depth += 1,
                    '}' if depth == 0 => break,
                    '}' => depth -= 1,
                    ',' if depth == 0 => {
                        found.push(std::mem::take(&mut item));
                        continue;
                    }
                    _ => {}
                }
                item.push(c);
            }
            found.push(item);
        } else {
            found.push(rest.to_string());
        }
    }
    found
        .into_iter()
        .map(|s| {
            s.trim()
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect::<String>()
        })
        .filter(|s| !s.is_empty())
        .collect()
}

#[test]
fn lower_layers_never_import_higher_ones() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut violations = Vec::new();
    let mut modules = BTreeSet::new();
    for f in &files {
        let rel = f.strip_prefix(&src).unwrap();
        let first = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy();
        let module = first.trim_end_matches(".rs").to_string();
        if module == "lib" || module == "bin" {
            continue;
        }
        modules.insert(module.clone());
        let Some(ok) = allowed(&module) else { continue };
        for (i, line) in std::fs::read_to_string(f).unwrap().lines().enumerate() {
            let code = line.trim_start();
            if code.starts_with("//") {
                continue;
            }
            for m in crate_imports(code) {
                if m != module && !ok.contains(&m.as_str()) {
                    violations.push(format!("{}:{}: {module} imports {m}", rel.display(), i + 1));
                }
            }
        }
    }
    assert!(violations.is_empty(), "{}", violations.join("\n"));
    for m in ["math", "tree", "graph", "ops", "sparse", "script"] {
        assert!(modules.contains(m), "module {m} not found in {modules:?}");
    }
}

#[test]
fn the_import_scanner_sees_grouped_and_plain_paths() {
    assert_eq!(
        crate_imports("use crate::{math::DVec3, tree::{TileTree, TileId}};"),
        ["math", "tree"]
    );
    assert_eq!(
        crate_imports("let x = crate::graph::Value::Bool(true);"),
        ["graph"]
    );
    assert!(crate_imports("use super::Op;").is_empty());
}
