//! Level-set benchmarks: adaptive vs uniform redistancing of a sphere at the same finest
//! resolution over ±1.25: 125³ equivalent by default (one level-0 tile of 5³ voxels, 3
//! levels); `FLOE_BENCH_SIZE=200` runs 200³ (3 levels, finest h = 0.0125; the uniform tree
//! refines every voxel inside the box) and `FLOE_BENCH_SIZE=250` 250³ — their uniform cases
//! take minutes per iteration on 2 cores. Particles → SDF and mesh → SDF use the 125³ tree.

use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};
use floe::levelset::{
    particles_to_levelset, redistance, sample_mesh_sdf, MeshSdf, ParticleOptions,
    RedistanceOptions, Transform,
};
use floe::math::{DVec3, I64Vec3, Interp};
use floe::tree::{ChannelSpec, Restriction, TileTree, TreeSpec};
use std::hint::black_box;

const R: f64 = 0.8;

fn sphere(p: DVec3) -> f64 {
    p.length() - R
}

/// Which redistancing tree: 125³, 200³ or 250³ equivalent over ±1.25.
#[derive(Clone, Copy, PartialEq)]
enum Size {
    S125,
    S200,
    S250,
}

fn redistance_size() -> Size {
    match std::env::var("FLOE_BENCH_SIZE").as_deref() {
        Ok("200") => Size::S200,
        Ok("250") => Size::S250,
        _ if std::env::var_os("FLOE_BENCH_LARGE").is_some() => Size::S250,
        _ => Size::S125,
    }
}

fn tree(refine: impl Fn(&floe::tree::VoxelInfo) -> bool + Sync) -> TileTree {
    tree_of(Size::S125, refine)
}

fn tree_of(size: Size, refine: impl Fn(&floe::tree::VoxelInfo) -> bool + Sync) -> TileTree {
    let (spec, roots) = if size == Size::S200 {
        // 2×2×2 level-0 tiles of h₀ = 0.3125 cover ±1.5625; the box ±1.25 is the inner 8³
        // level-0 voxels, 200³ finest voxels.
        let mut roots = Vec::new();
        for z in 0..2 {
            for y in 0..2 {
                for x in 0..2 {
                    roots.push(I64Vec3::new(x, y, z));
                }
            }
        }
        (
            TreeSpec::new(DVec3::splat(-1.5625), 0.3125, 3).unwrap(),
            roots,
        )
    } else if size == Size::S250 {
        let mut roots = Vec::new();
        for z in -1..1 {
            for y in -1..1 {
                for x in -1..1 {
                    roots.push(I64Vec3::new(x, y, z));
                }
            }
        }
        (TreeSpec::new(DVec3::ZERO, 0.25, 3).unwrap(), roots)
    } else {
        // Domain ±1.25 as in the large case, one level-0 tile of h₀ = 0.5.
        (
            TreeSpec::new(DVec3::splat(-1.25), 0.5, 3).unwrap(),
            vec![I64Vec3::ZERO],
        )
    };
    let mut t = TileTree::build(spec, &roots, refine).unwrap();
    t.add_channel(ChannelSpec::new(
        "phi",
        1e3f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    // A distorted sphere: same zero set, |∇φ| between about 0.5 and 2.
    t.fill(
        |p| {
            let d = sphere(p);
            (d * (1.0 + 0.5 * (4.0 * p.x).sin()) * (1.0 + d.abs())) as f32
        },
        "phi",
    )
    .unwrap();
    t
}

fn leaves(t: &TileTree) -> u64 {
    t.level_stats().iter().map(|s| s.leaf_voxels as u64).sum()
}

fn bench_redistance(c: &mut Criterion) {
    let size = redistance_size();
    let adaptive = tree_of(size, |v| sphere(v.centre).abs() < 1.5 * v.size);
    let uniform = tree_of(size, |v| v.centre.abs().max_element() < 1.25);
    let corrected = RedistanceOptions::default();
    // The scheme before the fine-to-coarse correction of the coarser levels, for comparison.
    let uncorrected = RedistanceOptions {
        correct_coarse: false,
        ..corrected
    };
    // The correction with the linear expansion at the band's edge instead of the fit.
    let linear_edge = RedistanceOptions {
        fit_band_edge: false,
        ..corrected
    };
    let mut g = c.benchmark_group("levelset/redistance");
    g.sample_size(10);
    for (id, t, opts) in [
        ("adaptive", &adaptive, corrected),
        ("adaptive_linear_edge", &adaptive, linear_edge),
        ("adaptive_uncorrected", &adaptive, uncorrected),
        ("uniform", &uniform, corrected),
    ] {
        let n = leaves(t);
        eprintln!("levelset/redistance/{id}: {n} leaf voxels");
        g.throughput(Throughput::Elements(n));
        g.bench_function(id, |b| {
            b.iter_batched(
                || t.clone(),
                |mut t| {
                    redistance(&mut t, "phi", &opts).unwrap();
                    black_box(t)
                },
                BatchSize::LargeInput,
            )
        });
    }
    g.finish();
}

/// 1M particles filling a ball of radius 0.5 (spacing ≈ 0.008, radius 0.01) into a 3-level
/// tree refined in a band around the ball's surface.
fn bench_particles(c: &mut Criterion) {
    let rs = 0.5f64;
    let n = 1_000_000usize;
    let spacing = (4.0 / 3.0 * std::f64::consts::PI * rs.powi(3) / n as f64).cbrt();
    let mut pts = Vec::with_capacity(n);
    let m = (rs / spacing).ceil() as i64;
    'fill: for z in -m..m {
        for y in -m..m {
            for x in -m..m {
                let p = (DVec3::new(x as f64, y as f64, z as f64) + DVec3::splat(0.5)) * spacing;
                if p.length() < rs {
                    pts.push(p.as_vec3());
                    if pts.len() == n {
                        break 'fill;
                    }
                }
            }
        }
    }
    let base = tree(|v| (v.centre.length() - rs).abs() < 1.5 * v.size);
    let opts = ParticleOptions::with_radius(0.01);
    let mut g = c.benchmark_group("levelset");
    g.sample_size(10);
    g.throughput(Throughput::Elements(pts.len() as u64));
    g.bench_function("particles_to_sdf", |b| {
        b.iter_batched(
            || base.clone(),
            |mut t| {
                particles_to_levelset(&mut t, "phi", &pts, None, &opts).unwrap();
                black_box(t)
            },
            BatchSize::LargeInput,
        )
    });
    g.finish();
}

/// A 20,480-triangle icosphere (r = 0.8) into every voxel of the same adaptive band tree as
/// the redistancing bench (3 levels, finest only within 1.5 voxels of the sphere).
fn bench_mesh_sdf(c: &mut Criterion) {
    let ico = floe::io::TriMesh::icosphere(R as f32, 5);
    let (p, t) = (ico.positions, ico.triangles);
    let base = tree(|v| sphere(v.centre).abs() < 1.5 * v.size);
    let voxels: u64 = base.level_stats().iter().map(|s| s.voxels as u64).sum();
    eprintln!("levelset/mesh_sdf: {} triangles, {voxels} voxels", t.len());
    let mut g = c.benchmark_group("levelset");
    g.sample_size(10);
    g.throughput(Throughput::Elements(t.len() as u64));
    g.bench_function("mesh_sdf_build", |b| {
        b.iter(|| black_box(MeshSdf::new(&p, &t).unwrap()))
    });
    let mesh = MeshSdf::new(&p, &t).unwrap();
    assert!(mesh.is_closed());
    // The same sphere with one triangle missing: not closed, so every voxel evaluates the
    // winding number (the sampler before the carried signs).
    let open = MeshSdf::new(&p, &t[1..]).unwrap();
    assert!(!open.is_closed());
    g.throughput(Throughput::Elements(voxels));
    for (id, m) in [("mesh_sdf", &mesh), ("mesh_sdf_open", &open)] {
        g.bench_function(id, |b| {
            b.iter_batched(
                || base.clone(),
                |mut tree| {
                    sample_mesh_sdf(&mut tree, "phi", m, &Transform::default()).unwrap();
                    black_box(tree)
                },
                BatchSize::LargeInput,
            )
        });
    }
    g.finish();
}

criterion_group!(benches, bench_redistance, bench_particles, bench_mesh_sdf);
criterion_main!(benches);
