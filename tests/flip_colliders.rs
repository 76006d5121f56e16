//! Several colliders in one liquid step (issue 8, "distance to chosen colliders, each with its
//! own band and finest level"): two moving colliders at once both keep the particles out and
//! both impose their velocity; each collider refines with its own band and level, and one
//! without a band does not refine; one collider in a `collider.group` is bit for bit the old
//! single input; the step is the same at 1 and 2 threads; bad input (an empty group, a level
//! past the tree, a group where one shape is expected, the wrong engine kind, settings that do
//! not match the colliders) gives errors that name the node, the port and what was expected.

mod common;

use common::{block, placed};

use floe::flip::{
    collider_channel, Adaptivity, ColliderBand, ColliderRefine, Effects, FlipError, LiquidParams,
    LiquidSetup, LiquidState, COLLIDER,
};
use floe::graph::{compile_str, GraphError, Registry};
use floe::levelset::{Collider, Primitive};
use floe::math::{voxel_local, Aabb, DVec3};

/// The cone below the ball where the water moves with it (45°): around its equator the
/// displaced water goes sideways and up.
const COS_BELOW: f64 = 0.7;

fn ball(at: DVec3, radius: f64, velocity: DVec3) -> Collider {
    placed(Primitive::Sphere { radius }, at, velocity)
}

/// A liquid in `bounds` at finest voxel `h` on `levels` levels, water in `water` (none: an
/// empty box), the surface band 2 and the default collider band `collider_band` (none when 0).
fn liquid(
    bounds: Aabb,
    h: f64,
    levels: u8,
    water: Option<Collider>,
    collider_band: f64,
) -> LiquidState {
    let colliders = if collider_band > 0.0 {
        vec![ColliderBand {
            channel: COLLIDER.into(),
            band: collider_band,
            finest_level: levels - 1,
        }]
    } else {
        vec![]
    };
    let setup = LiquidSetup {
        bounds,
        finest_voxel: h,
        levels,
        adaptivity: Adaptivity::Adaptive {
            surface_band: 2.0,
            finest_level: levels - 1,
            min_liquid_level: 0,
            colliders,
        },
        fill: water.into_iter().collect(),
        fill_velocity: DVec3::ZERO,
    };
    let params = LiquidParams {
        step_cfl: 5.0,
        ..LiquidParams::default()
    };
    LiquidState::new(&setup, params).unwrap()
}

/// Every particle's position and velocity, as bits.
fn bits(s: &LiquidState) -> Vec<[u32; 6]> {
    s.particles
        .positions()
        .iter()
        .zip(s.particles.velocities())
        .map(|(p, v)| [p.x, p.y, p.z, v.x, v.y, v.z].map(f32::to_bits))
        .collect()
}

/// The two-collider scene: a pool 0.2 m deep in a 0.8 × 0.5 × 0.2 m tank (finest 1/40 m,
/// adaptive on 2 levels), a paddle 2 cm thick pushing through the water at +1 m/s and a ball
/// falling into it at 2 m/s. Returns the liquid after `frames` frames of 1/60 s.
fn paddle_and_ball(frames: usize) -> (LiquidState, [Collider; 2]) {
    let bounds = Aabb::new(DVec3::ZERO, DVec3::new(0.8, 0.5, 0.2));
    let mut s = liquid(
        bounds,
        1.0 / 40.0,
        2,
        Some(block(DVec3::ZERO, DVec3::new(0.8, 0.2, 0.2))),
        2.0,
    );
    let paddle = placed(
        Primitive::Box {
            half: DVec3::new(0.01, 0.12, 0.1),
        },
        DVec3::new(0.15, 0.12, 0.1),
        DVec3::new(1.0, 0.0, 0.0),
    );
    let falling = ball(DVec3::new(0.6, 0.3, 0.1), 0.07, DVec3::new(0.0, -2.0, 0.0));
    let colliders = [paddle, falling];
    run_frames(&mut s, &colliders, frames);
    (s, colliders)
}

/// Advances `s` by `frames` frames of 1/60 s with `colliders`.
fn run_frames(s: &mut LiquidState, colliders: &[Collider], frames: usize) {
    let effects = Effects {
        colliders,
        ..Effects::default()
    };
    for f in 0..frames {
        s.advance(1.0 / 60.0, &effects)
            .unwrap_or_else(|e| panic!("frame {f}: {e}"));
    }
}

/// Mean velocity of the particles whose distance to `c` (at the liquid's time) is in
/// `(0, shell)` and that lie ahead of the collider's centre, within the cone of half-angle
/// `acos(cos)` around its velocity (`(p − centre) · v̂ > cos · |p − centre|`; 0: the half-space
/// it moves to), and their count.
fn ahead(s: &LiquidState, c: &Collider, shell: f64, cos: f64) -> (DVec3, usize) {
    let t = s.time;
    let centre = c.motion.at(t).translation;
    let v = c.motion.velocity;
    let mut sum = DVec3::ZERO;
    let mut n = 0;
    for (p, u) in s.particles.positions().iter().zip(s.particles.velocities()) {
        let p = p.as_dvec3();
        let d = c.distance(p, t);
        let r = p - centre;
        if d > 0.0 && d < shell && r.dot(v) > cos * r.length() * v.length() {
            sum += u.as_dvec3();
            n += 1;
        }
    }
    (sum / n.max(1) as f64, n)
}

/// After 4 frames the ball (2 m/s from 0.3 m, radius 0.07 m) is 0.1 m into the water, its bottom
/// 0.097 m (3.9 voxels) above the floor: the water below it moves down with it. Two frames
/// later its bottom is 0.03 m above the floor, where the water below it can only go sideways
/// (the floor's faces within two voxels of the ball take the wall's zero velocity, not the
/// ball's, see tests/flip_pool.rs); no particle is inside either solid.
#[test]
fn two_moving_colliders_keep_particles_out_and_impose_their_velocity() {
    let (mut s, colliders) = paddle_and_ball(4);
    let [paddle, falling] = colliders.clone();
    let h = s.finest_voxel();
    // The ball has entered the water (its centre at 0.167 m, the surface at 0.2 m).
    assert!(falling.motion.at(s.time).translation.y < 0.17);
    // The liquid right ahead of each moves with it: the paddle's +x, the ball's −y.
    let (u, n) = ahead(&s, &paddle, 1.5 * h, 0.0);
    println!("ahead of the paddle: {n} particles, mean velocity {u:.3}");
    assert!(n > 50, "{n}");
    assert!(u.x > 0.5, "the paddle does not push the water: {u}");
    let (u, n) = ahead(&s, &falling, 1.5 * h, COS_BELOW);
    println!("below the ball: {n} particles, mean velocity {u:.3}");
    assert!(n > 20, "{n}");
    assert!(u.y < -0.5, "the ball does not push the water: {u}");
    run_frames(&mut s, &colliders, 2);
    let t = s.time;
    // Nothing inside either solid (projected out at the step's end to within a tenth of a
    // voxel; the paddle is 0.4 voxels thick).
    for (name, c) in [("paddle", &paddle), ("ball", &falling)] {
        let worst = s
            .positions()
            .iter()
            .map(|p| c.distance(p.as_dvec3(), t))
            .fold(f64::INFINITY, f64::min);
        println!("{name}: deepest particle at {worst:.5} m (h = {h})");
        assert!(
            worst > -0.1 * h,
            "a particle is {worst} m inside the {name}"
        );
    }
    let (u, _) = ahead(&s, &paddle, 1.5 * h, 0.0);
    assert!(u.x > 0.5, "the paddle does not push the water: {u}");
    let (u, n) = ahead(&s, &falling, 1.5 * h, COS_BELOW);
    println!("below the ball 3 cm above the floor: {n} particles, mean velocity {u:.3}");
    assert!(bits(&s)
        .iter()
        .all(|b| b.iter().all(|&x| f32::from_bits(x).is_finite())));
}

/// Leaf voxels per level whose centres lie within `r(h)` of the collider's surface at the
/// liquid's time, `h` the level's voxel size.
fn leaves_within(s: &LiquidState, c: &Collider, r: impl Fn(f64) -> f64) -> Vec<usize> {
    let topo = s.tree.topology();
    let spec = *s.tree.spec();
    (0..topo.num_levels())
        .map(|l| {
            let r = r(spec.voxel_size(l));
            topo.level_tiles(l)
                .map(|id| {
                    let o = topo.tile_origin_voxel(id).unwrap();
                    let mask = topo.child_mask(id).unwrap();
                    (0..125)
                        .filter(|&v| mask >> v & 1 == 0)
                        .filter(|&v| {
                            let p = spec.voxel_centre(l, o + voxel_local(v));
                            c.distance(p, s.time).abs() < r
                        })
                        .count()
                })
                .sum()
        })
        .collect()
}

/// Leaf voxels per level that the collider's surface may cross (centre within half a
/// diagonal of it).
fn leaves_on(s: &LiquidState, c: &Collider) -> Vec<usize> {
    leaves_within(s, c, |h| 0.87 * h)
}

/// A ball at rest under 0.16 m of still water (finest 1/50 m): the averaged spheres see the
/// liquid continue into the ball (its mirror images), so the level set does not pull away
/// from it, the pressure holds no `p = 0` beside it and the water beside it stays still.
/// Without the images the water within a voxel of the ball rushed at it (0.13 m/s in the
/// first frame, 0.36 by the fifth).
#[test]
fn a_submerged_ball_at_rest_is_wetted_and_the_water_stays_still() {
    let bounds = Aabb::new(DVec3::ZERO, DVec3::splat(0.4));
    let h = 1.0 / 50.0;
    let mut s = liquid(
        bounds,
        h,
        2,
        Some(block(DVec3::ZERO, DVec3::new(0.4, 0.3, 0.4))),
        2.0,
    );
    let still = ball(DVec3::new(0.2, 0.14, 0.2), 0.07, DVec3::ZERO);
    let colliders = [still.clone()];
    // The first frame removes the particles the fill left inside the ball.
    let first = Effects {
        colliders: &colliders,
        kill: &colliders,
        ..Effects::default()
    };
    s.advance(1.0 / 60.0, &first).unwrap();
    // The water within a voxel of the ball: 0.007-0.026 m/s over these frames.
    for f in 0..5 {
        run_frames(&mut s, &colliders, 1);
        let beside = s
            .particles
            .positions()
            .iter()
            .zip(s.particles.velocities())
            .filter(|(p, _)| still.distance(p.as_dvec3(), s.time) < h)
            .map(|(_, v)| v.length())
            .fold(0.0f32, f32::max);
        assert!(
            beside < 0.05,
            "frame {f}: the water beside the ball moves at {beside} m/s"
        );
    }
}

#[test]
fn each_collider_refines_with_its_own_band_and_level() {
    // Four balls at rest in an empty box (3 levels: voxels of 1, 0.2 and 0.04 m), 3 m apart:
    // bands count voxels of each level, so a band of 2 reaches 2 m at level 0, and the balls
    // are far enough apart that one's refinement (and its grading) does not reach the next.
    // One asks for the finest level (2) in a band of 2 voxels, one for level 1, one for
    // nothing, and the last takes the criterion's default (band 1, level 2).
    let bounds = Aabb::new(DVec3::ZERO, DVec3::new(12.0, 2.0, 0.4));
    let mut s = liquid(bounds, 0.04, 3, None, 1.0);
    let at = |x: f64| ball(DVec3::new(x, 1.5, 0.2), 0.12, DVec3::ZERO);
    let colliders = [at(1.5), at(4.5), at(7.5), at(10.5)];
    let refine = [
        ColliderRefine::Band {
            band: 2.0,
            finest_level: 2,
        },
        ColliderRefine::Band {
            band: 2.0,
            finest_level: 1,
        },
        ColliderRefine::Off,
        ColliderRefine::Default,
    ];
    let effects = Effects {
        colliders: &colliders,
        collider_refine: &refine,
        ..Effects::default()
    };
    for _ in 0..3 {
        s.advance(1.0 / 30.0, &effects).unwrap();
    }
    s.tree.topology().check_grading().unwrap();
    let near: Vec<Vec<usize>> = colliders.iter().map(|c| leaves_on(&s, c)).collect();
    println!("leaves per level on each ball's surface: {near:?}");
    // Ball 0: its surface is at level 2 all round.
    assert!(
        near[0][2] > 50 && near[0][1] == 0 && near[0][0] == 0,
        "{near:?}"
    );
    // Ball 1: level 1, never finer.
    assert!(
        near[1][1] > 0 && near[1][2] == 0 && near[1][0] == 0,
        "{near:?}"
    );
    // Ball 2: nothing asked, it stays in level-0 voxels.
    assert!(
        near[2][0] > 0 && near[2][1] == 0 && near[2][2] == 0,
        "{near:?}"
    );
    // Ball 3: the criterion's default at level 2...
    assert!(
        near[3][2] > 50 && near[3][1] == 0 && near[3][0] == 0,
        "{near:?}"
    );
    // ...in a band of 1 level-1 voxel, narrower than ball 0's 2.
    let wide = leaves_within(&s, &colliders[0], |_| 0.35)[2];
    let narrow = leaves_within(&s, &colliders[3], |_| 0.35)[2];
    println!("finest leaves within 0.35 m: band 2 {wide}, band 1 {narrow}");
    assert!(
        wide > narrow,
        "band 2: {wide} finest leaves, band 1: {narrow}"
    );
    // Only the colliders that refine have a channel.
    let names = s.tree.channel_names();
    for (i, want) in [(0, true), (1, true), (2, false), (3, true)] {
        assert_eq!(
            names.contains(&collider_channel(i).as_str()),
            want,
            "{names:?}"
        );
    }
    assert_eq!(s.collider_refine, refine.to_vec());
}

#[test]
fn the_step_is_the_same_at_one_and_two_threads() {
    let run = |threads| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| paddle_and_ball(3).0)
    };
    let (a, b) = (run(1), run(2));
    assert!(a.particles.len() > 1000);
    assert_eq!(a.tree.topology().to_sets(), b.tree.topology().to_sets());
    assert!(
        bits(&a) == bits(&b),
        "particles differ between 1 and 2 threads"
    );
}

#[test]
fn settings_that_do_not_fit_the_colliders_are_named() {
    let bounds = Aabb::new(DVec3::ZERO, DVec3::new(0.5, 0.5, 0.2));
    let water = block(DVec3::ZERO, DVec3::new(0.5, 0.1, 0.2));
    let mut s = liquid(bounds, 1.0 / 20.0, 2, Some(water), 2.0);
    let colliders = [ball(DVec3::new(0.25, 0.3, 0.1), 0.05, DVec3::ZERO)];
    let cases: [(&[ColliderRefine], &str); 3] = [
        (
            &[ColliderRefine::Off, ColliderRefine::Off],
            "2 refinement settings for 1 colliders",
        ),
        (
            &[ColliderRefine::Band {
                band: 2.0,
                finest_level: 2,
            }],
            "collider 0: finest level 2 is past the tree's finest level 1",
        ),
        (
            &[ColliderRefine::Band {
                band: f64::NAN,
                finest_level: 1,
            }],
            "collider 0: the band must be finite",
        ),
    ];
    for (refine, want) in cases {
        let e = s
            .advance(
                1.0 / 30.0,
                &Effects {
                    colliders: &colliders,
                    collider_refine: refine,
                    ..Effects::default()
                },
            )
            .unwrap_err();
        assert!(
            matches!(&e, FlipError::BadParameter { name: "collider_refine", why } if why.contains(want)),
            "{e}"
        );
    }
}

// ---- graphs ----

fn registry() -> Registry {
    let mut reg = Registry::new();
    floe::ops::register_builtins(&mut reg);
    reg
}

/// A pool with a ball falling into it and a ball hanging in the air (`high`; tank 0.6 × 1 × 0.2 m, finest 1/40 m, 2 levels, the
/// default collider band 2 from liquid.source and liquid.refine). `nodes` are extra nodes,
/// `collider` the output connected to `step.collider` (none when empty).
fn scene(nodes: &str, links: &str, collider: &str) -> String {
    let to_step = if collider.is_empty() {
        String::new()
    } else {
        format!(r#"{{"from": "{collider}", "to": "step.collider"}},"#)
    };
    format!(
        r#"{{"format": "floe-graph", "version": 1, "fps": 30,
        "nodes": [
          {nodes}
          {{"id": "water", "type": "collider.box", "params": {{"size": [0.6, 0.15, 0.2], "translation": [0.3, 0.075, 0.1]}}}},
          {{"id": "ball", "type": "collider.sphere", "params": {{"radius": 0.06, "translation": [0.3, 0.32, 0.1], "velocity": [0.5, -2.0, 0]}}}},
          {{"id": "high", "type": "collider.sphere", "params": {{"radius": 0.05, "translation": [0.1, 0.8, 0.1]}}}},
          {{"id": "source", "type": "liquid.source", "params": {{"min": [0, 0, 0], "max": [0.6, 1.0, 0.2], "voxel": 0.025, "levels": 2, "surface_band": 2.0, "collider_band": 2.0}}}},
          {{"id": "refine", "type": "liquid.refine", "params": {{"surface_band": 2.0, "collider_band": 2.0}}}},
          {{"id": "step", "type": "liquid.step", "params": {{"step_cfl": 5.0}}}}
        ],
        "connections": [
          {links}
          {to_step}
          {{"from": "water.collider", "to": "source.shape"}},
          {{"from": "refine.liquid", "to": "step.liquid"}}
        ],
        "feedback": [{{"from": "step.liquid", "to": "refine.liquid", "initial": "source.liquid"}}],
        "terminals": {{"liquid": "step.liquid"}}}}"#
    )
}

/// Runs `frames` frames and returns the liquid, or the errors of the failing frame.
fn run(text: &str, frames: i64) -> Result<LiquidState, Vec<GraphError>> {
    common::run_liquid(&registry(), text, frames)
}

fn same(a: &LiquidState, b: &LiquidState) -> bool {
    a.tree.topology().to_sets() == b.tree.topology().to_sets() && bits(a) == bits(b)
}

#[test]
fn one_collider_in_a_group_is_the_single_input_bit_for_bit() {
    let plain = run(&scene("", "", "ball.collider"), 3).unwrap();
    let group = r#"{"id": "g", "type": "collider.group"},"#;
    let grouped = run(
        &scene(
            group,
            r#"{"from": "ball.collider", "to": "g.c"},"#,
            "g.collider",
        ),
        3,
    )
    .unwrap();
    // collider.refine with the default's band and level is the default too.
    let own = r#"{"id": "r", "type": "collider.refine", "params": {"band": 2.0, "level": -1}},"#;
    let refined = run(
        &scene(
            own,
            r#"{"from": "ball.collider", "to": "r.collider"},"#,
            "r.collider",
        ),
        3,
    )
    .unwrap();
    assert!(plain.particles.len() > 1000);
    assert!(plain.tree.channel_names().contains(&COLLIDER));
    assert!(
        same(&plain, &grouped),
        "a group of one differs from the plain input"
    );
    assert!(
        same(&plain, &refined),
        "collider.refine with the defaults differs"
    );
    // A different band changes the tree (so the comparison above can fail).
    let other = own.replace("\"band\": 2.0", "\"band\": 4.0");
    let wider = run(
        &scene(
            &other,
            r#"{"from": "ball.collider", "to": "r.collider"},"#,
            "r.collider",
        ),
        3,
    )
    .unwrap();
    assert_ne!(
        plain.tree.topology().to_sets(),
        wider.tree.topology().to_sets()
    );
}

/// `scene` with `source.shape` fed by `shape` (an output), after the extra `nodes`/`links`.
fn filled_with(nodes: &str, links: &str, shape: &str) -> String {
    scene(nodes, links, "").replace(
        r#"{"from": "water.collider", "to": "source.shape"}"#,
        &format!(r#"{{"from": "{shape}", "to": "source.shape"}}"#),
    )
}

#[test]
fn a_group_of_shapes_fills_their_union() {
    let group = r#"{"id": "g", "type": "collider.group"},"#;
    let water = run(&filled_with("", "", "water.collider"), 1).unwrap();
    let high = run(&filled_with("", "", "high.collider"), 1).unwrap();
    let grouped = |a: &str, b: &str| {
        let links = format!(
            r#"{{"from": "{a}.collider", "to": "g.a"}}, {{"from": "{b}.collider", "to": "g.b"}},"#
        );
        run(&filled_with(group, &links, "g.collider"), 1).unwrap()
    };
    let both = grouped("water", "high");
    // The same shape twice is its union with itself: the shape once, bit for bit.
    let twice = grouped("water", "water");
    let (n_w, n_h, n_b) = (
        water.particles.len(),
        high.particles.len(),
        both.particles.len(),
    );
    let (v_w, v_h, v_b) = (
        water.volume().unwrap(),
        high.volume().unwrap(),
        both.volume().unwrap(),
    );
    println!("particles {n_w} + {n_h} -> {n_b}; volume {v_w:.5} + {v_h:.5} -> {v_b:.5} m³");
    assert!(n_h > 100 && n_w > 10 * n_h, "{n_w} {n_h}");
    // Two disjoint shapes: the particles and the volume of both, each within 2%.
    let rel = |a: f64, b: f64| (a / b - 1.0).abs();
    assert!(
        rel(n_b as f64, (n_w + n_h) as f64) < 0.02,
        "{n_b} vs {n_w} + {n_h}"
    );
    assert!(rel(v_b, v_w + v_h) < 0.02, "{v_b} vs {v_w} + {v_h}");
    assert!(
        same(&water, &twice),
        "the union of a shape with itself differs from it"
    );
}

#[test]
fn a_collider_without_a_band_does_not_refine_and_a_group_adds_both() {
    // `high` hangs in the air, away from the liquid's band: only its own band refines there.
    let off = r#"{"id": "r", "type": "collider.refine", "params": {"band": 0.0}},"#;
    let group = r#"{"id": "g", "type": "collider.group"},"#;
    let links = r#"{"from": "high.collider", "to": "r.collider"},
        {"from": "ball.collider", "to": "g.a"}, {"from": "r.collider", "to": "g.b"},"#;
    let with_off = run(&scene(&format!("{off}{group}"), links, "g.collider"), 2).unwrap();
    let ball_only = run(&scene("", "", "ball.collider"), 2).unwrap();
    assert_eq!(
        with_off.tree.topology().to_sets(),
        ball_only.tree.topology().to_sets(),
        "a collider with band 0 changed the tree"
    );
    // It is still a solid: the liquid differs from the ball-only run only if water reaches
    // it, which it does not in 2 frames; the state records its setting.
    assert_eq!(
        with_off.collider_refine,
        vec![ColliderRefine::Default, ColliderRefine::Off]
    );
    // With the default band, the hanging ball refines around itself.
    let links_default =
        r#"{"from": "ball.collider", "to": "g.a"}, {"from": "high.collider", "to": "g.b"},"#;
    let both = run(&scene(group, links_default, "g.collider"), 2).unwrap();
    let high = ball(DVec3::new(0.1, 0.8, 0.1), 0.05, DVec3::ZERO);
    let fine_near = |s: &LiquidState| leaves_on(s, &high)[1];
    println!(
        "finest leaves at the hanging ball: {} (default band), {} (band 0)",
        fine_near(&both),
        fine_near(&with_off)
    );
    assert!(fine_near(&both) > 20);
    assert_eq!(fine_near(&with_off), 0);
}

/// The single error of a run that must fail.
fn failure(text: &str) -> String {
    let errs = match run(text, 1) {
        Ok(_) => panic!("the run succeeded"),
        Err(e) => e,
    };
    assert_eq!(errs.len(), 1, "{errs:?}");
    errs[0].to_string()
}

fn contains_all(m: &str, parts: &[&str]) {
    for p in parts {
        assert!(m.contains(p), "{p:?} missing in: {m}");
    }
}

#[test]
fn bad_input_names_node_port_and_what_was_expected() {
    // An empty group.
    let m = failure(&scene(
        r#"{"id": "g", "type": "collider.group"},"#,
        "",
        "g.collider",
    ));
    println!("{m}");
    contains_all(
        &m,
        &[
            "node \"g\"",
            "inputs a..h",
            "no collider connected (expected at least one)",
        ],
    );
    // A level past the liquid's tree (2 levels: 0..=1).
    let r = r#"{"id": "r", "type": "collider.refine", "params": {"band": 2.0, "level": 3}},"#;
    let m = failure(&scene(
        r,
        r#"{"from": "ball.collider", "to": "r.collider"},"#,
        "r.collider",
    ));
    println!("{m}");
    contains_all(
        &m,
        &[
            "node \"step\"",
            "input collider",
            "collider.refine \"r\"",
            "asks for level 3",
            "levels 0..=1",
        ],
    );
    // The wrong engine kind on an input is caught before anything runs.
    let text = scene(
        r#"{"id": "g", "type": "collider.group"}, {"id": "t", "type": "liquid.tree"},"#,
        r#"{"from": "source.liquid", "to": "t.liquid"}, {"from": "t.tree", "to": "g.a"},"#,
        "g.collider",
    );
    let errs = compile_str(&text, None, &registry()).unwrap_err();
    let m = errs
        .iter()
        .map(|e| e.to_string())
        .collect::<Vec<_>>()
        .join("\n");
    println!("{m}");
    contains_all(&m, &["\"g\"", "\"a\"", "collider", "tree"]);
}
