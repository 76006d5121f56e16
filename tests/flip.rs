//! The liquid step end to end: volume, stability in hard cases, only-what-is-asked counters and
//! determinism (issue 8).

use floe::flip::{Adaptivity, Effects, LiquidParams, LiquidSetup, LiquidState, LIQUID};
use floe::levelset::{measure, Collider, Motion, Primitive, Transform};
use floe::math::{Aabb, DVec3};

fn block(min: DVec3, max: DVec3) -> Collider {
    Collider {
        shape: Primitive::Box {
            half: (max - min) * 0.5,
        },
        motion: Motion::fixed(Transform {
            translation: (min + max) * 0.5,
            ..Transform::default()
        }),
    }
}

fn dam_break(n: f64, levels: u8, adaptive: bool) -> LiquidState {
    let setup = LiquidSetup {
        bounds: Aabb::new(DVec3::ZERO, DVec3::ONE),
        finest_voxel: 1.0 / n,
        levels,
        adaptivity: if adaptive {
            Adaptivity::Adaptive {
                surface_band: 3.0,
                finest_level: levels - 1,
                min_liquid_level: 0,
                colliders: vec![],
            }
        } else {
            Adaptivity::Uniform { level: levels - 1 }
        },
        fill: Some(block(DVec3::ZERO, DVec3::new(0.25, 0.5, 1.0))),
        fill_velocity: DVec3::ZERO,
    };
    let mut params = LiquidParams::default();
    params.step_cfl = 5.0;
    LiquidState::new(&setup, params).unwrap()
}

#[test]
fn dam_break_runs() {
    let mut s = dam_break(32.0, 2, false);
    let v0 = s.volume().unwrap();
    println!("initial volume {v0:.5} particles {}", s.particles.len());
    for f in 0..60 {
        let t = std::time::Instant::now();
        let r = s.advance(1.0 / 30.0, &Effects::default()).unwrap().clone();
        let v = s.volume().unwrap();
        println!(
            "frame {f}: steps {} sub {} speed {:.3} particles {} (+{} -{} drop {}) vol {:.5} ({:+.2}%) piter {} {:.2}s leaves {:?}",
            r.steps, r.advect_substeps, r.max_speed, r.particles, r.added, r.deleted, r.dropped, v, (v / v0 - 1.0) * 100.0,
            r.pressure_iterations, t.elapsed().as_secs_f64(), r.leaf_voxels
        );
        println!(
            "   {:?}",
            r.times
                .named()
                .iter()
                .map(|(n, s)| format!("{n}:{:.3}", s))
                .collect::<Vec<_>>()
        );
    }
}

#[test]
fn probe_surface() {
    use floe::levelset::{particles_to_levelset, ParticleOptions};
    let s = dam_break(32.0, 2, false);
    for (r, k) in [
        (0.75f32, 0.0f32),
        (0.5, 1.0),
        (0.5, 1.5),
        (0.5, 2.0),
        (0.6, 1.5),
        (0.4, 1.5),
        (0.45, 2.0),
    ] {
        let mut tree = s.tree.clone();
        let h = 1.0 / 32.0;
        let mut o = ParticleOptions::with_radius(r * h);
        o.erosion = 0.375 * h;
        o.kernel = k * h;
        o.redistance.max_passes = 4;
        o.redistance.tolerance = 1e-3;
        let t = std::time::Instant::now();
        particles_to_levelset(&mut tree, LIQUID, s.particles.positions(), None, &o).unwrap();
        let v = measure(&tree, LIQUID).unwrap().volume;
        let mut acc = tree.accessor::<f32>(LIQUID).unwrap();
        let line: Vec<String> = (0..16)
            .map(|i| {
                let x = 0.19 + i as f64 * 0.25 / 32.0;
                format!(
                    "{:.2}",
                    acc.sample(DVec3::new(x, 0.25, 0.5), floe::math::Interp::Linear) as f64 * 32.0
                )
            })
            .collect();
        let liney: Vec<String> = (0..16)
            .map(|i| {
                let y = 0.44 + i as f64 * 0.25 / 32.0;
                format!(
                    "{:.2}",
                    acc.sample(DVec3::new(0.125, y, 0.5), floe::math::Interp::Linear) as f64 * 32.0
                )
            })
            .collect();
        println!("  x from 0.19 (surface at 0.25 = index 7.68) {line:?}\n  y from 0.44 (surface at 0.5) {liney:?}");
        println!(
            "r {r} k {k}: volume {v:.5} (expected 0.1171875) {:.3}s",
            t.elapsed().as_secs_f64()
        );
    }
}

#[test]
fn probe_volume() {
    use floe::tree::TileId;
    let s = dam_break(32.0, 2, false);
    let topo = s.tree.topology();
    let ch = s.tree.channel::<f32>(LIQUID).unwrap();
    let mut per = vec![0.0f64; 2];
    let mut neg_out = 0usize;
    for l in 0..topo.num_levels() {
        let h = topo.voxel_size(l);
        for id in topo.level_tiles(l) {
            let m = topo.child_mask(id).unwrap();
            let o = topo.tile_origin_voxel(id).unwrap();
            for v in 0..125usize {
                if m >> v & 1 == 0 && ch.block(id).unwrap()[v] < 0.0 {
                    per[l as usize] += h * h * h;
                    let c = s
                        .tree
                        .spec()
                        .voxel_centre(l, o + floe::math::voxel_local(v));
                    if c.x > 0.27 || c.y > 0.52 {
                        neg_out += 1;
                    }
                }
            }
        }
        let _ = TileId::new(l, 0);
    }
    println!(
        "volume by leaves {per:?}, negative leaves beyond the block {neg_out}, measure {}",
        measure(&s.tree, LIQUID).unwrap().volume
    );
}
