//! Tile tree: LOD round trips, exact linear sampling, continuity across jumps, halos,
//! parallel determinism, refine/coarsen round trips and grading, bad input.

use floe::math::{Aabb, DVec3, I64Vec3, Interp, Vec3};
use floe::tree::{
    Action, ChannelSpec, Face, FaceNeighbor, Restriction, TileId, TileTree, TreeError, TreeSpec,
    ValueKind,
};

fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn hash_coord(seed: u64, level: u8, c: I64Vec3) -> u64 {
    mix(seed ^ mix(level as u64 ^ mix(c.x as u64 ^ mix(c.y as u64 ^ mix(c.z as u64)))))
}

fn unit(seed: u64, level: u8, c: I64Vec3) -> f64 {
    (hash_coord(seed, level, c) >> 11) as f64 / (1u64 << 53) as f64
}

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 = mix(self.0);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn point(&mut self, lo: f64, hi: f64) -> DVec3 {
        DVec3::new(
            lo + (hi - lo) * self.next(),
            lo + (hi - lo) * self.next(),
            lo + (hi - lo) * self.next(),
        )
    }
}

/// Level-0 tiles −2..2 per axis: the domain is [−10, 10)³ with h0 = 1.
fn roots() -> Vec<I64Vec3> {
    let mut r = Vec::new();
    for z in -2..2 {
        for y in -2..2 {
            for x in -2..2 {
                r.push(I64Vec3::new(x, y, z));
            }
        }
    }
    r
}

fn spec() -> TreeSpec {
    TreeSpec::new(DVec3::ZERO, 1.0, 7).unwrap()
}

/// Random jumps: refine about `percent`% of the voxels within |x|∞ < 6, down to `max_level`.
fn random_tree(seed: u64, percent: u64, max_level: u8) -> TileTree {
    TileTree::build(spec(), &roots(), |v| {
        v.level < max_level
            && v.centre.abs().max_element() < 6.0
            && hash_coord(seed, v.level, v.coord) % 100 < percent
    })
    .unwrap()
}

/// A band around a sphere, refined to level 2.
fn sphere_tree() -> TileTree {
    let c = DVec3::new(0.3, 0.2, 0.1);
    TileTree::build(spec(), &roots(), |v| {
        v.level < 2 && ((v.centre - c).length() - 2.5).abs() < 1.0 * v.size
    })
    .unwrap()
}

fn linear(p: DVec3) -> f32 {
    (0.5 + 0.3 * p.x - 0.2 * p.y + 0.1 * p.z) as f32
}

fn add_f32(tree: &mut TileTree, name: &str, prolong: Interp) {
    tree.add_channel(ChannelSpec::new(name, 0.0f32, Restriction::Mean, prolong))
        .unwrap();
}

fn levels_with_tiles(tree: &TileTree) -> u8 {
    (0..tree.topology().num_levels())
        .take_while(|&l| tree.topology().tiles_at(l) > 0)
        .count() as u8
}

#[test]
fn prolongation_then_restriction_returns_constant_and_linear_fields() {
    for kind in [Interp::Injection, Interp::Linear, Interp::Quadratic] {
        let mut tree = random_tree(1, 4, 3);
        assert!(levels_with_tiles(&tree) >= 3);
        add_f32(&mut tree, "c", kind);
        add_f32(&mut tree, "lin", kind);
        tree.fill(|_| 2.5f32, "c").unwrap();
        tree.fill(linear, "lin").unwrap();
        let reference = tree.channel::<f32>("lin").unwrap().clone();
        let constant = tree.channel::<f32>("c").unwrap().clone();
        // Garbage below level 0, then prolong, then garbage at non-leaf voxels, then restrict.
        for name in ["c", "lin"] {
            for l in 1..levels_with_tiles(&tree) {
                tree.par_level_mut::<f32>(name, l, |_, b| b.fill(-99.0))
                    .unwrap();
            }
            tree.prolong::<f32>(name).unwrap();
        }
        let spec = *tree.spec();
        let topo = tree.topology().clone();
        for name in ["c", "lin"] {
            let ch = tree.channel::<f32>(name).unwrap();
            let want = if name == "c" { &constant } else { &reference };
            for l in 0..levels_with_tiles(&tree) {
                for (i, (a, b)) in ch.level(l).iter().zip(want.level(l)).enumerate() {
                    // Injection only reproduces constants.
                    if name == "lin" && kind == Interp::Injection && l > 0 {
                        continue;
                    }
                    for v in 0..125 {
                        assert!(
                            (a[v] - b[v]).abs() < 2e-5,
                            "{kind:?} {name} prolong level {l} tile {i} voxel {v}: {} vs {}",
                            a[v],
                            b[v]
                        );
                    }
                }
            }
            let _ = spec;
        }
        for name in ["c", "lin"] {
            tree.bottom_up::<f32>(name, |_, kids, b| {
                let m = kids.mask();
                for v in 0..125u8 {
                    if m >> v & 1 == 1 {
                        b[v as usize] = 1e6;
                    }
                }
            })
            .unwrap();
            tree.restrict::<f32>(name).unwrap();
        }
        for (name, want) in [("c", &constant), ("lin", &reference)] {
            if name == "lin" && kind == Interp::Injection {
                continue;
            }
            let ch = tree.channel::<f32>(name).unwrap();
            for l in 0..levels_with_tiles(&tree) {
                for (i, (a, b)) in ch.level(l).iter().zip(want.level(l)).enumerate() {
                    let m = topo.child_mask(TileId::new(l, i as u32)).unwrap();
                    for v in 0..125 {
                        assert!(
                            (a[v] - b[v]).abs() < 2e-5,
                            "{kind:?} {name} restrict level {l} tile {i} voxel {v} refined {}",
                            m >> v & 1
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn restriction_of_a_linear_field_is_exact_at_nested_centres() {
    let mut tree = sphere_tree();
    add_f32(&mut tree, "lin", Interp::Linear);
    tree.fill(linear, "lin").unwrap();
    let want = tree.channel::<f32>("lin").unwrap().clone();
    // Only leaves hold data; every non-leaf value is rebuilt by restriction.
    tree.bottom_up::<f32>("lin", |_, kids, b| {
        for v in 0..125u8 {
            if kids.get(v).is_some() {
                b[v as usize] = f32::NAN;
            }
        }
    })
    .unwrap();
    tree.restrict::<f32>("lin").unwrap();
    let got = tree.channel::<f32>("lin").unwrap();
    for l in 0..3 {
        for (a, b) in got.level(l).iter().zip(want.level(l)) {
            for v in 0..125 {
                assert!(
                    (a[v] - b[v]).abs() < 1e-5,
                    "level {l}: {} vs {}",
                    a[v],
                    b[v]
                );
            }
        }
    }
}

#[test]
fn linear_and_quadratic_sampling_reproduce_linear_fields_across_jumps() {
    let mut tree = random_tree(7, 5, 3);
    add_f32(&mut tree, "lin", Interp::Linear);
    tree.fill(linear, "lin").unwrap();
    let mut acc = tree.accessor::<f32>("lin").unwrap();
    let mut rng = Rng(3);
    let mut levels_seen = [0usize; 4];
    for _ in 0..20000 {
        let p = rng.point(-7.0, 7.0);
        let (tile, _) = acc.locate(p).unwrap();
        levels_seen[tile.level as usize] += 1;
        for kind in [Interp::Linear, Interp::Quadratic] {
            let s = acc.sample(p, kind);
            assert!(
                (s - linear(p)).abs() < 3e-5,
                "{kind:?} at {p}: {s} vs {}",
                linear(p)
            );
        }
    }
    assert!(
        levels_seen.iter().take(3).all(|&n| n > 0),
        "{levels_seen:?}"
    );
}

/// Points on faces between leaves of different levels, with random data everywhere.
fn jump_faces(tree: &TileTree, limit: usize) -> Vec<(DVec3, DVec3)> {
    let topo = tree.topology();
    let spec = *tree.spec();
    let mut out = Vec::new();
    for l in 1..topo.num_levels() {
        for t in topo.level_tiles(l) {
            let mask = topo.child_mask(t).unwrap();
            for v in 0..125u8 {
                if mask >> v & 1 == 1 {
                    continue;
                }
                for face in Face::ALL {
                    if let FaceNeighbor::Coarser { .. } = topo.face_neighbor(t, v, face).unwrap() {
                        let g = topo.tile_origin_voxel(t).unwrap()
                            + floe::math::voxel_local(v as usize);
                        let c = spec.voxel_centre(l, g);
                        let n = face.offset().as_dvec3();
                        let h = spec.voxel_size(l);
                        let mut p = c + n * 0.5 * h;
                        // Off-centre on the face, different per face.
                        let k = (v as f64 * 0.137).fract() - 0.5;
                        let tangent = DVec3::ONE - n.abs();
                        p += tangent * (k * 0.9 * h);
                        out.push((p, n));
                        if out.len() >= limit {
                            return out;
                        }
                    }
                }
            }
        }
    }
    out
}

#[test]
fn sampling_is_continuous_across_resolution_jumps() {
    let mut tree = random_tree(11, 6, 3);
    add_f32(&mut tree, "r", Interp::Quadratic);
    tree.fill(
        |p| ((p.x * 12.9898 + p.y * 78.233 + p.z * 37.719).sin() * 43758.5453).fract() as f32,
        "r",
    )
    .unwrap();
    let faces = jump_faces(&tree, 4000);
    assert!(faces.len() > 500, "only {} jump faces", faces.len());
    let mut acc = tree.accessor::<f32>("r").unwrap();
    let eps = 1e-9;
    for kind in [Interp::Linear, Interp::Quadratic] {
        let mut worst = 0.0f32;
        for &(p, n) in &faces {
            let a = acc.sample(p - n * eps, kind);
            let b = acc.sample(p + n * eps, kind);
            worst = worst.max((a - b).abs());
        }
        assert!(
            worst < 2e-4,
            "{kind:?}: jump of {worst} across a resolution jump"
        );
    }
    // The quadratic sample is also C¹: one-sided differences agree across the jump.
    let d = 1e-4;
    let mut worst = 0.0f64;
    for &(p, n) in faces.iter().take(1000) {
        let s =
            |q: DVec3, acc: &mut floe::tree::Accessor<f32>| acc.sample(q, Interp::Quadratic) as f64;
        let inner = (s(p, &mut acc) - s(p - n * d, &mut acc)) / d;
        let outer = (s(p + n * d, &mut acc) - s(p, &mut acc)) / d;
        let h = 1.0 / 25.0;
        worst = worst.max((inner - outer).abs() * h);
    }
    assert!(
        worst < 0.05,
        "derivative jump {worst} (in value per fine voxel)"
    );
}

/// Sampling a point known to lie in a leaf voxel (`sample_linear_in`, the reseeding's
/// candidates) equals `sample` bit for bit: inside tiles, at tile borders, next to resolution
/// jumps (where it defers to `sample`) and with the point's voxel given wrongly.
#[test]
fn sampling_in_a_known_leaf_voxel_equals_sampling_bit_for_bit() {
    let mut tree = random_tree(11, 8, 3);
    add_f32(&mut tree, "r", Interp::Linear);
    tree.fill(|p| (p.x * 1.3).sin() as f32 + (p.y * p.z * 0.2) as f32, "r")
        .unwrap();
    let spec = *tree.spec();
    let topo = tree.topology().clone();
    let mut acc = tree.accessor::<f32>("r").unwrap();
    let mut rng = Rng(17);
    assert_eq!(
        levels_with_tiles(&tree),
        4,
        "the tree must have resolution jumps"
    );
    let (mut checked, mut wrong) = (0usize, 0usize);
    for l in 0..3u8 {
        for t in topo.level_tiles(l) {
            let mask = topo.child_mask(t).unwrap();
            let o = topo.tile_origin_voxel(t).unwrap();
            let h = spec.voxel_size(l);
            for v in 0..125usize {
                if mask >> v & 1 == 1 {
                    continue;
                }
                let lo =
                    spec.voxel_centre(l, o + floe::math::voxel_local(v)) - DVec3::splat(0.5 * h);
                for k in 0..4 {
                    // Corners and faces of the voxel too (k = 0), where rounding decides.
                    let u = if k == 0 {
                        DVec3::new(0.0, rng.next(), 1.0 - 1e-12)
                    } else {
                        DVec3::new(rng.next(), rng.next(), rng.next())
                    };
                    let p = lo + u * h;
                    let want = acc.sample(p, Interp::Linear);
                    let got = acc.sample_linear_in(t, v as u8, p);
                    assert_eq!(got.to_bits(), want.to_bits(), "{t:?} voxel {v} at {p}");
                    checked += 1;
                }
                // The wrong voxel for the point: still the sample at the point.
                let p = lo + DVec3::splat(0.5 * h) + DVec3::new(2.0 * h, 0.0, 0.0);
                let got = acc.sample_linear_in(t, v as u8, p);
                assert_eq!(got.to_bits(), acc.sample(p, Interp::Linear).to_bits());
                wrong += 1;
            }
        }
    }
    assert!(checked > 20000 && wrong > 5000, "{checked} {wrong}");
}

#[test]
fn haloed_tiles_equal_direct_evaluation_of_the_tree() {
    let mut tree = random_tree(5, 6, 3);
    add_f32(&mut tree, "r", Interp::Linear);
    tree.fill(|p| (p.x * 1.7).sin() as f32 + (p.y * p.z * 0.3) as f32, "r")
        .unwrap();
    let spec = *tree.spec();
    let topo = tree.topology().clone();
    let mut acc = tree.accessor::<f32>("r").unwrap();
    let mut checked_ghosts = 0;
    let mut checked_samples = 0;
    for l in 0..3u8 {
        for t in topo.level_tiles(l).step_by(3) {
            for kind in [Interp::Injection, Interp::Linear, Interp::Quadratic] {
                let halo = tree.halo::<f32>("r", t, kind).unwrap();
                let o = topo.tile_origin_voxel(t).unwrap();
                for z in -1..6 {
                    for y in -1..6 {
                        for x in -1..6 {
                            let g = o + I64Vec3::new(x, y, z);
                            let h = halo.get(x as i32, y as i32, z as i32);
                            let direct = acc.value_at(l, g, kind);
                            assert_eq!(h.to_bits(), direct.to_bits(), "{kind:?} {t:?} {x} {y} {z}");
                            let tc = floe::math::floor_div3(g, 5);
                            let present = topo.find_tile(l, tc);
                            if present.is_none() {
                                checked_ghosts += 1;
                            }
                            let refined = present.is_some_and(|n| {
                                let lv = g - tc * 5;
                                let v = floe::math::voxel_index(lv.x, lv.y, lv.z);
                                topo.child_mask(n).unwrap() >> v & 1 == 1
                            });
                            if kind == Interp::Linear && !refined {
                                let p = spec.voxel_centre(l, g);
                                if p.abs().max_element() < 9.0 {
                                    let s = acc.sample(p, Interp::Linear);
                                    assert!((s - h).abs() < 1e-4, "{t:?} {x} {y} {z}: {s} vs {h}");
                                    checked_samples += 1;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    assert!(checked_ghosts > 1000 && checked_samples > 10000);
}

fn run_pipeline() -> (Vec<Vec<I64Vec3>>, Vec<f32>, Vec<Vec3>) {
    let mut tree = random_tree(21, 5, 3);
    add_f32(&mut tree, "a", Interp::Quadratic);
    add_f32(&mut tree, "lap", Interp::Linear);
    tree.add_channel(ChannelSpec::new(
        "v",
        Vec3::ZERO,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    tree.fill(|p| (p.x * 0.7).sin() as f32 * (p.y + 0.3 * p.z) as f32, "a")
        .unwrap();
    tree.fill(|p| p.as_vec3() * 0.5, "v").unwrap();
    tree.restrict::<f32>("a").unwrap();
    tree.restrict_all();
    for l in 0..3 {
        tree.map_halo::<f32, f32>("a", "lap", l, Interp::Quadratic, |_, h, out| {
            for z in 0..5i32 {
                for y in 0..5i32 {
                    for x in 0..5i32 {
                        out[((z * 5 + y) * 5 + x) as usize] = h.get(x + 1, y, z)
                            + h.get(x - 1, y, z)
                            + h.get(x, y + 1, z)
                            + h.get(x, y - 1, z)
                            + h.get(x, y, z + 1)
                            + h.get(x, y, z - 1)
                            - 6.0 * h.get(x, y, z);
                    }
                }
            }
        })
        .unwrap();
    }
    tree.restructure(|v| {
        if v.level < 3 && v.centre.length() < 2.0 {
            Action::Refine
        } else if v.level >= 2 {
            Action::Coarsen
        } else {
            Action::Keep
        }
    })
    .unwrap();
    tree.prolong_all();
    let topo = tree.topology();
    let coords = (0..topo.num_levels())
        .map(|l| {
            topo.level_tiles(l)
                .map(|t| topo.tile_coord(t).unwrap())
                .collect()
        })
        .collect();
    let flat = |name: &str| -> Vec<f32> {
        let c = tree.channel::<f32>(name).unwrap();
        (0..7)
            .flat_map(|l| c.level(l).iter().flatten().copied())
            .collect()
    };
    let mut f = flat("a");
    f.extend(flat("lap"));
    let v = tree.channel::<Vec3>("v").unwrap();
    let vs = (0..7)
        .flat_map(|l| v.level(l).iter().flatten().copied())
        .collect();
    (coords, f, vs)
}

#[test]
fn parallel_traversals_equal_sequential_ones_at_any_thread_count() {
    let run = |n| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
            .install(run_pipeline)
    };
    let one = run(1);
    let two = run(2);
    let three = run(3);
    assert_eq!(one.0, two.0);
    assert_eq!(one.0, three.0);
    let bits = |v: &Vec<f32>| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&one.1), bits(&two.1));
    assert_eq!(bits(&one.1), bits(&three.1));
    assert_eq!(one.2, two.2);
    // Depth-first visits every tile once, parents first.
    let tree = random_tree(2, 5, 3);
    let order = tree.depth_first_order();
    assert_eq!(order.len(), tree.topology().tile_count());
    let seen = std::sync::Mutex::new(Vec::new());
    tree.depth_first(|t| seen.lock().unwrap().push(t));
    let mut seen = seen.into_inner().unwrap();
    seen.sort();
    let mut sorted = order.clone();
    sorted.sort();
    assert_eq!(seen, sorted);
    let mut pos = std::collections::HashMap::new();
    for (i, t) in order.iter().enumerate() {
        pos.insert(*t, i);
    }
    for t in &order {
        if let Some((p, _)) = tree.topology().parent(*t).unwrap() {
            assert!(pos[&p] < pos[t]);
        }
    }
}

#[test]
fn refine_then_coarsen_is_a_round_trip() {
    let mut tree = random_tree(9, 4, 3);
    add_f32(&mut tree, "inj", Interp::Injection);
    add_f32(&mut tree, "lin", Interp::Linear);
    tree.add_channel(ChannelSpec::new(
        "flags",
        0u8,
        Restriction::Or,
        Interp::Injection,
    ))
    .unwrap();
    tree.add_channel(ChannelSpec::new(
        "vel",
        Vec3::ZERO,
        Restriction::Mean,
        Interp::Quadratic,
    ))
    .unwrap();
    tree.fill(|p| unit(1, 0, (p * 1000.0).as_i64vec3()) as f32, "inj")
        .unwrap();
    tree.fill(linear, "lin").unwrap();
    tree.fill(|p| (p.x > 0.0) as u8 | ((p.y > 1.0) as u8) << 1, "flags")
        .unwrap();
    tree.fill(
        |p| Vec3::new(p.x as f32, 2.0 * p.y as f32, -(p.z as f32)),
        "vel",
    )
    .unwrap();
    let before = tree.clone();
    let sets: Vec<_> = tree.topology().to_sets();
    let s = tree
        .restructure(|v| {
            if hash_coord(77, v.level, v.coord) % 10 == 0 {
                Action::Refine
            } else {
                Action::Keep
            }
        })
        .unwrap();
    assert!(s.refined > 100 && s.coarsened == 0, "{s:?}");
    tree.topology().check_grading().unwrap();
    let s = tree
        .restructure(|v| {
            let tc = floe::math::floor_div3(v.coord, 5);
            if sets[v.level as usize].contains(&tc) {
                Action::Keep
            } else {
                Action::Coarsen
            }
        })
        .unwrap();
    assert!(s.coarsened > 100, "{s:?}");
    assert_eq!(tree.topology().to_sets(), before.topology().to_sets());
    assert_eq!(
        tree.channel::<f32>("inj").unwrap(),
        before.channel::<f32>("inj").unwrap()
    );
    assert_eq!(
        tree.channel::<u8>("flags").unwrap(),
        before.channel::<u8>("flags").unwrap()
    );
    // Linear data is represented exactly except next to the domain edge (background ghosts).
    let spec = *tree.spec();
    let topo = tree.topology();
    let (a, b) = (
        tree.channel::<f32>("lin").unwrap(),
        before.channel::<f32>("lin").unwrap(),
    );
    let (va, vb) = (
        tree.channel::<Vec3>("vel").unwrap(),
        before.channel::<Vec3>("vel").unwrap(),
    );
    let mut n = 0;
    for l in 0..topo.num_levels() {
        for t in topo.level_tiles(l) {
            let o = topo.tile_origin_voxel(t).unwrap();
            for v in 0..125 {
                let p = spec.voxel_centre(l, o + floe::math::voxel_local(v));
                if p.abs().max_element() > 8.4 {
                    continue;
                }
                let (x, y) = (a.block(t).unwrap()[v], b.block(t).unwrap()[v]);
                assert!((x - y).abs() < 2e-5, "{t:?} {v}: {x} vs {y}");
                let (x, y) = (va.block(t).unwrap()[v], vb.block(t).unwrap()[v]);
                assert!((x - y).abs().max_element() < 5e-5, "{x} {y}");
                n += 1;
            }
        }
    }
    assert!(n > 100_000);
}

fn check_face_grading(tree: &TileTree) {
    let topo = tree.topology();
    for l in 0..topo.num_levels() {
        for t in topo.level_tiles(l) {
            let mask = topo.child_mask(t).unwrap();
            for v in 0..125u8 {
                if mask >> v & 1 == 1 {
                    continue;
                }
                for face in Face::ALL {
                    match topo.face_neighbor(t, v, face).unwrap() {
                        FaceNeighbor::Finer { tile, voxels } => {
                            let m = topo.child_mask(tile).unwrap();
                            for fv in voxels {
                                assert_eq!(m >> fv & 1, 0, "leaf {t:?} faces a 2-level jump");
                            }
                        }
                        FaceNeighbor::Coarser { tile, voxel } => {
                            assert_eq!(tile.level + 1, l);
                            assert_eq!(topo.child_mask(tile).unwrap() >> voxel & 1, 0);
                        }
                        FaceNeighbor::Outside => {
                            assert!(l <= 1, "level {l} leaf at the domain edge");
                        }
                        FaceNeighbor::Same { .. } => {}
                    }
                }
            }
        }
    }
}

#[test]
fn grading_holds_after_random_refine_coarsen_sequences() {
    for seed in 0..3u64 {
        let mut tree = TileTree::build(spec(), &roots(), |v| {
            v.level < 3
                && v.centre.abs().max_element() < 4.0
                && hash_coord(100 + seed, v.level, v.coord) % 100 < 3 + seed
        })
        .unwrap();
        add_f32(&mut tree, "lin", Interp::Quadratic);
        tree.fill(linear, "lin").unwrap();
        tree.topology().check_grading().unwrap();
        check_face_grading(&tree);
        for step in 0..3u64 {
            let s = tree
                .restructure(|v| {
                    let r = hash_coord(seed * 31 + step, v.level, v.coord) % 100;
                    if r < 2 && v.level < 3 && v.centre.abs().max_element() < 5.0 {
                        Action::Refine
                    } else if r < 95 {
                        Action::Coarsen
                    } else {
                        Action::Keep
                    }
                })
                .unwrap();
            tree.topology().check_grading().unwrap();
            check_face_grading(&tree);
            assert!(s.refined + s.coarsened > 0);
            // A linear field survives any restructure (prolongation and restriction are exact).
            let spec = *tree.spec();
            let topo = tree.topology();
            let ch = tree.channel::<f32>("lin").unwrap();
            for l in 0..topo.num_levels() {
                for t in topo.level_tiles(l) {
                    let o = topo.tile_origin_voxel(t).unwrap();
                    let b = ch.block(t).unwrap();
                    for (v, &x) in b.iter().enumerate() {
                        let p = spec.voxel_centre(l, o + floe::math::voxel_local(v));
                        if p.abs().max_element() < 9.0 {
                            assert!((x - linear(p)).abs() < 5e-5, "seed {seed} step {step}");
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn face_neighbors_match_geometry() {
    let tree = random_tree(13, 5, 3);
    let topo = tree.topology();
    let spec = *tree.spec();
    let centre = |t: TileId, v: u8| {
        spec.voxel_centre(
            t.level,
            topo.tile_origin_voxel(t).unwrap() + floe::math::voxel_local(v as usize),
        )
    };
    let mut counts = [0usize; 4];
    for l in 0..3 {
        for t in topo.level_tiles(l) {
            for v in (0..125u8).step_by(7) {
                let c = centre(t, v);
                let h = spec.voxel_size(l);
                for face in Face::ALL {
                    let p = c + face.offset().as_dvec3() * h;
                    match topo.face_neighbor(t, v, face).unwrap() {
                        FaceNeighbor::Same { tile, voxel } => {
                            counts[0] += 1;
                            assert!((centre(tile, voxel) - p).length() < 1e-9);
                        }
                        FaceNeighbor::Coarser { tile, voxel } => {
                            counts[1] += 1;
                            let q = centre(tile, voxel);
                            assert!((q - p).abs().max_element() <= 2.5 * h + 1e-9);
                        }
                        FaceNeighbor::Finer { tile, voxels } => {
                            counts[2] += 1;
                            for fv in voxels {
                                let q = centre(tile, fv) - c;
                                let along = q.dot(face.offset().as_dvec3());
                                assert!((along - 0.6 * h).abs() < 1e-9);
                            }
                        }
                        FaceNeighbor::Outside => counts[3] += 1,
                    }
                }
            }
        }
    }
    assert!(counts.iter().all(|&c| c > 0), "{counts:?}");
}

#[test]
fn bad_input_gives_errors_or_the_background_never_a_panic() {
    assert!(matches!(
        TreeSpec::new(DVec3::ZERO, 1.0, 9),
        Err(TreeError::BadSpec(_))
    ));
    assert!(matches!(
        TreeSpec::new(DVec3::ZERO, -1.0, 3),
        Err(TreeError::BadSpec(_))
    ));
    let mut tree = sphere_tree();
    tree.add_channel(ChannelSpec::new(
        "phi",
        7.0f32,
        Restriction::Min,
        Interp::Linear,
    ))
    .unwrap();
    assert_eq!(
        tree.add_channel(ChannelSpec::new(
            "phi",
            0u8,
            Restriction::Max,
            Interp::Injection
        )),
        Err(TreeError::ChannelExists { name: "phi".into() })
    );
    assert_eq!(
        tree.channel::<Vec3>("phi").unwrap_err(),
        TreeError::WrongType {
            name: "phi".into(),
            expected: ValueKind::Vec3,
            found: ValueKind::F32
        }
    );
    assert!(matches!(
        tree.channel::<f32>("nope"),
        Err(TreeError::NoSuchChannel { .. })
    ));
    assert!(matches!(
        tree.for_each_tile(9, |_| {}),
        Err(TreeError::LevelOutOfRange { level: 9, .. })
    ));
    assert!(matches!(
        tree.halo::<f32>("phi", TileId::new(0, 1_000_000), Interp::Linear),
        Err(TreeError::TileOutOfRange { .. })
    ));
    assert!(matches!(
        tree.halo::<f32>("phi", TileId::new(200, 0), Interp::Linear),
        Err(TreeError::LevelOutOfRange { .. })
    ));
    assert!(matches!(
        tree.map_halo::<f32, f32>("phi", "phi", 0, Interp::Linear, |_, _, _| {}),
        Err(TreeError::SameChannel { .. })
    ));
    assert!(matches!(
        tree.topology()
            .face_neighbor(TileId::new(0, 0), 200, Face::ALL[0]),
        Err(TreeError::VoxelOutOfRange { voxel: 200 })
    ));
    let mut acc = tree.accessor::<f32>("phi").unwrap();
    for p in [
        DVec3::splat(100.0),
        DVec3::new(f64::NAN, 0.0, 0.0),
        DVec3::splat(f64::INFINITY),
        DVec3::splat(-1e300),
    ] {
        assert_eq!(acc.sample(p, Interp::Quadratic), 7.0);
        assert_eq!(acc.sample(p, Interp::Linear), 7.0);
        assert!(acc.locate(p).is_none());
    }
    assert_eq!(acc.value_at(50, I64Vec3::ZERO, Interp::Linear), 7.0);
    assert!(tree.remove_channel("phi").is_ok());
    assert!(tree.remove_channel("phi").is_err());
}

#[test]
fn memory_report_counts_topology_and_channels() {
    let mut tree = sphere_tree();
    let m0 = tree.memory();
    let tiles = tree.topology().tile_count();
    assert!(m0.topology >= tiles * floe::tree::Topology::bytes_per_tile() / 2);
    tree.add_channel(ChannelSpec::new(
        "sdf",
        0.0f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    tree.add_channel(ChannelSpec::new(
        "v",
        Vec3::ZERO,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    let m = tree.memory();
    assert_eq!(
        m.topology, m0.topology,
        "a channel allocates only its values"
    );
    assert_eq!(m.channels[0], ("sdf".to_string(), tiles * 125 * 4));
    assert_eq!(m.channels[1].1, tiles * 125 * 12);
    assert_eq!(m.total, m.topology + tiles * 125 * 16);
    let stats = tree.level_stats();
    assert_eq!(stats.iter().map(|s| s.tiles).sum::<usize>(), tiles);
    // Leaf voxels at level l + refined voxels = voxels, refined voxels = tiles at l + 1.
    for l in 0..stats.len() - 1 {
        assert_eq!(stats[l].voxels - stats[l].leaf_voxels, stats[l + 1].tiles);
    }
    let _ = Aabb::new(DVec3::ZERO, DVec3::ONE);
}
