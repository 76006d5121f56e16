//! Segmented block-sparse matrices and the linear solvers of the pressure and viscosity
//! systems.
//!
//! Rows and columns are cut into blocks by a [`BlockPartition`] (one block per tile, at most
//! 125 unknowns), which a [`TreePartition`] takes from a tile tree (the selected voxels of
//! every tile) together with scatter/gather between solver vectors and f32 tree channels; a [`SegmentedMatrix`] stores only the non-zero blocks, in a generalised CSR
//! over blocks whose payloads are small per-block CSR matrices with u8 local indices. SpMV,
//! transpose, SpGEMM (and the Galerkin product `Pᵀ A P`), assembly, diagonal extraction and
//! the symmetry check run in parallel over block rows without locks, and their results do
//! not depend on the thread count. [`pcg`] solves SPD systems with a pluggable
//! [`Preconditioner`]: [`Jacobi`] or the aggregation multigrid V-cycle [`AmgPreconditioner`].
//!
//! ```
//! use floe::sparse::{pcg, AmgOptions, AmgPreconditioner, PcgOptions, TiledGrid};
//! let grid = TiledGrid::new(20).unwrap(); // 20³ cells in 5³ tiles
//! let a = grid.poisson_dirichlet::<f32>().unwrap();
//! let b = vec![1.0; a.num_rows()];
//! let mut x = vec![0.0; a.num_rows()];
//! let mut amg = AmgPreconditioner::new(&a, &AmgOptions::default()).unwrap();
//! let report = pcg(&a, &b, &mut x, &mut amg, &PcgOptions { rel_tol: 1e-6, max_iter: 100 })
//!     .unwrap();
//! assert!(report.converged && report.relative_residual <= 1e-6);
//! ```

mod amg;
mod error;
mod grid;
mod matrix;
mod partition;
mod pcg;
mod product;
mod scalar;
mod tree_partition;
mod vector;

pub use self::amg::{AmgOptions, AmgPreconditioner};
pub use self::error::SparseError;
pub use self::grid::{TiledGrid, TILE};
pub use self::matrix::{BlockRef, BlockRowAssembler, SegmentedMatrix};
pub use self::partition::{BlockPartition, MAX_BLOCK};
pub use self::pcg::{pcg, Identity, Jacobi, PcgOptions, Preconditioner, SolveReport};
pub use self::scalar::Scalar;
pub use self::tree_partition::TreePartition;
pub use self::vector::{axpy, dot, norm2, release_buffers, xpby};
