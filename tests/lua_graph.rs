//! Lua nodes in graphs: registered next to Rust operators, type-checked by the compiler from
//! their Lua declarations, evaluated equal to the direct script call, broken files reported
//! with file and line, runtime errors naming node, file and line, kernel nodes identical at any
//! thread count, and `graphrun --lua-path` end to end.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use floe::graph::{
    compile_str, ErrorKind, ExecOptions, Executor, GraphError, Plan, Registry, Value,
};
use floe::script::{register_lua_dir, to_graph, CallContext, LuaNode, ScriptError, ScriptValue};
use glam::{DVec3, Vec3};

mod common;
use common::{graphrun, text, ROOT};

fn registry() -> Registry {
    let mut reg = Registry::new();
    floe::ops::register_builtins(&mut reg);
    let errors = register_lua_dir(&mut reg, &Path::new(ROOT).join("lua"));
    assert!(errors.is_empty(), "{errors:?}");
    reg
}

/// A fresh folder holding the given Lua files.
fn lua_dir(name: &str, files: &[(&str, &str)]) -> PathBuf {
    let d = std::env::temp_dir().join(format!("floe_lua_graph_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    for (f, src) in files {
        std::fs::write(d.join(f), src).unwrap();
    }
    d
}

fn compile_errors(reg: &Registry, text: &str) -> Vec<GraphError> {
    match compile_str(text, None, reg) {
        Ok(_) => panic!("the graph compiled:\n{text}"),
        Err(e) => e,
    }
}

fn plan(reg: &Registry, text: &str) -> Plan {
    compile_str(text, None, reg).unwrap_or_else(|e| panic!("{e:#?}"))
}

fn run_terminals(plan: &Plan, frame: i64, terminals: Option<&[&str]>) -> BTreeMap<String, Value> {
    let opts = ExecOptions {
        terminals: terminals.map(|t| t.iter().map(|s| s.to_string()).collect()),
        ..Default::default()
    };
    let mut ex = Executor::new(plan, opts).unwrap();
    let r = ex.run_frame(frame).unwrap_or_else(|e| panic!("{e:#?}"));
    r.terminals
        .into_iter()
        .filter_map(|(n, v)| Some((n.to_string(), v?)))
        .collect()
}

fn vec3s(v: &Value) -> &[DVec3] {
    match v {
        Value::Vec3Array(a) => a,
        other => panic!("expected vec3[], got {other:?}"),
    }
}

/// A graph: `count` x `count` grid into the vortex force kernel at the frame's time.
fn vortex_graph(count: i64, vortex_params: &str) -> String {
    format!(
        r#"{{"format": "floe-graph", "version": 1, "fps": 24,
        "nodes": [
          {{"id": "grid", "type": "point_grid", "params": {{"count": {count}, "spacing": 0.01, "center": [0.3, 0, 0]}}}},
          {{"id": "t", "type": "time.seconds"}},
          {{"id": "vortex", "type": "vortex_force", "params": {{{vortex_params}}}}}
        ],
        "connections": [
          {{"from": "grid.positions", "to": "vortex.positions"}},
          {{"from": "grid.positions", "to": "vortex.velocities"}},
          {{"from": "t.out", "to": "vortex.time"}}
        ],
        "terminals": {{"accel": "vortex.accel", "positions": "grid.positions"}}}}"#
    )
}

#[test]
fn lua_nodes_share_the_registry_with_rust_operators() {
    let reg = registry();
    for name in [
        "math.add",
        "vortex_force",
        "wave_emitter",
        "refine_band",
        "point_grid",
        "advect_points",
    ] {
        assert!(reg.get(name).is_some(), "{name} is not registered");
    }
    let v = reg.get("vortex_force").unwrap().spec();
    let ins: Vec<String> = v
        .inputs
        .iter()
        .map(|p| format!("{}:{}", p.name, p.ty))
        .collect();
    assert_eq!(ins, ["positions:vec3[]", "velocities:vec3[]", "time:float"]);
    assert_eq!(v.outputs[0].name, "accel");
    let strength = &v.params[v.param_index("strength").unwrap()];
    assert_eq!(strength.range, Some((-100.0, 100.0)));
    assert_eq!(strength.default, Some(Value::Float(2.0)));
    let r = reg.get("refine_band").unwrap().spec();
    let outs: Vec<&str> = r.outputs.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(outs, ["decisions", "coarsen", "keep", "refine"]);
    let a = reg.get("advect_points").unwrap().spec();
    assert_eq!(a.inputs[3].name, "dt");
    assert_eq!(a.inputs[3].range, Some((0.0, 10.0)));
}

#[test]
fn compile_type_checks_lua_nodes_from_their_declaration() {
    let reg = registry();
    // A float where the kernel node wants vec3[].
    let wrong_type = r#"{"format": "floe-graph", "version": 1,
        "nodes": [{"id": "t", "type": "time.seconds"}, {"id": "vortex", "type": "vortex_force"}],
        "connections": [{"from": "t.out", "to": "vortex.positions"}, {"from": "t.out", "to": "vortex.time"}],
        "terminals": {"a": "vortex.accel"}}"#;
    let errs = compile_errors(&reg, wrong_type);
    let e = errs
        .iter()
        .find(|e| e.kind == ErrorKind::TypeMismatch)
        .unwrap_or_else(|| panic!("{errs:#?}"));
    assert_eq!(e.node.as_deref(), Some("vortex"));
    assert_eq!(e.port.as_deref(), Some("positions"));
    // The unconnected required velocities are reported too.
    assert!(errs
        .iter()
        .any(|e| e.kind == ErrorKind::MissingInput && e.port.as_deref() == Some("velocities")));

    // A parameter outside the range declared in lua/vortex_force.lua.
    let errs = compile_errors(&reg, &vortex_graph(2, r#""strength": 500"#));
    let e = errs
        .iter()
        .find(|e| e.kind == ErrorKind::OutOfRange)
        .unwrap_or_else(|| panic!("{errs:#?}"));
    assert_eq!(e.node.as_deref(), Some("vortex"));
    assert_eq!(e.port.as_deref(), Some("strength"));
    assert!(e.message.contains("[-100, 100]"), "{}", e.message);

    // A parameter the Lua node does not declare, and one of the wrong type.
    let errs = compile_errors(&reg, &vortex_graph(2, r#""strenght": 1, "center": "x""#));
    assert!(errs
        .iter()
        .any(|e| e.kind == ErrorKind::UnknownParameter && e.port.as_deref() == Some("strenght")));
    assert!(errs
        .iter()
        .any(|e| e.kind == ErrorKind::BadParameter && e.port.as_deref() == Some("center")));

    // An evaluate node's input literal outside its declared range.
    let errs = compile_errors(
        &reg,
        r#"{"format": "floe-graph", "version": 1,
        "nodes": [{"id": "g", "type": "point_grid"}, {"id": "step", "type": "advect_points", "params": {"dt": 20}}],
        "connections": [{"from": "g.positions", "to": "step.positions"}, {"from": "g.velocities", "to": "step.velocities"},
                        {"from": "g.velocities", "to": "step.accel"}],
        "terminals": {"p": "step.positions"}}"#,
    );
    assert!(
        errs.iter().any(|e| e.kind == ErrorKind::OutOfRange
            && e.node.as_deref() == Some("step")
            && e.port.as_deref() == Some("dt")),
        "{errs:#?}"
    );

    // The defaults come from the Lua declaration: a valid graph with no parameters set.
    assert!(compile_str(&vortex_graph(2, ""), None, &reg).is_ok());
}

#[test]
fn graph_evaluation_equals_the_direct_script_call() {
    let reg = registry();
    let params = r#""strength": 3.0, "core": 0.05, "lift": -0.5"#;
    let p = plan(&reg, &vortex_graph(5, params));
    let frame = 12;
    let out = run_terminals(&p, frame, None);

    let lua = Path::new(ROOT).join("lua");
    let grid = LuaNode::load(&lua.join("point_grid.lua")).unwrap();
    let ctx = CallContext::new("grid", frame, frame as f64 / 24.0);
    let gp: BTreeMap<String, ScriptValue> = [
        ("count".to_string(), ScriptValue::Int(5)),
        ("spacing".to_string(), ScriptValue::Float(0.01)),
        (
            "center".to_string(),
            ScriptValue::Vec3(Vec3::new(0.3, 0.0, 0.0)),
        ),
    ]
    .into();
    let direct = grid.evaluate(&ctx, &BTreeMap::new(), &gp).unwrap();
    let ScriptValue::Vec3Array(pos) = direct["positions"].clone() else {
        panic!("{direct:?}")
    };
    assert_eq!(
        out["positions"],
        to_graph(ScriptValue::Vec3Array(pos.clone()))
    );
    assert_eq!(pos.len(), 25);

    let vortex = LuaNode::load(&lua.join("vortex_force.lua")).unwrap();
    let vp: BTreeMap<String, ScriptValue> = [
        ("strength".to_string(), ScriptValue::Float(3.0)),
        ("core".to_string(), ScriptValue::Float(0.05)),
        ("lift".to_string(), ScriptValue::Float(-0.5)),
    ]
    .into();
    let mut accel = vec![Vec3::ZERO; pos.len()];
    let ctx = CallContext::new("vortex", frame, frame as f64 / 24.0);
    vortex
        .apply_force(&ctx, &vp, &pos, &pos, ctx.time as f32, &mut accel)
        .unwrap();
    let want: Vec<DVec3> = accel.iter().map(|a| a.as_dvec3()).collect();
    assert_eq!(vec3s(&out["accel"]), want.as_slice());
    assert!(want.iter().any(|a| a.length() > 1.0), "{want:?}");
}

const RANDOM_FORCE: &str = r#"return {
  name = "jitter_force",
  inputs = { { name = "particles", type = "particles" } },
  outputs = { { name = "particles", type = "particles" } },
  params = { { name = "scale", type = "float", default = 1.0, range = { 0, 10 } } },
  kernel = {
    kind = "force",
    fn = function(px, py, pz, vx, vy, vz, t, p)
      return p.scale * math.random(), px + t, math.random()
    end,
  },
}
"#;

/// Two jitter nodes (distinct ids) on 5000 points: several kernel batches.
fn jitter_plan(reg: &Registry) -> Plan {
    plan(
        reg,
        r#"{"format": "floe-graph", "version": 1, "fps": 24,
        "nodes": [
          {"id": "grid", "type": "point_grid", "params": {"count": 71, "spacing": 0.01}},
          {"id": "t", "type": "time.seconds"},
          {"id": "a", "type": "jitter_force"},
          {"id": "b", "type": "jitter_force"},
          {"id": "vortex", "type": "vortex_force"}
        ],
        "connections": [
          {"from": "grid.positions", "to": "a.positions"}, {"from": "grid.velocities", "to": "a.velocities"},
          {"from": "grid.positions", "to": "b.positions"}, {"from": "grid.velocities", "to": "b.velocities"},
          {"from": "grid.positions", "to": "vortex.positions"}, {"from": "grid.velocities", "to": "vortex.velocities"},
          {"from": "t.out", "to": "a.time"}, {"from": "t.out", "to": "b.time"}, {"from": "t.out", "to": "vortex.time"}
        ],
        "terminals": {"a": "a.accel", "b": "b.accel", "vortex": "vortex.accel"}}"#,
    )
}

fn on_threads<R: Send>(n: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build()
        .unwrap()
        .install(f)
}

#[test]
fn kernel_nodes_are_identical_at_one_and_two_threads() {
    let dir = lua_dir("jitter", &[("jitter.lua", RANDOM_FORCE)]);
    let mut reg = registry();
    assert!(register_lua_dir(&mut reg, &dir).is_empty());
    let p = jitter_plan(&reg);
    for frame in [0, 7] {
        let one = on_threads(1, || run_terminals(&p, frame, None));
        let two = on_threads(2, || run_terminals(&p, frame, None));
        assert_eq!(one, two, "frame {frame}");
        assert_eq!(vec3s(&one["a"]).len(), 71 * 71);
        // The engine's per-node seed: two nodes of one type draw different numbers.
        assert_ne!(one["a"], one["b"]);
    }
    // ... and per frame.
    let f0 = run_terminals(&p, 0, Some(&["a"]));
    let f1 = run_terminals(&p, 1, Some(&["a"]));
    let x = |m: &BTreeMap<String, Value>| vec3s(&m["a"])[0].x;
    assert_ne!(x(&f0), x(&f1));
    assert_eq!(f0, run_terminals(&p, 0, Some(&["a"])));
}

const FAILING_FORCE: &str = r#"return {
  name = "failing_force",
  inputs = { { name = "particles", type = "particles" } },
  outputs = { { name = "particles", type = "particles" } },
  kernel = {
    kind = "force",
    fn = function(px, py, pz, vx, vy, vz, t, p)
      if t > 0.5 and px > 0.2 then
        error("too far out at x = " .. px)
      end
      return 1, 2, 3
    end,
  },
}
"#;

#[test]
fn a_runtime_error_names_node_file_and_line_and_spares_other_outputs() {
    let dir = lua_dir("failing", &[("failing.lua", FAILING_FORCE)]);
    let mut reg = registry();
    assert!(register_lua_dir(&mut reg, &dir).is_empty());
    let p = plan(
        &reg,
        r#"{"format": "floe-graph", "version": 1, "fps": 24,
        "nodes": [
          {"id": "grid", "type": "point_grid", "params": {"count": 60, "spacing": 0.01}},
          {"id": "t", "type": "time.seconds"},
          {"id": "bad", "type": "failing_force"},
          {"id": "good", "type": "vortex_force"}
        ],
        "connections": [
          {"from": "grid.positions", "to": "bad.positions"}, {"from": "grid.velocities", "to": "bad.velocities"},
          {"from": "grid.positions", "to": "good.positions"}, {"from": "grid.velocities", "to": "good.velocities"},
          {"from": "t.out", "to": "bad.time"}, {"from": "t.out", "to": "good.time"}
        ],
        "terminals": {"bad": "bad.accel", "good": "good.accel", "positions": "grid.positions"}}"#,
    );
    let mut ex = Executor::new(&p, ExecOptions::default()).unwrap();
    let ok = ex.run_frame(0).unwrap();
    let before: BTreeMap<String, Value> = ok
        .terminals
        .into_iter()
        .map(|(n, v)| (n.to_string(), v.unwrap()))
        .collect();
    assert!(vec3s(&before["bad"])
        .iter()
        .all(|&a| a == DVec3::new(1.0, 2.0, 3.0)));

    let errs = ex.run_frame(24).unwrap_err();
    assert_eq!(errs.len(), 1, "{errs:#?}");
    let e = &errs[0];
    assert_eq!(e.kind, ErrorKind::NodeFailed);
    assert_eq!(e.node.as_deref(), Some("bad"));
    let msg = e.to_string();
    assert!(
        msg.contains("failing.lua:9") && msg.contains("too far out") && msg.contains("'bad'"),
        "{msg}"
    );

    // The positions shared with the failing kernel are untouched, the other kernel's output
    // is the one it computes alone, and the executor runs on after the failure.
    let alone = run_terminals(&p, 24, Some(&["good", "positions"]));
    assert_eq!(alone["positions"], before["positions"]);
    let again = ex.run_frame(0).unwrap();
    for (n, v) in again.terminals {
        assert_eq!(v.as_ref(), Some(&before[&*n]), "{n}");
    }
    let good_24 = run_terminals(&p, 24, Some(&["good"]));
    assert_eq!(good_24["good"], alone["good"]);
}

const GOOD: &str = r#"return {
  name = "double",
  inputs = { { name = "x", type = "float", default = 1.0, range = { -10, 10 } } },
  outputs = { { name = "y", type = "float" } },
  evaluate = function(i, p, ctx) return { y = 2 * i.x } end,
}
"#;

const BROKEN: &str =
    "return {\n  name = \"swirl\",\n  inputs = {{ name = \"x\" type = \"float\" }},\n}\n";

#[test]
fn a_broken_lua_file_names_file_and_line_and_the_others_register() {
    let dir = lua_dir(
        "broken",
        &[
            ("a_broken.lua", BROKEN),
            ("double.lua", GOOD),
            (
                "z_badtype.lua",
                "return {\n  name = \"typo\",\n  outputs = { { name = \"y\", type = \"flaot\" } },\n  evaluate = function() return {} end,\n}\n",
            ),
        ],
    );
    let mut reg = registry();
    let errors = register_lua_dir(&mut reg, &dir);
    assert_eq!(errors.len(), 2, "{errors:#?}");
    assert!(
        matches!(errors[0], ScriptError::Syntax { .. }),
        "{:?}",
        errors[0]
    );
    assert!(errors[0].file().ends_with("a_broken.lua"));
    assert_eq!(errors[0].line(), Some(3));
    assert!(matches!(errors[1], ScriptError::Declaration { .. }));
    assert_eq!(errors[1].line(), Some(3));
    assert!(errors[1].to_string().contains("flaot"));
    assert!(reg.get("double").is_some());

    // A graph using the broken node reports the load error, not only "unknown node type".
    let errs = compile_errors(
        &reg,
        r#"{"format": "floe-graph", "version": 1,
        "nodes": [{"id": "s", "type": "swirl"}, {"id": "d", "type": "double"}],
        "terminals": {"y": "d.y"}}"#,
    );
    assert_eq!(errs.len(), 1, "{errs:#?}");
    assert_eq!(errs[0].kind, ErrorKind::UnknownNodeType);
    assert_eq!(errs[0].node.as_deref(), Some("s"));
    let msg = errs[0].to_string();
    assert!(
        msg.contains("a_broken.lua:3") && msg.contains("failed to load"),
        "{msg}"
    );
    let errs = compile_errors(
        &reg,
        r#"{"format": "floe-graph", "version": 1, "nodes": [{"id": "t", "type": "typo"}], "terminals": {}}"#,
    );
    assert!(errs[0].to_string().contains("z_badtype.lua:3"), "{errs:#?}");
    // The good node runs.
    let p = plan(
        &reg,
        r#"{"format": "floe-graph", "version": 1,
        "nodes": [{"id": "d", "type": "double", "params": {"x": 4}}], "terminals": {"y": "d.y"}}"#,
    );
    assert_eq!(run_terminals(&p, 0, None)["y"], Value::Float(8.0));
}

#[test]
fn an_evaluate_node_with_engine_ports_is_a_clear_load_error() {
    let dir = lua_dir(
        "engine",
        &[(
            "mixed.lua",
            "return {\n  name = \"mixed\",\n  inputs = {\n    { name = \"p\", type = \"particles\" },\n  },\n  evaluate = function() return {} end,\n}\n",
        )],
    );
    let mut reg = Registry::new();
    let errors = register_lua_dir(&mut reg, &dir);
    assert_eq!(errors.len(), 1);
    assert_eq!(errors[0].line(), Some(4), "{}", errors[0]);
    assert!(errors[0].to_string().contains("engine type 'particles'"));
    assert!(reg.get("mixed").is_none());
    assert!(reg.broken("mixed").is_some());
}

#[test]
fn a_name_clash_with_a_rust_operator_is_reported_and_the_operator_stays() {
    let dir = lua_dir(
        "clash",
        &[(
            "add.lua",
            "return {\n  name = \"math.add\",\n  outputs = { { name = \"y\", type = \"float\" } },\n  evaluate = function() return { y = 0 } end,\n}\n",
        )],
    );
    let mut reg = registry();
    let errors = register_lua_dir(&mut reg, &dir);
    assert_eq!(errors.len(), 1);
    assert!(errors[0].to_string().contains("add.lua:2"), "{}", errors[0]);
    assert!(errors[0].to_string().contains("registered twice"));
    assert_eq!(reg.get("math.add").unwrap().spec().inputs.len(), 2);
    assert!(reg.broken("math.add").is_none());
}

#[test]
fn graphrun_lua_path_end_to_end() {
    let dir = lua_dir("cli", &[("double.lua", GOOD), ("a_broken.lua", BROKEN)]);
    let graph = dir.join("graph.json");
    std::fs::write(
        &graph,
        r#"{"format": "floe-graph", "version": 1,
        "nodes": [{"id": "f", "type": "time.frame"}, {"id": "d", "type": "double"},
                  {"id": "w", "type": "io.write_json", "params": {"name": "y"}}],
        "connections": [{"from": "f.out", "to": "d.x"}, {"from": "d.y", "to": "w.value"}],
        "terminals": {"y": "d.y", "file": "w"}}"#,
    )
    .unwrap();
    let out_dir = dir.join("out");
    let (g, o, l) = (
        graph.to_str().unwrap(),
        out_dir.to_str().unwrap(),
        dir.to_str().unwrap(),
    );
    // Without the folder the node is unknown.
    let out = graphrun(&["check", g]);
    assert_eq!(out.status.code(), Some(1));
    assert!(text(&out.stderr).contains("unknown node type \"double\""));

    let out = graphrun(&["run", g, "--lua-path", l, "--frames", "0..3", "--out", o]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stderr = text(&out.stderr);
    assert!(
        stderr.contains("warning") && stderr.contains("a_broken.lua:3"),
        "{stderr}"
    );
    assert!(
        text(&out.stdout).contains("frame 3: file="),
        "{}",
        text(&out.stdout)
    );
    let written: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("y.0003.json")).unwrap())
            .unwrap();
    assert_eq!(written["value"], serde_json::json!(6.0));

    // The Lua nodes of lua/ are there too, and in the reference.
    let out = graphrun(&["nodes", "--lua-path", l]);
    let reference = text(&out.stdout);
    assert!(reference.contains("### `double`") && reference.contains("### `vortex_force`"));

    // check of a graph using the broken node shows the load error.
    std::fs::write(
        &graph,
        r#"{"format": "floe-graph", "version": 1, "nodes": [{"id": "s", "type": "swirl"}], "terminals": {}}"#,
    )
    .unwrap();
    let out = graphrun(&["check", g, "--lua-path", l]);
    assert_eq!(out.status.code(), Some(1));
    let stderr = text(&out.stderr);
    assert!(
        stderr.contains("node \"s\"")
            && stderr.contains("failed to load")
            && stderr.contains("a_broken.lua:3"),
        "{stderr}"
    );

    let out = graphrun(&["check", g, "--lua-path", "/nonexistent/floe"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(text(&out.stderr).contains("not a folder"));
}
