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
//!
//! `flip/colliders`: one frame of an adaptive pool (1 × 0.5 × 0.5 m, 2 levels, finest 1/32 m)
//! with 0, 1 and 8 balls in it, every ball refining with its own channel (band 2), and 8 balls
//! that do not refine: what each collider costs the step (its refinement channel, the solid
//! distance and the face velocities).

use criterion::{criterion_group, criterion_main, Criterion};
use floe::flip::{
    Adaptivity, ColliderBand, ColliderRefine, Effects, LiquidParams, LiquidSetup, LiquidState,
    COLLIDER,
};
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
        fill: vec![block],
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

/// The pool of `flip/colliders` and its balls (in the water and above it, at rest).
fn pool() -> (LiquidState, Vec<Collider>) {
    let water = Collider {
        shape: Primitive::Box {
            half: DVec3::new(0.5, 0.1, 0.25),
        },
        motion: Motion::fixed(Transform {
            translation: DVec3::new(0.5, 0.1, 0.25),
            ..Transform::default()
        }),
    };
    let setup = LiquidSetup {
        bounds: Aabb::new(DVec3::ZERO, DVec3::new(1.0, 0.5, 0.5)),
        finest_voxel: 1.0 / 32.0,
        levels: 2,
        adaptivity: Adaptivity::Adaptive {
            surface_band: 3.0,
            finest_level: 1,
            min_liquid_level: 0,
            colliders: vec![ColliderBand {
                channel: COLLIDER.into(),
                band: 2.0,
                finest_level: 1,
            }],
        },
        fill: vec![water],
        fill_velocity: DVec3::ZERO,
    };
    let params = LiquidParams {
        step_cfl: 5.0,
        ..LiquidParams::default()
    };
    let state = LiquidState::new(&setup, params).expect("the pool is valid");
    let balls = (0..8)
        .map(|i| Collider {
            shape: Primitive::Sphere { radius: 0.05 },
            motion: Motion::fixed(Transform {
                translation: DVec3::new(0.1 + 0.115 * i as f64, 0.15 + 0.1 * (i % 3) as f64, 0.25),
                ..Transform::default()
            }),
        })
        .collect();
    (state, balls)
}

fn bench_colliders(c: &mut Criterion) {
    let (base, balls) = pool();
    let off = [ColliderRefine::Off; 8];
    let mut g = c.benchmark_group("flip/colliders");
    g.sample_size(10);
    let cases: [(&str, &[Collider], &[ColliderRefine]); 4] = [
        ("none", &[], &[]),
        ("one", &balls[..1], &[]),
        ("eight", &balls[..], &[]),
        ("eight_off", &balls[..], &off),
    ];
    for (name, colliders, refine) in cases {
        let effects = Effects {
            colliders,
            collider_refine: refine,
            ..Effects::default()
        };
        // The tree settles around the balls first (refinement moves one level per step).
        let mut start = base.clone();
        for _ in 0..2 {
            start.advance(1.0 / 30.0, &effects).expect("the pool steps");
        }
        let mut last = None;
        g.bench_function(name, |b| {
            b.iter_batched(
                || start.clone(),
                |mut s| {
                    s.advance(1.0 / 30.0, &effects).expect("the pool steps");
                    last = Some(s.last.clone());
                },
                criterion::BatchSize::LargeInput,
            )
        });
        if let Some(r) = last {
            eprintln!(
                "flip/colliders/{name}: {} leaf voxels, refine {:.2} ms, colliders {:.2} ms, \
                 total {:.2} ms",
                r.leaf_voxels.iter().sum::<usize>(),
                r.times.refine * 1e3,
                r.times.colliders * 1e3,
                r.times.total() * 1e3
            );
        }
    }
    g.finish();
}

criterion_group!(benches, bench, bench_colliders);
criterion_main!(benches);
