//! Velocity extrapolation (4 layers) around a liquid sphere on a 3-level adaptive tree: the
//! sphere's surface refined to level 2, level 1 in a band around it, level 0 elsewhere.
//! Throughput counts the owned faces of all levels. `FLOE_BENCH_RADIUS` (default 2.6, in
//! level-0 voxels) scales the sphere and so the number of fine leaf voxels.

use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};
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
    let mut tree = TileTree::build(spec, &roots, |v| {
        v.level < 2 && sdf(v.centre).abs() < v.size
    })
    .unwrap();
    tree.add_channel(ChannelSpec::new(
        "phi",
        1.0f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    tree.fill(|p| sdf(p) as f32, "phi").unwrap();
    tree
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
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
