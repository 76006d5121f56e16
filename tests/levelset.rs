//! Level-set integration tests: adaptive redistancing of distorted spheres and boxes.

use floe::levelset::{redistance, RedistanceOptions};
use floe::math::{voxel_local, DVec3, I64Vec3, Interp};
use floe::tree::{ChannelSpec, Restriction, TileId, TileTree, TreeSpec, VoxelInfo};

const R: f64 = 0.6;

fn sphere(p: DVec3) -> f64 {
    p.length() - R
}

fn box_sdf(p: DVec3) -> f64 {
    let b = DVec3::new(0.55, 0.4, 0.45);
    let q = p.abs() - b;
    q.max(DVec3::ZERO).length() + q.max_element().min(0.0)
}

/// Positive distortion: φ keeps its zero set but |∇φ| ranges over about 0.4..2.
fn distort(p: DVec3, d: f64) -> f64 {
    let g = 1.0 + 0.6 * (5.0 * p.x).sin() * (4.0 * p.y).sin() * (3.0 * p.z + 0.3).cos();
    d * g * (1.0 + 2.0 * d.abs())
}

/// 2³ level-0 tiles of h0 = 0.25 (domain ±1.25), 3 levels, finest h = 0.01 in a band.
fn band_tree(sdf: fn(DVec3) -> f64) -> TileTree {
    tree_on_eight_roots(3, move |v| sdf(v.centre).abs() < 1.5 * v.size)
}

/// 2³ level-0 tiles of h0 = 0.25 with `levels` levels, refined where `refine` says, and a
/// "phi" channel (far value 1e3).
fn tree_on_eight_roots(levels: u8, refine: impl Fn(&VoxelInfo) -> bool + Sync) -> TileTree {
    let spec = TreeSpec::new(DVec3::ZERO, 0.25, levels).unwrap();
    let mut roots = Vec::new();
    for z in -1..1 {
        for y in -1..1 {
            for x in -1..1 {
                roots.push(I64Vec3::new(x, y, z));
            }
        }
    }
    let mut tree = TileTree::build(spec, &roots, refine).unwrap();
    tree.add_channel(ChannelSpec::new(
        "phi",
        1.0e3f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    tree
}

struct LevelError {
    level: u8,
    leaves: usize,
    max_err: f64,
    mean_err: f64,
}

/// Errors (in voxels of each level) of the leaf values against the exact distance, for leaves
/// within `band` voxels of the interface.
fn errors_per_level(
    tree: &TileTree,
    sdf: fn(DVec3) -> f64,
    band: f64,
    keep: impl Fn(DVec3) -> bool,
) -> Vec<LevelError> {
    let topo = tree.topology();
    let phi = tree.channel::<f32>("phi").unwrap();
    let mut out = Vec::new();
    for l in 0..topo.num_levels() {
        let h = topo.voxel_size(l);
        let (mut n, mut max, mut sum) = (0usize, 0.0f64, 0.0f64);
        for id in topo.level_tiles(l) {
            let mask = topo.child_mask(id).unwrap();
            let o = topo.tile_origin_voxel(id).unwrap();
            let blk = phi.block(id).unwrap();
            for (v, &val) in blk.iter().enumerate() {
                if mask >> v & 1 == 1 {
                    continue;
                }
                let c = tree.spec().voxel_centre(l, o + voxel_local(v));
                let d = sdf(c);
                if d.abs() > band * h || !keep(c) {
                    continue;
                }
                let e = (val as f64 - d).abs() / h;
                n += 1;
                max = max.max(e);
                sum += e;
            }
        }
        out.push(LevelError {
            level: l,
            leaves: n,
            max_err: max,
            mean_err: sum / n.max(1) as f64,
        });
    }
    out
}

/// Statistics of |∇φ| − 1 over a set of voxels.
#[derive(Debug, Default)]
struct GradStats {
    count: usize,
    max: f64,
    sq: f64,
    within: usize,
    worst_at: DVec3,
}

impl GradStats {
    fn add(&mut self, e: f64, at: DVec3) {
        self.count += 1;
        if e > self.max {
            self.max = e;
            self.worst_at = at;
        }
        self.sq += e * e;
        self.within += (e <= 0.05) as usize;
    }
    fn rms(&self) -> f64 {
        (self.sq / self.count.max(1) as f64).sqrt()
    }
    fn fraction_within(&self) -> f64 {
        self.within as f64 / self.count.max(1) as f64
    }
}

/// |∇φ| at finest leaves with `lo·h ≤ |d| ≤ hi·h` accepted by `keep`, from the band's own
/// values: central differences, one-sided on an axis whose other neighbour is a coarser leaf
/// (the band's edge). Returns the band's statistics and, separately, those of the central
/// differences that read a coarser leaf across the band's edge (which measure the coarser
/// level's accuracy and the prolongation, not the band's).
fn gradient_check(
    tree: &TileTree,
    sdf: fn(DVec3) -> f64,
    lo: f64,
    hi: f64,
    keep: impl Fn(DVec3) -> bool,
) -> (GradStats, GradStats) {
    let topo = tree.topology();
    let l = topo.num_levels() - 1;
    let h = topo.voxel_size(l);
    let (mut band, mut edge) = (GradStats::default(), GradStats::default());
    for id in topo.level_tiles(l) {
        let halo = tree.halo::<f32>("phi", id, Interp::Linear).unwrap();
        let o = topo.tile_origin_voxel(id).unwrap();
        for v in 0..125 {
            let q = voxel_local(v);
            let c = tree.spec().voxel_centre(l, o + q);
            let d = sdf(c).abs();
            if d < lo * h || d > hi * h || !keep(c) {
                continue;
            }
            let (x, y, z) = (q.x as i32, q.y as i32, q.z as i32);
            let at = |k: [i32; 3]| halo.get(x + k[0], y + k[1], z + k[2]) as f64;
            // A halo value is a finest leaf's inside the tile, or if the neighbouring finest
            // tile exists.
            let fine = |k: [i32; 3]| {
                let p = c + DVec3::new(k[0] as f64, k[1] as f64, k[2] as f64) * h;
                let inside = (0..5).contains(&(x + k[0]))
                    && (0..5).contains(&(y + k[1]))
                    && (0..5).contains(&(z + k[2]));
                inside || topo.locate(p).is_some_and(|(t, _)| t.level == l)
            };
            let mut gb = [0.0; 3];
            let mut gc = [0.0; 3];
            let mut crosses = false;
            for (a, (b, cc)) in gb.iter_mut().zip(gc.iter_mut()).enumerate() {
                let mut e = [0; 3];
                e[a] = 1;
                let m = [-e[0], -e[1], -e[2]];
                let (fp, fm) = (fine(e), fine(m));
                *cc = (at(e) - at(m)) / (2.0 * h);
                crosses |= !(fp && fm);
                *b = match (fp, fm) {
                    (true, true) => *cc,
                    (true, false) => (at(e) - at([0; 3])) / h,
                    (false, true) => (at([0; 3]) - at(m)) / h,
                    (false, false) => unreachable!("a finest voxel has a finest neighbour"),
                };
            }
            band.add((DVec3::from(gb).length() - 1.0).abs(), c);
            if crosses {
                edge.add((DVec3::from(gc).length() - 1.0).abs(), c);
            }
        }
    }
    (band, edge)
}

fn print_gradient(what: &str, band: &GradStats, edge: &GradStats) {
    println!(
        "{what} |grad phi| in the band: {} voxels, max |g|-1 = {:.4} at {:.3}, rms {:.4}, within 5%: {:.5}",
        band.count,
        band.max,
        band.worst_at,
        band.rms(),
        band.fraction_within()
    );
    println!(
        "{what} |grad phi| central across the band's edge: {} voxels, max |g|-1 = {:.4}, rms {:.4}, within 5%: {:.5}",
        edge.count,
        edge.max,
        edge.rms(),
        edge.fraction_within()
    );
}

/// Largest movement (in finest voxels) of the zero crossings along x between finest leaf
/// neighbours, compared with the crossings of the input φ.
fn zero_set_motion(
    tree: &TileTree,
    input: impl Fn(DVec3) -> f64,
    keep: impl Fn(DVec3) -> bool,
) -> (usize, f64) {
    let topo = tree.topology();
    let l = topo.num_levels() - 1;
    let (mut n, mut max) = (0usize, 0.0f64);
    for id in topo.level_tiles(l) {
        let halo = tree.halo::<f32>("phi", id, Interp::Linear).unwrap();
        let o = topo.tile_origin_voxel(id).unwrap();
        for v in 0..125 {
            let q = voxel_local(v);
            let c0 = tree.spec().voxel_centre(l, o + q);
            let c1 = tree.spec().voxel_centre(l, o + q + I64Vec3::X);
            let (p0, p1) = (input(c0) as f32 as f64, input(c1) as f32 as f64);
            if (p0 < 0.0) == (p1 < 0.0) || !keep(c0) {
                continue;
            }
            let (x, y, z) = (q.x as i32, q.y as i32, q.z as i32);
            let (n0, n1) = (halo.get(x, y, z) as f64, halo.get(x + 1, y, z) as f64);
            assert!((n0 < 0.0) != (n1 < 0.0), "sign flipped at {c0}");
            let t_old = p0 / (p0 - p1);
            let t_new = n0 / (n0 - n1);
            n += 1;
            max = max.max((t_new - t_old).abs());
        }
    }
    (n, max)
}

fn print_levels(what: &str, errs: &[LevelError]) {
    for e in errs {
        println!(
            "{what}: level {} leaves {} max error {:.3} h, mean {:.4} h",
            e.level, e.leaves, e.max_err, e.mean_err
        );
    }
}

#[test]
fn redistance_distorted_sphere() {
    let mut tree = band_tree(sphere);
    tree.fill(|p| distort(p, sphere(p)) as f32, "phi").unwrap();
    let rep = redistance(&mut tree, "phi", &RedistanceOptions::default()).unwrap();
    println!("{rep:?}");
    assert!(
        rep.iter().all(|r| r.last_change <= 1e-4),
        "not converged: {rep:?}"
    );
    let errs = errors_per_level(&tree, sphere, 1e9, |_| true);
    print_levels("sphere", &errs);
    // The finest band is accurate to a fraction of its voxel; coarser leaves lie far from the
    // interface, where first-order sweeping and the coarse interface cost up to about a voxel.
    assert!(errs[2].leaves > 100_000);
    assert!(
        errs[2].max_err < 0.5,
        "finest max error {}",
        errs[2].max_err
    );
    assert!(errs[2].mean_err < 0.1);
    for e in &errs[..2] {
        assert!(e.max_err < 1.0, "level {} max error {}", e.level, e.max_err);
    }
    // The fine-to-coarse correction: without it the coarse means are 0.24 and 0.11 voxel.
    assert!(errs[0].mean_err < 0.1, "level 0 mean {}", errs[0].mean_err);
    assert!(errs[1].mean_err < 0.09, "level 1 mean {}", errs[1].mean_err);
    let (band, edge) = gradient_check(&tree, sphere, 1.5, 4.0, |_| true);
    print_gradient("sphere", &band, &edge);
    assert!(band.count > 50_000);
    // Every band voxel, not a percentile.
    assert!(band.max <= 0.05, "|∇φ| off by {} in the band", band.max);
    assert!(band.rms() < 0.02, "rms {}", band.rms());
    // Across the band's edge a central difference reads a coarser leaf through the halo's
    // prolongation: 7.9 % with no correction, 6.4 % with the linear expansion alone, 4.4 % with
    // the leaves next to the band fitted to the band's continuation. Every voxel, band edge
    // included, within 5 %.
    assert!(edge.count > 1000);
    assert!(edge.max <= 0.05, "|∇φ| across the edge off by {}", edge.max);
    assert!(edge.rms() < 0.035, "rms across the edge {}", edge.rms());
    let (n, moved) = zero_set_motion(&tree, |p| distort(p, sphere(p)), |_| true);
    println!("sphere zero set: {n} crossings, max motion {moved:.4} voxel");
    assert!(n > 1000);
    assert!(moved < 0.1, "zero set moved {moved} voxels");
}

#[test]
fn redistance_distorted_box() {
    let mut tree = band_tree(box_sdf);
    tree.fill(|p| distort(p, box_sdf(p)) as f32, "phi").unwrap();
    let rep = redistance(&mut tree, "phi", &RedistanceOptions::default()).unwrap();
    println!("{rep:?}");
    // Away from kinks: outside, the distance to a convex box is C¹ except that its second
    // derivative jumps around the edges; inside, skip the medial planes.
    let b = DVec3::new(0.55, 0.4, 0.45);
    let h = 0.01;
    let away = |p: DVec3| {
        let q = b - p.abs();
        if q.min_element() < 0.0 {
            // Outside: the face regions, clear of the edges (whose kinked φ gives a poorer
            // interface estimate that the sweeps carry along the edge wedges).
            let o = p.abs() - b;
            let pos = [o.x, o.y, o.z].iter().filter(|&&c| c > 0.0).count();
            return pos == 1 && o.min_element() < -4.0 * h && {
                let mut s = [o.x, o.y, o.z];
                s.sort_by(f64::total_cmp);
                s[1] < -4.0 * h
            };
        }
        let mut s = [q.x, q.y, q.z];
        s.sort_by(f64::total_cmp);
        s[1] - s[0] > 4.0 * h
    };
    print_levels(
        "box (all)",
        &errors_per_level(&tree, box_sdf, 1e9, |_| true),
    );
    let errs = errors_per_level(&tree, box_sdf, 1e9, away);
    print_levels("box (away from kinks)", &errs);
    assert!(
        errs[2].max_err < 0.5,
        "finest max error {}",
        errs[2].max_err
    );
    assert!(errs[2].mean_err < 0.1);
    for e in &errs[..2] {
        assert!(e.max_err < 1.0, "level {} max error {}", e.level, e.max_err);
    }
    // Level 0 is corrected from the finer levels (0.46 voxel without the correction).
    assert!(errs[0].max_err < 0.05, "level 0 max {}", errs[0].max_err);
    let (band, edge) = gradient_check(&tree, box_sdf, 1.5, 4.0, away);
    print_gradient("box", &band, &edge);
    assert!(band.count > 30_000);
    assert!(band.max <= 0.05, "|∇φ| off by {} in the band", band.max);
    assert!(band.rms() < 0.02, "rms {}", band.rms());
    assert!(edge.max < 0.07, "|∇φ| across the edge off by {}", edge.max);
    let (n, moved) = zero_set_motion(
        &tree,
        |p| distort(p, box_sdf(p)),
        |p| {
            // Clear of the edges, where φ has a kink.
            let mut o = (p.abs() - b).to_array();
            o.sort_by(f64::total_cmp);
            o[1] < -2.0 * h
        },
    );
    println!("box zero set: {n} crossings, max motion {moved:.4} voxel");
    assert!(n > 1000);
    assert!(moved < 0.1, "zero set moved {moved} voxels");
}

#[test]
fn redistance_independent_of_thread_count() {
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let spec = TreeSpec::new(DVec3::ZERO, 0.25, 2).unwrap();
            let roots = [
                I64Vec3::new(-1, -1, -1),
                I64Vec3::new(0, -1, -1),
                I64Vec3::ZERO,
            ];
            let mut tree =
                TileTree::build(spec, &roots, |v| sphere(v.centre).abs() < 2.0 * v.size).unwrap();
            tree.add_channel(ChannelSpec::new(
                "phi",
                1e3f32,
                Restriction::Mean,
                Interp::Linear,
            ))
            .unwrap();
            tree.fill(|p| distort(p, sphere(p)) as f32, "phi").unwrap();
            redistance(&mut tree, "phi", &RedistanceOptions::default()).unwrap();
            let topo = tree.topology();
            let phi = tree.channel::<f32>("phi").unwrap();
            (0..topo.num_levels())
                .flat_map(|l| phi.level(l).iter().flatten().map(|x| x.to_bits()))
                .collect::<Vec<u32>>()
        })
    };
    let one = run(1);
    assert_eq!(one, run(2));
    assert_eq!(one, run(3));
}

/// A narrow band (`RedistanceOptions::band`) leaves the distances within it as sweeping every
/// tile gives them, bit for bit, and the sign everywhere, while the tiles far out are not swept.
#[test]
fn redistance_band_is_exact_near_the_interface() {
    let run = |band: Option<usize>| {
        // Uniform: level 1 (h = 0.05) everywhere, 10 tiles across.
        let mut tree = band_tree_uniform();
        tree.fill(|p| distort(p, sphere(p)) as f32, "phi").unwrap();
        let opts = RedistanceOptions {
            max_passes: 3,
            tolerance: 1e-9,
            band,
            ..RedistanceOptions::default()
        };
        redistance(&mut tree, "phi", &opts).unwrap();
        tree
    };
    let (full, banded) = (run(None), run(Some(2)));
    let topo = full.topology();
    let (a, b) = (
        full.channel::<f32>("phi").unwrap(),
        banded.channel::<f32>("phi").unwrap(),
    );
    // The tiles within two tiles of one holding an interface voxel (a face neighbour of the
    // other sign; the distortion keeps the sphere's sign).
    let spec = *full.spec();
    let inside = |v: I64Vec3| sphere(spec.voxel_centre(1, v)) < 0.0;
    let tiles: Vec<(TileId, I64Vec3)> = topo
        .level_tiles(1)
        .map(|id| (id, topo.tile_origin_voxel(id).unwrap()))
        .collect();
    let interface: Vec<I64Vec3> = tiles
        .iter()
        .filter(|(_, o)| {
            (0..125).any(|v| {
                let q = *o + voxel_local(v);
                [I64Vec3::X, I64Vec3::Y, I64Vec3::Z]
                    .iter()
                    .any(|&e| inside(q) != inside(q + e) || inside(q) != inside(q - e))
            })
        })
        .map(|(_, o)| *o / 5)
        .collect();
    let (mut near, mut far_differ) = (0, 0);
    for (id, o) in &tiles {
        let t = *o / 5;
        let band = interface.iter().any(|&c| (c - t).abs().max_element() <= 2);
        let (x, y) = (a.block(*id).unwrap(), b.block(*id).unwrap());
        for v in 0..125 {
            assert_eq!(x[v] < 0.0, y[v] < 0.0, "sign at {id:?} voxel {v}");
            if band {
                assert_eq!(
                    x[v].to_bits(),
                    y[v].to_bits(),
                    "{id:?} voxel {v}: {} {}",
                    x[v],
                    y[v]
                );
                near += 1;
            } else if x[v] != y[v] {
                far_differ += 1;
            }
        }
    }
    assert!(near > 10_000, "{near} voxels near the interface");
    assert!(far_differ > 0, "the band swept every tile");
}

fn band_tree_uniform() -> TileTree {
    tree_on_eight_roots(2, |_| true)
}

#[test]
fn redistance_bad_input() {
    let spec = TreeSpec::new(DVec3::ZERO, 1.0, 2).unwrap();
    let mut tree = TileTree::new(spec, &[I64Vec3::ZERO]).unwrap();
    assert!(redistance(&mut tree, "phi", &RedistanceOptions::default()).is_err());
    tree.add_channel(ChannelSpec::new(
        "v",
        DVec3::ZERO.as_vec3(),
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    let e = redistance(&mut tree, "v", &RedistanceOptions::default()).unwrap_err();
    assert!(e.to_string().contains('v'), "{e}");
    tree.add_channel(ChannelSpec::new(
        "phi",
        1.0f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    let bad = RedistanceOptions {
        tolerance: -1.0,
        ..Default::default()
    };
    assert!(redistance(&mut tree, "phi", &bad).is_err());
    // Failed calls leave no temporary channels behind.
    assert_eq!(tree.channel_names(), vec!["v", "phi"]);
    let _ = TileId::new(0, 0);
}

/// A field known inside a sphere, extended outwards, is constant along the normals: outside it
/// equals the inside field at the foot point on the sphere.
#[test]
fn extend_scalar_and_vector_along_normals() {
    use floe::levelset::{extend, ExtendOptions};
    use floe::math::Vec3;
    let mut tree = band_tree(sphere);
    tree.fill(|p| sphere(p) as f32, "phi").unwrap();
    // Fields that vary along the sphere but not along its normals (functions of p/|p|), so
    // that a correct extension is exactly the inside field continued; a field varying along the
    // normals would carry the value of the last inside voxel, half a voxel from the surface.
    let f = |p: DVec3| {
        let p = p * (R / p.length());
        (2.0 * p.x + p.y * p.z + (3.0 * p.z).sin()) as f32
    };
    let g = |p: DVec3| {
        let p = p * (R / p.length());
        Vec3::new(p.y as f32, -(p.x as f32), (p.x * p.z) as f32)
    };
    tree.add_channel(ChannelSpec::new(
        "q",
        0.0f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    tree.add_channel(ChannelSpec::new(
        "u",
        Vec3::ZERO,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    tree.fill(|p| if sphere(p) < 0.0 { f(p) } else { 0.0 }, "q")
        .unwrap();
    tree.fill(|p| if sphere(p) < 0.0 { g(p) } else { Vec3::ZERO }, "u")
        .unwrap();
    let opts = ExtendOptions::default();
    let passes = extend::<f32>(&mut tree, "phi", "q", &opts).unwrap();
    println!("extend passes per level: {passes:?}");
    extend::<Vec3>(&mut tree, "phi", "u", &opts).unwrap();
    let topo = tree.topology();
    let l = topo.num_levels() - 1;
    let h = topo.voxel_size(l);
    let (q, u) = (
        tree.channel::<f32>("q").unwrap(),
        tree.channel::<Vec3>("u").unwrap(),
    );
    let (mut n, mut max_q, mut max_u) = (0, 0.0f64, 0.0f64);
    for id in topo.level_tiles(l) {
        let o = topo.tile_origin_voxel(id).unwrap();
        let (bq, bu) = (q.block(id).unwrap(), u.block(id).unwrap());
        for v in 0..125 {
            let c = tree.spec().voxel_centre(l, o + voxel_local(v));
            let d = sphere(c);
            if d <= 0.0 || d > 4.0 * h {
                continue;
            }
            let foot = c * (R / c.length());
            n += 1;
            max_q = max_q.max((bq[v] - f(foot)).abs() as f64 / h);
            max_u = max_u.max((bu[v] - g(foot)).length() as f64 / h);
        }
    }
    println!("extension: {n} voxels, max error {max_q:.3} h (scalar), {max_u:.3} h (vector)");
    assert!(n > 50_000);
    // |∇f| ≈ 4 along the sphere: first-order upwinding smears by a fraction of that.
    assert!(max_q < 0.5, "scalar extension error {max_q} h");
    assert!(max_u < 0.3, "vector extension error {max_u} h");
    // Outside the band (coarser leaves) the values come from the coarse extension: bounded.
    let mut acc = tree.accessor::<f32>("q").unwrap();
    let p = DVec3::new(1.0, 0.1, -0.2);
    let foot = p * (R / p.length());
    let e = (acc.sample(p, Interp::Linear) - f(foot)).abs();
    assert!(e < 0.25, "coarse extension error {e}");
    // The other side: with φ negated and the outside known, the result is the same field.
    let mut flipped = band_tree(sphere);
    flipped.fill(|p| -sphere(p) as f32, "phi").unwrap();
    flipped
        .add_channel(ChannelSpec::new(
            "q",
            0.0f32,
            Restriction::Mean,
            Interp::Linear,
        ))
        .unwrap();
    flipped
        .fill(|p| if sphere(p) < 0.0 { f(p) } else { 0.0 }, "q")
        .unwrap();
    let out = ExtendOptions {
        known: floe::levelset::Side::Outside,
        ..opts
    };
    extend::<f32>(&mut flipped, "phi", "q", &out).unwrap();
    assert_eq!(
        flipped.channel::<f32>("q").unwrap().level(l),
        tree.channel::<f32>("q").unwrap().level(l)
    );
    // Bad input: extending the level set itself, or a missing channel.
    assert!(extend::<f32>(&mut tree, "phi", "phi", &opts).is_err());
    assert!(extend::<f32>(&mut tree, "phi", "nope", &opts).is_err());
    assert_eq!(tree.channel_names(), vec!["phi", "q", "u"]);
}

fn two_spheres(p: DVec3) -> f64 {
    sphere(p - DVec3::new(0.25, 0.0, 0.0)).min(sphere(p + DVec3::new(0.3, 0.1, 0.0)))
}

#[test]
fn csg_on_adaptive_level_sets() {
    use floe::levelset::{csg, CsgOp};
    let s1 = |p: DVec3| (p - DVec3::new(0.25, 0.0, 0.0)).length() - R;
    let s2 = |p: DVec3| (p + DVec3::new(0.3, 0.1, 0.0)).length() - R;
    for (op, exact) in [
        (
            CsgOp::Union,
            (|a: f32, b: f32| a.min(b)) as fn(f32, f32) -> f32,
        ),
        (CsgOp::Intersection, |a, b| a.max(b)),
        (CsgOp::Difference, |a, b| a.max(-b)),
    ] {
        let mut tree = band_tree(two_spheres);
        tree.add_channel(ChannelSpec::new(
            "b",
            1e3f32,
            Restriction::Mean,
            Interp::Linear,
        ))
        .unwrap();
        tree.fill(|p| s1(p) as f32, "phi").unwrap();
        tree.fill(|p| s2(p) as f32, "b").unwrap();
        csg(&mut tree, "phi", "b", op).unwrap();
        let topo = tree.topology();
        let phi = tree.channel::<f32>("phi").unwrap();
        let (mut leaves, mut lod) = (0, 0);
        for l in 0..topo.num_levels() {
            for id in topo.level_tiles(l) {
                let mask = topo.child_mask(id).unwrap();
                let o = topo.tile_origin_voxel(id).unwrap();
                let blk = phi.block(id).unwrap();
                for v in 0..125u8 {
                    let c = tree.spec().voxel_centre(l, o + voxel_local(v as usize));
                    if mask >> v & 1 == 0 {
                        let want = exact(s1(c) as f32, s2(c) as f32);
                        assert_eq!(blk[v as usize], want, "{op:?} leaf at {c}");
                        leaves += 1;
                    } else {
                        // Level of detail: the Mean restriction of the combined children.
                        let kid = topo.child(id, v).unwrap().unwrap();
                        let kb = phi.block(kid).unwrap();
                        let mean = kb.iter().map(|&x| x as f64).sum::<f64>() / 125.0;
                        assert!(
                            (blk[v as usize] as f64 - mean).abs() < 1e-5,
                            "{op:?} LOD at level {l}"
                        );
                        lod += 1;
                    }
                }
            }
        }
        assert!(leaves > 100_000 && lod > 1000);
    }
    // The union is the analytic min of the two spheres everywhere it is sampled.
    let mut tree = band_tree(two_spheres);
    tree.add_channel(ChannelSpec::new(
        "b",
        1e3f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    tree.fill(|p| s1(p) as f32, "phi").unwrap();
    tree.fill(|p| s2(p) as f32, "b").unwrap();
    csg(&mut tree, "phi", "b", CsgOp::Union).unwrap();
    let mut acc = tree.accessor::<f32>("phi").unwrap();
    for i in 0..200 {
        let t = i as f64 * 0.37;
        let p = DVec3::new(t.sin() * 0.9, (1.3 * t).cos() * 0.7, (0.7 * t).sin() * 0.6);
        let e = (acc.sample(p, Interp::Linear) as f64 - two_spheres(p)).abs();
        // Linear interpolation of a kinked/curved field: below a finest voxel in the band.
        let h = if two_spheres(p).abs() < 0.04 {
            0.01
        } else {
            0.25
        };
        assert!(e < h, "union at {p}: error {e}");
    }
    assert!(csg(&mut tree, "phi", "phi", CsgOp::Union).is_err());
}

#[test]
fn offset_changes_radius_by_distance() {
    use floe::levelset::offset;
    let mut tree = band_tree(sphere);
    tree.fill(|p| sphere(p) as f32, "phi").unwrap();
    let d = 0.023f32;
    offset(&mut tree, "phi", d, None).unwrap();
    let mut acc = tree.accessor::<f32>("phi").unwrap();
    for i in 0..100 {
        let t = i as f64 * 0.61;
        let n = DVec3::new(
            t.sin() * (2.0 * t).cos(),
            t.cos(),
            (2.0 * t).sin() * t.sin(),
        )
        .normalize();
        // The zero crossing along the ray: radius from linear inverse of the two samples.
        let r0 = R + d as f64;
        let phi = acc.sample(n * r0, Interp::Linear) as f64;
        assert!(phi.abs() < 0.01, "offset surface off by {phi} at {n}");
    }
    // Masked erosion: only where the mask is 1 (x > 0).
    tree.add_channel(ChannelSpec::new(
        "m",
        0.0f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    tree.fill(|p| if p.x > 0.0 { 1.0 } else { 0.0 }, "m")
        .unwrap();
    offset(&mut tree, "phi", -d, Some("m")).unwrap();
    let mut acc = tree.accessor::<f32>("phi").unwrap();
    let a = acc.sample(DVec3::new(R, 0.0, 0.0), Interp::Linear);
    let b = acc.sample(DVec3::new(-(R + d as f64), 0.0, 0.0), Interp::Linear);
    assert!(a.abs() < 1e-3 && b.abs() < 1e-3, "{a} {b}");
    assert!(offset(&mut tree, "phi", f32::NAN, None).is_err());
}

fn noise(p: DVec3) -> f64 {
    let s = (p.x * 129.898 + p.y * 782.33 + p.z * 377.19).sin() * 43758.5453;
    s - s.floor() - 0.5
}

/// RMS of (∇²φ − 2/R) at finest voxels within one voxel of the sphere, in units of 1/R.
fn curvature_error(tree: &TileTree) -> f64 {
    let topo = tree.topology();
    let l = topo.num_levels() - 1;
    let h = topo.voxel_size(l);
    let (mut n, mut sq) = (0usize, 0.0f64);
    for id in topo.level_tiles(l) {
        let halo = tree.halo::<f32>("phi", id, Interp::Linear).unwrap();
        let o = topo.tile_origin_voxel(id).unwrap();
        for v in 0..125 {
            let q = voxel_local(v);
            let c = tree.spec().voxel_centre(l, o + q);
            if sphere(c).abs() > h {
                continue;
            }
            let (x, y, z) = (q.x as i32, q.y as i32, q.z as i32);
            let lap = (halo.get(x + 1, y, z)
                + halo.get(x - 1, y, z)
                + halo.get(x, y + 1, z)
                + halo.get(x, y - 1, z)
                + halo.get(x, y, z + 1)
                + halo.get(x, y, z - 1)
                - 6.0 * halo.get(x, y, z)) as f64
                / (h * h);
            let e = (lap - 2.0 / c.length()) * R;
            n += 1;
            sq += e * e;
        }
    }
    (sq / n as f64).sqrt()
}

#[test]
fn smoothing_reduces_curvature_noise_and_respects_mask() {
    use floe::levelset::smooth;
    let mut tree = band_tree(sphere);
    let h = 0.01;
    tree.fill(|p| (sphere(p) + 0.2 * h * noise(p)) as f32, "phi")
        .unwrap();
    let before = curvature_error(&tree);
    let untouched = tree.clone();
    smooth(&mut tree, "phi", 4, None).unwrap();
    let after = curvature_error(&tree);
    println!("curvature RMS error: before {before:.2}/R, after {after:.2}/R");
    assert!(after < 0.3 * before, "before {before}, after {after}");
    // Mean-curvature flow shrinks the sphere by about κ·t = (2/R)·4·h²/12: far below a voxel.
    let mut acc = tree.accessor::<f32>("phi").unwrap();
    let s = acc.sample(DVec3::new(0.0, R, 0.0), Interp::Linear) as f64;
    assert!(s.abs() < 0.2 * h, "smoothing moved the surface by {s}");
    // A zero mask leaves the field untouched.
    let mut masked = untouched.clone();
    masked
        .add_channel(ChannelSpec::new(
            "m",
            0.0f32,
            Restriction::Mean,
            Interp::Linear,
        ))
        .unwrap();
    smooth(&mut masked, "phi", 2, Some("m")).unwrap();
    let topo = masked.topology();
    let l = topo.num_levels() - 1;
    assert_eq!(
        masked.channel::<f32>("phi").unwrap().level(l),
        untouched.channel::<f32>("phi").unwrap().level(l)
    );
}

#[test]
fn sphere_volume_and_area() {
    use floe::levelset::measure;
    let mut tree = band_tree(sphere);
    tree.fill(|p| distort(p, sphere(p)) as f32, "phi").unwrap();
    redistance(&mut tree, "phi", &RedistanceOptions::default()).unwrap();
    let m = measure(&tree, "phi").unwrap();
    let (v, a) = (
        4.0 / 3.0 * std::f64::consts::PI * R.powi(3),
        4.0 * std::f64::consts::PI * R * R,
    );
    let (ev, ea) = ((m.volume - v) / v, (m.area - a) / a);
    println!(
        "sphere R {R}: volume {:.6} ({ev:+.2e}), area {:.6} ({ea:+.2e})",
        m.volume, m.area
    );
    assert!(ev.abs() < 0.01 && ea.abs() < 0.01, "volume {ev}, area {ea}");
    assert!(measure(&tree, "nope").is_err());
}

#[test]
fn particles_of_a_dense_sphere_give_its_radius() {
    use floe::levelset::{particles_to_levelset, CoarseSpheres, ParticleOptions};
    use floe::math::Vec3;
    let rs = 0.3;
    let h = 0.01;
    let sphere_s = |p: DVec3| p.length() - rs;
    let spec = TreeSpec::new(DVec3::ZERO, 0.25, 3).unwrap();
    let roots: Vec<I64Vec3> = (0..8)
        .map(|i| I64Vec3::new(i & 1, i >> 1 & 1, i >> 2 & 1) - I64Vec3::ONE)
        .collect();
    let mut tree =
        TileTree::build(spec, &roots, |v| sphere_s(v.centre).abs() < 1.5 * v.size).unwrap();
    tree.add_channel(ChannelSpec::new(
        "phi",
        1e3f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    // Jittered lattice of spacing h filling the ball, plus one isolated particle.
    let mut pts = Vec::new();
    let n = (rs / h).ceil() as i64;
    for z in -n..n {
        for y in -n..n {
            for x in -n..n {
                let j = DVec3::new(
                    noise(DVec3::new(x as f64, y as f64, z as f64)),
                    noise(DVec3::new(y as f64, z as f64, x as f64 + 0.5)),
                    noise(DVec3::new(z as f64, x as f64, y as f64 + 0.25)),
                ) * 0.5;
                let p = (DVec3::new(x as f64, y as f64, z as f64) + DVec3::splat(0.5) + j) * h;
                if p.length() < rs {
                    pts.push(p.as_vec3());
                }
            }
        }
    }
    let lonely = Vec3::new(0.9, 0.9, 0.9);
    pts.push(lonely);
    // Both ways of summing up a coarse voxel give the same sphere (the sphere's band is at the
    // finest level); they differ for the isolated particle, alone in a level-0 voxel 25 radii
    // wide: covering keeps it (negative at its centre), holding volume leaves that voxel air.
    for coarse in [CoarseSpheres::Cover, CoarseSpheres::Volume] {
        let mut opts = ParticleOptions::with_radius(h as f32);
        opts.coarse = coarse;
        particles_to_levelset(&mut tree, "phi", &pts, None, &opts).unwrap();
        let mut acc = tree.accessor::<f32>("phi").unwrap();
        let (mut max, mut mean) = (0.0f64, 0.0f64);
        for i in 0..300 {
            let t = i as f64 * 0.61;
            let d = DVec3::new(
                t.sin() * (2.0 * t).cos(),
                t.cos(),
                (2.0 * t).sin() * t.sin(),
            )
            .normalize();
            let s = acc.sample(d * rs, Interp::Linear) as f64;
            max = max.max(s.abs());
            mean += s / 300.0;
        }
        println!(
            "particles ({coarse:?}): {} particles, on the sphere max |φ| {:.3} h, mean φ {:+.3} h",
            pts.len(),
            max / h,
            mean / h
        );
        assert!(max < h, "{coarse:?}: radius off by {max}");
        // Without the erosion the union bulges by about half a spacing (mean φ ≈ −0.5 h).
        assert!(mean.abs() < 0.3 * h, "{coarse:?}: mean offset {mean}");
        let lone = acc.sample(lonely.as_dvec3(), Interp::Linear);
        match coarse {
            CoarseSpheres::Cover => assert!(lone < 0.0, "covered lone particle: φ {lone}"),
            CoarseSpheres::Volume => assert!(lone > 0.0, "volume lone particle: φ {lone}"),
        }
    }
    // Bad input: non-finite position, wrong radii count.
    let bad = [Vec3::new(f32::NAN, 0.0, 0.0)];
    assert!(particles_to_levelset(
        &mut tree,
        "phi",
        &bad,
        None,
        &ParticleOptions::with_radius(0.01)
    )
    .is_err());
    assert!(particles_to_levelset(
        &mut tree,
        "phi",
        &pts,
        Some(&[0.1]),
        &ParticleOptions::with_radius(0.01)
    )
    .is_err());
}

/// Jittered particles, two per axis per voxel of size `h`, filling the slab box
/// `[0.2, 0.8]² × [0.2, 0.7]` less a ball of radius `hole` at its centre, and a sheet one voxel
/// thick above it (z in `[0.75, 0.775]`, x and y in `[0.3, 0.7]`).
fn blob_with_hole_and_sheet(h: f64, hole: f64) -> Vec<floe::math::Vec3> {
    let s = 0.5 * h;
    let n = (1.0 / s) as i64;
    let centre = DVec3::new(0.5, 0.5, 0.45);
    let mut pts = Vec::new();
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                let i = DVec3::new(x as f64, y as f64, z as f64);
                let j = DVec3::new(
                    noise(i),
                    noise(DVec3::new(i.y, i.z, i.x + 0.5)),
                    noise(DVec3::new(i.z, i.x, i.y + 0.25)),
                );
                let p = (i + DVec3::splat(0.5) + 0.9 * j) * s;
                let in_box = p.x > 0.2 && p.x < 0.8 && p.y > 0.2 && p.y < 0.8 && p.z > 0.2;
                let blob = in_box && p.z < 0.7 && (p - centre).length() > hole;
                let sheet = p.x > 0.3 && p.x < 0.7 && p.y > 0.3 && p.y < 0.7;
                if blob || sheet && p.z > 0.75 && p.z < 0.775 {
                    pts.push(p.as_vec3());
                }
            }
        }
    }
    pts
}

/// The averaged spheres' interior shortcut changes no value the redistancing keeps: on a
/// one-level tree the redistanced level set is bit for bit the full evaluation's, with a
/// cavity (large and small: the classification must not skip around it) and a thin sheet;
/// on a two-level tree (the coarse level restricted from the finest, which the skipped
/// voxels shift) every sign is the same and the finest values agree closely.
#[test]
fn averaged_spheres_skip_the_interior_exactly() {
    use floe::levelset::{particles_to_levelset, ParticleOptions};
    let h = 1.0 / 40.0;
    for (levels, hole) in [(1u8, 0.1), (1, 0.04), (2, 0.1)] {
        let spec = TreeSpec::new(DVec3::ZERO, h * 5f64.powi(levels as i32 - 1), levels).unwrap();
        let n = (8 + 5i64.pow(levels as u32 - 1) - 1) / 5i64.pow(levels as u32 - 1);
        let roots: Vec<I64Vec3> = (0..n * n * n)
            .map(|i| I64Vec3::new(i % n, i / n % n, i / (n * n)))
            .collect();
        let pts = blob_with_hole_and_sheet(h, hole);
        let phi = |skip: bool| {
            let mut tree = TileTree::build(spec, &roots, |_| true).unwrap();
            tree.add_channel(ChannelSpec::new(
                "phi",
                1e3f32,
                Restriction::Mean,
                Interp::Linear,
            ))
            .unwrap();
            let mut opts = ParticleOptions::with_radius(0.5 * h as f32);
            opts.kernel = 2.0 * h as f32;
            opts.skip_interior = skip;
            particles_to_levelset(&mut tree, "phi", &pts, None, &opts).unwrap();
            let ch = tree.channel::<f32>("phi").unwrap();
            (0..levels)
                .map(|l| ch.level(l).to_vec())
                .collect::<Vec<_>>()
        };
        let (full, skipped) = (phi(false), phi(true));
        let finest = levels as usize - 1;
        let (mut worst, mut inside) = (0.0f32, 0usize);
        for l in 0..levels as usize {
            for (a, b) in full[l].iter().zip(&skipped[l]) {
                for (x, y) in a.iter().zip(b) {
                    assert_eq!(*x < 0.0, *y < 0.0, "level {l}: sign of {x} became {y}");
                    if l == finest {
                        worst = worst.max((x - y).abs());
                        inside += (*x < -3.0 * h as f32) as usize;
                    }
                }
            }
        }
        println!(
            "{levels} levels, hole {hole}: {} particles, {inside} finest voxels 3 h inside, \
             worst finest difference {:.2e} h",
            pts.len(),
            worst / h as f32
        );
        assert!(inside > 1000, "{inside}");
        if levels == 1 {
            assert_eq!(full, skipped, "hole {hole}");
        } else {
            assert!(worst < 0.01 * h as f32, "{worst}");
        }
    }
}
