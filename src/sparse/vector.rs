//! Vector kernels in tile order: f64 reductions in a fixed order, so that a result does not
//! depend on the number of threads, and the parallel split of a slice by block offsets.

use super::Scalar;
use rayon::prelude::*;

/// Reductions split vectors into chunks of this many entries, whatever the thread count; the
/// per-chunk partial sums are then added in chunk order.
const REDUCE_CHUNK: usize = 4096;

/// `sum_i x_i y_i` accumulated in f64, identical at any thread count.
///
/// # Panics
/// If the lengths differ (a programming error, like `copy_from_slice`; the solvers check
/// their inputs' sizes and return [`super::SparseError::DimensionMismatch`] before calling).
pub fn dot<X: Scalar, Y: Scalar>(x: &[X], y: &[Y]) -> f64 {
    assert_eq!(x.len(), y.len(), "dot: vectors of different lengths");
    let partial: Vec<f64> = x
        .par_chunks(REDUCE_CHUNK)
        .zip(y.par_chunks(REDUCE_CHUNK))
        .map(|(a, b)| {
            a.iter()
                .zip(b)
                .map(|(&u, &v)| u.to_f64() * v.to_f64())
                .sum::<f64>()
        })
        .collect();
    partial.iter().sum()
}

/// Euclidean norm accumulated in f64, identical at any thread count.
pub fn norm2<X: Scalar>(x: &[X]) -> f64 {
    dot(x, x).sqrt()
}

/// `y <- a x + y`. Panics if the lengths differ (see [`dot`]).
pub fn axpy(a: f64, x: &[f64], y: &mut [f64]) {
    assert_eq!(x.len(), y.len(), "axpy: vectors of different lengths");
    y.par_chunks_mut(REDUCE_CHUNK)
        .zip(x.par_chunks(REDUCE_CHUNK))
        .for_each(|(y, x)| {
            for (y, &x) in y.iter_mut().zip(x) {
                *y += a * x;
            }
        });
}

/// `y <- x + b y`. Panics if the lengths differ (see [`dot`]).
pub fn xpby(x: &[f64], b: f64, y: &mut [f64]) {
    assert_eq!(x.len(), y.len(), "xpby: vectors of different lengths");
    y.par_chunks_mut(REDUCE_CHUNK)
        .zip(x.par_chunks(REDUCE_CHUNK))
        .for_each(|(y, x)| {
            for (y, &x) in y.iter_mut().zip(x) {
                *y = x + b * *y;
            }
        });
}

/// Runs `f(block, slice)` in parallel over the blocks of `data` cut at `offsets`
/// (`offsets.len() - 1` blocks; `offsets[0]` must be 0 and the last equal to `data.len()`).
/// The split is recursive with `split_at_mut`, so every block gets its own disjoint slice
/// without locks or unsafe code.
pub(crate) fn for_each_block_mut<V, F>(offsets: &[usize], data: &mut [V], f: &F)
where
    V: Send,
    F: Fn(usize, &mut [V]) + Sync,
{
    debug_assert_eq!(*offsets.last().unwrap_or(&0), data.len());
    let nb = offsets.len().saturating_sub(1);
    split_rec(offsets, 0, nb, 0, data, f);
}

/// Blocks per leaf task of the recursive split.
const GRAIN: usize = 8;

fn split_rec<V, F>(offsets: &[usize], b0: usize, b1: usize, base: usize, data: &mut [V], f: &F)
where
    V: Send,
    F: Fn(usize, &mut [V]) + Sync,
{
    if b1 - b0 <= GRAIN {
        let mut rest = data;
        for b in b0..b1 {
            let (head, tail) = rest.split_at_mut(offsets[b + 1] - offsets[b]);
            f(b, head);
            rest = tail;
        }
    } else {
        let mid = (b0 + b1) / 2;
        let (left, right) = data.split_at_mut(offsets[mid] - base);
        rayon::join(
            || split_rec(offsets, b0, mid, base, left, f),
            || split_rec(offsets, mid, b1, offsets[mid], right, f),
        );
    }
}

/// Output arrays at least this large (in bytes) ask for transparent huge pages.
const HUGE_MIN_BYTES: usize = 4 << 20;

/// `n` default (zero) values, in memory the kernel may back with transparent huge pages.
pub(crate) fn zeroed_large<T: Clone + Default>(n: usize) -> Vec<T> {
    let v = vec![T::default(); n];
    advise_huge(&v);
    v
}

#[cfg(target_os = "linux")]
fn advise_huge<T>(v: &[T]) {
    const HUGE: usize = 2 << 20;
    let bytes = std::mem::size_of_val(v);
    if bytes < HUGE_MIN_BYTES {
        return;
    }
    let start = v.as_ptr() as usize;
    let lo = start.div_ceil(HUGE) * HUGE;
    let hi = (start + bytes) / HUGE * HUGE;
    if hi > lo {
        // SAFETY: the range lies inside the live allocation of `v`; MADV_HUGEPAGE is advice
        // only (it never changes the contents) and a failure is harmless, so it is ignored.
        unsafe {
            libc::madvise(lo as *mut libc::c_void, hi - lo, libc::MADV_HUGEPAGE);
        }
    }
}

#[cfg(not(target_os = "linux"))]
fn advise_huge<T>(_: &[T]) {}
