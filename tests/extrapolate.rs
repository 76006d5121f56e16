//! Velocity extrapolation on MAC faces (issue 8, a stage of the liquid step): which faces are
//! known, the layer-by-layer fill on uniform and adaptive trees, determinism and bad input.

use floe::flip::extrapolate::{extrapolate_faces_many, MAX_FIELDS};
use floe::flip::{extrapolate_faces, known_faces, ExtrapolateOptions, FlipError};
use floe::math::{DVec3, I64Vec3, Interp};
use floe::tree::face::{face_centre, face_local, owns_upper, FaceChannel, FACE_BLOCK};
use floe::tree::{ChannelSpec, Restriction, TileId, TileTree, Topology, TreeError, TreeSpec};
use std::collections::{HashMap, VecDeque};

fn unit(axis: usize) -> I64Vec3 {
    let mut d = I64Vec3::ZERO;
    d[axis] = 1;
    d
}

fn with_phi(mut tree: TileTree, phi: impl Fn(DVec3) -> f64 + Sync) -> TileTree {
    tree.add_channel(ChannelSpec::new(
        "phi",
        1.0f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    tree.fill(|p| phi(p) as f32, "phi").unwrap();
    tree
}

fn roots(n: i64) -> Vec<I64Vec3> {
    let mut r = Vec::new();
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                r.push(I64Vec3::new(x, y, z));
            }
        }
    }
    r
}

/// A face of the tree: level, axis and the global coordinate of the voxel it is the lower
/// face of.
type Face = (u8, usize, I64Vec3);

/// Every owned face (each physical face of a level once) with its tile and slot.
fn owned_faces(topo: &Topology) -> Vec<(Face, TileId, usize)> {
    let mut out = Vec::new();
    for l in 0..topo.num_levels() {
        for id in topo.level_tiles(l) {
            let o = topo.tile_origin_voxel(id).unwrap();
            for i in 0..FACE_BLOCK {
                let (axis, c) = face_local(i);
                if c[axis] == 5 && !owns_upper(topo, id, axis).unwrap() {
                    continue;
                }
                out.push(((l, axis, o + c), id, i));
            }
        }
    }
    out
}

/// Whether the face touches a refined voxel (its value is a level-of-detail mean).
fn is_lod(topo: &Topology, (l, axis, g): Face) -> bool {
    topo.find_tile(l + 1, g).is_some() || topo.find_tile(l + 1, g - unit(axis)).is_some()
}

fn get(u: &FaceChannel, id: TileId, i: usize) -> f32 {
    u.block(id).unwrap()[i]
}

/// Uniform tree, 15³ unit voxels, liquid below y = 7 (voxel rows 0..=6).
fn uniform() -> TileTree {
    let spec = TreeSpec::new(DVec3::ZERO, 1.0, 1).unwrap();
    let tree = TileTree::build(spec, &roots(3), |_| false).unwrap();
    with_phi(tree, |p| p.y - 7.0)
}

/// Velocity `f` on the known faces, NaN on the others (an unknown face must never be read).
fn known_field(
    topo: &Topology,
    known: &FaceChannel,
    f: impl Fn(usize, DVec3) -> f32 + Sync,
) -> FaceChannel {
    let mut u = FaceChannel::new("velocity", topo, 0.0);
    u.fill(topo, f);
    for l in 0..topo.num_levels() {
        for (b, k) in u.level_mut(l).iter_mut().zip(known.level(l)) {
            for (v, &k) in b.iter_mut().zip(k.iter()) {
                if k != 1.0 {
                    *v = f32::NAN;
                }
            }
        }
    }
    u
}

#[test]
fn half_space_first_layer_is_the_mean_of_known_neighbours() {
    let tree = uniform();
    let topo = tree.topology();
    let known0 = known_faces(&tree, "phi").unwrap();
    // A general linear field, y dependence included.
    let lin = |axis: usize, p: DVec3| {
        (0.5 + axis as f64 + 0.3 * p.x - 0.7 * p.y + 0.2 * p.z + 0.1 * axis as f64 * p.y) as f32
    };
    let u0 = known_field(topo, &known0, lin);
    let (mut u, mut known) = (u0.clone(), known0.clone());
    let stats =
        extrapolate_faces(topo, &mut u, &mut known, &ExtrapolateOptions { layers: 1 }).unwrap();
    assert_eq!(stats.layers, 1);
    let mut first = 0;
    for ((l, axis, g), id, i) in owned_faces(topo) {
        let was = known0.value(topo, l, axis, g).unwrap() == 1.0;
        let now = get(&known, id, i) == 1.0;
        let v = get(&u, id, i);
        if was {
            assert!(now);
            assert_eq!(v.to_bits(), get(&u0, id, i).to_bits(), "known face changed");
            continue;
        }
        let mut sum = 0.0f64;
        let mut n = 0;
        for b in 0..3 {
            for s in [-1, 1] {
                let q = g + unit(b) * s;
                if known0.value(topo, l, axis, q) == Some(1.0) {
                    sum += u0.value(topo, l, axis, q).unwrap() as f64;
                    n += 1;
                }
            }
        }
        if n == 0 {
            assert!(!now && v == 0.0, "face {axis} {g} beyond the layer: {v}");
        } else {
            first += 1;
            assert!(now);
            assert_eq!(v, (sum / n as f64) as f32, "face {axis} {g}");
        }
    }
    // The first layer above the surface: 15×15 x and z faces of row 7 (16 × 15 each) and
    // the y faces at y = 8.
    assert_eq!(first, 2 * 16 * 15 + 15 * 15);
    assert_eq!(stats.filled, first);
}

/// A half-space of liquid below `surface` (between voxel centres) on the uniform 15³ tree,
/// a field constant along y on the known faces: every face within `layers` rows above the
/// last known row takes the exact value, every face beyond is zero and unknown.
fn check_half_space(surface: f64, layers: u32) {
    let spec = TreeSpec::new(DVec3::ZERO, 1.0, 1).unwrap();
    let tree = with_phi(TileTree::build(spec, &roots(3), |_| false).unwrap(), |p| {
        p.y - surface
    });
    let topo = tree.topology();
    let mut known = known_faces(&tree, "phi").unwrap();
    let f = |axis: usize, p: DVec3| (1.0 + axis as f64 - 0.25 * p.x + 0.5 * p.z) as f32;
    let mut u = known_field(topo, &known, f);
    let stats =
        extrapolate_faces(topo, &mut u, &mut known, &ExtrapolateOptions { layers }).unwrap();
    // The last known row: the last liquid voxel row for x and z faces, one face row above it
    // for y faces.
    let last_voxel_row = (surface - 0.5).ceil() as i64 - 1;
    let spec = *topo.spec();
    let mut beyond = 0;
    for ((l, axis, g), id, i) in owned_faces(topo) {
        let last = last_voxel_row + (axis == 1) as i64;
        let v = get(&u, id, i);
        let k = get(&known, id, i);
        if g.y <= last + layers as i64 {
            let exact = f(axis, face_centre(&spec, l, axis, g));
            assert_eq!(v, exact, "face {axis} {g}");
            assert_eq!(k, 1.0);
        } else {
            assert_eq!((v, k), (0.0, 0.0), "face {axis} {g} is beyond the layers");
            beyond += 1;
        }
    }
    assert_eq!(stats.layers, layers);
    assert!(beyond > 0, "the layers reached the top of the domain");
}

#[test]
fn half_space_field_constant_along_the_normal_is_reproduced_up_to_the_layers() {
    check_half_space(7.0, 4);
}

/// More layers than a tile is wide: the fill crosses a whole tile row (known faces in tile
/// row y 0–4 only, filled faces up to row 11, two tile rows up), so tiles join the layers'
/// working set on later layers.
#[test]
fn layers_wider_than_a_tile_reach_tiles_two_rows_away() {
    check_half_space(2.0, 9);
}

/// Two levels, 15³ level-0 voxels; level 1 where x < 7: the jump plane x = 7 crosses the
/// liquid surface y = 7.33.
fn jump_tree() -> TileTree {
    let spec = TreeSpec::new(DVec3::ZERO, 1.0, 2).unwrap();
    let tree = TileTree::build(spec, &roots(3), |v| v.level == 0 && v.centre.x < 7.0).unwrap();
    with_phi(tree, |p| p.y - 7.33)
}

/// Faces of each level within `layers` lattice steps (same level, same axis, 6 neighbours) of
/// a face known before the extrapolation; level-of-detail faces are not reported (their value
/// is the fine mean) but paths may pass through them.
fn within_layers(topo: &Topology, known: &FaceChannel, layers: u32) -> Vec<(TileId, usize)> {
    let faces = owned_faces(topo);
    let index: HashMap<Face, usize> = faces
        .iter()
        .enumerate()
        .map(|(n, &(f, _, _))| (f, n))
        .collect();
    let mut dist = vec![u32::MAX; faces.len()];
    let mut queue = VecDeque::new();
    for (n, &(_, id, i)) in faces.iter().enumerate() {
        if get(known, id, i) == 1.0 {
            dist[n] = 0;
            queue.push_back(n);
        }
    }
    while let Some(n) = queue.pop_front() {
        let ((l, axis, g), _, _) = faces[n];
        for b in 0..3 {
            for s in [-1, 1] {
                if let Some(&m) = index.get(&(l, axis, g + unit(b) * s)) {
                    if dist[m] == u32::MAX {
                        dist[m] = dist[n] + 1;
                        queue.push_back(m);
                    }
                }
            }
        }
    }
    faces
        .iter()
        .zip(dist)
        .filter(|&(&(f, _, _), d)| d <= layers && !is_lod(topo, f))
        .map(|(&(_, id, i), _)| (id, i))
        .collect()
}

/// Checks: finite everywhere, every face within the layers filled, filled values within the
/// known range.
fn check_filled(tree: &TileTree, f: impl Fn(usize, DVec3) -> f32 + Sync, layers: u32) -> usize {
    let topo = tree.topology();
    let known0 = known_faces(tree, "phi").unwrap();
    let u0 = known_field(topo, &known0, &f);
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for ((_, _, _), id, i) in owned_faces(topo) {
        if get(&known0, id, i) == 1.0 {
            lo = lo.min(get(&u0, id, i));
            hi = hi.max(get(&u0, id, i));
        }
    }
    assert!(lo.is_finite() && hi > lo);
    let (mut u, mut known) = (u0.clone(), known0.clone());
    let stats =
        extrapolate_faces(topo, &mut u, &mut known, &ExtrapolateOptions { layers }).unwrap();
    assert!(stats.filled > 0 && stats.layers == layers);
    for l in 0..topo.num_levels() {
        for b in u.level(l) {
            assert!(
                b.iter().all(|v| v.is_finite()),
                "NaN or Inf left at level {l}"
            );
        }
    }
    let tol = 1e-5 * (hi - lo);
    for ((l, axis, g), id, i) in owned_faces(topo) {
        if get(&known, id, i) == 1.0 {
            let v = get(&u, id, i);
            assert!(
                v >= lo - tol && v <= hi + tol,
                "level {l} face {axis} {g}: {v} outside [{lo}, {hi}]"
            );
        }
    }
    let near = within_layers(topo, &known0, layers);
    for &(id, i) in &near {
        assert_eq!(
            get(&known, id, i),
            1.0,
            "tile {id:?} face {i} left unfilled"
        );
    }
    near.len()
}

#[test]
fn resolution_jump_across_the_surface_fills_every_face_within_the_layers() {
    let tree = jump_tree();
    let topo = tree.topology();
    let lin = |axis: usize, p: DVec3| (axis as f64 + 0.3 * p.x - 0.7 * p.y + 0.2 * p.z) as f32;
    let near = check_filled(&tree, lin, 4);
    // Both levels take part: fine faces and coarse faces beside the jump.
    assert!(near > 20_000, "only {near} faces within the layers");
    // A constant field is reproduced on every filled face (coarse interpolation weights sum to
    // one, means of equal values are that value).
    let c = |axis: usize, _: DVec3| [1.5f32, -2.0, 0.25][axis];
    let mut known = known_faces(&tree, "phi").unwrap();
    let mut u = known_field(topo, &known, c);
    extrapolate_faces(topo, &mut u, &mut known, &ExtrapolateOptions::default()).unwrap();
    let mut filled_fine_at_jump = 0;
    for ((l, axis, g), id, i) in owned_faces(topo) {
        if get(&known, id, i) == 1.0 {
            let v = get(&u, id, i);
            assert!(
                (v - c(axis, DVec3::ZERO)).abs() < 1e-6,
                "{l} {axis} {g}: {v}"
            );
            if l == 1 && g.x == 35 && g.y > 37 {
                filled_fine_at_jump += 1;
            }
        }
    }
    // Fine x faces on the jump plane above the surface were filled.
    assert!(filled_fine_at_jump >= 25 * 4, "{filled_fine_at_jump}");
}

/// Across a jump, each level seeds the other: liquid only on the coarse side fills the fine
/// tangential faces beside the jump from the coarse interpolant, and liquid only on the fine
/// side fills the coarse faces beside the jump through the restricted fine faces.
#[test]
fn resolution_jump_levels_seed_each_other() {
    let c = |axis: usize, _: DVec3| [1.5f32, -2.0, 0.25][axis];
    let one = ExtrapolateOptions { layers: 1 };
    // Coarse liquid (x > 7.2): fine voxels (x < 7) are all air.
    let spec = TreeSpec::new(DVec3::ZERO, 1.0, 2).unwrap();
    let tree = TileTree::build(spec, &roots(3), |v| v.level == 0 && v.centre.x < 7.0).unwrap();
    let tree = with_phi(tree, |p| 7.2 - p.x);
    let topo = tree.topology();
    let mut known = known_faces(&tree, "phi").unwrap();
    let mut u = known_field(topo, &known, c);
    extrapolate_faces(topo, &mut u, &mut known, &one).unwrap();
    let (mut beside, mut next) = (0, 0);
    for ((l, axis, g), id, i) in owned_faces(topo) {
        if l != 1 || axis != 1 {
            continue;
        }
        let k = get(&known, id, i);
        if g.x == 34 {
            beside += 1;
            assert_eq!((k, get(&u, id, i)), (1.0, -2.0), "fine y face {g}");
        } else if g.x == 33 {
            next += 1;
            assert_eq!(
                k, 0.0,
                "fine y face {g} is two layers from the coarse liquid"
            );
        }
    }
    assert_eq!((beside, next), (76 * 75, 76 * 75));
    // Fine liquid (x < 6.85): the coarse voxels are all air.
    let tree = with_phi(
        TileTree::build(spec, &roots(3), |v| v.level == 0 && v.centre.x < 7.0).unwrap(),
        |p| p.x - 6.85,
    );
    let topo = tree.topology();
    let mut known = known_faces(&tree, "phi").unwrap();
    let mut u = known_field(topo, &known, c);
    extrapolate_faces(topo, &mut u, &mut known, &one).unwrap();
    let (mut beside, mut next) = (0, 0);
    for ((l, axis, g), id, i) in owned_faces(topo) {
        if l != 0 || axis != 1 {
            continue;
        }
        let k = get(&known, id, i);
        if g.x == 7 {
            beside += 1;
            assert_eq!((k, get(&u, id, i)), (1.0, -2.0), "coarse y face {g}");
        } else if g.x == 8 {
            next += 1;
            assert_eq!(
                k, 0.0,
                "coarse y face {g} is two layers from the fine liquid"
            );
        }
    }
    assert_eq!((beside, next), (16 * 15, 16 * 15));
}

const CENTRE: DVec3 = DVec3::new(7.5, 7.5, 7.5);
const RADIUS: f64 = 3.0;

/// 15³ level-0 voxels, level 1 within two level-0 voxels of the sphere surface; with three
/// levels, level 2 within 0.3 of the surface's top cap.
fn sphere_tree(levels: u8) -> TileTree {
    let spec = TreeSpec::new(DVec3::ZERO, 1.0, levels).unwrap();
    let tree = TileTree::build(spec, &roots(3), |v| {
        let s = ((v.centre - CENTRE).length() - RADIUS).abs();
        (v.level == 0 && s < 2.0) || (v.level == 1 && s < 0.3 && v.centre.z > CENTRE.z + 2.5)
    })
    .unwrap();
    with_phi(tree, |p| (p - CENTRE).length() - RADIUS)
}

#[test]
fn sphere_every_face_within_the_layers_of_the_liquid_is_filled() {
    let tree = sphere_tree(2);
    let topo = tree.topology();
    let rot = |axis: usize, p: DVec3| {
        let d = p - CENTRE;
        [d.y, -d.x, 0.5 * d.z][axis] as f32
    };
    check_filled(&tree, rot, 4);
    // Geometric check: a fine face whose centre lies within 1.5 fine voxels outside the sphere
    // is at most 4 steps from a face whose both voxels are liquid (each step along the
    // dominant normal axis moves ≥ 0.54 h inwards at this radius), inside the refined band.
    let mut known = known_faces(&tree, "phi").unwrap();
    let mut u = known_field(topo, &known, rot);
    extrapolate_faces(topo, &mut u, &mut known, &ExtrapolateOptions::default()).unwrap();
    let spec = *topo.spec();
    let h = spec.voxel_size(1);
    let mut checked = 0;
    for ((l, axis, g), id, i) in owned_faces(topo) {
        let p = face_centre(&spec, l, axis, g);
        let s = (p - CENTRE).length() - RADIUS;
        if l == 1 && s <= 1.5 * h && s > 0.0 {
            checked += 1;
            assert_eq!(get(&known, id, i), 1.0, "face {axis} {g} at distance {s}");
        }
    }
    assert!(checked > 10_000, "{checked}");
}

/// Brute force: a face is known when no side at its level is refined and a side is a liquid
/// leaf (same level, or the coarser leaf covering it), or when it touches a refined voxel and
/// all 25 fine faces under it are known.
fn brute_known(tree: &TileTree, memo: &mut HashMap<Face, bool>, f: Face) -> bool {
    if let Some(&k) = memo.get(&f) {
        return k;
    }
    let topo = tree.topology();
    let phi = tree.channel::<f32>("phi").unwrap();
    let (l, axis, g) = f;
    let value = |id: TileId, v: I64Vec3| {
        let c = v - topo.tile_origin_voxel(id).unwrap();
        phi.level(id.level)[id.index as usize][((c.z * 5 + c.y) * 5 + c.x) as usize]
    };
    let tile_of = |l: u8, v: I64Vec3| topo.find_tile(l, v.div_euclid(I64Vec3::splat(5)));
    let k = if is_lod(topo, f) {
        let (b1, b2) = ((axis + 1) % 3, (axis + 2) % 3);
        let mut all = true;
        for j in 0..5 {
            for i in 0..5 {
                let mut q = g * 5;
                q[b1] += i;
                q[b2] += j;
                all &= brute_known(tree, memo, (l + 1, axis, q));
            }
        }
        all
    } else {
        let liquid = |v: I64Vec3| match tile_of(l, v) {
            Some(id) => value(id, v) < 0.0,
            None if l > 0 => {
                let cv = v.div_euclid(I64Vec3::splat(5));
                tile_of(l - 1, cv).is_some_and(|id| value(id, cv) < 0.0)
            }
            None => false,
        };
        liquid(g) || liquid(g - unit(axis))
    };
    memo.insert(f, k);
    k
}

#[test]
fn known_faces_match_a_brute_force_count() {
    // Three levels on a small domain; liquid: the sphere and a slab at the bottom that stays
    // coarse, so jumps cross the surface at both level pairs.
    let spec = TreeSpec::new(DVec3::ZERO, 1.0, 3).unwrap();
    let c = DVec3::splat(5.0);
    let tree = TileTree::build(spec, &roots(2), |v| {
        let s = ((v.centre - c).length() - 2.5).abs();
        v.level < 2 && s < v.size
    })
    .unwrap();
    let tree = with_phi(tree, |p| ((p - c).length() - 2.5).min(p.y - 1.3));
    let topo = tree.topology();
    assert_eq!(topo.num_levels(), 3);
    assert!(topo.tiles_at(2) > 0);
    let known = known_faces(&tree, "phi").unwrap();
    let mut memo = HashMap::new();
    let (mut count, mut lod) = (0, 0);
    for l in 0..topo.num_levels() {
        for id in topo.level_tiles(l) {
            let o = topo.tile_origin_voxel(id).unwrap();
            for i in 0..FACE_BLOCK {
                // Every slot, mirrors included.
                let (axis, c) = face_local(i);
                let f = (l, axis, o + c);
                let expect = brute_known(&tree, &mut memo, f);
                let got = get(&known, id, i);
                assert_eq!(
                    got, expect as u8 as f32,
                    "level {l} tile {id:?} face {axis} {c}"
                );
            }
        }
    }
    for (f, id, i) in owned_faces(topo) {
        if get(&known, id, i) == 1.0 {
            count += 1;
            lod += is_lod(topo, f) as usize;
        }
    }
    eprintln!(
        "known {count}, lod {lod}, total {}",
        owned_faces(topo).len()
    );
    assert!(count > 5_000 && lod > 100, "count {count}, lod {lod}");
    let total = owned_faces(topo).len();
    assert!(
        count < total * 9 / 10,
        "{count} of {total} faces known: no air?"
    );
}

#[test]
fn bit_identical_at_one_and_two_threads() {
    let tree = sphere_tree(3);
    let topo = tree.topology();
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| {
                let mut known = known_faces(&tree, "phi").unwrap();
                let mut u = FaceChannel::new("velocity", topo, 0.0);
                u.fill(topo, |axis, p| {
                    ((p.x * 1.7 + p.y * p.z) * (axis as f64 + 0.3)).sin() as f32
                });
                let stats =
                    extrapolate_faces(topo, &mut u, &mut known, &ExtrapolateOptions::default())
                        .unwrap();
                let bits = |c: &FaceChannel| -> Vec<u32> {
                    (0..topo.num_levels())
                        .flat_map(|l| c.level(l).iter().flatten().map(|v| v.to_bits()))
                        .collect::<Vec<_>>()
                };
                (stats, bits(&u), bits(&known))
            })
    };
    let (a, b) = (run(1), run(2));
    assert!(a.0.filled > 0);
    assert_eq!(a.0, b.0);
    assert!(a.1 == b.1, "velocities differ between 1 and 2 threads");
    assert!(a.2 == b.2, "known flags differ between 1 and 2 threads");
}

/// The liquid step fills its P2G and projected fields in one pass: each must come out exactly
/// as its own extrapolation, on a tree with jumps (coarse fallbacks, restricted faces) and
/// two levels of layers.
#[test]
fn many_fields_in_one_pass_equal_separate_passes_bit_for_bit() {
    let tree = sphere_tree(3);
    let topo = tree.topology();
    let field = |k: f64| {
        let mut u = FaceChannel::new("velocity", topo, 0.0);
        u.fill(topo, |axis, p| {
            ((p.x * 1.7 * k + p.y * p.z) * (axis as f64 + 0.3)).sin() as f32
        });
        u
    };
    let bits = |c: &FaceChannel| -> Vec<u32> {
        (0..topo.num_levels())
            .flat_map(|l| c.level(l).iter().flatten().map(|v| v.to_bits()))
            .collect()
    };
    let opts = ExtrapolateOptions::default();
    let known0 = known_faces(&tree, "phi").unwrap();
    let (mut a, mut b) = (field(1.0), field(-0.6));
    let (mut ka, mut kb) = (known0.clone(), known0.clone());
    let sa = extrapolate_faces(topo, &mut a, &mut ka, &opts).unwrap();
    extrapolate_faces(topo, &mut b, &mut kb, &opts).unwrap();
    let (mut c, mut d) = (field(1.0), field(-0.6));
    let mut kc = known0.clone();
    let sc = extrapolate_faces_many(topo, &mut [&mut c, &mut d], &mut kc, &opts).unwrap();
    assert!(sa.filled > 0 && sa.layers > 1, "{sa:?}");
    assert_eq!(sa, sc);
    assert!(bits(&a) == bits(&c), "the first field differs");
    assert!(bits(&b) == bits(&d), "the second field differs");
    assert!(bits(&ka) == bits(&kc), "the known flags differ");
    assert!(
        bits(&a) != bits(&b),
        "the two fields must differ for the test to mean anything"
    );
    // No field, or more than MAX_FIELDS, is a named error.
    let mut k = known0.clone();
    let e = extrapolate_faces_many(topo, &mut [], &mut k, &opts).unwrap_err();
    assert!(
        matches!(
            e,
            FlipError::BadParameter {
                name: "velocities",
                ..
            }
        ),
        "{e}"
    );
    let mut many: Vec<FaceChannel> = (0..=MAX_FIELDS).map(|i| field(i as f64)).collect();
    let mut refs: Vec<&mut FaceChannel> = many.iter_mut().collect();
    let e = extrapolate_faces_many(topo, &mut refs, &mut k, &opts).unwrap_err();
    assert!(e.to_string().contains("velocities"), "{e}");
}

#[test]
fn bad_inputs_are_errors_naming_the_problem() {
    let tree = jump_tree();
    let topo = tree.topology();
    let other = uniform();
    let mut known = known_faces(&tree, "phi").unwrap();
    let mut u = FaceChannel::new("velocity", topo, 0.0);
    let e =
        extrapolate_faces(topo, &mut u, &mut known, &ExtrapolateOptions { layers: 0 }).unwrap_err();
    assert!(
        matches!(e, FlipError::BadParameter { name: "layers", .. }),
        "{e}"
    );
    assert!(e.to_string().contains("layers"));
    let mut wrong = FaceChannel::new("velocity", other.topology(), 0.0);
    let e = extrapolate_faces(topo, &mut wrong, &mut known, &ExtrapolateOptions::default())
        .unwrap_err();
    assert!(
        matches!(&e, FlipError::FaceChannelMismatch { channel, .. } if channel == "velocity"),
        "{e}"
    );
    assert!(e.to_string().contains("`velocity`"), "{e}");
    let mut wrong_known = known_faces(&other, "phi").unwrap();
    let e = extrapolate_faces(
        topo,
        &mut u,
        &mut wrong_known,
        &ExtrapolateOptions::default(),
    )
    .unwrap_err();
    assert!(
        matches!(&e, FlipError::FaceChannelMismatch { channel, .. } if channel == "known"),
        "{e}"
    );
    let e = known_faces(&tree, "liquid").unwrap_err();
    assert_eq!(
        e,
        FlipError::Tree(TreeError::NoSuchChannel {
            name: "liquid".into()
        })
    );
    assert!(e.to_string().contains("liquid"), "{e}");
    let mut t2 = jump_tree();
    t2.add_channel(ChannelSpec::new(
        "flags",
        0u8,
        Restriction::Max,
        Interp::Injection,
    ))
    .unwrap();
    let e = known_faces(&t2, "flags").unwrap_err();
    assert!(
        matches!(e, FlipError::Tree(TreeError::WrongType { .. })),
        "{e}"
    );
    // The inputs were left alone by the failed calls.
    assert!(u.level(1).iter().flatten().all(|&v| v == 0.0));
}

/// The layers, the coarse fallbacks and the restrictions read owned faces only (the
/// extrapolation refreshes the mirror planes once, at its end): garbage in the incoming mirror
/// planes of the velocity (a huge value) and of the flags (flipped) changes no bit of the
/// result, on a tree with jumps.
#[test]
fn incoming_mirror_planes_are_never_read() {
    let tree = sphere_tree(3);
    let topo = tree.topology();
    let opts = ExtrapolateOptions::default();
    let known0 = known_faces(&tree, "phi").unwrap();
    let mut u0 = FaceChannel::new("velocity", topo, 0.0);
    u0.fill(topo, |axis, p| {
        ((p.x * 1.3 - p.y * p.z) * (axis as f64 + 0.7)).cos() as f32
    });
    let bits = |c: &FaceChannel| -> Vec<u32> {
        (0..topo.num_levels())
            .flat_map(|l| c.level(l).iter().flatten().map(|v| v.to_bits()))
            .collect()
    };
    let (mut a, mut ka) = (u0.clone(), known0.clone());
    let sa = extrapolate_faces(topo, &mut a, &mut ka, &opts).unwrap();
    let (mut b, mut kb) = (u0.clone(), known0.clone());
    let mut spoiled = 0;
    for l in 0..topo.num_levels() {
        for id in topo.level_tiles(l) {
            for i in 0..FACE_BLOCK {
                let (axis, c) = face_local(i);
                if c[axis] == 5 && !owns_upper(topo, id, axis).unwrap() {
                    b.block_mut(id).unwrap()[i] = 1e30;
                    let k = &mut kb.block_mut(id).unwrap()[i];
                    *k = 1.0 - *k;
                    spoiled += 1;
                }
            }
        }
    }
    let sb = extrapolate_faces(topo, &mut b, &mut kb, &opts).unwrap();
    assert!(spoiled > 1000, "{spoiled}");
    assert!(sa.filled > 0 && sa.layers > 1, "{sa:?}");
    assert_eq!(sa, sb);
    assert!(bits(&a) == bits(&b), "the velocities differ");
    assert!(bits(&ka) == bits(&kb), "the known flags differ");
}
