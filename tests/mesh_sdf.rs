//! Triangle mesh → signed distance on the tile tree: a cube mesh against the analytic box, a
//! cube with a face removed (non-watertight), an icosphere against the sphere, bad input,
//! and thread-count independence. Every check runs over every voxel of every level.
//! `cargo test --release --test mesh_sdf -- --nocapture` prints the measured errors.

use std::sync::Arc;

use floe::io::TriMesh;
use floe::levelset::{
    collider_tree, sample_mesh_sdf, Collider, DQuat, LevelSetError, MeshSdf, Motion, Primitive,
    Transform, EXACT_VOXELS, FAR_RELATIVE,
};
use floe::math::{voxel_local, DVec3, I64Vec3, Vec3};
use floe::tree::{TileTree, TreeSpec};

/// The 12 outward triangles of the box `-half..half`, without the two of face `skip` (0..6:
/// −z, +z, −y, +y, −x, +x), if given.
fn box_mesh(half: Vec3, skip: Option<usize>) -> (Vec<Vec3>, Vec<[u32; 3]>) {
    let p: Vec<Vec3> = (0..8)
        .map(|i| {
            let s = Vec3::new((i & 1) as f32, (i >> 1 & 1) as f32, (i >> 2 & 1) as f32);
            (2.0 * s - Vec3::ONE) * half
        })
        .collect();
    let quads = [
        [0, 2, 3, 1],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 6, 7, 3],
        [0, 4, 6, 2],
        [1, 3, 7, 5],
    ];
    let mut t = Vec::new();
    for (f, q) in quads.iter().enumerate() {
        if Some(f) != skip {
            t.push([q[0], q[1], q[2]]);
            t.push([q[0], q[2], q[3]]);
        }
    }
    (p, t)
}

/// A 3-level tree over `-2..2`³ (h0 = 0.2, finest 8 mm) refined in a band of `band` voxels
/// around the collider, with its distance in `sdf`.
fn band_tree(c: &Collider, band: f64) -> TileTree {
    let spec = TreeSpec::new(DVec3::ZERO, 0.2, 3).unwrap();
    let mut roots = Vec::new();
    for z in -2..2 {
        for y in -2..2 {
            for x in -2..2 {
                roots.push(I64Vec3::new(x, y, z));
            }
        }
    }
    collider_tree(spec, &roots, c, 0.0, band, "sdf").unwrap()
}

/// Calls `f(level, voxel centre, stored value)` for every voxel of every level.
fn each_voxel(tree: &TileTree, mut f: impl FnMut(u8, DVec3, f32)) {
    let topo = tree.topology();
    let spec = *tree.spec();
    let ch = tree.channel::<f32>("sdf").unwrap();
    for l in 0..spec.levels {
        for (id, block) in topo.level_tiles(l).zip(ch.level(l)) {
            let o = topo.tile_origin_voxel(id).unwrap();
            for (v, &x) in block.iter().enumerate() {
                f(l, spec.voxel_centre(l, o + voxel_local(v)), x);
            }
        }
    }
}

/// Checks a stored distance `d` at level `l` against `exact` (allowing `tol`): equal within
/// the exact band, a lower bound within `FAR_RELATIVE` beyond it. Returns whether the voxel is
/// in the exact band.
fn check(tree: &TileTree, l: u8, x: DVec3, d: f32, exact: f64, tol: f64) -> bool {
    let band = (1.0 - FAR_RELATIVE) * EXACT_VOXELS * tree.spec().voxel_size(l);
    let d = d as f64;
    if exact.abs() + tol <= band {
        assert!((d - exact).abs() <= tol, "level {l} at {x}: {d} vs {exact}");
        true
    } else {
        assert!(
            d.abs() <= exact.abs() + tol && d.abs() >= (1.0 - FAR_RELATIVE) * exact.abs() - tol,
            "level {l} at {x}: {d} vs {exact} (beyond the exact band)"
        );
        false
    }
}

fn placed(shape: Primitive, base: Transform) -> Collider {
    Collider {
        shape,
        motion: Motion::fixed(base),
    }
}

fn placement() -> Transform {
    Transform {
        translation: DVec3::new(0.07, -0.03, 0.11),
        rotation: DQuat::from_euler(glam::EulerRot::XYZ, 0.3, -0.5, 0.9),
        scale: 1.25,
    }
}

#[test]
fn cube_mesh_matches_the_analytic_box() {
    let half = Vec3::new(0.5, 0.3, 0.4);
    let (p, t) = box_mesh(half, None);
    let mesh = Arc::new(MeshSdf::new(&p, &t).unwrap());
    let base = placement();
    let c = placed(Primitive::Mesh(mesh), base);
    let exact = placed(
        Primitive::Box {
            half: half.as_dvec3(),
        },
        base,
    );
    let tree = band_tree(&c, 1.5);
    let finest = tree.spec().voxel_size(2);
    let (mut worst, mut worst_near, mut n, mut near) = (0f64, 0f64, 0, 0);
    each_voxel(&tree, |l, x, d| {
        let e = exact.distance(x, 0.0);
        let err = (d as f64 - e).abs();
        // f32 storage: a relative error of a few ulps.
        if check(&tree, l, x, d, e, 1e-6 * (1.0 + e.abs())) {
            worst = worst.max(err);
        }
        if e.abs() > 1e-6 {
            assert_eq!(d < 0.0, e < 0.0, "sign at {x}: {d} vs {e}");
        }
        if e.abs() < finest {
            worst_near = worst_near.max(err);
            near += 1;
        }
        n += 1;
    });
    assert!(near > 10_000, "{near} voxels near the surface");
    println!(
        "cube mesh vs box: {n} voxels, max |error| in the exact band {worst:.2e} m; {near} voxels within 1 finest \
         voxels of the surface: max |error| {:.2e} finest voxels",
        worst_near / finest
    );
}

#[test]
fn cube_with_a_hole_still_has_an_inside() {
    let half = Vec3::new(0.5, 0.5, 0.5);
    // The +x face is missing: the mesh is open.
    let (p, t) = box_mesh(half, Some(5));
    let mesh = Arc::new(MeshSdf::new(&p, &t).unwrap());
    assert!((mesh.winding_number(DVec3::ZERO) - 5.0 / 6.0).abs() < 1e-6);
    let c = placed(Primitive::Mesh(mesh), Transform::default());
    let closed = placed(
        Primitive::Box {
            half: half.as_dvec3(),
        },
        Transform::default(),
    );
    let tree = band_tree(&c, 1.0);
    let finest = tree.spec().voxel_size(2);
    let (mut n, mut wrong, mut worst_far_side) = (0, 0, 0f64);
    let mut closest_wrong = f64::INFINITY;
    each_voxel(&tree, |l, x, d| {
        let e = closed.distance(x, 0.0);
        n += 1;
        if (d < 0.0) != (e < 0.0) && e.abs() > 1e-6 {
            wrong += 1;
            closest_wrong = closest_wrong.min(e.abs());
        }
        // On the closed side the nearest point of the box is on a face the mesh still has.
        if x.x < 0.0 && check(&tree, l, x, d, e, 1e-6) {
            worst_far_side = worst_far_side.max((d as f64 - e).abs());
        }
    });
    println!(
        "open cube: {n} voxels, {wrong} with the wrong sign (nearest {closest_wrong:.2e} m from \
         the box); closed side max |error| {worst_far_side:.2e} m"
    );
    // The winding number is exactly ½ on the missing face and crosses it there, so the sign
    // is that of the closed box everywhere (up to the far-field error right at the surface).
    assert!(
        wrong == 0 || closest_wrong < 0.05 * finest,
        "{wrong} wrong signs"
    );
    assert!(worst_far_side < 1e-6, "{worst_far_side}");
    // The sign may flip away from the surface: no Lipschitz bound, so advection and
    // reseeding never skip a mesh's distance test on one.
    assert_eq!(c.lipschitz(), None);
}

#[test]
fn icosphere_matches_the_sphere_within_its_facet_gap() {
    let r = 0.7f32;
    let ico = TriMesh::icosphere(r, 4);
    let (p, t) = (ico.positions, ico.triangles);
    assert_eq!(t.len(), 5120);
    // The mesh lies between the sphere and the sphere shrunk by `gap` (the deepest facet
    // point): distance functions of sets this close differ by at most `gap`.
    let gap = t
        .iter()
        .map(|&[a, b, c]| {
            let (a, b, c) = (
                p[a as usize].as_dvec3(),
                p[b as usize].as_dvec3(),
                p[c as usize].as_dvec3(),
            );
            r as f64 - (b - a).cross(c - a).normalize().dot(a).abs()
        })
        .fold(0f64, f64::max);
    let mesh = Arc::new(MeshSdf::new(&p, &t).unwrap());
    let base = Transform {
        translation: DVec3::new(0.05, 0.1, -0.08),
        rotation: DQuat::from_rotation_y(0.4),
        scale: 1.1,
    };
    let c = placed(Primitive::Mesh(mesh), base);
    let sphere = placed(Primitive::Sphere { radius: r as f64 }, base);
    let tree = band_tree(&c, 1.0);
    let finest = tree.spec().voxel_size(2);
    let bound = base.scale * gap + 1e-5;
    let (mut worst, mut near, mut worst_near) = (0f64, 0, 0f64);
    each_voxel(&tree, |l, x, d| {
        let e = sphere.distance(x, 0.0);
        let err = (d as f64 - e).abs();
        if check(&tree, l, x, d, e, bound) {
            worst = worst.max(err);
        }
        if e.abs() > bound {
            assert_eq!(d < 0.0, e < 0.0, "sign at {x}");
        }
        if e.abs() < finest {
            near += 1;
            worst_near = worst_near.max(err);
        }
    });
    println!(
        "icosphere (5120 triangles) vs sphere: facet gap {:.3} finest voxels; max |error| \
         {:.3} finest voxels in the exact band, {:.3} within 1 voxel of the surface ({near} voxels)",
        bound / finest,
        worst / finest,
        worst_near / finest
    );
}

#[test]
fn bad_meshes_are_errors() {
    let (p, t) = box_mesh(Vec3::ONE, None);
    let e = MeshSdf::new(&p, &[]).unwrap_err();
    assert!(e.to_string().contains("no triangles"), "{e}");
    let e = MeshSdf::new(&p, &[[0, 1, 9]]).unwrap_err();
    assert!(
        matches!(&e, LevelSetError::BadParameter { name: "triangles", why } if why.contains("vertex 9")),
        "{e}"
    );
    let mut inf = p.clone();
    inf[2].z = f32::INFINITY;
    let e = MeshSdf::new(&inf, &t).unwrap_err();
    assert!(e.to_string().contains("vertex 2"), "{e}");
    let mesh = MeshSdf::new(&p, &t).unwrap();
    let spec = TreeSpec::new(DVec3::ZERO, 0.2, 1).unwrap();
    let mut tree = TileTree::new(spec, &[I64Vec3::ZERO]).unwrap();
    let flat = Transform {
        scale: 0.0,
        ..Transform::default()
    };
    let e = sample_mesh_sdf(&mut tree, "sdf", &mesh, &flat).unwrap_err();
    assert!(e.to_string().contains("scale"), "{e}");
    // A channel of another type is a tree error, not a panic.
    tree.add_channel(floe::tree::ChannelSpec::new(
        "v",
        Vec3::ZERO,
        floe::tree::Restriction::Mean,
        floe::math::Interp::Linear,
    ))
    .unwrap();
    assert!(matches!(
        sample_mesh_sdf(&mut tree, "v", &mesh, &Transform::default()),
        Err(LevelSetError::Tree(_))
    ));
}

#[test]
fn same_values_at_one_and_two_threads() {
    let ico = TriMesh::icosphere(0.3, 3);
    let (p, t) = (ico.positions, ico.triangles);
    let mesh = Arc::new(MeshSdf::new(&p, &t).unwrap());
    let c = placed(Primitive::Mesh(mesh), placement());
    let run = |threads| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let tree = band_tree(&c, 1.0);
            let mut bits = Vec::new();
            each_voxel(&tree, |_, _, d| bits.push(d.to_bits()));
            bits
        })
    };
    let (one, two) = (run(1), run(2));
    assert!(one.len() > 50_000, "{}", one.len());
    assert!(one == two, "values differ between 1 and 2 threads");
}
