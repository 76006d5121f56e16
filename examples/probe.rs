use floe::flip::{Adaptivity, Effects, LiquidParams, LiquidSetup, LiquidState, FREE_SURFACE, LIQUID};
use floe::levelset::{Collider, Motion, Primitive, Transform};
use floe::math::{Aabb, DVec3, Interp};
use floe::tree::Accessor;

fn main() {
    let w: f64 = std::env::var("BOXW").ok().and_then(|x| x.parse().ok()).unwrap_or(1.0);
    let bounds = Aabb::new(DVec3::ZERO, DVec3::new(w, 1.5, w));
    let fill = Collider {
        shape: Primitive::Box { half: DVec3::new(0.5 * w, 0.55, 0.5 * w) },
        motion: Motion::fixed(Transform { translation: DVec3::new(0.5 * w, 0.55, 0.5 * w), ..Transform::default() }),
    };
    let setup = LiquidSetup {
        bounds,
        finest_voxel: 1.0 / 32.0,
        levels: 3,
        adaptivity: Adaptivity::Adaptive { surface_band: 3.0, finest_level: 2, min_liquid_level: 0, colliders: vec![] },
        fill: Some(fill),
        fill_velocity: DVec3::ZERO,
    };
    let params = LiquidParams { step_cfl: 5.0, ..LiquidParams::default() };
    let mut s = LiquidState::new(&setup, params).unwrap();
    let probe = |s: &LiquidState| {
        let topo = s.tree.topology();
        for name in [FREE_SURFACE, LIQUID] {
            let ch = s.tree.channel::<f32>(name).unwrap();
            let mut a = Accessor::new(topo, ch);
            for x in [0.5, 0.05, 0.01] {
                let line: Vec<String> = (-2..14)
                    .map(|i| {
                        let y = i as f64 * 0.1 + 0.01;
                        let p = DVec3::new(x, y, 0.5);
                        let lv = a.locate(p).map(|(t, _)| t.level).unwrap_or(9);
                        format!("{:.2}@{}", a.sample(p, Interp::Linear), lv)
                    })
                    .collect();
                println!("{name} x={x}: {}", line.join(" "));
            }
        }
        println!("volume {:.4} particles {}", s.volume().unwrap(), s.particles.len());
    };
    probe(&s);
    let ball = Collider {
        shape: Primitive::Sphere { radius: 0.1 },
        motion: Motion { velocity: DVec3::new(0.0, -3.0, 0.0), ..Motion::fixed(Transform { translation: DVec3::new(0.5, 1.35, 0.5), ..Transform::default() }) },
    };
    let cols = [ball];
    let with = std::env::var("BALL").is_ok();
    for f in 0..3 {
        let e = Effects { colliders: if with { &cols } else { &[] }, ..Effects::default() };
        s.advance(1.0 / 30.0, &e).unwrap();
        println!("frame {f}: volume {:.4} maxspeed {:.3} steps {} leaves {:?}", s.volume().unwrap(), s.last.max_speed, s.last.steps, s.last.leaf_voxels);
    }
    probe(&s);
    println!("{:?}", s.last.leaf_voxels);
}
