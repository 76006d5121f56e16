//! PDE benchmarks: one pressure projection (assembly + AMG-PCG solve + velocity update) on a
//! deep pool, uniform vs adaptive at the same finest resolution at the surface.
//!
//! The pool fills [0, 1]² × [0, 0.8] of a unit box; level 0 has h₀ = 0.1 (2³ tiles), level 1
//! h = 0.02 (50³ equivalent). `uniform_50` refines every level-0 voxel; `adaptive_50` only
//! those within 1.5 h₀ of the surface (the finest band), so the bulk below is coarse. With
//! `FLOE_BENCH_LARGE=1`: three levels, h₀ = 0.2 in a unit box of one tile, 125³ equivalent
//! (not measured yet; expect the uniform case to take far longer per iteration).

use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use floe::math::{DVec3, I64Vec3, Interp};
use floe::pde::{project, PressureOptions, PressureProblem};
use floe::tree::face::FaceChannel;
use floe::tree::{ChannelSpec, Restriction, TileTree, TreeSpec, VoxelInfo};

const SURFACE: f64 = 0.8;

fn pool(uniform: bool) -> (TileTree, usize) {
    let large = std::env::var_os("FLOE_BENCH_LARGE").is_some();
    let (spec, roots, n) = if large {
        (
            TreeSpec::new(DVec3::ZERO, 0.2, 3).unwrap(),
            vec![I64Vec3::ZERO],
            125,
        )
    } else {
        let mut roots = Vec::new();
        for z in 0..2 {
            for y in 0..2 {
                for x in 0..2 {
                    roots.push(I64Vec3::new(x, y, z));
                }
            }
        }
        (TreeSpec::new(DVec3::ZERO, 0.1, 2).unwrap(), roots, 50)
    };
    let finest = spec.levels - 1;
    let refine = move |v: &VoxelInfo| {
        v.level < finest && (uniform || (v.centre.z - SURFACE).abs() < 1.5 * v.size)
    };
    let mut t = TileTree::build(spec, &roots, refine).unwrap();
    t.add_channel(ChannelSpec::new(
        "phi",
        1.0f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    t.fill(|p| (p.z - SURFACE) as f32, "phi").unwrap();
    (t, n)
}

/// A swirl plus one gravity step: something for the projection to remove.
fn velocity(t: &TileTree) -> FaceChannel {
    let mut u = FaceChannel::new("u", t.topology(), 0.0);
    u.fill(t.topology(), |axis, p| match axis {
        0 => (p.y - 0.5) as f32,
        1 => (0.5 - p.x) as f32,
        _ => (-9.81 * 0.01 + 0.3 * (6.0 * p.x).sin() * p.z) as f32,
    });
    u
}

fn bench_pressure(c: &mut Criterion) {
    let mut g = c.benchmark_group("pde/pressure");
    g.sample_size(10);
    for uniform in [true, false] {
        let (t, n) = pool(uniform);
        let problem = PressureProblem {
            tree: &t,
            liquid_phi: "phi",
            solid_phi: None,
            solid_velocity: None,
            density: 1000.0,
            dt: 0.01,
            expansion: 0.0,
            expansion_channel: None,
            initial_pressure: None,
        };
        let opts = PressureOptions::default();
        let u0 = velocity(&t);
        let name = format!("{}_{n}", if uniform { "uniform" } else { "adaptive" });
        let mut once = u0.clone();
        let r = project(&problem, &mut once, &opts).unwrap();
        println!(
            "pde/pressure/{name}: {} unknowns, {} non-zeros, {} iterations (residual {:.1e}), \
             assembly {:.3} s, solve {:.3} s, divergence {:.2e} -> {:.2e} 1/s",
            r.unknowns,
            r.nonzeros,
            r.iterations,
            r.relative_residual,
            r.assembly_seconds,
            r.solve_seconds,
            r.max_divergence_before,
            r.max_divergence_after
        );
        g.bench_function(name, |b| {
            b.iter_batched(
                || u0.clone(),
                |mut u| project(&problem, &mut u, &opts).unwrap(),
                BatchSize::LargeInput,
            )
        });
    }
    g.finish();
}

criterion_group!(benches, bench_pressure);
criterion_main!(benches);
