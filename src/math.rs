//! Math shared by the adaptive core: glam aliases, exact integer coordinate helpers, boxes and
//! the 1D interpolation kernels (linear, C¹ quadratic B-spline) with their 5-ary refinement
//! masks.
//!
//! ```
//! use floe::math::{floor_div, quadratic_bspline_weights, prolongation_weights, Interp};
//! assert_eq!(floor_div(-1, 5), -1);
//! let w = quadratic_bspline_weights(0.0);
//! assert!((w[0] + w[1] + w[2] - 1.0).abs() < 1e-12);
//! // The middle child of a coarse voxel takes 0.12 / 0.76 / 0.12 of the coarse coefficients.
//! assert_eq!(prolongation_weights(Interp::Quadratic, 2), [0.12, 0.76, 0.12]);
//! ```

pub use glam::{DVec3, I64Vec3, IVec3, Vec3};

/// Voxels per tile edge.
pub const TILE: i64 = 5;
/// Voxels per tile.
pub const TILE_VOXELS: usize = 125;
/// Voxels per haloed tile edge (one ring around a tile).
pub const HALO: usize = 7;
/// Voxels per haloed tile.
pub const HALO_VOXELS: usize = 343;

/// Integer division rounding towards −∞ (tile of a voxel, parent of a tile).
#[inline]
pub fn floor_div(a: i64, b: i64) -> i64 {
    a.div_euclid(b)
}

/// `x / h` for every `x` as one multiplication: with `inv` from [`exact_inverse`] (`h` a power
/// of two, so both are the same correctly rounded scaling by a power of two), else the
/// division. The bits are the division's either way; the multiplication is several times
/// shorter on the dependency chains of the particle loops.
#[inline(always)]
pub fn div_by(x: DVec3, h: f64, inv: Option<f64>) -> DVec3 {
    match inv {
        Some(s) => x * s,
        None => x / h,
    }
}

/// `1 / h` where dividing by `h` equals multiplying by it for every value: `h` a normal power
/// of two whose inverse is normal too (finest voxels of 1/64 or 1/128 m); `None` otherwise.
pub fn exact_inverse(h: f64) -> Option<f64> {
    let inv = 1.0 / h;
    (h.is_normal() && h.to_bits() & ((1u64 << 52) - 1) == 0 && inv.is_normal()).then_some(inv)
}

/// Componentwise [`floor_div`].
#[inline]
pub fn floor_div3(a: I64Vec3, b: i64) -> I64Vec3 {
    I64Vec3::new(floor_div(a.x, b), floor_div(a.y, b), floor_div(a.z, b))
}

/// 5^l as an integer.
#[inline]
pub fn pow5(l: u32) -> i64 {
    5i64.pow(l)
}

/// `floor_div3(a, pow5(k))`: the coordinate `k` levels coarser. Each `k` of the tree's
/// range divides by a constant, which compiles to a multiplication instead of a division
/// (point location does three of these per level).
#[inline]
pub fn floor_div3_pow5(a: I64Vec3, k: u32) -> I64Vec3 {
    match k {
        0 => a,
        1 => floor_div3(a, 5),
        2 => floor_div3(a, 25),
        3 => floor_div3(a, 125),
        4 => floor_div3(a, 625),
        5 => floor_div3(a, 3125),
        6 => floor_div3(a, 15625),
        7 => floor_div3(a, 78125),
        8 => floor_div3(a, 390625),
        _ => floor_div3(a, pow5(k)),
    }
}

/// Local voxel index inside a tile, x fastest: `(z * 5 + y) * 5 + x`.
#[inline]
pub const fn voxel_index(x: i64, y: i64, z: i64) -> usize {
    ((z * TILE + y) * TILE + x) as usize
}

/// Local (x, y, z) of a voxel index inside a tile.
#[inline]
pub fn voxel_local(v: usize) -> I64Vec3 {
    let v = v as i64;
    I64Vec3::new(v % TILE, (v / TILE) % TILE, v / (TILE * TILE))
}

/// Axis-aligned box in world coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    pub min: DVec3,
    pub max: DVec3,
}

impl Aabb {
    pub fn new(min: DVec3, max: DVec3) -> Self {
        Self { min, max }
    }
    pub fn contains(&self, p: DVec3) -> bool {
        p.cmpge(self.min).all() && p.cmplt(self.max).all()
    }
    /// Signed distance from `p` to the box surface (negative inside).
    pub fn signed_distance(&self, p: DVec3) -> f64 {
        let c = (self.min + self.max) * 0.5;
        let e = (self.max - self.min) * 0.5;
        let q = (p - c).abs() - e;
        q.max(DVec3::ZERO).length() + q.max_element().min(0.0)
    }
}

/// How values at a coarser level are carried to a finer one (halo ghosts, prolongation,
/// sampling).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Interp {
    /// The child takes its parent's value.
    Injection,
    /// Trilinear interpolation between voxel centres (C⁰).
    Linear,
    /// Tensor-product quadratic B-spline with values as control coefficients (C¹).
    Quadratic,
}

/// The central differences `f(x + e·axis) − f(x − e·axis)` per axis: twice `e` times the
/// gradient of `f` at `x` (callers scale or normalise; left undivided so each keeps its bits).
#[inline]
pub fn central_differences(f: impl Fn(DVec3) -> f64, x: DVec3, e: f64) -> DVec3 {
    DVec3::new(
        f(x + DVec3::X * e) - f(x - DVec3::X * e),
        f(x + DVec3::Y * e) - f(x - DVec3::Y * e),
        f(x + DVec3::Z * e) - f(x - DVec3::Z * e),
    )
}

/// Linear weights for the two voxel centres around a point at fraction `t ∈ [0, 1)`.
#[inline]
pub fn linear_weights(t: f64) -> [f64; 2] {
    [1.0 - t, t]
}

/// Quadratic B-spline weights for centres `c−1, c, c+1` at offset `t ∈ [−½, ½]` from `c`.
#[inline]
pub fn quadratic_bspline_weights(t: f64) -> [f64; 3] {
    let a = 0.5 - t;
    let b = 0.5 + t;
    [0.5 * a * a, 0.75 - t * t, 0.5 * b * b]
}

/// 1D weights over coarse voxels `c−1, c, c+1` that give the coefficient of the fine voxel
/// `s ∈ 0..5` inside coarse voxel `c`.
///
/// Linear: the coarse piecewise-linear function at the fine centre. Quadratic: the knot
/// insertion (blossom) of the coarse spline, `p(x_f) − p'' h_f² / 8`, so that the fine spline
/// built from these coefficients *is* the coarse spline; this is what makes sampling continuous
/// (C¹) across resolution jumps. Both reproduce linear functions.
pub fn prolongation_weights(kind: Interp, s: usize) -> [f32; 3] {
    const LIN: [[f32; 3]; 5] = [
        [0.4, 0.6, 0.0],
        [0.2, 0.8, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.8, 0.2],
        [0.0, 0.6, 0.4],
    ];
    const QUAD: [[f32; 3]; 5] = [
        [0.4, 0.6, 0.0],
        [0.24, 0.72, 0.04],
        [0.12, 0.76, 0.12],
        [0.04, 0.72, 0.24],
        [0.0, 0.6, 0.4],
    ];
    match kind {
        Interp::Injection => [0.0, 1.0, 0.0],
        Interp::Linear => LIN[s],
        Interp::Quadratic => QUAD[s],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn division_by_a_power_of_two_is_its_inverse_multiplication_bit_for_bit() {
        assert_eq!(exact_inverse(1.0 / 128.0), Some(128.0));
        assert_eq!(exact_inverse(4.0), Some(0.25));
        // Not powers of two (1/64 · 5 is a coarser level's voxel), or inverses out of range.
        for h in [
            0.2,
            5.0 / 64.0,
            3.0,
            -0.0,
            f64::MIN_POSITIVE / 4.0,
            f64::INFINITY,
        ] {
            assert_eq!(exact_inverse(h), None, "{h}");
        }
        assert_eq!(exact_inverse(f64::MAX / 2.0 + f64::MAX / 4.0), None);
        let mut s = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            f64::from_bits(s >> 2) // positive, all exponents, subnormals included
        };
        for h in [
            1.0 / 128.0,
            1.0 / 64.0,
            2.0f64.powi(-900),
            2.0f64.powi(900),
            0.2,
        ] {
            let inv = exact_inverse(h);
            for _ in 0..20_000 {
                let x = DVec3::new(next(), -next(), next() * 1e-300);
                let (a, b) = (div_by(x, h, inv), x / h);
                assert_eq!(
                    a.to_array().map(f64::to_bits),
                    b.to_array().map(f64::to_bits),
                    "{x} / {h}"
                );
            }
        }
    }

    #[test]
    fn quadratic_mask_is_knot_insertion() {
        // Coefficient = p(t) - p''/200 in coarse units, p the coarse piece around centre 0.
        for s in 0..5 {
            let t = (s as f64 - 2.0) / 5.0;
            let w = quadratic_bspline_weights(t);
            let lap = [1.0, -2.0, 1.0];
            let m = prolongation_weights(Interp::Quadratic, s);
            for k in 0..3 {
                let expect = w[k] - lap[k] / 200.0;
                assert!((expect - m[k] as f64).abs() < 1e-7, "s {s} k {k}");
            }
        }
    }

    #[test]
    fn masks_reproduce_linear_functions() {
        for kind in [Interp::Linear, Interp::Quadratic] {
            for s in 0..5 {
                let m = prolongation_weights(kind, s);
                let sum: f32 = m.iter().sum();
                let first: f32 = m[2] - m[0];
                assert!((sum - 1.0).abs() < 1e-6);
                assert!((first - (s as f32 - 2.0) / 5.0).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn floor_div_and_locals() {
        assert_eq!(floor_div(-6, 5), -2);
        assert_eq!(floor_div(4, 5), 0);
        for v in 0..125 {
            let l = voxel_local(v);
            assert_eq!(voxel_index(l.x, l.y, l.z), v);
        }
        let b = Aabb::new(DVec3::splat(-1.0), DVec3::splat(1.0));
        assert!((b.signed_distance(DVec3::new(2.0, 0.0, 0.0)) - 1.0).abs() < 1e-12);
        assert!((b.signed_distance(DVec3::ZERO) + 1.0).abs() < 1e-12);
    }
}
