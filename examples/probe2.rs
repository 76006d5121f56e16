use floe::flip::{Adaptivity, Effects, LiquidParams, LiquidSetup, LiquidState, FREE_SURFACE, LIQUID};
use floe::math::{Aabb, DVec3, Vec3};
use floe::particles::Particles;
fn main() {
    let bounds = Aabb::new(DVec3::ZERO, DVec3::splat(0.5));
    let setup = LiquidSetup { bounds, finest_voxel: 1.0 / 20.0, levels: 2,
        adaptivity: Adaptivity::Adaptive { surface_band: 3.0, finest_level: 1, min_liquid_level: 0, colliders: vec![] },
        fill: None, fill_velocity: DVec3::ZERO };
    let mut one = LiquidState::new(&setup, LiquidParams { step_cfl: 5.0, ..LiquidParams::default() }).unwrap();
    let mut p = Particles::from_positions(vec![Vec3::new(0.25, 0.45, 0.25)], vec![Vec3::ZERO]).unwrap();
    p.reblock(one.tree.topology()).unwrap();
    one.particles = p;
    for f in 0..6 {
        one.advance(1.0 / 24.0, &Effects::default()).unwrap();
        for name in [FREE_SURFACE, LIQUID] {
            let ch = one.tree.channel::<f32>(name).unwrap();
            let topo = one.tree.topology();
            let mut neg = vec![0usize; 2];
            let mut mn = vec![f32::MAX; 2];
            for l in 0..topo.num_levels() { for b in ch.level(l) { for x in b.iter() { if *x < 0.0 { neg[l as usize] += 1; } mn[l as usize] = mn[l as usize].min(*x); } } }
            println!("frame {f} {name}: negative voxels per level {neg:?} min {mn:?}");
        }
        println!("particles {} at {:?}", one.particles.len(), one.positions().first());
    }
}
