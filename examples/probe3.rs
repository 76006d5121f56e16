use floe::flip::{Adaptivity, Effects, LiquidParams, LiquidSetup, LiquidState};
use floe::levelset::{Collider, Motion, Primitive, Transform};
use floe::math::{Aabb, DVec3};
fn block(min: DVec3, max: DVec3) -> Collider {
    Collider { shape: Primitive::Box { half: (max - min) * 0.5 },
        motion: Motion::fixed(Transform { translation: (min + max) * 0.5, ..Transform::default() }) }
}
fn main() {
    let bounds = Aabb::new(DVec3::ZERO, DVec3::splat(0.5));
    let setup = LiquidSetup { bounds, finest_voxel: 1.0 / 16.0, levels: 2,
        adaptivity: Adaptivity::Uniform { level: 1 },
        fill: Some(block(DVec3::new(0.0, 0.1, 0.0), DVec3::new(0.5, 0.3, 0.5))), fill_velocity: DVec3::ZERO };
    let mut s = LiquidState::new(&setup, LiquidParams { step_cfl: 5.0, ..LiquidParams::default() }).unwrap();
    let cols = [block(DVec3::ZERO, DVec3::new(0.5, 0.1, 0.5))];
    let e = Effects { colliders: &cols, ..Effects::default() };
    for f in 0..50 {
        s.advance(0.1, &e).unwrap();
        let (mut best, mut at) = (0.0f32, 0usize);
        for (i, v) in s.particles.velocities().iter().enumerate() { if v.length() > best { best = v.length(); at = i; } }
        if f % 5 == 4 { println!("frame {f}: max {best:.3} at {:.3?} v {:.3?} particles {}", s.positions()[at], s.particles.velocities()[at], s.particles.len()); }
    }
}
