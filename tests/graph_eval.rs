//! Evaluation properties: demand-driven, cached (static branches once per run, unchanged
//! inputs reused), feedback over frames, parallel == sequential, compound expansion, and
//! in-place mutation of uniquely owned state (clone counting).

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use floe::graph::{
    compile_str, Document, EngineKind, EngineValue, EvalContext, ExecOptions, Executor, Inputs,
    NodeError, NodeSpec, NodeType, Plan, PortSpec, PortType, Registry, Value,
};

/// A float node that counts its evaluations: out = x + 1.
struct Counting {
    spec: NodeSpec,
    count: Arc<AtomicUsize>,
}

impl NodeType for Counting {
    fn spec(&self) -> &NodeSpec {
        &self.spec
    }
    fn evaluate(&self, _: &EvalContext<'_>, i: Inputs<'_>) -> Result<Vec<Value>, NodeError> {
        self.count.fetch_add(1, Ordering::SeqCst);
        Ok(vec![Value::Float(i.float(0)? + 1.0)])
    }
}

fn counting(reg: &mut Registry, name: &str, side_effect: bool) -> Arc<AtomicUsize> {
    let count = Arc::new(AtomicUsize::new(0));
    let mut spec = NodeSpec::new(name, "test", "counts evaluations")
        .input(PortSpec::new("x", PortType::Float).default_value(0.0))
        .output(PortSpec::new("out", PortType::Float));
    spec.side_effect = side_effect;
    reg.register(Arc::new(Counting {
        spec,
        count: count.clone(),
    }))
    .unwrap();
    count
}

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

fn plan(reg: &Registry, text: &str) -> Plan {
    compile_str(text, None, reg).unwrap_or_else(|e| panic!("{e:#?}"))
}

fn run(
    plan: &Plan,
    frames: std::ops::Range<i64>,
    terminals: Option<&[&str]>,
) -> Vec<Vec<(Arc<str>, Option<Value>)>> {
    let opts = ExecOptions {
        terminals: terminals.map(|t| t.iter().map(|s| s.to_string()).collect()),
        ..Default::default()
    };
    let mut ex = Executor::new(plan, opts).unwrap();
    frames.map(|f| ex.run_frame(f).unwrap().terminals).collect()
}

fn float(v: &Option<Value>) -> f64 {
    match v {
        Some(Value::Float(f)) => *f,
        other => panic!("expected a float, got {other:?}"),
    }
}

#[test]
fn only_nodes_upstream_of_requested_terminals_run() {
    let mut reg = registry();
    let a = counting(&mut reg, "test.a", false);
    let b = counting(&mut reg, "test.b", false);
    let w = counting(&mut reg, "test.writer", true);
    let p = plan(
        &reg,
        r#"{"format": "floe-graph", "version": 1,
        "nodes": [{"id": "f", "type": "time.frame"},
                  {"id": "a", "type": "test.a"}, {"id": "b", "type": "test.b"},
                  {"id": "w", "type": "test.writer"}],
        "connections": [{"from": "f.out", "to": "a.x"}, {"from": "f.out", "to": "b.x"},
                        {"from": "b.out", "to": "w.x"}],
        "terminals": {"a": "a.out", "b": "b.out", "written": "w.out"}}"#,
    );
    let frames = run(&p, 0..5, Some(&["a"]));
    assert_eq!(float(&frames[4][0].1), 5.0);
    assert_eq!(a.load(Ordering::SeqCst), 5);
    assert_eq!(b.load(Ordering::SeqCst), 0, "unrequested branch evaluated");
    assert_eq!(
        w.load(Ordering::SeqCst),
        0,
        "side effect ran without its terminal"
    );
    run(&p, 0..3, Some(&["written"]));
    assert_eq!(w.load(Ordering::SeqCst), 3);
    assert_eq!(b.load(Ordering::SeqCst), 3);
    assert_eq!(a.load(Ordering::SeqCst), 5);
}

#[test]
fn static_branch_is_evaluated_once_over_many_frames() {
    let mut reg = registry();
    let collider = counting(&mut reg, "test.collider", false);
    let step = counting(&mut reg, "test.step", false);
    let p = plan(
        &reg,
        r#"{"format": "floe-graph", "version": 1,
        "nodes": [{"id": "size", "type": "const.float", "params": {"value": 2}},
                  {"id": "collider", "type": "test.collider"},
                  {"id": "t", "type": "time.seconds"},
                  {"id": "sum", "type": "math.add"},
                  {"id": "step", "type": "test.step"}],
        "connections": [{"from": "size.out", "to": "collider.x"}, {"from": "collider.out", "to": "sum.a"},
                        {"from": "t.out", "to": "sum.b"}, {"from": "sum.out", "to": "step.x"}],
        "terminals": {"out": "step.out"}}"#,
    );
    let frames = run(&p, 0..40, None);
    assert_eq!(
        collider.load(Ordering::SeqCst),
        1,
        "static branch recomputed"
    );
    assert_eq!(step.load(Ordering::SeqCst), 40);
    assert!((float(&frames[24][0].1) - (3.0 + 1.0 + 1.0)).abs() < 1e-12);
}

#[test]
fn unchanged_inputs_are_reused_by_content_hash() {
    // `frame > 9` is false for frames 0..=9: the counting node below it sees the same input and
    // is not re-evaluated although its upstream is per-frame.
    let mut reg = registry();
    let c = counting(&mut reg, "test.after_switch", false);
    let p = plan(
        &reg,
        r#"{"format": "floe-graph", "version": 1,
        "nodes": [{"id": "f", "type": "time.frame"},
                  {"id": "late", "type": "compare.greater", "params": {"b": 9}},
                  {"id": "pick", "type": "switch.float", "params": {"on_true": 10, "on_false": 20}},
                  {"id": "c", "type": "test.after_switch"}],
        "connections": [{"from": "f.out", "to": "late.a"}, {"from": "late.out", "to": "pick.condition"},
                        {"from": "pick.out", "to": "c.x"}],
        "terminals": {"c": "c.out"}}"#,
    );
    let opts = ExecOptions::default();
    let mut ex = Executor::new(&p, opts).unwrap();
    let mut hits = 0;
    for f in 0..20 {
        let r = ex.run_frame(f).unwrap();
        hits += r.cache_hits;
        assert_eq!(float(&r.terminals[0].1), if f > 9 { 11.0 } else { 21.0 });
    }
    assert_eq!(
        c.load(Ordering::SeqCst),
        2,
        "evaluated once per distinct input"
    );
    assert!(hits >= 36, "{hits}");
}

#[test]
fn feedback_integrates_over_frames() {
    let reg = registry();
    let p = plan(
        &reg,
        r#"{"format": "floe-graph", "version": 1, "fps": 10,
        "nodes": [{"id": "dt", "type": "time.dt"}, {"id": "rate", "type": "const.float", "params": {"value": 3}},
                  {"id": "inc", "type": "math.mul"}, {"id": "x", "type": "math.add"},
                  {"id": "hist", "type": "array.float_push"}],
        "connections": [{"from": "dt.out", "to": "inc.a"}, {"from": "rate.out", "to": "inc.b"},
                        {"from": "inc.out", "to": "x.a"}, {"from": "x.out", "to": "hist.value"}],
        "feedback": [{"from": "x.out", "to": "x.b", "initial_value": 1.0},
                     {"from": "hist.out", "to": "hist.array", "initial_value": []}],
        "terminals": {"x": "x.out", "hist": "hist.out"}}"#,
    );
    let frames = run(&p, 0..10, None);
    // x(f) = 1 + 0.3 (f + 1)
    for (f, t) in frames.iter().enumerate() {
        let hist = t.iter().find(|(n, _)| &**n == "hist").unwrap();
        let x = t.iter().find(|(n, _)| &**n == "x").unwrap();
        assert!((float(&x.1) - (1.0 + 0.3 * (f as f64 + 1.0))).abs() < 1e-12);
        match &hist.1 {
            Some(Value::FloatArray(a)) => assert_eq!(a.len(), f + 1),
            other => panic!("{other:?}"),
        }
    }
    // Restarting takes the initial value again.
    let again = run(&p, 5..6, Some(&["x"]));
    assert!((float(&again[0][0].1) - 1.3).abs() < 1e-12);
}

#[test]
fn initial_value_from_a_port_and_keyframes() {
    let reg = registry();
    let p = plan(
        &reg,
        r#"{"format": "floe-graph", "version": 1,
        "nodes": [{"id": "start", "type": "const.float", "params": {"value": 100}},
                  {"id": "k", "type": "const.float", "params": {"value": {"keyframes": [[0, 0], [10, 10], [20, 0]]}}},
                  {"id": "acc", "type": "math.add"}],
        "connections": [{"from": "k.out", "to": "acc.a"}],
        "feedback": [{"from": "acc.out", "to": "acc.b", "initial": "start.out"}],
        "terminals": {"acc": "acc.out", "k": "k.out"}}"#,
    );
    let frames = run(&p, 0..25, None);
    let k = |f: usize| float(&frames[f][1].1);
    assert_eq!(
        (k(0), k(5), k(10), k(15), k(20), k(24)),
        (0.0, 5.0, 10.0, 5.0, 0.0, 0.0)
    );
    // acc(f) = 100 + sum_{g<=f} k(g)
    let mut expect = 100.0;
    for (f, t) in frames.iter().enumerate() {
        expect += k(f);
        assert!((float(&t[0].1) - expect).abs() < 1e-9, "frame {f}");
    }
}

fn wide_graph(branches: usize) -> String {
    let mut nodes = vec![r#"{"id": "t", "type": "time.seconds"}"#.to_string()];
    let mut conns = Vec::new();
    let mut fb = Vec::new();
    let mut terms = Vec::new();
    for i in 0..branches {
        nodes.push(format!(
            r#"{{"id": "m{i}", "type": "math.mul", "params": {{"b": {}}}}}"#,
            0.1 * i as f64 + 0.3
        ));
        nodes.push(format!(r#"{{"id": "s{i}", "type": "math.sin"}}"#));
        nodes.push(format!(r#"{{"id": "acc{i}", "type": "math.add"}}"#));
        conns.push(format!(r#"{{"from": "t.out", "to": "m{i}.a"}}"#));
        conns.push(format!(r#"{{"from": "m{i}.out", "to": "s{i}.x"}}"#));
        conns.push(format!(r#"{{"from": "s{i}.out", "to": "acc{i}.a"}}"#));
        fb.push(format!(
            r#"{{"from": "acc{i}.out", "to": "acc{i}.b", "initial_value": {i}}}"#
        ));
        terms.push(format!(r#""b{i}": "acc{i}.out""#));
    }
    // A joining node that sums every branch in a fixed order.
    for i in 1..branches {
        let prev = if i == 1 {
            "acc0.out".to_string()
        } else {
            format!("j{}.out", i - 1)
        };
        nodes.push(format!(r#"{{"id": "j{i}", "type": "math.add"}}"#));
        conns.push(format!(r#"{{"from": "{prev}", "to": "j{i}.a"}}"#));
        conns.push(format!(r#"{{"from": "acc{i}.out", "to": "j{i}.b"}}"#));
    }
    terms.push(format!(r#""total": "j{}.out""#, branches - 1));
    format!(
        r#"{{"format": "floe-graph", "version": 1, "nodes": [{}], "connections": [{}], "feedback": [{}], "terminals": {{{}}}}}"#,
        nodes.join(","),
        conns.join(","),
        fb.join(","),
        terms.join(",")
    )
}

#[test]
fn results_are_identical_at_any_thread_count() {
    let reg = registry();
    let p = plan(&reg, &wide_graph(64));
    let run_in = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let opts = ExecOptions {
                profile: true,
                ..Default::default()
            };
            let mut ex = Executor::new(&p, opts).unwrap();
            (0..12)
                .map(|f| {
                    let r = ex.run_frame(f).unwrap();
                    let vals: Vec<u64> = r
                        .terminals
                        .iter()
                        .map(|(_, v)| v.as_ref().unwrap().content_hash())
                        .collect();
                    let hashes: Vec<Vec<u64>> =
                        r.records.iter().map(|x| x.hashes.clone()).collect();
                    (vals, hashes, r.evaluated, r.cache_hits)
                })
                .collect::<Vec<_>>()
        })
    };
    let one = run_in(1);
    assert_eq!(one, run_in(2));
    assert_eq!(one, run_in(4));
    assert_eq!(one[0].0.len(), 65);
}

#[test]
fn compounds_expand_to_the_same_result_as_their_inner_nodes() {
    let reg = registry();
    // motion.bounce_step nests motion.euler_step.
    let p = plan(
        &reg,
        r#"{"format": "floe-graph", "version": 1,
        "nodes": [{"id": "ball", "type": "motion.bounce_step", "params": {"dt": 0.5, "restitution": 0.5}},
                  {"id": "r", "type": "math.remap", "params": {"x": 5, "in_hi": 10, "out_lo": 100, "out_hi": 200}}],
        "feedback": [{"from": "ball.position", "to": "ball.position", "initial_value": [0, 1, 0]},
                     {"from": "ball.velocity", "to": "ball.velocity", "initial_value": [2, 0, 0]}],
        "terminals": {"p": "ball.position", "v": "ball.velocity", "r": "r.out"}}"#,
    );
    let ids: Vec<&str> = p.nodes.iter().map(|n| n.id.as_str()).collect();
    assert!(ids.contains(&"ball/step/move"), "{ids:?}");
    assert!(ids.contains(&"r/blend"), "{ids:?}");
    assert!(!ids.contains(&"ball"), "compounds are expanded, not run");
    let frames = run(&p, 0..3, None);
    assert_eq!(float(&frames[0][1].1), 150.0);
    // Hand-computed semi-implicit Euler with g = -9.81, dt = 0.5, bounce at y = 0.
    let (mut pos, mut vel) = ([0.0f64, 1.0], [2.0f64, 0.0]);
    for (f, t) in frames.iter().enumerate() {
        vel[1] += -9.81 * 0.5;
        pos = [pos[0] + vel[0] * 0.5, pos[1] + vel[1] * 0.5];
        if pos[1] < 0.0 {
            pos[1] = 0.0;
            vel[1] *= -0.5;
        }
        let Some(Value::Vec3(got)) = &t[0].1 else {
            panic!()
        };
        let Some(Value::Vec3(gotv)) = &t[2].1 else {
            panic!()
        };
        assert!(
            (got.x - pos[0]).abs() < 1e-12 && (got.y - pos[1]).abs() < 1e-12,
            "frame {f}: {got} vs {pos:?}"
        );
        assert!((gotv.y - vel[1]).abs() < 1e-12, "frame {f}");
    }
}

#[test]
fn set_param_overrides_a_value() {
    let reg = registry();
    let text = r#"{"format": "floe-graph", "version": 1,
        "nodes": [{"id": "c", "type": "const.float", "params": {"value": 1}}, {"id": "n", "type": "math.neg"}],
        "connections": [{"from": "c.out", "to": "n.x"}], "terminals": {"n": "n.out"}}"#;
    let mut doc = Document::parse(text).unwrap();
    doc.set_param("c.value=2.5").unwrap();
    let p = floe::graph::compile(&doc, text, None, &reg).unwrap();
    assert_eq!(float(&run(&p, 0..1, None)[0][0].1), -2.5);
    assert!(doc
        .set_param("cc.value=1")
        .unwrap_err()
        .message
        .contains("did you mean \"c\""));
    doc.set_param("c.value=\"text\"").unwrap();
    let errs = floe::graph::compile(&doc, text, None, &reg).unwrap_err();
    assert_eq!(errs[0].kind, floe::graph::ErrorKind::BadParameter);
}

#[test]
fn a_failing_node_names_itself_and_its_type() {
    let reg = registry();
    let p = plan(
        &reg,
        r#"{"format": "floe-graph", "version": 1,
        "nodes": [{"id": "f", "type": "time.frame"}, {"id": "ratio", "type": "math.div", "params": {"a": 1}}],
        "connections": [{"from": "f.out", "to": "ratio.b"}],
        "terminals": {"r": "ratio.out"}}"#,
    );
    let mut ex = Executor::new(&p, ExecOptions::default()).unwrap();
    let errs = ex.run_frame(0).unwrap_err();
    let msg = errs[0].to_string();
    assert!(
        msg.contains("node \"ratio\"")
            && msg.contains("math.div")
            && msg.contains("division by zero"),
        "{msg}"
    );
    assert_eq!(float(&ex.run_frame(2).unwrap().terminals[0].1), 0.5);
    let errs = Executor::new(
        &p,
        ExecOptions {
            terminals: Some(vec!["q".into()]),
            ..Default::default()
        },
    )
    .err()
    .unwrap();
    assert_eq!(errs[0].kind, floe::graph::ErrorKind::UnknownTerminal);
}

#[test]
fn writers_produce_frame_numbered_files() {
    let reg = registry();
    let dir = std::env::temp_dir().join(format!("floe_writers_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let p = plan(
        &reg,
        r#"{"format": "floe-graph", "version": 1,
        "nodes": [{"id": "f", "type": "time.frame"}, {"id": "w", "type": "io.write_json", "params": {"name": "n"}},
                  {"id": "txt", "type": "text.format", "params": {"template": "frame {frame} is {}"}},
                  {"id": "wt", "type": "io.write_text"}],
        "connections": [{"from": "f.out", "to": "w.value"}, {"from": "f.out", "to": "txt.value"}, {"from": "txt.out", "to": "wt.text"}],
        "terminals": {"json": "w", "text": "wt.path"}}"#,
    );
    let mut ex = Executor::new(
        &p,
        ExecOptions {
            out_dir: dir.clone(),
            ..Default::default()
        },
    )
    .unwrap();
    for f in 3..6 {
        ex.run_frame(f).unwrap();
    }
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "n.0003.json",
            "n.0004.json",
            "n.0005.json",
            "text.0003.txt",
            "text.0004.txt",
            "text.0005.txt"
        ]
    );
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("n.0004.json")).unwrap()).unwrap();
    assert_eq!(j["value"], 4);
    assert_eq!(
        std::fs::read_to_string(dir.join("text.0005.txt")).unwrap(),
        "frame 5 is 5\n"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

// ---- in-place mutation ------------------------------------------------------------------

/// A simulation-like state whose clones are counted.
struct State {
    data: Vec<f32>,
    steps: u64,
    clones: Arc<AtomicUsize>,
}

impl Clone for State {
    fn clone(&self) -> Self {
        self.clones.fetch_add(1, Ordering::SeqCst);
        Self {
            data: self.data.clone(),
            steps: self.steps,
            clones: self.clones.clone(),
        }
    }
}

fn state_registry(clones: Arc<AtomicUsize>) -> Registry {
    let mut reg = registry();
    let liquid = PortType::Engine(EngineKind::Liquid);
    let make = NodeSpec::new("test.make_state", "test", "a fresh state")
        .output(PortSpec::new("state", liquid));
    reg.register(floe::ops::Op::arc(make, move |_, _| {
        Ok(vec![Value::Engine(EngineValue::new(
            EngineKind::Liquid,
            State {
                data: vec![0.0; 1 << 16],
                steps: 0,
                clones: clones.clone(),
            },
        ))])
    }))
    .unwrap();
    let step = NodeSpec::new("test.step_state", "test", "steps the state in place")
        .input(PortSpec::new("state", liquid).required())
        .output(PortSpec::new("state", liquid));
    reg.register(floe::ops::Op::arc(step, |_, mut i| {
        let Value::Engine(mut e) = i.take(0)? else {
            return Err(NodeError::new("not an engine value"));
        };
        let s = e
            .make_mut::<State>()
            .ok_or_else(|| NodeError::new("not a State"))?;
        s.steps += 1;
        s.data[0] += 1.0;
        Ok(vec![Value::Engine(e)])
    }))
    .unwrap();
    let read = NodeSpec::new("test.read_state", "test", "reads the step count")
        .input(PortSpec::new("state", liquid).required())
        .output(PortSpec::new("steps", PortType::Int));
    reg.register(floe::ops::Op::arc(read, |_, i| match i.get(0)? {
        Value::Engine(e) => Ok(vec![Value::Int(
            e.get::<State>().map_or(-1, |s| s.steps as i64),
        )]),
        _ => Err(NodeError::new("not an engine value")),
    }))
    .unwrap();
    reg
}

const STATE_CHAIN: &str = r#"{"format": "floe-graph", "version": 1,
    "nodes": [{"id": "init", "type": "test.make_state"},
              {"id": "a", "type": "test.step_state"}, {"id": "b", "type": "test.step_state"},
              {"id": "c", "type": "test.step_state"}, {"id": "steps", "type": "test.read_state"}],
    "connections": [{"from": "a.state", "to": "b.state"}, {"from": "b.state", "to": "c.state"},
                    {"from": "c.state", "to": "steps.state"}],
    "feedback": [{"from": "c.state", "to": "a.state", "initial": "init.state"}],
    "terminals": {"steps": "steps.steps"}}"#;

#[test]
fn uniquely_owned_state_is_mutated_in_place_along_a_chain() {
    let clones = Arc::new(AtomicUsize::new(0));
    let reg = state_registry(clones.clone());
    let p = plan(&reg, STATE_CHAIN);
    let mut ex = Executor::new(&p, ExecOptions::default()).unwrap();
    for f in 0..10 {
        let r = ex.run_frame(f).unwrap();
        assert_eq!(r.terminals[0].1, Some(Value::Int(3 * (f + 1))));
    }
    assert_eq!(clones.load(Ordering::SeqCst), 0, "the state was copied");

    // The counter does catch copies: holding on to a frame's state forces one per frame.
    let p2 = plan(
        &reg,
        &STATE_CHAIN.replace(
            r#""terminals": {"steps": "steps.steps"}"#,
            r#""terminals": {"steps": "steps.steps", "state": "c.state"}"#,
        ),
    );
    let mut ex = Executor::new(&p2, ExecOptions::default()).unwrap();
    let mut kept = Vec::new();
    for f in 0..4 {
        kept.push(ex.run_frame(f).unwrap());
    }
    assert_eq!(
        clones.load(Ordering::SeqCst),
        3,
        "a state still referenced must be copied before mutation"
    );
    let Some(Value::Engine(e)) = &kept[0]
        .terminals
        .iter()
        .find(|t| &*t.0 == "state")
        .unwrap()
        .1
    else {
        panic!()
    };
    assert_eq!(
        e.get::<State>().unwrap().steps,
        3,
        "an earlier frame's state was changed"
    );
}

#[test]
fn a_static_chain_of_mutating_nodes_does_not_copy() {
    let clones = Arc::new(AtomicUsize::new(0));
    let reg = state_registry(clones.clone());
    let p = plan(
        &reg,
        r#"{"format": "floe-graph", "version": 1,
        "nodes": [{"id": "init", "type": "test.make_state"}, {"id": "a", "type": "test.step_state"},
                  {"id": "b", "type": "test.step_state"}, {"id": "steps", "type": "test.read_state"}],
        "connections": [{"from": "init.state", "to": "a.state"}, {"from": "a.state", "to": "b.state"},
                        {"from": "b.state", "to": "steps.state"}],
        "terminals": {"steps": "steps.steps"}}"#,
    );
    assert!(p.nodes.iter().all(|n| n.is_static));
    let mut ex = Executor::new(&p, ExecOptions::default()).unwrap();
    for f in 0..5 {
        let r = ex.run_frame(f).unwrap();
        assert_eq!(r.terminals[0].1, Some(Value::Int(2)));
        assert_eq!(r.evaluated, if f == 0 { 4 } else { 0 });
    }
    assert_eq!(clones.load(Ordering::SeqCst), 0);
}

#[test]
fn check_warns_about_writers_that_never_run() {
    let reg = registry();
    let p = plan(
        &reg,
        r#"{"format": "floe-graph", "version": 1,
        "nodes": [{"id": "c", "type": "const.string", "params": {"value": "x"}},
                  {"id": "w", "type": "io.write_text"}],
        "connections": [{"from": "c.out", "to": "w.text"}],
        "terminals": {"c": "c.out"}}"#,
    );
    assert_eq!(
        p.idle_side_effects(),
        [p.nodes.iter().position(|n| n.id == "w").unwrap()]
    );
    assert!(
        p.describe()
            .starts_with("warning: node \"w\" (io.write_text)"),
        "{}",
        p.describe()
    );
}

#[test]
fn the_example_in_the_format_doc_runs() {
    let md = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/graph-format.md"))
        .unwrap();
    let start = md.find("```json\n").unwrap() + 8;
    let text = &md[start..start + md[start..].find("```").unwrap()];
    let reg = registry();
    let p = plan(&reg, text);
    let dir = std::env::temp_dir().join(format!("floe_doc_example_{}", std::process::id()));
    let mut ex = Executor::new(
        &p,
        ExecOptions {
            out_dir: dir.clone(),
            ..Default::default()
        },
    )
    .unwrap();
    let mut x = 0.0;
    for f in 0..24 {
        let r = ex.run_frame(f).unwrap();
        x = float(&r.terminals.iter().find(|t| &*t.0 == "x").unwrap().1);
    }
    assert!((x - 3.0).abs() < 1e-9, "x after one second at rate 3: {x}");
    assert!(dir.join("x.0023.json").is_file());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_unconnected_optional_engine_input_arrives_absent_and_a_connected_one_present() {
    let reg = {
        let mut reg = state_registry(Arc::new(AtomicUsize::new(0)));
        let liquid = PortType::Engine(EngineKind::Liquid);
        let probe = NodeSpec::new(
            "test.optional_state",
            "test",
            "reports whether a state came",
        )
        .input(PortSpec::new("state", liquid).doc("optional"))
        .output(PortSpec::new("steps", PortType::Int));
        reg.register(floe::ops::Op::arc(probe, |_, i| match i.get(0)? {
            Value::Engine(e) if e.is_absent() => {
                assert!(e.get::<State>().is_none());
                Ok(vec![Value::Int(-1)])
            }
            Value::Engine(e) => Ok(vec![Value::Int(
                e.get::<State>().map_or(-2, |s| s.steps as i64),
            )]),
            _ => Err(NodeError::new("not an engine value")),
        }))
        .unwrap();
        reg
    };
    let alone = plan(
        &reg,
        r#"{"format": "floe-graph", "version": 1,
        "nodes": [{"id": "p", "type": "test.optional_state"}],
        "terminals": {"steps": "p.steps"}}"#,
    );
    let mut ex = Executor::new(&alone, ExecOptions::default()).unwrap();
    assert_eq!(
        ex.run_frame(0).unwrap().terminals[0].1,
        Some(Value::Int(-1))
    );
    let fed = plan(
        &reg,
        r#"{"format": "floe-graph", "version": 1,
        "nodes": [{"id": "init", "type": "test.make_state"}, {"id": "a", "type": "test.step_state"},
                  {"id": "p", "type": "test.optional_state"}],
        "connections": [{"from": "init.state", "to": "a.state"}, {"from": "a.state", "to": "p.state"}],
        "terminals": {"steps": "p.steps"}}"#,
    );
    let mut ex = Executor::new(&fed, ExecOptions::default()).unwrap();
    assert_eq!(ex.run_frame(0).unwrap().terminals[0].1, Some(Value::Int(1)));
    // A connection of the wrong engine kind is still a type error.
    let text = r#"{"format": "floe-graph", "version": 1,
        "nodes": [{"id": "t", "type": "tree.sphere_band", "params": {"radius": 1.0}},
                  {"id": "p", "type": "test.optional_state"}],
        "connections": [{"from": "t.tree", "to": "p.state"}],
        "terminals": {"steps": "p.steps"}}"#;
    let errs = floe::graph::compile_str(text, None, &reg).unwrap_err();
    assert!(errs.iter().any(|e| e.to_string().contains("p")), "{errs:?}");
}
