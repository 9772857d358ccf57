//! `gru_backward`: BPTT of the GRU recurrence, on what the forward saved or on raw buffers.
#![no_main]

use libfuzzer_sys::fuzz_target;
use res_core_kernels::{gru_backward, gru_forward, GruDims, Real};
use res_core_kernels_fuzz::{all_finite, check_error, dims_of, elements, for_either_float, is_f64, Input, MAX_BUFFER};

fuzz_target!(|data: &[u8]| {
    let mut input = Input::new(data);
    for_either_float!(input, run);
});

fn run<T: Real>(input: &mut Input) {
    let (rows, steps, hidden) = (input.dim(40), input.dim(8), input.dim(12));
    let Some(d) = dims_of(input, GruDims { rows, steps, hidden }, || GruDims::new(rows, steps, hidden)) else { return };
    let (seq, seq3, seq4) = (elements(&[rows, steps, hidden]), elements(&[rows, steps, 3, hidden]), elements(&[rows, steps, 4, hidden]));
    let h0 = input.buf::<T>(elements(&[rows, hidden]));
    let w_hh = input.buf::<T>(elements(&[3, hidden, hidden]));
    // consistent: out and saved from the forward; else whatever the input holds
    let consistent = input.flag();
    let (out, saved) = if consistent {
        let (gi, b_hh) = (input.buf::<T>(seq3), input.buf::<T>(elements(&[3, hidden])));
        // (capped like every buffer: dims built as a literal may imply more than memory holds)
        let cap = |n: Option<usize>| n.unwrap_or(0).min(MAX_BUFFER);
        let (mut out, mut saved) = (vec![T::zero(); cap(seq)], vec![T::zero(); cap(seq4)]);
        if gru_forward(&gi, &h0, &w_hh, &b_hh, d, &mut out, Some(&mut saved)).is_err() {
            return;
        }
        (out, saved)
    } else {
        (input.buf::<T>(seq), input.buf::<T>(seq4))
    };
    let zero = input.rarely(4);
    let (mut dout, mut dh_last) = (input.buf::<T>(seq), input.buf::<T>(elements(&[rows, hidden])));
    if zero {
        dout.fill(T::zero());
        dh_last.fill(T::zero());
    }
    let mut dgi = vec![T::nan(); input.len_for(seq3)];
    let mut dgh = vec![T::nan(); input.len_for(seq3)];
    let mut dh0 = vec![T::nan(); input.len_for(elements(&[rows, hidden]))];
    if let Err(err) = gru_backward(&dout, &dh_last, &h0, &out, &saved, &w_hh, d, &mut dgi, &mut dgh, &mut dh0) {
        return check_error(&err);
    }
    if input.tame && consistent {
        if zero {
            let zeros = |b: &[T]| b.iter().all(|&x| x == T::zero());
            assert!(zeros(&dgi) && zeros(&dgh) && zeros(&dh0), "zero output gradients gave non-zero ones");
        }
        // (in f32 the carry of 8 steps of tame weights may overflow)
        assert!(!is_f64::<T>() || all_finite(&[&dgi, &dgh, &dh0]), "finite inputs gave non-finite gradients");
    }
}
