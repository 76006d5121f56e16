//! Tile tree benchmarks: stencil sweeps via haloed tiles vs a dense grid, point sampling,
//! halo construction and building a refined tree.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use floe::math::{DVec3, I64Vec3, Interp};
use floe::tree::{ChannelSpec, Restriction, TileId, TileTree, TreeSpec, NONE};
use rayon::prelude::*;
use std::hint::black_box;

const N: usize = 125;

fn field(p: DVec3) -> f32 {
    ((p.x * 0.11).sin() * (p.y * 0.07).cos() + 0.01 * p.z) as f32
}

/// 25³ level-0 tiles: a uniform 125³ grid of unit voxels.
fn uniform_tree() -> TileTree {
    let mut roots = Vec::new();
    for z in 0..25 {
        for y in 0..25 {
            for x in 0..25 {
                roots.push(I64Vec3::new(x, y, z));
            }
        }
    }
    let spec = TreeSpec::new(DVec3::ZERO, 1.0, 7).unwrap();
    let mut tree = TileTree::new(spec, &roots).unwrap();
    for name in ["u", "lap"] {
        tree.add_channel(ChannelSpec::new(
            name,
            0.0f32,
            Restriction::Mean,
            Interp::Linear,
        ))
        .unwrap();
    }
    tree.fill(field, "u").unwrap();
    tree
}

fn tree_laplacian(tree: &mut TileTree) {
    tree.map_halo::<f32, f32>("u", "lap", 0, Interp::Linear, |_, h, out| {
        let v = &h.values;
        for z in 0..5 {
            for y in 0..5 {
                let o = (z * 5 + y) * 5;
                let c0 = ((z + 1) * 7 + (y + 1)) * 7 + 1;
                for x in 0..5 {
                    let c = c0 + x;
                    out[o + x] = v[c + 1] + v[c - 1] + v[c + 7] + v[c - 7] + v[c + 49] + v[c - 49]
                        - 6.0 * v[c];
                }
            }
        }
    })
    .unwrap();
}

fn dense_laplacian(u: &[f32], out: &mut [f32]) {
    let at = |x: isize, y: isize, z: isize| -> f32 {
        if x < 0 || y < 0 || z < 0 || x >= N as isize || y >= N as isize || z >= N as isize {
            0.0
        } else {
            u[(z as usize * N + y as usize) * N + x as usize]
        }
    };
    out.par_chunks_mut(N * N).enumerate().for_each(|(z, slab)| {
        let z = z as isize;
        for y in 0..N as isize {
            let row = &mut slab[y as usize * N..(y as usize + 1) * N];
            let interior = y > 0 && z > 0 && y < N as isize - 1 && z < N as isize - 1;
            for x in 0..N as isize {
                let i = ((z as usize * N) + y as usize) * N + x as usize;
                row[x as usize] = if interior && x > 0 && x < N as isize - 1 {
                    u[i + 1] + u[i - 1] + u[i + N] + u[i - N] + u[i + N * N] + u[i - N * N]
                        - 6.0 * u[i]
                } else {
                    at(x + 1, y, z)
                        + at(x - 1, y, z)
                        + at(x, y + 1, z)
                        + at(x, y - 1, z)
                        + at(x, y, z + 1)
                        + at(x, y, z - 1)
                        - 6.0 * at(x, y, z)
                };
            }
        }
    });
}

fn sweep(c: &mut Criterion) {
    let mut tree = uniform_tree();
    let mut dense = vec![0.0f32; N * N * N];
    for z in 0..N {
        for y in 0..N {
            for x in 0..N {
                dense[(z * N + y) * N + x] =
                    field(DVec3::new(x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5));
            }
        }
    }
    let mut out = vec![0.0f32; N * N * N];
    // Both give the same Laplacian (background 0 outside the grid).
    tree_laplacian(&mut tree);
    dense_laplacian(&dense, &mut out);
    let lap = tree.channel::<f32>("lap").unwrap();
    let topo = tree.topology();
    for t in topo.level_tiles(0).step_by(97) {
        let o = topo.tile_origin_voxel(t).unwrap();
        for v in 0..125 {
            let g = o + floe::math::voxel_local(v);
            let d = out[(g.z as usize * N + g.y as usize) * N + g.x as usize];
            assert!((lap.block(t).unwrap()[v] - d).abs() < 1e-5);
        }
    }
    let mut g = c.benchmark_group("tiletree/sweep");
    g.throughput(Throughput::Elements((N * N * N) as u64));
    g.bench_function("tree_uniform", |b| b.iter(|| tree_laplacian(&mut tree)));
    g.bench_function("dense", |b| {
        b.iter(|| dense_laplacian(black_box(&dense), &mut out))
    });
    g.finish();
}

/// Sphere band refined to `levels − 1` around a sphere of radius `r`.
fn sphere_tree(r: f64, levels: u8) -> TileTree {
    let spec = TreeSpec::new(DVec3::splat(-5.0), 1.0, 7).unwrap();
    let mut roots = Vec::new();
    for z in 0..2 {
        for y in 0..2 {
            for x in 0..2 {
                roots.push(I64Vec3::new(x, y, z));
            }
        }
    }
    TileTree::build(spec, &roots, |v| {
        v.level + 1 < levels && (v.centre.length() - r).abs() < 1.0 * v.size
    })
    .unwrap()
}

fn sample(c: &mut Criterion) {
    let mut tree = sphere_tree(2.0, 3);
    tree.add_channel(ChannelSpec::new(
        "sdf",
        0.0f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    tree.fill(|p| (p.length() - 2.0) as f32, "sdf").unwrap();
    let mut s = 0x1234_5678u64;
    let mut rnd = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    // Random points in the refined band (where the jumps are).
    let pts: Vec<DVec3> = (0..10_000)
        .map(|_| {
            let d = DVec3::new(rnd() - 0.5, rnd() - 0.5, rnd() - 0.5).normalize_or(DVec3::X);
            d * (2.0 + (rnd() - 0.5) * 0.4)
        })
        .collect();
    let mut g = c.benchmark_group("tiletree/sample");
    g.throughput(Throughput::Elements(pts.len() as u64));
    for (name, kind) in [("linear", Interp::Linear), ("quadratic", Interp::Quadratic)] {
        g.bench_function(name, |b| {
            b.iter(|| {
                let mut acc = tree.accessor::<f32>("sdf").unwrap();
                let mut sum = 0.0f32;
                for &p in &pts {
                    sum += acc.sample(p, kind);
                }
                black_box(sum)
            })
        });
    }
    g.finish();
}

fn halo(c: &mut Criterion) {
    let tree = uniform_tree();
    let topo = tree.topology();
    let interior: Vec<TileId> = topo
        .level_tiles(0)
        .filter(|&t| topo.neighbors(t).unwrap().iter().all(|&n| n != NONE))
        .take(1000)
        .collect();
    let mut adaptive = sphere_tree(2.0, 3);
    adaptive
        .add_channel(ChannelSpec::new(
            "sdf",
            0.0f32,
            Restriction::Mean,
            Interp::Linear,
        ))
        .unwrap();
    adaptive.fill(|p| (p.length() - 2.0) as f32, "sdf").unwrap();
    let at = adaptive.topology();
    let jumps: Vec<TileId> = at
        .level_tiles(2)
        .filter(|&t| at.neighbors(t).unwrap().contains(&NONE))
        .take(1000)
        .collect();
    let mut g = c.benchmark_group("tiletree/halo");
    let mut buf = floe::tree::Halo::new(0.0f32);
    g.throughput(Throughput::Elements(interior.len() as u64));
    g.bench_function("same_level", |b| {
        let ch = tree.channel::<f32>("u").unwrap();
        b.iter(|| {
            for &t in &interior {
                floe::tree::build_halo(topo, ch, t, Interp::Linear, &mut buf).unwrap();
                black_box(&buf);
            }
        })
    });
    g.throughput(Throughput::Elements(jumps.len() as u64));
    for (name, kind) in [
        ("across_jump", Interp::Linear),
        ("across_jump_quadratic", Interp::Quadratic),
    ] {
        g.bench_function(name, |b| {
            let ch = adaptive.channel::<f32>("sdf").unwrap();
            b.iter(|| {
                for &t in &jumps {
                    floe::tree::build_halo(at, ch, t, kind, &mut buf).unwrap();
                    black_box(&buf);
                }
            })
        });
    }
    g.finish();
}

fn refine(c: &mut Criterion) {
    let voxels: usize = sphere_tree(0.6, 4)
        .level_stats()
        .iter()
        .map(|s| s.voxels)
        .sum();
    let mut g = c.benchmark_group("tiletree/refine");
    g.sample_size(10);
    g.throughput(Throughput::Elements(voxels as u64));
    g.bench_function("sphere_band", |b| b.iter(|| black_box(sphere_tree(0.6, 4))));
    g.finish();
}

criterion_group!(benches, sweep, sample, halo, refine);
criterion_main!(benches);
