//! Pressure projection on the tile tree (issue 7, pressure half): convergence against an
//! analytic Poisson solution on a sphere (uniform and across jumps), symmetry and definiteness
//! of the assembled matrices, divergence after projection with a moving collider, hydrostatic
//! tanks (also across jumps, and where jumps meet solid walls), thread-count independence and
//! bad input.
//! Run with `cargo test --release --test pressure -- --nocapture` to see the tables.

use floe::math::{DVec3, I64Vec3, Interp};
use floe::pde::{
    project, FaceKind, PdeError, PressureOptions, PressurePreconditioner, PressureProblem,
    PressureSystem,
};
use floe::sparse::SparseError;
use floe::tree::face::FaceChannel;
use floe::tree::{Accessor, ChannelSpec, Restriction, TileTree, TreeSpec, VoxelInfo};

fn roots(n: [i64; 3]) -> Vec<I64Vec3> {
    let mut r = Vec::new();
    for z in 0..n[2] {
        for y in 0..n[1] {
            for x in 0..n[0] {
                r.push(I64Vec3::new(x, y, z));
            }
        }
    }
    r
}

/// A tree over `n` level-0 tiles of voxel size `h0` from `origin`, refined by `refine`, with
/// an f32 channel "phi" = `phi(p)` and optionally "solid" = `solid(p)`.
fn tree(
    origin: DVec3,
    h0: f64,
    levels: u8,
    n: [i64; 3],
    refine: impl Fn(&VoxelInfo) -> bool + Sync,
    phi: impl Fn(DVec3) -> f64 + Sync,
    solid: Option<&(dyn Fn(DVec3) -> f64 + Sync)>,
) -> TileTree {
    let spec = TreeSpec::new(origin, h0, levels).unwrap();
    let mut t = TileTree::build(spec, &roots(n), refine).unwrap();
    t.add_channel(ChannelSpec::new(
        "phi",
        1.0f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    t.fill(|p| phi(p) as f32, "phi").unwrap();
    if let Some(s) = solid {
        t.add_channel(ChannelSpec::new(
            "solid",
            1.0f32,
            Restriction::Mean,
            Interp::Linear,
        ))
        .unwrap();
        t.fill(|p| s(p) as f32, "solid").unwrap();
    }
    t
}

fn problem<'a>(t: &'a TileTree, solid: bool, us: Option<&'a FaceChannel>) -> PressureProblem<'a> {
    PressureProblem {
        tree: t,
        liquid_phi: "phi",
        solid_phi: solid.then_some("solid"),
        solid_velocity: us,
        density: 1000.0,
        dt: 0.01,
        expansion: 0.0,
        expansion_channel: None,
        initial_pressure: None,
    }
}

// ---------------------------------------------------------------------------------------
// Convergence

const R: f64 = 0.8;
const A: f64 = 0.8;
const B: f64 = 0.4;

/// p = (R² − r²) exp(a x + b y): zero on the sphere, not radially symmetric.
fn exact(p: DVec3) -> f64 {
    (R * R - p.length_squared()) * (A * p.x + B * p.y).exp()
}

fn exact_grad(p: DVec3) -> DVec3 {
    let q = (A * p.x + B * p.y).exp();
    let s = R * R - p.length_squared();
    DVec3::new(
        q * (-2.0 * p.x + s * A),
        q * (-2.0 * p.y + s * B),
        q * (-2.0 * p.z),
    )
}

fn exact_laplacian(p: DVec3) -> f64 {
    let q = (A * p.x + B * p.y).exp();
    let s = R * R - p.length_squared();
    q * (-6.0 - 4.0 * (A * p.x + B * p.y) + s * (A * A + B * B))
}

#[derive(Debug, Clone, Copy)]
struct Errors {
    h: f64,
    unknowns: usize,
    p_inf: f64,
    p_l1: f64,
    g_inf: f64,
    g_l1: f64,
    g_jump_inf: f64,
    /// Jump faces farther than two coarse voxels from the sphere.
    g_jump_inner: f64,
}

/// Solves A p = −∇²p_exact V with the ghost-fluid Dirichlet condition on the sphere.
fn poisson_errors(t: &TileTree, jump_interpolation: bool) -> Errors {
    let opts = PressureOptions {
        rel_tol: 1e-10,
        jump_interpolation,
        ..PressureOptions::default()
    };
    let sys = PressureSystem::assemble(&problem(t, false, None), &opts).unwrap();
    let topo = t.topology();
    let part = sys.partition();
    let spec = topo.spec();
    let centres: Vec<(DVec3, u8)> = (0..part.len())
        .map(|i| {
            let (tile, v) = part.voxel(i).unwrap();
            let g = topo.tile_origin_voxel(tile).unwrap() + floe::math::voxel_local(v as usize);
            (spec.voxel_centre(tile.level, g), tile.level)
        })
        .collect();
    let rhs: Vec<f64> = centres
        .iter()
        .zip(sys.volumes())
        .map(|((c, _), v)| -exact_laplacian(*c) * v)
        .collect();
    let (p, _) = sys.solve(&rhs, &opts).unwrap();
    let (mut p_inf, mut p_l1, mut vol) = (0.0f64, 0.0, 0.0);
    for (i, (c, _)) in centres.iter().enumerate() {
        let e = (p[i] - exact(*c)).abs();
        p_inf = p_inf.max(e);
        p_l1 += e * sys.volumes()[i];
        vol += sys.volumes()[i];
    }
    let g = sys.face_gradient(&p).unwrap();
    let (mut g_inf, mut g_l1, mut g_w) = (0.0f64, 0.0, 0.0);
    let (mut g_jump_inf, mut g_jump_inner) = (0.0f64, 0.0f64);
    for (f, row) in sys.faces().iter().enumerate() {
        if row.kind != FaceKind::Liquid {
            continue;
        }
        let e = (g[f] - exact_grad(row.centre(topo))[row.axis()]).abs();
        g_inf = g_inf.max(e);
        let w = row.area / row.coefficient;
        g_l1 += e * w;
        g_w += w;
        let h = topo.voxel_size(row.tile.level);
        if (row.coefficient * h - 1.0).abs() > 1e-9 {
            g_jump_inf = g_jump_inf.max(e);
            if sphere_phi(row.centre(topo)) < -2.0 * topo.voxel_size(0) {
                g_jump_inner = g_jump_inner.max(e);
            }
        }
    }
    let finest = (0..topo.num_levels())
        .rev()
        .find(|&l| centres.iter().any(|c| c.1 == l))
        .unwrap();
    Errors {
        h: topo.voxel_size(finest),
        unknowns: part.len(),
        p_inf,
        p_l1: p_l1 / vol,
        g_inf,
        g_l1: g_l1 / g_w,
        g_jump_inf,
        g_jump_inner,
    }
}

fn order(e0: f64, e1: f64, h0: f64, h1: f64) -> f64 {
    (e0 / e1).ln() / (h0 / h1).ln()
}

fn print_table(name: &str, rows: &[Errors]) {
    println!(
        "{name}: h, unknowns, |e_p|inf, |e_p|1, |e_grad|inf, |e_grad|1, |e_grad|inf at jump faces"
    );
    for (i, e) in rows.iter().enumerate() {
        let o = |f: fn(&Errors) -> f64| {
            if i == 0 {
                String::new()
            } else {
                format!(" ({:.2})", order(f(&rows[i - 1]), f(e), rows[i - 1].h, e.h))
            }
        };
        println!(
            "  h {:.4} n {:7} p_inf {:.3e}{} p_l1 {:.3e}{} g_inf {:.3e}{} g_l1 {:.3e}{} g_jump {:.3e}{} g_jump_inner {:.3e}{}",
            e.h,
            e.unknowns,
            e.p_inf,
            o(|e| e.p_inf),
            e.p_l1,
            o(|e| e.p_l1),
            e.g_inf,
            o(|e| e.g_inf),
            e.g_l1,
            o(|e| e.g_l1),
            e.g_jump_inf,
            o(|e| e.g_jump_inf),
            e.g_jump_inner,
            o(|e| e.g_jump_inner),
        );
    }
}

fn sphere_phi(p: DVec3) -> f64 {
    p.length() - R
}

#[test]
fn poisson_on_a_sphere_converges_uniform_and_across_jumps() {
    let origin = DVec3::splat(-1.0);
    // Uniform: one level, N = 20, 30, 40 voxels across [-1, 1]³.
    let uniform: Vec<Errors> = [4i64, 6, 8]
        .iter()
        .map(|&n| {
            let t = tree(
                origin,
                2.0 / (5 * n) as f64,
                1,
                [n; 3],
                |_| false,
                sphere_phi,
                None,
            );
            poisson_errors(&t, true)
        })
        .collect();
    print_table("uniform", &uniform);
    // Adaptive: level 0 at N = 20, 30, 40, refined 5x in the box x > 0.2, |y|, |z| < 0.2
    // (bounds on grid lines of all three resolutions), so jump planes cut the liquid and the
    // sphere where the gradient is largest. Also with the plain Losasso coupling, to compare.
    let adaptive_tree = |n: i64| {
        tree(
            origin,
            2.0 / (5 * n) as f64,
            2,
            [n; 3],
            |v| {
                v.level == 0 && v.centre.x > 0.2 && v.centre.y.abs() < 0.2 && v.centre.z.abs() < 0.2
            },
            sphere_phi,
            None,
        )
    };
    let adaptive: Vec<Errors> = [4i64, 6, 8]
        .iter()
        .map(|&n| poisson_errors(&adaptive_tree(n), true))
        .collect();
    print_table("adaptive", &adaptive);
    let losasso: Vec<Errors> = [4i64, 6, 8]
        .iter()
        .map(|&n| poisson_errors(&adaptive_tree(n), false))
        .collect();
    print_table("adaptive, plain Losasso coupling", &losasso);
    assert!(losasso[2].g_jump_inner > 2.0 * adaptive[2].g_jump_inner);
    let rate = |rows: &[Errors], f: fn(&Errors) -> f64| {
        order(f(&rows[0]), f(&rows[2]), rows[0].h, rows[2].h)
    };
    // Measured (docs/numerical-methods.md): uniform p 1.83, grad L1 1.67; adaptive p 1.64,
    // grad L1 1.74, grad L-inf 1.23 (it sits where the jump planes meet the sphere), grad at
    // jump faces 0.97, away from the surface 0.79. Asserted with a margin.
    assert!(rate(&uniform, |e| e.p_inf) > 1.7, "uniform p order");
    assert!(rate(&uniform, |e| e.g_l1) > 1.4, "uniform grad L1 order");
    assert!(rate(&adaptive, |e| e.p_inf) > 1.3, "adaptive p order");
    assert!(rate(&adaptive, |e| e.g_l1) > 1.4, "adaptive grad L1 order");
    assert!(
        rate(&adaptive, |e| e.g_inf) > 0.9,
        "adaptive grad L-inf order"
    );
    assert!(
        rate(&adaptive, |e| e.g_jump_inf) > 0.8,
        "adaptive grad order at jumps"
    );
    assert!(
        rate(&adaptive, |e| e.g_jump_inner) > 0.6,
        "adaptive grad order at jumps away from the surface"
    );
    for rows in [&uniform, &adaptive] {
        for w in rows.windows(2) {
            assert!(w[1].p_inf < w[0].p_inf && w[1].g_l1 < w[0].g_l1, "{w:?}");
        }
    }
    assert!(uniform[2].g_inf < uniform[0].g_inf);
    // Where the jump planes meet the free surface: the gradient converges in L-inf, row by row.
    for w in adaptive.windows(2) {
        assert!(
            w[1].g_inf < w[0].g_inf && w[1].g_jump_inf < w[0].g_jump_inf,
            "{w:?}"
        );
    }
    assert!(adaptive[2].g_jump_inner < adaptive[1].g_jump_inner);
    assert!(adaptive[1].g_jump_inner < adaptive[0].g_jump_inner);
}

// ---------------------------------------------------------------------------------------
// Matrix properties

/// Dense Cholesky: the smallest pivot (> 0 iff the matrix is positive definite).
fn min_cholesky_pivot(a: &[f64], n: usize) -> f64 {
    let mut l = a.to_vec();
    let mut min = f64::INFINITY;
    for j in 0..n {
        let mut d = l[j * n + j];
        for k in 0..j {
            d -= l[j * n + k] * l[j * n + k];
        }
        min = min.min(d);
        if d <= 0.0 {
            return d;
        }
        let d = d.sqrt();
        l[j * n + j] = d;
        for i in j + 1..n {
            let mut v = l[i * n + j];
            for k in 0..j {
                v -= l[i * n + k] * l[j * n + k];
            }
            l[i * n + j] = v / d;
        }
    }
    min
}

#[test]
fn matrices_are_symmetric_positive_definite_and_seven_point_where_uniform() {
    // A 2-level tree (one refined corner), a free surface crossing the jump, a solid sphere
    // cutting faces.
    let h0 = 0.1;
    let solid = |p: DVec3| (p - DVec3::new(0.35, 0.3, 0.2)).length() - 0.1;
    let t = tree(
        DVec3::ZERO,
        h0,
        2,
        [1, 1, 1],
        |v| v.level == 0 && v.centre.x < 0.25 && v.centre.y < 0.25,
        |p| p.z - 0.37 - 0.05 * p.x,
        Some(&solid),
    );
    let sys =
        PressureSystem::assemble(&problem(&t, true, None), &PressureOptions::default()).unwrap();
    let a = sys.matrix();
    let n = a.num_rows();
    assert!(n > 500 && n < 2500, "{n} unknowns");
    assert!(a.is_symmetric(1e-12));
    let dense = a.to_dense();
    let pivot = min_cholesky_pivot(&dense, n);
    println!(
        "{n} unknowns, {} non-zeros, smallest Cholesky pivot {pivot:e}",
        a.nnz()
    );
    assert!(pivot > 0.0);
    let kinds = |k| sys.faces().iter().filter(|f| f.kind == k).count();
    assert!(kinds(FaceKind::Surface) > 0 && kinds(FaceKind::Closed) > 0);
    assert!(sys
        .faces()
        .iter()
        .any(|f| f.fraction > 0.0 && f.fraction < 1.0));
    // Uniform region far from everything: the row is h (6 p_i − Σ p_j).
    let topo = t.topology();
    let part = sys.partition();
    let mut checked = 0;
    for i in 0..n {
        let (tile, v) = part.voxel(i).unwrap();
        if tile.level != 1 {
            continue;
        }
        let g = topo.tile_origin_voxel(tile).unwrap() + floe::math::voxel_local(v as usize);
        let c = topo.spec().voxel_centre(1, g);
        let h = topo.voxel_size(1);
        if c.x > 0.2 - 2.0 * h
            || c.y > 0.2 - 2.0 * h
            || c.x < 2.0 * h
            || c.y < 2.0 * h
            || c.z < 2.0 * h
            || c.z > 0.3
            || solid(c) < 0.2
        {
            continue;
        }
        let row: Vec<f64> = dense[i * n..(i + 1) * n]
            .iter()
            .copied()
            .filter(|&x| x != 0.0)
            .collect();
        assert_eq!(row.len(), 7, "row {i} at {c}");
        assert!(
            (a.get(i, i) - 6.0 * h).abs() < 1e-12,
            "{} at {c}",
            a.get(i, i)
        );
        assert_eq!(row.iter().filter(|&&x| (x + h).abs() < 1e-12).count(), 6);
        checked += 1;
    }
    assert!(checked > 50, "{checked} interior rows checked");
}

// ---------------------------------------------------------------------------------------
// Projection

/// A pool of depth 0.6 in [0, 1]² × [0, 1], 3 levels (0.2, 0.04, 0.008) refined near the
/// surface and around a sphere collider moving at `vs`; a swirl as initial velocity.
fn pool_with_collider(vs: DVec3) -> (TileTree, FaceChannel, FaceChannel) {
    let centre = DVec3::new(0.5, 0.5, 0.45);
    let solid = move |p: DVec3| (p - centre).length() - 0.12;
    let phi = |p: DVec3| p.z - 0.6;
    let t = tree(
        DVec3::ZERO,
        0.2,
        3,
        [1, 1, 1],
        move |v| {
            let band = 1.5 * v.size;
            (v.level == 0 && (v.centre.z - 0.6).abs() < band)
                || (v.level < 2 && solid(v.centre).abs() < band)
        },
        phi,
        Some(&solid),
    );
    let topo = t.topology();
    let mut u = FaceChannel::new("u", topo, 0.0);
    u.fill(topo, |axis, p| match axis {
        0 => (p.y - 0.5) as f32,
        1 => (0.5 - p.x + 0.3 * p.z) as f32,
        _ => (0.2 * p.x * p.y) as f32,
    });
    let mut us = FaceChannel::new("u_solid", topo, 0.0);
    us.fill(topo, |axis, _| vs[axis] as f32);
    (t, u, us)
}

#[test]
fn projection_is_divergence_free_at_every_level_with_a_moving_collider() {
    let (t, mut u, us) = pool_with_collider(DVec3::new(0.3, 0.0, 0.2));
    let topo = t.topology();
    assert_eq!(topo.num_levels(), 3);
    let opts = PressureOptions {
        rel_tol: 1e-9,
        ..PressureOptions::default()
    };
    let prob = problem(&t, true, Some(&us));
    let report = project(&prob, &mut u, &opts).unwrap();
    println!(
        "{} unknowns, {} faces, {} iterations, divergence {:.3e} -> {:.3e} 1/s",
        report.unknowns,
        report.faces,
        report.iterations,
        report.max_divergence_before,
        report.max_divergence_after
    );
    // The operator's own check, voxel by voxel and level by level.
    let sys = PressureSystem::assemble(&prob, &opts).unwrap();
    let div = sys.divergence(&u, Some(&us)).unwrap();
    let part = sys.partition();
    let mut per_level = [0.0f64; 3];
    let mut count = [0usize; 3];
    for (i, d) in div.iter().enumerate() {
        let l = part.voxel(i).unwrap().0.level as usize;
        per_level[l] = per_level[l].max(d.abs());
        count[l] += 1;
    }
    println!("max |div| per level {per_level:?} over {count:?} voxels");
    for l in 0..3 {
        assert!(count[l] > 0, "level {l} has liquid");
        assert!(
            per_level[l] < 1e-6 * report.max_divergence_before,
            "level {l}"
        );
    }
    // Independent check where nothing special happens: the plain finite-volume divergence
    // from the six face values of level-2 voxels whose neighbours are all liquid level-2 leaves
    // and whose faces are fully open.
    let spec = *topo.spec();
    let mut plain = 0.0f64;
    let mut checked = 0;
    for i in 0..part.len() {
        let (tile, v) = part.voxel(i).unwrap();
        if tile.level != 2 {
            continue;
        }
        let g = topo.tile_origin_voxel(tile).unwrap() + floe::math::voxel_local(v as usize);
        let c = spec.voxel_centre(2, g);
        let h = topo.voxel_size(2);
        let interior = (0..3).all(|a| {
            [-1i64, 1].iter().all(|&s| {
                let mut q = g;
                q[a] += s;
                topo.find_tile(2, floe::math::floor_div3(q, 5)).is_some()
            })
        });
        if !interior
            || c.z > 0.6 - 2.0 * h
            || (c - DVec3::new(0.5, 0.5, 0.45)).length() < 0.12 + 2.0 * h
        {
            continue;
        }
        let mut d = 0.0f64;
        for a in 0..3 {
            let mut gp = g;
            gp[a] += 1;
            d += (u.value(topo, 2, a, gp).unwrap() - u.value(topo, 2, a, g).unwrap()) as f64 / h;
        }
        plain = plain.max(d.abs());
        checked += 1;
    }
    println!("plain divergence over {checked} interior finest voxels: {plain:.3e}");
    assert!(checked > 1000);
    assert!(plain < 1e-4 * report.max_divergence_before);
    // The moving collider drives the flow: with u* = 0 the projection must produce motion.
    let (t2, _, us2) = pool_with_collider(DVec3::new(0.0, 0.0, 0.5));
    let mut still = FaceChannel::new("u", t2.topology(), 0.0);
    let r2 = project(&problem(&t2, true, Some(&us2)), &mut still, &opts).unwrap();
    assert!(
        r2.max_divergence_before > 1.0,
        "{}",
        r2.max_divergence_before
    );
    let sys2 = PressureSystem::assemble(&problem(&t2, true, Some(&us2)), &opts).unwrap();
    let moving = sys2
        .faces()
        .iter()
        .filter(|f| f.kind == FaceKind::Liquid && f.axis() == 2)
        .map(|f| still.block(f.tile).unwrap()[f.slot as usize].abs())
        .fold(0.0f32, f32::max);
    assert!(
        moving > 0.05,
        "liquid pushed by the rising sphere: {moving}"
    );
}

/// Every face value of `c` times `s`.
fn scaled(c: &FaceChannel, topo: &floe::tree::Topology, s: f32) -> FaceChannel {
    let mut c = c.clone();
    for l in 0..topo.num_levels() {
        c.level_mut(l)
            .iter_mut()
            .for_each(|b| b.iter_mut().for_each(|x| *x *= s));
    }
    c
}

/// Warm start (`initial_pressure`): started from the previous step's pressure, CG gives the
/// same projection in far fewer iterations. The previous step had dt = 0.01; this one has
/// dt = 0.015 and velocities 1.5 times as large, so the pressure in Pa is the same while the
/// unknown `p · dt / ρ` is 1.5 times larger: a guess not rescaled to this dt would start
/// off by a third. With `warm_start` off the channel is ignored.
#[test]
fn warm_start_gives_the_same_projection_in_fewer_iterations() {
    let (mut t, u, us) = pool_with_collider(DVec3::new(0.3, 0.0, 0.2));
    let opts = PressureOptions::default();
    let mut u1 = u.clone();
    let first = project(&problem(&t, true, Some(&us)), &mut u1, &opts).unwrap();
    t.add_channel(ChannelSpec::new(
        "p_prev",
        0.0f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    first
        .partition
        .scatter_into(&first.pressure, &mut t, "p_prev")
        .unwrap();
    let topo = t.topology();
    let (u2, us2) = (scaled(&u, topo, 1.5), scaled(&us, topo, 1.5));
    let mut prob = problem(&t, true, Some(&us2));
    prob.dt = 0.015;
    let mut cold_u = u2.clone();
    let cold = project(&prob, &mut cold_u, &opts).unwrap();
    prob.initial_pressure = Some("p_prev");
    let mut warm_u = u2.clone();
    let warm = project(&prob, &mut warm_u, &opts).unwrap();
    let mut off_u = u2.clone();
    let off_opts = PressureOptions {
        warm_start: false,
        ..opts
    };
    let off = project(&prob, &mut off_u, &off_opts).unwrap();
    let (mut diff, mut largest) = (0.0f64, 0.0f64);
    for l in 0..topo.num_levels() {
        for (a, b) in warm_u.level(l).iter().zip(cold_u.level(l)) {
            for (a, b) in a.iter().zip(b) {
                diff = diff.max((a - b).abs() as f64);
                largest = largest.max(b.abs() as f64);
            }
        }
    }
    println!(
        "warm start: {} iterations cold, {} warm, {} with warm_start off; |u_warm − u_cold| ≤ {diff:.2e} of |u| ≤ {largest:.2}; divergence after {:.2e} (before {:.2e})",
        cold.iterations, warm.iterations, off.iterations, warm.max_divergence_after, warm.max_divergence_before
    );
    assert!(
        2 * warm.iterations <= cold.iterations,
        "{} warm, {} cold",
        warm.iterations,
        cold.iterations
    );
    assert!(warm.max_divergence_after <= 1e-5 * warm.max_divergence_before);
    assert!(diff <= 1e-4 * largest, "{diff} of {largest}");
    // Off: the cold solve, bit for bit.
    assert_eq!(off.iterations, cold.iterations);
    assert_eq!(off.pressure, cold.pressure);
}

/// A per-voxel target divergence (`expansion_channel`, added to the uniform `expansion`) is
/// what every liquid voxel's divergence equals after the projection, at every level; a NaN in
/// it is named.
#[test]
fn per_voxel_expansion_is_met_at_every_level() {
    let (mut t, mut u, us) = pool_with_collider(DVec3::new(0.3, 0.0, 0.2));
    t.add_channel(ChannelSpec::new(
        "grow",
        0.0f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    let grow = |p: DVec3| if p.x < 0.5 { 2.0 } else { 0.0 };
    t.fill(|p| grow(p) as f32, "grow").unwrap();
    let opts = PressureOptions {
        rel_tol: 1e-10,
        ..PressureOptions::default()
    };
    let mut prob = problem(&t, true, Some(&us));
    prob.expansion = 0.5;
    prob.expansion_channel = Some("grow");
    let report = project(&prob, &mut u, &opts).unwrap();
    let sys = PressureSystem::assemble(&prob, &opts).unwrap();
    let div = sys.divergence(&u, Some(&us)).unwrap();
    let part = sys.partition();
    let spec = *t.topology().spec();
    let (mut worst, mut grown, mut plain) = (0.0f64, 0, 0);
    for (i, d) in div.iter().enumerate() {
        let (tile, v) = part.voxel(i).unwrap();
        let g = t.topology().tile_origin_voxel(tile).unwrap() + floe::math::voxel_local(v as usize);
        let c = spec.voxel_centre(tile.level, g);
        let want = 0.5 + grow(c);
        worst = worst.max((d - want).abs());
        if want > 1.0 {
            grown += 1;
        } else {
            plain += 1;
        }
    }
    println!(
        "per-voxel expansion: {grown} + {plain} voxels, worst |div − target| {worst:.3e} 1/s, report {:.3e}",
        report.max_divergence_after
    );
    assert!(grown > 100 && plain > 100);
    // The solver's tolerance is relative to the right-hand side (targets of 0.5-2.5 1/s).
    assert!(worst < 1e-4, "{worst}");
    assert!(report.max_divergence_after < 1e-4);
    // Without the channel the same voxels get the uniform target only: the channel matters.
    let mut u2 = pool_with_collider(DVec3::new(0.3, 0.0, 0.2)).1;
    prob.expansion_channel = None;
    project(&prob, &mut u2, &opts).unwrap();
    let d2 = sys.divergence(&u2, Some(&us)).unwrap();
    assert!(d2.iter().all(|d| (d - 0.5).abs() < 1e-4));
    // A NaN in the channel is named with its tile and voxel.
    let tile = floe::tree::TileId::new(0, 0);
    let leaf = (0..125u8)
        .find(|&v| {
            t.topology().child_mask(tile).unwrap() >> v & 1 == 0 && part.unknown(tile, v).is_some()
        })
        .unwrap();
    t.channel_mut::<f32>("grow")
        .unwrap()
        .block_mut(tile)
        .unwrap()[leaf as usize] = f32::NAN;
    let mut prob = problem(&t, true, Some(&us));
    prob.expansion_channel = Some("grow");
    match project(&prob, &mut u2, &opts).unwrap_err() {
        PdeError::NonFinite {
            channel,
            tile: bad,
            index,
            ..
        } => assert_eq!(
            (channel.as_str(), bad, index),
            ("grow", tile, leaf as usize)
        ),
        e => panic!("{e}"),
    }
    prob.expansion_channel = Some("missing");
    assert!(matches!(
        project(&prob, &mut u2, &opts).unwrap_err(),
        PdeError::Assembly(SparseError::Tree(
            floe::tree::TreeError::NoSuchChannel { .. }
        ))
    ));
}

/// Runs `steps` of gravity + projection on a still tank and returns the largest speed on the
/// faces that touch liquid.
fn tank_max_speed(t: &TileTree, steps: usize) -> f32 {
    let topo = t.topology();
    let mut u = FaceChannel::new("u", topo, 0.0);
    let prob = problem(t, false, None);
    let opts = PressureOptions {
        rel_tol: 1e-9,
        ..PressureOptions::default()
    };
    let sys = PressureSystem::assemble(&prob, &opts).unwrap();
    let dt = prob.dt as f32;
    for _ in 0..steps {
        for l in 0..topo.num_levels() {
            for b in u.level_mut(l) {
                for v in &mut b[300..450] {
                    *v -= 9.81 * dt;
                }
            }
        }
        project(&prob, &mut u, &opts).unwrap();
    }
    sys.faces()
        .iter()
        .filter(|f| f.kind != FaceKind::Closed)
        .map(|f| u.block(f.tile).unwrap()[f.slot as usize].abs())
        .fold(0.0, f32::max)
}

#[test]
fn hydrostatic_tanks_stay_still_also_across_jumps() {
    let surface = |p: DVec3| p.z - 0.273;
    // Uniform: 10 × 5 × 5 voxels of 0.1... a 1 × 0.5 × 0.5 m tank (the domain walls).
    let uniform = tree(DVec3::ZERO, 0.1, 2, [2, 1, 1], |_| false, surface, None);
    // Vertical jump: the left half refined 5× (the surface crosses the jump plane).
    let vertical = tree(
        DVec3::ZERO,
        0.1,
        2,
        [2, 1, 1],
        |v| v.level == 0 && v.centre.x < 0.5,
        surface,
        None,
    );
    // Horizontal jump: refined near the surface, coarse below (like the adaptive pool).
    let horizontal = tree(
        DVec3::ZERO,
        0.1,
        2,
        [2, 1, 1],
        |v| v.level == 0 && v.centre.z > 0.15,
        surface,
        None,
    );
    for (name, t) in [
        ("uniform", &uniform),
        ("vertical jump", &vertical),
        ("horizontal jump", &horizontal),
    ] {
        let speed = tank_max_speed(t, 100);
        println!("{name}: max speed after 100 steps {speed:.3e} m/s");
        assert!(speed < 1e-4, "{name}: {speed}");
    }
}

/// The liquid level set of a walled tank: the still surface at height `surface`, either
/// clipped to the box as the liquid step's `LIQUID` (positive inside the walls) or continued
/// through the walls (the free surface's distance everywhere, like `FREE_SURFACE`).
#[derive(Clone, Copy, Debug)]
enum TankPhi {
    Clipped,
    Continued,
}

/// Tank walls inside the tree, as in the liquid step: the box [0, 0.3] × [0, 0.3] × [0, 1] in a
/// tree over [−0.5, 1]³ (level-0 voxels of 0.1 m, so the walls lie on coarse voxel faces and the
/// coarse voxels outside them are allocated), "solid" = the distance into the box (negative in
/// the walls) and "phi" the still surface (see [`TankPhi`]). `refine` says which level-0 voxels
/// (by centre) are refined 5×; the refined region should reach one coarse voxel beyond the
/// walls, as the liquid step's does.
fn walled_tank(refine: impl Fn(DVec3) -> bool + Sync, surface: f64, phi: TankPhi) -> TileTree {
    let inside = |p: DVec3| {
        let d = [p.x, 0.3 - p.x, p.y, 0.3 - p.y, p.z, 1.0 - p.z];
        d.into_iter().fold(f64::INFINITY, f64::min)
    };
    tree(
        DVec3::splat(-0.5),
        0.1,
        2,
        [3, 3, 3],
        move |v| v.level == 0 && refine(v.centre),
        move |p| match phi {
            TankPhi::Clipped => (p.z - surface).max(-inside(p)),
            TankPhi::Continued => p.z - surface,
        },
        Some(&move |p: DVec3| inside(p)),
    )
}

/// Which level-0 voxels (by centre) are refined.
type Refinement = fn(DVec3) -> bool;

/// The three ways a jump meets the walls of [`walled_tank`]: a horizontal jump plane below the
/// surface (it meets the four walls; at the corner columns two of them), a vertical one through
/// the surface (it meets the floor and two walls), and one refined corner column (jump planes
/// of two normals meet each other, the floor and the walls).
fn wall_jumps() -> [(&'static str, Refinement); 3] {
    fn margin(p: DVec3) -> bool {
        p.x > -0.1 && p.x < 0.4 && p.y > -0.1 && p.y < 0.4 && p.z > -0.1
    }
    [
        ("horizontal jump", |p| margin(p) && p.z > 0.2 && p.z < 0.5),
        ("vertical jump", |p| margin(p) && p.x > 0.2 && p.z < 0.6),
        ("refined corner column", |p| {
            margin(p) && p.x > 0.2 && p.y > 0.2 && p.z < 0.6
        }),
    ]
}

/// Runs `steps` of gravity + projection in a walled tank (after checking that its matrix is
/// symmetric): the largest speed on the open faces that touch liquid after the first
/// projection and after the last, and the largest |divergence| (1/s) after any projection.
fn walled_tank_speeds(t: &TileTree, steps: usize) -> (f32, f32, f64) {
    let topo = t.topology();
    let mut u = FaceChannel::new("u", topo, 0.0);
    let prob = problem(t, true, None);
    let opts = PressureOptions {
        rel_tol: 1e-9,
        ..PressureOptions::default()
    };
    let sys = PressureSystem::assemble(&prob, &opts).unwrap();
    assert!(
        sys.matrix().is_symmetric(1e-12),
        "walled tank: A is not symmetric"
    );
    let max_speed = |u: &FaceChannel| {
        sys.faces()
            .iter()
            .filter(|f| f.kind != FaceKind::Closed)
            .map(|f| u.block(f.tile).unwrap()[f.slot as usize].abs())
            .fold(0.0, f32::max)
    };
    let dt = prob.dt as f32;
    let (mut first, mut div) = (0.0, 0.0f64);
    for step in 0..steps {
        for l in 0..topo.num_levels() {
            for b in u.level_mut(l) {
                for v in &mut b[300..450] {
                    *v -= 9.81 * dt;
                }
            }
        }
        let r = project(&prob, &mut u, &opts).unwrap();
        div = div.max(r.max_divergence_after);
        if step == 0 {
            first = max_speed(&u);
        }
    }
    (first, max_speed(&u), div)
}

/// Where a resolution jump meets two walls (the corner columns of a tank), the coarse side's
/// interpolated level set must not read the liquid level set inside the walls: clipped to the
/// box, as the liquid step's, it is positive there, and at the fine faces next to the corner the
/// interpolated point then reads "air" although it lies deep in the liquid. One projection of
/// still water (the first step of `graphs/deep_pool_drop.json` gave 11.7 m/s there).
#[test]
fn still_water_stays_still_where_a_jump_meets_two_walls() {
    // Surface heights at which the clipped level set is exact for the ghost fluid (at a fine
    // centre for the horizontal jump; the vertical jump's coarse surface voxels have their
    // liquid centre within half a coarse voxel of the surface), so only the corners matter.
    for ((name, refine), surface) in wall_jumps().into_iter().zip([0.33, 0.273, 0.273]) {
        let t = walled_tank(refine, surface, TankPhi::Clipped);
        let (speed, _, div) = walled_tank_speeds(&t, 1);
        println!(
            "walled tank, clipped level set, {name}: max speed after one projection \
             {speed:.3e} m/s, max |div| {div:.3e} 1/s"
        );
        assert!(speed < 1e-6, "{name}: {speed} m/s after one projection");
        assert!(div < 1e-5, "{name}: divergence {div} 1/s");
    }
}

/// Issue 7's hydrostatic criterion where the jumps meet the solid walls: 100 steps of still
/// water, the level set continued through the walls, surfaces at a fine voxel centre and
/// between two.
#[test]
fn hydrostatic_tanks_stay_still_where_jumps_meet_the_walls() {
    for (name, refine) in wall_jumps() {
        for surface in [0.33, 0.325] {
            let t = walled_tank(refine, surface, TankPhi::Continued);
            let (first, last, div) = walled_tank_speeds(&t, 100);
            println!(
                "walled tank, {name}, surface {surface} m: max speed after 1 step {first:.3e} \
                 m/s, after 100 steps {last:.3e} m/s, max |div| {div:.3e} 1/s"
            );
            assert!(
                last < 1e-4,
                "{name}, surface {surface}: {last} m/s after 100 steps"
            );
            assert!(
                div < 1e-5,
                "{name}, surface {surface}: divergence {div} 1/s"
            );
        }
    }
}

/// The open fraction of a face from 2×2 samples of the solid level set, as the assembly
/// defines it (`Ctx::fraction`), sampled here for every face.
fn sampled_fraction(t: &TileTree, row: &floe::pde::FaceRow) -> f64 {
    let topo = t.topology();
    let mut acc = Accessor::new(topo, t.channel::<f32>("solid").unwrap());
    let (centre, axis) = (row.centre(topo), row.axis());
    let h = topo.voxel_size(row.tile.level);
    let (b1, b2) = ((axis + 1) % 3, (axis + 2) % 3);
    let mut f = 0.0;
    for (s1, s2) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
        let mut p = centre;
        p[b1] += s1 * 0.25 * h;
        p[b2] += s2 * 0.25 * h;
        f += (0.5 + 2.0 * acc.sample(p, Interp::Linear) as f64 / h).clamp(0.0, 1.0);
    }
    f / 4.0
}

#[test]
fn open_fractions_are_the_sampled_ones_also_beside_jumps_and_walls() {
    // The assembly takes the faces far from every solid as fully open without sampling
    // (`SolidHalo`): every fraction must still be the sampled one, bit for bit, where a jump
    // meets a collider or the walls, and some must be partial.
    let mut trees = vec![pool_with_collider(DVec3::ZERO).0];
    for (_, refine) in wall_jumps() {
        trees.push(walled_tank(refine, 0.45, TankPhi::Clipped));
    }
    for (n, t) in trees.iter().enumerate() {
        let system =
            PressureSystem::assemble(&problem(t, true, None), &PressureOptions::default()).unwrap();
        let (mut open, mut partial) = (0, 0);
        for row in system.faces().iter().filter(|r| r.kind != FaceKind::Closed) {
            let f = sampled_fraction(t, row);
            assert_eq!(
                row.fraction.to_bits(),
                f.to_bits(),
                "tree {n}, face {row:?}"
            );
            if f == 1.0 {
                open += 1;
            } else {
                partial += 1;
            }
        }
        assert!(
            open > 100 && partial > 10,
            "tree {n}: {open} open, {partial} partial"
        );
    }
}

#[test]
fn results_are_bit_identical_on_one_and_two_threads() {
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let (t, mut u, us) = pool_with_collider(DVec3::new(0.3, -0.1, 0.2));
            let r = project(
                &problem(&t, true, Some(&us)),
                &mut u,
                &PressureOptions::default(),
            )
            .unwrap();
            let faces: Vec<u32> = (0..t.topology().num_levels())
                .flat_map(|l| {
                    u.level(l)
                        .iter()
                        .flat_map(|b| b.iter().map(|x| x.to_bits()))
                        .collect::<Vec<_>>()
                })
                .collect();
            let p: Vec<u32> = r.pressure.iter().map(|x| x.to_bits()).collect();
            (faces, p, r.iterations)
        })
    };
    let (f1, p1, i1) = run(1);
    let (f2, p2, i2) = run(2);
    assert_eq!(i1, i2);
    assert!(p1 == p2, "pressure differs between 1 and 2 threads");
    assert!(f1 == f2, "face velocities differ between 1 and 2 threads");
}

#[test]
fn bad_input_gives_typed_errors() {
    let (mut t, mut u, us) = pool_with_collider(DVec3::ZERO);
    let opts = PressureOptions::default();
    let err = |t: &TileTree, u: &mut FaceChannel, f: &dyn Fn(&mut PressureProblem)| {
        let mut p = problem(t, true, Some(&us));
        f(&mut p);
        project(&p, u, &opts).unwrap_err()
    };
    assert!(matches!(
        err(&t, &mut u, &|p| p.liquid_phi = "nope"),
        PdeError::Tree(floe::tree::TreeError::NoSuchChannel { .. })
    ));
    t.add_channel(ChannelSpec::new(
        "flags",
        0u8,
        Restriction::Max,
        Interp::Injection,
    ))
    .unwrap();
    assert!(matches!(
        err(&t, &mut u, &|p| p.solid_phi = Some("flags")),
        PdeError::Tree(floe::tree::TreeError::WrongType { .. })
    ));
    assert!(matches!(
        err(&t, &mut u, &|p| p.dt = 0.0),
        PdeError::BadParameter { name: "dt", .. }
    ));
    assert!(matches!(
        err(&t, &mut u, &|p| p.density = f64::NAN),
        PdeError::BadParameter {
            name: "density",
            ..
        }
    ));
    // A face channel of another topology.
    let other = tree(
        DVec3::ZERO,
        0.1,
        1,
        [1, 1, 1],
        |_| false,
        |p| p.z - 0.5,
        None,
    );
    let mut wrong = FaceChannel::new("w", other.topology(), 0.0);
    assert!(matches!(
        err(&t, &mut wrong, &|_| {}),
        PdeError::TopologyMismatch { .. }
    ));
    // NaN velocity on a liquid face, named by channel and tile.
    let mut nan = u.clone();
    for b in nan.level_mut(0) {
        b.fill(f32::NAN);
    }
    match err(&t, &mut nan, &|_| {}) {
        PdeError::NonFinite { channel, .. } => assert_eq!(channel, "u"),
        e => panic!("{e}"),
    }
    // Non-finite level set at a leaf voxel.
    let tile = floe::tree::TileId::new(0, 0);
    let leaf = (0..125u8)
        .find(|&v| t.topology().child_mask(tile).unwrap() >> v & 1 == 0)
        .unwrap();
    t.channel_mut::<f32>("phi")
        .unwrap()
        .block_mut(tile)
        .unwrap()[leaf as usize] = f32::INFINITY;
    match err(&t, &mut u, &|_| {}) {
        PdeError::NonFinite {
            channel,
            tile: bad,
            index,
            ..
        } => {
            assert_eq!((channel.as_str(), bad, index), ("phi", tile, leaf as usize));
        }
        e => panic!("{e}"),
    }
    t.channel_mut::<f32>("phi")
        .unwrap()
        .block_mut(tile)
        .unwrap()[leaf as usize] = 1.0;
    // Bad options and a solver that runs out of iterations.
    let p = problem(&t, true, Some(&us));
    let bad_theta = PressureOptions {
        theta_min: 0.0,
        ..opts
    };
    assert!(matches!(
        project(&p, &mut u, &bad_theta),
        Err(PdeError::BadParameter {
            name: "theta_min",
            ..
        })
    ));
    let capped = PressureOptions {
        rel_tol: 1e-14,
        max_iter: 2,
        preconditioner: PressurePreconditioner::Jacobi,
        ..opts
    };
    match project(&p, &mut u, &capped) {
        Err(PdeError::Solver {
            error: SparseError::NotConverged { iterations: 2, .. },
            ..
        }) => {}
        r => panic!("{:?}", r.map(|r| r.iterations)),
    }
    // The error messages name what was wrong.
    let msg = err(&t, &mut u, &|p| p.liquid_phi = "nope").to_string();
    assert!(msg.contains("nope"), "{msg}");
}
