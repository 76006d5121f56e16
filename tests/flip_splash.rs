//! A kinematic ball entering water across a resolution jump (issue 8's Table 1 scene, small):
//! the water ahead of and around a ball moving at U must not outrun it. The pressure imposes
//! the ball's velocity on the faces it closes; FLIP's change is zero there and G2P leans to PIC
//! by those faces' weight (docs/liquid-step.md, "Solids in the FLIP update"). With P2G's value
//! on the closed faces instead, every step added the ball's lead over the mean of the particles
//! near them, and the water ahead of a 3 m/s ball reached 4.1 m/s within three frames.

mod common;

use common::placed;

use floe::flip::{
    Adaptivity, ColliderBand, Effects, LiquidParams, LiquidSetup, LiquidState, TransferKind,
    COLLIDER,
};
use floe::levelset::Primitive;
use floe::math::{Aabb, DVec3};

const BALL_SPEED: f64 = 3.0;

/// A pool 0.5 × 0.5 × 0.5 m in a 0.75 m tall box at finest voxels of 1/32 m on two levels
/// (level-0 voxels of 0.156 m below the surface band), the ball's band refined to the finest
/// level, one step per frame at 30 frames per second (the ball moves 3.2 finest voxels a
/// step, as in `graphs/deep_pool_drop.json`).
fn pool(adaptive: bool, transfer: TransferKind) -> LiquidState {
    let adaptivity = if adaptive {
        Adaptivity::Adaptive {
            surface_band: 3.0,
            finest_level: 1,
            min_liquid_level: 0,
            colliders: vec![ColliderBand {
                channel: COLLIDER.into(),
                band: 2.0,
                finest_level: 1,
            }],
        }
    } else {
        Adaptivity::Uniform { level: 1 }
    };
    let water = placed(
        Primitive::Box {
            half: DVec3::new(0.25, 0.25, 0.25),
        },
        DVec3::new(0.25, 0.25, 0.25),
        DVec3::ZERO,
    );
    let setup = LiquidSetup {
        bounds: Aabb::new(DVec3::ZERO, DVec3::new(0.5, 0.75, 0.5)),
        finest_voxel: 1.0 / 32.0,
        levels: 2,
        adaptivity,
        fill: vec![water],
        fill_velocity: DVec3::ZERO,
    };
    let params = LiquidParams {
        step_cfl: 5.0,
        transfer,
        ..LiquidParams::default()
    };
    LiquidState::new(&setup, params).unwrap()
}

/// Runs the ball (radius 0.08 m, its bottom 2 cm above the surface, falling at 3 m/s) into the
/// pool for `frames` frames and returns the largest particle speed after each frame.
fn drop_ball(s: &mut LiquidState, frames: usize) -> Vec<f64> {
    let ball = placed(
        Primitive::Sphere { radius: 0.08 },
        DVec3::new(0.25, 0.6, 0.25),
        DVec3::new(0.0, -BALL_SPEED, 0.0),
    );
    let colliders = [ball];
    let effects = Effects {
        colliders: &colliders,
        ..Effects::default()
    };
    (0..frames)
        .map(|f| {
            s.advance(1.0 / 30.0, &effects)
                .unwrap_or_else(|e| panic!("frame {f}: {e}"));
            let v = s.particles.velocities();
            assert!(v.iter().all(|v| v.is_finite()), "frame {f}: non-finite");
            v.iter().fold(0.0f64, |m, v| m.max(v.as_dvec3().length()))
        })
        .collect()
}

/// The ball goes 0.3 m down in three frames, through the surface and the band's jump (its
/// bottom stays 0.2 m above the floor, so no water is squeezed against it): no particle is
/// faster than 1.25 times the ball, adaptive or uniform. Measured: 2.84, 2.77, 2.53 m/s per
/// frame (both); with P2G's value on the closed faces 2.99, 3.23, 4.10 m/s.
#[test]
fn ball_entering_water_across_a_jump_does_not_outrun_itself() {
    for (adaptive, transfer) in [
        (true, TransferKind::Flip { ratio: 0.97 }),
        (false, TransferKind::Flip { ratio: 0.97 }),
    ] {
        let mut s = pool(adaptive, transfer);
        let speeds = drop_ball(&mut s, 3);
        println!(
            "adaptive {adaptive}, {transfer:?}: max particle speed per frame {speeds:.2?} m/s"
        );
        let worst = speeds.iter().cloned().fold(0.0, f64::max);
        assert!(
            worst < 1.25 * BALL_SPEED,
            "adaptive {adaptive}, {transfer:?}: particles reach {worst:.2} m/s ahead of a \
             {BALL_SPEED} m/s ball (per frame {speeds:.2?})"
        );
        assert!(
            worst > 0.5 * BALL_SPEED,
            "the ball did not push the water ({worst:.2} m/s)"
        );
    }
}
