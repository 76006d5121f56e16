//! Running Lua nodes: graph-level `evaluate`, and per-element kernels in parallel batches.
//!
//! Each worker thread keeps one sandboxed state per node (a `thread_local!` cache keyed by the
//! node's load id), created on first use. Kernels cut their elements into fixed-size batches;
//! a batch's data is copied into Luau `buffer`s (no Lua value per element), a driver loop in
//! Lua calls the node's function once per element with plain numbers, and the results land at
//! the batch's fixed position. The RNG of a batch is seeded from the node seed, the frame and
//! the batch index, so results do not depend on the number of threads.

use super::error::{line_in, ScriptError};
use super::sandbox::{arm_budget, mix_seed, new_state, HostRng};
use super::spec::{lua_error, run_file, KernelForm, KernelKind, LuaNode, PortSpec};
use super::types::{is_engine, PortType, ScriptValue};
use super::PRELUDE;
use glam::Vec3;
use mlua::{Buffer, Function, Lua, Table, Value};
use rayon::prelude::*;
use std::cell::RefCell;
use std::collections::{BTreeMap, HashMap};
use std::io::{Read, Seek, SeekFrom};
use std::sync::atomic::{AtomicBool, Ordering};

/// Elements per kernel batch. Fixed, so batch boundaries (and RNG seeds) do not depend on the
/// thread count.
pub const BATCH: usize = 2048;

/// What the host tells a node about the call: which node instance, which frame.
#[derive(Clone, Debug, PartialEq)]
pub struct CallContext {
    /// The graph node id, named in every runtime error.
    pub node_id: String,
    pub frame: i64,
    /// Simulation time in seconds.
    pub time: f64,
    /// Seed of this node instance; `math.random` is seeded from it and the frame.
    pub seed: u64,
}

impl CallContext {
    /// A context whose seed is derived from the node id (FNV-1a), so that two nodes of the
    /// same type draw different numbers and a node draws the same numbers on every run.
    pub fn new(node_id: &str, frame: i64, time: f64) -> CallContext {
        let seed = node_id.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
        });
        CallContext {
            node_id: node_id.to_string(),
            frame,
            time,
            seed,
        }
    }

    fn frame_seed(&self) -> u64 {
        mix_seed(self.seed, self.frame as u64)
    }
}

/// A voxel's refinement decision as returned by a `refine` kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(i8)]
pub enum RefineDecision {
    Coarsen = -1,
    Keep = 0,
    Refine = 1,
}

const DRIVER_FILE: &str = "floe kernel driver";

/// The Lua side of each kernel kind: read a batch from buffers, call `f` per element with
/// plain numbers, write the results back. `buffer.*` calls compile to fast calls.
const DRIVERS: &str = r#"
local force = function(f, n: number, t: number, p, P: buffer, V: buffer, S: buffer, L: buffer, O: buffer)
  for i = 0, n - 1 do
    local o = 12 * i
    local ax, ay, az = f(buffer.readf32(P, o), buffer.readf32(P, o + 4), buffer.readf32(P, o + 8),
      buffer.readf32(V, o), buffer.readf32(V, o + 4), buffer.readf32(V, o + 8), t, p)
    buffer.writef32(O, o, ax)
    buffer.writef32(O, o + 4, ay)
    buffer.writef32(O, o + 8, az)
  end
end
local velocity = function(f, n: number, t: number, p, P: buffer, V: buffer, S: buffer, L: buffer, O: buffer)
  for i = 0, n - 1 do
    local o = 12 * i
    local vx, vy, vz = f(buffer.readf32(P, o), buffer.readf32(P, o + 4), buffer.readf32(P, o + 8), t, p)
    buffer.writef32(O, o, vx)
    buffer.writef32(O, o + 4, vy)
    buffer.writef32(O, o + 8, vz)
  end
end
local refine = function(f, n: number, t: number, p, P: buffer, V: buffer, S: buffer, L: buffer, O: buffer)
  for i = 0, n - 1 do
    local o = 12 * i
    local d = f(buffer.readf32(P, o), buffer.readf32(P, o + 4), buffer.readf32(P, o + 8),
      buffer.readu8(L, i), buffer.readf32(S, 4 * i), p, t)
    if d ~= -1 and d ~= 0 and d ~= 1 then
      error("refine kernel must return COARSEN (-1), KEEP (0) or REFINE (1), got " .. tostring(d), 0)
    end
    buffer.writei8(O, i, d)
  end
end
return force, velocity, refine
"#;

/// One node's state on one worker thread.
struct NodeState {
    lua: Lua,
    evaluate: Option<Function>,
    kernel: Option<Function>,
    driver: Option<Function>,
    /// Buffers P (positions), V (velocities), S (sdf), L (levels), O (output) of one batch.
    bufs: Option<[Buffer; 5]>,
    /// Host-side staging bytes, reused across batches.
    scratch: Vec<u8>,
}

thread_local! {
    static STATES: RefCell<HashMap<u64, NodeState>> = RefCell::new(HashMap::new());
}

/// Drops this thread's cached Lua states (all nodes). States are otherwise kept for the
/// thread's lifetime so that a node compiles once per worker.
pub fn clear_thread_states() {
    STATES.with(|s| s.borrow_mut().clear());
}

impl NodeState {
    fn new(node: &LuaNode, ctx: &CallContext) -> Result<NodeState, ScriptError> {
        let lua = new_state(&node.limits, PRELUDE).map_err(|e| ScriptError::Runtime {
            node: ctx.node_id.clone(),
            file: node.file.clone(),
            line: None,
            message: format!("cannot create a Lua state: {e}"),
        })?;
        let table = run_file(&lua, &node.file, &node.source, &node.limits, &ctx.node_id)?;
        let get = |t: &Table, k: &str| t.raw_get::<Option<Function>>(k).ok().flatten();
        let evaluate = get(&table, "evaluate");
        let kernel = table
            .raw_get::<Option<Table>>("kernel")
            .ok()
            .flatten()
            .and_then(|k| {
                get(&k, "fn")
                    .or_else(|| get(&k, "make"))
                    .or_else(|| get(&k, "batch"))
            });
        // The file is run again in each worker's state; a description that came out differently
        // than at load time (it is code, after all) is an error, not a panic later.
        if evaluate.is_some() != node.has_evaluate || kernel.is_some() != node.kernel.is_some() {
            return Err(ScriptError::Runtime {
                node: ctx.node_id.clone(),
                file: node.file.clone(),
                line: None,
                message: "the node description differs from the one validated at load time".into(),
            });
        }
        Ok(NodeState {
            lua,
            evaluate,
            kernel,
            driver: None,
            bufs: None,
            scratch: Vec::new(),
        })
    }

    fn driver(&mut self, kind: KernelKind) -> mlua::Result<(Function, [Buffer; 5])> {
        if self.bufs.is_none() {
            let b = |n: usize| self.lua.create_buffer_with_capacity(n);
            self.bufs = Some([
                b(12 * BATCH)?,
                b(12 * BATCH)?,
                b(4 * BATCH)?,
                b(BATCH)?,
                b(12 * BATCH)?,
            ]);
        }
        let bufs = self.bufs.clone().expect("created above");
        if self.driver.is_none() {
            let (force, velocity, refine): (Function, Function, Function) = self
                .lua
                .load(DRIVERS)
                .set_name(format!("={DRIVER_FILE}"))
                .call(())?;
            self.driver = Some(match kind {
                KernelKind::Force => force,
                KernelKind::Velocity => velocity,
                KernelKind::Refine => refine,
            });
        }
        Ok((self.driver.clone().expect("created above"), bufs))
    }
}

/// Runs `f` with this thread's state of `node`, creating it on first use. The state is dropped
/// after any error so that a broken call (budget, memory, half-written data) never leaks into
/// the next one.
fn with_state<R>(
    node: &LuaNode,
    ctx: &CallContext,
    f: impl FnOnce(&mut NodeState) -> Result<R, ScriptError>,
) -> Result<R, ScriptError> {
    STATES.with(|cell| {
        let mut states = cell.borrow_mut();
        let st = match states.entry(node.uid) {
            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::hash_map::Entry::Vacant(e) => e.insert(NodeState::new(node, ctx)?),
        };
        let r = f(st);
        if r.is_err() {
            states.remove(&node.uid);
        }
        r
    })
}

impl LuaNode {
    /// Runs `evaluate` once on the given input and parameter values. Missing values take their
    /// declared defaults; types and ranges are checked; engine-typed ports are not passed.
    /// Returns one value per declared non-engine output.
    pub fn evaluate(
        &self,
        ctx: &CallContext,
        inputs: &BTreeMap<String, ScriptValue>,
        params: &BTreeMap<String, ScriptValue>,
    ) -> Result<BTreeMap<String, ScriptValue>, ScriptError> {
        if !self.has_evaluate {
            return Err(self.port_err(
                ctx,
                "evaluate",
                "this node has no 'evaluate' function (it is a kernel node)".into(),
            ));
        }
        let inputs = self.resolve(ctx, &self.inputs, inputs, "input")?;
        let params = self.resolve(ctx, &self.params, params, "parameter")?;
        let budget = self.limits.call_budget;
        let result = with_state(self, ctx, |st| {
            let lua = &st.lua;
            let conv =
                |e: mlua::Error| lua_error(e, &self.file, &ctx.node_id, budget, &self.limits);
            let to_table = |vals: &[(String, ScriptValue)]| -> mlua::Result<Table> {
                let t = lua.create_table_with_capacity(0, vals.len())?;
                for (k, v) in vals {
                    t.raw_set(k.as_str(), v.to_lua(lua)?)?;
                }
                Ok(t)
            };
            let tin = to_table(&inputs).map_err(conv)?;
            let tpar = to_table(&params).map_err(conv)?;
            let tctx = lua.create_table_with_capacity(0, 3).map_err(conv)?;
            tctx.raw_set("node", ctx.node_id.as_str()).map_err(conv)?;
            tctx.raw_set("frame", ctx.frame).map_err(conv)?;
            tctx.raw_set("time", ctx.time).map_err(conv)?;
            lua.set_app_data(HostRng::new(ctx.frame_seed()));
            let f = st
                .evaluate
                .clone()
                .expect("NodeState::new checked it against has_evaluate");
            arm_budget(budget);
            let out: Value = f.call((tin, tpar, tctx)).map_err(conv)?;
            let Value::Table(out) = out else {
                return Err(ScriptError::Runtime {
                    node: ctx.node_id.clone(),
                    file: self.file.clone(),
                    line: f.info().line_defined.map(|l| l as u32),
                    message: format!(
                        "evaluate must return a table of outputs, it returned {}",
                        super::types::describe(&out)
                    ),
                });
            };
            let mut result = BTreeMap::new();
            for port in self.outputs.iter().filter(|p| !is_engine(p.ty)) {
                let v: Value = out.raw_get(port.name.as_str()).map_err(conv)?;
                if v.is_nil() {
                    return Err(self.port_err(
                        ctx,
                        &port.name,
                        "evaluate returned no value for this output".into(),
                    ));
                }
                let sv = ScriptValue::from_lua(&v, port.ty).map_err(|found| {
                    self.port_err(
                        ctx,
                        &port.name,
                        format!("evaluate returned {found}, expected '{}'", port.ty),
                    )
                })?;
                result.insert(port.name.clone(), sv);
            }
            for pair in out.pairs::<Value, Value>() {
                let (k, _) = pair.map_err(conv)?;
                let known = matches!(&k, Value::String(s) if self.outputs.iter().any(|p| p.name == *s.to_string_lossy()));
                if !known {
                    let name = k.to_string().unwrap_or_default();
                    return Err(self.port_err(
                        ctx,
                        &name,
                        "evaluate returned a value for an output that is not declared".into(),
                    ));
                }
            }
            Ok(result)
        });
        result
    }

    /// Applies a `force` kernel: `out[i] = f(pos[i], vel[i], t)` for every particle.
    /// On error `out` is partly written and must be discarded.
    pub fn apply_force(
        &self,
        ctx: &CallContext,
        params: &BTreeMap<String, ScriptValue>,
        pos: &[Vec3],
        vel: &[Vec3],
        t: f32,
        out: &mut [Vec3],
    ) -> Result<(), ScriptError> {
        self.check_kernel(ctx, KernelKind::Force)?;
        self.check_len(
            ctx,
            &[
                ("positions", pos.len()),
                ("velocities", vel.len()),
                ("output", out.len()),
            ],
        )?;
        self.apply_vec3(
            ctx,
            params,
            t,
            KernelKind::Force,
            out,
            |scratch, bufs, r| {
                write_vec3(scratch, &bufs[0], &pos[r.clone()]);
                write_vec3(scratch, &bufs[1], &vel[r]);
            },
        )
    }

    /// Applies a `velocity` kernel: `out[i] = f(pos[i], t)` for every particle (emitters).
    pub fn apply_velocity(
        &self,
        ctx: &CallContext,
        params: &BTreeMap<String, ScriptValue>,
        pos: &[Vec3],
        t: f32,
        out: &mut [Vec3],
    ) -> Result<(), ScriptError> {
        self.check_kernel(ctx, KernelKind::Velocity)?;
        self.check_len(ctx, &[("positions", pos.len()), ("output", out.len())])?;
        self.apply_vec3(
            ctx,
            params,
            t,
            KernelKind::Velocity,
            out,
            |scratch, bufs, r| {
                write_vec3(scratch, &bufs[0], &pos[r]);
            },
        )
    }

    /// The batch driver of the kernels whose result is one `Vec3` per element (force,
    /// velocity): `fill` stages the inputs of the element range into the batch buffers, and
    /// the result is read back from buffer 4.
    fn apply_vec3(
        &self,
        ctx: &CallContext,
        params: &BTreeMap<String, ScriptValue>,
        t: f32,
        kind: KernelKind,
        out: &mut [Vec3],
        fill: impl Fn(&mut Vec<u8>, &[Buffer; 5], std::ops::Range<usize>) + Sync,
    ) -> Result<(), ScriptError> {
        let params = self.resolve(ctx, &self.params, params, "parameter")?;
        self.batches(ctx, out, |st, b, chunk| {
            let r = b * BATCH..b * BATCH + chunk.len();
            self.run_batch(
                st,
                ctx,
                &params,
                b,
                chunk.len(),
                t,
                kind,
                |scratch, bufs| fill(scratch, bufs, r),
            )?;
            read_vec3(
                &mut st.scratch,
                &st.bufs.as_ref().expect("driver built buffers")[4],
                chunk,
            );
            Ok(())
        })
    }

    /// Applies a `refine` kernel per voxel: `out[i] = f(pos[i], level[i], sdf[i])`, at the
    /// simulation time `ctx.time` (the kernel's optional last argument `t`).
    pub fn apply_refine(
        &self,
        ctx: &CallContext,
        params: &BTreeMap<String, ScriptValue>,
        pos: &[Vec3],
        level: &[u8],
        sdf: &[f32],
        out: &mut [RefineDecision],
    ) -> Result<(), ScriptError> {
        self.check_kernel(ctx, KernelKind::Refine)?;
        self.check_len(
            ctx,
            &[
                ("positions", pos.len()),
                ("levels", level.len()),
                ("sdf", sdf.len()),
                ("output", out.len()),
            ],
        )?;
        let params = self.resolve(ctx, &self.params, params, "parameter")?;
        self.batches(ctx, out, |st, b, chunk| {
            let r = b * BATCH..b * BATCH + chunk.len();
            self.run_batch(
                st,
                ctx,
                &params,
                b,
                chunk.len(),
                ctx.time as f32,
                KernelKind::Refine,
                |scratch, bufs| {
                    write_vec3(scratch, &bufs[0], &pos[r.clone()]);
                    bufs[3].write_bytes(0, &level[r.clone()]);
                    scratch.resize(4 * r.len(), 0);
                    for (b, x) in scratch.chunks_exact_mut(4).zip(&sdf[r.clone()]) {
                        b.copy_from_slice(&x.to_le_bytes());
                    }
                    bufs[2].write_bytes(0, scratch);
                },
            )?;
            let n = chunk.len();
            let scratch = &mut st.scratch;
            scratch.resize(n, 0);
            read_bytes(&st.bufs.as_ref().expect("driver built buffers")[4], scratch);
            for (i, (o, &d)) in chunk.iter_mut().zip(scratch.iter()).enumerate() {
                // The per-element driver checks; a batch kernel writes bytes itself.
                *o = match d as i8 {
                    -1 => RefineDecision::Coarsen,
                    0 => RefineDecision::Keep,
                    1 => RefineDecision::Refine,
                    other => {
                        return Err(ScriptError::Runtime {
                            node: ctx.node_id.clone(),
                            file: self.file.clone(),
                            line: self.kernel_line,
                            message: format!(
                                "a refine kernel must write COARSEN, KEEP or REFINE, element {} got {other}",
                                b * BATCH + i
                            ),
                        })
                    }
                };
            }
            Ok(())
        })
    }

    /// Splits `out` into fixed batches, runs them on the rayon pool, and reports the error of
    /// the lowest failing batch. After a failure, batches not yet started are skipped.
    fn batches<T: Send>(
        &self,
        ctx: &CallContext,
        out: &mut [T],
        run: impl Fn(&mut NodeState, usize, &mut [T]) -> Result<(), ScriptError> + Sync,
    ) -> Result<(), ScriptError> {
        let failed = AtomicBool::new(false);
        let results: Vec<Result<(), ScriptError>> = out
            .par_chunks_mut(BATCH)
            .enumerate()
            .map(|(b, chunk)| {
                if failed.load(Ordering::Relaxed) {
                    return Ok(());
                }
                let r = with_state(self, ctx, |st| run(st, b, chunk));
                if r.is_err() {
                    failed.store(true, Ordering::Relaxed);
                }
                r
            })
            .collect();
        results.into_iter().find(|r| r.is_err()).unwrap_or(Ok(()))
    }

    #[allow(clippy::too_many_arguments)]
    fn run_batch(
        &self,
        st: &mut NodeState,
        ctx: &CallContext,
        params: &[(String, ScriptValue)],
        batch: usize,
        n: usize,
        t: f32,
        kind: KernelKind,
        fill: impl FnOnce(&mut Vec<u8>, &[Buffer; 5]),
    ) -> Result<(), ScriptError> {
        let budget = self
            .limits
            .kernel_budget_per_element
            .saturating_mul(n as u64)
            .saturating_add(self.limits.call_budget / 1000);
        let conv = |e: mlua::Error| lua_error(e, &self.file, &ctx.node_id, budget, &self.limits);
        let (driver, bufs) = st.driver(kind).map_err(conv)?;
        fill(&mut st.scratch, &bufs);
        let lua = &st.lua;
        let p = lua
            .create_table_with_capacity(0, params.len())
            .map_err(conv)?;
        for (k, v) in params {
            p.raw_set(k.as_str(), v.to_lua(lua).map_err(conv)?)
                .map_err(conv)?;
        }
        lua.set_app_data(HostRng::new(mix_seed(ctx.frame_seed(), batch as u64)));
        let f = st
            .kernel
            .clone()
            .expect("NodeState::new checked it against the declaration");
        arm_budget(budget);
        let f = if self.kernel_form == KernelForm::Factory {
            match f.call::<Value>((p.clone(), t)).map_err(conv)? {
                Value::Function(k) => k,
                other => {
                    return Err(ScriptError::Runtime {
                        node: ctx.node_id.clone(),
                        file: self.file.clone(),
                        line: self.kernel_line,
                        message: format!(
                            "kernel.make must return the per-element function, it returned {}",
                            super::types::describe(&other)
                        ),
                    })
                }
            }
        } else {
            f
        };
        let kernel_line = f.info().line_defined.map(|l| l as u32);
        let [bp, bv, bs, bl, bo] = bufs;
        if self.kernel_form == KernelForm::Batch {
            // The node writes the output itself: start from zeros, so an element it skips is
            // zero (KEEP) rather than left over from another batch.
            st.scratch.clear();
            st.scratch.resize(12 * BATCH, 0);
            bo.write_bytes(0, &st.scratch);
            return match kind {
                KernelKind::Force => f.call::<()>((n, bp, bv, bo, t, p)),
                KernelKind::Velocity => f.call::<()>((n, bp, bo, t, p)),
                KernelKind::Refine => f.call::<()>((n, bp, bl, bs, bo, p, t)),
            }
            .map_err(conv);
        }
        driver
            .call::<()>((f, n, t, p, bp, bv, bs, bl, bo))
            .map_err(|e| {
                let err = conv(e);
                // An error located in the driver is the kernel returning the wrong values: say so,
                // at the kernel's line.
                match err {
                    ScriptError::Runtime {
                        node,
                        file,
                        message,
                        ..
                    } if line_in(&message, DRIVER_FILE).is_some()
                        || message.starts_with("refine kernel must") =>
                    {
                        let what = match kind {
                            KernelKind::Force => {
                                "a force kernel must return three numbers (ax, ay, az)"
                            }
                            KernelKind::Velocity => {
                                "a velocity kernel must return three numbers (vx, vy, vz)"
                            }
                            KernelKind::Refine => {
                                "a refine kernel must return COARSEN, KEEP or REFINE"
                            }
                        };
                        let message = if message.starts_with("refine kernel must") {
                            // The driver's own check says it all.
                            format!("a {message}")
                        } else {
                            let detail =
                                message.split_once(": ").map(|(_, d)| d).unwrap_or(&message);
                            format!("{what}: {detail}")
                        };
                        ScriptError::Runtime {
                            node,
                            file,
                            line: kernel_line,
                            message,
                        }
                    }
                    other => other,
                }
            })
    }

    fn check_kernel(&self, ctx: &CallContext, kind: KernelKind) -> Result<(), ScriptError> {
        match self.kernel {
            Some(k) if k == kind => Ok(()),
            Some(k) => Err(self.port_err(
                ctx,
                "kernel",
                format!(
                    "this node's kernel is a '{}' kernel, not '{}'",
                    k.name(),
                    kind.name()
                ),
            )),
            None => Err(self.port_err(ctx, "kernel", "this node declares no kernel".into())),
        }
    }

    fn check_len(&self, ctx: &CallContext, lens: &[(&str, usize)]) -> Result<(), ScriptError> {
        let n = lens[0].1;
        if lens.iter().any(|&(_, l)| l != n) {
            let list: Vec<String> = lens.iter().map(|(k, l)| format!("{k} {l}")).collect();
            return Err(ScriptError::Length {
                node: ctx.node_id.clone(),
                file: self.file.clone(),
                message: format!("kernel arrays differ in length: {}", list.join(", ")),
            });
        }
        Ok(())
    }

    fn port_err(&self, ctx: &CallContext, port: &str, message: String) -> ScriptError {
        ScriptError::Port {
            node: ctx.node_id.clone(),
            file: self.file.clone(),
            port: port.to_string(),
            message,
        }
    }

    /// Checks given values against declared ports and fills in defaults.
    pub(super) fn resolve(
        &self,
        ctx: &CallContext,
        decl: &[PortSpec],
        given: &BTreeMap<String, ScriptValue>,
        what: &str,
    ) -> Result<Vec<(String, ScriptValue)>, ScriptError> {
        for k in given.keys() {
            if !decl.iter().any(|p| &p.name == k) {
                return Err(self.port_err(ctx, k, format!("no {what} of this name is declared")));
            }
        }
        let mut out = Vec::with_capacity(decl.len());
        for p in decl.iter().filter(|p| !is_engine(p.ty)) {
            let v = match (given.get(&p.name), &p.default) {
                (Some(v), _) => v.clone(),
                (None, Some(d)) => d.clone(),
                (None, None) if p.required => {
                    return Err(self.port_err(
                        ctx,
                        &p.name,
                        format!("required {what} has no value"),
                    ))
                }
                (None, None) => continue,
            };
            let v = match (p.ty, v) {
                (PortType::Float, ScriptValue::Int(i)) => ScriptValue::Float(i as f64),
                (_, v) => v,
            };
            if v.port_type() != p.ty {
                return Err(self.port_err(
                    ctx,
                    &p.name,
                    format!(
                        "expected a value of type '{}', got '{}'",
                        p.ty,
                        v.port_type()
                    ),
                ));
            }
            if let (Some((lo, hi)), Some(x)) = (p.range, v.as_f64()) {
                if x < lo || x > hi {
                    return Err(self.port_err(
                        ctx,
                        &p.name,
                        format!("value {x} is outside the range [{lo}, {hi}]"),
                    ));
                }
            }
            out.push((p.name.clone(), v));
        }
        Ok(out)
    }
}

fn write_vec3(scratch: &mut Vec<u8>, buf: &Buffer, v: &[Vec3]) {
    scratch.resize(12 * v.len(), 0);
    for (b, p) in scratch.chunks_exact_mut(12).zip(v) {
        b[0..4].copy_from_slice(&p.x.to_le_bytes());
        b[4..8].copy_from_slice(&p.y.to_le_bytes());
        b[8..12].copy_from_slice(&p.z.to_le_bytes());
    }
    buf.write_bytes(0, scratch);
}

fn read_bytes(buf: &Buffer, dst: &mut [u8]) {
    let mut c = buf.clone().cursor();
    // A cursor over a Luau buffer is infallible and the buffer holds a whole batch.
    let ok = c.seek(SeekFrom::Start(0)).is_ok() && c.read_exact(dst).is_ok();
    debug_assert!(ok);
}

fn read_vec3(scratch: &mut Vec<u8>, buf: &Buffer, out: &mut [Vec3]) {
    scratch.resize(12 * out.len(), 0);
    read_bytes(buf, scratch);
    for (o, b) in out.iter_mut().zip(scratch.chunks_exact(12)) {
        let f = |k: usize| f32::from_le_bytes([b[k], b[k + 1], b[k + 2], b[k + 3]]);
        *o = Vec3::new(f(0), f(4), f(8));
    }
}
