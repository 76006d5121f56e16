//! Helpers shared by the integration tests that run the `graphrun` binary from the repository
//! root (each test crate uses only some of them).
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
