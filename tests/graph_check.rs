//! `check`: every error kind, with node, port and position; all errors collected; no document
//! can make the compiler panic (mutation fuzzing of the example graphs).

use floe::graph::{compile_str, ErrorKind, GraphError, Registry};

fn registry() -> Registry {
    let mut reg = Registry::new();
    floe::ops::register_builtins(&mut reg);
    let errors = reg.load_compounds(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/nodes"
    )));
    assert!(errors.is_empty(), "{errors:?}");
    reg
}

fn errors_of(text: &str) -> Vec<GraphError> {
    match compile_str(text, None, &registry()) {
        Ok(_) => panic!("expected errors for\n{text}"),
        Err(e) => e,
    }
}

fn only(text: &str, kind: ErrorKind) -> GraphError {
    let errs = errors_of(text);
    assert_eq!(errs.len(), 1, "{errs:#?}");
    assert_eq!(errs[0].kind, kind, "{}", errs[0]);
    errs[0].clone()
}

fn graph(nodes: &str, connections: &str) -> String {
    format!(
        "{{\"format\": \"floe-graph\", \"version\": 1,\n\"nodes\": [\n{nodes}\n],\n\"connections\": [{connections}]}}"
    )
}

#[test]
fn malformed_json_reports_line_and_column() {
    let e = only("{\"format\": \"floe-graph\",\n \"version\": 1,\n \"nodes\": [\n  {\"id\": \"a\" \"type\": \"x\"}]}", ErrorKind::MalformedJson);
    assert_eq!(e.pos, Some((4, 14)), "{e}");
    let e = only(
        "{\"format\": \"floe-graph\", \"version\": 1, \"nodez\": []}",
        ErrorKind::MalformedJson,
    );
    assert!(e.message.contains("nodez"), "{e}");
}

#[test]
fn unsupported_version() {
    only(
        "{\"format\": \"floe-graph\", \"version\": 7}",
        ErrorKind::UnsupportedVersion,
    );
    only(
        "{\"format\": \"other\", \"version\": 1}",
        ErrorKind::UnsupportedVersion,
    );
}

#[test]
fn unknown_node_type_suggests_the_nearest_name() {
    let e = only(
        &graph("{\"id\": \"s\", \"type\": \"math.ad\"}", ""),
        ErrorKind::UnknownNodeType,
    );
    assert!(e.message.contains("did you mean \"math.add\""), "{e}");
    assert_eq!(e.node.as_deref(), Some("s"));
    assert_eq!(e.pos, Some((3, 2)));
}

#[test]
fn duplicate_id() {
    let e = only(
        &graph(
            "{\"id\": \"a\", \"type\": \"const.float\"},\n{\"id\": \"a\", \"type\": \"const.int\"}",
            "",
        ),
        ErrorKind::DuplicateId,
    );
    assert_eq!(e.pos, Some((4, 2)), "points at the second declaration: {e}");
    only(
        &graph("{\"id\": \"a.b\", \"type\": \"const.float\"}", ""),
        ErrorKind::DuplicateId,
    );
}

#[test]
fn unknown_node_and_bad_endpoint() {
    let e = only(
        &graph(
            "{\"id\": \"one\", \"type\": \"math.neg\"}",
            "{\"from\": \"onee.out\", \"to\": \"one.x\"}",
        ),
        ErrorKind::UnknownNode,
    );
    assert!(e.message.contains("did you mean \"one\""), "{e}");
    only(
        &graph(
            "{\"id\": \"one\", \"type\": \"math.neg\"}",
            "{\"from\": \"one\", \"to\": \"one.x\"}",
        ),
        ErrorKind::BadEndpoint,
    );
}

#[test]
fn unknown_port_names_the_ports_that_exist() {
    let e = only(
        &graph(
            "{\"id\": \"a\", \"type\": \"const.float\"},\n{\"id\": \"b\", \"type\": \"math.add\"}",
            "{\"from\": \"a.out\", \"to\": \"b.c\"}",
        ),
        ErrorKind::UnknownPort,
    );
    assert_eq!(
        (e.node.as_deref(), e.port.as_deref()),
        (Some("b"), Some("c"))
    );
    assert!(e.message.contains("inputs: a, b"), "{e}");
    assert!(e.pos.is_some());
}

#[test]
fn type_mismatch_names_both_types() {
    let e = only(
        &graph(
            "{\"id\": \"s\", \"type\": \"const.string\"},\n{\"id\": \"b\", \"type\": \"math.add\"}",
            "{\"from\": \"s.out\", \"to\": \"b.a\"}",
        ),
        ErrorKind::TypeMismatch,
    );
    assert!(
        e.message.contains("(string)") && e.message.contains("(float)"),
        "{e}"
    );
    // float → int does not convert silently; int → float does.
    only(
        &graph(
            "{\"id\": \"f\", \"type\": \"const.float\"},\n{\"id\": \"i\", \"type\": \"int.add\"}",
            "{\"from\": \"f.out\", \"to\": \"i.a\"}",
        ),
        ErrorKind::TypeMismatch,
    );
    compile_str(
        &graph(
            "{\"id\": \"i\", \"type\": \"const.int\"},\n{\"id\": \"f\", \"type\": \"math.add\"}",
            "{\"from\": \"i.out\", \"to\": \"f.a\"}",
        ),
        None,
        &registry(),
    )
    .unwrap();
}

#[test]
fn missing_required_input() {
    let e = only(
        &graph("{\"id\": \"w\", \"type\": \"io.write_text\"}", ""),
        ErrorKind::MissingInput,
    );
    assert_eq!(
        (e.node.as_deref(), e.port.as_deref()),
        (Some("w"), Some("text"))
    );
}

#[test]
fn input_connected_twice_or_connected_and_set() {
    let e = only(
        &graph(
            "{\"id\": \"a\", \"type\": \"const.float\"},\n{\"id\": \"b\", \"type\": \"math.neg\", \"params\": {\"x\": 2}}",
            "{\"from\": \"a.out\", \"to\": \"b.x\"}",
        ),
        ErrorKind::InputConflict,
    );
    assert!(
        e.message.contains("a literal value") && e.message.contains("a.out"),
        "{e}"
    );
}

#[test]
fn parameters_of_wrong_type_unknown_or_out_of_range() {
    let e = only(
        &graph(
            "{\"id\": \"c\", \"type\": \"const.int\", \"params\": {\"value\": \"three\"}}",
            "",
        ),
        ErrorKind::BadParameter,
    );
    assert!(e.message.contains("expected int, got a string"), "{e}");
    assert_eq!(e.port.as_deref(), Some("value"));
    let e = only(
        &graph(
            "{\"id\": \"c\", \"type\": \"const.int\", \"params\": {\"valeu\": 3}}",
            "",
        ),
        ErrorKind::UnknownParameter,
    );
    assert!(e.message.contains("did you mean \"value\""), "{e}");
    let e = only(
        &graph(
            "{\"id\": \"b\", \"type\": \"motion.bounce_step\", \"params\": {\"restitution\": 1.5}}",
            "",
        ),
        ErrorKind::OutOfRange,
    );
    assert_eq!(e.port.as_deref(), Some("restitution"));
    assert!(e.message.contains("[0, 1]"), "{e}");
    let e = only(
        &graph("{\"id\": \"c\", \"type\": \"const.float\", \"params\": {\"value\": {\"keyframes\": [[5, 1], [2, 0]]}}}", ""),
        ErrorKind::BadParameter,
    );
    assert!(e.message.contains("increase"), "{e}");
}

#[test]
fn cycle_names_the_nodes_on_it() {
    let e = only(
        &graph(
            "{\"id\": \"a\", \"type\": \"math.neg\"},\n{\"id\": \"b\", \"type\": \"math.neg\"},\n{\"id\": \"c\", \"type\": \"math.neg\"},\n{\"id\": \"d\", \"type\": \"const.float\"}",
            "{\"from\": \"a.out\", \"to\": \"b.x\"}, {\"from\": \"b.out\", \"to\": \"c.x\"}, {\"from\": \"c.out\", \"to\": \"a.x\"}",
        ),
        ErrorKind::Cycle,
    );
    assert!(e.message.contains("a, b, c"), "{e}");
    assert!(!e.message.contains(" d"), "{e}");
}

#[test]
fn unknown_terminal_in_document() {
    let text = "{\"format\": \"floe-graph\", \"version\": 1, \"nodes\": [{\"id\": \"a\", \"type\": \"const.float\"}], \"terminals\": {\"x\": \"b.out\"}}";
    only(text, ErrorKind::UnknownNode);
    let text = "{\"format\": \"floe-graph\", \"version\": 1, \"nodes\": [{\"id\": \"a\", \"type\": \"const.float\"}], \"terminals\": {\"x\": \"a.result\"}}";
    only(text, ErrorKind::UnknownPort);
}

#[test]
fn feedback_errors() {
    // Type mismatch on a feedback, and a feedback into an input with no default and no initial.
    let text = "{\"format\": \"floe-graph\", \"version\": 1, \"nodes\": [{\"id\": \"s\", \"type\": \"const.string\"}, {\"id\": \"n\", \"type\": \"math.neg\"}, {\"id\": \"w\", \"type\": \"switch.float\", \"params\": {\"on_true\": 1}}], \"feedback\": [{\"from\": \"s.out\", \"to\": \"n.x\"}, {\"from\": \"w.out\", \"to\": \"w.on_false\"}]}";
    let errs = errors_of(text);
    let kinds: Vec<ErrorKind> = errs.iter().map(|e| e.kind).collect();
    assert_eq!(
        kinds,
        [ErrorKind::TypeMismatch, ErrorKind::MissingInput],
        "{errs:#?}"
    );
}

#[test]
fn all_errors_are_reported_together() {
    let text = graph(
        "{\"id\": \"a\", \"type\": \"math.ad\"},\n{\"id\": \"b\", \"type\": \"const.int\", \"params\": {\"value\": 1.5}},\n{\"id\": \"c\", \"type\": \"math.neg\"},\n{\"id\": \"c\", \"type\": \"math.neg\"}",
        "{\"from\": \"b.out\", \"to\": \"c.y\"}",
    );
    let errs = errors_of(&text);
    let mut kinds: Vec<&str> = errs.iter().map(|e| e.kind.name()).collect();
    kinds.sort_unstable();
    assert_eq!(
        kinds,
        [
            "bad-parameter",
            "duplicate-id",
            "unknown-node-type",
            "unknown-port"
        ],
        "{errs:#?}"
    );
    for e in &errs {
        assert!(e.pos.is_some(), "no position: {e}");
    }
}

#[test]
fn compounds_report_errors_in_their_own_file() {
    let mut reg = registry();
    let bad = r#"{"format": "floe-graph", "version": 1,
      "compound": {"type": "test.bad", "inputs": [{"name": "x", "type": "float", "to": ["n.nope"]}],
                   "outputs": [{"name": "out", "type": "float", "from": "n.out"}]},
      "nodes": [{"id": "n", "type": "math.neg"}]}"#;
    reg.register_compound(bad, std::path::Path::new("nodes/test/bad.json"))
        .unwrap();
    let errs = compile_str(
        &graph("{\"id\": \"user\", \"type\": \"test.bad\"}", ""),
        None,
        &reg,
    )
    .unwrap_err();
    assert_eq!(errs.len(), 1, "{errs:#?}");
    assert_eq!(errs[0].kind, ErrorKind::UnknownPort);
    assert_eq!(
        errs[0].file.as_deref(),
        Some(std::path::Path::new("nodes/test/bad.json"))
    );
    assert_eq!(errs[0].node.as_deref(), Some("user/n"));

    // A compound that contains itself.
    let selfish = r#"{"format": "floe-graph", "version": 1,
      "compound": {"type": "test.loop", "outputs": [{"name": "out", "type": "float", "from": "me.out"}]},
      "nodes": [{"id": "me", "type": "test.loop"}]}"#;
    reg.register_compound(selfish, std::path::Path::new("loop.json"))
        .unwrap();
    let errs = compile_str(
        &graph("{\"id\": \"l\", \"type\": \"test.loop\"}", ""),
        None,
        &reg,
    )
    .unwrap_err();
    assert!(
        errs.iter().any(|e| e.kind == ErrorKind::BadCompound),
        "{errs:#?}"
    );

    // Registering a name twice.
    let errs = reg
        .register_compound(selfish, std::path::Path::new("loop2.json"))
        .unwrap_err();
    assert_eq!(errs[0].kind, ErrorKind::DuplicateType);
}

/// Deterministic xorshift, so that a failure is reproducible.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

#[test]
fn mutated_documents_never_panic() {
    let reg = registry();
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/graphs");
    let mut seeds: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .filter(|e| e.path().extension().is_some_and(|x| x == "json"))
        .map(|e| std::fs::read_to_string(e.path()).unwrap())
        .collect();
    seeds.sort();
    assert!(seeds.len() >= 2);
    let tokens = [
        "{", "}", "[", "]", ",", ":", "\"", "0", "-1e999", "null", "true", "\"x.y\"", "\"a\"",
        "1.5", "[]", "{}",
    ];
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    let out = std::env::temp_dir().join(format!("floe_fuzz_{}", std::process::id()));
    let mut compiled = 0;
    // Every compiling mutation compiles; the first few of each scene also run two frames
    // (running all of them took over 17 minutes of CI on the liquid scenes, and most are
    // numbers changed in the same places).
    const RUNS_PER_SCENE: usize = 2;
    let mut runs = vec![0usize; seeds.len()];
    for round in 0..3000 {
        let scene = round % seeds.len();
        let mut text: Vec<char> = seeds[scene].chars().collect();
        for _ in 0..1 + rng.below(4) {
            let at = rng.below(text.len());
            match rng.below(4) {
                0 => {
                    text.remove(at);
                }
                1 => {
                    let t = tokens[rng.below(tokens.len())];
                    for (k, c) in t.chars().enumerate() {
                        text.insert(at + k, c);
                    }
                }
                2 => text.truncate(at),
                _ => {
                    // Swap two spans of one char: mixes up ids, types and endpoints.
                    let other = rng.below(text.len());
                    text.swap(at, other);
                }
            }
            if text.is_empty() {
                break;
            }
        }
        let s: String = text.into_iter().collect();
        if let Ok(plan) = compile_str(&s, None, &reg) {
            compiled += 1;
            if runs[scene] == RUNS_PER_SCENE {
                continue;
            }
            runs[scene] += 1;
            // What compiles must also run without panicking (errors are fine).
            let opts = floe::graph::ExecOptions {
                out_dir: out.clone(),
                ..Default::default()
            };
            if let Ok(mut ex) = floe::graph::Executor::new(&plan, opts) {
                for f in 0..2 {
                    if ex.run_frame(f).is_err() {
                        break;
                    }
                }
            }
        }
    }
    let _ = std::fs::remove_dir_all(&out);
    eprintln!(
        "{compiled} of 3000 mutated documents compiled, {} ran",
        runs.iter().sum::<usize>()
    );
    // Some mutations keep the graph valid (changed numbers); most are rejected.
    assert!(compiled < 3000);
}

#[test]
fn structurally_mutated_documents_never_panic() {
    // Replace JSON values at random places with values of other shapes.
    let reg = registry();
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/graphs/bouncing_ball.json"
    ))
    .unwrap();
    let base: serde_json::Value = serde_json::from_str(&text).unwrap();
    let replacements = [
        serde_json::json!(null),
        serde_json::json!(-3),
        serde_json::json!(1e300),
        serde_json::json!("ball.position"),
        serde_json::json!([1, 2]),
        serde_json::json!({"keyframes": [[0, 1], [3, "x"]]}),
        serde_json::json!({"keyframes": []}),
        serde_json::json!([]),
        serde_json::json!("motion.bounce_step"),
    ];
    let mut rng = Rng(42);
    fn paths(v: &serde_json::Value, prefix: String, out: &mut Vec<String>) {
        out.push(prefix.clone());
        match v {
            serde_json::Value::Object(m) => {
                for (k, x) in m {
                    paths(
                        x,
                        format!("{prefix}/{}", k.replace('~', "~0").replace('/', "~1")),
                        out,
                    )
                }
            }
            serde_json::Value::Array(a) => {
                for (i, x) in a.iter().enumerate() {
                    paths(x, format!("{prefix}/{i}"), out)
                }
            }
            _ => {}
        }
    }
    let mut all = Vec::new();
    paths(&base, String::new(), &mut all);
    for _ in 0..1500 {
        let mut doc = base.clone();
        for _ in 0..1 + rng.below(3) {
            let p = &all[rng.below(all.len())];
            if let Some(slot) = doc.pointer_mut(p) {
                *slot = replacements[rng.below(replacements.len())].clone();
            }
        }
        let s = serde_json::to_string_pretty(&doc).unwrap();
        let _ = compile_str(&s, None, &reg);
    }
}
