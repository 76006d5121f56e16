//! A kinematic ball moving toward the floor of a resting pool (the end of
//! `graphs/deep_pool_drop.json`): the faces of the floor take the wall's velocity (zero), not
//! the ball's, so no liquid drains through the floor. Before, every face within two voxels of
//! the ball took the ball's velocity, the floor's faces below it too, and the pool drained
//! through them (the deep pool lost 24% of its volume once its ball neared the floor).

mod common;

use common::{block, placed};

use floe::flip::{Adaptivity, ColliderBand, Effects, LiquidParams, LiquidSetup, LiquidState};
use floe::levelset::{Collider, Primitive};
use floe::math::{Aabb, DVec3, TILE};
use floe::tree::face::{face_centre, face_local};

const BALL_SPEED: f64 = 1.0;
const RADIUS: f64 = 0.08;

/// A pool 0.25 m deep in a 0.4 m cube at finest voxels of 1/40 m on two levels, the ball's
/// band refined to the finest level.
fn pool(adaptive: bool) -> LiquidState {
    let adaptivity = if adaptive {
        Adaptivity::Adaptive {
            surface_band: 2.0,
            finest_level: 1,
            min_liquid_level: 0,
            colliders: vec![ColliderBand {
                channel: floe::flip::COLLIDER.into(),
                band: 2.0,
                finest_level: 1,
            }],
        }
    } else {
        Adaptivity::Uniform { level: 1 }
    };
    let setup = LiquidSetup {
        bounds: Aabb::new(DVec3::ZERO, DVec3::splat(0.4)),
        finest_voxel: 1.0 / 40.0,
        levels: 2,
        adaptivity,
        fill: vec![block(DVec3::ZERO, DVec3::new(0.4, 0.25, 0.4))],
        fill_velocity: DVec3::ZERO,
    };
    let params = LiquidParams {
        step_cfl: 5.0,
        ..LiquidParams::default()
    };
    LiquidState::new(&setup, params).unwrap()
}

/// The largest |v_y| on the floor's y-faces (y = 0) within `reach` (horizontally) of the
/// ball's axis whose voxel above lies outside `ball` (a face between two solid voxels is no
/// pressure row and carries no flux), at the finest level, and how many faces that is.
fn floor_speed(s: &LiquidState, ball: &Collider, reach: f64) -> (f64, usize) {
    let topo = s.tree.topology();
    let spec = *s.tree.spec();
    let l = topo.num_levels() - 1;
    let mut worst = 0.0f64;
    let mut n = 0;
    for (b, &tc) in s.velocity.level(l).iter().zip(topo.tile_coords(l)) {
        for (f, &v) in b.iter().enumerate() {
            let (axis, c) = face_local(f);
            if axis != 1 {
                continue;
            }
            let p = face_centre(&spec, l, axis, tc * TILE + c);
            let r = ((p.x - 0.2).powi(2) + (p.z - 0.2).powi(2)).sqrt();
            let above = p + DVec3::new(0.0, 0.5 * spec.voxel_size(l), 0.0);
            if p.y.abs() < 1e-9 && r < reach && ball.distance(above, s.time) > 0.0 {
                worst = worst.max((v as f64).abs());
                n += 1;
            }
        }
    }
    (worst, n)
}

/// The ball (radius 0.08 m, its bottom 7.7 cm above the floor) moves down at 1 m/s for four
/// frames of 1/60 s, its bottom ending 1 cm (0.4 voxels) above the floor: over the last three
/// the floor's faces below it stay at rest and the volume holds, adaptive and uniform.
/// Measured: floor faces at most 0.000 m/s, volume −0.95% adaptive and −0.91% uniform (the
/// water squeezed out of the gap); with the ball's velocity on every face within two voxels of
/// it: 1.000 m/s and −1.91% (adaptive).
#[test]
fn ball_nearing_the_floor_does_not_drain_the_pool() {
    for adaptive in [true, false] {
        let mut s = pool(adaptive);
        let ball = placed(
            Primitive::Sphere { radius: RADIUS },
            DVec3::new(0.2, 0.01 + 4.0 / 60.0 + RADIUS, 0.2),
            DVec3::new(0.0, -BALL_SPEED, 0.0),
        );
        let colliders = [ball];
        let effects = Effects {
            colliders: &colliders,
            ..Effects::default()
        };
        // The first frame projects the particles out of the ball (the fill covered it): the
        // volume is measured from there.
        s.advance(1.0 / 60.0, &effects).unwrap();
        let v0 = s.volume().unwrap();
        let mut speeds = vec![];
        for f in 1..4 {
            s.advance(1.0 / 60.0, &effects)
                .unwrap_or_else(|e| panic!("frame {f}: {e}"));
            let (v, n) = floor_speed(&s, &colliders[0], 0.12);
            speeds.push((v, n, s.volume().unwrap() / v0 - 1.0));
        }
        let v1 = s.volume().unwrap();
        let change = v1 / v0 - 1.0;
        println!(
            "adaptive {adaptive}: floor faces below the ball (max |v_y|, count, volume change) per frame \
             {speeds:.3?}, volume {v0:.5} -> {v1:.5} m³ ({:+.2}%)",
            100.0 * change
        );
        let (worst, n, _) = speeds[2];
        assert!(n > 20, "adaptive {adaptive}: only {n} floor faces found");
        assert!(
            worst < 0.05 * BALL_SPEED,
            "adaptive {adaptive}: the floor's faces below the ball move at {worst:.3} m/s \
             (the ball's velocity leaks into the wall)"
        );
        assert!(
            change.abs() < 0.014,
            "adaptive {adaptive}: the volume changed by {:+.2}%",
            100.0 * change
        );
    }
}
