//! `full_space_target`: the softmax of QMIX over every joint action (K^n of them).
#![no_main]

use libfuzzer_sys::fuzz_target;
use res_core_kernels::{full_space_target, joint_action_count, Dims, QMixWeights, Real};
use res_core_kernels_fuzz::{all_finite, check_error, dims_of, elements, for_either_float, Input};

fuzz_target!(|data: &[u8]| {
    let mut input = Input::new(data);
    for_either_float!(input, run);
});

fn mix<T: Real>(input: &mut Input, s: usize, n: usize, e: usize) -> [Vec<T>; 4] {
    [input.buf(elements(&[s, n, e])), input.buf(elements(&[s, e])), input.buf(elements(&[s, e])), input.buf(Some(s))]
}

fn run<T: Real>(input: &mut Input) {
    let (s, n, k, e) = (input.dim(6), input.dim(5), input.dim(7), input.dim(20));
    // a cap below K^n now and then (the error), else at most a few thousand joint actions
    let cap = if input.rarely(8) { input.dim(64) } else { 4096 };
    let Some(dims) = dims_of(input, Dims { states: s, agents: n, actions: k }, || Dims::new(s, n, k)) else { return };
    let per = elements(&[s, n, k]);
    let (q, tq) = (input.buf::<T>(per), input.buf::<T>(per));
    let (w, tw) = (mix::<T>(input, s, n, e), mix::<T>(input, s, n, e));
    let beta = input.param(0.0, 50.0);
    let mut out = vec![T::zero(); input.len_for(Some(s))];
    let m = QMixWeights { w1: &w[0], b1: &w[1], w2: &w[2], b2: &w[3], embed: e };
    let tm = QMixWeights { w1: &tw[0], b1: &tw[1], w2: &tw[2], b2: &tw[3], embed: e };
    match full_space_target(&q, &tq, m, tm, dims, beta, cap, &mut out) {
        Err(err) => check_error(&err),
        Ok(()) => {
            assert!(joint_action_count(dims, cap).is_ok(), "accepted more than max_joint_actions");
            if input.tame {
                assert!(all_finite(&[&out]), "finite inputs gave {out:?}");
            }
        }
    }
}
