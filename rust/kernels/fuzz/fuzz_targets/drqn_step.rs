//! `drqn_step`: one acting step of the DRQN agent (fc -> ReLU -> GRU cell -> fc).
#![no_main]

use libfuzzer_sys::fuzz_target;
use res_core_kernels::{drqn_step, DrqnDims, DrqnParams, Real};
use res_core_kernels_fuzz::{all_finite, check_error, dims_of, drqn_params, elements, for_either_float, is_f64, to_f64, Input};

fuzz_target!(|data: &[u8]| {
    let mut input = Input::new(data);
    for_either_float!(input, run);
});

fn run<T: Real>(input: &mut Input) {
    let (rows, inputs, hidden, actions) = (input.dim(40), input.dim(10), input.dim(12), input.dim(8));
    let literal = DrqnDims { rows, inputs, hidden, actions };
    let Some(d) = dims_of(input, literal, || DrqnDims::new(rows, inputs, hidden, actions)) else { return };
    let x = input.buf::<T>(elements(&[rows, inputs]));
    let h = input.buf::<T>(elements(&[rows, hidden]));
    let w = drqn_params::<T>(input, inputs, hidden, actions);
    let p = DrqnParams::from_slices([&w[0], &w[1], &w[2], &w[3], &w[4], &w[5], &w[6], &w[7]]);
    let mut q = vec![T::nan(); input.len_for(elements(&[rows, actions]))];
    let mut h_next = vec![T::nan(); input.len_for(elements(&[rows, hidden]))];
    if let Err(err) = drqn_step(&x, &h, &p, d, &mut q, &mut h_next) {
        return check_error(&err);
    }
    if input.tame {
        let bound = h.iter().fold(1.0f64, |b, &v| b.max(to_f64(v).abs())) * (1.0 + 1e-5);
        assert!(h_next.iter().all(|&v| to_f64(v).abs() <= bound), "|h'| above {bound}: {h_next:?}");
        assert!(!is_f64::<T>() || all_finite(&[&q]), "finite inputs gave {q:?}");
    }
}
