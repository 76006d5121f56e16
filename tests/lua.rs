//! Lua custom nodes: sandbox rules, declarations, error locations, kernels against Rust,
//! thread-count independence and RNG determinism.

use floe::script::{
    load_dir, CallContext, KernelForm, KernelKind, Limits, LuaNode, PortType, RefineDecision,
    ScriptError, ScriptValue, BATCH,
};
use glam::Vec3;
use std::collections::BTreeMap;
use std::path::Path;

fn small_limits() -> Limits {
    Limits {
        memory_bytes: 16 << 20,
        call_budget: 2_000_000,
        kernel_budget_per_element: 1_000,
    }
}

fn node(src: &str) -> LuaNode {
    LuaNode::from_source("test.lua", src, small_limits()).unwrap_or_else(|e| panic!("{e}"))
}

fn decl_err(src: &str) -> ScriptError {
    match LuaNode::from_source("bad.lua", src, small_limits()) {
        Ok(_) => panic!("declaration was accepted:\n{src}"),
        Err(e) => e,
    }
}

/// A node whose evaluate runs `body` and returns its string result as output `out`.
fn eval_body(body: &str) -> Result<String, ScriptError> {
    eval_body_with(body, small_limits())
}

/// [`eval_body`] with other limits.
fn eval_body_with(body: &str, limits: Limits) -> Result<String, ScriptError> {
    let src = format!(
        "return {{\n  name = \"t\",\n  outputs = {{ {{ name = \"out\", type = \"string\" }} }},\n  evaluate = function(i, p, c)\n{body}\n  end,\n}}\n"
    );
    let n = LuaNode::from_source("test.lua", &src, limits).unwrap_or_else(|e| panic!("{e}"));
    let out = n.evaluate(
        &CallContext::new("node7", 0, 0.0),
        &BTreeMap::new(),
        &BTreeMap::new(),
    )?;
    match out.get("out") {
        Some(ScriptValue::Str(s)) => Ok(s.clone()),
        other => panic!("unexpected output {other:?}"),
    }
}

fn example(name: &str) -> LuaNode {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("lua").join(name);
    LuaNode::load(&path).unwrap_or_else(|e| panic!("{e}"))
}

fn params(list: &[(&str, ScriptValue)]) -> BTreeMap<String, ScriptValue> {
    list.iter()
        .map(|(k, v)| (k.to_string(), v.clone()))
        .collect()
}

fn test_particles(n: usize, seed: u64) -> (Vec<Vec3>, Vec<Vec3>) {
    let mut rng = floe::script::HostRng::new(seed);
    let mut r = || (rng.next_f64() * 4.0 - 2.0) as f32;
    let p = (0..n).map(|_| Vec3::new(r(), r(), r())).collect();
    let v = (0..n).map(|_| Vec3::new(r(), r(), r())).collect();
    (p, v)
}

// ---------------------------------------------------------------- sandbox

#[test]
fn unsafe_globals_and_libraries_are_absent() {
    let present = eval_body(
        r#"
    local found = {}
    local names = { "io", "os", "require", "package", "debug", "dofile", "loadfile", "load",
      "loadstring", "coroutine", "getfenv", "setfenv", "collectgarbage", "gcinfo", "newproxy",
      "module", "ffi", "jit" }
    for _, n in ipairs(names) do
      if _G[n] ~= nil then found[#found + 1] = n end
    end
    if string.dump ~= nil then found[#found + 1] = "string.dump" end
    if math.randomseed ~= nil then found[#found + 1] = "math.randomseed" end
    -- the allowed libraries are there, so this test can tell the difference
    if math.sqrt == nil or string.format == nil or table.insert == nil or utf8.char == nil then
      found[#found + 1] = "MISSING SAFE LIBRARY"
    end
    return { out = table.concat(found, ",") }"#,
    )
    .unwrap();
    assert_eq!(present, "", "unsafe names reachable from a Lua node");
}

#[test]
fn calling_removed_functions_fails_with_a_located_error() {
    for (call, line) in [
        ("io.open('x')", 6),
        ("os.time()", 6),
        ("require('x')", 6),
        ("dofile('x')", 6),
        ("load('return 1')", 6),
        ("debug.traceback()", 6),
    ] {
        let err = eval_body(&format!(
            "    local x = 1\n    {call}\n    return {{ out = 'ran' }}"
        ))
        .unwrap_err();
        match &err {
            ScriptError::Runtime {
                node,
                file,
                line: l,
                ..
            } => {
                assert_eq!(node, "node7");
                assert_eq!(file, "test.lua");
                assert_eq!(*l, Some(line), "{err}");
            }
            other => panic!("{call}: expected a runtime error, got {other}"),
        }
    }
}

#[test]
fn bytecode_cannot_be_loaded_or_dumped() {
    // No way to produce or load bytecode: no string.dump, no load/loadstring; the host only
    // compiles source text, so a "\27Lua" file is a syntax error.
    let e = LuaNode::from_source("bin.lua", "\x1bLua\x54\x00 garbage", small_limits()).unwrap_err();
    assert!(matches!(e, ScriptError::Syntax { .. }), "{e}");
    let s = eval_body("    return { out = type(string.dump) .. type(load) .. type(loadstring) }")
        .unwrap();
    assert_eq!(s, "nilnilnil");
}

#[test]
fn globals_and_libraries_are_read_only() {
    let s = eval_body(
        r#"
    local a = pcall(function() string.upper = nil end)
    local b = pcall(function() math.random = function() return 4 end end)
    local c = pcall(function() some_global = 1 end)
    local d = pcall(function() rawset(string, "upper", nil) end)
    local e = pcall(function() rawset(_G, "x", 1) end)
    local f = pcall(function() setmetatable(_G, {}) end)
    local g = pcall(function() getmetatable("").__index = {} end)
    return { out = tostring(a) .. tostring(b) .. tostring(c) .. tostring(d) .. tostring(e) .. tostring(f) .. tostring(g) }"#,
    )
    .unwrap();
    assert_eq!(s, "falsefalsefalsefalsefalsefalsefalse");
}

fn expect_budget(body: &str) {
    let t0 = std::time::Instant::now();
    let err = eval_body(body).unwrap_err();
    match &err {
        ScriptError::Budget {
            node,
            file,
            line,
            budget,
        } => {
            assert_eq!(node, "node7");
            assert_eq!(file, "test.lua");
            assert!(line.is_some(), "no line in {err}");
            assert_eq!(*budget, small_limits().call_budget);
        }
        other => panic!("expected a budget error, got {other}"),
    }
    let msg = err.to_string();
    assert!(
        msg.contains("node7") && msg.contains("instruction budget"),
        "{msg}"
    );
    eprintln!("stopped in {:?}: {msg}", t0.elapsed());
}

#[test]
fn runaway_loop_is_stopped() {
    expect_budget("    while true do end");
}

#[test]
fn runaway_loop_inside_pcall_is_stopped() {
    expect_budget("    local ok = pcall(function() local n = 0 while true do n = n + 1 end end)\n    return { out = 'escaped' }");
}

#[test]
fn loop_calling_pcall_repeatedly_is_stopped() {
    expect_budget("    while true do pcall(function() while true do end end) end");
    expect_budget("    while true do pcall(error, 'x') end");
    expect_budget("    while true do xpcall(function() while true do end end, function(m) while true do end end) end");
}

#[test]
fn recursion_bomb_fails_cleanly() {
    let err = eval_body(
        "    local function f(n) return f(n + 1) + 1 end\n    return { out = tostring(f(1)) }",
    )
    .unwrap_err();
    assert!(
        matches!(
            err,
            ScriptError::Runtime { .. } | ScriptError::Budget { .. } | ScriptError::Memory { .. }
        ),
        "{err}"
    );
}

/// The table bomb must stop at the memory limit, not at the instruction budget. The ticks it
/// uses before the limit are not fixed: the budget charges every garbage-collector step, and
/// Luau paces its collector by the measured allocation rate (wall clock), so a loaded machine
/// runs more steps. Measured for 16 MiB: 1.6–2.0 million ticks, and under load 2 million
/// tripped the budget in 4 of 12 runs (the test failed so once for a helper). The call therefore gets ten times
/// the small budget: still a bound (a state without a memory limit would stop at the budget
/// after ~200 MB and fail here), far from the measured spread.
#[test]
fn allocation_bomb_is_stopped_at_the_limit() {
    let limits = Limits {
        call_budget: 20_000_000,
        ..small_limits()
    };
    let err = eval_body_with(
        "    local t = {}\n    while true do t[#t + 1] = { 1, 2, 3, 4, 5, 6, 7, 8 } end",
        limits,
    )
    .unwrap_err();
    match &err {
        ScriptError::Memory { node, limit, .. } => {
            assert_eq!(node, "node7");
            assert_eq!(*limit, small_limits().memory_bytes);
        }
        other => panic!("expected a memory error, got {other}"),
    }
    assert!(err.to_string().contains("memory limit of 16 MiB"), "{err}");
}

#[test]
fn string_rep_bomb_is_stopped_at_the_limit() {
    let err = eval_body("    local s = string.rep('x', 1e9)\n    return { out = s }").unwrap_err();
    assert!(matches!(err, ScriptError::Memory { .. }), "{err}");
    let err =
        eval_body("    local s = 'x'\n    for i = 1, 64 do s = s .. s end\n    return { out = s }")
            .unwrap_err();
    assert!(matches!(err, ScriptError::Memory { .. }), "{err}");
}

#[test]
fn allocation_bomb_inside_pcall_still_ends() {
    let err = eval_body("    local keep = {}\n    while true do pcall(function() keep[#keep + 1] = string.rep('y', 1e6) end) end").unwrap_err();
    assert!(
        matches!(err, ScriptError::Memory { .. } | ScriptError::Budget { .. }),
        "{err}"
    );
}

#[test]
fn allocation_heavy_loop_runs_out_of_budget() {
    let t0 = std::time::Instant::now();
    let err = eval_body("    while true do local s = string.rep('z', 1e5) end").unwrap_err();
    assert!(
        matches!(err, ScriptError::Budget { .. } | ScriptError::Memory { .. }),
        "{err}"
    );
    eprintln!("allocation-heavy loop stopped in {:?}", t0.elapsed());
}

#[test]
fn a_node_works_again_after_a_tripped_call() {
    let n = node(
        r#"return {
  name = "flaky",
  inputs = { { name = "spin", type = "bool" } },
  outputs = { { name = "out", type = "int" } },
  evaluate = function(i, p, c)
    if i.spin then while true do end end
    return { out = 42 }
  end,
}"#,
    );
    let ctx = CallContext::new("n", 0, 0.0);
    let spin = |b| params(&[("spin", ScriptValue::Bool(b))]);
    assert!(matches!(
        n.evaluate(&ctx, &spin(true), &BTreeMap::new()),
        Err(ScriptError::Budget { .. })
    ));
    let out = n.evaluate(&ctx, &spin(false), &BTreeMap::new()).unwrap();
    assert_eq!(out["out"], ScriptValue::Int(42));
}

#[test]
fn runaway_kernel_is_stopped_and_names_the_node() {
    let n = node(
        r#"return {
  name = "spin",
  kernel = {
    kind = "velocity",
    fn = function(x, y, z, t, p)
      while x < 1e30 do pcall(function() while true do end end) end
      return 0, 0, 0
    end,
  },
}"#,
    );
    let (pos, _) = test_particles(3 * BATCH, 1);
    let mut out = vec![Vec3::ZERO; pos.len()];
    let err = n
        .apply_velocity(
            &CallContext::new("spinner", 0, 0.0),
            &BTreeMap::new(),
            &pos,
            0.0,
            &mut out,
        )
        .unwrap_err();
    assert!(
        matches!(&err, ScriptError::Budget { node, .. } if node == "spinner"),
        "{err}"
    );
}

// ---------------------------------------------------------------- declarations

#[test]
fn examples_load_with_their_declarations() {
    let (nodes, errors) = load_dir(&Path::new(env!("CARGO_MANIFEST_DIR")).join("lua"));
    assert!(errors.is_empty(), "{errors:?}");
    let mut names: Vec<&str> = nodes.iter().map(|n| n.type_name.as_str()).collect();
    names.sort();
    assert_eq!(
        names,
        [
            "advect_points",
            "point_grid",
            "refine_band",
            "refine_region",
            "vortex_force",
            "wave_emitter"
        ]
    );
    let v = example("vortex_force.lua");
    assert_eq!(v.kernel, Some(KernelKind::Force));
    assert_eq!(v.category, "forces");
    assert_eq!(
        v.inputs[0].ty,
        PortType::Engine(floe::graph::EngineKind::Particles)
    );
    let strength = v.param("strength").unwrap();
    assert_eq!(strength.ty, PortType::Float);
    assert_eq!(strength.default, Some(ScriptValue::Float(2.0)));
    assert_eq!(strength.range, Some((-100.0, 100.0)));
    assert!(!strength.required);
    assert_eq!(
        v.param("center").unwrap().default,
        Some(ScriptValue::Vec3(Vec3::ZERO))
    );
    assert!(!v.doc.is_empty() && !strength.doc.is_empty());
    assert_eq!(
        example("refine_band.lua").param("max_level").unwrap().ty,
        PortType::Int
    );
}

#[test]
fn every_port_type_name_is_accepted() {
    for ty in floe::script::port_types() {
        let src = format!(
            "return {{ name = \"n\", inputs = {{ {{ name = \"x\", type = \"{}\", required = false }} }}, kernel = {{ kind = \"force\", fn = function() return 0, 0, 0 end }} }}",
            ty.name()
        );
        let n = node(&src);
        assert_eq!(n.inputs[0].ty, ty);
        assert_eq!(floe::script::parse_port_type(ty.name()), Some(ty));
    }
}

fn assert_decl(err: ScriptError, line: Option<u32>, needle: &str) {
    match &err {
        ScriptError::Declaration {
            file,
            line: l,
            message,
        } => {
            assert_eq!(file, "bad.lua");
            assert_eq!(*l, line, "{err}");
            assert!(message.contains(needle), "'{needle}' not in: {err}");
        }
        other => panic!("expected a declaration error, got {other}"),
    }
    assert!(err.to_string().starts_with("bad.lua"), "{err}");
}

#[test]
fn unknown_type_name_is_rejected_with_its_line() {
    let src = "return {\n  name = \"n\",\n  inputs = {\n    { name = \"a\", type = \"float\" },\n    { name = \"b\", type = \"flaot\" },\n  },\n  evaluate = function() return {} end,\n}";
    assert_decl(decl_err(src), Some(5), "unknown type name \"flaot\"");
}

#[test]
fn default_outside_range_is_rejected_with_its_line() {
    let src = "return {\n  name = \"n\",\n  params = {\n    { name = \"k\", type = \"float\", default = 5, range = { 0, 1 } },\n  },\n  evaluate = function() return {} end,\n}";
    assert_decl(
        decl_err(src),
        Some(4),
        "default 5 is outside the range [0, 1]",
    );
}

#[test]
fn bad_declarations_are_rejected() {
    let ev = "evaluate = function() return {} end";
    assert_decl(
        decl_err(&format!("return {{ {ev} }}")),
        None,
        "missing field 'name'",
    );
    assert_decl(
        decl_err("return 42"),
        Some(1),
        "must return a node description table",
    );
    assert_decl(
        decl_err(&format!(
            "return {{\n name = \"n\",\n ouputs = {{}},\n {ev} }}"
        )),
        Some(3),
        "unknown field 'ouputs'",
    );
    assert_decl(
        decl_err("return { name = \"n\" }"),
        None,
        "neither an 'evaluate' function nor a 'kernel'",
    );
    assert_decl(decl_err(&format!("return {{ name = \"n\", params = {{ {{ name = \"s\", type = \"string\", range = {{ 0, 1 }} }} }}, {ev} }}")), Some(1), "only allowed for int and float");
    assert_decl(decl_err(&format!("return {{ name = \"n\", params = {{ {{ name = \"s\", type = \"int\", default = 1.5 }} }}, {ev} }}")), Some(1), "default must be of type 'int'");
    assert_decl(decl_err(&format!("return {{ name = \"n\", params = {{ {{ name = \"s\", type = \"vec3\", default = \"up\" }} }}, {ev} }}")), Some(1), "default must be of type 'vec3'");
    assert_decl(decl_err(&format!("return {{ name = \"n\", params = {{ {{ name = \"s\", type = \"float\", deflaut = 1 }} }}, {ev} }}")), Some(1), "unknown field");
    assert_decl(
        decl_err(&format!(
            "return {{ name = \"n\", params = {{ {{ name = \"m\", type = \"mesh\" }} }}, {ev} }}"
        )),
        Some(1),
        "engine type 'mesh'",
    );
    assert_decl(decl_err(&format!("return {{ name = \"n\", inputs = {{ {{ name = \"a\", type = \"int\" }} }}, params = {{ {{ name = \"a\", type = \"int\" }} }}, {ev} }}")), Some(1), "declared twice");
    assert_decl(
        decl_err("return { name = \"n\", kernel = { kind = \"splash\", fn = function() end } }"),
        Some(1),
        "unknown kernel kind \"splash\"",
    );
    assert_decl(
        decl_err(
            "return { name = \"n\", kernel = { kind = \"force\", fn = print, make = print } }",
        ),
        Some(1),
        "fn and make; give exactly one",
    );
    assert_decl(
        decl_err("return { name = \"n\", kernel = { kind = \"force\" } }"),
        Some(1),
        "the kernel needs a function",
    );
    assert_decl(decl_err("return { name = \"n\", outputs = { { name = \"x\", type = \"float\" } }, kernel = { kind = \"force\", fn = function() end } }"), Some(1), "needs an 'evaluate' function");
    assert_decl(
        decl_err(&format!("return {{ name = \"9lives\", {ev} }}")),
        Some(1),
        "must start with a letter",
    );
}

#[test]
fn syntax_error_names_file_and_line() {
    let err = LuaNode::from_source(
        "broken.lua",
        "return {\n  name = \"n\",\n  evaluate = function(\n    return 1 +\n  end,\n}\n",
        small_limits(),
    )
    .unwrap_err();
    match &err {
        ScriptError::Syntax { file, line, .. } => {
            assert_eq!(file, "broken.lua");
            assert!(matches!(line, Some(4) | Some(5)), "{err}");
        }
        other => panic!("expected a syntax error, got {other}"),
    }
    assert!(err.to_string().starts_with("broken.lua:"), "{err}");
}

#[test]
fn error_while_loading_names_file_and_line() {
    let err = LuaNode::from_source(
        "top.lua",
        "local x = 1\nlocal y = x.field.sub\nreturn {}",
        small_limits(),
    )
    .unwrap_err();
    assert!(
        matches!(err, ScriptError::Runtime { line: Some(2), .. }),
        "{err}"
    );
}

#[test]
fn missing_file_is_an_io_error() {
    let err = LuaNode::load(Path::new("/nonexistent/floe/node.lua")).unwrap_err();
    assert!(matches!(err, ScriptError::Io { .. }), "{err}");
}

// ---------------------------------------------------------------- evaluate

const ALL_TYPES: &str = r#"return {
  name = "identity",
  inputs = {
    { name = "b", type = "bool" }, { name = "i", type = "int" }, { name = "f", type = "float" },
    { name = "v", type = "vec3" }, { name = "s", type = "string" }, { name = "ba", type = "bool[]" },
    { name = "ia", type = "int[]" }, { name = "fa", type = "float[]" }, { name = "va", type = "vec3[]" },
    { name = "sa", type = "string[]" }, { name = "mesh", type = "mesh", required = false },
  },
  outputs = {
    { name = "b", type = "bool" }, { name = "i", type = "int" }, { name = "f", type = "float" },
    { name = "v", type = "vec3" }, { name = "s", type = "string" }, { name = "ba", type = "bool[]" },
    { name = "ia", type = "int[]" }, { name = "fa", type = "float[]" }, { name = "va", type = "vec3[]" },
    { name = "sa", type = "string[]" }, { name = "len", type = "float" },
  },
  evaluate = function(i, p, c)
    local o = {}
    for k, v in pairs(i) do o[k] = v end
    o.len = length(i.v) + #i.va
    return o
  end,
}"#;

fn all_values() -> BTreeMap<String, ScriptValue> {
    params(&[
        ("b", ScriptValue::Bool(true)),
        ("i", ScriptValue::Int(-7)),
        ("f", ScriptValue::Float(0.25)),
        ("v", ScriptValue::Vec3(Vec3::new(3.0, 4.0, 0.0))),
        ("s", ScriptValue::Str("héllo".into())),
        ("ba", ScriptValue::BoolArray(vec![true, false])),
        ("ia", ScriptValue::IntArray(vec![1, 2, 3])),
        ("fa", ScriptValue::FloatArray(vec![0.5, -1.5])),
        ("va", ScriptValue::Vec3Array(vec![Vec3::X, Vec3::Y])),
        ("sa", ScriptValue::StrArray(vec!["a".into(), "b".into()])),
    ])
}

#[test]
fn evaluate_passes_every_value_type_both_ways() {
    let n = node(ALL_TYPES);
    let input = all_values();
    let out = n
        .evaluate(&CallContext::new("id", 3, 0.1), &input, &BTreeMap::new())
        .unwrap();
    for (k, v) in &input {
        assert_eq!(&out[k], v, "port {k}");
    }
    assert_eq!(out["len"], ScriptValue::Float(7.0));
}

#[test]
fn evaluate_checks_port_types_and_ranges() {
    let n = node(ALL_TYPES);
    let ctx = CallContext::new("id", 0, 0.0);
    let mut bad = all_values();
    bad.insert("i".into(), ScriptValue::Str("seven".into()));
    let err = n.evaluate(&ctx, &bad, &BTreeMap::new()).unwrap_err();
    assert!(
        matches!(&err, ScriptError::Port { port, node, .. } if port == "i" && node == "id"),
        "{err}"
    );
    assert!(
        err.to_string()
            .contains("expected a value of type 'int', got 'string'"),
        "{err}"
    );
    let mut missing = all_values();
    missing.remove("v");
    let err = n.evaluate(&ctx, &missing, &BTreeMap::new()).unwrap_err();
    assert!(
        matches!(&err, ScriptError::Port { port, .. } if port == "v"),
        "{err}"
    );
    let mut extra = all_values();
    extra.insert("zz".into(), ScriptValue::Int(1));
    assert!(matches!(
        n.evaluate(&ctx, &extra, &BTreeMap::new()),
        Err(ScriptError::Port { .. })
    ));

    let v = node(
        r#"return {
  name = "scale",
  params = { { name = "k", type = "float", default = 1, range = { 0, 10 } } },
  inputs = { { name = "x", type = "float", default = 2 } },
  outputs = { { name = "y", type = "float" } },
  evaluate = function(i, p) return { y = i.x * p.k } end,
}"#,
    );
    assert_eq!(
        v.evaluate(&ctx, &BTreeMap::new(), &BTreeMap::new())
            .unwrap()["y"],
        ScriptValue::Float(2.0)
    );
    let out = v
        .evaluate(
            &ctx,
            &params(&[("x", ScriptValue::Int(3))]),
            &params(&[("k", ScriptValue::Float(2.5))]),
        )
        .unwrap();
    assert_eq!(out["y"], ScriptValue::Float(7.5));
    let err = v
        .evaluate(
            &ctx,
            &BTreeMap::new(),
            &params(&[("k", ScriptValue::Float(11.0))]),
        )
        .unwrap_err();
    assert!(
        err.to_string().contains("outside the range [0, 10]"),
        "{err}"
    );
}

#[test]
fn evaluate_results_are_checked_against_outputs() {
    let ctx = CallContext::new("res", 0, 0.0);
    let mk = |ret: &str| {
        node(&format!(
            "return {{ name = \"r\", outputs = {{ {{ name = \"y\", type = \"vec3\" }} }},\n evaluate = function() return {ret} end }}"
        ))
    };
    let e = mk("{ y = 1 }")
        .evaluate(&ctx, &BTreeMap::new(), &BTreeMap::new())
        .unwrap_err();
    assert!(
        matches!(&e, ScriptError::Port { port, .. } if port == "y"),
        "{e}"
    );
    let e = mk("{}")
        .evaluate(&ctx, &BTreeMap::new(), &BTreeMap::new())
        .unwrap_err();
    assert!(e.to_string().contains("no value for this output"), "{e}");
    let e = mk("{ y = vec3(1, 2, 3), z = 1 }")
        .evaluate(&ctx, &BTreeMap::new(), &BTreeMap::new())
        .unwrap_err();
    assert!(
        matches!(&e, ScriptError::Port { port, .. } if port == "z"),
        "{e}"
    );
    let e = mk("7")
        .evaluate(&ctx, &BTreeMap::new(), &BTreeMap::new())
        .unwrap_err();
    assert!(
        matches!(&e, ScriptError::Runtime { line: Some(2), .. }),
        "{e}"
    );
    let ok = mk("{ y = vec3(1, 2, 3) }")
        .evaluate(&ctx, &BTreeMap::new(), &BTreeMap::new())
        .unwrap();
    assert_eq!(ok["y"], ScriptValue::Vec3(Vec3::new(1.0, 2.0, 3.0)));
}

#[test]
fn runtime_error_names_file_line_and_node() {
    let err =
        eval_body("    local t = nil\n    local x = t.field\n    return { out = x }").unwrap_err();
    match &err {
        ScriptError::Runtime {
            node,
            file,
            line,
            message,
        } => {
            assert_eq!(
                (node.as_str(), file.as_str(), *line),
                ("node7", "test.lua", Some(6))
            );
            assert!(message.contains("attempt to index nil"), "{message}");
        }
        other => panic!("expected a runtime error, got {other}"),
    }
    let shown = err.to_string();
    assert!(shown.starts_with("test.lua:6: node 'node7':"), "{shown}");
    let err = eval_body("    error('custom failure')").unwrap_err();
    assert!(
        matches!(&err, ScriptError::Runtime { line: Some(5), message, .. } if message.contains("custom failure")),
        "{err}"
    );
}

#[test]
fn rng_is_deterministic_per_node_and_frame() {
    let n = node(
        r#"return {
  name = "dice",
  outputs = { { name = "r", type = "float[]" } },
  evaluate = function()
    local r = {}
    for k = 1, 4 do r[k] = math.random() end
    r[5] = math.random(6)
    r[6] = math.random(10, 20)
    return { r = r }
  end,
}"#,
    );
    let run = |id: &str, frame| {
        n.evaluate(
            &CallContext::new(id, frame, 0.0),
            &BTreeMap::new(),
            &BTreeMap::new(),
        )
        .unwrap()["r"]
            .clone()
    };
    let a = run("a", 1);
    assert_eq!(
        a,
        run("a", 1),
        "same node and frame must draw the same numbers"
    );
    assert_ne!(a, run("a", 2), "another frame draws other numbers");
    assert_ne!(a, run("b", 1), "another node draws other numbers");
    let ScriptValue::FloatArray(v) = a else {
        panic!()
    };
    assert!(v[..4].iter().all(|x| (0.0..1.0).contains(x)));
    assert!((1.0..=6.0).contains(&v[4]) && v[4].fract() == 0.0);
    assert!((10.0..=20.0).contains(&v[5]) && v[5].fract() == 0.0);
    // Run on another thread (a fresh state): the same numbers.
    let other = std::thread::scope(|s| s.spawn(|| run("a", 1)).join().unwrap());
    assert_eq!(run("a", 1), other);
}

// ---------------------------------------------------------------- kernels

/// The vortex field of lua/vortex_force.lua written in Rust.
struct Vortex {
    center: Vec3,
    strength: f32,
    core: f32,
    pull: f32,
    lift: f32,
    drag: f32,
}

impl Vortex {
    fn accel(&self, p: Vec3, v: Vec3) -> Vec3 {
        let (rx, rz) = (p.x - self.center.x, p.z - self.center.z);
        let s = self.strength / (rx * rx + rz * rz + self.core * self.core);
        Vec3::new(
            -rz * s - self.pull * rx - self.drag * v.x,
            self.lift - self.drag * v.y,
            rx * s - self.pull * rz - self.drag * v.z,
        )
    }
}

fn assert_close(a: &[Vec3], b: &[Vec3]) {
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        let tol = 1e-4 * (1.0 + y.abs().max_element());
        assert!(
            (*x - *y).abs().max_element() <= tol,
            "element {i}: lua {x} rust {y}"
        );
    }
}

#[test]
fn vortex_kernel_equals_rust() {
    let n = example("vortex_force.lua");
    let (pos, vel) = test_particles(2 * BATCH + 123, 7);
    let center = Vec3::new(0.3, 0.0, -0.2);
    let prm = params(&[
        ("center", ScriptValue::Vec3(center)),
        ("strength", ScriptValue::Float(3.0)),
    ]);
    let mut out = vec![Vec3::ZERO; pos.len()];
    n.apply_force(
        &CallContext::new("vortex", 0, 0.0),
        &prm,
        &pos,
        &vel,
        0.5,
        &mut out,
    )
    .unwrap();
    let want: Vec<Vec3> = pos
        .iter()
        .zip(&vel)
        .map(|(&p, &v)| {
            Vortex {
                center,
                strength: 3.0,
                core: 0.1,
                pull: 0.5,
                lift: 0.3,
                drag: 0.1,
            }
            .accel(p, v)
        })
        .collect();
    assert_close(&out, &want);
}

#[test]
fn every_kernel_form_gives_the_same_field() {
    let body = "local rx, rz = px - p.cx, pz - p.cz\n local s = p.k / (rx * rx + rz * rz + 0.01)\n return -rz * s - 0.5 * rx - 0.1 * vx, 0.3 - 0.1 * vy, rx * s - 0.5 * rz - 0.1 * vz";
    let decl = |kernel: String| {
        node(&format!(
            "return {{ name = \"v\", params = {{ {{ name = \"cx\", type = \"float\", default = 0.2 }}, {{ name = \"cz\", type = \"float\", default = -0.1 }}, {{ name = \"k\", type = \"float\", default = 2 }} }},\n kernel = {{ kind = \"force\", {kernel} }} }}"
        ))
    };
    let forms = [
        decl(format!("fn = function(px, py, pz, vx, vy, vz, t, p)\n {body}\n end")),
        decl(format!("make = function(p) return function(px, py, pz, vx, vy, vz, t)\n {body}\n end end")),
        decl(format!(
            "batch = function(n, P, V, O, t, p) for i = 0, n - 1 do local o = 12 * i\n local px, py, pz = buffer.readf32(P, o), buffer.readf32(P, o + 4), buffer.readf32(P, o + 8)\n local vx, vy, vz = buffer.readf32(V, o), buffer.readf32(V, o + 4), buffer.readf32(V, o + 8)\n local ax, ay, az = (function() {body} end)()\n buffer.writef32(O, o, ax) buffer.writef32(O, o + 4, ay) buffer.writef32(O, o + 8, az) end end"
        )),
    ];
    assert_eq!(
        forms.iter().map(|n| n.kernel_form).collect::<Vec<_>>(),
        [KernelForm::Element, KernelForm::Factory, KernelForm::Batch]
    );
    let (pos, vel) = test_particles(2 * BATCH + 9, 4);
    let field = Vortex {
        center: Vec3::new(0.2, 0.0, -0.1),
        strength: 2.0,
        core: 0.1,
        pull: 0.5,
        lift: 0.3,
        drag: 0.1,
    };
    let want: Vec<Vec3> = pos
        .iter()
        .zip(&vel)
        .map(|(&p, &v)| field.accel(p, v))
        .collect();
    for n in &forms {
        let mut out = vec![Vec3::ZERO; pos.len()];
        n.apply_force(
            &CallContext::new("f", 0, 0.0),
            &BTreeMap::new(),
            &pos,
            &vel,
            0.0,
            &mut out,
        )
        .unwrap();
        assert_close(&out, &want);
    }
}

#[test]
fn batch_refine_kernel_output_is_checked_and_zeroed() {
    // Writes 5 for element 3 only: an invalid decision.
    let bad = node("return { name = \"r\", kernel = { kind = \"refine\",\n batch = function(n, P, L, S, O, p) if n > 3 then buffer.writei8(O, 3, 5) end end } }");
    let (pos, _) = test_particles(10, 1);
    let mut dec = vec![RefineDecision::Refine; 10];
    let err = bad
        .apply_refine(
            &CallContext::new("rb", 0, 0.0),
            &BTreeMap::new(),
            &pos,
            &[0; 10],
            &[0.0; 10],
            &mut dec,
        )
        .unwrap_err();
    assert!(
        matches!(&err, ScriptError::Runtime { line: Some(2), message, .. } if message.contains("element 3 got 5")),
        "{err}"
    );
    // Refines even levels only; elements it does not write are KEEP, never stale.
    let even = node("return { name = \"e\", kernel = { kind = \"refine\",\n batch = function(n, P, L, S, O, p) for i = 0, n - 1 do if buffer.readu8(L, i) % 2 == 0 then buffer.writei8(O, i, REFINE) end end end } }");
    let level: Vec<u8> = (0..10).collect();
    even.apply_refine(
        &CallContext::new("rb", 0, 0.0),
        &BTreeMap::new(),
        &pos,
        &level,
        &[0.0; 10],
        &mut dec,
    )
    .unwrap();
    let want: Vec<RefineDecision> = (0..10)
        .map(|l| {
            if l % 2 == 0 {
                RefineDecision::Refine
            } else {
                RefineDecision::Keep
            }
        })
        .collect();
    assert_eq!(dec, want);
}

#[test]
fn wave_emitter_kernel_equals_rust() {
    let n = example("wave_emitter.lua");
    let (pos, _) = test_particles(BATCH + 5, 9);
    let t = 0.7f32;
    let mut out = vec![Vec3::ZERO; pos.len()];
    n.apply_velocity(
        &CallContext::new("waves", 0, 0.0),
        &BTreeMap::new(),
        &pos,
        t,
        &mut out,
    )
    .unwrap();
    let want: Vec<Vec3> = pos
        .iter()
        .map(|p| {
            let (speed, amp, vert, k, w) = (
                1.0f64,
                0.5f64,
                0.5f64,
                std::f64::consts::TAU / 2.0,
                std::f64::consts::TAU / 1.5,
            );
            let phase = k * p.x as f64 - w * t as f64;
            let along = speed + amp * phase.sin();
            Vec3::new(along as f32, (amp * vert * phase.cos()) as f32, 0.0)
        })
        .collect();
    assert_close(&out, &want);
}

#[test]
fn refine_kernel_equals_rust() {
    let n = example("refine_band.lua");
    let count = 3 * BATCH + 17;
    let (pos, _) = test_particles(count, 11);
    let mut rng = floe::script::HostRng::new(5);
    let level: Vec<u8> = (0..count).map(|_| (rng.next_u64() % 6) as u8).collect();
    let sdf: Vec<f32> = (0..count)
        .map(|_| (rng.next_f64() * 2.0 - 1.0) as f32 * 0.05)
        .collect();
    let focus = Vec3::new(0.5, 0.0, 0.0);
    let prm = params(&[
        ("focus", ScriptValue::Vec3(focus)),
        ("focus_radius", ScriptValue::Float(1.0)),
        ("h0", ScriptValue::Float(0.5)),
    ]);
    let mut out = vec![RefineDecision::Keep; count];
    n.apply_refine(
        &CallContext::new("crit", 0, 0.0),
        &prm,
        &pos,
        &level,
        &sdf,
        &mut out,
    )
    .unwrap();
    let want: Vec<RefineDecision> = (0..count)
        .map(|i| {
            let h = 0.5 / 5f64.powi(level[i] as i32);
            let mut band = 2.0 * h;
            let d = pos[i] - focus;
            let (dx, dy, dz) = (d.x as f64, d.y as f64, d.z as f64);
            if dx * dx + dy * dy + dz * dz < 1.0 {
                band *= 2.0;
            }
            let s = (sdf[i] as f64).abs();
            if s < band {
                if level[i] < 4 {
                    RefineDecision::Refine
                } else {
                    RefineDecision::Keep
                }
            } else if s > 4.0 * band {
                RefineDecision::Coarsen
            } else {
                RefineDecision::Keep
            }
        })
        .collect();
    assert_eq!(out, want);
    // The test data exercises all three decisions.
    for d in [
        RefineDecision::Coarsen,
        RefineDecision::Keep,
        RefineDecision::Refine,
    ] {
        assert!(out.contains(&d), "{d:?} never chosen");
    }
}

const NOISY_FORCE: &str = r#"return {
  name = "noisy",
  params = { { name = "k", type = "float", default = 1 } },
  kernel = {
    kind = "force",
    fn = function(px, py, pz, vx, vy, vz, t, p)
      return px * p.k + math.random(), py + t, pz * vx + math.random() end,
  },
}"#;

fn run_on_threads(threads: usize, f: impl FnOnce() -> Vec<Vec3> + Send) -> Vec<Vec3> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

#[test]
fn kernel_results_are_identical_at_1_and_2_threads() {
    let (pos, vel) = test_particles(5 * BATCH + 77, 3);
    let vortex = example("vortex_force.lua");
    let noisy = node(NOISY_FORCE);
    for n in [&vortex, &noisy] {
        let run = || {
            let mut out = vec![Vec3::ZERO; pos.len()];
            n.apply_force(
                &CallContext::new("k", 4, 0.0),
                &BTreeMap::new(),
                &pos,
                &vel,
                0.25,
                &mut out,
            )
            .unwrap();
            out
        };
        let one = run_on_threads(1, run);
        let two = run_on_threads(2, run);
        let bits = |v: &[Vec3]| {
            v.iter()
                .flat_map(|p| p.to_array().map(f32::to_bits))
                .collect::<Vec<u32>>()
        };
        assert_eq!(
            bits(&one),
            bits(&two),
            "{}: results differ between 1 and 2 threads",
            n.type_name
        );
        assert_eq!(
            bits(&one),
            bits(&run_on_threads(2, run)),
            "{}: not reproducible",
            n.type_name
        );
    }
    // The random kernel really draws different numbers per element and per batch.
    let mut out = vec![Vec3::ZERO; pos.len()];
    noisy
        .apply_force(
            &CallContext::new("k", 4, 0.0),
            &BTreeMap::new(),
            &pos,
            &vel,
            0.25,
            &mut out,
        )
        .unwrap();
    let r: Vec<f32> = out.iter().zip(&pos).map(|(o, p)| o.x - p.x).collect();
    assert!(r[0] != r[1] && r[0] != r[BATCH] && r.iter().all(|x| (-1e-5..1.0 + 1e-5).contains(x)));
}

#[test]
fn kernel_errors_name_the_kernel_line_and_node() {
    let n = node("return {\n  name = \"bad\",\n  kernel = {\n    kind = \"force\",\n    fn = function(px, py, pz)\n      if px > 1.5 then error('too far') end\n      return px\n    end,\n  },\n}\n");
    let (pos, vel) = test_particles(100, 2);
    let mut out = vec![Vec3::ZERO; pos.len()];
    let ctx = CallContext::new("bad_node", 0, 0.0);
    let err = n
        .apply_force(&ctx, &BTreeMap::new(), &pos, &vel, 0.0, &mut out)
        .unwrap_err();
    // px ranges over [-2, 2), so the first failure is either the error or the short return.
    match &err {
        ScriptError::Runtime {
            node,
            line,
            message,
            ..
        } => {
            assert_eq!(node, "bad_node");
            assert!(
                (*line == Some(6) && message.contains("too far"))
                    || (*line == Some(5) && message.contains("three numbers")),
                "{err}"
            );
        }
        other => panic!("expected a runtime error, got {other}"),
    }
    let small: Vec<Vec3> = pos
        .iter()
        .map(|p| Vec3::new(p.x.min(1.0), p.y, p.z))
        .collect();
    let err = n
        .apply_force(&ctx, &BTreeMap::new(), &small, &vel, 0.0, &mut out)
        .unwrap_err();
    assert!(
        matches!(&err, ScriptError::Runtime { line: Some(5), message, .. } if message.contains("must return three numbers")),
        "{err}"
    );

    let r = node(
        "return { name = \"r\", kernel = { kind = \"refine\",\n fn = function() return 2 end } }",
    );
    let mut dec = vec![RefineDecision::Keep; 10];
    let err = r
        .apply_refine(
            &ctx,
            &BTreeMap::new(),
            &pos[..10],
            &[0; 10],
            &[0.0; 10],
            &mut dec,
        )
        .unwrap_err();
    assert!(
        matches!(&err, ScriptError::Runtime { line: Some(2), message, .. } if message.contains("COARSEN")),
        "{err}"
    );
}

#[test]
fn kernel_make_must_return_a_function() {
    let n = node("return { name = \"m\", kernel = { kind = \"velocity\",\n make = function(p) return 3 end } }");
    let (pos, _) = test_particles(4, 1);
    let mut out = vec![Vec3::ZERO; 4];
    let err = n
        .apply_velocity(
            &CallContext::new("mk", 0, 0.0),
            &BTreeMap::new(),
            &pos,
            0.0,
            &mut out,
        )
        .unwrap_err();
    assert!(
        matches!(&err, ScriptError::Runtime { line: Some(2), message, .. } if message.contains("kernel.make must return")),
        "{err}"
    );
}

#[test]
fn kernel_inputs_are_checked() {
    let n = example("vortex_force.lua");
    let ctx = CallContext::new("v", 0, 0.0);
    let (pos, vel) = test_particles(10, 1);
    let mut out = vec![Vec3::ZERO; 9];
    let err = n
        .apply_force(&ctx, &BTreeMap::new(), &pos, &vel, 0.0, &mut out)
        .unwrap_err();
    assert!(matches!(err, ScriptError::Length { .. }), "{err}");
    let mut out = vec![Vec3::ZERO; 10];
    let err = n
        .apply_velocity(&ctx, &BTreeMap::new(), &pos, 0.0, &mut out)
        .unwrap_err();
    assert!(err.to_string().contains("'force' kernel"), "{err}");
    let err = n
        .apply_force(
            &ctx,
            &params(&[("strength", ScriptValue::Float(1e6))]),
            &pos,
            &vel,
            0.0,
            &mut out,
        )
        .unwrap_err();
    assert!(
        matches!(&err, ScriptError::Port { port, .. } if port == "strength"),
        "{err}"
    );
    // Empty input is fine.
    n.apply_force(&ctx, &BTreeMap::new(), &[], &[], 0.0, &mut [])
        .unwrap();
}

#[test]
fn kernel_cannot_keep_state_in_globals() {
    let n = node("return { name = \"counter\", kernel = { kind = \"velocity\",\n fn = function(x, y, z)\n count = (count or 0) + 1\n return count, 0, 0 end } }");
    let (pos, _) = test_particles(4, 1);
    let mut out = vec![Vec3::ZERO; 4];
    let err = n
        .apply_velocity(
            &CallContext::new("c", 0, 0.0),
            &BTreeMap::new(),
            &pos,
            0.0,
            &mut out,
        )
        .unwrap_err();
    assert!(
        matches!(&err, ScriptError::Runtime { line: Some(3), message, .. } if message.contains("readonly")),
        "{err}"
    );
}
