//! The adaptive PDEs on the tile tree (SEED §5): the pressure projection ([`project`]) and its
//! discretisation ([`PressureSystem`]), and implicit viscosity ([`viscosity`]), assembled as segmented sparse
//! matrices over the tree's tiles and solved with the `sparse` module's CG and multigrid.
//!
//! Pressure unknowns sit at the centres of liquid leaf voxels; velocities on faces
//! ([`crate::tree::face::FaceChannel`]). The discretisation is variational (`A = Bᵀ W B`,
//! symmetric by construction), the 7-point stencil where resolution is uniform, consistent in
//! ∇p across 5:1 jumps (coarse pressures interpolated to every fine sub-face), with ghost-fluid
//! free surfaces and cut-cell solids. See `docs/numerical-methods.md`; viscosity (variational,
//! Batty & Bridson 2008, on the same face channels) in `docs/viscosity.md`. Both report bad
//! input and failed solves with the one error type [`PdeError`].
//!
//! ```
//! use floe::math::{DVec3, I64Vec3, Interp};
//! use floe::pde::{project, PressureOptions, PressureProblem};
//! use floe::tree::{face::FaceChannel, ChannelSpec, Restriction, TileTree, TreeSpec};
//! // One level-0 tile refined where z > 0.25: water below z = 0.3 at rest under gravity.
//! let spec = TreeSpec::new(DVec3::ZERO, 0.1, 2).unwrap();
//! let mut tree = TileTree::build(spec, &[I64Vec3::ZERO], |v| v.level < 1 && v.centre.z > 0.25)
//!     .unwrap();
//! tree.add_channel(ChannelSpec::new("phi", 1.0f32, Restriction::Mean, Interp::Linear)).unwrap();
//! tree.fill(|p| (p.z - 0.3) as f32, "phi").unwrap();
//! let mut u = FaceChannel::new("u", tree.topology(), 0.0);
//! u.fill(tree.topology(), |axis, _| if axis == 2 { -9.81 * 0.01 } else { 0.0 });
//! let problem = PressureProblem {
//!     tree: &tree, liquid_phi: "phi", solid_phi: None, solid_velocity: None,
//!     density: 1000.0, dt: 0.01, expansion: 0.0, expansion_channel: None,
//!     initial_pressure: None,
//! };
//! let report = project(&problem, &mut u, &PressureOptions::default()).unwrap();
//! assert!(report.max_divergence_after <= 1e-5 * report.max_divergence_before);
//! ```

mod cells;
mod error;
mod pressure;
mod rows;
pub mod viscosity;

pub use self::cells::{cover, voxel_near, Cover};
pub use self::error::PdeError;
pub use self::pressure::{
    project, FaceKind, FaceRow, PressureOptions, PressurePreconditioner, PressureProblem,
    PressureReport, PressureSystem,
};
pub use self::viscosity::{
    solve_viscosity, SolidBoundary, Viscosity, ViscosityParams, ViscosityPreconditioner,
    ViscosityReport, ViscositySystem,
};
