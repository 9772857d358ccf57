//! `softmax_value`: the stabilized softmax-weighted mean of each row.
#![no_main]

use libfuzzer_sys::fuzz_target;
use res_core_kernels::{softmax_value, Real};
use res_core_kernels_fuzz::{assert_within, check_error, elements, finite_range, for_either_float, Input};

fuzz_target!(|data: &[u8]| {
    let mut input = Input::new(data);
    for_either_float!(input, run);
});

fn run<T: Real>(input: &mut Input) {
    let (rows, width) = (input.dim(70), input.dim(40));
    let size = elements(&[rows, width]);
    let (logits, values) = (input.buf::<T>(size), input.buf::<T>(size));
    let mask = input.flag().then(|| input.avail(size));
    let beta = input.param(0.0, 1e3);
    let mut out = vec![T::zero(); input.len_for(Some(rows))];
    if let Err(err) = softmax_value(&logits, &values, mask.as_deref(), rows, width, beta, &mut out) {
        return check_error(&err);
    }
    // for finite entries the value lies between the smallest and largest kept value (weights
    // in [0, 1], the largest logit's 1); beyond 1e30 the f32 weighted sums may overflow
    for (r, &o) in out.iter().enumerate() {
        let kept = (0..width).filter(|&j| mask.as_ref().is_none_or(|m| m[r * width + j] != 0));
        let row_logits = finite_range(kept.clone().map(|j| logits[r * width + j]));
        let row_values = finite_range(kept.map(|j| values[r * width + j]));
        if let (Some(_), Some((lo, hi))) = (row_logits, row_values) {
            if lo.abs().max(hi.abs()) < T::of(1e30) {
                assert_within(o, lo, hi, 1e-5, &format!("row {r}"));
            }
        }
    }
}
