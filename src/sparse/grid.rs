//! A uniform n³ cell grid cut into 5×5×5 tiles in tile order, as the tile tree will partition
//! it, and the 7-point Dirichlet Poisson matrix on it (for tests, benchmarks and examples).

use super::{BlockPartition, Scalar, SegmentedMatrix, SparseError};

/// Edge length of a tile in cells.
pub const TILE: usize = 5;

/// An n³ grid of cells in tiles of 5³: tiles in lexicographic order (x fastest), the cells of
/// a tile in x-fastest order. When n is not a multiple of 5 the last tile along each axis is
/// trimmed to the cells inside the grid (its block holds only those unknowns).
#[derive(Clone, Debug)]
pub struct TiledGrid {
    n: usize,
    tiles: usize,
    partition: BlockPartition,
}

impl TiledGrid {
    /// The tiled grid of n³ cells.
    pub fn new(n: usize) -> Result<Self, SparseError> {
        let tiles = n.div_ceil(TILE);
        let mut sizes = Vec::with_capacity(tiles * tiles * tiles);
        for tz in 0..tiles {
            for ty in 0..tiles {
                for tx in 0..tiles {
                    sizes.push(Self::extent(n, tx) * Self::extent(n, ty) * Self::extent(n, tz));
                }
            }
        }
        Ok(Self {
            n,
            tiles,
            partition: BlockPartition::from_sizes(&sizes)?,
        })
    }

    fn extent(n: usize, t: usize) -> usize {
        TILE.min(n - TILE * t)
    }

    /// Cells per axis.
    pub fn n(&self) -> usize {
        self.n
    }

    /// The block partition (one block per tile).
    pub fn partition(&self) -> &BlockPartition {
        &self.partition
    }

    /// Unknown index of cell (x, y, z).
    pub fn index(&self, x: usize, y: usize, z: usize) -> usize {
        let (tx, ty, tz) = (x / TILE, y / TILE, z / TILE);
        let t = tx + self.tiles * (ty + self.tiles * tz);
        let (sx, sy) = (Self::extent(self.n, tx), Self::extent(self.n, ty));
        self.partition.offset(t) + (x % TILE) + sx * ((y % TILE) + sy * (z % TILE))
    }

    /// Cell (x, y, z) of local unknown `l` of tile block `t`.
    pub fn cell(&self, t: usize, l: usize) -> (usize, usize, usize) {
        let (tx, ty, tz) = (
            t % self.tiles,
            (t / self.tiles) % self.tiles,
            t / (self.tiles * self.tiles),
        );
        let (sx, sy) = (Self::extent(self.n, tx), Self::extent(self.n, ty));
        (
            TILE * tx + l % sx,
            TILE * ty + (l / sx) % sy,
            TILE * tz + l / (sx * sy),
        )
    }

    /// The 7-point Laplacian with homogeneous Dirichlet conditions outside the grid (diagonal
    /// 6, neighbours -1; unit cells), assembled in parallel tile by tile.
    pub fn poisson_dirichlet<T: Scalar>(&self) -> Result<SegmentedMatrix<T>, SparseError> {
        let n = self.n as isize;
        SegmentedMatrix::assemble(&self.partition, &self.partition, |t, asm| {
            for l in 0..self.partition.size(t) {
                let (x, y, z) = self.cell(t, l);
                asm.add(l, self.index(x, y, z), 6.0)?;
                for (dx, dy, dz) in [
                    (-1, 0, 0),
                    (1, 0, 0),
                    (0, -1, 0),
                    (0, 1, 0),
                    (0, 0, -1),
                    (0, 0, 1),
                ] {
                    let (u, v, w) = (x as isize + dx, y as isize + dy, z as isize + dz);
                    if (0..n).contains(&u) && (0..n).contains(&v) && (0..n).contains(&w) {
                        asm.add(l, self.index(u as usize, v as usize, w as usize), -1.0)?;
                    }
                }
            }
            Ok(())
        })
    }
}
