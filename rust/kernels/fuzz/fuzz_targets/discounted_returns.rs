//! `discounted_returns`: the Monte-Carlo return of the RES regularizer.
#![no_main]

use libfuzzer_sys::fuzz_target;
use res_core_kernels::{discounted_returns, Real};
use res_core_kernels_fuzz::{check_error, elements, for_either_float, Input};

fuzz_target!(|data: &[u8]| {
    let mut input = Input::new(data);
    for_either_float!(input, run);
});

fn run<T: Real>(input: &mut Input) {
    let (batch, time) = (input.dim(40), input.dim(80));
    let size = elements(&[batch, time]);
    let zero_rewards = input.rarely(4);
    let mut rewards = input.buf::<T>(size);
    if zero_rewards {
        rewards.fill(T::zero());
    }
    let mask = input.buf::<T>(size);
    let gamma = input.param(0.0, 1.0);
    let mut out = vec![T::nan(); input.len_for(size)];
    if let Err(err) = discounted_returns(&rewards, &mask, batch, time, gamma, &mut out) {
        return check_error(&err);
    }
    if zero_rewards {
        assert!(out.iter().all(|&x| x == T::zero()), "zero rewards gave {out:?}");
    }
    // a step whose mask is 0 returns 0
    for (t, (&o, &m)) in out.iter().zip(&mask).enumerate() {
        assert!(m != T::zero() || o == T::zero(), "step {t}: mask 0 but return {o:?}");
    }
}
