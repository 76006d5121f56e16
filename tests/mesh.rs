//! Surface extraction: watertightness, orientation, volume and vertex accuracy on band trees,
//! crack-freedom across resolution jumps, thread-count independence, typed errors.

use floe::io::TriMesh;
use floe::math::{DVec3, I64Vec3, Interp};
use floe::mesh::{extract_surface, MeshError, MeshOptions};
use floe::tree::{ChannelSpec, Restriction, TileTree, TreeError, TreeSpec};
use std::collections::HashMap;

const C: DVec3 = DVec3::splat(2.5);

/// A 3-level tree over [0, 5]³ refined where `refine(centre, size)` holds, filled with `sdf`.
fn band_tree(
    sdf: impl Fn(DVec3) -> f64 + Sync,
    refine: impl Fn(DVec3, f64, u8) -> bool + Sync,
) -> TileTree {
    let spec = TreeSpec::new(DVec3::ZERO, 1.0, 3).unwrap();
    let mut tree = TileTree::build(spec, &[I64Vec3::ZERO], |v| {
        refine(v.centre, v.size, v.level)
    })
    .unwrap();
    tree.add_channel(ChannelSpec::new(
        "phi",
        3.0f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    tree.fill(|p| sdf(p) as f32, "phi").unwrap();
    tree
}

fn sphere(r: f64) -> impl Fn(DVec3) -> f64 + Sync + Copy {
    move |p| (p - C).length() - r
}

fn banded(sdf: impl Fn(DVec3) -> f64 + Sync) -> impl Fn(DVec3, f64, u8) -> bool + Sync {
    move |c, s, _| sdf(c).abs() < 2.5 * s
}

fn mesh(tree: &TileTree) -> TriMesh {
    extract_surface(tree, "phi", &MeshOptions::default()).unwrap()
}

/// Every undirected edge in exactly two triangles, every directed edge once, no triangle with
/// repeated indices, all indices in range.
fn assert_watertight(m: &TriMesh) {
    assert!(!m.triangles.is_empty());
    let mut directed: HashMap<(u32, u32), u32> = HashMap::new();
    for t in &m.triangles {
        assert!(
            t[0] != t[1] && t[1] != t[2] && t[0] != t[2],
            "degenerate {t:?}"
        );
        for i in 0..3 {
            let (a, b) = (t[i], t[(i + 1) % 3]);
            assert!((a as usize) < m.positions.len() && (b as usize) < m.positions.len());
            *directed.entry((a, b)).or_default() += 1;
        }
    }
    for (&(a, b), &n) in &directed {
        assert_eq!(
            n, 1,
            "directed edge {a}->{b} appears {n} times (orientation)"
        );
        assert_eq!(
            directed.get(&(b, a)).copied().unwrap_or(0),
            1,
            "edge {a}-{b} is a boundary (crack)"
        );
    }
}

/// Enclosed volume by the divergence theorem (positive for outward orientation).
fn volume(m: &TriMesh) -> f64 {
    m.triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| m.positions[i as usize].as_dvec3() - C);
            a.dot(b.cross(c)) / 6.0
        })
        .sum()
}

#[test]
fn sphere_is_watertight_oriented_accurate() {
    let r = 1.3;
    let tree = band_tree(sphere(r), banded(sphere(r)));
    let m = mesh(&tree);
    assert_watertight(&m);
    let exact = 4.0 / 3.0 * std::f64::consts::PI * r * r * r;
    let v = volume(&m);
    assert!((v - exact).abs() < 0.01 * exact, "volume {v} vs {exact}");
    let h = 1.0 / 25.0;
    for p in &m.positions {
        let d = sphere(r)(p.as_dvec3()).abs();
        assert!(d < h, "vertex {p} is {d} from the sphere");
    }
    // Normals along +∇φ: radial, outward.
    let n = m.normals.as_ref().unwrap();
    assert_eq!(n.len(), m.positions.len());
    for (p, n) in m.positions.iter().zip(n) {
        let radial = (p.as_dvec3() - C).normalize();
        assert!(radial.dot(n.as_dvec3()) > 0.99, "normal {n} at {p}");
    }
    // Only cells near the surface: vertices ~ surface area / h², far fewer than the box.
    assert!(m.positions.len() < 12 * (4.0 * std::f64::consts::PI * r * r / (h * h)) as usize);
}

#[test]
fn box_and_torus_are_watertight() {
    let bx = |p: DVec3| {
        let q = (p - C).abs() - DVec3::new(1.1, 0.7, 0.9);
        q.max(DVec3::ZERO).length() + q.max_element().min(0.0)
    };
    let m = mesh(&band_tree(bx, banded(bx)));
    assert_watertight(&m);
    let exact = 8.0 * 1.1 * 0.7 * 0.9;
    assert!((volume(&m) - exact).abs() < 0.02 * exact, "{}", volume(&m));

    let torus = |p: DVec3| {
        let q = p - C;
        let a = (q.x * q.x + q.y * q.y).sqrt() - 1.2;
        (a * a + q.z * q.z).sqrt() - 0.45
    };
    let m = mesh(&band_tree(torus, banded(torus)));
    assert_watertight(&m);
    let exact = 2.0 * std::f64::consts::PI.powi(2) * 1.2 * 0.45 * 0.45;
    assert!((volume(&m) - exact).abs() < 0.02 * exact, "{}", volume(&m));
}

#[test]
fn resolution_jump_across_the_surface_stays_watertight() {
    let r = 1.3;
    let s = sphere(r);
    // Finest level only on the half x < 2.5; the other half's surface lies in level-1 leaves.
    let tree = band_tree(s, move |c, size, level| {
        s(c).abs() < 2.5 * size && (level == 0 || c.x < 2.5)
    });
    assert!(tree.topology().tiles_at(2) > 0);
    let m = mesh(&tree);
    assert_watertight(&m);
    let exact = 4.0 / 3.0 * std::f64::consts::PI * r * r * r;
    assert!((volume(&m) - exact).abs() < 0.02 * exact, "{}", volume(&m));
    let xs: Vec<f32> = m.positions.iter().map(|p| p.x).collect();
    assert!(xs.iter().any(|&x| x > 3.5) && xs.iter().any(|&x| x < 1.5));

    // A shape larger than the band in one region: a big sphere cut by the domain edge region
    // where only level 0/1 exist, small band elsewhere.
    let big = sphere(2.1);
    let tree = band_tree(big, move |c, size, level| {
        big(c).abs() < 2.5 * size && (level == 0 || c.z < 2.0)
    });
    assert_watertight(&mesh(&tree));
}

#[test]
fn identical_at_one_and_two_threads() {
    let r = 1.3;
    let s = sphere(r);
    let tree = band_tree(s, move |c, size, level| {
        s(c).abs() < 2.5 * size && (level == 0 || c.y < 2.7)
    });
    let run = |n: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
            .install(|| mesh(&tree))
    };
    let (a, b) = (run(1), run(2));
    assert!(!a.triangles.is_empty());
    assert_eq!(a, b);
}

#[test]
fn bad_input_gives_typed_errors() {
    let tree = band_tree(sphere(1.0), banded(sphere(1.0)));
    let o = MeshOptions::default();
    assert!(matches!(
        extract_surface(&tree, "nope", &o),
        Err(MeshError::Tree(TreeError::NoSuchChannel { .. }))
    ));
    let mut t2 = band_tree(sphere(1.0), banded(sphere(1.0)));
    t2.add_channel(ChannelSpec::new(
        "v",
        floe::math::Vec3::ZERO,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    assert!(matches!(
        extract_surface(&t2, "v", &o),
        Err(MeshError::Tree(TreeError::WrongType { .. }))
    ));
    let bad = MeshOptions { iso: f32::NAN, ..o };
    assert!(matches!(
        extract_surface(&tree, "phi", &bad),
        Err(MeshError::BadParameter { name: "iso", .. })
    ));
}

#[test]
fn no_zero_crossing_gives_an_empty_mesh() {
    let tree = band_tree(|_| 0.5, banded(sphere(1.0)));
    let m = mesh(&tree);
    assert!(m.triangles.is_empty() && m.positions.is_empty());
    // Same tree, an iso value that is crossed nowhere either side.
    let m = extract_surface(
        &tree,
        "phi",
        &MeshOptions {
            iso: -1.0,
            normals: false,
        },
    )
    .unwrap();
    assert!(m.triangles.is_empty() && m.normals.is_none());
}
