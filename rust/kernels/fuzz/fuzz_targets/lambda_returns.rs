//! `lambda_returns`: the truncation-aware lambda-return.
#![no_main]

use libfuzzer_sys::fuzz_target;
use res_core_kernels::{lambda_returns, Real};
use res_core_kernels_fuzz::{all_finite, check_error, elements, for_either_float, Input};

fuzz_target!(|data: &[u8]| {
    let mut input = Input::new(data);
    for_either_float!(input, run);
});

fn run<T: Real>(input: &mut Input) {
    let (batch, time) = (input.dim(40), input.dim(80));
    let size = elements(&[batch, time]);
    let zero = input.rarely(4);
    let (mut rewards, mut next_values) = (input.buf::<T>(size), input.buf::<T>(size));
    if zero {
        rewards.fill(T::zero());
        next_values.fill(T::zero());
    }
    let (terminated, mask) = (input.buf::<T>(size), input.buf::<T>(size));
    let (gamma, lambda) = (input.param(0.0, 1.0), input.param(0.0, 1.0));
    let mut out = vec![T::nan(); input.len_for(size)];
    if let Err(err) = lambda_returns(&rewards, &next_values, &terminated, &mask, batch, time, gamma, lambda, &mut out) {
        return check_error(&err);
    }
    // zero rewards and values return 0 (a non-finite terminated flag may make it NaN)
    if zero && all_finite(&[&terminated]) {
        assert!(out.iter().all(|&x| x == T::zero()), "zero rewards and values gave {out:?}");
    }
    for (t, (&o, &m)) in out.iter().zip(&mask).enumerate() {
        assert!(m != T::zero() || o == T::zero(), "step {t}: mask 0 but return {o:?}");
    }
}
