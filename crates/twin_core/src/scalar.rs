//! The evaluator's element type: f32 or f64, one generic instantiated twice.

use faer::traits::RealField;

/// f32 or f64. The evaluator is generic over this; the posterior file's dtype is converted on
/// load, so an f64 file can be served in f32 (half the bytes per step) and vice versa.
pub trait Real: RealField + Copy + Send + Sync + std::fmt::Debug + 'static {
    /// safetensors dtype name, for messages.
    const NAME: &'static str;
    fn from_f64(v: f64) -> Self;
    fn to_f64(self) -> f64;
    fn tanh(self) -> Self;
    fn zero_() -> Self;
    fn one_() -> Self {
        Self::from_f64(1.0)
    }
}

impl Real for f64 {
    const NAME: &'static str = "F64";
    #[inline(always)]
    fn from_f64(v: f64) -> Self {
        v
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self
    }
    #[inline(always)]
    fn tanh(self) -> Self {
        f64::tanh(self)
    }
    #[inline(always)]
    fn zero_() -> Self {
        0.0
    }
}

impl Real for f32 {
    const NAME: &'static str = "F32";
    #[inline(always)]
    fn from_f64(v: f64) -> Self {
        v as f32
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self as f64
    }
    #[inline(always)]
    fn tanh(self) -> Self {
        f32::tanh(self)
    }
    #[inline(always)]
    fn zero_() -> Self {
        0.0
    }
}
