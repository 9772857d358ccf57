//! `gru_forward`: the GRU recurrence over whole sequences.
#![no_main]

use libfuzzer_sys::fuzz_target;
use res_core_kernels::{gru_forward, GruDims, Real};
use res_core_kernels_fuzz::{bits, check_error, dims_of, elements, for_either_float, to_f64, Input};

fuzz_target!(|data: &[u8]| {
    let mut input = Input::new(data);
    for_either_float!(input, run);
});

fn run<T: Real>(input: &mut Input) {
    // more than 32 rows: several tasks
    let (rows, steps, hidden) = (input.dim(40), input.dim(8), input.dim(12));
    let Some(d) = dims_of(input, GruDims { rows, steps, hidden }, || GruDims::new(rows, steps, hidden)) else { return };
    let gi = input.buf::<T>(elements(&[rows, steps, 3, hidden]));
    let h0 = input.buf::<T>(elements(&[rows, hidden]));
    let w_hh = input.buf::<T>(elements(&[3, hidden, hidden]));
    let b_hh = input.buf::<T>(elements(&[3, hidden]));
    let mut out = vec![T::nan(); input.len_for(elements(&[rows, steps, hidden]))];
    let mut saved = input.flag().then(|| vec![T::nan(); input.len_for(elements(&[rows, steps, 4, hidden]))]);
    if let Err(err) = gru_forward(&gi, &h0, &w_hh, &b_hh, d, &mut out, saved.as_deref_mut()) {
        return check_error(&err);
    }
    if saved.is_some() {
        let mut plain = vec![T::zero(); out.len()];
        gru_forward(&gi, &h0, &w_hh, &b_hh, d, &mut plain, None).expect("accepted with saved");
        assert_eq!(bits(&plain), bits(&out), "saving the gates changed the outputs");
    }
    if input.tame {
        // h_t = n + z·(h_(t-1) - n) is between n (|n| <= 1) and h_(t-1)
        let bound = h0.iter().fold(1.0f64, |b, &x| b.max(to_f64(x).abs())) * (1.0 + 1e-5);
        assert!(out.iter().all(|&x| to_f64(x).abs() <= bound), "|h_t| above {bound}: {out:?}");
    }
}
