//! Engine overhead per node evaluation: 1000 cheap nodes in a chain and 1000 independent cheap
//! nodes, on a cache miss (every input changes every frame) and on a hit (the inputs' content
//! is unchanged, so each node is looked up by hash and reused).
//!
//! `cargo bench --bench graph -- --warm-up-time 1 --measurement-time 3 graph/overhead`
//! Throughput is reported per node (elements = 1000).

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use floe::graph::{compile_str, ExecOptions, Executor, Plan, Registry};

const N: usize = 1000;

/// `frame → [scale] → 1000 × math.add`, as a chain or side by side. With `hit`, the scale is 0,
/// so every add sees the same input each frame.
fn graph(wide: bool, hit: bool) -> String {
    let mut nodes = vec![
        r#"{"id": "f", "type": "time.frame"}"#.to_string(),
        format!(
            r#"{{"id": "scale", "type": "math.mul", "params": {{"b": {}}}}}"#,
            if hit { 0 } else { 1 }
        ),
    ];
    let mut conns = vec![r#"{"from": "f.out", "to": "scale.a"}"#.to_string()];
    let mut terms = Vec::new();
    for i in 0..N {
        nodes.push(format!(
            r#"{{"id": "n{i}", "type": "math.add", "params": {{"b": 1}}}}"#
        ));
        let from = if wide || i == 0 {
            "scale.out".to_string()
        } else {
            format!("n{}.out", i - 1)
        };
        conns.push(format!(r#"{{"from": "{from}", "to": "n{i}.a"}}"#));
        if wide {
            terms.push(format!(r#""t{i}": "n{i}.out""#));
        }
    }
    if !wide {
        terms.push(format!(r#""end": "n{}.out""#, N - 1));
    }
    format!(
        r#"{{"format": "floe-graph", "version": 1, "nodes": [{}], "connections": [{}], "terminals": {{{}}}}}"#,
        nodes.join(","),
        conns.join(","),
        terms.join(",")
    )
}

fn plan(wide: bool, hit: bool) -> Plan {
    let mut reg = Registry::new();
    floe::ops::register_builtins(&mut reg);
    match compile_str(&graph(wide, hit), None, &reg) {
        Ok(p) => p,
        Err(e) => panic!("benchmark graph does not compile: {e:?}"),
    }
}

fn overhead(c: &mut Criterion) {
    for (name, wide) in [("chain_1000", false), ("wide_1000", true)] {
        let mut group = c.benchmark_group(format!("graph/overhead/{name}"));
        group.throughput(Throughput::Elements(N as u64));
        for (case, hit) in [("miss", false), ("hit", true)] {
            let p = plan(wide, hit);
            let mut ex = match Executor::new(&p, ExecOptions::default()) {
                Ok(ex) => ex,
                Err(e) => panic!("{e:?}"),
            };
            // Frame 0 fills the cache, so that every measured frame is a pure miss or hit.
            if ex.run_frame(0).is_err() {
                panic!("{name}/{case}: frame 0 failed");
            }
            let mut frame = 0i64;
            group.bench_function(case, |b| {
                b.iter(|| {
                    frame += 1;
                    let r = ex.run_frame(frame).map(|r| (r.evaluated, r.cache_hits));
                    black_box(r).ok()
                })
            });
            // Check that the case measures what its name says.
            let r = ex
                .run_frame(frame + 1)
                .ok()
                .map(|r| (r.evaluated, r.cache_hits));
            let expect = if hit { (2, N) } else { (N + 2, 0) };
            assert_eq!(r, Some(expect), "{name}/{case}");
        }
        group.finish();
    }
}

criterion_group!(benches, overhead);
criterion_main!(benches);
