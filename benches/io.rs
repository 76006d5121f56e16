//! PLY particle output and input at one million particles (position, one scalar, one vector),
//! and a 512-pixel preview slice of an adaptive sphere band tree (render and PNG encoding).

use criterion::{criterion_group, criterion_main, Criterion};
use floe::io::png_to_bytes;
use floe::io::preview::{render_slice, SliceView};
use floe::io::{parse_ply_particles, ply_particles_to_bytes, Particles};
use floe::math::{DVec3, Vec3};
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

    let tree = floe::ops::sphere_band_tree(DVec3::new(0.1, 0.2, 0.3), 1.0, 1.0, 4, 2.0).unwrap();
    let view = SliceView::covering(&tree, 2, 0.3, 512).unwrap();
    let img = render_slice(&tree, &view, Some("sdf"), &[]).unwrap();
    let mut g = c.benchmark_group("preview_512");
    g.sample_size(10);
    g.bench_function("render_slice", |b| {
        b.iter(|| render_slice(black_box(&tree), &view, Some("sdf"), &[]).unwrap())
    });
    g.bench_function("png_encode", |b| {
        b.iter(|| png_to_bytes(black_box(&img)).unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
