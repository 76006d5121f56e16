//! Lua refinement criteria as graph values: a `refine` kernel with its parameter values and
//! the graph node that made it, which the liquid step asks about its leaf voxels at every
//! refinement (the `criterion` engine value that `<name>.criterion` nodes make and
//! `liquid.step`'s `criterion` input takes).
//!
//! ```no_run
//! use floe::script::{LuaCriterion, LuaNode, RefineDecision};
//! use glam::Vec3;
//! use std::collections::BTreeMap;
//!
//! let node = LuaNode::load("lua/refine_region.lua".as_ref())?;
//! let crit = LuaCriterion::new(&node, "probe", BTreeMap::new())?;
//! let mut out = [RefineDecision::Keep; 2];
//! crit.apply(0, 0.5, &[Vec3::ZERO, Vec3::ONE], &[0, 1], &[0.1, -0.2], &mut out)?;
//! # Ok::<(), floe::script::ScriptError>(())
//! ```

use std::collections::BTreeMap;

use glam::Vec3;

use super::error::ScriptError;
use super::run::{CallContext, RefineDecision};
use super::spec::{KernelKind, LuaNode};
use super::types::ScriptValue;

/// A Lua `refine` kernel bound to its parameter values (checked when it is made) and to the
/// graph node that made it (named in errors, and the seed of its `math.random`).
#[derive(Clone, Debug)]
pub struct LuaCriterion {
    node: LuaNode,
    node_id: String,
    seed: u64,
    params: BTreeMap<String, ScriptValue>,
}

impl LuaCriterion {
    /// Binds `node`'s refine kernel to `params` (missing ones take their defaults), for the
    /// graph node `node_id` (whose id seeds `math.random`, as [`CallContext::new`] does, so the
    /// numbers do not depend on the frame the criterion was made in). Errors name the node:
    /// not a refine kernel, an unknown parameter, a wrong type or range.
    pub fn new(
        node: &LuaNode,
        node_id: &str,
        params: BTreeMap<String, ScriptValue>,
    ) -> Result<LuaCriterion, ScriptError> {
        let ctx = CallContext::new(node_id, 0, 0.0);
        if node.kernel != Some(KernelKind::Refine) {
            return Err(ScriptError::Port {
                node: node_id.to_string(),
                file: node.file.clone(),
                port: "kernel".into(),
                message: "a criterion needs a 'refine' kernel".into(),
            });
        }
        let params = node
            .resolve(&ctx, &node.params, &params, "parameter")?
            .into_iter()
            .collect();
        Ok(LuaCriterion {
            node: node.clone(),
            node_id: node_id.to_string(),
            seed: ctx.seed,
            params,
        })
    }

    /// The Lua node whose kernel this is (its `type_name` and `file` name it in messages).
    pub fn kernel(&self) -> &LuaNode {
        &self.node
    }

    /// The graph node that made the criterion.
    pub fn node_id(&self) -> &str {
        &self.node_id
    }

    /// The parameter values, defaults filled in.
    pub fn params(&self) -> &BTreeMap<String, ScriptValue> {
        &self.params
    }

    /// Runs the kernel on `pos.len()` voxels at simulation time `time` (the kernel's `t`) in
    /// frame `frame` (which, with the node's seed and the batch, seeds `math.random`); the same
    /// fixed batches as [`LuaNode::apply_refine`], so the result does not depend on the thread
    /// count. On error `out` is partly written and must be discarded.
    pub fn apply(
        &self,
        frame: i64,
        time: f64,
        pos: &[Vec3],
        level: &[u8],
        sdf: &[f32],
        out: &mut [RefineDecision],
    ) -> Result<(), ScriptError> {
        let ctx = CallContext {
            node_id: self.node_id.clone(),
            frame,
            time,
            seed: self.seed,
        };
        self.node
            .apply_refine(&ctx, &self.params, pos, level, sdf, out)
    }
}
