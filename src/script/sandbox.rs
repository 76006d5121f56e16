//! Sandboxed Luau states: library allow-list, memory limit, instruction budget, host RNG.
//!
//! The budget is counted by Luau's interrupt, which fires at every loop back-edge and function
//! call, in the interpreter and in natively compiled code alike. The counter lives in a
//! thread-local (a state only ever runs on the thread that created it) and, once it is below
//! zero, every further interrupt raises an error: `pcall` may catch the first one, but the next
//! back-edge or call after it fails again, so no script can outlive its budget. Only the host
//! re-arms the counter, before each call.

use mlua::{ffi, Lua, LuaOptions, StdLib, Value};
use std::cell::Cell;
use std::os::raw::c_int;

/// Resource limits of one Lua state and one call.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Limits {
    /// Bytes a state may allocate in total (code, tables, strings).
    pub memory_bytes: usize,
    /// Interrupt ticks (loop iterations + calls) for loading a file or one `evaluate` call.
    pub call_budget: u64,
    /// Interrupt ticks per element of a kernel batch (plus one `call_budget` per batch).
    pub kernel_budget_per_element: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            memory_bytes: 64 << 20,
            call_budget: 20_000_000,
            kernel_budget_per_element: 10_000,
        }
    }
}

/// The globals a node may see; everything else the standard libraries install is removed.
/// Luau has no `dofile`, `loadfile`, `load` or `string.dump`; they are named here so that the
/// list is the whole rule, and removed if a future Luau brings them.
const ALLOWED_GLOBALS: &[&str] = &[
    "_G",
    "_VERSION",
    "assert",
    "error",
    "getmetatable",
    "ipairs",
    "next",
    "pairs",
    "pcall",
    "print",
    "rawequal",
    "rawget",
    "rawlen",
    "rawset",
    "select",
    "setmetatable",
    "tonumber",
    "tostring",
    "type",
    "typeof",
    "unpack",
    "xpcall",
    "math",
    "string",
    "table",
    "utf8",
    "buffer",
    "vector",
];
const REMOVED_FIELDS: &[(&str, &str)] = &[("string", "dump"), ("math", "randomseed")];

/// Budget ticks charged per garbage-collector step.
const GC_STEP_TICKS: i64 = 100;

/// Makes `pcall` and `xpcall` pass an out-of-memory error on instead of catching it, so an
/// allocation bomb wrapped in `pcall` stops at the limit like an unwrapped one.
const PROTECTED_CALLS: &str = r#"
local raw_pcall, raw_xpcall, raw_error = pcall, xpcall, error
local MEM = "not enough memory"
local function pass(ok, ...)
  if not ok and (...) == MEM then raw_error(MEM, 0) end
  return ok, ...
end
pcall = function(f, ...) return pass(raw_pcall(f, ...)) end
xpcall = function(f, handler, ...)
  local mem = false
  local function h(e)
    if e == MEM then mem = true return e end
    return handler(e)
  end
  local function passx(ok, ...)
    if mem then raw_error(MEM, 0) end
    return ok, ...
  end
  return passx(raw_xpcall(f, h, ...))
end
"#;

thread_local! {
    /// Interrupt ticks left for the call running on this thread; below zero means tripped.
    static BUDGET_LEFT: Cell<i64> = const { Cell::new(0) };
}

/// Gives the next call on this thread `ticks` interrupt ticks.
pub(crate) fn arm_budget(ticks: u64) {
    BUDGET_LEFT.with(|b| b.set(ticks.min(i64::MAX as u64) as i64));
}

/// Whether the last call on this thread ran out of budget.
pub(crate) fn budget_tripped() -> bool {
    BUDGET_LEFT.with(|b| b.get() < 0)
}

unsafe extern "C-unwind" fn interrupt(state: *mut ffi::lua_State, gc: c_int) {
    // gc >= 0 is a GC step, where raising is not allowed; it is charged so that a loop whose
    // every iteration allocates heavily (string.rep, table.concat) still runs out of budget in
    // bounded time. The next ordinary interrupt raises.
    let cost = if gc >= 0 { GC_STEP_TICKS } else { 1 };
    let left = BUDGET_LEFT.with(|b| {
        let v = b.get().saturating_sub(cost);
        b.set(v);
        v
    });
    if left < 0 && gc < 0 {
        ffi::luaL_error(state, c"instruction budget exceeded".as_ptr());
    }
}

/// The deterministic generator a call sees as `math.random`, seeded by the host.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct HostRng(u64);

impl HostRng {
    pub fn new(seed: u64) -> HostRng {
        HostRng(seed)
    }

    /// splitmix64: small state, full period, good enough for artistic randomness.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

/// Combines seeds (node seed, frame, batch index) into one, order-sensitively.
pub fn mix_seed(a: u64, b: u64) -> u64 {
    HostRng::new(a ^ HostRng::new(b).next_u64()).next_u64()
}

/// Builds a sandboxed state: allowed libraries only, host RNG, budget interrupt, prelude, and
/// read-only globals; then the memory limit.
pub(crate) fn new_state(limits: &Limits, prelude: &str) -> mlua::Result<Lua> {
    let libs = StdLib::TABLE
        | StdLib::STRING
        | StdLib::UTF8
        | StdLib::MATH
        | StdLib::BUFFER
        | StdLib::VECTOR;
    let lua = Lua::new_with(libs, LuaOptions::default())?;
    // Level 2 inlines local functions and unrolls constant loops.
    lua.set_compiler(mlua::chunk::Compiler::new().set_optimization_level(2));
    // SAFETY: sets a plain function pointer in the state's callback table; `interrupt` only
    // touches a thread-local and raises a Lua error, which Luau allows from the interrupt.
    unsafe {
        lua.exec_raw::<()>((), |st| {
            (*ffi::lua_callbacks(st)).interrupt = Some(interrupt);
        })?;
    }
    let g = lua.globals();
    let mut remove = Vec::new();
    for pair in g.pairs::<Value, Value>() {
        let (k, _) = pair?;
        let keep =
            matches!(&k, Value::String(s) if ALLOWED_GLOBALS.contains(&&*s.to_string_lossy()));
        if !keep {
            remove.push(k);
        }
    }
    for k in remove {
        g.raw_set(k, Value::Nil)?;
    }
    for (lib, field) in REMOVED_FIELDS {
        if let Ok(t) = g.get::<mlua::Table>(*lib) {
            t.raw_set(*field, Value::Nil)?;
        }
    }
    let math: mlua::Table = g.get("math")?;
    math.raw_set(
        "random",
        lua.create_function(|lua, (m, n): (Option<f64>, Option<f64>)| {
            let mut rng = lua
                .app_data_mut::<HostRng>()
                .ok_or_else(|| mlua::Error::runtime("math.random: no generator (host bug)"))?;
            let u = rng.next_f64();
            let int_in = |lo: f64, hi: f64| -> mlua::Result<f64> {
                if lo.fract() != 0.0 || hi.fract() != 0.0 || hi < lo {
                    return Err(mlua::Error::runtime(format!(
                        "math.random: bad interval [{lo}, {hi}]"
                    )));
                }
                Ok((lo + (u * (hi - lo + 1.0)).floor()).min(hi))
            };
            match (m, n) {
                (None, _) => Ok(u),
                (Some(m), None) => int_in(1.0, m),
                (Some(m), Some(n)) => int_in(m, n),
            }
        })?,
    )?;
    g.raw_set(
        "print",
        lua.create_function(|_, args: mlua::Variadic<Value>| {
            let parts: Vec<String> = args
                .iter()
                .map(|v| v.to_string().unwrap_or_else(|_| "?".into()))
                .collect();
            eprintln!("lua: {}", parts.join("\t"));
            Ok(())
        })?,
    )?;
    lua.set_app_data(HostRng::new(0));
    arm_budget(limits.call_budget);
    lua.load(PROTECTED_CALLS)
        .set_name("=floe protected calls")
        .exec()?;
    lua.load(prelude).set_name("=prelude.lua").exec()?;
    // Read-only libraries and globals, a private writable environment per state, and the
    // "safe environment" that lets Luau turn builtin calls into fast calls.
    lua.sandbox(true)?;
    lua.set_memory_limit(limits.memory_bytes)?;
    Ok(lua)
}
