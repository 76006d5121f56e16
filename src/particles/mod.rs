//! Adaptive particles in the tile tree: structure-of-arrays storage grouped by the leaf tile
//! (and voxel) that contains each particle, re-blocking after advection by a parallel counting
//! sort, particle↔grid transfers on the adaptive tree with MAC faces
//! ([`FaceChannel`](crate::tree::face::FaceChannel)), FLIP/PIC/APIC updates, RK2/RK3 advection
//! with CFL substeps and collider projection, and per-voxel reseeding and deletion with a
//! target count at each voxel's own level (SEED §4).
//!
//! Particles are samples of a continuous velocity field, not spheres. The grid interpolant
//! ([`FaceField`]) is one global continuous function: the trilinear interpolant of the
//! staggered field at the finest level that stores a value near the point, where absent faces
//! are interpolated from coarser faces and refined regions contribute their level-of-detail
//! means. See `docs/particles.md` for the interpolant, the re-blocking order and the density
//! band.
//!
//! ```
//! use floe::math::{DVec3, I64Vec3, Vec3};
//! use floe::particles::{p2g, FaceField, Particles};
//! use floe::tree::{TileTree, TreeSpec};
//!
//! let spec = TreeSpec::new(DVec3::ZERO, 1.0, 2).unwrap();
//! // One level-0 tile, refined to level 1 where x < 2.
//! let tree = TileTree::build(spec, &[I64Vec3::ZERO], |v| v.level < 1 && v.centre.x < 2.0)
//!     .unwrap();
//! let topo = tree.topology();
//! // A lattice of particles, all moving with velocity (1, 0, 0).
//! let pos: Vec<Vec3> = (0..8000)
//!     .map(|i| Vec3::new((i % 20) as f32, (i / 20 % 20) as f32, (i / 400) as f32) * 0.25 + 0.1)
//!     .collect();
//! let mut particles = Particles::from_positions(pos, vec![Vec3::X; 8000]).unwrap();
//! let stats = particles.reblock(topo).unwrap();
//! assert_eq!(stats.kept, 8000);
//! let grid = p2g(&particles, topo, false).unwrap();
//! let field = FaceField::new(topo, &grid.velocity).unwrap();
//! let u = field.sampler().sample(DVec3::new(2.0, 2.5, 2.5));
//! assert!((u - DVec3::X).length() < 1e-5, "{u}");
//! ```

mod advect;
mod reblock;
mod reseed;
mod sample;
mod storage;
mod transfer;

pub use advect::{advect, tile_speed_bounds, AdvectOptions, AdvectStats, Scheme, Sdf};
pub use reblock::{Locator, ReblockStats};
pub use reseed::{reseed, Liquid, ReseedOptions, ReseedStats};
pub use sample::{FaceField, FaceSampler};
pub use storage::{Particles, AFFINE};
pub use transfer::{g2p, g2p_with_pic, max_face_speed, p2g, Grid, Transfer};

use crate::tree::TreeError;
use std::fmt;

/// What can go wrong with particles.
#[derive(Clone, Debug, PartialEq)]
pub enum ParticleError {
    /// A tree lookup failed (bad level or tile, wrong channel type...).
    Tree(TreeError),
    /// A parameter is out of its valid range.
    BadParameter {
        name: &'static str,
        why: String,
    },
    /// An input array has the wrong length.
    LengthMismatch {
        what: String,
        expected: usize,
        found: usize,
    },
    /// The particles are not blocked for this topology (never blocked, moved since, or the tree
    /// was restructured): call [`Particles::reblock`] first.
    NotBlocked,
    /// A face channel does not match the topology (it was made for another tree).
    FaceChannelMismatch {
        channel: String,
        level: u8,
        expected: usize,
        found: usize,
    },
    /// A face channel holds NaN or infinite values.
    NonFiniteVelocity {
        channel: String,
        level: u8,
        tile: u32,
    },
    NoSuchAttribute {
        name: String,
    },
    AttributeExists {
        name: String,
    },
    /// More particles than the 32-bit offsets can address.
    TooMany {
        count: usize,
    },
}

impl fmt::Display for ParticleError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Tree(e) => write!(f, "particles: {e}"),
            Self::BadParameter { name, why } => write!(f, "particles: parameter `{name}`: {why}"),
            Self::LengthMismatch {
                what,
                expected,
                found,
            } => write!(
                f,
                "particles: {what}: expected {expected} values, got {found}"
            ),
            Self::NotBlocked => write!(
                f,
                "particles are not blocked for this tree (moved, new, or the tree changed): \
                 call reblock first"
            ),
            Self::FaceChannelMismatch {
                channel,
                level,
                expected,
                found,
            } => write!(
                f,
                "particles: face channel '{channel}' has {found} tiles at level {level}, the \
                 tree has {expected}: it was made for another topology"
            ),
            Self::NonFiniteVelocity {
                channel,
                level,
                tile,
            } => write!(
                f,
                "particles: face channel '{channel}' holds a non-finite value in tile {tile} at \
                 level {level}"
            ),
            Self::NoSuchAttribute { name } => {
                write!(f, "particles: no attribute named '{name}'")
            }
            Self::AttributeExists { name } => {
                write!(f, "particles: attribute '{name}' already exists")
            }
            Self::TooMany { count } => write!(
                f,
                "particles: {count} particles exceed the 32-bit addressing limit"
            ),
        }
    }
}

impl std::error::Error for ParticleError {}

impl From<TreeError> for ParticleError {
    fn from(e: TreeError) -> Self {
        Self::Tree(e)
    }
}
