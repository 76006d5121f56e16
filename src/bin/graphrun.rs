//! graphrun: check, run, document and draw floe node graphs.
//!
//! ```text
//! graphrun run graphs/integrate.json --frames 0..47 --out out/integrate --profile
//! graphrun check graphs/integrate.json
//! graphrun nodes math.add
//! graphrun dot graphs/integrate.json | dot -Tsvg > integrate.svg
//! ```

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::{Parser, Subcommand};
use floe::graph::{
    compile, reference_markdown, Document, Entry, ExecOptions, Executor, FrameReport, GraphError,
    Plan, Registry,
};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

#[derive(Parser)]
#[command(
    name = "graphrun",
    version,
    about = "Check, run, document and draw floe node graphs"
)]
struct Cli {
    /// Folder of compound nodes (every *.json below it is loaded).
    #[arg(long, global = true, default_value = "nodes")]
    nodes: PathBuf,
    /// Another folder of Lua nodes (repeatable); `lua/` is always loaded when present.
    #[arg(long = "lua-path", global = true, value_name = "DIR")]
    lua_path: Vec<PathBuf>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Evaluate a graph over frames and write its outputs.
    Run {
        /// The graph document.
        graph: PathBuf,
        /// Frames to run: `A..B` (both included), `A..=B`, or `N`. Default: the document's
        /// "frames", else 0.
        #[arg(long)]
        frames: Option<String>,
        /// Output folder for writers and the profile manifest.
        #[arg(long, default_value = "out")]
        out: PathBuf,
        /// Override a parameter or input literal: `node.param=value` (value as JSON, else a string).
        #[arg(long = "set", value_name = "NODE.PARAM=VALUE")]
        set: Vec<String>,
        /// Worker threads (default: all cores). Results are identical at any thread count.
        #[arg(long)]
        threads: Option<usize>,
        /// Produce only this terminal (repeatable). Default: all terminals.
        #[arg(long = "terminal", value_name = "NAME")]
        terminal: Vec<String>,
        /// Time every node per frame; write <out>/manifest.json.
        #[arg(long)]
        profile: bool,
        /// No progress bar and no per-frame values.
        #[arg(long)]
        quiet: bool,
    },
    /// Validate a graph and print its plan.
    Check {
        /// The graph document.
        graph: PathBuf,
        /// Override a parameter: `node.param=value`.
        #[arg(long = "set", value_name = "NODE.PARAM=VALUE")]
        set: Vec<String>,
    },
    /// Print the node reference (Markdown), or one node type's entry.
    Nodes {
        /// A node type name.
        #[arg(value_name = "TYPE")]
        ty: Option<String>,
    },
    /// Print the compiled graph as Graphviz dot.
    Dot {
        /// The graph document.
        graph: PathBuf,
        /// Override a parameter: `node.param=value`.
        #[arg(long = "set", value_name = "NODE.PARAM=VALUE")]
        set: Vec<String>,
    },
}

/// A failure: every error is printed once, then graphrun exits with status 1.
struct Failed(Vec<GraphError>);

impl From<GraphError> for Failed {
    fn from(e: GraphError) -> Self {
        Failed(vec![e])
    }
}
impl From<Vec<GraphError>> for Failed {
    fn from(e: Vec<GraphError>) -> Self {
        Failed(e)
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match dispatch(&cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failed(errors)) => {
            for e in &errors {
                eprintln!("{e}");
            }
            if errors.len() > 1 {
                eprintln!("{} errors", errors.len());
            }
            ExitCode::FAILURE
        }
    }
}

fn dispatch(cli: &Cli) -> Result<(), Failed> {
    let reg = build_registry(&cli.nodes, &cli.lua_path)?;
    match &cli.cmd {
        Cmd::Nodes { ty } => nodes(&reg, ty.as_deref()),
        Cmd::Check { graph, set } => {
            let plan = load(&reg, graph, set)?;
            print!("{}", plan.describe());
            println!("ok: {} is valid", graph.display());
            Ok(())
        }
        Cmd::Dot { graph, set } => {
            print!("{}", load(&reg, graph, set)?.to_dot());
            Ok(())
        }
        Cmd::Run {
            graph,
            frames,
            out,
            set,
            threads,
            terminal,
            profile,
            quiet,
        } => {
            let plan = load(&reg, graph, set)?;
            let range = frame_range(frames.as_deref(), &plan)?;
            let mut builder = rayon::ThreadPoolBuilder::new();
            if let Some(n) = threads {
                if *n == 0 {
                    return Err(usage("--threads must be at least 1"));
                }
                builder = builder.num_threads(*n);
            }
            let pool = builder
                .build()
                .map_err(|e| usage(&format!("cannot start threads: {e}")))?;
            let opts = ExecOptions {
                terminals: (!terminal.is_empty()).then(|| terminal.clone()),
                out_dir: out.clone(),
                profile: *profile,
            };
            let threads = pool.current_num_threads();
            pool.install(|| run(&plan, graph, range, opts, *quiet, threads))
        }
    }
}

fn usage(msg: &str) -> Failed {
    Failed(vec![GraphError::new(
        floe::graph::ErrorKind::BadParameter,
        msg,
    )])
}

/// Built-in operators, the Lua nodes of `lua/` (if present) and of every `--lua-path` folder,
/// plus the compounds below `nodes` (the folder may be absent). A broken Lua file is a warning
/// naming file and line: the other nodes still register, and a graph that uses the broken node
/// fails with the same cause.
fn build_registry(nodes: &Path, lua_paths: &[PathBuf]) -> Result<Registry, Failed> {
    let mut reg = Registry::new();
    floe::ops::register_builtins(&mut reg);
    let default_lua = Path::new("lua");
    let mut lua_dirs: Vec<&Path> = Vec::new();
    if default_lua.is_dir() {
        lua_dirs.push(default_lua);
    }
    for dir in lua_paths {
        if !dir.is_dir() {
            return Err(usage(&format!(
                "--lua-path {}: not a folder",
                dir.display()
            )));
        }
        lua_dirs.push(dir);
    }
    for dir in lua_dirs {
        for e in floe::script::register_lua_dir(&mut reg, dir) {
            eprintln!("warning: Lua node not loaded: {e}");
        }
    }
    if nodes.is_dir() {
        let errors = reg.load_compounds(nodes);
        if !errors.is_empty() {
            return Err(Failed(errors));
        }
    }
    Ok(reg)
}

fn load(reg: &Registry, path: &Path, set: &[String]) -> Result<Plan, Failed> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| GraphError::new(floe::graph::ErrorKind::Io, e.to_string()).file(path))?;
    let mut doc = Document::parse(&text).map_err(|e| e.file(path))?;
    let mut errors = Vec::new();
    for s in set {
        if let Err(e) = doc.set_param(s) {
            errors.push(e);
        }
    }
    if !errors.is_empty() {
        return Err(Failed(errors));
    }
    Ok(compile(&doc, &text, Some(path), reg)?)
}

fn frame_range(arg: Option<&str>, plan: &Plan) -> Result<(i64, i64), Failed> {
    let Some(arg) = arg else {
        return Ok(plan.frames.map_or((0, 0), |[a, b]| (a, b)));
    };
    let bad = || {
        usage(&format!(
            "--frames \"{arg}\": expected A..B (inclusive), A..=B or N"
        ))
    };
    let parse = |s: &str| s.trim().parse::<i64>().map_err(|_| bad());
    let (a, b) = match arg.split_once("..") {
        Some((a, b)) => (parse(a)?, parse(b.strip_prefix('=').unwrap_or(b))?),
        None => {
            let n = parse(arg)?;
            (n, n)
        }
    };
    if b < a {
        return Err(usage(&format!(
            "--frames {arg}: the last frame comes before the first"
        )));
    }
    Ok((a, b))
}

fn nodes(reg: &Registry, ty: Option<&str>) -> Result<(), Failed> {
    match ty {
        None => println!("{}", reference_markdown(reg)),
        Some(name) => match reg.get(name) {
            Some(e) => {
                let kind = if matches!(e, Entry::Op(_)) {
                    "operator"
                } else {
                    "compound"
                };
                print!("{}", floe::graph::node_markdown(e.spec(), kind));
            }
            None => {
                let hint = reg
                    .suggest(name)
                    .map(|s| format!(" (did you mean \"{s}\"?)"))
                    .unwrap_or_default();
                return Err(Failed(vec![GraphError::new(
                    floe::graph::ErrorKind::UnknownNodeType,
                    format!("unknown node type \"{name}\"{hint}"),
                )]));
            }
        },
    }
    Ok(())
}

fn run(
    plan: &Plan,
    graph: &Path,
    (first, last): (i64, i64),
    opts: ExecOptions,
    quiet: bool,
    threads: usize,
) -> Result<(), Failed> {
    let out_dir = opts.out_dir.clone();
    let profile = opts.profile;
    let mut ex = Executor::new(plan, opts)?;
    let count = u64::try_from(i128::from(last) - i128::from(first) + 1).unwrap_or(u64::MAX);
    let bar = if quiet || !std::io::stderr().is_terminal() {
        ProgressBar::hidden()
    } else {
        let b = ProgressBar::with_draw_target(Some(count), ProgressDrawTarget::stderr());
        if let Ok(style) =
            ProgressStyle::with_template("{bar:40} frame {msg} ({pos}/{len}, ETA {eta})")
        {
            b.set_style(style);
        }
        b
    };
    let start = Instant::now();
    // Profile data is reduced to JSON and totals at once: keeping the reports would keep the
    // terminal values alive and force a copy of any state mutated in place next frame.
    let mut frames_json = Vec::new();
    let mut totals: BTreeMap<usize, (u64, u64, u64)> = BTreeMap::new();
    let (mut evaluated, mut hits) = (0usize, 0usize);
    for frame in first..=last {
        bar.set_message(frame.to_string());
        let report = ex.run_frame(frame).inspect_err(|_| bar.abandon())?;
        evaluated += report.evaluated;
        hits += report.cache_hits;
        if !quiet {
            let vals: Vec<String> = report
                .terminals
                .iter()
                .map(|(n, v)| {
                    format!(
                        "{n}={}",
                        v.as_ref().map_or("-".to_string(), |v| v.to_string())
                    )
                })
                .collect();
            bar.suspend(|| println!("frame {frame}: {}", vals.join(" ")));
        }
        bar.inc(1);
        if profile {
            for rec in &report.records {
                let e = totals.entry(rec.node).or_default();
                if rec.cache_hit {
                    e.1 += 1;
                } else {
                    e.0 += 1;
                }
                e.2 += rec.nanos;
            }
            frames_json.push(frame_json(plan, &report));
        }
    }
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    if !quiet {
        eprintln!(
            "ran frames {first}..{last} ({count} frames) in {secs:.3} s on {threads} threads: \
             {evaluated} node evaluations, {hits} cache hits"
        );
    }
    if profile {
        print_profile(plan, &totals);
        let manifest = serde_json::json!({
            "floe_version": env!("CARGO_PKG_VERSION"),
            "graph": graph.display().to_string(),
            "graph_hash": format!("{:016x}", plan.hash),
            "threads": threads,
            "frames": frames_json,
        });
        let path = out_dir.join("manifest.json");
        let body = serde_json::to_vec_pretty(&manifest).unwrap_or_default();
        floe::io::write_atomic(&path, &body)
            .map_err(|e| GraphError::new(floe::graph::ErrorKind::Io, e.to_string()).file(&path))?;
        if !quiet {
            eprintln!("profile manifest: {}", path.display());
        }
    }
    Ok(())
}

fn print_profile(plan: &Plan, totals: &BTreeMap<usize, (u64, u64, u64)>) {
    eprintln!(
        "{:<32} {:<22} {:>6} {:>6} {:>12} {:>12}",
        "node", "type", "evals", "hits", "total ms", "mean µs"
    );
    for (&n, &(ev, hit, ns)) in totals {
        let node = &plan.nodes[n];
        let mean = if ev > 0 {
            ns as f64 / ev as f64 / 1e3
        } else {
            0.0
        };
        eprintln!(
            "{:<32} {:<22} {ev:>6} {hit:>6} {:>12.3} {mean:>12.2}",
            node.id,
            node.spec().name,
            ns as f64 / 1e6
        );
    }
}

fn frame_json(plan: &Plan, r: &FrameReport) -> serde_json::Value {
    use serde_json::json;
    let nodes: Vec<_> = r
        .records
        .iter()
        .map(|rec| {
            let n = &plan.nodes[rec.node];
            json!({
                "id": n.id,
                "type": n.spec().name,
                "cache_hit": rec.cache_hit,
                "micros": rec.nanos as f64 / 1e3,
                "hashes": rec.hashes.iter().map(|h| format!("{h:016x}")).collect::<Vec<_>>(),
            })
        })
        .collect();
    let terminals: serde_json::Map<String, serde_json::Value> = r
        .terminals
        .iter()
        .map(|(n, v)| {
            (
                n.to_string(),
                v.as_ref()
                    .map_or(serde_json::Value::Null, |v| v.to_plain_json()),
            )
        })
        .collect();
    json!({
        "frame": r.frame,
        "time": r.time,
        "evaluated": r.evaluated,
        "cache_hits": r.cache_hits,
        "nodes": nodes,
        "terminals": terminals,
    })
}
