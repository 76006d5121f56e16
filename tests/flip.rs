//! The liquid step end to end (issue 8): volume over 2 s of a dam break (adaptive and uniform),
//! stability in hard cases, only-what-is-asked counters, determinism across thread counts, and
//! the graph scenes through `graphrun`.

mod common;

use common::{block, graphrun, placed, text};
use floe::flip::{Adaptivity, Effects, Emitter, LiquidParams, LiquidSetup, LiquidState};
use floe::levelset::{Collider, Primitive};
use floe::math::{Aabb, DVec3, Vec3};
use floe::particles::Particles;

fn adaptivity(levels: u8, adaptive: bool) -> Adaptivity {
    if adaptive {
        Adaptivity::Adaptive {
            surface_band: 3.0,
            finest_level: levels - 1,
            min_liquid_level: 0,
            colliders: vec![],
        }
    } else {
        Adaptivity::Uniform { level: levels - 1 }
    }
}

/// A liquid in the box `bounds` at finest voxel `h` on `levels` levels, `fill` at rest.
fn liquid(bounds: Aabb, h: f64, levels: u8, adaptive: bool, fill: Option<Collider>) -> LiquidState {
    let setup = LiquidSetup {
        bounds,
        finest_voxel: h,
        levels,
        adaptivity: adaptivity(levels, adaptive),
        fill: fill.into_iter().collect(),
        fill_velocity: DVec3::ZERO,
    };
    let params = LiquidParams {
        step_cfl: 5.0,
        ..LiquidParams::default()
    };
    LiquidState::new(&setup, params).unwrap()
}

/// A small dam break: a 0.25 m column in a 0.75 m tank, finest voxels of 1/32 m.
fn small_dam(adaptive: bool) -> LiquidState {
    liquid(
        Aabb::new(DVec3::ZERO, DVec3::new(0.75, 0.5, 0.125)),
        1.0 / 32.0,
        2,
        adaptive,
        Some(block(DVec3::ZERO, DVec3::new(0.25, 0.25, 0.125))),
    )
}

/// Kinetic energy per unit mass, summed over particles (J/kg per particle, f64).
fn kinetic(s: &LiquidState) -> f64 {
    s.particles
        .velocities()
        .iter()
        .map(|v| 0.5 * v.as_dvec3().length_squared())
        .sum::<f64>()
}

fn all_finite(s: &LiquidState) -> bool {
    s.particles.positions().iter().all(|p| p.is_finite())
        && s.particles.velocities().iter().all(|v| v.is_finite())
}

/// Runs `frames` frames at `fps`; checks every frame for NaN and returns the largest particle
/// speed seen.
fn run(s: &mut LiquidState, frames: usize, fps: f64, effects: &Effects<'_>) -> f64 {
    let mut vmax = 0.0f64;
    for f in 0..frames {
        s.advance(1.0 / fps, effects)
            .unwrap_or_else(|e| panic!("frame {f}: {e}"));
        assert!(all_finite(s), "frame {f}: a particle is not finite");
        assert!(
            s.velocity_is_finite(),
            "frame {f}: a grid velocity is not finite"
        );
        let v = s
            .particles
            .velocities()
            .iter()
            .fold(0.0f64, |m, v| m.max(v.as_dvec3().length()));
        vmax = vmax.max(v);
    }
    vmax
}

/// The density control spreads particles packed closer than the target: a weightless block
/// whose particles are packed at 15 per voxel grows with it (and its packing falls towards the
/// tolerated 10), and keeps its volume without it.
#[test]
fn density_control_spreads_packed_particles() {
    let mut grown = Vec::new();
    for control in [None, Some(0.1)] {
        let setup = LiquidSetup {
            bounds: Aabb::new(DVec3::ZERO, DVec3::new(0.5, 0.5, 0.25)),
            finest_voxel: 1.0 / 32.0,
            levels: 2,
            adaptivity: adaptivity(2, false),
            fill: vec![block(DVec3::ZERO, DVec3::new(0.5, 0.25, 0.25))],
            fill_velocity: DVec3::ZERO,
        };
        let params = LiquidParams {
            gravity: DVec3::ZERO,
            step_cfl: 5.0,
            density_control: control,
            ..LiquidParams::default()
        };
        let mut s = LiquidState::new(&setup, params).unwrap();
        let v0 = s.volume().unwrap();
        let n0 = s.particles.len();
        // Seven more particles beside seven of every eight: 15 per voxel.
        let h = 1.0 / 32.0f32;
        let extra: Vec<Vec3> = s
            .particles
            .positions()
            .iter()
            .enumerate()
            .filter(|(i, _)| i % 8 != 0)
            .map(|(i, p)| {
                let d = Vec3::new(0.13, -0.07, 0.11) * h * if i % 2 == 0 { 1.0 } else { -1.0 };
                (*p + d).clamp(Vec3::splat(0.01 * h), Vec3::new(0.5, 0.25, 0.25) - 0.01 * h)
            })
            .collect();
        let zero = vec![Vec3::ZERO; extra.len()];
        s.particles.extend(&extra, &zero).unwrap();
        let topo = s.tree.topology().clone();
        s.particles.reblock(&topo).unwrap();
        assert!(s.particles.len() > n0 * 15 / 8 - 10);
        run(&mut s, 10, 30.0, &Effects::default());
        let v = s.volume().unwrap();
        println!(
            "density control {control:?}: volume {v0:.5} -> {v:.5} m³, particles {} -> {}",
            n0 * 15 / 8,
            s.particles.len()
        );
        grown.push(v / v0);
    }
    assert!((grown[0] - 1.0).abs() < 0.05, "without: {}", grown[0]);
    assert!(grown[1] > 1.15 && grown[1] < 1.8, "with: {}", grown[1]);
}

/// Volume over 2 s of a dam break, adaptive and uniform: within 2% with the volume control on
/// (τ = 0.5 s), and the drift without it is reported.
#[test]
fn dam_break_keeps_its_volume_for_two_seconds() {
    let mut drift = Vec::new();
    for (adaptive, control) in [(true, true), (false, true), (true, false)] {
        let mut s = small_dam(adaptive);
        if control {
            s.params.volume_control = Some(0.5);
        }
        let v0 = s.volume().unwrap();
        let e = 0.25f64.powi(2) * 0.125;
        assert!((v0 / e - 1.0).abs() < 0.02, "initial volume {v0} vs {e}");
        let mut worst = 0.0f64;
        for f in 0..60 {
            s.advance(1.0 / 30.0, &Effects::default()).unwrap();
            let v = s.volume().unwrap();
            worst = worst.max((v / v0 - 1.0).abs());
            assert!(all_finite(&s), "frame {f}");
        }
        let v = s.volume().unwrap();
        println!(
            "dam break ({}, volume control {}): volume {v0:.6} → {v:.6} m³ ({:+.2}%), worst {:.2}%, {} particles, {} steps",
            if adaptive { "adaptive" } else { "uniform" },
            if control { "on" } else { "off" },
            (v / v0 - 1.0) * 100.0,
            worst * 100.0,
            s.particles.len(),
            s.counters.steps
        );
        // The water has collapsed: nothing is left above the column's initial height.
        let top = s.positions().iter().fold(0.0f32, |m, p| m.max(p.y));
        assert!(top < 0.25, "highest particle at {top} m");
        if control {
            drift.push((v / v0 - 1.0).abs());
        }
    }
    for d in drift {
        assert!(d < 0.02, "volume drift {:.2}% after 2 s", d * 100.0);
    }
}

/// The volume control on a model of the liquid: the volume follows the divergence asked for
/// (dV/V = expansion · dt) and loses a steady 0.6 %/step (the main job's packing in thin
/// layers). Proportional control alone settles an offset of loss × τ low; the integral term
/// brings it back to the target, and its clamp keeps a large transient from winding it up.
#[test]
fn volume_control_integral_removes_a_steady_loss() {
    use floe::flip::volume_expansion;
    let (dt, tau, loss) = (1.0 / 30.0, 0.03, 0.006);
    let run = |integral_on: bool, x0: f64, steps: usize| {
        let (mut x, mut i) = (x0, 0.0);
        let mut worst = 0.0f64;
        for _ in 0..steps {
            let e = volume_expansion(x, dt, tau, integral_on.then_some(&mut i));
            x = (1.0 + x) * (1.0 + e * dt) * (1.0 - loss) - 1.0;
            worst = worst.max(x.abs());
        }
        (x, i, worst)
    };
    let (p, _, _) = run(false, 0.0, 200);
    let (pi, i, _) = run(true, 0.0, 200);
    assert!(
        p < -0.005,
        "proportional alone: {:.3}% (expected about -0.6%)",
        p * 100.0
    );
    assert!(pi.abs() < 1e-4, "with the integral: {:.4}%", pi * 100.0);
    assert!(i < 0.0 && -i <= 0.1 * dt + 1e-12, "integral {i}");
    // A 20% deficit (a splash) does not wind the integral up into a long overshoot.
    let (x, _, _) = run(true, -0.2, 5);
    assert!(x.abs() < 0.02, "after 5 steps: {:.2}%", x * 100.0);
    let (x, _, worst) = run(true, -0.2, 60);
    assert!(x.abs() < 1e-3 && worst <= 0.2 + 1e-12, "{x} {worst}");
}

#[test]
fn fast_projectile_into_water_stays_bounded() {
    let bounds = Aabb::new(DVec3::ZERO, DVec3::new(0.5, 0.75, 0.5));
    let mut s = liquid(
        bounds,
        1.0 / 32.0,
        2,
        true,
        Some(block(DVec3::ZERO, DVec3::new(0.5, 0.3, 0.5))),
    );
    let ball = placed(
        Primitive::Sphere { radius: 0.06 },
        DVec3::new(0.25, 0.6, 0.25),
        DVec3::new(0.0, -10.0, 0.0),
    );
    let colliders = [ball];
    let effects = Effects {
        colliders: &colliders,
        ..Effects::default()
    };
    // 0.05 s at 10 m/s: the ball goes 0.5 m down, through the surface into the pool.
    let vmax = run(&mut s, 10, 200.0, &effects);
    println!("projectile: max particle speed {vmax:.2} m/s");
    assert!(
        vmax < 40.0,
        "particles reach {vmax} m/s behind a 10 m/s ball"
    );
    assert!(s.particles.len() > 1000);
}

#[test]
fn thin_moving_paddle_stays_bounded() {
    let bounds = Aabb::new(DVec3::ZERO, DVec3::new(0.75, 0.5, 0.25));
    let mut s = liquid(
        bounds,
        1.0 / 32.0,
        2,
        false,
        Some(block(DVec3::ZERO, DVec3::new(0.75, 0.2, 0.25))),
    );
    // A paddle thinner than a voxel, sweeping through the water at 2 m/s.
    let paddle = placed(
        Primitive::Box {
            half: DVec3::new(0.01, 0.15, 0.2),
        },
        DVec3::new(0.1, 0.15, 0.125),
        DVec3::new(2.0, 0.0, 0.0),
    );
    let colliders = [paddle];
    let effects = Effects {
        colliders: &colliders,
        ..Effects::default()
    };
    let vmax = run(&mut s, 8, 30.0, &effects);
    println!("paddle: max particle speed {vmax:.2} m/s");
    // Bounded (no blow-up); particles squeezed past a sub-voxel paddle do reach several times
    // its speed.
    assert!(
        vmax < 30.0,
        "particles reach {vmax} m/s behind a 2 m/s paddle"
    );
}

#[test]
fn splash_across_a_resolution_jump_stays_bounded() {
    // A drop thrown down into a pool on an adaptive tree: the splash crosses the jumps of the
    // surface band as the band moves.
    let bounds = Aabb::new(DVec3::ZERO, DVec3::new(0.5, 0.5, 0.5));
    let mut s = liquid(
        bounds,
        1.0 / 40.0,
        2,
        true,
        Some(block(DVec3::ZERO, DVec3::new(0.5, 0.15, 0.5))),
    );
    let drop = placed(
        Primitive::Sphere { radius: 0.06 },
        DVec3::new(0.25, 0.35, 0.25),
        DVec3::ZERO,
    );
    let emitters = [Emitter {
        shape: drop,
        velocity: DVec3::new(0.5, -3.0, 0.0),
    }];
    let first = Effects {
        emitters: &emitters,
        ..Effects::default()
    };
    s.advance(1.0 / 60.0, &first).unwrap();
    let e0 = kinetic(&s) / s.particles.len() as f64;
    let vmax = run(&mut s, 15, 60.0, &Effects::default());
    let e1 = kinetic(&s) / s.particles.len() as f64;
    println!("splash: max speed {vmax:.2} m/s, kinetic energy per particle {e0:.3} → {e1:.3}");
    // Energy can only come from the fall (0.35 m): v² ≤ v0² + 2 g h, with room for FLIP noise.
    assert!(vmax < 6.0, "max speed {vmax}");
}

/// An emitter much smaller than the coarse voxels of an empty tree (a 2 cm nozzle among
/// level-0 voxels of 0.25 m, as in `graphs/honey_coil.json`) refines the voxels it reaches
/// and emits: before, it covered no leaf voxel's centre and emitted nothing, ever.
#[test]
fn a_small_emitter_in_an_empty_coarse_tree_refines_and_emits() {
    let bounds = Aabb::new(DVec3::ZERO, DVec3::splat(0.4));
    let mut s = liquid(bounds, 0.01, 3, true, None);
    assert_eq!(s.particles.len(), 0);
    let nozzle = placed(
        Primitive::Sphere { radius: 0.02 },
        DVec3::new(0.2, 0.35, 0.2),
        DVec3::ZERO,
    );
    let emitters = [Emitter {
        shape: nozzle.clone(),
        velocity: DVec3::new(0.0, -0.5, 0.0),
    }];
    let effects = Effects {
        emitters: &emitters,
        ..Effects::default()
    };
    run(&mut s, 4, 24.0, &effects);
    let n = s.particles.len();
    // The sphere holds about 34 finest voxels of 8 particles each.
    assert!(n > 100, "{n} particles emitted");
    let topo = s.tree.topology();
    let finest = topo.num_levels() - 1;
    assert!(
        topo.tiles_at(finest) > 0,
        "the emitter's voxels are refined to the finest level"
    );
    // Emitted particles start inside the nozzle and move down at 0.5 m/s and faster (gravity).
    let below = s
        .particles
        .positions()
        .iter()
        .filter(|p| p.y < 0.33)
        .count();
    assert!(below > 0, "the stream leaves the nozzle");
}

#[test]
fn empty_domain_and_single_particle() {
    let bounds = Aabb::new(DVec3::ZERO, DVec3::splat(0.5));
    let mut empty = liquid(bounds, 1.0 / 20.0, 2, true, None);
    assert_eq!(empty.particles.len(), 0);
    run(&mut empty, 3, 24.0, &Effects::default());
    assert_eq!(empty.particles.len(), 0);
    assert_eq!(empty.volume().unwrap(), 0.0);

    // One particle falls freely under gravity (nothing else to push it): after 0.25 s it has
    // fallen g t² / 2 within a voxel, and it never leaves the box.
    let mut one = liquid(bounds, 1.0 / 20.0, 2, true, None);
    let mut p =
        Particles::from_positions(vec![Vec3::new(0.25, 0.45, 0.25)], vec![Vec3::ZERO]).unwrap();
    p.reblock(one.tree.topology()).unwrap();
    one.particles = p;
    run(&mut one, 6, 24.0, &Effects::default());
    assert!(
        one.particles.len() <= 8,
        "{} particles",
        one.particles.len()
    );
    // It flies ballistically (its faces keep its own velocity): the fall is g t²/2 less the
    // one step that advection lags the forces by (g dt² n(n-1)/2 = 0.83 g t²/2 at 6 steps).
    let fallen = 0.45 - one.positions()[0].y as f64;
    let free = 0.5 * 9.81 * 0.25f64.powi(2);
    assert!(
        fallen > 0.75 * free && fallen < 1.05 * free,
        "fell {fallen} m in 0.25 s (free fall {free} m)"
    );
    for q in one.positions() {
        assert!(
            q.cmpge(Vec3::ZERO).all() && q.cmple(Vec3::splat(0.5)).all(),
            "{q}"
        );
    }
}

#[test]
fn liquid_rests_on_a_collider_for_five_seconds() {
    // A layer of water on a shelf (a box collider at rest) in a tank: it must stay still. Two
    // depths: the surface at 0.30 m and at 0.31 m (between voxel centres, where the
    // grid-scale surface waves of one step per 0.1 s frame grow to 0.6 m/s unless the wave
    // limit `LiquidParams::wave_cfl` splits the frames; it is off by default).
    for top in [0.3, 0.31] {
        let bounds = Aabb::new(DVec3::ZERO, DVec3::new(0.5, 0.5, 0.5));
        let shelf = block(DVec3::new(0.0, 0.0, 0.0), DVec3::new(0.5, 0.1, 0.5));
        let mut s = liquid(
            bounds,
            1.0 / 16.0,
            2,
            false,
            Some(block(DVec3::new(0.0, 0.1, 0.0), DVec3::new(0.5, top, 0.5))),
        );
        s.params.wave_cfl = 0.3;
        let colliders = [shelf];
        let effects = Effects {
            colliders: &colliders,
            ..Effects::default()
        };
        let v0 = s.volume().unwrap();
        let vmax = run(&mut s, 50, 10.0, &effects);
        let v = s.volume().unwrap();
        let vel = s.particles.velocities();
        let rms = (vel.iter().map(|v| v.length_squared() as f64).sum::<f64>()
            / vel.len().max(1) as f64)
            .sqrt();
        println!(
            "resting (surface {top} m): max speed {vmax:.4} m/s over 5 s, final rms {rms:.4} \
             m/s, {} steps in the last frame, volume {v0:.5} → {v:.5}",
            s.last.steps
        );
        // Bounded, and far below the 2 m/s of a free fall from the layer's height; the residual
        // motion is the surface noise of jittered particles at 16 voxels per metre.
        assert!(
            vmax < 0.25,
            "resting water reaches {vmax} m/s (surface {top} m)"
        );
        assert!(
            rms < 0.03,
            "resting water's rms speed is {rms} m/s (surface {top} m)"
        );
        assert!((v / v0 - 1.0).abs() < 0.02, "volume {v0} → {v}");
    }
}

#[test]
fn only_connected_effects_run() {
    let mut s = small_dam(true);
    run(&mut s, 2, 30.0, &Effects::default());
    assert_eq!(s.counters.viscosity_solves, 0);
    assert_eq!(s.counters.emissions, 0);
    assert!(s.counters.pressure_solves >= 2);
    assert_eq!(s.last.times.viscosity, 0.0);
    let effects = Effects {
        viscosity: Some(1.0),
        ..Effects::default()
    };
    run(&mut s, 1, 30.0, &effects);
    assert!(s.counters.viscosity_solves >= 1);
    assert!(s.last.viscosity_iterations > 0);
}

#[test]
fn steps_are_identical_at_one_and_two_threads() {
    let go = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| {
                let mut s = small_dam(true);
                run(&mut s, 4, 30.0, &Effects::default());
                let bits = |v: &[Vec3]| -> Vec<u32> {
                    v.iter()
                        .flat_map(|p| p.to_array().map(f32::to_bits))
                        .collect()
                };
                (
                    bits(s.particles.positions()),
                    bits(s.particles.velocities()),
                )
            })
    };
    let (a, b) = (go(1), go(2));
    assert_eq!(a.0.len(), b.0.len());
    assert!(a == b, "the particles differ between 1 and 2 threads");
}

#[test]
fn bad_parameters_are_named() {
    let bounds = Aabb::new(DVec3::ZERO, DVec3::splat(0.5));
    let setup = LiquidSetup {
        bounds: Aabb::new(DVec3::ONE, DVec3::ZERO),
        finest_voxel: 0.05,
        levels: 2,
        adaptivity: adaptivity(2, true),
        fill: Vec::new(),
        fill_velocity: DVec3::ZERO,
    };
    let e = LiquidState::new(&setup, LiquidParams::default()).unwrap_err();
    assert!(e.to_string().contains("bounds"), "{e}");
    let mut s = liquid(bounds, 0.05, 2, true, None);
    let e = s.advance(0.0, &Effects::default()).unwrap_err();
    assert!(e.to_string().contains("dt"), "{e}");
    let e = s
        .advance(
            0.04,
            &Effects {
                viscosity: Some(-1.0),
                ..Effects::default()
            },
        )
        .unwrap_err();
    assert!(e.to_string().contains("viscosity"), "{e}");
    let accel = [Vec3::ZERO; 3];
    let e = s
        .advance(
            0.04,
            &Effects {
                accel: Some(&accel),
                ..Effects::default()
            },
        )
        .unwrap_err();
    assert!(e.to_string().contains("accel"), "{e}");
}

/// The dam break graph through graphrun: the particle files are byte-identical at 1 and 2
/// threads, and a run that does not ask for the mesh never evaluates the mesher.
#[test]
fn dam_break_graph_is_deterministic_and_lazy() {
    let dir = std::env::temp_dir().join(format!("floe_flip_graph_{}", std::process::id()));
    let mut files = Vec::new();
    for threads in ["1", "2"] {
        let out = dir.join(threads);
        let o = graphrun(&[
            "run",
            "graphs/dam_break.json",
            "--frames",
            "0..2",
            "--threads",
            threads,
            "--terminal",
            "particles_file",
            "--terminal",
            "stats_file",
            "--profile",
            "--quiet",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", text(&o.stderr));
        let manifest = std::fs::read_to_string(out.join("manifest.json")).unwrap();
        assert!(
            !manifest.contains("mesh.surface"),
            "the mesher ran: {manifest}"
        );
        assert!(manifest.contains("liquid.step"));
        files.push(std::fs::read(out.join("particles.0002.ply")).unwrap());
        let csv = std::fs::read_to_string(out.join("stats.csv")).unwrap();
        assert_eq!(csv.lines().count(), 4, "{csv}");
    }
    assert!(
        files[0] == files[1],
        "particle files differ between 1 and 2 threads"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `liquid.step`'s `pressure_warm_start`: off, every step's pressure solve starts from zero and
/// takes more iterations over the main job's first frames; the default (on) is what the graphs
/// run, so it is the run without the `--set`.
#[test]
fn warm_start_parameter_reaches_the_pressure_solve() {
    let dir = std::env::temp_dir().join(format!("floe_flip_warm_{}", std::process::id()));
    let mut iterations = Vec::new();
    for (name, set) in [
        ("on", None),
        ("off", Some("step.pressure_warm_start=false")),
    ] {
        let out = dir.join(name);
        let mut args = vec![
            "run",
            "graphs/dam_break.json",
            "--frames",
            "0..5",
            "--terminal",
            "stats_file",
            "--quiet",
            "--out",
            out.to_str().unwrap(),
        ];
        if let Some(s) = set {
            args.extend(["--set", s]);
        }
        let o = graphrun(&args);
        assert!(o.status.success(), "{}", text(&o.stderr));
        let csv = std::fs::read_to_string(out.join("stats.csv")).unwrap();
        let mut lines = csv.lines();
        let head: Vec<&str> = lines.next().unwrap().split(',').collect();
        let col = head
            .iter()
            .position(|&h| h == "pressure_iterations")
            .expect("a pressure_iterations column");
        let total: u64 = lines
            .map(|l| l.split(',').nth(col).unwrap().parse::<u64>().unwrap())
            .sum();
        iterations.push(total);
    }
    assert!(
        iterations[0] < iterations[1],
        "pressure iterations over frames 0-5: {} warm-started, {} from zero",
        iterations[0],
        iterations[1]
    );
    let _ = std::fs::remove_dir_all(&dir);
}
