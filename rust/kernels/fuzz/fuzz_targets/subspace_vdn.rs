//! `vdn_subspace_target`: the RES target of VDN over the greedy subspace.
#![no_main]

use libfuzzer_sys::fuzz_target;
use res_core_kernels::{greedy_actions, on_calling_thread, vdn_subspace_target, Dims, Real};
use res_core_kernels_fuzz::{assert_within, bits, check_error, dims_of, elements, for_either_float, to_f64, Input};

fuzz_target!(|data: &[u8]| {
    let mut input = Input::new(data);
    for_either_float!(input, run);
});

fn run<T: Real>(input: &mut Input) {
    let (s, n, k) = (input.dim(70), input.dim(12), input.dim(20));
    let Some(dims) = dims_of(input, Dims { states: s, agents: n, actions: k }, || Dims::new(s, n, k)) else { return };
    let per = elements(&[s, n, k]);
    let (q, tq) = (input.buf::<T>(per), input.buf::<T>(per));
    let avail = input.flag().then(|| input.avail(per));
    let (beta, dedup) = (input.param(0.0, 50.0), input.flag());
    let mut out = vec![T::zero(); input.len_for(Some(s))];
    let mut g = vec![-1i64; input.len_for(elements(&[s, n]))];
    let av = avail.as_deref();
    if let Err(err) = vdn_subspace_target(&q, &tq, av, dims, beta, dedup, &mut out, &mut g) {
        return check_error(&err);
    }
    let mut want = vec![0i64; g.len()];
    greedy_actions(&q, av, dims, &mut want).expect("the target accepted these buffers");
    assert_eq!(g, want, "greedy actions differ from greedy_actions");
    let (mut again, mut g2) = (vec![T::zero(); out.len()], vec![0i64; g.len()]);
    on_calling_thread(|| vdn_subspace_target(&q, &tq, av, dims, beta, dedup, &mut again, &mut g2)).expect("accepted once");
    assert_eq!(bits(&out), bits(&again), "results depend on the thread placement");
    if !input.tame {
        return;
    }
    // a softmax-weighted mean of the subspace's target sums lies between their extremes (taken
    // here over every entry of the subspace, counted or not)
    for (st, &o) in out.iter().enumerate() {
        let (qt, gs) = (&tq[st * n * k..(st + 1) * n * k], &g[st * n..(st + 1) * n]);
        let greedy: f64 = (0..n).map(|a| to_f64(qt[a * k + gs[a] as usize])).sum();
        let sums = (0..n * k).map(|j| greedy - to_f64(qt[j / k * k + gs[j / k] as usize]) + to_f64(qt[j]));
        let (lo, hi) = sums.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| (lo.min(x), hi.max(x)));
        assert_within(to_f64(o), lo, hi, 1e-4, &format!("state {st}"));
    }
}
