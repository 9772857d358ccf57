//! `drqn_sequence_backward`: the DRQN's gradients over whole sequences, on what the forward
//! saved or on raw buffers.
#![no_main]

use libfuzzer_sys::fuzz_target;
use res_core_kernels::{drqn_sequence_backward, drqn_sequence_forward, DrqnParams, DrqnSaved, DrqnSequenceDims, Real};
use res_core_kernels_fuzz::{all_finite, bits, check_error, dims_of, drqn_params, elements, for_either_float, is_f64, Input, MAX_BUFFER};

fuzz_target!(|data: &[u8]| {
    let mut input = Input::new(data);
    for_either_float!(input, run);
});

/// activations, out and gates: from the forward when `consistent` (None if it refuses), else raw.
fn forward<T: Real>(input: &mut Input, x: &[T], h0: &[T], p: &DrqnParams<'_, T>, d: DrqnSequenceDims, consistent: bool) -> Option<[Vec<T>; 3]> {
    let (n, t, h) = (d.rows, d.steps, d.hidden);
    if !consistent {
        return Some([input.buf(elements(&[n, t, h])), input.buf(elements(&[n, t, h])), input.buf(elements(&[n, t, 4, h]))]);
    }
    // (capped like every buffer: dims built as a literal may imply more than memory holds)
    let size = |s: &[usize]| elements(s).unwrap_or(0).min(MAX_BUFFER);
    let (mut a, mut out, mut gates) = (vec![T::zero(); size(&[n, t, h])], vec![T::zero(); size(&[n, t, h])], vec![T::zero(); size(&[n, t, 4, h])]);
    let mut q = vec![T::zero(); size(&[n, t, d.actions])];
    let saved = DrqnSaved { activations: &mut a, gates: &mut gates };
    drqn_sequence_forward(x, h0, p, d, &mut q, &mut out, Some(saved)).ok()?;
    Some([a, out, gates])
}

fn run<T: Real>(input: &mut Input) {
    let (rows, steps) = (input.dim(40), input.dim(6));
    let (inputs, hidden, actions) = (input.dim(8), input.dim(10), input.dim(6));
    let literal = DrqnSequenceDims { rows, steps, inputs, hidden, actions };
    let Some(d) = dims_of(input, literal, || DrqnSequenceDims::new(rows, steps, inputs, hidden, actions)) else { return };
    let x = input.buf::<T>(elements(&[rows, steps, inputs]));
    let h0 = input.buf::<T>(elements(&[rows, hidden]));
    let w = drqn_params::<T>(input, inputs, hidden, actions);
    let p = DrqnParams::from_slices([&w[0], &w[1], &w[2], &w[3], &w[4], &w[5], &w[6], &w[7]]);
    let consistent = input.flag();
    let Some([a, out, gates]) = forward(input, &x, &h0, &p, d, consistent) else { return };
    let zero = input.rarely(4);
    let (mut dq, mut dh_last) = (input.buf::<T>(elements(&[rows, steps, actions])), input.buf::<T>(elements(&[rows, hidden])));
    if zero {
        dq.fill(T::zero());
        dh_last.fill(T::zero());
    }
    let grads_len = input.len_for(w.iter().try_fold(0usize, |acc, b| acc.checked_add(b.len())));
    let (mut dh0, mut grads) = (vec![T::nan(); input.len_for(elements(&[rows, hidden]))], vec![T::nan(); grads_len]);
    let mut dx = input.flag().then(|| vec![T::nan(); input.len_for(elements(&[rows, steps, inputs]))]);
    let result = drqn_sequence_backward(&dq, &dh_last, &x, &h0, &p, &a, &out, &gates, d, dx.as_deref_mut(), &mut dh0, &mut grads);
    if let Err(err) = result {
        return check_error(&err);
    }
    if dx.is_some() {
        let (mut dh0_2, mut grads_2) = (vec![T::zero(); dh0.len()], vec![T::zero(); grads.len()]);
        drqn_sequence_backward(&dq, &dh_last, &x, &h0, &p, &a, &out, &gates, d, None, &mut dh0_2, &mut grads_2).expect("accepted with dx");
        assert_eq!((bits(&dh0), bits(&grads)), (bits(&dh0_2), bits(&grads_2)), "dx changed the other gradients");
    }
    if input.tame && consistent {
        let dx = dx.unwrap_or_default();
        if zero {
            let zeros = |b: &[T]| b.iter().all(|&v| v == T::zero());
            assert!(zeros(&dh0) && zeros(&grads) && zeros(&dx), "zero output gradients gave non-zero ones");
        }
        assert!(!is_f64::<T>() || all_finite(&[&dh0, &grads, &dx]), "finite inputs gave non-finite gradients");
    }
}
