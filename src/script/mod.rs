//! The Lua bridge: sandboxed Luau states, Lua node declarations, graph-level evaluation and
//! per-element kernels over particles and voxels.
//!
//! A file in `lua/` returns a node description (name, typed inputs/outputs/params, docs, an
//! `evaluate` function and/or a `kernel`); [`LuaNode::load`] validates it and every error names
//! the file and line. Kernels run in fixed-size batches on the rayon pool with one state per
//! worker thread and give the same results at any thread count. The API reference, the
//! sandbox rules and the flavour measurement are in `docs/lua.md`.
//!
//! ```no_run
//! use floe::script::{CallContext, LuaNode};
//! use glam::Vec3;
//! use std::collections::BTreeMap;
//!
//! let node = LuaNode::load("lua/vortex_force.lua".as_ref())?;
//! let pos = vec![Vec3::new(1.0, 0.0, 0.0); 10_000];
//! let vel = vec![Vec3::ZERO; 10_000];
//! let mut accel = vec![Vec3::ZERO; 10_000];
//! let ctx = CallContext::new("vortex1", 0, 0.0);
//! node.apply_force(&ctx, &BTreeMap::new(), &pos, &vel, 0.0, &mut accel)?;
//! # Ok::<(), floe::script::ScriptError>(())
//! ```

mod criterion;
mod error;
mod graph_node;
mod run;
mod sandbox;
mod spec;
mod types;

pub use criterion::LuaCriterion;
pub use error::ScriptError;
pub use graph_node::{register_lua_dir, to_graph, to_script, GraphMode, LuaNodeType};
pub use run::{clear_thread_states, CallContext, RefineDecision, BATCH};
pub use sandbox::{mix_seed, HostRng, Limits};
pub use spec::{load_dir, KernelForm, KernelKind, LuaNode, PortSpec};
pub use types::{parse_port_type, port_types, PortType, ScriptValue};

/// The prelude every node sees (vec3 math and helpers), built into the binary.
pub const PRELUDE: &str = include_str!("../../lua/prelude.lua");
