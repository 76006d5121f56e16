//! The cost of a Lua refinement criterion in the liquid step's refinement: one
//! `flip::refine_tree_with` pass over a dam break's tree without a vote, with a Rust vote of no
//! opinion (the gather/scatter of the leaf voxels alone), and with lua/refine_region.lua (the
//! same gather plus the Lua kernel, through `LuaCriterion`, as `liquid.step` calls it).
//!
//! `cargo bench --bench flip_lua -- --warm-up-time 1 --measurement-time 3`

use std::collections::BTreeMap;
use std::path::Path;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use floe::flip::{refine_tree_with, Adaptivity, LiquidParams, LiquidSetup, LiquidState, VoxelVote};
use floe::levelset::{Collider, Motion, Primitive, Transform};
use floe::math::{Aabb, DVec3, Vec3};
use floe::script::{to_script, LuaCriterion, LuaNode, RefineDecision};
use floe::tree::Action;

/// Votes COARSEN (no opinion) everywhere: what the gather and scatter cost.
struct Silent;

impl VoxelVote for Silent {
    fn vote(
        &self,
        _: f64,
        _: &[Vec3],
        _: &[u8],
        _: &[f32],
        out: &mut [Action],
    ) -> Result<(), String> {
        out.fill(Action::Coarsen);
        Ok(())
    }
}

/// The Lua criterion, as `ops::liquid` adapts it.
struct Lua(LuaCriterion);

impl VoxelVote for Lua {
    fn vote(
        &self,
        t: f64,
        pos: &[Vec3],
        level: &[u8],
        sdf: &[f32],
        out: &mut [Action],
    ) -> Result<(), String> {
        let mut d = vec![RefineDecision::Keep; pos.len()];
        self.0
            .apply(0, t, pos, level, sdf, &mut d)
            .map_err(|e| e.to_string())?;
        for (a, d) in out.iter_mut().zip(&d) {
            *a = match d {
                RefineDecision::Coarsen => Action::Coarsen,
                RefineDecision::Keep => Action::Keep,
                RefineDecision::Refine => Action::Refine,
            };
        }
        Ok(())
    }
}

fn bench(c: &mut Criterion) {
    // The dam break of graphs/bench_dam_break.json's shape at 1/48 m, 3 levels.
    let setup = LiquidSetup {
        bounds: Aabb::new(DVec3::ZERO, DVec3::ONE),
        finest_voxel: 1.0 / 48.0,
        levels: 3,
        adaptivity: Adaptivity::Adaptive {
            surface_band: 3.0,
            finest_level: 2,
            min_liquid_level: 0,
            colliders: vec![],
        },
        fill: vec![Collider {
            shape: Primitive::Box {
                half: DVec3::new(0.125, 0.25, 0.5),
            },
            motion: Motion::fixed(Transform {
                translation: DVec3::new(0.125, 0.25, 0.5),
                ..Transform::default()
            }),
        }],
        fill_velocity: DVec3::ZERO,
    };
    let state = LiquidState::new(&setup, LiquidParams::default()).unwrap();
    let leaves: usize = state.tree.level_stats().iter().map(|s| s.leaf_voxels).sum();
    println!(
        "tree: {leaves} leaf voxels, {} tiles",
        state.tree.topology().tile_count()
    );
    let node = LuaNode::load(Path::new("lua/refine_region.lua")).unwrap();
    let mut params = BTreeMap::new();
    let p = |k: &str, v: floe::graph::Value| (k.to_string(), to_script(&v).unwrap());
    params.extend([
        p(
            "center",
            floe::graph::Value::Vec3(DVec3::new(0.7, 0.7, 0.5)),
        ),
        p("radius", floe::graph::Value::Float(0.1)),
        p("h0", floe::graph::Value::Float(25.0 / 48.0)),
    ]);
    let lua = Lua(LuaCriterion::new(&node, "bench", params).unwrap());
    let mut g = c.benchmark_group("flip_lua/refine");
    g.sample_size(10);
    let votes: [(&str, Option<&dyn VoxelVote>); 3] = [
        ("none", None),
        ("silent", Some(&Silent)),
        ("lua_region", Some(&lua)),
    ];
    for (name, vote) in votes {
        g.bench_function(name, |b| {
            b.iter_batched(
                || state.tree.clone(),
                |mut tree| {
                    refine_tree_with(&mut tree, &state.criterion, vote.map(|v| (v, 0.5))).unwrap();
                    tree
                },
                BatchSize::LargeInput,
            )
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
