//! One implicit viscosity solve (assembly + preconditioner setup + PCG) on a 64³ liquid block
//! (free surface on all sides), with the Jacobi (default) and the multigrid preconditioner.

use criterion::{criterion_group, criterion_main, Criterion};
use floe::math::{DVec3, I64Vec3, Interp};
use floe::pde::viscosity::{
    solve_viscosity, Viscosity, ViscosityParams, ViscosityPreconditioner, ViscositySystem,
};
use floe::tree::face::FaceChannel;
use floe::tree::{ChannelSpec, Restriction, TileTree, TreeSpec};
use std::time::Instant;

fn block_tree(n: i64) -> TileTree {
    let h = 1.0 / n as f64;
    let tiles = n / 5 + 1;
    let mut roots = Vec::new();
    for z in 0..tiles {
        for y in 0..tiles {
            for x in 0..tiles {
                roots.push(I64Vec3::new(x, y, z));
            }
        }
    }
    let spec = TreeSpec::new(DVec3::ZERO, h, 1).unwrap();
    let mut tree = TileTree::build(spec, &roots, |_| false).unwrap();
    tree.add_channel(ChannelSpec::new(
        "phi",
        1.0f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    // Liquid in [0, 1]³: a box SDF (negative inside).
    tree.fill(
        |p| {
            let d = (p - DVec3::splat(0.5)).abs() - DVec3::splat(0.5);
            (d.max_element()) as f32
        },
        "phi",
    )
    .unwrap();
    tree
}

fn velocity(tree: &TileTree) -> FaceChannel {
    let mut u = FaceChannel::new("u", tree.topology(), 0.0);
    u.fill(tree.topology(), |axis, p| {
        ((p.x * 9.0 + axis as f64).sin() * (p.y * 7.0).cos() + (p.z * 5.0).sin()) as f32
    });
    u
}

fn bench(c: &mut Criterion) {
    let tree = block_tree(64);
    let u0 = velocity(&tree);
    // FLOE_BENCH_MU sets μ (Pa·s, default 1) to compare the preconditioners at higher
    // viscosity.
    let mu = std::env::var("FLOE_BENCH_MU")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1.0);
    let mut params = ViscosityParams::new(1.0 / 24.0, 1000.0, Viscosity::Constant(mu), "phi");
    let mut g = c.benchmark_group("pde/viscosity");
    g.sample_size(10);
    for (id, pre) in [
        ("uniform_64", ViscosityPreconditioner::Jacobi),
        ("uniform_64_amg", ViscosityPreconditioner::Amg),
    ] {
        params.preconditioner = pre;
        let t = Instant::now();
        let sys = ViscositySystem::assemble(&tree, &u0, &params)
            .unwrap()
            .unwrap();
        let assembly = t.elapsed().as_secs_f64();
        let mut u = u0.clone();
        let r = solve_viscosity(&tree, &mut u, &params).unwrap();
        eprintln!(
            "pde/viscosity/{id}: {} unknowns, {} non-zeros, {} iterations to {:.1e}; \
             assembly {:.2} s (alone {assembly:.2} s), solve {:.2} s",
            r.unknowns,
            sys.matrix().nnz(),
            r.iterations,
            r.relative_residual,
            r.assembly_seconds,
            r.solve_seconds
        );
        drop(sys);
        g.bench_function(id, |b| {
            b.iter(|| {
                let mut u = u0.clone();
                solve_viscosity(&tree, &mut u, &params).unwrap()
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
