//! The liquid step: named, timed stages over an explicit state (ARCHITECTURE.md, "The liquid
//! step"): [`LiquidState`] holds the tree (with the liquid and solid level sets), the particles
//! and the grid velocity; [`LiquidState::advance`] runs one frame of steps with the optional
//! [`Effects`] a scene connects; [`refine`] is the refinement criterion and [`extrapolate`] the
//! extension of face velocities into air.

mod error;
pub mod extrapolate;
pub mod refine;
mod state;
mod step;

pub use error::FlipError;
pub use extrapolate::{extrapolate_faces, known_faces, ExtrapolateOptions, ExtrapolateStats};
pub use refine::{
    refine_tree, refine_tree_with, Adaptivity, ColliderBand, ColliderRefine, RefineCriterion,
    VoxelVote, COARSEN_MARGIN,
};
pub use state::{
    collider_channel, volume_expansion, wall_distance, Counters, FrameReport, LiquidParams,
    LiquidSetup, LiquidState, StageTimes, TransferKind, COLLIDER, DENSITY_SLACK, EXPANSION,
    FREE_SURFACE, LIQUID, MAX_ROOTS, PRESSURE, SOLID,
};
pub use step::{Effects, Emitter};
