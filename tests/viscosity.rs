//! Implicit viscosity on the tile tree (`floe::pde::viscosity`): analytic steady flows on
//! uniform and adaptive trees, the traction-free free surface, stability at very high
//! viscosity, symmetry and positive definiteness, the μ = 0 shortcut, determinism and bad input.

use floe::math::{DVec3, I64Vec3, Interp};
use floe::pde::viscosity::{
    solve_viscosity, SolidBoundary, Viscosity, ViscosityParams, ViscosityPreconditioner,
    ViscositySystem,
};
use floe::pde::PdeError;
use floe::tree::face::{face_index, FaceChannel};
use floe::tree::{ChannelSpec, Restriction, TileTree, TreeSpec};

const RHO: f64 = 1000.0;

fn add(tree: &mut TileTree, name: &str, f: impl Fn(DVec3) -> f32 + Sync) {
    tree.add_channel(ChannelSpec::new(
        name,
        1.0f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    tree.fill(f, name).unwrap();
}

fn boxes(nx: i64, ny: i64, nz: i64) -> Vec<I64Vec3> {
    let mut r = Vec::new();
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                r.push(I64Vec3::new(x, y, z));
            }
        }
    }
    r
}

/// Calls `f(level, centre, u)` for every x face with leaves on both sides at its level.
fn for_each_leaf_x_face(tree: &TileTree, u: &FaceChannel, mut f: impl FnMut(u8, DVec3, f64)) {
    let topo = tree.topology();
    for l in 0..topo.num_levels() {
        for id in topo.level_tiles(l) {
            let mask = topo.child_mask(id).unwrap();
            let o = topo.tile_origin_voxel(id).unwrap();
            for v in 0..125usize {
                if mask >> v & 1 == 1 {
                    continue;
                }
                let c = floe::math::voxel_local(v);
                let g = o + c;
                let p = floe::tree::face::face_centre(topo.spec(), l, 0, g);
                let lower = g - I64Vec3::X;
                let tc = floe::math::floor_div3(lower, 5);
                let Some(t) = topo.find_tile(l, tc) else {
                    continue;
                };
                let lc = lower - tc * 5;
                let lv = floe::math::voxel_index(lc.x, lc.y, lc.z);
                if topo.child_mask(t).unwrap() >> lv & 1 == 1 {
                    continue;
                }
                f(
                    l,
                    p,
                    u.block(id).unwrap()[face_index(0, c.x, c.y, c.z)] as f64,
                );
            }
        }
    }
}

/// Max over the leaf x faces whose centre satisfies `pick` of |u − exact| (and the count).
fn max_error(
    tree: &TileTree,
    u: &FaceChannel,
    pick: impl Fn(DVec3) -> bool,
    exact: impl Fn(DVec3) -> f64,
) -> (f64, usize) {
    let (mut err, mut n) = (0.0f64, 0);
    for_each_leaf_x_face(tree, u, |_, p, got| {
        if pick(p) {
            err = err.max((got - exact(p)).abs());
            n += 1;
        }
    });
    (err, n)
}

/// Plane Poiseuille flow along x between no-slip plates at y = 0.03 and y = 0.13 (H = 0.1 m,
/// the plates' surfaces through a row of face centres), driven by a body acceleration g; the
/// channel ends (x ≤ 0.04 and x ≥ 0.56) are solids moving with the analytic profile, so the
/// middle must build the parabola through the discrete shear operator alone. `refine`:
/// level-1 voxels (h = 0.004) over the upper part of the channel (y > 0.06, a jump plane at
/// 0.3 H across the high-shear region) and the middle x range (jump planes across the flow),
/// one coarse voxel deep in z (jump planes in z).
fn poiseuille(refine: bool) -> (f64, usize) {
    let h0 = 0.02;
    let spec = TreeSpec::new(DVec3::ZERO, h0, 2).unwrap();
    let mut tree = TileTree::build(spec, &boxes(6, 2, 1), |v| {
        refine
            && v.level == 0
            && v.coord.y >= 3
            && v.coord.y <= 7
            && v.coord.x >= 5
            && v.coord.x < 25
            && v.coord.z == 2
    })
    .unwrap();
    let (y0, y1, mu, g) = (0.03, 0.13, 1.0, 1.0);
    let exact = move |p: DVec3| {
        let y = p.y.clamp(y0, y1);
        RHO * g * (y - y0) * (y1 - y) / (2.0 * mu)
    };
    let (x0, x1) = (0.04, 0.56);
    add(&mut tree, "phi", |_| -1.0);
    add(&mut tree, "solid", move |p| {
        (p.y - y0).min(y1 - p.y).min(p.x - x0).min(x1 - p.x) as f32
    });
    let topo = tree.topology();
    let mut wall = FaceChannel::new("wall", topo, 0.0);
    wall.fill(
        topo,
        |axis, p| if axis == 0 { exact(p) as f32 } else { 0.0 },
    );
    let mut u = FaceChannel::new("u", topo, 0.0);
    let mut params = ViscosityParams::new(50.0, RHO, Viscosity::Constant(mu), "phi");
    params.solid = Some(SolidBoundary {
        phi: "solid",
        velocity: Some(&wall),
    });
    params.rel_tol = 1e-9;
    // Steps far beyond the viscous time scale: the multigrid's regime.
    params.preconditioner = ViscosityPreconditioner::Amg;
    for _ in 0..4 {
        // Body force, explicitly: u* = u + Δt g on the x faces.
        for l in 0..topo.num_levels() {
            for b in u.level_mut(l) {
                for v in &mut b[..150] {
                    *v += (params.dt * g) as f32;
                }
            }
        }
        let r = solve_viscosity(&tree, &mut u, &params).unwrap();
        assert!(r.solved && r.relative_residual <= 1e-9, "{r:?}");
    }
    let u_max = RHO * g * (y1 - y0).powi(2) / (8.0 * mu);
    if refine {
        print_rows(&tree, &u, exact, u_max);
    }
    let (err, n) = max_error(
        &tree,
        &u,
        |p| (p.x - 0.3).abs() < 0.1 && p.y > y0 && p.y < y1 && (p.z - 0.05).abs() < 0.03,
        exact,
    );
    (err / u_max, n)
}

/// Prints the error range (of u_max) per level, row (y) and z range (below, in and above the
/// refined z slab) over the checked x faces.
fn print_rows(tree: &TileTree, u: &FaceChannel, exact: impl Fn(DVec3) -> f64, u_max: f64) {
    use std::collections::BTreeMap;
    let mut m: BTreeMap<(u8, i64, i64), (f64, f64, usize)> = BTreeMap::new();
    for_each_leaf_x_face(tree, u, |l, p, got| {
        if !((p.x - 0.3).abs() < 0.1 && p.y > 0.03 && p.y < 0.13 && (p.z - 0.05).abs() < 0.03) {
            return;
        }
        let e = (got - exact(p)) / u_max;
        let zc = if p.z < 0.04 {
            0
        } else if p.z < 0.06 {
            1
        } else {
            2
        };
        let key = (l, (p.y * 1e4).round() as i64, zc);
        let ent = m
            .entry(key)
            .or_insert((f64::INFINITY, f64::NEG_INFINITY, 0));
        ent.0 = ent.0.min(e);
        ent.1 = ent.1.max(e);
        ent.2 += 1;
    });
    for ((l, y, zc), (lo, hi, n)) in m {
        println!(
            "L{l} y={:.4} z{zc}: err [{:+.3}%, {:+.3}%] n={n}",
            y as f64 * 1e-4,
            lo * 100.0,
            hi * 100.0
        );
    }
}

#[test]
fn plane_poiseuille_uniform_matches_parabola() {
    let (rel, n) = poiseuille(false);
    println!(
        "uniform Poiseuille: max error {:.2e} of u_max over {n} faces",
        rel
    );
    assert!(n > 20, "only {n} faces checked");
    assert!(rel < 0.02, "relative error {rel}");
}

#[test]
fn plane_poiseuille_across_resolution_jumps_matches_parabola() {
    let (rel, n) = poiseuille(true);
    println!(
        "adaptive Poiseuille: max error {:.3}% of u_max over {n} faces",
        rel * 100.0
    );
    assert!(n > 200, "only {n} faces checked");
    // Measured 1.15% (the first fine row above the jump; docs/viscosity.md). It was 2.6%
    // while transition edges at the upper wall compared the wall's coarse face with a mean
    // of liquid and solid fine faces.
    assert!(rel < 0.02, "relative error {rel}");
}

/// A film on an incline: no-slip floor at y = 0.03, free surface at y = 0.14 (air above),
/// gravity along the slope g sinθ = 1 m/s²: u(y) = (ρ g sinθ / μ)(h y − y²/2) with y from the
/// floor and h = 0.11. The traction-free surface is what makes the profile flat at the top.
#[test]
fn film_on_incline_has_traction_free_surface() {
    let h0 = 0.01;
    let spec = TreeSpec::new(DVec3::ZERO, h0, 1).unwrap();
    let mut tree = TileTree::build(spec, &boxes(6, 4, 1), |_| false).unwrap();
    let (y0, ys, mu, g) = (0.015, 0.12, 2.0, 1.0);
    let film = ys - y0;
    let exact = move |p: DVec3| {
        let y = (p.y - y0).clamp(0.0, film);
        RHO * g / mu * (film * y - 0.5 * y * y)
    };
    let (x0, x1) = (0.02, 0.28);
    add(&mut tree, "phi", move |p| (p.y - ys) as f32);
    add(&mut tree, "solid", move |p| {
        (p.y - y0).min(p.x - x0).min(x1 - p.x) as f32
    });
    let topo = tree.topology();
    let mut wall = FaceChannel::new("wall", topo, 0.0);
    wall.fill(
        topo,
        |axis, p| if axis == 0 { exact(p) as f32 } else { 0.0 },
    );
    let mut u = FaceChannel::new("u", topo, 0.0);
    let mut params = ViscosityParams::new(100.0, RHO, Viscosity::Constant(mu), "phi");
    params.solid = Some(SolidBoundary {
        phi: "solid",
        velocity: Some(&wall),
    });
    params.rel_tol = 1e-9;
    // Steps far beyond the viscous time scale: the multigrid's regime.
    params.preconditioner = ViscosityPreconditioner::Amg;
    for _ in 0..4 {
        for b in u.level_mut(0) {
            for v in &mut b[..150] {
                *v += (params.dt * g) as f32;
            }
        }
        solve_viscosity(&tree, &mut u, &params).unwrap();
    }
    let u_top = exact(DVec3::new(0.0, ys, 0.0));
    let (err, n) = max_error(
        &tree,
        &u,
        |p| (p.x - 0.15).abs() < 0.05 && p.y > y0 && p.y < ys,
        exact,
    );
    assert!(n > 50, "only {n} faces checked");
    println!(
        "film: max error {:.2e} of the surface speed over {n} faces",
        err / u_top
    );
    assert!(err / u_top < 0.02, "relative error {}", err / u_top);
}

/// A blob of liquid on a tree refined over half of it (jumps through the liquid), φ < 0 inside
/// a sphere.
fn blob_tree() -> TileTree {
    let spec = TreeSpec::new(DVec3::ZERO, 0.1, 2).unwrap();
    let mut tree = TileTree::build(spec, &boxes(2, 2, 2), |v| {
        v.level == 0 && v.centre.x > 0.5 && (v.centre - DVec3::splat(0.5)).length() < 0.45
    })
    .unwrap();
    add(&mut tree, "phi", |p| {
        ((p - DVec3::splat(0.5)).length() - 0.3) as f32
    });
    tree
}

/// Largest |u| over the faces inside the liquid sphere.
fn max_abs(tree: &TileTree, u: &FaceChannel) -> f64 {
    let topo = tree.topology();
    let mut m = 0.0f64;
    for l in 0..topo.num_levels() {
        for id in topo.level_tiles(l) {
            let o = topo.tile_origin_voxel(id).unwrap();
            for i in 0..450 {
                let (axis, c) = floe::tree::face::face_local(i);
                let p = floe::tree::face::face_centre(topo.spec(), l, axis, o + c);
                if (p - DVec3::splat(0.5)).length() < 0.3 {
                    m = m.max((u.block(id).unwrap()[i] as f64).abs());
                }
            }
        }
    }
    m
}

#[test]
fn rigid_rotation_of_a_blob_is_not_slowed_across_jumps() {
    let tree = blob_tree();
    let topo = tree.topology();
    let omega = 2.0;
    let rotation = |axis: usize, p: DVec3| -> f32 {
        match axis {
            0 => (-omega * (p.y - 0.5)) as f32,
            1 => (omega * (p.x - 0.5)) as f32,
            _ => 0.0,
        }
    };
    let shear = |axis: usize, p: DVec3| -> f32 {
        if axis == 0 {
            (omega * (p.y - 0.5)) as f32
        } else {
            0.0
        }
    };
    let params = ViscosityParams::new(0.1, RHO, Viscosity::Constant(5.0), "phi");
    let change = |f: &(dyn Fn(usize, DVec3) -> f32 + Sync)| {
        let mut u = FaceChannel::new("u", topo, 0.0);
        u.fill(topo, f);
        u.restrict(topo);
        let before = u.clone();
        let r = solve_viscosity(&tree, &mut u, &params).unwrap();
        assert!(r.unknowns > 5000, "{r:?}");
        // Largest change at the liquid faces (liquid on a side: |p − c| < 0.3 + h).
        let mut d = 0.0f64;
        for l in 0..topo.num_levels() {
            let h = topo.voxel_size(l);
            for id in topo.level_tiles(l) {
                let o = topo.tile_origin_voxel(id).unwrap();
                for i in 0..450 {
                    let (axis, c) = floe::tree::face::face_local(i);
                    let p = floe::tree::face::face_centre(topo.spec(), l, axis, o + c);
                    if (p - DVec3::splat(0.5)).length() < 0.3 - h {
                        let a = u.block(id).unwrap()[i] as f64;
                        let b = before.block(id).unwrap()[i] as f64;
                        d = d.max((a - b).abs());
                    }
                }
            }
        }
        d / (omega * 0.3)
    };
    let rigid = change(&rotation);
    let sheared = change(&shear);
    println!("rigid rotation changed by {rigid:.2e}, shear by {sheared:.2e} of the speed");
    assert!(rigid < 1e-4, "rigid rotation changed by {rigid}");
    // The same blob in shear is damped: the check above can fail.
    assert!(sheared > 1e-2, "shear changed by only {sheared}");
}

#[test]
fn very_high_viscosity_at_one_step_per_frame_is_stable_and_dissipative() {
    let tree = blob_tree();
    let topo = tree.topology();
    let mut u = FaceChannel::new("u", topo, 0.0);
    u.fill(topo, |axis, p| {
        let s = (p.x * 31.0 + p.y * 17.0 + p.z * 7.0 + axis as f64 * 3.0).sin();
        (s + (p.y * 12.0).cos()) as f32
    });
    u.restrict(topo);
    let start = max_abs(&tree, &u);
    // 1e4 × water's viscosity at 24 steps per second.
    let params = ViscosityParams::new(1.0 / 24.0, RHO, Viscosity::Constant(1e4 * 1e-3), "phi");
    let mut last = f64::INFINITY;
    let mut first = 0.0;
    for step in 0..8 {
        let r = solve_viscosity(&tree, &mut u, &params).unwrap();
        assert!(r.solved && r.relative_residual <= 1e-6);
        assert!(
            r.kinetic_energy_after < r.kinetic_energy_before,
            "step {step}: {r:?}"
        );
        assert!(
            r.kinetic_energy_before <= last * (1.0 + 1e-5),
            "step {step}: energy rose from {last} to {}",
            r.kinetic_energy_before
        );
        if step == 0 {
            first = r.kinetic_energy_before;
        }
        last = r.kinetic_energy_after;
        let m = max_abs(&tree, &u);
        println!("step {step}: max |u| {m:.4} (start {start:.4}), energy {last:.4e}");
        assert!(m <= start * 1.0001, "velocity grew from {start} to {m}");
    }
    assert!(last < 0.5 * first, "energy {first} -> {last}");
}

/// Assembled on an adaptive tree with a free surface and a solid floor.
fn small_system() -> (TileTree, FaceChannel) {
    let spec = TreeSpec::new(DVec3::ZERO, 0.1, 2).unwrap();
    let mut tree = TileTree::build(spec, &boxes(1, 1, 1), |v| {
        v.level == 0 && v.coord.x == 2 && v.coord.y == 1 && v.coord.z == 2
    })
    .unwrap();
    add(&mut tree, "phi", |p| {
        ((p - DVec3::new(0.25, 0.2, 0.25)).length() - 0.2) as f32
    });
    add(&mut tree, "solid", |p| (p.y - 0.08) as f32);
    add(&mut tree, "mu", |p| (1.0 + 3.0 * p.x) as f32);
    let mut u = FaceChannel::new("u", tree.topology(), 0.0);
    u.fill(tree.topology(), |axis, p| {
        (p.x + 2.0 * p.y - p.z + axis as f64) as f32
    });
    (tree, u)
}

#[test]
fn assembled_matrix_is_symmetric_positive_definite() {
    let (tree, u) = small_system();
    let mut params = ViscosityParams::new(1.0 / 24.0, RHO, Viscosity::Channel("mu"), "phi");
    params.solid = Some(SolidBoundary {
        phi: "solid",
        velocity: None,
    });
    let sys = ViscositySystem::assemble(&tree, &u, &params)
        .unwrap()
        .unwrap();
    let a = sys.matrix();
    let n = a.num_rows();
    assert!(n > 300 && n < 2500, "{n} unknowns");
    assert!(a.is_symmetric(0.0), "not exactly symmetric");
    // Dense Cholesky: every pivot positive.
    let mut d = a.to_dense();
    for k in 0..n {
        let p = d[k * n + k];
        assert!(p > 0.0, "pivot {k} = {p}");
        let s = p.sqrt();
        for i in k..n {
            d[i * n + k] /= s;
        }
        for j in k + 1..n {
            let f = d[j * n + k];
            if f != 0.0 {
                for i in j..n {
                    d[i * n + j] -= d[i * n + k] * f;
                }
            }
        }
    }
}

/// Where resolution is uniform the rows are the standard stress-tensor stencil
/// (ρh³ + 8Δtμh on the diagonal; −2Δtμh along the axis, −Δtμh across, ±Δtμh to the four
/// crossing components of each neighbouring edge).
#[test]
fn uniform_rows_equal_the_stress_tensor_stencil() {
    let spec = TreeSpec::new(DVec3::ZERO, 0.1, 1).unwrap();
    let mut tree = TileTree::build(spec, &boxes(2, 2, 2), |_| false).unwrap();
    add(&mut tree, "phi", |_| -1.0);
    let u = FaceChannel::new("u", tree.topology(), 0.0);
    let (dt, mu, h) = (0.5, 3.0, 0.1);
    let sys = ViscositySystem::assemble(
        &tree,
        &u,
        &ViscosityParams::new(dt, RHO, Viscosity::Constant(mu), "phi"),
    )
    .unwrap()
    .unwrap();
    let a = sys.matrix();
    let (rp, _, vals) = a.to_csr();
    let s = dt * mu * h;
    let diag = RHO * h * h * h + 8.0 * s;
    let mut expect = vec![diag, -2.0 * s, -2.0 * s];
    expect.extend([-s; 4]);
    expect.extend([s; 4]);
    expect.extend([-s; 4]);
    expect.sort_by(|a, b| a.partial_cmp(b).unwrap());
    // Every face at least two voxels inside the 10³ domain.
    let topo = tree.topology();
    let mut matched = 0;
    for id in topo.level_tiles(0) {
        let o = topo.tile_origin_voxel(id).unwrap();
        for slot in 0..450 {
            let (axis, c) = floe::tree::face::face_local(slot);
            let g = o + c;
            let inside = (0..3).all(|d| {
                let (min, max) = if d == axis { (2, 8) } else { (2, 7) };
                g[d] >= min && g[d] <= max
            });
            let Some(r) = sys.unknown(id, slot) else {
                continue;
            };
            if !inside {
                continue;
            }
            let mut row: Vec<f64> = vals[rp[r]..rp[r + 1]].to_vec();
            row.sort_by(|a, b| a.partial_cmp(b).unwrap());
            assert_eq!(row.len(), expect.len(), "face {g} axis {axis}: {row:?}");
            for (x, e) in row.iter().zip(&expect) {
                assert!(
                    (x - e).abs() <= 1e-5 * diag,
                    "face {g}: {row:?} vs {expect:?}"
                );
            }
            matched += 1;
        }
    }
    assert!(matched > 300, "only {matched} interior rows");
}

#[test]
fn zero_viscosity_returns_without_solving() {
    let (mut tree, mut u) = small_system();
    let before = u.clone();
    let r = solve_viscosity(
        &tree,
        &mut u,
        &ViscosityParams::new(0.1, RHO, Viscosity::Constant(0.0), "phi"),
    )
    .unwrap();
    assert!(!r.solved && r.unknowns == 0 && r.iterations == 0);
    add(&mut tree, "zero", |_| 0.0);
    let r = solve_viscosity(
        &tree,
        &mut u,
        &ViscosityParams::new(0.1, RHO, Viscosity::Channel("zero"), "phi"),
    )
    .unwrap();
    assert!(!r.solved);
    for l in 0..tree.topology().num_levels() {
        assert_eq!(u.level(l), before.level(l));
    }
    // The same call with μ > 0 does solve.
    let r = solve_viscosity(
        &tree,
        &mut u,
        &ViscosityParams::new(0.1, RHO, Viscosity::Constant(1.0), "phi"),
    )
    .unwrap();
    assert!(r.solved && r.unknowns > 0 && r.iterations > 0);
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let (tree, u0) = small_system();
    let mut params = ViscosityParams::new(1.0 / 24.0, RHO, Viscosity::Channel("mu"), "phi");
    params.solid = Some(SolidBoundary {
        phi: "solid",
        velocity: None,
    });
    let run = |threads: usize, pre: ViscosityPreconditioner| {
        let mut p = params;
        p.preconditioner = pre;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut u = u0.clone();
            let r = solve_viscosity(&tree, &mut u, &p).unwrap();
            (u, r.iterations)
        })
    };
    for pre in [
        ViscosityPreconditioner::Amg,
        ViscosityPreconditioner::Jacobi,
    ] {
        let (a, ia) = run(1, pre);
        let (b, ib) = run(2, pre);
        assert_eq!(ia, ib);
        for l in 0..tree.topology().num_levels() {
            for (x, y) in a.level(l).iter().zip(b.level(l)) {
                for (p, q) in x.iter().zip(y.iter()) {
                    assert_eq!(p.to_bits(), q.to_bits());
                }
            }
        }
    }
}

#[test]
fn bad_input_is_a_typed_error() {
    let (mut tree, mut u) = small_system();
    let ok = ViscosityParams::new(0.1, RHO, Viscosity::Constant(1.0), "phi");
    let err = |tree: &TileTree, u: &mut FaceChannel, p: &ViscosityParams| {
        solve_viscosity(tree, u, p).unwrap_err()
    };
    let mut p = ok;
    p.dt = 0.0;
    assert!(matches!(
        err(&tree, &mut u, &p),
        PdeError::BadParameter { name: "dt", .. }
    ));
    p = ok;
    p.density = f64::NAN;
    assert!(matches!(
        err(&tree, &mut u, &p),
        PdeError::BadParameter {
            name: "density",
            ..
        }
    ));
    p = ok;
    p.viscosity = Viscosity::Constant(-1.0);
    assert!(matches!(
        err(&tree, &mut u, &p),
        PdeError::BadParameter {
            name: "viscosity",
            ..
        }
    ));
    p = ok;
    p.liquid_phi = "nope";
    assert!(matches!(err(&tree, &mut u, &p), PdeError::Tree(_)));
    // A negative viscosity in a channel names the channel, tile and voxel.
    add(&mut tree, "bad_mu", |p| if p.x > 0.3 { -2.0 } else { 1.0 });
    p = ok;
    p.viscosity = Viscosity::Channel("bad_mu");
    let e = err(&tree, &mut u, &p);
    assert!(
        matches!(&e, PdeError::OutOfRange { channel, .. } if channel == "bad_mu"),
        "{e}"
    );
    assert!(e.to_string().contains("bad_mu"));
    // A face channel of another topology.
    let other = TileTree::build(*tree.spec(), &boxes(2, 1, 1), |_| false).unwrap();
    let mut w = FaceChannel::new("w", other.topology(), 0.0);
    assert!(matches!(
        err(&tree, &mut w, &ok),
        PdeError::TopologyMismatch { .. }
    ));
    // NaN at a liquid face.
    let mut bad = u.clone();
    bad.level_mut(0)[0].iter_mut().for_each(|v| *v = f32::NAN);
    let e = err(&tree, &mut bad, &ok);
    assert!(
        matches!(&e, PdeError::NonFinite { channel, value, .. } if channel == "u" && value.is_nan()),
        "{e}"
    );
    // An iteration cap too small surfaces the solver's error.
    p = ok;
    p.max_iter = 1;
    p.rel_tol = 1e-12;
    p.preconditioner = ViscosityPreconditioner::Jacobi;
    let e = err(&tree, &mut u, &p);
    assert!(
        matches!(
            e,
            PdeError::Solver {
                system: "viscosity",
                error: floe::sparse::SparseError::NotConverged { iterations: 1, .. },
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().starts_with("viscosity solve with"), "{e}");
}
