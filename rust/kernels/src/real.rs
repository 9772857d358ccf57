//! The float types the kernels are generic over (f32 and f64), one code path for both, with a
//! branch-free exp that the compiler vectorizes (the elu of QMIX's hidden layer and the softmax
//! weights are the hot spots of the fused targets).

use num_traits::Float;

/// A real scalar of the kernels: `f32` or `f64`.
pub trait Real: Float + faer::traits::ComplexField + Send + Sync + std::fmt::Debug + 'static {
    /// Converts a finite `f64` parameter (beta, gamma, lambda) to this type.
    fn of(x: f64) -> Self;

    /// The argument below which [`Real::exp_clamped`] clamps (its result is the smallest
    /// normal number there).
    const EXP_LOWEST: Self;

    /// exp(x) for x <= 0, branch-free (vectorizable); exactly 0 below the smallest normal
    /// result, NaN for NaN. Accuracy: within 2 ulp of exp (a Cody-Waite range reduction to
    /// |r| <= ln2/2 and a Taylor polynomial whose truncation error is below 0.1 ulp). Arguments
    /// above 0 are not supported (the kernels pass only x - max or min(x, 0)).
    #[inline(always)]
    fn exp_nonpositive(x: Self) -> Self {
        let e = Self::exp_clamped(x);
        if x < Self::EXP_LOWEST {
            Self::zero()
        } else {
            e
        }
    }

    /// [`Real::exp_nonpositive`] without the final select: below the smallest normal result it
    /// returns about that result (1e-38 in f32, 3e-308 in f64) instead of 0, which is exact
    /// enough wherever 1 is subtracted next (elu).
    fn exp_clamped(x: Self) -> Self;

    /// `x` as f32, when Self is f32 (for f32-only paths), else None.
    fn as_f32(x: &[Self]) -> Option<&[f32]>;

    /// `x` as f32, when Self is f32, else None.
    fn as_f32_mut(x: &mut [Self]) -> Option<&mut [f32]>;
}

impl Real for f32 {
    #[inline(always)]
    fn of(x: f64) -> Self {
        x as f32
    }

    fn as_f32(x: &[f32]) -> Option<&[f32]> {
        Some(x)
    }

    fn as_f32_mut(x: &mut [f32]) -> Option<&mut [f32]> {
        Some(x)
    }

    const EXP_LOWEST: f32 = -87.0; // exp(-87) = 1.6e-38, just above the smallest normal f32

    #[inline(always)]
    fn exp_clamped(x: f32) -> f32 {
        const LOWEST: f32 = f32::EXP_LOWEST;
        const LOG2E: f32 = std::f32::consts::LOG2_E;
        const SHIFT: f32 = 12_582_912.0; // 1.5·2^23: adding it rounds to an integer (ulp 1)
        const LN2_HI: f32 = 0.693_359_4; // 0.693359375: few bits, k·LN2_HI is exact
        const LN2_LO: f32 = -2.121_944_4e-4; // ln2 - LN2_HI
        let xc = if x < LOWEST { LOWEST } else { x }; // NaN stays NaN
        let t = xc.mul_add(LOG2E, SHIFT);
        let k = t - SHIFT; // round(x·log2 e)
        let r = (-k).mul_add(LN2_LO, (-k).mul_add(LN2_HI, xc)); // x - k·ln2, |r| <= ln2/2
                                                                // 1 + r·P(r), P of degree 4 fitted for the least maximal relative error on
                                                                // [-ln2/2, ln2/2] (9.2e-8, 0.8 ulp; with the f32 rounding of the evaluation < 2 ulp)
        const C: [f32; 5] = [0.999_999_7, 0.499_991_5, 0.166_676_36, 0.041_897_93, 0.008_290_315];
        let mut p = C[4];
        for &c in C[..4].iter().rev() {
            p = p.mul_add(r, c);
        }
        let p = p.mul_add(r, 1.0);
        let ki = t.to_bits().wrapping_sub(SHIFT.to_bits()); // k as a two's complement integer
        let scale = f32::from_bits(ki.wrapping_add(127) << 23); // 2^k, k in [-126, 0]
        p * scale
    }
}

impl Real for f64 {
    #[inline(always)]
    fn of(x: f64) -> Self {
        x
    }

    fn as_f32(_: &[f64]) -> Option<&[f32]> {
        None
    }

    fn as_f32_mut(_: &mut [f64]) -> Option<&mut [f32]> {
        None
    }

    const EXP_LOWEST: f64 = -708.0; // exp(-708) = 3.3e-308, just above the smallest normal f64

    #[inline(always)]
    fn exp_clamped(x: f64) -> f64 {
        const LOWEST: f64 = f64::EXP_LOWEST;
        const LOG2E: f64 = std::f64::consts::LOG2_E;
        const SHIFT: f64 = 6_755_399_441_055_744.0; // 1.5·2^52
        const LN2_HI: f64 = 6.931_471_803_691_238e-1; // fdlibm's split of ln 2
        const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
        let xc = if x < LOWEST { LOWEST } else { x };
        let t = xc.mul_add(LOG2E, SHIFT);
        let k = t - SHIFT;
        let r = (-k).mul_add(LN2_LO, (-k).mul_add(LN2_HI, xc));
        // Taylor to degree 13: the truncation error r^14/14! < 5e-18 (0.05 ulp)
        const C: [f64; 14] = [
            1.0,
            1.0,
            1.0 / 2.0,
            1.0 / 6.0,
            1.0 / 24.0,
            1.0 / 120.0,
            1.0 / 720.0,
            1.0 / 5040.0,
            1.0 / 40320.0,
            1.0 / 362880.0,
            1.0 / 3628800.0,
            1.0 / 39916800.0,
            1.0 / 479001600.0,
            1.0 / 6227020800.0,
        ];
        let mut p = C[13];
        for &c in C[..13].iter().rev() {
            p = p.mul_add(r, c);
        }
        let ki = t.to_bits().wrapping_sub(SHIFT.to_bits());
        let scale = f64::from_bits(ki.wrapping_add(1023) << 52); // 2^k, k in [-1022, 0]
        p * scale
    }
}

/// ELU with alpha = 1: x for x > 0, exp(x) - 1 otherwise (as `torch.nn.functional.elu`),
/// with libm's `exp_m1`. Kept for reference and for the tests; the kernels use [`elu_fast`].
#[inline(always)]
pub fn elu<T: Real>(x: T) -> T {
    if x > T::zero() {
        x
    } else {
        x.exp_m1()
    }
}

/// ELU with alpha = 1 through [`Real::exp_clamped`], as max(x, exp(min(x, 0)) - 1): branch-free,
/// so a loop over the hidden units vectorizes. exp(x) - 1 loses nothing that matters here: its absolute error is within
/// 2 ulp of 1 (1e-16 in f64, 1e-7 in f32), far below the parity tolerances, which scale with
/// 1 + |Q_tot|. NaN propagates, -inf gives -1, +inf gives +inf.
#[inline(always)]
pub fn elu_fast<T: Real>(x: T) -> T {
    let neg = if x > T::zero() { T::zero() } else { x }; // NaN stays NaN
    let e = T::exp_clamped(neg) - T::one(); // below the clamp, e - 1 rounds to -1 exactly
                                            // x > 0: e = 0 < x. x <= 0: exp(x) - 1 >= x, and where rounding makes the computed e - 1
                                            // smaller than x (|x| below an ulp of 1), x is the closer one to expm1(x). NaN: e (NaN).
    if x > e {
        x
    } else {
        e
    }
}

/// Lanes of the fixed-width accumulators the kernels reduce with. The arithmetic and its order
/// do not depend on the SIMD instructions the compiler picks (AVX-512, AVX2 or SSE2 give the
/// same bits), only on this constant.
pub(crate) const LANES: usize = 16;

/// Sum of the lanes of an accumulator, in a fixed pairwise order.
#[inline(always)]
pub(crate) fn reduce_lanes<T: Real>(acc: &[T; LANES]) -> T {
    let mut s8 = [T::zero(); 8];
    for i in 0..8 {
        s8[i] = acc[i] + acc[i + 8];
    }
    let mut s4 = [T::zero(); 4];
    for i in 0..4 {
        s4[i] = s8[i] + s8[i + 4];
    }
    (s4[0] + s4[2]) + (s4[1] + s4[3])
}

/// Defines `fn $name<T: Real>(args)` that runs the `#[inline(always)]` function `$inner` (same
/// arguments) compiled, and so vectorized, for the widest x86 SIMD extension this CPU has:
/// AVX-512 (F, DQ, VL), else AVX2; the baseline elsewhere. Every level computes the same bits:
/// the kernels fuse multiply-adds only through `mul_add`, which is exactly rounded everywhere
/// (in hardware with FMA, in libm without), and their sums run in a fixed order over `LANES`.
macro_rules! simd_dispatch {
    ($(#[$meta:meta])* $vis:vis fn $name:ident<$T:ident>($($arg:ident: $ty:ty),* $(,)?) => $inner:ident) => {
        $(#[$meta])*
        $vis fn $name<$T: $crate::real::Real>($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512dq,avx512vl,avx2,fma,bmi2")]
                unsafe fn avx512<$T: $crate::real::Real>($($arg: $ty),*) {
                    $inner($($arg),*)
                }
                #[target_feature(enable = "avx2,fma,bmi2")]
                unsafe fn avx2<$T: $crate::real::Real>($($arg: $ty),*) {
                    $inner($($arg),*)
                }
                if $crate::real::has_avx512() {
                    // SAFETY: this CPU has the features `avx512` is compiled for.
                    return unsafe { avx512($($arg),*) };
                }
                if $crate::real::has_avx2() {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $inner($($arg),*)
        }
    };
}
pub(crate) use simd_dispatch;

/// [`simd_dispatch`] for a function that is not generic over [`Real`] (SMAX's float32 battle
/// steps): `$name` runs `$inner` compiled for AVX2 and FMA where the CPU has them, else for
/// baseline x86-64. Without the `fma` feature every `f32::mul_add` is a call to compiler_builtins'
/// `fmaf`; with it, one instruction. Both round once, so the results are the same bits. What
/// `$inner` calls gets the features only where it is inlined: mark its callees
/// `#[inline(always)]`.
macro_rules! fma_dispatch {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) -> $ret:ty => $inner:path) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma,bmi2")]
                unsafe fn avx2($($arg: $ty),*) -> $ret {
                    $inner($($arg),*)
                }
                if $crate::real::has_avx2() {
                    // SAFETY: this CPU has the features `avx2` is compiled for.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $inner($($arg),*)
        }
    };
}
pub(crate) use fma_dispatch;

#[cfg(target_arch = "x86_64")]
#[inline]
pub(crate) fn has_avx512() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512dq")
        && std::arch::is_x86_feature_detected!("avx512vl")
        && std::arch::is_x86_feature_detected!("fma")
        && std::arch::is_x86_feature_detected!("bmi2")
}

#[cfg(target_arch = "x86_64")]
#[inline]
pub(crate) fn has_avx2() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") && std::arch::is_x86_feature_detected!("bmi2")
}

/// Online max-shifted accumulation of sum_i exp(beta·(l_i - m)) v_i / sum_i exp(beta·(l_i - m)),
/// m = max_i l_i.
///
/// One pass, no buffer: when a larger logit arrives, the running sums are rescaled by
/// exp(beta·(m_old - m_new)), so no exponent is ever positive. The shift is taken on the logits,
/// before the product with beta: beta·l may overflow (beta = 1e38 in f32), beta·(l - m) <= 0
/// never does, and a huge beta gives the limit, the mean value at the largest logits. NaN in l
/// or v poisons the result.
#[derive(Clone, Copy, Debug)]
pub struct OnlineSoftmax<T> {
    beta: T,
    max: T,
    weight_sum: T,
    weighted_values: T,
    empty: bool,
}

impl<T: Real> OnlineSoftmax<T> {
    /// An empty accumulator for inverse temperature `beta` (finite, >= 0).
    #[inline(always)]
    pub fn new(beta: T) -> Self {
        Self { beta, max: T::neg_infinity(), weight_sum: T::zero(), weighted_values: T::zero(), empty: true }
    }

    /// Adds the entry with logit `l` (not multiplied by beta) and value `v`.
    #[inline(always)]
    pub fn push(&mut self, l: T, v: T) {
        if self.empty {
            // the first entry is the maximum so far, whatever it is (-inf included)
            (self.max, self.weight_sum, self.weighted_values, self.empty) = (l, T::one(), v, false);
        } else if l > self.max {
            let scale = (self.beta * (self.max - l)).exp();
            self.weight_sum = self.weight_sum * scale + T::one();
            self.weighted_values = self.weighted_values * scale + v;
            self.max = l;
        } else {
            let w = (self.beta * (l - self.max)).exp();
            self.weight_sum += w;
            self.weighted_values += w * v;
        }
    }

    /// The softmax-weighted mean of the values pushed so far (NaN if none was pushed).
    #[inline(always)]
    pub fn value(&self) -> T {
        self.weighted_values / self.weight_sum
    }
}

/// Two-pass max-shifted softmax-weighted mean over the entries with `keep[i]`:
/// sum exp(beta·(l_i - m)) v_i / sum exp(beta·(l_i - m)), m = max l_i over the kept entries.
/// The shift is taken on the logits, before the product with beta, so no finite beta overflows
/// (beta·l may, beta·(l - m) <= 0 does not; see [`OnlineSoftmax`]). Branch-free and
/// vectorizable: lane-wise maxima, exps and sums over `LANES` accumulators (a fixed order), entries not kept replaced by 0 after the product, so
/// whatever they hold (stale numbers, inf, NaN) never reaches the result. NaN in a kept l or v
/// poisons the result (exp(NaN) is NaN).
#[inline(always)]
pub(crate) fn softmax_mean<T: Real>(l: &[T], beta: T, v: &[T], keep: &[bool]) -> T {
    let z = l;
    let len = z.len();
    let (v, keep) = (&v[..len], &keep[..len]);
    // full chunks of LANES entries, then the last partial one padded (not kept) to a full chunk,
    // so that every exp runs vectorized; selects with `&`, not `&&`, so no lane branches
    let full = len / LANES * LANES;
    let (mut zt, mut vt, mut kt) = ([T::zero(); LANES], [T::zero(); LANES], [false; LANES]);
    zt[..len - full].copy_from_slice(&z[full..]);
    vt[..len - full].copy_from_slice(&v[full..]);
    kt[..len - full].copy_from_slice(&keep[full..]);
    let has_tail = full < len;
    let lanes = |x: &[T]| -> [T; LANES] { x.try_into().expect("a full chunk") };
    let flags = |x: &[bool]| -> [bool; LANES] { x.try_into().expect("a full chunk") };
    let mut mx = [T::neg_infinity(); LANES];
    let mut max_step = |zz: &[T; LANES], kk: &[bool; LANES]| {
        for l in 0..LANES {
            mx[l] = if kk[l] & (zz[l] > mx[l]) { zz[l] } else { mx[l] };
        }
    };
    for (zz, kk) in z[..full].chunks_exact(LANES).zip(keep[..full].chunks_exact(LANES)) {
        max_step(&lanes(zz), &flags(kk));
    }
    if has_tail {
        max_step(&zt, &kt);
    }
    let mut m = T::neg_infinity();
    for &x in &mx {
        m = if x > m { x } else { m };
    }
    if m == T::neg_infinity() {
        // no kept entry above -inf: shift by 0, not by -inf (-inf - -inf would be NaN)
        m = T::zero();
    }
    let (mut ws, mut wv) = ([T::zero(); LANES], [T::zero(); LANES]);
    let mut sum_step = |zz: &[T; LANES], vv: &[T; LANES], kk: &[bool; LANES]| {
        for l in 0..LANES {
            let e = T::exp_nonpositive(beta * (zz[l] - m));
            let (wl, wvl) = if kk[l] { (e, e * vv[l]) } else { (T::zero(), T::zero()) };
            ws[l] += wl;
            wv[l] += wvl;
        }
    };
    for ((zz, vv), kk) in z[..full].chunks_exact(LANES).zip(v[..full].chunks_exact(LANES)).zip(keep[..full].chunks_exact(LANES)) {
        sum_step(&lanes(zz), &lanes(vv), &flags(kk));
    }
    if has_tail {
        sum_step(&zt, &vt, &kt);
    }
    reduce_lanes(&wv) / reduce_lanes(&ws)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulps64(a: f64, b: f64) -> f64 {
        ((a - b) / b).abs() / f64::EPSILON
    }

    #[test]
    fn exp_f64_is_within_two_ulp() {
        // under Miri (a thousand times slower) a coarser grid: the same code, fewer points
        let (step, near_zero) = if cfg!(miri) { (0.731, 100) } else { (0.000_731, 100_000) };
        let mut worst: f64 = 0.0;
        let mut x = -707.9;
        while x <= 0.0 {
            worst = worst.max(ulps64(f64::exp_nonpositive(x), x.exp()));
            x += step;
        }
        for i in 0..near_zero {
            let x = -(i as f64) * 1e-6;
            worst = worst.max(ulps64(f64::exp_nonpositive(x), x.exp()));
        }
        assert!(worst <= 2.0, "worst {worst} ulp");
    }

    #[test]
    fn exp_f32_is_within_two_ulp() {
        let mut worst: f64 = 0.0;
        let step = if cfg!(miri) { 0.37 } else { 0.000_37 };
        let mut x = -86.99f32;
        while x <= 0.0 {
            let (got, want) = (f32::exp_nonpositive(x) as f64, (x as f64).exp());
            worst = worst.max(((got - want) / want).abs() / f32::EPSILON as f64);
            x += step;
        }
        assert!(worst <= 2.0, "worst {worst} ulp");
    }

    #[test]
    fn exp_edges() {
        assert_eq!(f64::exp_nonpositive(0.0), 1.0);
        assert_eq!(f32::exp_nonpositive(0.0), 1.0);
        assert_eq!(f64::exp_nonpositive(-1e300), 0.0);
        assert_eq!(f64::exp_nonpositive(f64::NEG_INFINITY), 0.0);
        assert_eq!(f32::exp_nonpositive(f32::NEG_INFINITY), 0.0);
        assert!(f64::exp_nonpositive(f64::NAN).is_nan());
        assert!(f32::exp_nonpositive(f32::NAN).is_nan());
    }

    #[test]
    fn elu_fast_matches_elu() {
        let (points, spacing) = if cfg!(miri) { (200, 0.1) } else { (2000, 0.01) };
        for i in -points..points {
            let x = i as f64 * spacing;
            assert!((elu_fast(x) - elu(x)).abs() <= 2.0 * f64::EPSILON, "{x}");
            let x = x as f32;
            assert!((elu_fast(x) - elu(x)).abs() <= 2.0 * f32::EPSILON, "{x}");
        }
        assert!(elu_fast(f64::NAN).is_nan());
        assert_eq!(elu_fast(f64::NEG_INFINITY), -1.0);
        assert_eq!(elu_fast(f64::INFINITY), f64::INFINITY);
        assert_eq!(elu_fast(-0.0f64), 0.0);
    }

    #[test]
    fn softmax_mean_two_pass() {
        let z = [0.0, 3f64.ln(), 5.0];
        let v = [10.0, 20.0, f64::NAN];
        let got = softmax_mean(&z, 1.0, &v, &[true, true, false]);
        assert!((got - 17.5).abs() < 1e-14);
        assert!(softmax_mean(&z, 1.0, &v, &[true, true, true]).is_nan());
        let z = [f64::NAN, 0.0];
        assert!(softmax_mean(&z, 1.0, &[1.0, 1.0], &[true, true]).is_nan());
    }

    #[test]
    fn overflowing_beta_gives_the_mean_at_the_largest_logits() {
        // beta·l overflows f32 (1e38·4 = inf); the limit beta -> inf is the mean of the values at
        // the maximal logits: (2 + 6) / 2 = 4
        let (l, v) = ([4.0f32, 4.0, 3.0, -2.0], [2.0f32, 6.0, 100.0, -100.0]);
        assert_eq!(softmax_mean(&l, 1e38, &v, &[true; 4]), 4.0);
        let mut acc = OnlineSoftmax::new(1e38f32);
        for (&li, &vi) in l.iter().zip(&v) {
            acc.push(li, vi);
        }
        assert_eq!(acc.value(), 4.0);
        // a first logit of -inf does not poison the online sums (its weight becomes 0)
        let mut acc = OnlineSoftmax::new(1.0f64);
        acc.push(f64::NEG_INFINITY, 7.0);
        acc.push(0.0, 1.0);
        assert_eq!(acc.value(), 1.0);
    }
}
