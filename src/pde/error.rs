//! The one error type of the PDE solvers (pressure and viscosity): what input was wrong, or
//! how the assembly or the linear solve failed.

use crate::sparse::SparseError;
use crate::tree::face::FaceChannel;
use crate::tree::{TileId, Topology, TreeError};
use std::fmt;

/// Everything that can go wrong in assembling or solving a PDE on the tile tree.
#[derive(Clone, Debug, PartialEq)]
pub enum PdeError {
    /// The tree refused a request: a missing channel, a channel of the wrong type.
    Tree(TreeError),
    /// A scalar parameter is out of range (`expected` says what was expected).
    BadParameter {
        name: &'static str,
        value: f64,
        expected: &'static str,
    },
    /// A channel or face channel holds NaN or an infinity where the solver reads it.
    NonFinite {
        channel: String,
        tile: TileId,
        /// Local voxel (channels) or face slot (face channels) index.
        index: usize,
        value: f32,
    },
    /// A channel holds a finite value outside its range (a negative viscosity).
    OutOfRange {
        channel: String,
        tile: TileId,
        /// Local voxel index.
        index: usize,
        value: f32,
        expected: &'static str,
    },
    /// A face channel does not match the tree's topology (made for another tree?).
    TopologyMismatch {
        channel: String,
        level: u8,
        expected: usize,
        got: usize,
    },
    /// Assembly of the sparse operators failed.
    Assembly(SparseError),
    /// The linear solve failed (`system`: "pressure" or "viscosity"); the sparse error carries
    /// its report (iterations, residual).
    Solver {
        system: &'static str,
        unknowns: usize,
        error: SparseError,
    },
}

impl From<TreeError> for PdeError {
    fn from(e: TreeError) -> Self {
        Self::Tree(e)
    }
}

impl fmt::Display for PdeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Tree(e) => write!(f, "tile tree: {e}"),
            Self::BadParameter {
                name,
                value,
                expected,
            } => write!(f, "parameter '{name}' is {value}, expected {expected}"),
            Self::NonFinite {
                channel,
                tile,
                index,
                value,
            } => write!(
                f,
                "channel '{channel}' holds {value} at level {} tile {} index {index}",
                tile.level, tile.index
            ),
            Self::OutOfRange {
                channel,
                tile,
                index,
                value,
                expected,
            } => write!(
                f,
                "channel '{channel}' holds {value} at level {} tile {} voxel {index}, expected \
                 {expected}",
                tile.level, tile.index
            ),
            Self::TopologyMismatch {
                channel,
                level,
                expected,
                got,
            } => write!(
                f,
                "face channel '{channel}' has {got} tiles at level {level}, the tree {expected} \
                 (a face channel of another topology?)"
            ),
            Self::Assembly(e) => write!(f, "assembly failed: {e}"),
            Self::Solver {
                system,
                unknowns,
                error,
            } => {
                write!(f, "{system} solve with {unknowns} unknowns failed: {error}")
            }
        }
    }
}

impl std::error::Error for PdeError {}

/// Checks that a face channel has the tree's levels and tile counts.
pub(crate) fn check_faces(topo: &Topology, c: &FaceChannel) -> Result<(), PdeError> {
    match c.mismatch(topo) {
        Some((level, expected, got)) => Err(PdeError::TopologyMismatch {
            channel: c.name().to_string(),
            level,
            expected,
            got,
        }),
        None => Ok(()),
    }
}
