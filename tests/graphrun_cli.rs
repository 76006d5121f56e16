//! graphrun end to end: the example graphs check and run, outputs and the profile manifest are
//! written, errors exit non-zero with one message each, and docs/nodes.md is the generated
//! reference.

use std::path::{Path, PathBuf};

mod common;
use common::{graphrun, text, ROOT};

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("floe_cli_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn every_example_graph_checks() {
    let mut n = 0;
    for e in std::fs::read_dir(Path::new(ROOT).join("graphs"))
        .unwrap()
        .flatten()
        .filter(|e| e.path().extension().is_some_and(|x| x == "json"))
    {
        let p = e.path();
        let out = graphrun(&["check", p.to_str().unwrap()]);
        assert!(
            out.status.success(),
            "{}: {}",
            p.display(),
            text(&out.stderr)
        );
        assert!(text(&out.stdout).contains("is valid"));
        n += 1;
    }
    assert!(n >= 2);
}

#[test]
fn every_example_graph_runs_with_no_lua_warning() {
    let mut n = 0;
    for e in std::fs::read_dir(Path::new(ROOT).join("graphs"))
        .unwrap()
        .flatten()
        .filter(|e| e.path().extension().is_some_and(|x| x == "json"))
    {
        let p = e.path();
        let stem = p.file_stem().unwrap().to_string_lossy().into_owned();
        let dir = temp(&format!("all_{stem}"));
        // The first two frames: enough to run every node of every scene (the liquid scenes
        // take minutes in full).
        let out = graphrun(&[
            "run",
            p.to_str().unwrap(),
            "--frames",
            "0..1",
            "--out",
            dir.to_str().unwrap(),
            "--quiet",
        ]);
        assert!(
            out.status.success(),
            "{}: {}",
            p.display(),
            text(&out.stderr)
        );
        assert!(
            !text(&out.stderr).contains("warning"),
            "{}: {}",
            p.display(),
            text(&out.stderr)
        );
        let written = std::fs::read_dir(&dir).map_or(0, |d| d.count());
        assert!(written > 0, "{}: no output written", p.display());
        let _ = std::fs::remove_dir_all(&dir);
        n += 1;
    }
    assert!(n >= 5);
}

#[test]
fn run_writes_frames_and_a_manifest() {
    let dir = temp("run");
    let out = graphrun(&[
        "run",
        "graphs/bouncing_ball.json",
        "--frames",
        "0..9",
        "--out",
        dir.to_str().unwrap(),
        "--profile",
        "--threads",
        "2",
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stdout = text(&out.stdout);
    assert_eq!(
        stdout.lines().filter(|l| l.starts_with("frame ")).count(),
        10,
        "{stdout}"
    );
    for f in 0..10 {
        assert!(dir.join(format!("position.{f:04}.json")).is_file());
        assert!(dir.join(format!("heights.{f:04}.json")).is_file());
    }
    let stray: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(stray.is_empty(), "temporary files left: {stray:?}");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["frames"].as_array().unwrap().len(), 10);
    assert_eq!(m["floe_version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(m["graph_hash"].as_str().unwrap().len(), 16);
    let f1 = &m["frames"][1]["nodes"];
    let dt = f1
        .as_array()
        .unwrap()
        .iter()
        .find(|n| n["id"] == "dt")
        .unwrap();
    assert_eq!(dt["cache_hit"], true, "static node reused on frame 1");
    assert!(
        text(&out.stderr).contains("mean µs"),
        "profile table printed"
    );

    // The same run on one thread gives the same hashes.
    let dir1 = temp("run1");
    let out = graphrun(&[
        "run",
        "graphs/bouncing_ball.json",
        "--frames",
        "0..9",
        "--out",
        dir1.to_str().unwrap(),
        "--profile",
        "--threads",
        "1",
        "--quiet",
    ]);
    assert!(out.status.success());
    assert!(text(&out.stdout).is_empty(), "--quiet prints nothing");
    let m1: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir1.join("manifest.json")).unwrap())
            .unwrap();
    let hashes = |m: &serde_json::Value| -> Vec<serde_json::Value> {
        // Writers return their path, which names the output folder: leave them out.
        m["frames"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|f| f["nodes"].as_array().unwrap().iter())
            .filter(|n| !n["type"].as_str().unwrap().starts_with("io."))
            .map(|n| n["hashes"].clone())
            .collect()
    };
    assert!(
        hashes(&m) == hashes(&m1),
        "value hashes differ between 1 and 2 threads"
    );
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&dir1);
}

#[test]
fn set_and_terminal_select_what_runs() {
    let dir = temp("set");
    let out = graphrun(&[
        "run",
        "graphs/integrate.json",
        "--frames",
        "3",
        "--out",
        dir.to_str().unwrap(),
        "--set",
        "speed.value=0",
        "--terminal",
        "integral",
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert_eq!(text(&out.stdout).trim(), "frame 3: integral=0.0");
    assert!(
        !dir.exists(),
        "the writer ran although its terminal was not requested"
    );
}

#[test]
fn bad_documents_exit_non_zero_with_one_message_per_error() {
    let dir = temp("bad");
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.json");
    std::fs::write(
        &bad,
        r#"{"format": "floe-graph", "version": 1,
  "nodes": [
    {"id": "a", "type": "math.ad"},
    {"id": "b", "type": "const.int", "params": {"value": "x"}}
  ]}"#,
    )
    .unwrap();
    let out = graphrun(&["check", bad.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    let err = text(&out.stderr);
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 3, "{err}");
    assert!(
        lines[0].starts_with("error[unknown-node-type]:") && lines[0].contains("bad.json:3:"),
        "{err}"
    );
    assert!(lines[1].starts_with("error[bad-parameter]:"), "{err}");
    assert_eq!(lines[2], "2 errors");

    std::fs::write(&bad, "{\"format\": \"floe-graph\",\n  \"version\": 1,,}").unwrap();
    let out = graphrun(&["run", bad.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        text(&out.stderr).contains("bad.json:2:16"),
        "{}",
        text(&out.stderr)
    );

    let out = graphrun(&["run", "graphs/integrate.json", "--frames", "5..2"]);
    assert_eq!(out.status.code(), Some(1));
    let out = graphrun(&["run", "no/such/graph.json"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(text(&out.stderr).starts_with("error[io]:"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn nodes_and_dot() {
    let out = graphrun(&["nodes", "motion.bounce_step"]);
    assert!(out.status.success());
    assert!(
        text(&out.stdout).contains("| `restitution` | `float` | `0.8` | [0, 1] |"),
        "{}",
        text(&out.stdout)
    );
    let out = graphrun(&["nodes", "math.ad"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(text(&out.stderr).contains("did you mean \"math.add\""));
    let out = graphrun(&["dot", "graphs/integrate.json"]);
    assert!(out.status.success());
    let dot = text(&out.stdout);
    assert!(
        dot.starts_with("digraph floe {") && dot.contains("style=dashed"),
        "{dot}"
    );
}

#[test]
fn docs_nodes_md_is_the_generated_reference() {
    let out = graphrun(&["nodes"]);
    assert!(out.status.success());
    let committed = std::fs::read_to_string(Path::new(ROOT).join("docs/nodes.md")).unwrap();
    assert!(
        committed == text(&out.stdout),
        "docs/nodes.md is stale: regenerate with `cargo run --release --bin graphrun -- nodes > docs/nodes.md`"
    );
}
