//! Typed errors of the liquid step: which stage failed and why, or which parameter is wrong.

use crate::tree::TreeError;
use std::fmt;

/// Everything that can go wrong in a liquid step or its set-up.
#[derive(Clone, Debug, PartialEq)]
pub enum FlipError {
    /// A parameter is out of its valid range (`why` says what was expected).
    BadParameter { name: &'static str, why: String },
    /// The tree refused a request (missing channel, wrong type, bad tile).
    Tree(TreeError),
    /// A face channel was made for another topology.
    FaceChannelMismatch {
        channel: String,
        level: u8,
        expected: usize,
        found: usize,
    },
    /// A stage of the step failed; `message` is the lower module's error.
    Stage {
        stage: &'static str,
        message: String,
    },
}

impl From<TreeError> for FlipError {
    fn from(e: TreeError) -> Self {
        Self::Tree(e)
    }
}

impl FlipError {
    /// Wraps a lower module's error as the failure of `stage`.
    pub fn stage(stage: &'static str, e: impl fmt::Display) -> Self {
        Self::Stage {
            stage,
            message: e.to_string(),
        }
    }
}

impl fmt::Display for FlipError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::BadParameter { name, why } => write!(f, "liquid: parameter `{name}`: {why}"),
            Self::Tree(e) => write!(f, "liquid: tile tree: {e}"),
            Self::FaceChannelMismatch {
                channel,
                level,
                expected,
                found,
            } => write!(
                f,
                "liquid: face channel `{channel}` has {found} blocks at level {level}, the tree \
                 has {expected} tiles there (made for another tree?)"
            ),
            Self::Stage { stage, message } => write!(f, "liquid step, stage {stage}: {message}"),
        }
    }
}

impl std::error::Error for FlipError {}
