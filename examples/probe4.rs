// Sensitivity of the resting-water metric: max particle speed over 5 s for a few fill heights.
use floe::flip::{TransferKind, Adaptivity, Effects, LiquidParams, LiquidSetup, LiquidState};
use floe::levelset::{Collider, Motion, Primitive, Transform};
use floe::math::{Aabb, DVec3};
fn block(min: DVec3, max: DVec3) -> Collider {
    Collider { shape: Primitive::Box { half: (max - min) * 0.5 },
        motion: Motion::fixed(Transform { translation: (min + max) * 0.5, ..Transform::default() }) }
}
fn main() {
    let tops: Vec<f64> = std::env::args().skip(1).map(|a| a.parse().unwrap()).collect();
    for top in tops {
        let bounds = Aabb::new(DVec3::ZERO, DVec3::splat(0.5));
        let setup = LiquidSetup { bounds, finest_voxel: 1.0 / std::env::var("HINV").map(|x| x.parse::<f64>().unwrap()).unwrap_or(16.0), levels: 2,
            adaptivity: Adaptivity::Uniform { level: 1 },
            fill: Some(block(DVec3::new(0.0, 0.1, 0.0), DVec3::new(0.5, top, 0.5))), fill_velocity: DVec3::ZERO };
        let mut s = LiquidState::new(&setup, params()).unwrap();
        let cols = [block(DVec3::ZERO, DVec3::new(0.5, 0.1, 0.5))];
        let e = Effects { colliders: &cols, ..Effects::default() };
        let mut vmax = 0.0f32;
        let mut sum2 = 0.0f64;
        let mut line = String::new();
        let fdt: f64 = std::env::var("FDT").map(|x| x.parse().unwrap()).unwrap_or(0.1);
        let n = (5.0 / fdt).round() as usize;
        for f in 0..n {
            s.advance(fdt, &e).unwrap();
            let v = s.particles.velocities();
            let m = v.iter().map(|v| v.length()).fold(0.0f32, f32::max);
            vmax = vmax.max(m);
            sum2 = v.iter().map(|v| v.length_squared() as f64).sum::<f64>() / v.len() as f64;
            if f % (n / 10) == n / 10 - 1 { line += &format!(" {m:.2}"); }
        }
        println!("top {top}: max {vmax:.3} final rms {:.4} per-0.5s max:{line}", sum2.sqrt());
    }
}

fn params() -> LiquidParams {
    let mut p = LiquidParams { step_cfl: 5.0, ..LiquidParams::default() };
    if let Ok(r) = std::env::var("FLIPR") { p.transfer = if r == "apic" { TransferKind::Apic } else { TransferKind::Flip { ratio: r.parse().unwrap() } }; }
    if let Ok(r) = std::env::var("SCFL") { p.step_cfl = r.parse().unwrap(); }
    if let Ok(r) = std::env::var("TMIN") { p.pressure.theta_min = r.parse().unwrap(); }
    p
}
