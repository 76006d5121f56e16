//! Surface extraction throughput: a sphere on a 3-level band tree (~1M finest band voxels).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use floe::math::{DVec3, I64Vec3, Interp};
use floe::mesh::{extract_surface, MeshOptions};
use floe::tree::{ChannelSpec, Restriction, TileTree, TreeSpec};

fn sphere_tree() -> TileTree {
    let c = DVec3::splat(5.0);
    let r = 3.2;
    let sdf = move |p: DVec3| (p - c).length() - r;
    let spec = TreeSpec::new(DVec3::ZERO, 1.0, 3).unwrap();
    let roots: Vec<I64Vec3> = vec![
        I64Vec3::new(0, 0, 0),
        I64Vec3::new(1, 0, 0),
        I64Vec3::new(0, 1, 0),
        I64Vec3::new(1, 1, 0),
        I64Vec3::new(0, 0, 1),
        I64Vec3::new(1, 0, 1),
        I64Vec3::new(0, 1, 1),
        I64Vec3::new(1, 1, 1),
    ];
    let mut tree = TileTree::build(spec, &roots, |v| sdf(v.centre).abs() < 1.2 * v.size).unwrap();
    tree.add_channel(ChannelSpec::new(
        "phi",
        3.0f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    tree.fill(|p| sdf(p) as f32, "phi").unwrap();
    tree
}

fn bench(c: &mut Criterion) {
    let tree = sphere_tree();
    let voxels = tree.topology().tiles_at(2) * 125;
    let tris = extract_surface(&tree, "phi", &MeshOptions::default())
        .unwrap()
        .triangles
        .len();
    eprintln!("mesh/extract/sphere: {voxels} finest voxels, {tris} triangles");
    let mut g = c.benchmark_group("mesh/extract");
    g.sample_size(10);
    g.throughput(Throughput::Elements(tris as u64));
    g.bench_function("sphere", |b| {
        b.iter(|| extract_surface(&tree, "phi", &MeshOptions::default()).unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
