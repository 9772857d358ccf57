//! `drqn_sequence_forward`: the DRQN agent over whole sequences.
#![no_main]

use libfuzzer_sys::fuzz_target;
use res_core_kernels::{drqn_sequence_forward, DrqnParams, DrqnSaved, DrqnSequenceDims, Real};
use res_core_kernels_fuzz::{all_finite, bits, check_error, dims_of, drqn_params, elements, for_either_float, is_f64, to_f64, Input};

fuzz_target!(|data: &[u8]| {
    let mut input = Input::new(data);
    for_either_float!(input, run);
});

fn run<T: Real>(input: &mut Input) {
    let (rows, steps) = (input.dim(40), input.dim(6));
    let (inputs, hidden, actions) = (input.dim(8), input.dim(10), input.dim(6));
    let literal = DrqnSequenceDims { rows, steps, inputs, hidden, actions };
    let Some(d) = dims_of(input, literal, || DrqnSequenceDims::new(rows, steps, inputs, hidden, actions)) else { return };
    let x = input.buf::<T>(elements(&[rows, steps, inputs]));
    let h0 = input.buf::<T>(elements(&[rows, hidden]));
    let w = drqn_params::<T>(input, inputs, hidden, actions);
    let p = DrqnParams::from_slices([&w[0], &w[1], &w[2], &w[3], &w[4], &w[5], &w[6], &w[7]]);
    let mut q = vec![T::nan(); input.len_for(elements(&[rows, steps, actions]))];
    let mut out = vec![T::nan(); input.len_for(elements(&[rows, steps, hidden]))];
    let save = input.flag();
    let mut activations = vec![T::nan(); input.len_for(elements(&[rows, steps, hidden]))];
    let mut gates = vec![T::nan(); input.len_for(elements(&[rows, steps, 4, hidden]))];
    let saved = save.then(|| DrqnSaved { activations: &mut activations, gates: &mut gates });
    if let Err(err) = drqn_sequence_forward(&x, &h0, &p, d, &mut q, &mut out, saved) {
        return check_error(&err);
    }
    if save {
        let (mut q2, mut out2) = (vec![T::zero(); q.len()], vec![T::zero(); out.len()]);
        drqn_sequence_forward(&x, &h0, &p, d, &mut q2, &mut out2, None).expect("accepted with saved");
        assert_eq!((bits(&q), bits(&out)), (bits(&q2), bits(&out2)), "saving changed the outputs");
    }
    if input.tame {
        let bound = h0.iter().fold(1.0f64, |b, &v| b.max(to_f64(v).abs())) * (1.0 + 1e-5);
        assert!(out.iter().all(|&v| to_f64(v).abs() <= bound), "|h_t| above {bound}");
        assert!(!is_f64::<T>() || all_finite(&[&q]), "finite inputs gave {q:?}");
    }
}
