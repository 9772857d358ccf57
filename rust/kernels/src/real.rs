//! The float types the kernels are generic over (f32 and f64), one code path for both.

use num_traits::Float;

/// A real scalar of the kernels: `f32` or `f64`.
pub trait Real: Float + faer::traits::ComplexField + Send + Sync + std::fmt::Debug + 'static {
    /// Converts a finite `f64` parameter (beta, gamma, lambda) to this type.
    fn of(x: f64) -> Self;
}

impl Real for f32 {
    #[inline(always)]
    fn of(x: f64) -> Self {
        x as f32
    }
}

impl Real for f64 {
    #[inline(always)]
    fn of(x: f64) -> Self {
        x
    }
}

/// ELU with alpha = 1: x for x > 0, exp(x) - 1 otherwise (as `torch.nn.functional.elu`).
#[inline(always)]
pub fn elu<T: Real>(x: T) -> T {
    if x > T::zero() {
        x
    } else {
        x.exp_m1()
    }
}

/// Online max-shifted accumulation of sum_i exp(z_i) v_i / sum_i exp(z_i).
///
/// One pass, no buffer: when a larger z arrives, the running sums are rescaled by
/// exp(m_old - m_new), so no exponent is ever positive. NaN in z or v poisons the result.
#[derive(Clone, Copy, Debug)]
pub struct OnlineSoftmax<T> {
    max: T,
    weight_sum: T,
    weighted_values: T,
}

impl<T: Real> OnlineSoftmax<T> {
    #[inline(always)]
    pub fn new() -> Self {
        Self { max: T::neg_infinity(), weight_sum: T::zero(), weighted_values: T::zero() }
    }

    /// Adds the entry with logit `z` (already multiplied by beta) and value `v`.
    #[inline(always)]
    pub fn push(&mut self, z: T, v: T) {
        if z > self.max {
            let scale = (self.max - z).exp();
            self.weight_sum = self.weight_sum * scale + T::one();
            self.weighted_values = self.weighted_values * scale + v;
            self.max = z;
        } else {
            let w = (z - self.max).exp();
            self.weight_sum = self.weight_sum + w;
            self.weighted_values = self.weighted_values + w * v;
        }
    }

    /// The softmax-weighted mean of the values pushed so far (NaN if none was pushed).
    #[inline(always)]
    pub fn value(&self) -> T {
        self.weighted_values / self.weight_sum
    }
}

impl<T: Real> Default for OnlineSoftmax<T> {
    fn default() -> Self {
        Self::new()
    }
}
