//! Vector kernels in tile order: f64 reductions in a fixed order, so that a result does not
//! depend on the number of threads, and the parallel split of a slice by block offsets.

use super::Scalar;
use rayon::prelude::*;
use std::any::Any;
use std::sync::Mutex;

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

/// CG's update in one pass: `x <- x + a p`, `r <- r - a q`, returning `|r|²` of the new
/// `r`. Bit for bit [`axpy`]`(a, p, x)`, [`axpy`]`(-a, q, r)` and [`dot`]`(r, r)` (the same
/// chunks and the same sums in the same order), reading the four vectors once instead of
/// three passes over six. Panics if the lengths differ (see [`dot`]).
pub fn cg_update(a: f64, p: &[f64], q: &[f64], x: &mut [f64], r: &mut [f64]) -> f64 {
    let n = x.len();
    assert!(
        p.len() == n && q.len() == n && r.len() == n,
        "cg_update: vectors of different lengths"
    );
    let partial: Vec<f64> = x
        .par_chunks_mut(REDUCE_CHUNK)
        .zip(r.par_chunks_mut(REDUCE_CHUNK))
        .zip(p.par_chunks(REDUCE_CHUNK).zip(q.par_chunks(REDUCE_CHUNK)))
        .map(|((x, r), (p, q))| {
            for (x, &p) in x.iter_mut().zip(p) {
                *x += a * p;
            }
            r.iter_mut()
                .zip(q)
                .map(|(r, &q)| {
                    *r += -a * q;
                    *r * *r
                })
                .sum::<f64>()
        })
        .collect();
    partial.iter().sum()
}

/// `y <- x` and `sum_i r_i x_i` in one pass (bit for bit a copy followed by [`dot`]`(r, x)`).
/// Panics if the lengths differ (see [`dot`]).
pub fn copy_dot(x: &[f64], r: &[f64], y: &mut [f64]) -> f64 {
    assert!(
        x.len() == y.len() && r.len() == y.len(),
        "copy_dot: vectors of different lengths"
    );
    let partial: Vec<f64> = y
        .par_chunks_mut(REDUCE_CHUNK)
        .zip(x.par_chunks(REDUCE_CHUNK).zip(r.par_chunks(REDUCE_CHUNK)))
        .map(|(y, (x, r))| {
            y.copy_from_slice(x);
            r.iter().zip(x.iter()).map(|(&r, &x)| r * x).sum::<f64>()
        })
        .collect();
    partial.iter().sum()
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
    for_each_block_mut_with(offsets, data, &|| (), &|b, s, _: &mut ()| f(b, s));
}

/// [`for_each_block_mut`] with a scratch value `init()` per leaf task (a run of consecutive
/// blocks, see [`GRAIN`]), handed to `f(block, slice, scratch)` for every block of the
/// run in turn: a kernel's per-block work arrays are then cleared once per run rather than
/// once per block (which, for a 2 KB accumulator and a 125-row block, costs as much as the
/// block's arithmetic). The runs are fixed by `offsets` alone, not by the thread count.
pub(crate) fn for_each_block_mut_with<V, S, I, F>(
    offsets: &[usize],
    data: &mut [V],
    init: &I,
    f: &F,
) where
    V: Send,
    I: Fn() -> S + Sync,
    F: Fn(usize, &mut [V], &mut S) + Sync,
{
    debug_assert_eq!(*offsets.last().unwrap_or(&0), data.len());
    let nb = offsets.len().saturating_sub(1);
    split_rec(offsets, 0, nb, 0, data, init, f);
}

/// A run of blocks becomes one leaf task of the recursive split when it has at most this
/// many blocks, or at most [`LEAF_LEN`] values however many blocks it has: a partition of the
/// tree's tiles holds many empty blocks (the pressure system at 128³: 262 k unknowns in 22 k
/// blocks, its coarse levels 466 in 20 k), whose split tasks and scratch arrays would
/// otherwise cost more than their blocks.
const GRAIN: usize = 8;
/// See [`GRAIN`].
const LEAF_LEN: usize = 2048;

fn split_rec<V, S, I, F>(
    offsets: &[usize],
    b0: usize,
    b1: usize,
    base: usize,
    data: &mut [V],
    init: &I,
    f: &F,
) where
    V: Send,
    I: Fn() -> S + Sync,
    F: Fn(usize, &mut [V], &mut S) + Sync,
{
    if b1 - b0 <= GRAIN || offsets[b1] - offsets[b0] <= LEAF_LEN {
        let mut scratch = init();
        let mut rest = data;
        for b in b0..b1 {
            let (head, tail) = rest.split_at_mut(offsets[b + 1] - offsets[b]);
            f(b, head, &mut scratch);
            rest = tail;
        }
    } else {
        let mid = (b0 + b1) / 2;
        let (left, right) = data.split_at_mut(offsets[mid] - base);
        rayon::join(
            || split_rec(offsets, b0, mid, base, left, init, f),
            || split_rec(offsets, mid, b1, offsets[mid], right, init, f),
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

/// The large arrays of dropped matrices, kept for the outputs of later products and
/// transposes (oldest first, with their sizes in bytes).
///
/// A fresh output's pages are cleared by the kernel on first touch, which on this project's
/// machines costs more than the product's own arithmetic (about 1.4 GB/s); a recycled array
/// was touched before. The pool holds at most [`RECYCLE_MAX_BUFFERS`] arrays and
/// [`RECYCLE_MAX_BYTES`] bytes (the oldest are freed first); [`release_buffers`] frees them.
static RECYCLED: Mutex<Vec<(usize, Box<dyn Any + Send>)>> = Mutex::new(Vec::new());
const RECYCLE_MAX_BUFFERS: usize = 8;
const RECYCLE_MAX_BYTES: usize = 512 << 20;

fn recycled() -> std::sync::MutexGuard<'static, Vec<(usize, Box<dyn Any + Send>)>> {
    // The pool holds plain arrays; a panic while it was locked cannot leave it inconsistent.
    RECYCLED.lock().unwrap_or_else(|e| e.into_inner())
}

/// Keeps a large array of a dropped matrix for a later output (small ones are freed).
pub(crate) fn recycle<T: Send + 'static>(v: Vec<T>) {
    let bytes = v.capacity() * std::mem::size_of::<T>();
    if !(HUGE_MIN_BYTES..=RECYCLE_MAX_BYTES).contains(&bytes) {
        return;
    }
    let mut pool = recycled();
    pool.push((bytes, Box::new(v)));
    let mut total: usize = pool.iter().map(|e| e.0).sum();
    while pool.len() > RECYCLE_MAX_BUFFERS || total > RECYCLE_MAX_BYTES {
        total -= pool.remove(0).0;
    }
}

/// Frees the arrays that dropped matrices left for later products (see [`recycle`]); they
/// are otherwise kept (at most 8 arrays, 512 MiB) until a product or transpose reuses them.
pub fn release_buffers() {
    // Taken out first, so that the arrays are freed after the lock is released.
    let pool = std::mem::take(&mut *recycled());
    drop(pool);
}

/// `n` values for an output array whose every entry the caller overwrites: the smallest
/// recycled array that holds `n` values without wasting more than half of it, else
/// [`zeroed_large`]. The values it starts with are unspecified (but initialised).
pub(crate) fn large_for_overwrite<T: Clone + Default + Send + 'static>(n: usize) -> Vec<T> {
    let bytes = n * std::mem::size_of::<T>();
    if bytes >= HUGE_MIN_BYTES {
        let found = {
            let mut pool = recycled();
            let best = pool
                .iter()
                .enumerate()
                .filter_map(|(k, (_, b))| {
                    let cap = b.downcast_ref::<Vec<T>>()?.capacity();
                    (cap >= n && cap <= 2 * n).then_some((cap, k))
                })
                .min();
            best.map(|(_, k)| pool.remove(k).1)
        };
        if let Some(Ok(v)) = found.map(|b| b.downcast::<Vec<T>>()) {
            let mut v = *v;
            v.truncate(n);
            v.resize(n, T::default());
            return v;
        }
    }
    zeroed_large(n)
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

#[cfg(test)]
mod tests {
    use super::*;

    fn wave(n: usize, k: u64) -> Vec<f64> {
        (0..n as u64)
            .map(|i| {
                let h = (i + k).wrapping_mul(0x9E37_79B9_7F4A_7C15);
                ((h >> 40) as f64) / (1u64 << 24) as f64 - 0.5
            })
            .collect()
    }

    fn bits(v: &[f64]) -> Vec<u64> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// The fused CG kernels give the separate kernels' vectors and sums bit for bit, over
    /// several reduction chunks and a partial last one.
    #[test]
    fn fused_kernels_match_the_separate_ones_bit_for_bit() {
        let n = 3 * REDUCE_CHUNK + 77;
        let (p, q) = (wave(n, 1), wave(n, 2));
        let a = 0.37;
        let (mut x1, mut r1) = (wave(n, 3), wave(n, 4));
        let (mut x2, mut r2) = (x1.clone(), r1.clone());
        axpy(a, &p, &mut x1);
        axpy(-a, &q, &mut r1);
        let rr1 = dot(&r1, &r1);
        let rr2 = cg_update(a, &p, &q, &mut x2, &mut r2);
        assert_eq!(bits(&x1), bits(&x2));
        assert_eq!(bits(&r1), bits(&r2));
        assert_eq!(rr1.to_bits(), rr2.to_bits());
        let mut z = vec![f64::NAN; n];
        let rz = copy_dot(&x1, &r1, &mut z);
        assert_eq!(bits(&z), bits(&x1));
        assert_eq!(rz.to_bits(), dot(&r1, &x1).to_bits());
    }

    /// Every block is visited once with its own slice, whether the runs end on the block
    /// count or on the values (many empty blocks, then large ones); a scratch value is made
    /// once per run, not once per block.
    #[test]
    fn block_runs_cover_every_block_once_and_share_a_scratch() {
        let mut sizes = vec![0usize; 5000];
        sizes.extend([3000, 1, 0, 125, 4096, 7]);
        sizes.extend(std::iter::repeat_n(125, 40));
        let mut offsets = vec![0];
        for s in &sizes {
            offsets.push(offsets.last().unwrap() + s);
        }
        let mut data = vec![usize::MAX; *offsets.last().unwrap()];
        let made = std::sync::atomic::AtomicUsize::new(0);
        for_each_block_mut_with(
            &offsets,
            &mut data,
            &|| made.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
            &|b, s: &mut [usize], _| {
                assert_eq!(s.len(), sizes[b]);
                s.iter_mut().for_each(|v| *v = b);
            },
        );
        for (b, w) in offsets.windows(2).enumerate() {
            assert!(data[w[0]..w[1]].iter().all(|&v| v == b));
        }
        // The 5000 empty blocks make one run (of 0 values), not 625 runs of 8.
        let runs = made.into_inner();
        assert!(runs < 40, "{runs} runs");
    }
}
