//! Benchmarks of the segmented block-sparse matrix and the multigrid-preconditioned CG.
//!
//! `cargo bench --bench sparse -- --warm-up-time 1 --measurement-time 3 [FILTER]`
//!
//! - `sparse/spmv/{segmented,csr}`: y = A x for the 7-point Dirichlet Laplacian on 128³ cells
//!   (2,097,152 unknowns, tile order), f32 values, f64 vectors; the CSR baseline is a plain
//!   rayon-parallel CSR SpMV (u32 column indices) on the same matrix and ordering.
//! - `sparse/transpose/{segmented,sprs}`: Aᵀ of a non-symmetric 7-point matrix on 128³ cells
//!   (f64 values; sprs: CSR to CSC conversion, which is its transpose into CSR storage).
//! - `sparse/spgemm/{segmented,sprs}`: A·A of the same non-symmetric matrix on 64³ cells.
//! - `sparse/pcg/poisson_{32,64,128}`: AMG setup plus CG to 1e-6 relative residual on n³ cells
//!   (f32 matrix, f64 vectors); iterations and the setup/solve split are printed.

use criterion::{criterion_group, criterion_main, Criterion};
use floe::sparse::{
    pcg, AmgOptions, AmgPreconditioner, PcgOptions, SegmentedMatrix, SparseError, TiledGrid,
};
use rayon::prelude::*;
use std::hint::black_box;
use std::time::{Duration, Instant};

/// A non-symmetric 7-point matrix (diagonal 7, unequal neighbour weights) on the tiled grid.
fn nonsymmetric(grid: &TiledGrid) -> Result<SegmentedMatrix<f64>, SparseError> {
    let n = grid.n() as isize;
    let p = grid.partition();
    SegmentedMatrix::assemble(p, p, |t, asm| {
        for l in 0..p.size(t) {
            let (x, y, z) = grid.cell(t, l);
            asm.add(l, grid.index(x, y, z), 7.0)?;
            let nbrs = [
                (-1, 0, 0, -1.5),
                (1, 0, 0, -0.5),
                (0, -1, 0, -1.25),
                (0, 1, 0, -0.75),
                (0, 0, -1, -1.1),
                (0, 0, 1, -0.9),
            ];
            for (dx, dy, dz, v) in nbrs {
                let (u, w, q) = (x as isize + dx, y as isize + dy, z as isize + dz);
                if (0..n).contains(&u) && (0..n).contains(&w) && (0..n).contains(&q) {
                    asm.add(l, grid.index(u as usize, w as usize, q as usize), v)?;
                }
            }
        }
        Ok(())
    })
}

/// Plain CSR SpMV, parallel over chunks of rows.
fn csr_spmv(ptr: &[usize], idx: &[u32], val: &[f32], x: &[f64], y: &mut [f64]) {
    const ROWS: usize = 1024;
    y.par_chunks_mut(ROWS).enumerate().for_each(|(c, ys)| {
        for (k, y) in ys.iter_mut().enumerate() {
            let i = c * ROWS + k;
            let mut s = 0.0;
            for e in ptr[i]..ptr[i + 1] {
                s += val[e] as f64 * x[idx[e] as usize];
            }
            *y = s;
        }
    });
}

fn to_sprs(a: &SegmentedMatrix<f64>) -> sprs::CsMat<f64> {
    let (ptr, idx, val) = a.to_csr();
    sprs::CsMat::new((a.num_rows(), a.num_cols()), ptr, idx, val)
}

fn bench_spmv(c: &mut Criterion) {
    let grid = TiledGrid::new(128).expect("grid");
    let a = grid.poisson_dirichlet::<f32>().expect("matrix");
    let (ptr, idx, val) = a.to_csr();
    let idx: Vec<u32> = idx.iter().map(|&i| i as u32).collect();
    let val: Vec<f32> = val.iter().map(|&v| v as f32).collect();
    let x: Vec<f64> = (0..a.num_cols())
        .map(|i| 1.0 + (i % 17) as f64 * 0.1)
        .collect();
    let mut y = vec![0.0; a.num_rows()];
    let mut y_csr = vec![0.0; a.num_rows()];
    a.spmv(&x, &mut y).expect("spmv");
    csr_spmv(&ptr, &idx, &val, &x, &mut y_csr);
    let diff = y
        .iter()
        .zip(&y_csr)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(diff < 1e-9, "segmented and CSR SpMV disagree by {diff}");
    println!(
        "spmv matrix: {} unknowns, {} entries, segmented {} MB, CSR {} MB",
        a.num_rows(),
        a.nnz(),
        a.memory_bytes() >> 20,
        (ptr.len() * 8 + idx.len() * 4 + val.len() * 4) >> 20
    );
    let mut g = c.benchmark_group("sparse/spmv");
    g.sample_size(20);
    g.bench_function("segmented", |bch| {
        bch.iter(|| a.spmv(black_box(&x), &mut y).expect("spmv"))
    });
    g.bench_function("csr", |bch| {
        bch.iter(|| csr_spmv(&ptr, &idx, &val, black_box(&x), &mut y_csr))
    });
    g.finish();
}

fn bench_transpose(c: &mut Criterion) {
    let a = nonsymmetric(&TiledGrid::new(128).expect("grid")).expect("matrix");
    let s = to_sprs(&a);
    let mut g = c.benchmark_group("sparse/transpose");
    g.sample_size(10);
    g.bench_function("segmented", |bch| bch.iter(|| black_box(a.transpose())));
    g.bench_function("sprs", |bch| bch.iter(|| black_box(s.to_csc())));
    g.finish();
}

fn bench_spgemm(c: &mut Criterion) {
    let a = nonsymmetric(&TiledGrid::new(64).expect("grid")).expect("matrix");
    let s = to_sprs(&a);
    let prod = a.spgemm(&a).expect("spgemm");
    println!("spgemm: A {} entries, A·A {} entries", a.nnz(), prod.nnz());
    let mut g = c.benchmark_group("sparse/spgemm");
    g.sample_size(10);
    g.bench_function("segmented", |bch| {
        bch.iter(|| black_box(a.spgemm(&a).expect("spgemm")))
    });
    g.bench_function("sprs", |bch| bch.iter(|| black_box(&s * &s)));
    g.finish();
}

fn solve(a: &SegmentedMatrix<f32>) -> (usize, Duration, Duration) {
    let t = Instant::now();
    let mut amg = AmgPreconditioner::new(a, &AmgOptions::default()).expect("AMG setup");
    let setup = t.elapsed();
    let b = vec![1.0; a.num_rows()];
    let mut x = vec![0.0; a.num_rows()];
    let opts = PcgOptions {
        rel_tol: 1e-6,
        max_iter: 200,
    };
    let report = pcg(a, &b, &mut x, &mut amg, &opts).expect("PCG converges");
    (report.iterations, setup, t.elapsed() - setup)
}

fn bench_pcg(c: &mut Criterion) {
    let mut g = c.benchmark_group("sparse/pcg");
    g.sample_size(10);
    for n in [32usize, 64, 128] {
        // Built on first use, inside the closure, which criterion runs only when the filter
        // selects this id (and may run several times).
        let cell = std::cell::OnceCell::new();
        g.bench_function(format!("poisson_{n}"), |bch| {
            let a = cell.get_or_init(|| {
                let a = TiledGrid::new(n)
                    .expect("grid")
                    .poisson_dirichlet::<f32>()
                    .expect("matrix");
                let (its, setup, solve_time) = solve(&a);
                println!(
                    "poisson_{n}: {} unknowns, {its} CG iterations to 1e-6, setup {setup:?}, \
                     solve {solve_time:?}",
                    a.num_rows()
                );
                a
            });
            bch.iter(|| black_box(solve(a)))
        });
    }
    g.finish();
}

criterion_group!(
    benches,
    bench_spmv,
    bench_transpose,
    bench_spgemm,
    bench_pcg
);
criterion_main!(benches);
