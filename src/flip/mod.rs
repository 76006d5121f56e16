//! The liquid step: named, timed stages over an explicit state (ARCHITECTURE.md, "The liquid
//! step"). So far this module holds the refinement stage's criterion ([`refine`]); the other
//! stages (advection, transfers, pressure, viscosity, reseeding, surface) join it as the
//! `particles` and `pde` modules land.

pub mod refine;

pub use refine::{refine_tree, Adaptivity, ColliderBand, RefineCriterion, COARSEN_MARGIN};
