//! `td_lambda_targets`: PyMARL's `build_td_lambda_targets`.
#![no_main]

use libfuzzer_sys::fuzz_target;
use res_core_kernels::{td_lambda_targets, Real};
use res_core_kernels_fuzz::{all_finite, check_error, elements, for_either_float, Input};

fuzz_target!(|data: &[u8]| {
    let mut input = Input::new(data);
    for_either_float!(input, run);
});

fn run<T: Real>(input: &mut Input) {
    let (batch, time, width) = (input.dim(30), input.dim(40), input.dim(6));
    let steps = elements(&[batch, time.saturating_sub(1)]);
    let zero = input.rarely(4);
    let mut rewards = input.buf::<T>(steps);
    let (terminated, mask) = (input.buf::<T>(steps), input.buf::<T>(steps));
    let mut target_qs = input.buf::<T>(elements(&[batch, time, width]));
    if zero {
        rewards.fill(T::zero());
        target_qs.fill(T::zero());
    }
    let (gamma, lambda) = (input.param(0.0, 1.0), input.param(0.0, 1.0));
    let mut out = vec![T::nan(); input.len_for(elements(&[batch, time.saturating_sub(1), width]))];
    let result = td_lambda_targets(&rewards, &terminated, &mask, &target_qs, batch, time, width, gamma, lambda, &mut out);
    if let Err(err) = result {
        return check_error(&err);
    }
    // zero rewards and target values give 0, unless a flag is non-finite or an episode's
    // terminated flags sum to ±inf: PyMARL's target_qs_(T-1)·(1 - sum_t terminated_t) is then
    // 0·inf = NaN, and the kernel computes PyMARL's formula (regressions.rs pins that case)
    let steps_per_episode = time.saturating_sub(1).max(1);
    let sums_finite = terminated.chunks(steps_per_episode).all(|d| d.iter().fold(T::zero(), |a, &x| a + x).is_finite());
    if zero && all_finite(&[&terminated, &mask]) && sums_finite {
        assert!(out.iter().all(|&x| x == T::zero()), "zero rewards and target_qs gave {out:?}");
    }
}
