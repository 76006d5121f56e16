//! Velocity extrapolation (4 layers) around a liquid sphere on a 3-level adaptive tree: the
//! sphere's surface refined to level 2, level 1 in a band around it, level 0 elsewhere.
//! Throughput counts the owned faces of all levels. `FLOE_BENCH_RADIUS` (default 2.6, in
//! level-0 voxels) scales the sphere and so the number of fine leaf voxels.
//!
//! `dam`: the bench dam break's first step at 64³ (a 1 m box of level-1 voxels of 1/64 m, the
//! level-0 tiles reaching past it, water in x < 0.25, y < 0.5), two fields at once as the
//! liquid step extrapolates them (most of the level is air far from the water or water inside
//! it, which is where a per-level cost shows).

use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};
use floe::flip::extrapolate::extrapolate_faces_many;
use floe::flip::{extrapolate_faces, known_faces, ExtrapolateOptions};
use floe::math::{DVec3, I64Vec3, Interp};
use floe::tree::face::FaceChannel;
use floe::tree::{ChannelSpec, Restriction, TileTree, TreeSpec};

fn sphere_tree(radius: f64) -> TileTree {
    let n = (2.0 * radius / 5.0).ceil() as i64 + 1;
    let centre = DVec3::splat(2.5 * n as f64);
    let mut roots = Vec::new();
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                roots.push(I64Vec3::new(x, y, z));
            }
        }
    }
    let spec = TreeSpec::new(DVec3::ZERO, 1.0, 3).unwrap();
    let sdf = move |p: DVec3| (p - centre).length() - radius;
    let tree = TileTree::build(spec, &roots, |v| {
        v.level < 2 && sdf(v.centre).abs() < v.size
    })
    .unwrap();
    with_phi(tree, sdf)
}

/// The tree with a linear f32 channel "phi" filled with `f`.
fn with_phi(mut tree: TileTree, f: impl Fn(DVec3) -> f64 + Sync) -> TileTree {
    tree.add_channel(ChannelSpec::new(
        "phi",
        1.0f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    tree.fill(|p| f(p) as f32, "phi").unwrap();
    tree
}

fn dam_tree() -> TileTree {
    let h = 1.0 / 64.0;
    let spec = TreeSpec::new(DVec3::ZERO, 5.0 * h, 2).unwrap();
    let roots: Vec<I64Vec3> = (0..27)
        .map(|i| I64Vec3::new(i % 3, i / 3 % 3, i / 9))
        .collect();
    let tree = TileTree::build(spec, &roots, |v| {
        v.level == 0 && (v.centre - DVec3::splat(0.5)).abs().max_element() < 0.5 + v.size / 2.0
    })
    .unwrap();
    with_phi(tree, |p| (p.x - 0.25).max(p.y - 0.5))
}

fn bench(c: &mut Criterion) {
    let radius = std::env::var("FLOE_BENCH_RADIUS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2.6);
    let tree = sphere_tree(radius);
    let topo = tree.topology();
    let stats = tree.level_stats();
    eprintln!("flip/extrapolate/sphere: radius {radius}, levels {stats:?}");
    let known = known_faces(&tree, "phi").unwrap();
    let mut u = FaceChannel::new("velocity", topo, 0.0);
    u.fill(topo, |axis, p| {
        ((p.x * 3.0 + axis as f64).sin() * (p.y * 2.0).cos() + p.z.sin()) as f32
    });
    let faces: usize = (0..topo.num_levels())
        .map(|l| topo.tiles_at(l))
        .sum::<usize>()
        * 375;
    let opts = ExtrapolateOptions::default();
    let mut g = c.benchmark_group("flip/extrapolate");
    g.sample_size(10);
    g.throughput(Throughput::Elements(faces as u64));
    g.bench_function("sphere", |b| {
        b.iter_batched(
            || (u.clone(), known.clone()),
            |(mut u, mut k)| extrapolate_faces(topo, &mut u, &mut k, &opts).unwrap(),
            BatchSize::LargeInput,
        )
    });
    g.bench_function("known_faces", |b| {
        b.iter(|| known_faces(&tree, "phi").unwrap())
    });
    let dam = dam_tree();
    let topo = dam.topology();
    eprintln!("flip/extrapolate/dam: levels {:?}", dam.level_stats());
    let known = known_faces(&dam, "phi").unwrap();
    let mut u = FaceChannel::new("velocity", topo, 0.0);
    u.fill(topo, |axis, p| (p.y * 3.0 + axis as f64).sin() as f32);
    let mut old = FaceChannel::new("old", topo, 0.0);
    old.fill(topo, |axis, p| (p.x * 2.0 - axis as f64).cos() as f32);
    g.bench_function("dam_known_faces", |b| {
        b.iter(|| known_faces(&dam, "phi").unwrap())
    });
    g.bench_function("dam_two_fields", |b| {
        b.iter_batched(
            || (u.clone(), old.clone(), known.clone()),
            |(mut u, mut old, mut k)| {
                extrapolate_faces_many(topo, &mut [&mut u, &mut old], &mut k, &opts).unwrap()
            },
            BatchSize::LargeInput,
        )
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
