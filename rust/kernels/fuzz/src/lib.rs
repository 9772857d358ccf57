//! What the fuzz targets share: reading sizes, buffers and floats from libFuzzer's bytes.
//!
//! Every target reads the same way: a few mode bits, then dimensions (small, so one run is
//! microseconds; now and then a huge one, which the kernel must refuse), then buffers whose
//! lengths are usually what the dimensions imply (now and then one off, or empty: a clean
//! `Err`), filled with floats from a menu that favours the values kernels get wrong (NaN,
//! ±inf, ±0, the largest and smallest normals, denormals, f32's overflow edge).
//!
//! An exhausted input reads as zeros, so every byte string is a valid input.

use arbitrary::Unstructured;
use num_traits::ToPrimitive;
use res_core_kernels::{KernelError, Real};

/// A reader over one fuzz input.
pub struct Input<'a> {
    u: Unstructured<'a>,
    /// Finite, moderate values only (|x| <= 512): the targets check invariants on these.
    pub tame: bool,
}

/// Floats that break careless numerics; `real` picks among them often.
const SPECIAL: [f64; 16] = [
    f64::NAN,
    f64::INFINITY,
    f64::NEG_INFINITY,
    0.0,
    -0.0,
    f64::MAX,
    -f64::MAX,
    f64::MIN_POSITIVE,
    5e-324,   // the smallest f64 denormal
    1e-310,   // an f64 denormal
    3.4e38,   // just below f32::MAX
    -3.5e38,  // just past it: infinite in f32
    1.4e-45,  // the smallest f32 denormal
    1e-40,    // an f32 denormal
    1e300,    // overflows any product with a number > 1e8
    -87.5,    // below the exp clamp of f32 (-87)
];

/// Huge dimensions, each of which some product of sizes overflows with.
const HUGE: [usize; 6] = [usize::MAX, usize::MAX / 2 + 1, 1 << 32, 1 << 62, isize::MAX as usize, (1 << 31) + 1];

/// Buffers are never longer than this, whatever the dimensions say.
pub const MAX_BUFFER: usize = 1 << 16;

impl<'a> Input<'a> {
    pub fn new(data: &'a [u8]) -> Self {
        let mut input = Self { u: Unstructured::new(data), tame: false };
        input.tame = input.byte() < 96;
        input
    }

    pub fn byte(&mut self) -> u8 {
        self.u.arbitrary().unwrap_or(0)
    }

    pub fn flag(&mut self) -> bool {
        self.byte() & 1 == 1
    }

    /// True with probability about 1/`one_in` (for `one_in` <= 256).
    pub fn rarely(&mut self, one_in: u32) -> bool {
        (self.byte() as u32) < 256 / one_in
    }

    /// A number in 0..=max.
    pub fn size(&mut self, max: usize) -> usize {
        self.u.int_in_range(0..=max).unwrap_or(0)
    }

    /// A dimension: usually in 0..=max, about once in 64 a huge one (never in tame inputs).
    pub fn dim(&mut self, max: usize) -> usize {
        if !self.tame && self.rarely(64) {
            let i = self.size(HUGE.len());
            return HUGE.get(i).copied().unwrap_or_else(|| self.u.arbitrary().unwrap_or(0));
        }
        self.size(max)
    }

    /// An f64 scalar: a special value, a raw bit pattern, or a small number (multiples of 1/64);
    /// finite and within ±512 when tame.
    pub fn real(&mut self) -> f64 {
        let small = |x: i16| x as f64 / 64.0;
        if self.tame {
            let x: i16 = self.u.arbitrary().unwrap_or(0);
            return small(x);
        }
        match self.byte() {
            0..=63 => {
                let i = self.size(SPECIAL.len() - 1);
                SPECIAL[i]
            }
            64..=95 => f64::from_bits(self.u.arbitrary().unwrap_or(0)),
            96..=111 => f32::from_bits(self.u.arbitrary().unwrap_or(0)) as f64,
            _ => small(self.u.arbitrary().unwrap_or(0)),
        }
    }

    /// A scalar parameter (beta, gamma, lambda): usually in [lo, hi], sometimes anything.
    pub fn param(&mut self, lo: f64, hi: f64) -> f64 {
        if !self.tame && self.rarely(16) {
            return self.real();
        }
        let t = self.byte() as f64 / 255.0;
        match self.byte() {
            0..=15 => lo,
            16..=31 => hi,
            _ => lo + t * (hi - lo),
        }
    }

    /// The length to give a buffer whose shape implies `expected` elements: that, capped at
    /// [`MAX_BUFFER`], or now and then one off or empty.
    pub fn len_for(&mut self, expected: Option<usize>) -> usize {
        let want = expected.unwrap_or(usize::MAX).min(MAX_BUFFER);
        if self.rarely(48) {
            return match self.byte() % 3 {
                0 => 0,
                1 => want.saturating_add(1).min(MAX_BUFFER + 1),
                _ => want.saturating_sub(1),
            };
        }
        want
    }

    /// A buffer of floats for a shape of `expected` elements (see [`Input::len_for`]).
    pub fn buf<T: Real>(&mut self, expected: Option<usize>) -> Vec<T> {
        let len = self.len_for(expected);
        (0..len).map(|_| T::of(self.real())).collect()
    }

    /// A buffer of 0/1 availability bytes (some other non-zero bytes, and a row with none
    /// available now and then), for a shape of `expected` elements.
    pub fn avail(&mut self, expected: Option<usize>) -> Vec<u8> {
        let len = self.len_for(expected);
        let dense = self.byte();
        (0..len)
            .map(|_| {
                let b = self.byte();
                if b == 255 {
                    7 // non-zero counts as available
                } else {
                    u8::from(b <= dense)
                }
            })
            .collect()
    }
}

/// The product of `dims`, None on overflow (then the buffers get a capped length).
pub fn elements(dims: &[usize]) -> Option<usize> {
    dims.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d))
}

/// Every error is fine, but must be a meaningful one: a message a user can act on.
pub fn check_error(e: &KernelError) {
    let text = e.to_string();
    assert!(!text.is_empty(), "an error without a message: {e:?}");
}

/// The smallest and largest of `xs`, when every one is finite.
pub fn finite_range<T: Real>(xs: impl IntoIterator<Item = T>) -> Option<(T, T)> {
    let mut range: Option<(T, T)> = None;
    for x in xs {
        if !x.is_finite() {
            return None;
        }
        range = Some(match range {
            None => (x, x),
            Some((lo, hi)) => (lo.min(x), hi.max(x)),
        });
    }
    range
}

/// Asserts `lo - slack <= x <= hi + slack`, slack relative to the magnitudes (rounding of
/// the weighted sums), with `what` in the message.
pub fn assert_within<T: Real>(x: T, lo: T, hi: T, rel: f64, what: &str) {
    let (x, lo, hi) = (to_f64(x), to_f64(lo), to_f64(hi));
    let slack = rel * (1.0 + lo.abs().max(hi.abs()));
    assert!(x >= lo - slack && x <= hi + slack, "{what}: {x} outside [{lo}, {hi}]");
}

pub fn to_f64<T: Real>(x: T) -> f64 {
    ToPrimitive::to_f64(&x).unwrap_or(f64::NAN)
}

/// Dimensions through their checked constructor, or now and then (not when tame) as a struct
/// literal: the fields are public, so a caller can skip `new`, and the kernel must still refuse
/// what `new` would. None (after checking the error) when `new` refuses them.
pub fn dims_of<D>(input: &mut Input, literal: D, new: impl FnOnce() -> res_core_kernels::Result<D>) -> Option<D> {
    if !input.tame && input.rarely(16) {
        return Some(literal);
    }
    match new() {
        Ok(d) => Some(d),
        Err(e) => {
            check_error(&e);
            None
        }
    }
}

/// Bit patterns of `xs` with every NaN alike (NaN payloads may differ between code paths).
pub fn bits<T: Real>(xs: &[T]) -> Vec<u64> {
    xs.iter().map(|&x| if x.is_nan() { u64::MAX } else { to_f64(x).to_bits() }).collect()
}

/// Whether every element of every buffer is finite.
pub fn all_finite<T: Real>(bufs: &[&[T]]) -> bool {
    bufs.iter().all(|b| b.iter().all(|x| x.is_finite()))
}

/// Runs `f` for f32 or f64, as the input's next bit says.
#[macro_export]
macro_rules! for_either_float {
    ($input:expr, $run:ident) => {
        if $input.flag() {
            $run::<f32>(&mut $input)
        } else {
            $run::<f64>(&mut $input)
        }
    };
}

/// Whether `T` is f64 (whose range no product of tame values leaves).
pub fn is_f64<T: Real>() -> bool {
    T::of(1e300).is_finite()
}

/// The eight DRQN parameter buffers of I inputs, H hidden units and K actions, in the order
/// of `DrqnParams`' fields (PyTorch's shapes).
pub fn drqn_params<T: Real>(input: &mut Input, i: usize, h: usize, k: usize) -> [Vec<T>; 8] {
    let shapes: [&[usize]; 8] = [&[h, i], &[h], &[3, h, h], &[3, h], &[3, h, h], &[3, h], &[k, h], &[k]];
    shapes.map(|s| input.buf(elements(s)))
}
