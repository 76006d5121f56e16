//! Adaptive particles: re-blocking, reseed/delete bands, transfers across resolution jumps,
//! advection, collider projection and bad input (issue 8, "Adaptive particles").

use floe::math::{DVec3, I64Vec3, Vec3};
use floe::particles::{
    advect, g2p, g2p_with_pic, p2g, reseed, AdvectOptions, FaceField, Liquid, ParticleError,
    Particles, ReseedOptions, Scheme, Transfer, AFFINE,
};
use floe::tree::face::FaceChannel;
use floe::tree::{TileId, TileTree, Topology, TreeSpec};

const C: DVec3 = DVec3::new(2.5, 2.5, 2.5);

/// One level-0 tile ([0,5]³, h0 = 1); level 1 within 1.2 of the centre, level 2 within 0.3 of
/// (2.5, 2.5, 2.1): leaves at all three levels, jumps 0→1 and 1→2.
fn tree() -> TileTree {
    let spec = TreeSpec::new(DVec3::ZERO, 1.0, 3).unwrap();
    TileTree::build(spec, &[I64Vec3::ZERO], |v| {
        (v.level == 0 && (v.centre - C).length() < 1.2)
            || (v.level == 1 && (v.centre - DVec3::new(2.5, 2.5, 2.1)).length() < 0.3)
    })
    .unwrap()
}

fn in_pool<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

/// Deterministic pseudo-random points in a box.
fn points(n: usize, lo: DVec3, hi: DVec3, seed: u64) -> Vec<Vec3> {
    let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut next = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..n)
        .map(|_| (lo + DVec3::new(next(), next(), next()) * (hi - lo)).as_vec3())
        .collect()
}

fn all_tiles(topo: &Topology) -> Vec<TileId> {
    (0..topo.num_levels())
        .flat_map(|l| topo.level_tiles(l))
        .collect()
}

/// Every leaf voxel of every level has 8 particles in the band.
fn seeded(topo: &Topology) -> Particles {
    let mut p = Particles::new();
    p.reblock(topo).unwrap();
    let zero = FaceChannel::new("u", topo, 0.0);
    let opts = ReseedOptions::default();
    reseed(&mut p, topo, &zero, &Liquid::Everywhere, &[], &opts).unwrap();
    p
}

#[test]
fn reblock_puts_every_particle_in_its_leaf_and_is_deterministic() {
    let t = tree();
    let topo = t.topology();
    let mut pos = points(60_000, DVec3::splat(-0.5), DVec3::splat(5.5), 1);
    pos[7] = Vec3::new(f32::NAN, 1.0, 1.0);
    pos[9] = Vec3::new(1.0, f32::INFINITY, 1.0);
    let outside = pos
        .iter()
        .filter(|p| p.is_finite() && (p.min_element() < 0.0 || p.max_element() >= 5.0))
        .count();
    let vel: Vec<Vec3> = (0..pos.len()).map(|i| Vec3::splat(i as f32)).collect();
    let mut runs = Vec::new();
    for threads in [1, 2] {
        let mut p = Particles::from_positions(pos.clone(), vel.clone()).unwrap();
        p.add_scalar("id", 0.0).unwrap();
        for (i, x) in p.scalar_mut("id").unwrap().iter_mut().enumerate() {
            *x = i as f32;
        }
        let stats = in_pool(threads, || p.reblock(topo)).unwrap();
        assert_eq!(stats.dropped_nonfinite, 2);
        assert_eq!(stats.dropped_outside, outside);
        assert_eq!(stats.kept + stats.dropped_outside + 2, pos.len());
        assert_eq!(p.len(), stats.kept);
        runs.push(p);
    }
    assert_eq!(runs[0], runs[1], "order differs between 1 and 2 threads");
    let p = &runs[0];
    // Every particle lies in the voxel whose range holds it; ranges tile the arrays.
    let mut seen = 0;
    let mut per_level = [0usize; 3];
    for id in all_tiles(topo) {
        for v in 0..125u8 {
            let r = p.voxel_range(topo, id, v).unwrap();
            assert_eq!(r.start, seen);
            seen = r.end;
            for i in r.clone() {
                let got = topo.locate(p.positions()[i].as_dvec3()).unwrap();
                assert_eq!(got, (id, v), "particle {i}");
                per_level[id.level as usize] += 1;
            }
            // Stable: ties keep the original order, and attributes moved with the particle.
            let ids = &p.scalar("id").unwrap()[r.clone()];
            assert!(ids.windows(2).all(|w| w[0] < w[1]));
            for i in r {
                assert_eq!(p.velocities()[i].x, p.scalar("id").unwrap()[i]);
            }
        }
    }
    assert_eq!(seen, p.len());
    assert!(per_level.iter().all(|&n| n > 0), "{per_level:?}");
    // Re-blocking a blocked store changes nothing.
    let mut q = p.clone();
    q.reblock(topo).unwrap();
    assert_eq!(&q, p);
}

/// With exact distances, the solid test at each voxel's centre decides whole voxels only
/// where it proves the answer: reseeding with `solid_lipschitz` gives the particles and
/// statistics of the per-candidate tests, with far fewer distance evaluations, and no
/// particle is born inside a solid (walls and spheres cut voxels of every level at every
/// angle, some just at a corner).
#[test]
fn reseed_solid_skip_gives_the_tested_particles() {
    use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
    let t = tree();
    let topo = t.topology();
    let u = FaceChannel::new("u", topo, 0.0);
    let walls = floe::math::Aabb::new(DVec3::splat(0.7), DVec3::new(4.3, 4.1, 4.37));
    let mut balls = Vec::new();
    for k in 0..4 {
        for j in 0..4 {
            for i in 0..4 {
                let c = DVec3::new(
                    0.9 + 1.13 * i as f64,
                    0.8 + 1.07 * j as f64,
                    1.1 + 0.97 * k as f64,
                );
                balls.push((c, 0.12 + 0.05 * ((i + 2 * j + 3 * k) % 5) as f64));
            }
        }
    }
    let evals = AtomicUsize::new(0);
    let wall = |x: DVec3| {
        evals.fetch_add(1, Relaxed);
        -walls.signed_distance(x)
    };
    let ball = |x: DVec3| {
        evals.fetch_add(1, Relaxed);
        balls
            .iter()
            .map(|&(c, r)| (x - c).length() - r)
            .fold(f64::INFINITY, f64::min)
    };
    let run = |lipschitz| {
        let mut p = Particles::new();
        p.reblock(topo).unwrap();
        evals.store(0, Relaxed);
        let opts = ReseedOptions {
            solid_lipschitz: lipschitz,
            ..ReseedOptions::default()
        };
        let s = reseed(
            &mut p,
            topo,
            &u,
            &Liquid::Everywhere,
            &[&wall, &ball],
            &opts,
        )
        .unwrap();
        (p, s, evals.load(Relaxed))
    };
    let (tested, stats, all) = run(None);
    let (skipped, stats2, few) = run(Some(1.0));
    assert!(
        stats.added > 1000 && stats.rejected_subcells > 500,
        "{stats:?}"
    );
    assert_eq!(stats, stats2);
    assert_eq!(tested, skipped, "the skip changed the particles");
    assert!(
        few * 3 < all,
        "{few} distance evaluations with the skip, {all} without"
    );
    for x in skipped.positions() {
        let x = x.as_dvec3();
        assert!(
            wall(x) >= 0.0 && ball(x) >= 0.0,
            "a particle inside a solid at {x}"
        );
    }
    // A bound claimed for a distance that changes faster than it is wrong: the skip then
    // differs (a solid three times as steep, its zero set unchanged).
    let steep = |x: DVec3| 3.0 * ball(x);
    let wrong = ReseedOptions {
        solid_lipschitz: Some(1.0),
        ..ReseedOptions::default()
    };
    let mut p = Particles::new();
    p.reblock(topo).unwrap();
    reseed(
        &mut p,
        topo,
        &u,
        &Liquid::Everywhere,
        &[&wall, &steep],
        &wrong,
    )
    .unwrap();
    assert_ne!(p, tested);
    let bad = ReseedOptions {
        solid_lipschitz: Some(0.0),
        ..ReseedOptions::default()
    };
    assert!(reseed(&mut p, topo, &u, &Liquid::Everywhere, &[&wall], &bad).is_err());
}

/// A level set's per-tile insets replace the scalar one tile by tile: with every voxel too
/// shallow for the scalar inset, only the tile given a small inset of its own is filled, and
/// only in its voxels deep enough for that inset. Insets of the wrong shape are refused.
#[test]
fn tile_insets_decide_the_depth_tile_by_tile() {
    let mut t = tree();
    t.add_channel(floe::tree::ChannelSpec::new(
        "phi",
        1.0f32,
        floe::tree::Restriction::Mean,
        floe::math::Interp::Linear,
    ))
    .unwrap();
    t.fill(|x| (x.y - 3.0) as f32, "phi").unwrap(); // liquid below y = 3
    let topo = t.topology();
    let spec = *topo.spec();
    // The one level-1 tile whose leaf voxels lie both above and below y = 2.9.
    let chosen = topo
        .level_tiles(1)
        .find(|&id| {
            let o = topo.tile_origin_voxel(id).unwrap();
            let mask = topo.child_mask(id).unwrap();
            let ys: Vec<f64> = (0..125)
                .filter(|v| mask >> v & 1 == 0)
                .map(|v| spec.voxel_centre(1, o + floe::math::voxel_local(v)).y)
                .collect();
            ys.iter().any(|&y| y < 2.9) && ys.iter().any(|&y| y > 2.9)
        })
        .expect("a level-1 tile across y = 2.9");
    let mut insets: Vec<Vec<f32>> = (0..topo.num_levels())
        .map(|l| vec![100.0; topo.tiles_at(l)])
        .collect();
    insets[1][chosen.index as usize] = 0.1;
    let mut p = Particles::new();
    p.reblock(topo).unwrap();
    let u = FaceChannel::new("u", topo, 0.0);
    let liquid = Liquid::ChannelInset {
        tree: &t,
        name: "phi",
        inset: 100.0,
        tile_insets: Some(&insets),
    };
    let stats = reseed(&mut p, topo, &u, &liquid, &[], &ReseedOptions::default()).unwrap();
    assert!(stats.added > 0);
    for id in all_tiles(topo) {
        let o = topo.tile_origin_voxel(id).unwrap();
        let mask = topo.child_mask(id).unwrap();
        for v in (0..125u8).filter(|v| mask >> v & 1 == 0) {
            let y = spec
                .voxel_centre(id.level, o + floe::math::voxel_local(v as usize))
                .y;
            let n = p.voxel_range(topo, id, v).unwrap().len();
            let want = if id == chosen && y - 3.0 < -0.1 { 8 } else { 0 };
            assert_eq!(
                n, want,
                "level {} tile {} voxel {v} (y = {y})",
                id.level, id.index
            );
        }
    }
    insets[1].pop();
    let liquid = Liquid::ChannelInset {
        tree: &t,
        name: "phi",
        inset: 100.0,
        tile_insets: Some(&insets),
    };
    let mut q = Particles::new();
    q.reblock(topo).unwrap();
    let e = reseed(&mut q, topo, &u, &liquid, &[], &ReseedOptions::default()).unwrap_err();
    assert!(e.to_string().contains("'phi'"), "{e}");
}

/// `thin_dry` thins the finest level's dry voxels above the band to the target and leaves
/// dry voxels within the band, and dry voxels of coarser levels, as they were.
#[test]
fn thin_dry_thins_only_the_finest_levels_dry_voxels_above_the_band() {
    let t = tree();
    let topo = t.topology();
    let spec = *topo.spec();
    let finest = topo.num_levels() - 1;
    let sdf = |x: DVec3| x.y - 2.45; // the level-2 tiles straddle y = 2.45
                                     // Dry leaf voxels: two at the finest level, one at level 1.
    let mut dry: Vec<(TileId, u8, DVec3)> = Vec::new();
    for (level, want) in [(finest, 2), (1, 1)] {
        let mut found = 0;
        'tiles: for id in topo.level_tiles(level) {
            let mask = topo.child_mask(id).unwrap();
            let o = topo.tile_origin_voxel(id).unwrap();
            for v in 0..125u8 {
                let c = spec.voxel_centre(level, o + floe::math::voxel_local(v as usize));
                if mask >> v & 1 == 0 && sdf(c) > 0.1 {
                    dry.push((id, v, c));
                    found += 1;
                    if found == want {
                        break 'tiles;
                    }
                }
            }
        }
        assert_eq!(found, want, "the tree has dry leaf voxels at level {level}");
    }
    // 40 (a clump), 10 (within the band) and 40 (a coarser clump) particles near their centres.
    let mut pos = Vec::new();
    for (k, &(id, _, c)) in dry.iter().enumerate() {
        let h = topo.voxel_size(id.level);
        let n = if k == 1 { 10 } else { 40 };
        pos.extend(points(
            n,
            c - DVec3::splat(0.2 * h),
            c + DVec3::splat(0.2 * h),
            7 + k as u64,
        ));
    }
    let mut before = Particles::from_positions(pos.clone(), vec![Vec3::ZERO; pos.len()]).unwrap();
    before.reblock(topo).unwrap();
    let u = FaceChannel::new("u", topo, 0.0);
    let run = |thin_dry, threads| {
        let mut q = before.clone();
        let opts = ReseedOptions {
            thin_dry,
            ..ReseedOptions::default()
        };
        let s = in_pool(threads, || {
            reseed(&mut q, topo, &u, &Liquid::Sdf(&sdf), &[], &opts).unwrap()
        });
        (q, s)
    };
    let count = |q: &Particles, k: usize| q.voxel_range(topo, dry[k].0, dry[k].1).unwrap().len();
    let (off, _) = run(false, 1);
    assert_eq!(
        [0, 1, 2].map(|k| count(&off, k)),
        [40, 10, 40],
        "dry voxels are left alone"
    );
    let (on, stats) = run(true, 1);
    assert_eq!([0, 1, 2].map(|k| count(&on, k)), [8, 10, 40]);
    assert_eq!(stats.deleted, 32);
    assert_eq!(stats.thinned_voxels, 1);
    assert_eq!(on.len(), pos.len() + stats.added - 32);
    assert_eq!(
        run(true, 2).0,
        on,
        "thin_dry differs between 1 and 2 threads"
    );
}

#[test]
fn reseed_and_delete_keep_counts_in_band_at_every_level_only_in_liquid() {
    let t = tree();
    let topo = t.topology();
    let spec = *topo.spec();
    // Dense clumps and empty regions: 30 000 particles crowded into x < 2.6, none elsewhere.
    let pos = points(
        30_000,
        DVec3::new(1.0, 1.0, 1.0),
        DVec3::new(2.6, 4.0, 4.0),
        3,
    );
    let mut p = Particles::from_positions(pos.clone(), vec![Vec3::ZERO; pos.len()]).unwrap();
    p.reblock(topo).unwrap();
    let before = p.clone();
    let sdf = |x: DVec3| x.y - 3.0; // liquid below y = 3
    let mut u = FaceChannel::new("u", topo, 0.0);
    u.fill(topo, |a, _| a as f32 + 1.0);
    let opts = ReseedOptions::default();
    let run = |threads| {
        let mut q = before.clone();
        let s = in_pool(threads, || {
            reseed(&mut q, topo, &u, &Liquid::Sdf(&sdf), &[], &opts).unwrap()
        });
        (q, s)
    };
    let (q, stats) = run(1);
    let (q2, stats2) = run(2);
    assert_eq!(q, q2, "reseed differs between 1 and 2 threads");
    assert_eq!(stats, stats2);
    assert!(stats.added > 1000 && stats.deleted > 1000, "{stats:?}");
    assert_eq!(q.len(), before.len() + stats.added - stats.deleted);
    let mut checked = [0usize; 3];
    for id in all_tiles(topo) {
        let mask = topo.child_mask(id).unwrap();
        let o = topo.tile_origin_voxel(id).unwrap();
        for v in 0..125u8 {
            if mask >> v & 1 == 1 {
                continue;
            }
            let local = floe::math::voxel_local(v as usize);
            let centre = spec.voxel_centre(id.level, o + local);
            let n = q.voxel_range(topo, id, v).unwrap().len();
            let n0 = before.voxel_range(topo, id, v).unwrap().len();
            if sdf(centre) < 0.0 {
                assert!((4..=16).contains(&n), "level {} voxel {v}: {n}", id.level);
                if !(4..=16).contains(&n0) {
                    assert_eq!(n, 8, "a fixed voxel holds the target");
                }
                checked[id.level as usize] += 1;
            } else {
                assert_eq!(n, n0, "a dry voxel changed");
            }
            for i in q.voxel_range(topo, id, v).unwrap() {
                assert_eq!(topo.locate(q.positions()[i].as_dvec3()), Some((id, v)));
            }
        }
    }
    assert!(checked.iter().all(|&c| c > 0), "{checked:?}");
    // New particles carry the grid velocity ((1, 2, 3) inside, less within half a voxel of
    // the domain edge where the field falls to zero); kept ones keep theirs (zero).
    let fresh = q.velocities().iter().filter(|v| **v != Vec3::ZERO).count();
    assert_eq!(fresh, stats.added);
    let mut inner = q
        .positions()
        .iter()
        .zip(q.velocities())
        .filter(|(x, v)| **v != Vec3::ZERO && x.min_element() > 0.5 && x.max_element() < 4.5);
    assert!(inner.clone().count() > stats.added / 2);
    assert!(inner.all(|(_, v)| (*v - Vec3::new(1.0, 2.0, 3.0)).length() < 1e-5));
    // Deletion thins the crowded sub-cells: within a thinned voxel, sub-cell counts differ by
    // at most one from the most even split that the original counts allow.
    let id = topo.locate(DVec3::new(1.5, 1.5, 1.5)).unwrap();
    let r = q.voxel_range(topo, id.0, id.1).unwrap();
    assert_eq!(r.len(), 8);
    let mut sub = [0; 8];
    let c = spec.voxel_centre(0, I64Vec3::new(1, 1, 1));
    for i in r {
        let x = q.positions()[i].as_dvec3();
        sub[(x.x >= c.x) as usize | ((x.y >= c.y) as usize) << 1 | ((x.z >= c.z) as usize) << 2] +=
            1;
    }
    assert!(sub.iter().all(|&s| s == 1), "{sub:?}");
}

/// A linear velocity field u = A x + b.
fn linear(x: DVec3) -> DVec3 {
    DVec3::new(
        0.3 + 0.5 * x.x - 0.2 * x.y + 0.1 * x.z,
        -0.4 + 0.1 * x.x + 0.3 * x.y - 0.25 * x.z,
        0.2 - 0.15 * x.x + 0.05 * x.y + 0.4 * x.z,
    )
}
fn gradient(a: usize) -> Vec3 {
    [
        Vec3::new(0.5, -0.2, 0.1),
        Vec3::new(0.1, 0.3, -0.25),
        Vec3::new(-0.15, 0.05, 0.4),
    ][a]
}

/// Points on both sides of every resolution jump and elsewhere, away from the domain edge.
fn probe_points() -> Vec<DVec3> {
    let mut pts: Vec<DVec3> = points(4000, DVec3::splat(0.8), DVec3::splat(4.2), 11)
        .iter()
        .map(|p| p.as_dvec3())
        .collect();
    // Straddle the 0→1 jump plane near x = 1.5..3.5 and the 1→2 jump around (2.5,2.5,2.1).
    for k in 0..200 {
        let t = k as f64 / 200.0;
        for e in [-1e-5, 1e-5] {
            pts.push(DVec3::new(1.5 + e, 2.0 + t, 2.0 + 0.7 * t));
            pts.push(DVec3::new(2.3 + 0.4 * t, 2.5 + 0.3 * t, 1.8 + e));
        }
    }
    pts
}

#[test]
fn interpolant_reproduces_constant_and_linear_fields_across_jumps_and_is_continuous() {
    let t = tree();
    let topo = t.topology();
    let mut u = FaceChannel::new("u", topo, 0.0);
    u.fill(topo, |a, x| linear(x)[a] as f32);
    u.restrict(topo);
    let field = FaceField::new(topo, &u).unwrap();
    let mut s = field.sampler();
    let pts = probe_points();
    let mut worst = 0.0f64;
    for &x in &pts {
        let (v, g) = s.sample_with_gradient(x);
        worst = worst.max((v - linear(x)).length());
        for (a, ga) in g.iter().enumerate() {
            assert!(
                (*ga - gradient(a).as_dvec3()).length() < 1e-4,
                "∇u{a} at {x}: {ga}"
            );
        }
    }
    assert!(worst < 2e-6, "linear field error {worst}");
    // Continuity: both sides of each jump plane agree to the field's variation over 2e-4.
    for q in pts[4000..].chunks(4) {
        for (x, y) in [(q[0], q[2]), (q[1], q[3])] {
            let (a, b) = (s.sample(x), s.sample(y));
            assert!((a - b).length() < 1e-4, "{x} vs {y}");
        }
    }
    // A field that is not linear: still continuous across the jumps.
    let mut w = FaceChannel::new("w", topo, 0.0);
    w.fill(topo, |a, x| {
        ((x.x * 2.0).sin() + (x.y * x.z) + a as f64) as f32
    });
    w.restrict(topo);
    let field = FaceField::new(topo, &w).unwrap();
    let mut s = field.sampler();
    for q in pts[4000..].chunks(4) {
        for (x, y) in [(q[0], q[2]), (q[1], q[3])] {
            let (a, b) = (s.sample(x), s.sample(y));
            assert!((a - b).length() < 5e-4, "{x} vs {y}: {a} {b}");
        }
    }
}

#[test]
fn p2g_then_g2p_reproduces_constant_and_linear_fields_across_jumps() {
    let t = tree();
    let topo = t.topology();
    let mut p = seeded(topo);
    let n = p.len();
    assert!(n > 20_000, "{n}");
    // One coarse voxel away from the domain edge (where faces see particles on one side).
    let pts: Vec<DVec3> = probe_points()
        .into_iter()
        .filter(|x| x.min_element() > 1.0 && x.max_element() < 4.0)
        .collect();
    let errors = |p: &Particles, affine: bool| -> (f64, f64) {
        let grid = p2g(p, topo, affine).unwrap();
        let field = FaceField::new(topo, &grid.velocity).unwrap();
        let mut s = field.sampler();
        let (mut worst, mut sum) = (0.0f64, 0.0f64);
        for &x in &pts {
            let e = (s.sample(x) - linear(x)).length();
            worst = worst.max(e);
            sum += e;
        }
        (worst, sum / pts.len() as f64)
    };
    // Constant field, PIC weights: exact.
    for v in p.velocities_mut() {
        *v = Vec3::new(1.0, -2.0, 0.5);
    }
    let grid = p2g(&p, topo, false).unwrap();
    let field = FaceField::new(topo, &grid.velocity).unwrap();
    let mut s = field.sampler();
    for &x in &pts {
        let e = (s.sample(x) - DVec3::new(1.0, -2.0, 0.5)).length();
        assert!(e < 1e-5, "constant field at {x}: error {e}");
    }
    // Every face inside the seeded region has weight.
    for l in 0..topo.num_levels() {
        assert!(grid.weight.level(l).iter().flatten().any(|&w| w > 0.0));
    }
    // Linear field: plain P2G is a weighted mean, biased by O(h |∇u|) where the particle
    // distribution is one-sided; APIC's affine columns make it exact.
    let pos: Vec<DVec3> = p.positions().iter().map(|x| x.as_dvec3()).collect();
    for (v, x) in p.velocities_mut().iter_mut().zip(&pos) {
        *v = linear(*x).as_vec3();
    }
    let (worst, mean) = errors(&p, false);
    // Unweighted means (fine particles outweighing coarse ones 125:1) give 0.36 / 0.096 here.
    assert!(
        worst < 0.1 && mean < 0.02,
        "PIC linear: worst {worst}, mean {mean}"
    );
    p.add_affine().unwrap();
    for (a, name) in AFFINE.iter().enumerate() {
        p.vector_mut(name).unwrap().fill(gradient(a));
    }
    let (worst, mean) = errors(&p, true);
    assert!(worst < 2e-5, "APIC linear: worst {worst}, mean {mean}");
    // G2P with APIC recovers the affine columns; P2G is the same at 1 and 2 threads.
    let grid = p2g(&p, topo, true).unwrap();
    let mut q = p.clone();
    for name in AFFINE {
        q.vector_mut(name).unwrap().fill(Vec3::ZERO);
    }
    g2p(&mut q, topo, &grid.velocity, None, Transfer::Apic).unwrap();
    for (a, name) in AFFINE.iter().enumerate() {
        for (c, x) in q.vector(name).unwrap().iter().zip(q.positions()) {
            if x.min_element() > 1.0 && x.max_element() < 4.0 {
                assert!((*c - gradient(a)).length() < 1e-3, "{name}: {c}");
            }
        }
    }
    let one = in_pool(1, || p2g(&p, topo, true).unwrap());
    let two = in_pool(2, || p2g(&p, topo, true).unwrap());
    for l in 0..topo.num_levels() {
        assert_eq!(one.velocity.level(l), two.velocity.level(l));
        assert_eq!(one.weight.level(l), two.weight.level(l));
    }
}

/// P2G on a uniform tree of eight tiles equals the sum over all particles of the definition:
/// every face's weight is Σ hat · (1 / particles in the particle's voxel) and its velocity the
/// weighted mean, whichever tile the particle lives in (its own, a face, edge or corner
/// neighbour of the face's tile, or where the domain ends).
#[test]
fn p2g_equals_the_direct_sum_over_all_particles() {
    let spec = TreeSpec::new(DVec3::ZERO, 1.0, 1).unwrap();
    let roots: Vec<I64Vec3> = (0..8)
        .map(|i| I64Vec3::new(i & 1, i >> 1 & 1, i >> 2))
        .collect();
    let t = TileTree::build(spec, &roots, |_| false).unwrap();
    let topo = t.topology();
    let pos = points(6000, DVec3::splat(0.02), DVec3::splat(9.98), 5);
    let vel: Vec<Vec3> = points(6000, DVec3::splat(-1.0), DVec3::splat(1.0), 6);
    let mut p = Particles::from_positions(pos.clone(), vel).unwrap();
    p.reblock(topo).unwrap();
    let (pos, vel) = (p.positions().to_vec(), p.velocities().to_vec());
    let mut count = std::collections::HashMap::new();
    for x in &pos {
        *count.entry(x.floor().as_i64vec3()).or_insert(0usize) += 1;
    }
    let grid = p2g(&p, topo, false).unwrap();
    let mut checked = 0;
    for axis in 0..3 {
        for z in 0..10 + (axis == 2) as i64 {
            for y in 0..10 + (axis == 1) as i64 {
                for x in 0..10 + (axis == 0) as i64 {
                    let g = I64Vec3::new(x, y, z);
                    let mut f = g.as_dvec3() + DVec3::splat(0.5);
                    f[axis] -= 0.5;
                    let (mut w, mut wu) = (0.0f64, 0.0f64);
                    for (xp, vp) in pos.iter().zip(&vel) {
                        let d = (xp.as_dvec3() - f).abs();
                        let hat = (1.0 - d).max(DVec3::ZERO);
                        let vol = 1.0 / count[&xp.floor().as_i64vec3()] as f64;
                        let k = hat.x * hat.y * hat.z * vol;
                        w += k;
                        wu += k * vp[axis] as f64;
                    }
                    let gw = grid.weight.value(topo, 0, axis, g).unwrap() as f64;
                    let gu = grid.velocity.value(topo, 0, axis, g).unwrap() as f64;
                    assert!(
                        (gw - w).abs() < 1e-5 * (1.0 + w),
                        "weight {axis} {g}: {gw} vs {w}"
                    );
                    if w > 1e-3 {
                        let u = wu / w;
                        assert!((gu - u).abs() < 1e-4, "velocity {axis} {g}: {gu} vs {u}");
                        checked += 1;
                    }
                }
            }
        }
    }
    assert!(checked > 3000, "{checked}");
}

/// P2G at a resolution jump equals the definition on every authoritative face (neither side
/// refined): the weight Σ hat_l · (level-l voxel volumes the particle stands for: 125^(l −
/// its leaf level) / particles in its leaf voxel) over all particles, coarser and finer ones
/// included, and the weighted mean velocity. The particles are placed so that fine tiles next
/// to the jump without particles of their own gather coarse ones, and coarse faces gather
/// fine particles from some fine tiles only.
#[test]
fn p2g_equals_the_direct_sum_across_a_resolution_jump() {
    let spec = TreeSpec::new(DVec3::ZERO, 1.0, 2).unwrap();
    let roots: Vec<I64Vec3> = (0..8)
        .map(|i| I64Vec3::new(i & 1, i >> 1 & 1, i >> 2))
        .collect();
    // Level 1 where x < 4 (a jump across the plane x = 4, inside the level-0 tile).
    let t = TileTree::build(spec, &roots, |v| v.level == 0 && v.centre.x < 4.0).unwrap();
    let topo = t.topology();
    let mut pos = points(
        5000,
        DVec3::new(4.0, 0.02, 0.02),
        DVec3::new(6.5, 9.98, 9.98),
        11,
    );
    pos.extend(points(
        4000,
        DVec3::new(3.3, 0.02, 0.02),
        DVec3::new(3.999, 4.9, 9.98),
        12,
    ));
    let vel: Vec<Vec3> = points(pos.len(), DVec3::splat(-1.0), DVec3::splat(1.0), 13);
    let mut p = Particles::from_positions(pos, vel).unwrap();
    p.reblock(topo).unwrap();
    let (pos, vel) = (p.positions().to_vec(), p.velocities().to_vec());
    let leaf: Vec<(TileId, u8)> = pos
        .iter()
        .map(|x| topo.locate(x.as_dvec3()).unwrap())
        .collect();
    let mut count = std::collections::HashMap::new();
    for l in &leaf {
        *count.entry(*l).or_insert(0usize) += 1;
    }
    let grid = p2g(&p, topo, false).unwrap();
    // The particles by x, so each face sums only those within its hat along x.
    let mut by_x: Vec<usize> = (0..pos.len()).collect();
    by_x.sort_by(|&i, &j| pos[i].x.total_cmp(&pos[j].x));
    let xs: Vec<f64> = by_x.iter().map(|&i| pos[i].x as f64).collect();
    // 0: no tile at this level (a coarser leaf or outside), 1: a leaf, 2: refined.
    let status = |l: u8, g: I64Vec3| -> u8 {
        let tc = g.div_euclid(I64Vec3::splat(5));
        match topo.find_tile(l, tc) {
            None => 0,
            Some(id) => {
                let c = g - tc * 5;
                let v = (c.z * 25 + c.y * 5 + c.x) as u32;
                if topo.child_mask(id).unwrap() >> v & 1 == 1 {
                    2
                } else {
                    1
                }
            }
        }
    };
    let (mut checked, mut near_jump) = ([0usize; 2], 0usize);
    for l in 0..2u8 {
        let h = topo.voxel_size(l);
        let n = 10 * 5i64.pow(l as u32);
        for axis in 0..3 {
            for z in 0..n + (axis == 2) as i64 {
                for y in 0..n + (axis == 1) as i64 {
                    for x in 0..n + (axis == 0) as i64 {
                        let g = I64Vec3::new(x, y, z);
                        let mut below = g;
                        below[axis] -= 1;
                        let (a, b) = (status(l, g), status(l, below));
                        if a == 2 || b == 2 || (a != 1 && b != 1) {
                            continue;
                        }
                        let mut f = (g.as_dvec3() + DVec3::splat(0.5)) * h;
                        f[axis] -= 0.5 * h;
                        let (mut w, mut wu) = (0.0f64, 0.0f64);
                        let first = xs.partition_point(|&x| x < f.x - h);
                        let last = xs.partition_point(|&x| x <= f.x + h);
                        for &i in &by_x[first..last] {
                            let (xp, vp, lp) = (pos[i], vel[i], &leaf[i]);
                            let d = (xp.as_dvec3() - f).abs() / h;
                            let hat = (1.0 - d).max(DVec3::ZERO);
                            let vol = 125f64.powi(l as i32 - lp.0.level as i32) / count[lp] as f64;
                            let k = hat.x * hat.y * hat.z * vol;
                            w += k;
                            wu += k * vp[axis] as f64;
                        }
                        let gw = grid.weight.value(topo, l, axis, g).unwrap() as f64;
                        let gu = grid.velocity.value(topo, l, axis, g).unwrap() as f64;
                        assert!(
                            (gw - w).abs() < 1e-5 * (1.0 + w),
                            "level {l} weight {axis} {g}: {gw} vs {w}"
                        );
                        if w > 1e-3 {
                            let u = wu / w;
                            assert!(
                                (gu - u).abs() < 1e-4 * (1.0 + u.abs()),
                                "level {l} velocity {axis} {g}: {gu} vs {u}"
                            );
                            checked[l as usize] += 1;
                            if a != b {
                                near_jump += 1;
                            }
                        }
                    }
                }
            }
        }
    }
    assert!(checked[0] > 500 && checked[1] > 3000, "{checked:?}");
    assert!(near_jump > 200, "{near_jump}");
}

/// The blend tests' fields: particles at (5, 0, 0), P2G's field (0, 1, 0) and the new one
/// (0, 3, 0), and the particles away from the domain edge, where the fields fall to zero
/// within half a voxel.
fn blend_case(topo: &Topology) -> (Particles, FaceChannel, FaceChannel, Vec<usize>) {
    let mut p = seeded(topo);
    for v in p.velocities_mut() {
        *v = Vec3::new(5.0, 0.0, 0.0);
    }
    let mut old = FaceChannel::new("old", topo, 0.0);
    old.fill(topo, |a, _| if a == 1 { 1.0 } else { 0.0 });
    let mut new = FaceChannel::new("new", topo, 0.0);
    new.fill(topo, |a, _| if a == 1 { 3.0 } else { 0.0 });
    let keep: Vec<usize> = (0..p.len())
        .filter(|&i| {
            let x = p.positions()[i];
            x.min_element() > 1.0 && x.max_element() < 4.0
        })
        .collect();
    (p, old, new, keep)
}

#[test]
fn flip_pic_blend() {
    let t = tree();
    let topo = t.topology();
    let (mut p, old, new, keep) = blend_case(topo);
    let mut flip = p.clone();
    g2p(
        &mut flip,
        topo,
        &new,
        Some(&old),
        Transfer::Flip { ratio: 0.75 },
    )
    .unwrap();
    // 0.75 · ((5,0,0) + (0,2,0)) + 0.25 · (0,3,0)
    for &i in &keep {
        let v = flip.velocities()[i];
        assert!((v - Vec3::new(3.75, 2.25, 0.0)).length() < 1e-5, "{v}");
    }
    let mut pic = p.clone();
    g2p(&mut pic, topo, &new, None, Transfer::Pic).unwrap();
    for &i in &keep {
        let v = pic.velocities()[i];
        assert!((v - Vec3::new(0.0, 3.0, 0.0)).length() < 1e-5, "{v}");
    }
    let e = g2p(&mut p, topo, &new, None, Transfer::Flip { ratio: 0.9 }).unwrap_err();
    assert!(matches!(e, ParticleError::BadParameter { name: "old", .. }));
    let e = g2p(
        &mut p,
        topo,
        &new,
        Some(&old),
        Transfer::Flip { ratio: 1.5 },
    )
    .unwrap_err();
    assert!(matches!(e, ParticleError::BadParameter { .. }));
}

/// `g2p_with_pic`: an axis whose faces carry PIC weight c takes `ratio · (1 − c)` of FLIP
/// (c = 1: the grid value, as beside a solid), other axes keep the plain blend, and zero
/// weights are bit-identical to `g2p`.
#[test]
fn flip_leans_to_pic_where_the_pic_weight_says() {
    let t = tree();
    let topo = t.topology();
    let (p, old, new, keep) = blend_case(topo);
    assert!(keep.len() > 100);
    let flip = Transfer::Flip { ratio: 0.75 };
    for (c, want_y) in [(1.0f32, 3.0f32), (0.5, 0.375 * 2.0 + 0.625 * 3.0)] {
        let mut pic = FaceChannel::new("pic", topo, 0.0);
        pic.fill(topo, |a, _| if a == 1 { c } else { 0.0 });
        let mut q = p.clone();
        g2p_with_pic(&mut q, topo, &new, Some(&old), flip, Some(&pic)).unwrap();
        for &i in &keep {
            let v = q.velocities()[i];
            assert!(
                (v - Vec3::new(3.75, want_y, 0.0)).length() < 1e-5,
                "c = {c}: {v}"
            );
        }
    }
    let zero = FaceChannel::new("pic", topo, 0.0);
    let (mut a, mut b) = (p.clone(), p.clone());
    g2p(&mut a, topo, &new, Some(&old), flip).unwrap();
    g2p_with_pic(&mut b, topo, &new, Some(&old), flip, Some(&zero)).unwrap();
    assert!(a
        .velocities()
        .iter()
        .zip(b.velocities())
        .all(|(x, y)| x.to_array().map(f32::to_bits) == y.to_array().map(f32::to_bits)));
}

#[test]
fn rigid_rotation_returns_particles_to_their_start() {
    let t = tree();
    let topo = t.topology();
    let w = 2.0;
    let mut u = FaceChannel::new("u", topo, 0.0);
    // Rotation about the z axis through the centre: u = ω × (x − c).
    u.fill(topo, |a, x| {
        let d = x - C;
        [-w * d.y, w * d.x, 0.0][a] as f32
    });
    u.restrict(topo);
    let start: Vec<Vec3> = points(
        3000,
        DVec3::new(1.2, 1.2, 1.0),
        DVec3::new(3.8, 3.8, 4.0),
        5,
    )
    .into_iter()
    .filter(|p| (p.as_dvec3() - C).truncate().length() < 1.3)
    .collect();
    for scheme in [Scheme::Rk2, Scheme::Rk3] {
        let mut p =
            Particles::from_positions(start.clone(), vec![Vec3::ZERO; start.len()]).unwrap();
        p.add_scalar("id", 0.0).unwrap();
        for (i, x) in p.scalar_mut("id").unwrap().iter_mut().enumerate() {
            *x = i as f32;
        }
        p.reblock(topo).unwrap();
        let opts = AdvectOptions {
            scheme,
            ..AdvectOptions::default()
        };
        let frames = 24;
        let dt = std::f64::consts::TAU / w / frames as f64;
        let mut substeps = 0;
        for _ in 0..frames {
            let s = advect(&mut p, topo, &u, dt, &[], &opts).unwrap();
            substeps += s.substeps;
            assert!(!p.is_blocked_for(topo));
            assert_eq!(p.reblock(topo).unwrap().kept, start.len());
        }
        // CFL 1 on the finest voxel (0.04) at |u| ≤ ω · 2.5√2.
        assert!(substeps > 24 * 15, "{substeps} substeps");
        let ids = p.scalar("id").unwrap();
        let worst = p
            .positions()
            .iter()
            .zip(ids)
            .map(|(x, &i)| (*x - start[i as usize]).length())
            .fold(0.0f32, f32::max);
        let tol = if scheme == Scheme::Rk2 { 2e-3 } else { 2e-4 };
        assert!(worst < tol, "{scheme:?}: worst return error {worst}");
    }
}

/// Tiles in slow flow take their own substeps (`AdvectOptions::cfl`): a fast jet far from
/// the particles raises the step's maximum speed, and so its substeps, but changes no bit of
/// particles whose reach holds only slow flow; their paths stay accurate.
#[test]
fn a_far_fast_jet_changes_no_bit_of_particles_in_slow_flow() {
    // Uniform 0.2 voxels over [0,5]³ (125 level-1 tiles): no jumps.
    let spec = TreeSpec::new(DVec3::ZERO, 1.0, 2).unwrap();
    let t = TileTree::build(spec, &[I64Vec3::ZERO], |v| v.level == 0).unwrap();
    let topo = t.topology();
    let w = 1.0;
    let field = |jet: f64| {
        let mut u = FaceChannel::new("u", topo, 0.0);
        u.fill(topo, |a, x| {
            let d = x - C;
            let fast = if a == 0 && x.y > 4.2 { jet } else { 0.0 };
            ([-w * d.y, w * d.x, 0.0][a] + fast) as f32
        });
        u.restrict(topo);
        u
    };
    // 500 particles in the tile [2,3)³.
    let start = points(500, DVec3::splat(2.0), DVec3::splat(3.0), 11);
    let dt = 0.3;
    let run = |u: &FaceChannel| {
        let mut p =
            Particles::from_positions(start.clone(), vec![Vec3::ZERO; start.len()]).unwrap();
        p.add_scalar("id", 0.0).unwrap();
        for (i, x) in p.scalar_mut("id").unwrap().iter_mut().enumerate() {
            *x = i as f32;
        }
        p.reblock(topo).unwrap();
        let s = advect(&mut p, topo, u, dt, &[], &AdvectOptions::default()).unwrap();
        // In the start's order (the re-block sorted them).
        let mut out = vec![Vec3::NAN; start.len()];
        for (x, &i) in p.positions().iter().zip(p.scalar("id").unwrap()) {
            out[i as usize] = *x;
        }
        (out, s)
    };
    let (calm, s_calm) = run(&field(0.0));
    let (jet, s_jet) = run(&field(10.0));
    // CFL 1 on 0.2 voxels: the per-axis largest |u_x|, |u_y| are 2.5 and 2.5 without the jet
    // (6 substeps), about 8.3 and 2.5 with it (13).
    assert_eq!(s_calm.substeps, 6);
    assert_eq!(s_jet.substeps, 13);
    // The tile's reach (4 voxels past it) sees |u_x|, |u_y| ≤ 1.3: 3 substeps.
    assert_eq!(s_jet.particle_substeps, 3 * start.len() as u64);
    assert_eq!(s_calm.particle_substeps, s_jet.particle_substeps);
    assert!(calm
        .iter()
        .zip(&jet)
        .all(|(a, b)| a.to_array() == b.to_array()));
    // The rotation by w·dt about the z axis through C, to RK2's accuracy.
    let (sn, cs) = (w * dt).sin_cos();
    let worst = start
        .iter()
        .zip(&jet)
        .map(|(x0, x)| {
            let d = x0.as_dvec3() - C;
            let r = C + DVec3::new(cs * d.x - sn * d.y, sn * d.x + cs * d.y, d.z);
            (x.as_dvec3() - r).length()
        })
        .fold(0.0, f64::max);
    assert!(worst < 1e-3, "worst error {worst}");
}

#[test]
fn colliders_keep_particles_outside() {
    let t = tree();
    let topo = t.topology();
    let mut u = FaceChannel::new("u", topo, 0.0);
    u.fill(topo, |a, _| if a == 0 { 1.0 } else { 0.0 });
    let centre = DVec3::new(3.0, 2.5, 2.5);
    let sphere = move |x: DVec3| (x - centre).length() - 0.6;
    let floor = |x: DVec3| x.z - 1.0;
    // Particles upstream of the sphere and some starting inside it or below the floor.
    let mut pos = points(
        6000,
        DVec3::new(1.0, 1.8, 0.8),
        DVec3::new(3.0, 3.2, 3.2),
        9,
    );
    pos.push(centre.as_vec3());
    let mut p = Particles::from_positions(pos.clone(), vec![Vec3::ZERO; pos.len()]).unwrap();
    p.reblock(topo).unwrap();
    let colliders: [&(dyn Fn(DVec3) -> f64 + Sync); 2] = [&sphere, &floor];
    let mut projected = 0;
    for _ in 0..10 {
        projected += advect(&mut p, topo, &u, 0.1, &colliders, &AdvectOptions::default())
            .unwrap()
            .projected;
        p.reblock(topo).unwrap();
        for x in p.positions() {
            let x = x.as_dvec3();
            assert!(
                sphere(x) >= 0.0 && floor(x) >= 0.0,
                "{x} inside: {}",
                sphere(x)
            );
        }
    }
    assert!(projected > 500, "{projected}");
}

/// With a Lipschitz bound of the SDFs, particles far from the colliders skip the test: the
/// same positions and projections to the bit as testing after every substep, with far fewer
/// SDF evaluations (a particle heading for the sphere or the floor is tested again before
/// its path since the last test could have reached them).
#[test]
fn the_lipschitz_skip_of_the_collider_test_changes_no_bit() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let t = tree();
    let topo = t.topology();
    let mut u = FaceChannel::new("u", topo, 0.0);
    u.fill(topo, |a, x| {
        let c = x - DVec3::splat(2.5);
        [1.0 + 0.3 * c.y, -0.5 * c.x, -0.4 - 0.2 * c.x][a] as f32
    });
    u.restrict(topo);
    let calls = AtomicUsize::new(0);
    let centre = DVec3::new(3.0, 2.5, 2.5);
    let sphere = |x: DVec3| {
        calls.fetch_add(1, Ordering::Relaxed);
        (x - centre).length() - 0.6
    };
    let floor = |x: DVec3| x.z - 1.0;
    let pos = points(
        6000,
        DVec3::new(1.0, 1.5, 0.8),
        DVec3::new(3.5, 3.5, 3.5),
        21,
    );
    let start = Particles::from_positions(pos.clone(), vec![Vec3::ZERO; pos.len()]).unwrap();
    let colliders: [&(dyn Fn(DVec3) -> f64 + Sync); 2] = [&sphere, &floor];
    let run = |lipschitz: Option<f64>| {
        let mut p = start.clone();
        let opts = AdvectOptions {
            sdf_lipschitz: lipschitz,
            ..AdvectOptions::default()
        };
        let (mut projected, mut substeps) = (0, 0);
        calls.store(0, Ordering::Relaxed);
        for _ in 0..6 {
            p.reblock(topo).unwrap();
            let s = advect(&mut p, topo, &u, 0.1, &colliders, &opts).unwrap();
            projected += s.projected;
            substeps += s.substeps;
        }
        (p, projected, substeps, calls.load(Ordering::Relaxed))
    };
    let (every, projected, substeps, all_calls) = run(None);
    let (skip, projected_skip, _, skip_calls) = run(Some(1.0));
    assert!(projected > 500 && substeps >= 12, "{projected} {substeps}");
    assert_eq!(projected, projected_skip);
    for (a, b) in every.positions().iter().zip(skip.positions()) {
        assert_eq!(
            a.to_array().map(f32::to_bits),
            b.to_array().map(f32::to_bits)
        );
    }
    assert!(
        skip_calls * 3 < all_calls * 2,
        "{skip_calls} SDF calls with the skip, {all_calls} without"
    );
    let mut p = start.clone();
    p.reblock(topo).unwrap();
    let bad = AdvectOptions {
        sdf_lipschitz: Some(0.0),
        ..AdvectOptions::default()
    };
    assert!(advect(&mut p, topo, &u, 0.1, &colliders, &bad).is_err());
}

/// A particle that crosses a wall is reflected back as far as it went in, so the slab that
/// crossed keeps its spacing: projecting onto the surface stacked a third of these particles in
/// one sheet at the wall, where a grid velocity that vanishes at the wall never moves them off.
#[test]
fn particles_that_cross_a_wall_are_reflected_not_stacked_on_it() {
    let t = tree();
    let topo = t.topology();
    let h = topo.voxel_size(2);
    let mut u = FaceChannel::new("u", topo, 0.0);
    u.fill(topo, |a, _| if a == 2 { -1.0 } else { 0.0 });
    let floor = |x: DVec3| x.z - 2.0;
    let pos = points(
        30_000,
        DVec3::new(2.3, 2.3, 2.0),
        DVec3::new(2.7, 2.7, 2.3),
        11,
    );
    let mut p = Particles::from_positions(pos.clone(), vec![Vec3::ZERO; pos.len()]).unwrap();
    p.reblock(topo).unwrap();
    let colliders: [&(dyn Fn(DVec3) -> f64 + Sync); 1] = [&floor];
    let s = advect(&mut p, topo, &u, 0.1, &colliders, &AdvectOptions::default()).unwrap();
    assert!(s.projected > 5_000, "{}", s.projected);
    let heights: Vec<f64> = p.positions().iter().map(|x| floor(x.as_dvec3())).collect();
    assert!(heights.iter().all(|&z| z >= 0.0));
    // Each of the three substeps folds what crossed back above the floor (a model of the
    // same rule in f64 gives 2.7% of the particles within 0.05 voxels of it, and a mean of
    // 0.0333 m over those below 0.1 m); projection stacks the third that crossed there (33%,
    // mean 0.025 m).
    let sheet = heights.iter().filter(|&&z| z < 0.05 * h).count() as f64 / heights.len() as f64;
    assert!(
        sheet < 0.05,
        "{:.1}% within 0.05 voxels of the floor",
        sheet * 100.0
    );
    let low: Vec<f64> = heights.iter().copied().filter(|&z| z < 0.1).collect();
    let mean = low.iter().sum::<f64>() / low.len() as f64;
    assert!(
        (mean - 0.0333).abs() < 0.002,
        "mean height below 0.1 m: {mean}"
    );
}

#[test]
fn empty_trees_no_particles_nan_and_mismatches_give_errors_or_counted_drops() {
    // Empty tree: everything is outside and dropped; transfers work on nothing.
    let spec = TreeSpec::new(DVec3::ZERO, 1.0, 2).unwrap();
    let empty = TileTree::new(spec, &[]).unwrap();
    let et = empty.topology();
    let mut p = Particles::from_positions(vec![Vec3::ONE; 5], vec![Vec3::ZERO; 5]).unwrap();
    let s = p.reblock(et).unwrap();
    assert_eq!((s.kept, s.dropped_outside), (0, 5));
    let grid = p2g(&p, et, false).unwrap();
    assert_eq!(grid.velocity.bytes(), 0);
    let zero = FaceChannel::new("u", et, 0.0);
    advect(&mut p, et, &zero, 0.1, &[], &AdvectOptions::default()).unwrap();

    let t = tree();
    let topo = t.topology();
    // No particles: P2G gives zero weights everywhere, G2P and advection are no-ops.
    let mut none = Particles::new();
    none.reblock(topo).unwrap();
    let grid = p2g(&none, topo, false).unwrap();
    assert!(grid.weight.level(0).iter().flatten().all(|&w| w == 0.0));
    g2p(&mut none, topo, &grid.velocity, None, Transfer::Pic).unwrap();
    advect(
        &mut none,
        topo,
        &grid.velocity,
        0.1,
        &[],
        &AdvectOptions::default(),
    )
    .unwrap();

    // Not blocked (new, moved, other tree): a clear error.
    let mut p = Particles::from_positions(vec![Vec3::splat(2.0)], vec![Vec3::ZERO]).unwrap();
    assert_eq!(p2g(&p, topo, false).unwrap_err(), ParticleError::NotBlocked);
    p.reblock(topo).unwrap();
    p.positions_mut()[0] = Vec3::splat(f32::NAN);
    assert_eq!(p2g(&p, topo, false).unwrap_err(), ParticleError::NotBlocked);
    assert_eq!(p.reblock(topo).unwrap().dropped_nonfinite, 1);
    assert!(p.is_empty());
    let other = TileTree::new(spec, &[I64Vec3::ZERO, I64Vec3::X]).unwrap();
    assert_eq!(
        p2g(&p, other.topology(), false).unwrap_err(),
        ParticleError::NotBlocked
    );
    // A face channel of another tree, non-finite grid velocity, bad parameters.
    let wrong = FaceChannel::new("u", other.topology(), 0.0);
    let e = advect(&mut p, topo, &wrong, 0.1, &[], &AdvectOptions::default()).unwrap_err();
    assert!(
        matches!(e, ParticleError::FaceChannelMismatch { .. }),
        "{e}"
    );
    let mut nan = FaceChannel::new("u", topo, 0.0);
    nan.level_mut(1)[3][17] = f32::NAN;
    let e = advect(&mut p, topo, &nan, 0.1, &[], &AdvectOptions::default()).unwrap_err();
    assert_eq!(
        e,
        ParticleError::NonFiniteVelocity {
            channel: "u".into(),
            level: 1,
            tile: 3
        }
    );
    let u = FaceChannel::new("u", topo, 0.0);
    assert!(advect(&mut p, topo, &u, f64::NAN, &[], &AdvectOptions::default()).is_err());
    let bad = ReseedOptions {
        min: 9,
        ..ReseedOptions::default()
    };
    assert!(reseed(&mut p, topo, &u, &Liquid::Everywhere, &[], &bad).is_err());
    assert!(Particles::from_positions(vec![Vec3::ZERO; 2], vec![]).is_err());
    assert!(p.add_scalar("a", 0.0).is_ok() && p.add_scalar("a", 1.0).is_err());
    assert!(p.scalar("missing").is_err() && p.vector("a").is_err());
    // Messages name what went wrong.
    assert!(ParticleError::NotBlocked.to_string().contains("reblock"));
}
