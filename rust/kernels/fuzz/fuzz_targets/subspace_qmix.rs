//! `qmix_subspace_target`: the fused RES target of QMIX over the greedy subspace.
#![no_main]

use libfuzzer_sys::fuzz_target;
use res_core_kernels::{greedy_actions, on_calling_thread, qmix_subspace_target, Dims, QMixWeights, Real};
use res_core_kernels_fuzz::{all_finite, bits, check_error, dims_of, elements, for_either_float, Input};

fuzz_target!(|data: &[u8]| {
    let mut input = Input::new(data);
    for_either_float!(input, run);
});

fn mix<T: Real>(input: &mut Input, s: usize, n: usize, e: usize) -> [Vec<T>; 4] {
    [input.buf(elements(&[s, n, e])), input.buf(elements(&[s, e])), input.buf(elements(&[s, e])), input.buf(Some(s))]
}

fn run<T: Real>(input: &mut Input) {
    let (s, n, k) = (input.dim(70), input.dim(10), input.dim(20));
    // E = 32 is the constant-size path, anything else the general one
    let e = if input.flag() { 32 } else { input.dim(40) };
    let target_e = if input.rarely(32) { input.dim(40) } else { e };
    let Some(dims) = dims_of(input, Dims { states: s, agents: n, actions: k }, || Dims::new(s, n, k)) else { return };
    let per = elements(&[s, n, k]);
    let (q, tq) = (input.buf::<T>(per), input.buf::<T>(per));
    let (w, tw) = (mix::<T>(input, s, n, e), mix::<T>(input, s, n, target_e));
    let avail = input.flag().then(|| input.avail(per));
    let (beta, dedup) = (input.param(0.0, 50.0), input.flag());
    let mut out = vec![T::zero(); input.len_for(Some(s))];
    let mut g = vec![-1i64; input.len_for(elements(&[s, n]))];
    let m = QMixWeights { w1: &w[0], b1: &w[1], w2: &w[2], b2: &w[3], embed: e };
    let tm = QMixWeights { w1: &tw[0], b1: &tw[1], w2: &tw[2], b2: &tw[3], embed: target_e };
    let av = avail.as_deref();
    if let Err(err) = qmix_subspace_target(&q, &tq, m, tm, av, dims, beta, dedup, &mut out, &mut g) {
        return check_error(&err);
    }
    // the greedy actions are those of greedy_actions (the same rule), available ones
    let mut want = vec![0i64; g.len()];
    greedy_actions(&q, av, dims, &mut want).expect("the target accepted these buffers");
    assert_eq!(g, want, "greedy actions differ from greedy_actions");
    for (i, &ga) in g.iter().enumerate() {
        assert!(ga >= 0 && (ga as usize) < k, "greedy action {ga} outside [0, {k})");
        assert!(av.is_none_or(|av| av[i * k + ga as usize] != 0), "greedy action {ga} of row {i} is unavailable");
    }
    // the same bits on the calling thread alone as on rayon's pool
    let (mut again, mut g2) = (vec![T::zero(); out.len()], vec![0i64; g.len()]);
    on_calling_thread(|| qmix_subspace_target(&q, &tq, m, tm, av, dims, beta, dedup, &mut again, &mut g2)).expect("accepted once");
    assert_eq!(bits(&out), bits(&again), "results depend on the thread placement");
    // finite, moderate utilities and weights give a finite target (weights <= 1, one of them 1)
    if input.tame {
        assert!(all_finite(&[&out]), "finite inputs gave {out:?}");
    }
}
