//! Helpers shared by the integration tests: running the `graphrun` binary from the repository
//! root, and placing colliders (each test crate uses only some of them).
#![allow(dead_code)]

use std::process::{Command, Output};

/// The repository root: graphs, nodes and lua paths in the tests are relative to it.
pub const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// Runs `graphrun` with `args` from the repository root.
pub fn graphrun(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_graphrun"))
        .current_dir(ROOT)
        .args(args)
        .output()
        .expect("graphrun starts")
}

/// Process output as text.
pub fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// A collider of `shape` placed at `at`, moving at `velocity`.
pub fn placed(
    shape: floe::levelset::Primitive,
    at: floe::math::DVec3,
    velocity: floe::math::DVec3,
) -> floe::levelset::Collider {
    use floe::levelset::{Collider, Motion, Transform};
    Collider {
        shape,
        motion: Motion {
            velocity,
            ..Motion::fixed(Transform {
                translation: at,
                ..Transform::default()
            })
        },
    }
}

/// An axis-aligned box collider from `min` to `max`, at rest.
pub fn block(min: floe::math::DVec3, max: floe::math::DVec3) -> floe::levelset::Collider {
    placed(
        floe::levelset::Primitive::Box {
            half: (max - min) * 0.5,
        },
        (min + max) * 0.5,
        floe::math::DVec3::ZERO,
    )
}

/// Compiles `text` with `reg`, runs frames `0..frames` and returns the terminal `liquid` of
/// the last one, or the errors of the failing frame.
pub fn run_liquid(
    reg: &floe::graph::Registry,
    text: &str,
    frames: i64,
) -> Result<floe::flip::LiquidState, Vec<floe::graph::GraphError>> {
    use floe::graph::{compile_str, ExecOptions, Executor, Value};
    let plan = compile_str(text, None, reg).unwrap_or_else(|e| panic!("{e:#?}"));
    let mut ex = Executor::new(&plan, ExecOptions::default()).unwrap();
    let mut last = None;
    for f in 0..frames {
        let r = ex.run_frame(f)?;
        last = r
            .terminals
            .into_iter()
            .find(|(n, _)| n.as_ref() == "liquid")
            .and_then(|(_, v)| v);
    }
    match last {
        Some(Value::Engine(e)) => Ok(e
            .get::<floe::flip::LiquidState>()
            .expect("a liquid")
            .clone()),
        other => panic!("no liquid: {other:?}"),
    }
}
