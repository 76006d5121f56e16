//! Criterion benchmark of the liquid step (issue 8): one frame of the fixed comparison scene
//! (graphs/bench_dam_break.json: a 1 m cube, a water block of 0.25 × 0.5 × 1 m, uniform voxels
//! of 1/N m, 8 particles per voxel, steps at CFL 5, pressure to 1e-6) from the state after a
//! few frames, and the seconds each stage of that frame took.
//!
//! N = 32 by default so `cargo bench` stays short on 2 cores; `FLOE_BENCH_SIZE=64` (or 128) is
//! the issue's scene.
//!
//! ```text
//! FLOE_BENCH_SIZE=64 cargo bench --bench flip -- --warm-up-time 1 --measurement-time 10
//! ```

use criterion::{criterion_group, criterion_main, Criterion};
use floe::flip::{Adaptivity, Effects, LiquidParams, LiquidSetup, LiquidState};
use floe::levelset::{Collider, Motion, Primitive, Transform};
use floe::math::{Aabb, DVec3};

fn scene(n: f64) -> LiquidState {
    let block = Collider {
        shape: Primitive::Box {
            half: DVec3::new(0.125, 0.25, 0.5),
        },
        motion: Motion::fixed(Transform {
            translation: DVec3::new(0.125, 0.25, 0.5),
            ..Transform::default()
        }),
    };
    let setup = LiquidSetup {
        bounds: Aabb::new(DVec3::ZERO, DVec3::ONE),
        finest_voxel: 1.0 / n,
        levels: 2,
        adaptivity: Adaptivity::Uniform { level: 1 },
        fill: Some(block),
        fill_velocity: DVec3::ZERO,
    };
    let params = LiquidParams {
        step_cfl: 5.0,
        ..LiquidParams::default()
    };
    LiquidState::new(&setup, params).expect("the bench scene is valid")
}

fn bench(c: &mut Criterion) {
    let n: f64 = std::env::var("FLOE_BENCH_SIZE")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(32.0);
    let mut base = scene(n);
    // A few frames in, the column is collapsing and the flow is fast.
    for _ in 0..3 {
        base.advance(1.0 / 30.0, &Effects::default())
            .expect("the bench scene steps");
    }
    let mut g = c.benchmark_group("flip/dam_break");
    g.sample_size(10);
    let mut last = None;
    g.bench_function(format!("frame_{n}"), |b| {
        b.iter_batched(
            || base.clone(),
            |mut s| {
                s.advance(1.0 / 30.0, &Effects::default())
                    .expect("the bench scene steps");
                last = Some(s.last.clone());
            },
            criterion::BatchSize::LargeInput,
        )
    });
    g.finish();
    if let Some(r) = last {
        let substeps = r.steps.max(1) as f64;
        eprintln!(
            "flip/dam_break/frame_{n}: {} particles, {} leaf voxels, {} steps; per step:",
            r.particles,
            r.leaf_voxels.iter().sum::<usize>(),
            r.steps
        );
        for (name, secs) in r.times.named() {
            eprintln!(
                "  {name:<12} {:>9.2} ms  {:>7.3} µs/particle",
                secs / substeps * 1e3,
                secs / substeps / r.particles.max(1) as f64 * 1e6
            );
        }
        eprintln!(
            "  {:<12} {:>9.2} ms  {:>7.3} µs/particle (wall; × threads for core-µs)",
            "total",
            r.times.total() / substeps * 1e3,
            r.times.total() / substeps / r.particles.max(1) as f64 * 1e6
        );
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
