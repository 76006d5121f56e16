//! Execute a [`Plan`] frame by frame: demand-driven (only nodes the requested terminals need),
//! cached (a node's outputs are reused while the hash of its inputs and parameters is
//! unchanged; static nodes are computed once per run), parallel (nodes of equal depth run on
//! the current rayon pool) and in place (an input is moved to its last consumer, so a
//! uniquely owned `Arc` payload is mutated without a copy). Feedback values are carried from
//! frame to frame.
//!
//! ```
//! use floe::graph::{compile_str, ExecOptions, Executor, Registry, Value};
//! let mut reg = Registry::new();
//! floe::ops::register_builtins(&mut reg);
//! let plan = compile_str(r#"{"format": "floe-graph", "version": 1,
//!   "nodes": [{"id": "f", "type": "time.frame"},
//!             {"id": "sum", "type": "math.add"}],
//!   "connections": [{"from": "f.out", "to": "sum.a"}],
//!   "feedback": [{"from": "sum.out", "to": "sum.b", "initial_value": 0.0}],
//!   "terminals": {"total": "sum.out"}}"#, None, &reg).unwrap();
//! let mut ex = Executor::new(&plan, ExecOptions::default()).unwrap();
//! let mut last = None;
//! for frame in 0..4 {
//!     last = ex.run_frame(frame).unwrap().terminals[0].1.clone();
//! }
//! assert_eq!(last, Some(Value::Float(6.0))); // 0 + 1 + 2 + 3
//! ```
//!
//! Caching rules: a node whose outputs are all light (scalars, vectors, strings) keeps its
//! last outputs and their key; a static node (not downstream of frame/time, feedback,
//! keyframes or a side effect) that later frames still read keeps its outputs whatever their
//! size, and later frames do not visit its inputs at all. Other large outputs are not kept, so
//! nothing but the consumers holds a reference and in-place mutation stays copy-free.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use rayon::prelude::*;

use super::compile::{Initial, InputSource, Param, Plan};
use super::error::{ErrorKind, GraphError};
use super::hash::StableHasher;
use super::spec::{EvalContext, Inputs};
use super::types::PortType;
use super::value::Value;

/// Options of a run.
#[derive(Clone, Debug, Default)]
pub struct ExecOptions {
    /// Terminals to produce (`None`: all of the document's terminals).
    pub terminals: Option<Vec<String>>,
    /// Folder for writers (created by the writers on demand).
    pub out_dir: PathBuf,
    /// Record per-node timings and output hashes.
    pub profile: bool,
}

/// What happened to one node in one frame (recorded with `profile`).
#[derive(Clone, Debug)]
pub struct NodeRecord {
    /// Plan index.
    pub node: usize,
    /// Outputs were reused.
    pub cache_hit: bool,
    /// Evaluation time in nanoseconds (0 on a hit).
    pub nanos: u64,
    /// Output hashes.
    pub hashes: Vec<u64>,
}

/// The result of one frame.
#[derive(Clone, Debug)]
pub struct FrameReport {
    /// Frame number.
    pub frame: i64,
    /// Time in seconds.
    pub time: f64,
    /// Nodes evaluated (cache misses).
    pub evaluated: usize,
    /// Nodes whose outputs were reused.
    pub cache_hits: usize,
    /// Per-node records, in plan order (empty unless profiling).
    pub records: Vec<NodeRecord>,
    /// Requested terminals and their values (`None` for a node without outputs).
    pub terminals: Vec<(Arc<str>, Option<Value>)>,
}

type Slot = Option<(Value, u64)>;

/// Below this expected total time (from the nodes' last evaluations) a level runs serially.
const PARALLEL_THRESHOLD_NS: u64 = 50_000;
/// A node's cache entry: the key of its inputs and parameters, and its outputs with hashes.
type CacheEntry = Option<(u64, Vec<(Value, u64)>)>;

struct Mode {
    levels: Vec<Vec<usize>>,
    consumers: Vec<u32>,
    active_feedback: Vec<usize>,
}

enum Job {
    /// Served from the cache entry of the node.
    Hit(usize),
    Miss {
        node: usize,
        key: u64,
        inputs: Vec<Value>,
        params: Vec<Value>,
    },
}

struct Done {
    node: usize,
    key: u64,
    nanos: u64,
    outputs: Vec<(Value, u64)>,
}

/// Runs a plan over frames, keeping the cache and feedback state between frames.
pub struct Executor<'p> {
    plan: &'p Plan,
    opts: ExecOptions,
    requested: Vec<usize>,
    modes: [Mode; 2],
    retain: Vec<bool>,
    offsets: Vec<usize>,
    base: Vec<u64>,
    seeds: Vec<u64>,
    slots: Vec<Slot>,
    remaining: Vec<u32>,
    cache: Vec<CacheEntry>,
    feedback: Vec<Slot>,
    frames_run: u64,
    names: Vec<Arc<str>>,
    /// Per mode and level: nanoseconds per miss when the level last ran (`u64::MAX`: never).
    level_cost: [Vec<u64>; 2],
}

impl<'p> Executor<'p> {
    /// Prepares a run of the requested terminals (all of them by default).
    pub fn new(plan: &'p Plan, opts: ExecOptions) -> Result<Self, Vec<GraphError>> {
        let requested = match &opts.terminals {
            None => (0..plan.terminals.len()).collect(),
            Some(names) => {
                let mut out = Vec::new();
                let mut errors = Vec::new();
                for name in names {
                    match plan.terminal(name) {
                        Some(t) => out.push(t),
                        None => {
                            let known = plan.terminals.iter().map(|t| t.name.as_str());
                            let hint = super::error::nearest(name, known.clone())
                                .map(|s| format!(" (did you mean \"{s}\"?)"))
                                .unwrap_or_default();
                            let list: Vec<&str> = known.collect();
                            errors.push(GraphError::new(
                                ErrorKind::UnknownTerminal,
                                format!(
                                    "no terminal \"{name}\"{hint}; terminals: {}",
                                    list.join(", ")
                                ),
                            ));
                        }
                    }
                }
                if !errors.is_empty() {
                    return Err(errors);
                }
                out
            }
        };
        let mut offsets = Vec::with_capacity(plan.nodes.len() + 1);
        let mut total = 0;
        for n in &plan.nodes {
            offsets.push(total);
            total += n.spec().outputs.len();
        }
        offsets.push(total);
        let base = plan
            .nodes
            .iter()
            .map(|n| StableHasher::new().str(&n.spec().name).str(&n.id).finish())
            .collect();
        let seeds = plan
            .nodes
            .iter()
            .map(|n| StableHasher::new().u64(plan.seed).str(&n.id).finish())
            .collect();
        let first = build_mode(plan, &requested, &offsets, true, total);
        let later = build_mode(plan, &requested, &offsets, false, total);
        // Static nodes that later frames read keep their outputs; the others hand them over.
        let later_needed = prune_static(plan, &plan.needed(&requested, false));
        let retain = plan
            .nodes
            .iter()
            .enumerate()
            .map(|(i, n)| n.is_static && later_needed[i])
            .collect();
        let level_cost = [
            vec![u64::MAX; first.levels.len()],
            vec![u64::MAX; later.levels.len()],
        ];
        Ok(Self {
            plan,
            opts,
            requested,
            modes: [first, later],
            retain,
            offsets,
            base,
            seeds,
            slots: vec![None; total],
            remaining: vec![0; total],
            cache: vec![None; plan.nodes.len()],
            feedback: vec![None; plan.feedback.len()],
            frames_run: 0,
            names: plan
                .terminals
                .iter()
                .map(|t| Arc::from(t.name.as_str()))
                .collect(),
            level_cost,
        })
    }

    /// The plan being run.
    pub fn plan(&self) -> &Plan {
        self.plan
    }

    /// Forgets feedback state, so the next frame starts from the initial values again
    /// (the cache is kept).
    pub fn reset_feedback(&mut self) {
        self.feedback.iter_mut().for_each(|f| *f = None);
        self.frames_run = 0;
    }

    /// Evaluates one frame.
    pub fn run_frame(&mut self, frame: i64) -> Result<FrameReport, Vec<GraphError>> {
        let plan = self.plan;
        let time = frame as f64 / plan.fps;
        let first = self.frames_run == 0
            || self.modes[1]
                .active_feedback
                .iter()
                .any(|&f| self.feedback[f].is_none());
        let mode = usize::from(!first);
        self.remaining.copy_from_slice(&self.modes[mode].consumers);
        self.slots.iter_mut().for_each(|s| *s = None);
        let mut report = FrameReport {
            frame,
            time,
            evaluated: 0,
            cache_hits: 0,
            records: Vec::new(),
            terminals: Vec::new(),
        };
        let profile = self.opts.profile;
        let mut misses: Vec<Job> = Vec::new();
        let mut results: Vec<Result<Done, GraphError>> = Vec::new();
        for li in 0..self.modes[mode].levels.len() {
            // Hits are served while gathering; only misses are evaluated (in parallel when a
            // level has more than one).
            for k in 0..self.modes[mode].levels[li].len() {
                let n = self.modes[mode].levels[li][k];
                match self.gather(n, frame, time, first).map_err(|e| vec![e])? {
                    Job::Hit(n) => self.store_hit(n, &mut report),
                    miss => misses.push(miss),
                }
            }
            let out_dir = &self.opts.out_dir;
            let seeds = &self.seeds;
            let run = |job: Job| run_job(plan, job, frame, time, seeds, out_dir, profile);
            // A level whose misses were cheap last time runs on this thread: for cheap nodes
            // the hand-off to the pool costs more than it saves. An unmeasured level counts as
            // expensive, so heavy nodes are spread over the pool from the first frame on.
            let count = misses.len() as u64;
            if count == 1 {
                results.extend(misses.drain(..).map(run));
            } else if count > 1 {
                let per_miss = self.level_cost[mode][li];
                let t0 = Instant::now();
                if per_miss.saturating_mul(count) < PARALLEL_THRESHOLD_NS {
                    results.extend(misses.drain(..).map(run));
                } else {
                    misses.par_drain(..).map(run).collect_into_vec(&mut results);
                }
                // Wall time per miss; with the pool this underestimates the serial cost by at
                // most the thread count, which only moves the threshold.
                self.level_cost[mode][li] = t0.elapsed().as_nanos() as u64 / count;
            }
            let mut errors = Vec::new();
            for r in results.drain(..) {
                match r {
                    Ok(done) => self.store(done, &mut report),
                    Err(e) => errors.push(e),
                }
            }
            if !errors.is_empty() {
                return Err(errors);
            }
        }
        for k in 0..self.requested.len() {
            let term = &plan.terminals[self.requested[k]];
            let v = match term.port {
                Some(p) => Some(
                    self.take(self.offsets[term.node] + p, term.node)
                        .map_err(|e| vec![e])?
                        .0,
                ),
                None => None,
            };
            report
                .terminals
                .push((self.names[self.requested[k]].clone(), v));
        }
        for k in 0..self.modes[mode].active_feedback.len() {
            let f = self.modes[mode].active_feedback[k];
            let (n, p) = plan.feedback[f].from;
            let v = self.take(self.offsets[n] + p, n).map_err(|e| vec![e])?;
            self.feedback[f] = Some(v);
        }
        report.records.sort_by_key(|r| r.node);
        self.frames_run += 1;
        Ok(report)
    }

    fn take(&mut self, slot: usize, node: usize) -> Result<(Value, u64), GraphError> {
        let left = &mut self.remaining[slot];
        *left = left.saturating_sub(1);
        let v = if *left == 0 {
            self.slots[slot].take()
        } else {
            self.slots[slot].clone()
        };
        v.ok_or_else(|| {
            GraphError::new(
                ErrorKind::NodeFailed,
                "internal: an output was read before it was produced",
            )
            .node(&self.plan.nodes[node].id)
        })
    }

    /// The hash of input `src` without consuming it (a conversion is applied to a copy).
    fn peek_hash(&self, src: &InputSource, frame: i64, first: bool) -> Option<u64> {
        let slot_hash = |slot: usize, conv: Option<super::types::Conversion>| {
            let (v, h) = self.slots[slot].as_ref()?;
            Some(match conv {
                None => *h,
                Some(c) => v.clone().convert(c).content_hash(),
            })
        };
        match src {
            InputSource::Node { node, port, conv } => slot_hash(self.offsets[*node] + port, *conv),
            InputSource::Value(Param::Const(_, h)) => Some(*h),
            InputSource::Value(keyed) => Some(keyed.at(frame).content_hash()),
            InputSource::Feedback(f) => {
                let fb = &self.plan.feedback[*f];
                if first {
                    match &fb.initial {
                        Initial::Node { node, port, conv } => {
                            slot_hash(self.offsets[*node] + port, *conv)
                        }
                        Initial::Value(v) => Some(v.content_hash()),
                    }
                } else {
                    let (v, h) = self.feedback[*f].as_ref()?;
                    Some(match fb.conv {
                        None => *h,
                        Some(c) => v.clone().convert(c).content_hash(),
                    })
                }
            }
        }
    }

    /// Consumes input `src`: moved out if this is its last consumer, else cloned.
    fn take_input(
        &mut self,
        src: &InputSource,
        frame: i64,
        first: bool,
        n: usize,
    ) -> Result<Value, GraphError> {
        let plan = self.plan;
        Ok(match src {
            InputSource::Node {
                node: from,
                port,
                conv,
            } => {
                let (v, _) = self.take(self.offsets[*from] + port, *from)?;
                convert(v, *conv)
            }
            InputSource::Value(p) => p.at(frame),
            InputSource::Feedback(f) => {
                let fb = &plan.feedback[*f];
                if first {
                    match &fb.initial {
                        Initial::Node {
                            node: from,
                            port,
                            conv,
                        } => {
                            let (v, _) = self.take(self.offsets[*from] + port, *from)?;
                            convert(v, *conv)
                        }
                        Initial::Value(v) => v.clone(),
                    }
                } else {
                    match self.feedback[*f].take() {
                        Some((v, _)) => convert(v, fb.conv),
                        None => {
                            return Err(GraphError::new(
                                ErrorKind::NodeFailed,
                                "feedback value missing",
                            )
                            .node(&plan.nodes[n].id))
                        }
                    }
                }
            }
        })
    }

    /// Consumes a node's inputs without reading them (on a cache hit), so that the last
    /// consumer of each value still receives it by move.
    fn consume_inputs(&mut self, n: usize, first: bool) -> Result<(), GraphError> {
        let plan = self.plan;
        for src in &plan.nodes[n].inputs {
            match src {
                InputSource::Node {
                    node: from, port, ..
                } => {
                    self.take(self.offsets[*from] + port, *from)?;
                }
                InputSource::Feedback(f) if !first => self.feedback[*f] = None,
                InputSource::Feedback(f) => {
                    if let Initial::Node {
                        node: from, port, ..
                    } = plan.feedback[*f].initial
                    {
                        self.take(self.offsets[from] + port, from)?;
                    }
                }
                InputSource::Value(_) => {}
            }
        }
        Ok(())
    }

    fn gather(&mut self, n: usize, frame: i64, time: f64, first: bool) -> Result<Job, GraphError> {
        let plan = self.plan;
        let node = &plan.nodes[n];
        if node.is_static && self.cache[n].is_some() {
            // Later frames do not count a static node's inputs as consumed; the first frame
            // (of a run, or after a reset) does.
            if first {
                self.consume_inputs(n, first)?;
            }
            return Ok(Job::Hit(n));
        }
        let spec = node.spec();
        let mut h = StableHasher::new();
        h.u64(self.base[n]);
        if spec.time_dependent || spec.side_effect {
            h.u64(frame as u64).f64(time);
        }
        for p in &node.params {
            match p {
                Param::Const(_, ph) => h.u64(*ph),
                keyed => h.u64(keyed.at(frame).content_hash()),
            };
        }
        for src in &node.inputs {
            let vh = self.peek_hash(src, frame, first).ok_or_else(|| {
                GraphError::new(
                    ErrorKind::NodeFailed,
                    "internal: an input was read before it was produced",
                )
                .node(&node.id)
            })?;
            h.u64(vh);
        }
        let key = h.finish();
        let hit = !spec.side_effect && matches!(&self.cache[n], Some((k, _)) if *k == key);
        if hit {
            self.consume_inputs(n, first)?;
            return Ok(Job::Hit(n));
        }
        let params = node.params.iter().map(|p| p.at(frame)).collect();
        let mut inputs = Vec::with_capacity(node.inputs.len());
        for src in &node.inputs {
            inputs.push(self.take_input(src, frame, first, n)?);
        }
        Ok(Job::Miss {
            node: n,
            key,
            inputs,
            params,
        })
    }

    /// Hands a node's cached outputs to its consumers (Arc clones, no allocation).
    fn store_hit(&mut self, n: usize, report: &mut FrameReport) {
        report.cache_hits += 1;
        let Some((_, outs)) = &self.cache[n] else {
            return;
        };
        if self.opts.profile {
            report.records.push(NodeRecord {
                node: n,
                cache_hit: true,
                nanos: 0,
                hashes: outs.iter().map(|(_, h)| *h).collect(),
            });
        }
        for (p, out) in outs.iter().enumerate() {
            let s = self.offsets[n] + p;
            if self.remaining[s] > 0 {
                self.slots[s] = Some(out.clone());
            }
        }
    }

    fn store(&mut self, done: Done, report: &mut FrameReport) {
        let n = done.node;
        let node = &self.plan.nodes[n];
        report.evaluated += 1;
        let light = done.outputs.iter().all(|(v, _)| v.is_light());
        let keep = !node.spec().side_effect && (light || self.retain[n]);
        self.cache[n] = keep.then(|| (done.key, done.outputs.clone()));
        if self.opts.profile {
            report.records.push(NodeRecord {
                node: n,
                cache_hit: false,
                nanos: done.nanos,
                hashes: done.outputs.iter().map(|(_, h)| *h).collect(),
            });
        }
        for (p, out) in done.outputs.into_iter().enumerate() {
            let s = self.offsets[n] + p;
            if self.remaining[s] > 0 {
                self.slots[s] = Some(out);
            }
        }
    }
}

fn convert(v: Value, conv: Option<super::types::Conversion>) -> Value {
    match conv {
        Some(c) => v.convert(c),
        None => v,
    }
}

fn run_job(
    plan: &Plan,
    job: Job,
    frame: i64,
    time: f64,
    seeds: &[u64],
    out_dir: &std::path::Path,
    profile: bool,
) -> Result<Done, GraphError> {
    let (n, key, inputs, params) = match job {
        Job::Hit(n) => {
            return Err(GraphError::new(
                ErrorKind::NodeFailed,
                "internal: a cache hit was scheduled",
            )
            .node(&plan.nodes[n].id))
        }
        Job::Miss {
            node,
            key,
            inputs,
            params,
        } => (node, key, inputs, params),
    };
    let node = &plan.nodes[n];
    let spec = node.spec();
    let seed = if spec.time_dependent {
        StableHasher::new().u64(seeds[n]).u64(frame as u64).finish()
    } else {
        seeds[n]
    };
    let ctx = EvalContext {
        frame,
        time,
        fps: plan.fps,
        seed,
        node_id: &node.id,
        out_dir,
        doc_dir: node.file.as_deref().and_then(std::path::Path::parent),
    };
    let fail = |msg: String| {
        let e = GraphError::new(
            ErrorKind::NodeFailed,
            format!("{} failed at frame {frame}: {msg}", spec.name),
        )
        .node(&node.id)
        .at(node.pos);
        match &node.file {
            Some(f) => e.file(f),
            None => e,
        }
    };
    let t0 = profile.then(Instant::now);
    let outs = node
        .op
        .evaluate(
            &ctx,
            Inputs {
                inputs,
                params: &params,
            },
        )
        .map_err(|e| fail(e.0))?;
    let nanos = t0.map_or(0, |t| t.elapsed().as_nanos() as u64);
    if outs.len() != spec.outputs.len() {
        return Err(fail(format!(
            "returned {} outputs, declared {}",
            outs.len(),
            spec.outputs.len()
        )));
    }
    let mut outputs = Vec::with_capacity(outs.len());
    for (p, (mut v, decl)) in outs.into_iter().zip(&spec.outputs).enumerate() {
        let ty = v.port_type();
        if ty != decl.ty && decl.ty != PortType::Any {
            return Err(fail(format!(
                "output \"{}\" is declared {} but the node returned {ty}",
                decl.name, decl.ty
            )));
        }
        let h = match &mut v {
            Value::Engine(e) => {
                let h = StableHasher::new().u64(key).u64(p as u64).finish();
                e.set_hash(h);
                h
            }
            other => other.content_hash(),
        };
        outputs.push((v, h));
    }
    Ok(Done {
        node: n,
        key,
        nanos,
        outputs,
    })
}

/// Needed nodes with the inputs of static nodes cut off: once a static node has run, later
/// frames read its kept outputs and never visit what is upstream of it.
fn prune_static(plan: &Plan, needed: &[bool]) -> Vec<bool> {
    let mut keep = vec![false; plan.nodes.len()];
    let mut stack: Vec<usize> = Vec::new();
    // Roots: needed nodes that are not static, plus terminals.
    for (i, n) in plan.nodes.iter().enumerate() {
        if needed[i] && !n.is_static {
            stack.push(i);
        }
    }
    for t in &plan.terminals {
        if needed[t.node] {
            stack.push(t.node);
        }
    }
    while let Some(n) = stack.pop() {
        if std::mem::replace(&mut keep[n], true) || plan.nodes[n].is_static {
            continue;
        }
        for src in &plan.nodes[n].inputs {
            match src {
                InputSource::Node { node, .. } => stack.push(*node),
                InputSource::Feedback(f) => stack.push(plan.feedback[*f].from.0),
                InputSource::Value(_) => {}
            }
        }
    }
    keep
}

fn build_mode(
    plan: &Plan,
    requested: &[usize],
    offsets: &[usize],
    first: bool,
    slots: usize,
) -> Mode {
    let mut needed = plan.needed(requested, first);
    if !first {
        needed = prune_static(plan, &needed);
    }
    let mut consumers = vec![0u32; slots];
    let max_depth = plan.nodes.iter().map(|n| n.depth).max().unwrap_or(0);
    let mut levels = vec![Vec::new(); max_depth + 1];
    for (i, n) in plan.nodes.iter().enumerate() {
        if !needed[i] {
            continue;
        }
        levels[n.depth].push(i);
        if n.is_static && !first {
            continue; // served from the cache; its inputs are not read
        }
        for src in &n.inputs {
            match src {
                InputSource::Node { node, port, .. } => consumers[offsets[*node] + port] += 1,
                InputSource::Feedback(f) => {
                    if let (true, Initial::Node { node, port, .. }) =
                        (first, &plan.feedback[*f].initial)
                    {
                        consumers[offsets[*node] + port] += 1;
                    }
                }
                InputSource::Value(_) => {}
            }
        }
    }
    let mut active_feedback = Vec::new();
    for (f, fb) in plan.feedback.iter().enumerate() {
        if needed[fb.to.0] {
            active_feedback.push(f);
            consumers[offsets[fb.from.0] + fb.from.1] += 1;
        }
    }
    for &t in requested {
        let term = &plan.terminals[t];
        if let Some(p) = term.port {
            consumers[offsets[term.node] + p] += 1;
        }
    }
    levels.retain(|l| !l.is_empty());
    Mode {
        levels,
        consumers,
        active_feedback,
    }
}
