//! The storage scalars of matrices and vectors (f32 or f64); arithmetic is always done in f64.

/// A stored value: `f32` (the project default) or `f64`. Kernels widen to f64 to accumulate.
pub trait Scalar: Copy + Send + Sync + Default + PartialEq + std::fmt::Debug + 'static {
    /// Widens to f64.
    fn to_f64(self) -> f64;
    /// Rounds from f64.
    fn from_f64(v: f64) -> Self;
}

impl Scalar for f32 {
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self as f64
    }
    #[inline(always)]
    fn from_f64(v: f64) -> Self {
        v as f32
    }
}

impl Scalar for f64 {
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self
    }
    #[inline(always)]
    fn from_f64(v: f64) -> Self {
        v
    }
}
