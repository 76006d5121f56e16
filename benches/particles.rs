//! Particle benchmarks on an adaptive tree with about 1.3M particles (8 per leaf voxel at
//! levels 0, 1 and 2): re-blocking (sorted and shuffled input), P2G (plain and APIC), G2P
//! (PIC and FLIP), one advection substep, and reseeding (filling an empty tree, and a pass over
//! a store that is already in band).

use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};
use floe::math::{DVec3, I64Vec3, Vec3};
use floe::particles::{
    advect, g2p, p2g, reseed, AdvectOptions, Liquid, Particles, ReseedOptions, Transfer,
};
use floe::tree::face::FaceChannel;
use floe::tree::{TileTree, TreeSpec};
use std::hint::black_box;

/// One level-0 tile ([0,5]³); level 1 where x < 2, level 2 where x < 0.4.
fn tree() -> TileTree {
    let spec = TreeSpec::new(DVec3::ZERO, 1.0, 3).unwrap();
    TileTree::build(spec, &[I64Vec3::ZERO], |v| {
        (v.level == 0 && v.centre.x < 2.0) || (v.level == 1 && v.centre.x < 0.4)
    })
    .unwrap()
}

fn swirl(a: usize, x: DVec3) -> f32 {
    let c = x - DVec3::splat(2.5);
    [-c.y + 0.1 * c.z, c.x, 0.3 * (c.x * 2.0).sin()][a] as f32
}

fn bench(c: &mut Criterion) {
    let t = tree();
    let topo = t.topology();
    let mut u = FaceChannel::new("u", topo, 0.0);
    u.fill(topo, swirl);
    u.restrict(topo);
    let mut p = Particles::new();
    p.reblock(topo).unwrap();
    reseed(
        &mut p,
        topo,
        &u,
        &Liquid::Everywhere,
        &[],
        &ReseedOptions::default(),
    )
    .unwrap();
    let n = p.len() as u64;
    eprintln!(
        "{} particles, {} tiles per level {:?}",
        n,
        topo.tile_count(),
        (0..3).map(|l| topo.tiles_at(l)).collect::<Vec<_>>()
    );
    let mut g = c.benchmark_group("particles");
    g.sample_size(10);
    g.throughput(Throughput::Elements(n));

    // Re-block after a small move (the usual case: most particles stay in their voxel).
    let mut moved = p.clone();
    for x in moved.positions_mut() {
        *x += Vec3::new(0.013, -0.007, 0.004);
    }
    g.bench_function("reblock", |b| {
        b.iter_batched(
            || moved.clone(),
            |mut q| black_box(q.reblock(topo).unwrap()),
            BatchSize::LargeInput,
        )
    });
    // Worst case: input in random order.
    let mut shuffled = p.clone();
    {
        let pos = shuffled.positions_mut();
        let mut s = 0x2545_f491_4f6c_dd1du64;
        for i in (1..pos.len()).rev() {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            pos.swap(i, (s % (i as u64 + 1)) as usize);
        }
    }
    g.bench_function("reblock_shuffled", |b| {
        b.iter_batched(
            || shuffled.clone(),
            |mut q| black_box(q.reblock(topo).unwrap()),
            BatchSize::LargeInput,
        )
    });

    g.bench_function("p2g", |b| {
        b.iter(|| black_box(p2g(&p, topo, false).unwrap()))
    });
    let mut pa = p.clone();
    g2p(&mut pa, topo, &u, None, Transfer::Apic).unwrap();
    g.bench_function("p2g_apic", |b| {
        b.iter(|| black_box(p2g(&pa, topo, true).unwrap()))
    });

    let old = p2g(&p, topo, false).unwrap().velocity;
    g.bench_function("g2p", |b| {
        b.iter_batched(
            || p.clone(),
            |mut q| {
                g2p(&mut q, topo, &u, None, Transfer::Pic).unwrap();
                black_box(q)
            },
            BatchSize::LargeInput,
        )
    });
    g.bench_function("g2p_flip", |b| {
        b.iter_batched(
            || p.clone(),
            |mut q| {
                g2p(&mut q, topo, &u, Some(&old), Transfer::Flip { ratio: 0.95 }).unwrap();
                black_box(q)
            },
            BatchSize::LargeInput,
        )
    });

    // One RK2 substep at CFL 1.
    let h = topo.voxel_size(2);
    let dt = h / floe::particles::max_face_speed(topo, &u).unwrap();
    g.bench_function("advect", |b| {
        b.iter_batched(
            || p.clone(),
            |mut q| {
                let s = advect(&mut q, topo, &u, dt, &[], &AdvectOptions::default()).unwrap();
                assert_eq!(s.substeps, 1);
                black_box(q)
            },
            BatchSize::LargeInput,
        )
    });

    let mut empty = Particles::new();
    empty.reblock(topo).unwrap();
    g.bench_function("reseed", |b| {
        b.iter_batched(
            || empty.clone(),
            |mut q| {
                reseed(
                    &mut q,
                    topo,
                    &u,
                    &Liquid::Everywhere,
                    &[],
                    &ReseedOptions::default(),
                )
                .unwrap();
                black_box(q)
            },
            BatchSize::LargeInput,
        )
    });
    g.bench_function("reseed_in_band", |b| {
        b.iter_batched(
            || p.clone(),
            |mut q| {
                reseed(
                    &mut q,
                    topo,
                    &u,
                    &Liquid::Everywhere,
                    &[],
                    &ReseedOptions::default(),
                )
                .unwrap();
                black_box(q)
            },
            BatchSize::LargeInput,
        )
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
