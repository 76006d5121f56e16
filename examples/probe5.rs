// A single particle falling under gravity in an empty adaptive box: how far it falls in 0.25 s.
use floe::flip::{Adaptivity, Effects, LiquidParams, LiquidSetup, LiquidState};
use floe::math::{Aabb, DVec3, Vec3};
use floe::particles::Particles;
fn main() {
    let bounds = Aabb::new(DVec3::ZERO, DVec3::splat(0.5));
    let setup = LiquidSetup { bounds, finest_voxel: 1.0 / 20.0, levels: 2,
        adaptivity: Adaptivity::Adaptive { surface_band: 3.0, finest_level: 1, min_liquid_level: 0, colliders: vec![] },
        fill: None, fill_velocity: DVec3::ZERO };
    let mut one = LiquidState::new(&setup, LiquidParams { step_cfl: 5.0, ..LiquidParams::default() }).unwrap();
    let y0: f32 = std::env::var("Y0").map(|x| x.parse().unwrap()).unwrap_or(0.45);
    let mut p = Particles::from_positions(vec![Vec3::new(0.25, y0, 0.25)], vec![Vec3::ZERO]).unwrap();
    p.reblock(one.tree.topology()).unwrap();
    one.particles = p;
    for f in 0..6 {
        one.advance(1.0 / 24.0, &Effects::default()).unwrap();
        let q = one.positions();
        println!("frame {f}: {} particles, first at {:?} v {:?} steps {}", q.len(), q.first(), one.particles.velocities().first(), one.last.steps);
    }
}
