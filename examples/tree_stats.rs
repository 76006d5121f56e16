//! The main job until `graphrun` exists: builds an adaptive tile tree refined in a band around
//! a sphere and a box, computes channels (signed distance, its gradient, a flag), runs
//! restriction, samples the tree and prints its statistics.
//!
//! `cargo run --release --example tree_stats`

use floe::math::{Aabb, DVec3, I64Vec3, Interp, Vec3};
use floe::tree::{ChannelSpec, Restriction, TileTree, TreeSpec};
use std::time::Instant;

fn sdf(p: DVec3) -> f64 {
    let sphere = (p - DVec3::new(-1.2, 0.0, 0.0)).length() - 1.0;
    let cube = Aabb::new(DVec3::new(0.6, -0.7, -0.7), DVec3::new(2.0, 0.7, 0.7)).signed_distance(p);
    sphere.min(cube)
}

fn gradient(p: DVec3) -> Vec3 {
    let e = 1e-4;
    let d = |o: DVec3| (sdf(p + o) - sdf(p - o)) / (2.0 * e);
    Vec3::new(
        d(DVec3::X * e) as f32,
        d(DVec3::Y * e) as f32,
        d(DVec3::Z * e) as f32,
    )
}

fn mib(b: usize) -> String {
    format!("{:.2} MiB", b as f64 / (1024.0 * 1024.0))
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let levels = 4u8;
    let spec = TreeSpec::new(DVec3::splat(-5.0), 1.0, 7)?;
    let mut roots = Vec::new();
    for z in 0..2 {
        for y in 0..2 {
            for x in 0..2 {
                roots.push(I64Vec3::new(x, y, z));
            }
        }
    }
    let t0 = Instant::now();
    let mut tree = TileTree::build(spec, &roots, |v| {
        v.level + 1 < levels && sdf(v.centre).abs() < 1.5 * v.size
    })?;
    let build = t0.elapsed();
    let t1 = Instant::now();
    tree.add_channel(ChannelSpec::new(
        "sdf",
        1e3f32,
        Restriction::Mean,
        Interp::Linear,
    ))?;
    tree.add_channel(ChannelSpec::new(
        "normal",
        Vec3::ZERO,
        Restriction::Mean,
        Interp::Linear,
    ))?;
    tree.add_channel(ChannelSpec::new(
        "inside",
        0u8,
        Restriction::Max,
        Interp::Injection,
    ))?;
    tree.fill(|p| sdf(p) as f32, "sdf")?;
    tree.fill(gradient, "normal")?;
    tree.fill(|p| (sdf(p) < 0.0) as u8, "inside")?;
    let channels = t1.elapsed();
    let t2 = Instant::now();
    tree.restrict_all();
    let restrict = t2.elapsed();

    let t3 = Instant::now();
    let mut acc = tree.accessor::<f32>("sdf")?;
    let n = 200_000;
    let (mut worst_lin, mut worst_quad) = (0.0f64, 0.0f64);
    let mut s = 0x9e37_79b9_7f4a_7c15u64;
    for _ in 0..n {
        let mut r = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        // Points near the surfaces, where the tree is finest.
        let p = DVec3::new(r() * 4.6 - 2.3, r() * 2.4 - 1.2, r() * 2.4 - 1.2);
        let exact = sdf(p);
        if exact.abs() > 0.02 {
            continue;
        }
        worst_lin = worst_lin.max((acc.sample(p, Interp::Linear) as f64 - exact).abs());
        worst_quad = worst_quad.max((acc.sample(p, Interp::Quadratic) as f64 - exact).abs());
    }
    let sampling = t3.elapsed();

    println!(
        "floe tile tree: sphere ∪ box, band 1.5 voxels, {levels} levels, h0 = {}",
        spec.h0
    );
    println!(
        "{:>5} {:>9} {:>12} {:>12} {:>10}",
        "level", "tiles", "voxels", "leaf voxels", "voxel size"
    );
    let stats = tree.level_stats();
    for (l, s) in stats.iter().enumerate() {
        if s.tiles == 0 {
            continue;
        }
        println!(
            "{l:>5} {:>9} {:>12} {:>12} {:>10.5}",
            s.tiles,
            s.voxels,
            s.leaf_voxels,
            spec.voxel_size(l as u8)
        );
    }
    let tiles: usize = stats.iter().map(|s| s.tiles).sum();
    let voxels: usize = stats.iter().map(|s| s.voxels).sum();
    let leaves: usize = stats.iter().map(|s| s.leaf_voxels).sum();
    println!("{:>5} {tiles:>9} {voxels:>12} {leaves:>12}", "all");
    let finest = tree.spec().voxel_size(levels - 1);
    let dense = (10.0 / finest).powi(3);
    println!(
        "a uniform grid at the finest level over the domain would hold {dense:.3e} voxels ({:.0}× more)",
        dense / voxels as f64
    );
    let m = tree.memory();
    println!(
        "memory: topology {} ({} B per tile), total {}",
        mib(m.topology),
        m.topology_per_tile,
        mib(m.total)
    );
    for (name, b) in &m.channels {
        println!("  channel {name:<8} {}", mib(*b));
    }
    println!(
        "sdf samples within 0.02 of the surface: max |error| linear {worst_lin:.2e}, quadratic {worst_quad:.2e} (finest voxel {finest:.4})"
    );
    println!(
        "time: build {:.1} ms, channels {:.1} ms, restriction {:.1} ms, {n} sample tries {:.1} ms",
        build.as_secs_f64() * 1e3,
        channels.as_secs_f64() * 1e3,
        restrict.as_secs_f64() * 1e3,
        sampling.as_secs_f64() * 1e3
    );
    tree.topology().check_grading()?;
    Ok(())
}
