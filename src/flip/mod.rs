//! The liquid step: named, timed stages over an explicit state (ARCHITECTURE.md, "The liquid
//! step"). So far this module holds the refinement stage's criterion ([`refine`]) and the
//! step's error type ([`FlipError`]); the other stages join it.

mod error;
pub mod extrapolate;
pub mod refine;

pub use error::FlipError;
pub use extrapolate::{extrapolate_faces, known_faces, ExtrapolateOptions, ExtrapolateStats};
pub use refine::{refine_tree, Adaptivity, ColliderBand, RefineCriterion, COARSEN_MARGIN};
