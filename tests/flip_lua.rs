//! A Lua refinement criterion inside the liquid step: a `refine` kernel's `<name>.criterion`
//! node connected to `liquid.source` and `liquid.step` refines its region in the liquid's
//! tree; a criterion that never asks for anything, or none, changes nothing (bit for bit); a
//! broken kernel fails the step with the node, the input and the kernel named; results are
//! the same at 1 and 2 threads. Below the graph: `flip::refine_tree_with` and a Rust vote (the
//! combination rules), and the time argument of refine kernels.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use floe::flip::{
    refine_tree, refine_tree_with, Adaptivity, LiquidState, RefineCriterion, VoxelVote,
};
use floe::graph::{compile_str, EngineKind, GraphError, PortType, Registry};
use floe::math::{voxel_local, Aabb, DVec3, I64Vec3, Interp, Vec3};
use floe::script::{register_lua_dir, CallContext, Limits, LuaNode, RefineDecision};
use floe::tree::{Action, ChannelSpec, Restriction, TileTree, TreeSpec};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// The probe ball of the tests: centre at t = 0, velocity, radius (m).
const CENTER: [f64; 3] = [0.8, 0.72, 0.1];
const VELOCITY: [f64; 3] = [-0.4, 0.0, 0.0];
const RADIUS: f64 = 0.1;

/// The repository's Lua nodes, plus the files of `extra` (a fresh temporary folder).
fn registry(extra: &[(&str, &str)]) -> Registry {
    let mut reg = Registry::new();
    floe::ops::register_builtins(&mut reg);
    let errors = register_lua_dir(&mut reg, &Path::new(ROOT).join("lua"));
    assert!(errors.is_empty(), "{errors:?}");
    if !extra.is_empty() {
        // One folder per file set: the tests of this file run in parallel.
        let d: PathBuf = std::env::temp_dir().join(format!(
            "floe_flip_lua_{}_{}",
            extra[0].0.trim_end_matches(".lua"),
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        for (f, src) in extra {
            std::fs::write(d.join(f), src).unwrap();
        }
        let errors = register_lua_dir(&mut reg, &d);
        assert!(errors.is_empty(), "{errors:?}");
    }
    reg
}

/// A small dam break (tank 1 × 1 × 0.2 m, finest voxels 1/32 m, 3 levels, a band of 2 voxels)
/// whose step (and source, with `at_source`) takes the criterion node `kernel` (a node type,
/// with its parameters as JSON) when one is given.
fn scene(kernel: Option<(&str, &str)>, at_source: bool) -> String {
    let (node, links) = match kernel {
        Some((ty, params)) => {
            let mut links = String::from(r#"{"from": "crit.criterion", "to": "step.criterion"},"#);
            if at_source {
                links.push_str(r#"{"from": "crit.criterion", "to": "source.criterion"},"#);
            }
            (
                format!(r#"{{"id": "crit", "type": "{ty}", "params": {params}}},"#),
                links,
            )
        }
        None => (String::new(), String::new()),
    };
    format!(
        r#"{{"format": "floe-graph", "version": 1, "fps": 24,
        "nodes": [
          {node}
          {{"id": "column", "type": "collider.box", "params": {{"size": [0.2, 0.2, 0.2], "translation": [0.1, 0.1, 0.1]}}}},
          {{"id": "source", "type": "liquid.source", "params": {{"min": [0, 0, 0], "max": [1.0, 1.0, 0.2], "voxel": 0.03125, "levels": 3, "surface_band": 2.0}}}},
          {{"id": "step", "type": "liquid.step", "params": {{"step_cfl": 5.0, "volume_control": 0.5}}}}
        ],
        "connections": [
          {links}
          {{"from": "column.collider", "to": "source.shape"}}
        ],
        "feedback": [{{"from": "step.liquid", "to": "step.liquid", "initial": "source.liquid"}}],
        "terminals": {{"liquid": "step.liquid"}}}}"#
    )
}

/// The probe kernel `refine_region` keeping the test's ball at level 2.
fn probe() -> (&'static str, String) {
    let v = |a: [f64; 3]| format!("[{}, {}, {}]", a[0], a[1], a[2]);
    (
        "refine_region.criterion",
        format!(
            r#"{{"center": {}, "velocity": {}, "radius": {RADIUS}, "level": 2, "h0": 0.78125}}"#,
            v(CENTER),
            v(VELOCITY)
        ),
    )
}

/// Runs `frames` frames and returns the liquid, or the errors of the failing frame.
fn run(reg: &Registry, text: &str, frames: i64) -> Result<LiquidState, Vec<GraphError>> {
    common::run_liquid(reg, text, frames)
}

/// Finest-level (level 2) leaf voxels of the liquid's tree whose centres lie in the ball at
/// the liquid's time, and the finest-lattice centres in the ball (all of them, if it is
/// resolved).
fn finest_in_ball(s: &LiquidState) -> (usize, usize) {
    let c = DVec3::from(CENTER) + DVec3::from(VELOCITY) * s.time;
    let topo = s.tree.topology();
    let spec = *s.tree.spec();
    let inside = |p: DVec3| (p - c).length() < RADIUS;
    let mut found = 0;
    for id in topo.level_tiles(2) {
        let o = topo.tile_origin_voxel(id).unwrap();
        found += (0..125)
            .filter(|&v| inside(spec.voxel_centre(2, o + voxel_local(v))))
            .count();
    }
    let h = spec.voxel_size(2);
    let lo = ((c - RADIUS - spec.origin) / h).floor().as_i64vec3();
    let hi = ((c + RADIUS - spec.origin) / h).ceil().as_i64vec3();
    let mut lattice = 0;
    for x in lo.x..=hi.x {
        for y in lo.y..=hi.y {
            for z in lo.z..=hi.z {
                lattice += usize::from(inside(spec.voxel_centre(2, I64Vec3::new(x, y, z))));
            }
        }
    }
    (found, lattice)
}

#[test]
fn the_kernels_region_is_refined_in_the_liquids_tree() {
    let reg = registry(&[]);
    let (ty, params) = probe();
    let with = run(&reg, &scene(Some((ty, &params)), true), 4).unwrap();
    let without = run(&reg, &scene(None, false), 4).unwrap();
    let (found, lattice) = finest_in_ball(&with);
    println!(
        "t = {:.3} s: {found} of {lattice} finest voxels in the ball with the kernel, {} without",
        with.time,
        finest_in_ball(&without).0
    );
    assert!(lattice > 100, "{lattice}");
    // The moving ball is resolved at the finest level wherever it is at the liquid's time...
    assert_eq!(found, lattice);
    // ...where the built-in criterion keeps the air coarser.
    assert_eq!(finest_in_ball(&without).0, 0);
    assert!(with.counters.user_votes >= 4, "{:?}", with.counters);
    assert_eq!(without.counters.user_votes, 0);
    with.tree.topology().check_grading().unwrap();
    assert_eq!(
        with.tree.topology().tiles_at(0),
        without.tree.topology().tiles_at(0),
        "the kernel must not grow the domain"
    );
}

const NO_OPINION: &str = r#"return { name = "no_opinion", kernel = { kind = "refine",
  fn = function(px, py, pz, level, sdf, p, t) return COARSEN end } }"#;

#[test]
fn a_criterion_without_opinion_or_none_changes_nothing() {
    let reg = registry(&[("no_opinion.lua", NO_OPINION)]);
    let none = run(&reg, &scene(None, false), 3).unwrap();
    let silent = run(&reg, &scene(Some(("no_opinion.criterion", "{}")), true), 3).unwrap();
    assert_eq!(
        none.counters.user_votes, 0,
        "an unconnected input never calls"
    );
    assert!(silent.counters.user_votes > 0);
    assert_eq!(
        none.tree.topology().to_sets(),
        silent.tree.topology().to_sets()
    );
    let bits = |s: &LiquidState| -> Vec<[u32; 6]> {
        s.particles
            .positions()
            .iter()
            .zip(s.particles.velocities())
            .map(|(p, v)| [p.x, p.y, p.z, v.x, v.y, v.z].map(f32::to_bits))
            .collect()
    };
    assert_eq!(bits(&none), bits(&silent));
    // The column's fill (0.2 m, 6.4 finest voxels wide, against three walls) keeps the finest
    // level only near its free surface.
    let n = none.particles.len();
    assert!(n > 500, "{n} particles");
}

const BAD_VALUE: &str = r#"return { name = "bad_value", kernel = { kind = "refine",
  fn = function(px, py, pz, level, sdf, p, t)
    if py > 0.5 then return 7 end
    return COARSEN
  end } }"#;

const BAD_CALL: &str = r#"return { name = "bad_call", kernel = { kind = "refine",
  fn = function(px, py, pz, level, sdf, p, t)
    if t > 0 then error("no probe at t = " .. t) end
    return COARSEN
  end } }"#;

fn failure(reg: &Registry, ty: &str, at_source: bool) -> String {
    let errs = match run(reg, &scene(Some((ty, "{}")), at_source), 2) {
        Ok(_) => panic!("{ty} ran"),
        Err(e) => e,
    };
    assert_eq!(errs.len(), 1, "{errs:?}");
    errs[0].to_string()
}

#[test]
fn a_broken_kernel_fails_the_step_naming_node_input_and_kernel() {
    let reg = registry(&[("bad_value.lua", BAD_VALUE), ("bad_call.lua", BAD_CALL)]);
    let m = failure(&reg, "bad_value.criterion", false);
    println!("{m}");
    for part in [
        "node \"step\"",
        "input criterion",
        "refine kernel \"bad_value\"",
        "(node \"crit\")",
        "bad_value.lua:2:",
        "must return COARSEN (-1), KEEP (0) or REFINE (1), got 7",
    ] {
        assert!(m.contains(part), "{part:?} missing in: {m}");
    }
    // At the source, the first tree's refinement fails the same way.
    let m = failure(&reg, "bad_value.criterion", true);
    assert!(
        m.contains("node \"source\"") && m.contains("bad_value"),
        "{m}"
    );
    // A Lua error (at t > 0: frame 0's step) carries the script's message and line.
    let m = failure(&reg, "bad_call.criterion", true);
    println!("{m}");
    assert!(m.contains("node \"step\""), "{m}");
    assert!(
        m.contains("bad_call.lua:3:") && m.contains("no probe at t = 0.0416"),
        "{m}"
    );
    // Wrong kinds are caught before anything runs: a force kernel has no criterion form, and a
    // collider is not a criterion.
    let bad = scene(Some(("vortex_force.criterion", "{}")), false);
    assert!(compile_str(&bad, None, &reg).is_err());
    let bad = scene(None, false).replace(
        r#"{"from": "column.collider", "to": "source.shape"}"#,
        r#"{"from": "column.collider", "to": "source.shape"}, {"from": "column.collider", "to": "step.criterion"}"#,
    );
    let errs = compile_str(&bad, None, &reg).unwrap_err();
    assert!(
        errs.iter().any(|e| e.to_string().contains("criterion")),
        "{errs:?}"
    );
}

#[test]
fn refine_kernels_register_a_criterion_form() {
    let reg = registry(&[]);
    let spec = reg.get("refine_region.criterion").unwrap().spec();
    assert!(spec.inputs.is_empty());
    assert_eq!(spec.outputs.len(), 1);
    assert_eq!(spec.outputs[0].name, "criterion");
    assert_eq!(spec.outputs[0].ty, PortType::Engine(EngineKind::Criterion));
    let names: Vec<&str> = spec.params.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(names, ["center", "velocity", "radius", "level", "h0"]);
    assert!(reg.get("refine_band.criterion").is_some());
    assert!(reg.get("vortex_force.criterion").is_none());
    for ty in ["liquid.step", "liquid.source"] {
        let spec = reg.get(ty).unwrap().spec();
        let port = spec.inputs.iter().find(|p| p.name == "criterion").unwrap();
        assert_eq!(port.ty, PortType::Engine(EngineKind::Criterion));
        assert!(!port.required, "{ty}: the criterion must be optional");
    }
    // A parameter out of its declared range is caught before anything runs.
    let bad = scene(
        Some(("refine_region.criterion", r#"{"radius": -1}"#)),
        false,
    );
    let errs = compile_str(&bad, None, &reg).unwrap_err();
    assert!(
        errs.iter().any(|e| e.to_string().contains("radius")),
        "{errs:?}"
    );
}

#[test]
fn one_and_two_threads_give_the_same_liquid() {
    let reg = registry(&[]);
    let (ty, params) = probe();
    let text = scene(Some((ty, &params)), true);
    let at = |n: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap();
        pool.install(|| run(&reg, &text, 3).unwrap())
    };
    let (a, b) = (at(1), at(2));
    assert_eq!(a.tree.topology().to_sets(), b.tree.topology().to_sets());
    let bits = |s: &LiquidState| -> Vec<u32> {
        s.particles
            .positions()
            .iter()
            .flat_map(|p| [p.x, p.y, p.z].map(f32::to_bits))
            .collect()
    };
    assert_eq!(bits(&a), bits(&b));
}

// ---- Below the graph: the combination rules, with a vote written in Rust. ----

/// A 2×2×1-tile box of 1 m level-0 voxels, 3 levels, a flat liquid surface at y = 4.6.
fn flat_tree() -> TileTree {
    let spec = TreeSpec::new(DVec3::ZERO, 1.0, 3).unwrap();
    let roots: Vec<I64Vec3> = [(0, 0), (1, 0), (0, 1), (1, 1)]
        .iter()
        .map(|&(x, y)| I64Vec3::new(x, y, 0))
        .collect();
    let mut tree = TileTree::new(spec, &roots).unwrap();
    tree.add_channel(ChannelSpec::new(
        "phi",
        1e3f32,
        Restriction::Mean,
        Interp::Linear,
    ))
    .unwrap();
    tree.fill(|p| (p.y - 4.6) as f32, "phi").unwrap();
    tree
}

fn criterion() -> RefineCriterion {
    RefineCriterion {
        liquid_channel: "phi".into(),
        adaptivity: Adaptivity::Adaptive {
            surface_band: 2.0,
            finest_level: 2,
            min_liquid_level: 0,
            colliders: vec![],
        },
        domain: Some(Aabb::new(DVec3::splat(1.0), DVec3::new(9.0, 9.0, 4.0))),
        liquid_slack: 0.0,
    }
}

/// Refines deep in the liquid inside `region`, votes `elsewhere` outside it; checks what it is
/// asked (leaf voxels in the domain, their centres, levels and level-set values).
struct RegionVote<'a> {
    tree: &'a TileTree,
    region: Aabb,
    elsewhere: Action,
    asked: AtomicUsize,
}

impl VoxelVote for RegionVote<'_> {
    fn vote(
        &self,
        time: f64,
        pos: &[Vec3],
        level: &[u8],
        sdf: &[f32],
        out: &mut [Action],
    ) -> Result<(), String> {
        assert_eq!(time, 1.5);
        let topo = self.tree.topology();
        let phi = self.tree.channel::<f32>("phi").unwrap();
        for i in 0..pos.len() {
            let p = pos[i].as_dvec3();
            let (id, v) = topo.locate(p).unwrap();
            assert_eq!(
                id.level, level[i],
                "voxel {i} at {p} is not a leaf of its level"
            );
            assert_eq!(phi.block(id).unwrap()[v as usize], sdf[i]);
            assert!(
                p.cmpgt(DVec3::splat(0.5)).all() && p.y < 9.5,
                "{p} is outside"
            );
            let c = self.tree.spec().voxel_centre(
                level[i],
                topo.tile_origin_voxel(id).unwrap() + voxel_local(v as usize),
            );
            assert!((c.as_vec3() - pos[i]).length() < 1e-5);
            out[i] = if self.region.contains(p) {
                Action::Refine
            } else {
                self.elsewhere
            };
        }
        self.asked.fetch_add(pos.len(), Ordering::Relaxed);
        Ok(())
    }
}

fn leaf_level(tree: &TileTree, p: DVec3) -> u8 {
    tree.topology().locate(p).unwrap().0.level
}

/// Applies the criterion (with the vote) until the topology stops changing.
fn settle(tree: &mut TileTree, vote: Option<&dyn VoxelVote>) {
    for _ in 0..6 {
        let before = tree.topology().to_sets();
        refine_tree_with(tree, &criterion(), vote.map(|v| (v, 1.5))).unwrap();
        tree.fill(|p| (p.y - 4.6) as f32, "phi").unwrap();
        if tree.topology().to_sets() == before {
            return;
        }
    }
    panic!("did not settle");
}

#[test]
fn a_vote_combines_with_the_criterion_refine_over_keep_over_coarsen() {
    let mut plain = flat_tree();
    settle(&mut plain, None);
    // Deep liquid (y ≈ 1.5) and far air (y ≈ 9) are level 0 for the criterion alone.
    let deep = DVec3::new(6.5, 1.5, 2.1);
    let far = DVec3::new(2.5, 8.7, 2.1);
    assert_eq!(leaf_level(&plain, deep), 0);

    // Refine in a region deep in the liquid; no opinion elsewhere: the same tree as the
    // criterion's outside the region's reach.
    let mut tree = flat_tree();
    for _ in 0..5 {
        let snapshot = tree.clone();
        let vote = RegionVote {
            tree: &snapshot,
            region: Aabb::new(DVec3::new(6.0, 1.0, 1.0), DVec3::new(7.0, 2.0, 3.0)),
            elsewhere: Action::Coarsen,
            asked: AtomicUsize::new(0),
        };
        refine_tree_with(&mut tree, &criterion(), Some((&vote, 1.5))).unwrap();
        tree.fill(|p| (p.y - 4.6) as f32, "phi").unwrap();
        assert!(vote.asked.load(Ordering::Relaxed) > 0);
    }
    assert_eq!(leaf_level(&tree, deep), 2);
    assert_eq!(leaf_level(&tree, far), leaf_level(&plain, far));
    assert_eq!(
        leaf_level(&tree, DVec3::new(3.3, 4.61, 2.1)),
        2,
        "the surface band stays"
    );
    tree.topology().check_grading().unwrap();

    // A vote of KEEP everywhere holds the region although the criterion would coarsen it.
    let snapshot = tree.clone();
    let keep = RegionVote {
        tree: &snapshot,
        region: Aabb::new(DVec3::ZERO, DVec3::ZERO),
        elsewhere: Action::Keep,
        asked: AtomicUsize::new(0),
    };
    refine_tree_with(&mut tree, &criterion(), Some((&keep, 1.5))).unwrap();
    assert_eq!(tree.topology().to_sets(), snapshot.topology().to_sets());
    // Without it, the region coarsens back (a whole tile agrees).
    refine_tree(&mut tree, &criterion()).unwrap();
    assert_eq!(leaf_level(&tree, deep), 1);

    // REFINE everywhere never refines outside the domain nor grows the level-0 tiles.
    let mut tree = flat_tree();
    for _ in 0..3 {
        let snapshot = tree.clone();
        let all = RegionVote {
            tree: &snapshot,
            region: Aabb::new(DVec3::splat(-100.0), DVec3::splat(100.0)),
            elsewhere: Action::Refine,
            asked: AtomicUsize::new(0),
        };
        refine_tree_with(&mut tree, &criterion(), Some((&all, 1.5))).unwrap();
    }
    assert_eq!(tree.topology().tiles_at(0), 4);
    // Outside the domain only the grading refines: one level, next to level-2 tiles.
    assert_eq!(
        leaf_level(&tree, DVec3::new(0.5, 5.0, 2.0)),
        1,
        "outside the domain"
    );
    assert_eq!(leaf_level(&tree, DVec3::new(0.95, 5.0, 2.0)), 1);
    assert_eq!(leaf_level(&tree, DVec3::new(1.05, 5.0, 2.0)), 2);
    assert_eq!(leaf_level(&tree, DVec3::new(5.0, 5.0, 2.0)), 2);
}

#[test]
fn refine_kernels_receive_the_simulation_time() {
    let forms = [
        "fn = function(px, py, pz, level, sdf, p, t) if t > 2 then return REFINE end return KEEP end",
        "make = function(p, t) return function() if t > 2 then return REFINE end return KEEP end end",
        "batch = function(n, P, L, S, O, p, t) if t > 2 then for i = 0, n - 1 do buffer.writei8(O, i, REFINE) end end end",
        // Written before the time argument existed: still runs.
        "fn = function(px, py, pz, level, sdf, p) return COARSEN end",
    ];
    for (k, form) in forms.iter().enumerate() {
        let src = format!("return {{ name = \"t{k}\", kernel = {{ kind = \"refine\", {form} }} }}");
        let node = LuaNode::from_source("t.lua", &src, Limits::default()).unwrap();
        let n = 3000;
        let pos = vec![Vec3::ZERO; n];
        let level = vec![0u8; n];
        let sdf = vec![0f32; n];
        for (t, want) in [(1.0, RefineDecision::Keep), (2.5, RefineDecision::Refine)] {
            let want = if k == 3 {
                RefineDecision::Coarsen
            } else {
                want
            };
            let mut out = vec![RefineDecision::Keep; n];
            let ctx = CallContext::new("n", 0, t);
            node.apply_refine(&ctx, &BTreeMap::new(), &pos, &level, &sdf, &mut out)
                .unwrap();
            assert!(out.iter().all(|&d| d == want), "{form} at t = {t}");
        }
    }
}
