//! PLY particle output and input at one million particles (position, one scalar, one vector).

use criterion::{criterion_group, criterion_main, Criterion};
use floe::io::{parse_ply_particles, ply_particles_to_bytes, Particles};
use floe::math::Vec3;
use std::hint::black_box;

fn particles(n: usize) -> Particles {
    let p = |i: usize| Vec3::new(i as f32, (i * 7 % 1000) as f32, (i * 13 % 997) as f32);
    Particles {
        positions: (0..n).map(p).collect(),
        scalars: vec![("density".into(), (0..n).map(|i| i as f32 * 0.5).collect())],
        vectors: vec![("v".into(), (0..n).map(|i| p(i) * 0.25).collect())],
    }
}

fn bench(c: &mut Criterion) {
    let ps = particles(1_000_000);
    let bytes = ply_particles_to_bytes(&ps).unwrap();
    let mut g = c.benchmark_group("ply_particles_1M");
    g.sample_size(10);
    g.bench_function("to_bytes", |b| {
        b.iter(|| ply_particles_to_bytes(black_box(&ps)).unwrap())
    });
    g.bench_function("parse", |b| {
        b.iter(|| parse_ply_particles(black_box(&bytes), "bench.ply").unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
