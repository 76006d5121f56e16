//! Level sets on the tile tree: adaptive fast-sweeping redistancing (`redistance`) and
//! extension of channels along the normals (`extend`), CSG (`csg`), offsets and smoothing
//! (`offset`, `smooth`), measures (`measure`: volume and area) and animated collider SDFs
//! (`Collider`, `collider_tree`, `sample_collider`), triangle meshes → signed distance
//! (`MeshSdf`, `sample_mesh_sdf`; a mesh is also a collider primitive), and particles → level
//! set (`particles_to_levelset`).
//!
//! Everything works on the adaptive tree directly, level by level, through haloed tiles —
//! never through a uniform narrow band. A level set is an `f32` channel, negative inside
//! (liquid), positive outside; its level-of-detail values follow the channel's restriction.
//! See `docs/levelset.md` for the method and the measured errors per level.
//!
//! ```
//! use floe::levelset::{redistance, RedistanceOptions};
//! use floe::math::{DVec3, I64Vec3, Interp};
//! use floe::tree::{ChannelSpec, Restriction, TileTree, TreeSpec};
//!
//! let spec = TreeSpec::new(DVec3::ZERO, 1.0, 2).unwrap();
//! let mut tree = TileTree::new(spec, &[I64Vec3::ZERO]).unwrap();
//! tree.add_channel(ChannelSpec::new("phi", 10.0f32, Restriction::Mean, Interp::Linear))
//!     .unwrap();
//! // A plane x = 2.3 whose level set is scaled by 3 (|∇φ| = 3).
//! tree.fill(|p| 3.0 * (p.x - 2.3) as f32, "phi").unwrap();
//! redistance(&mut tree, "phi", &RedistanceOptions::default()).unwrap();
//! let mut acc = tree.accessor::<f32>("phi").unwrap();
//! let d = acc.sample(DVec3::new(4.1, 2.5, 2.5), Interp::Linear);
//! assert!((d - 1.8).abs() < 0.02, "{d}");
//! ```

mod collider;
mod extend;
mod mesh_sdf;
mod ops;
mod particles;
mod redistance;

pub use collider::{
    collider_tree, sample_collider, Collider, DQuat, Motion, Placed, Primitive, Transform,
};
pub use extend::{extend, ExtendOptions, Side};
pub use mesh_sdf::{sample_mesh_sdf, MeshSdf, EXACT_VOXELS, FAR_FIELD_BETA, FAR_RELATIVE};
pub use ops::{csg, measure, offset, smooth, CsgOp, Measures};
pub use particles::{mirror_through_walls, particles_to_levelset, CoarseSpheres, ParticleOptions};
pub use redistance::{redistance, LevelReport, RedistanceOptions};

use crate::tree::TreeError;
use std::fmt;

/// What can go wrong in a level-set operation.
#[derive(Clone, Debug, PartialEq)]
pub enum LevelSetError {
    /// A tree operation failed (missing channel, wrong type, bad level...).
    Tree(TreeError),
    /// A parameter is out of its valid range.
    BadParameter { name: &'static str, why: String },
}

impl fmt::Display for LevelSetError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Tree(e) => write!(f, "level set: {e}"),
            Self::BadParameter { name, why } => write!(f, "level set: parameter `{name}`: {why}"),
        }
    }
}

impl std::error::Error for LevelSetError {}

impl From<TreeError> for LevelSetError {
    fn from(e: TreeError) -> Self {
        Self::Tree(e)
    }
}
