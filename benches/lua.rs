//! Lua node costs: the vortex force field over 1M particles in Lua and in Rust (same batches,
//! same rayon pool), the same kernel as a graph node on `vec3[]` values (with the f64 ↔ f32
//! conversion and the fresh output array), and the per-call overhead of a graph-level
//! `evaluate`.
//!
//! `cargo bench --bench lua -- --warm-up-time 1 --measurement-time 3`

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use floe::script::{CallContext, HostRng, Limits, LuaNode, ScriptValue, BATCH};
use glam::Vec3;
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::hint::black_box;
use std::path::Path;

const N: usize = 1_000_000;

/// lua/vortex_force.lua's field (default parameters) as a `make` kernel.
const MAKE_FORM: &str = r#"return { name = "v", kernel = { kind = "force",
  make = function(p)
    local cx, cz, strength, core2, pull, lift, drag = 0, 0, 2.0, 0.01, 0.5, 0.3, 0.1
    return function(px: number, py: number, pz: number, vx: number, vy: number, vz: number, t: number)
      local rx, rz = px - cx, pz - cz
      local s = strength / (rx * rx + rz * rz + core2)
      return -rz * s - pull * rx - drag * vx, lift - drag * vy, rx * s - pull * rz - drag * vz
    end
  end } }"#;

/// lua/vortex_force.lua with its default parameters, in Rust.
fn vortex(p: Vec3, v: Vec3) -> Vec3 {
    let (center, strength, core, pull, lift, drag) =
        (Vec3::ZERO, 2.0f32, 0.1f32, 0.5f32, 0.3f32, 0.1f32);
    let (rx, rz) = (p.x - center.x, p.z - center.z);
    let s = strength / (rx * rx + rz * rz + core * core);
    Vec3::new(
        -rz * s - pull * rx - drag * v.x,
        lift - drag * v.y,
        rx * s - pull * rz - drag * v.z,
    )
}

fn particles() -> (Vec<Vec3>, Vec<Vec3>) {
    let mut rng = HostRng::new(42);
    let mut r = || (rng.next_f64() * 4.0 - 2.0) as f32;
    let p: Vec<Vec3> = (0..N).map(|_| Vec3::new(r(), r(), r())).collect();
    let v: Vec<Vec3> = (0..N).map(|_| Vec3::new(r(), r(), r())).collect();
    (p, v)
}

fn kernel(c: &mut Criterion) {
    let node = LuaNode::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("lua/vortex_force.lua"))
        .expect("example loads");
    let (pos, vel) = particles();
    let mut out = vec![Vec3::ZERO; N];
    let ctx = CallContext::new("vortex", 0, 0.0);
    let params = BTreeMap::new();
    let mut g = c.benchmark_group("lua/kernel");
    g.throughput(Throughput::Elements(N as u64));
    g.sample_size(10);
    g.bench_function("force_field", |b| {
        b.iter(|| {
            node.apply_force(&ctx, &params, &pos, &vel, 0.5, &mut out)
                .expect("kernel runs")
        })
    });
    // The same kernel as a graph node type, on graph arrays (f64 vec3s, converted to f32 and
    // back, output in a fresh array).
    let graph_node = floe::script::LuaNodeType::from_node(&node)
        .expect("adapts")
        .pop()
        .expect("one kernel node type");
    let to_graph = |a: &[Vec3]| {
        floe::graph::Value::Vec3Array(std::sync::Arc::new(
            a.iter().map(|v| v.as_dvec3()).collect(),
        ))
    };
    let (gpos, gvel) = (to_graph(&pos), to_graph(&vel));
    let gparams: Vec<floe::graph::Value> = {
        use floe::graph::NodeType;
        graph_node
            .spec()
            .params
            .iter()
            .map(|p| p.default.clone().expect("every parameter has a default"))
            .collect()
    };
    g.bench_function("force_field_graph_node", |b| {
        use floe::graph::NodeType;
        let ctx = floe::graph::EvalContext {
            frame: 12,
            time: 0.5,
            fps: 24.0,
            seed: 7,
            node_id: "vortex",
            out_dir: Path::new("."),
            doc_dir: None,
        };
        b.iter(|| {
            let inputs = floe::graph::Inputs {
                inputs: vec![gpos.clone(), gvel.clone(), floe::graph::Value::Float(0.5)],
                params: &gparams,
            };
            black_box(graph_node.evaluate(&ctx, inputs).expect("kernel runs"))
        })
    });
    // The same field in the `make` form: a function per particle, parameters as upvalues.
    let make = LuaNode::from_source("make.lua", MAKE_FORM, Limits::default()).expect("loads");
    g.bench_function("force_field_make", |b| {
        b.iter(|| {
            make.apply_force(&ctx, &params, &pos, &vel, 0.5, &mut out)
                .expect("kernel runs")
        })
    });
    // The same field in the `fn` form, reading parameters from the table per particle.
    let per_element = LuaNode::from_source(
        "fn_params.lua",
        r#"return { name = "v", params = {
    { name = "center", type = "vec3", default = vec3(0, 0, 0) },
    { name = "strength", type = "float", default = 2.0 }, { name = "core", type = "float", default = 0.1 },
    { name = "pull", type = "float", default = 0.5 }, { name = "lift", type = "float", default = 0.3 },
    { name = "drag", type = "float", default = 0.1 } },
  kernel = { kind = "force",
  fn = function(px: number, py: number, pz: number, vx: number, vy: number, vz: number, t: number, p)
    local c = p.center
    local rx, rz = px - c.x, pz - c.z
    local s = p.strength / (rx * rx + rz * rz + p.core * p.core)
    return -rz * s - p.pull * rx - p.drag * vx, p.lift - p.drag * vy, rx * s - p.pull * rz - p.drag * vz
  end } }"#,
        Limits::default(),
    )
    .expect("loads");
    g.bench_function("force_field_fn_params", |b| {
        b.iter(|| {
            per_element
                .apply_force(&ctx, &params, &pos, &vel, 0.5, &mut out)
                .expect("kernel runs")
        })
    });
    // The data path alone: buffers in and out, the driver loop, one call per particle.
    let empty = LuaNode::from_source(
        "empty.lua",
        r#"return { name = "v", kernel = { kind = "force",
  fn = function(px: number, py: number, pz: number, vx: number, vy: number, vz: number, t: number, p)
    return px, py, pz
  end } }"#,
        Limits::default(),
    )
    .expect("loads");
    g.bench_function("force_field_empty", |b| {
        b.iter(|| {
            empty
                .apply_force(&ctx, &params, &pos, &vel, 0.5, &mut out)
                .expect("kernel runs")
        })
    });
    g.bench_function("force_field_rust", |b| {
        b.iter(|| {
            out.par_chunks_mut(BATCH)
                .enumerate()
                .for_each(|(k, chunk)| {
                    let base = k * BATCH;
                    for (i, o) in chunk.iter_mut().enumerate() {
                        *o = vortex(pos[base + i], vel[base + i]);
                    }
                });
            black_box(&out);
        })
    });
    g.finish();
}

fn evaluate(c: &mut Criterion) {
    let node = LuaNode::from_source(
        "overhead.lua",
        r#"return {
  name = "scale",
  inputs = { { name = "x", type = "float", default = 0 } },
  params = { { name = "k", type = "float", default = 2, range = { -10, 10 } } },
  outputs = { { name = "y", type = "float" } },
  evaluate = function(i, p, ctx) return { y = i.x * p.k } end,
}"#,
        Limits::default(),
    )
    .expect("node loads");
    let ctx = CallContext::new("scale1", 0, 0.0);
    let inputs: BTreeMap<String, ScriptValue> = [("x".to_string(), ScriptValue::Float(1.5))].into();
    let params: BTreeMap<String, ScriptValue> = [("k".to_string(), ScriptValue::Float(3.0))].into();
    let mut g = c.benchmark_group("lua/evaluate");
    g.bench_function(BenchmarkId::from_parameter("overhead"), |b| {
        b.iter(|| {
            node.evaluate(&ctx, black_box(&inputs), &params)
                .expect("evaluate runs")
        })
    });
    g.finish();
}

criterion_group!(benches, kernel, evaluate);
criterion_main!(benches);
