//! floe: a spatially adaptive FLIP liquid simulator driven by node graphs.
//!
//! The adaptive core follows Nielsen & Bridson, *Spatially Adaptive FLIP Fluid Simulations in
//! Bifrost* (SIGGRAPH 2016). The module layout and the import rules between modules are
//! described in `ARCHITECTURE.md` of the design folder; lower layers never import higher ones:
//! `math ← tree ← {sparse, levelset, particles} ← pde ← flip`, `graph` knows no core module
//! except for value payload types, `ops` adapts graph values to core calls.

pub mod flip;
pub mod levelset;
pub mod math;
pub mod mesh;
pub mod particles;
pub mod pde;
pub mod sparse;
pub mod tree;

pub mod graph;
pub mod io;
pub mod ops;
pub mod script;
