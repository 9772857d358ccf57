//! Fused RES targets for QMIX: Eq. 19 over the greedy subspace (Algorithm 1), and the softmax over
//! the whole joint action space (for small problems and Theorem 1).
//!
//! Q_tot(q) = elu(q·w1 + b1)·w2 + b2 per state, with w1 (n, E), b1 (E), w2 (E), b2 scalar.
//! The subspace kernel never builds the (n, K, n) joint actions: the hidden layer of joint action
//! (k for agent a, greedy for the others) is h_greedy + (q[a, k] - q[a, g_a])·w1[a, :].

use faer::{Accum, MatMut, MatRef, Par};

use crate::error::{check_beta, check_len, KernelError, Result};
use crate::real::{elu, elu_fast, reduce_lanes, simd_dispatch, softmax_mean, OnlineSoftmax, Real, LANES};
use crate::subspace::{counts, validate_subspace_buffers, Dims};
use crate::tasks::{self, STATES_PER_TASK};

/// Per-state QMIX mixing weights of a batch, row-major: w1 (S, n, E), b1 (S, E), w2 (S, E), b2 (S).
#[derive(Clone, Copy, Debug)]
pub struct QMixWeights<'a, T> {
    pub w1: &'a [T],
    pub b1: &'a [T],
    pub w2: &'a [T],
    pub b2: &'a [T],
    /// E, the mixing embedding size.
    pub embed: usize,
}

/// The mixing weights of one state.
#[derive(Clone, Copy)]
struct StateMix<'a, T> {
    w1: &'a [T],
    b1: &'a [T],
    w2: &'a [T],
    b2: T,
}

impl<'a, T: Real> QMixWeights<'a, T> {
    /// Checks every buffer against S, n and E; `name` is the argument ("mix" or "target_mix").
    pub fn validate(&self, name: &str, dims: Dims) -> Result<()> {
        if self.embed == 0 {
            return Err(KernelError::Shape(format!("{name}.w1: the embedding size E is 0")));
        }
        let (s, n, e) = (dims.states, dims.agents, self.embed);
        check_len(&format!("{name}.w1"), self.w1.len(), s * n * e)?;
        check_len(&format!("{name}.b1"), self.b1.len(), s * e)?;
        check_len(&format!("{name}.w2"), self.w2.len(), s * e)?;
        check_len(&format!("{name}.b2"), self.b2.len(), s)
    }

    #[inline(always)]
    fn state(&self, s: usize, n: usize) -> StateMix<'a, T> {
        let e = self.embed;
        StateMix {
            w1: &self.w1[s * n * e..(s + 1) * n * e],
            b1: &self.b1[s * e..(s + 1) * e],
            w2: &self.w2[s * e..(s + 1) * e],
            b2: self.b2[s],
        }
    }
}

/// `x[..len]`, where `len` is the compile-time embedding size `EF` when it is not 0: slicing
/// to a constant length lets the compiler unroll the hidden-unit loops and keep h in registers.
#[inline(always)]
fn fixed<T, const EF: usize>(x: &[T]) -> &[T] {
    if EF > 0 {
        &x[..EF]
    } else {
        x
    }
}

/// Hidden pre-activation of the greedy joint action: h = b1 + sum_a q[a, g_a]·w1[a, :].
#[inline(always)]
fn greedy_hidden<T: Real, const EF: usize>(q: &[T], g: &[usize], k: usize, mix: &StateMix<'_, T>, h: &mut [T]) {
    let e = h.len();
    if EF > 0 {
        // accumulate in registers: a local array of the constant size, stored once
        let mut acc = [T::zero(); EF];
        acc.copy_from_slice(&mix.b1[..EF]);
        for (a, &ga) in g.iter().enumerate() {
            let qa = q[a * k + ga];
            let w1a = &mix.w1[a * e..a * e + EF];
            for j in 0..EF {
                acc[j] = qa.mul_add(w1a[j], acc[j]);
            }
        }
        h[..EF].copy_from_slice(&acc);
        return;
    }
    h.copy_from_slice(mix.b1);
    for (a, &ga) in g.iter().enumerate() {
        let qa = q[a * k + ga];
        for (hj, &w) in h.iter_mut().zip(&mix.w1[a * e..(a + 1) * e]) {
            *hj = qa.mul_add(w, *hj);
        }
    }
}

/// sum_j elu(h_j + delta·w1a_j)·w2_j: the second layer of QMIX (without b2) for the joint action
/// whose hidden pre-activation is h + delta·w1a (delta = 0 and w1a = h: the greedy one).
/// Fixed-width lane accumulators, E contiguous, LANES hidden units per step, so the loop
/// vectorizes, elu included; a last partial step (E % LANES) is a masked full step.
#[inline(always)]
fn rank_one_value<T: Real, const EF: usize, const GREEDY: bool>(h: &[T], delta: T, w1a: &[T], w2: &[T]) -> T {
    let (h, w1a, w2) = (fixed::<T, EF>(h), fixed::<T, EF>(w1a), fixed::<T, EF>(w2));
    let mut acc = [T::zero(); LANES];
    let (hc, wc, vc) = (h.chunks_exact(LANES), w1a.chunks_exact(LANES), w2.chunks_exact(LANES));
    let (hr, wr, vr) = (hc.remainder(), wc.remainder(), vc.remainder());
    for ((hh, ww), vv) in hc.zip(wc).zip(vc) {
        let hh: &[T; LANES] = hh.try_into().expect("chunks_exact");
        let ww: &[T; LANES] = ww.try_into().expect("chunks_exact");
        let vv: &[T; LANES] = vv.try_into().expect("chunks_exact");
        for l in 0..LANES {
            let x = if GREEDY { hh[l] } else { delta.mul_add(ww[l], hh[l]) };
            acc[l] = elu_fast(x).mul_add(vv[l], acc[l]);
        }
    }
    let rem = hr.len().min(wr.len()).min(vr.len());
    if rem > 0 {
        let (mut th, mut tw, mut tv) = ([T::zero(); LANES], [T::zero(); LANES], [T::zero(); LANES]);
        th[..rem].copy_from_slice(&hr[..rem]);
        tw[..rem].copy_from_slice(&wr[..rem]);
        tv[..rem].copy_from_slice(&vr[..rem]);
        for l in 0..LANES {
            let x = if GREEDY { th[l] } else { delta.mul_add(tw[l], th[l]) };
            let next = elu_fast(x).mul_add(tv[l], acc[l]);
            acc[l] = if l < rem { next } else { acc[l] }; // padding never touches acc (delta may be inf)
        }
    }
    reduce_lanes(&acc)
}

/// From this many actions on, the entries of one agent are computed side by side, one SIMD lane
/// per action (`agent_values_by_lanes`), instead of one entry at a time with the hidden units in
/// the lanes (`rank_one_value`): no horizontal sum per entry, and h, w1[a] and w2 are
/// broadcast once per hidden unit for `ENTRY_LANES` entries. Below it too many lanes would idle.
const LANES_FROM_ACTIONS: usize = 12;

/// Actions of one agent computed together in the lane layout.
const ENTRY_LANES: usize = 16;

/// Q_tot of the joint actions (k for agent a, greedy for the others) for the actions k of
/// `row` (at most `ENTRY_LANES` of agent a's utilities), one lane each:
/// out_k = sum_j elu(h_j + (q[a, k] - q[a, g_a])·w1a_j)·w2_j + b2, j in order; the greedy
/// action's entry (index `greedy_at` of `row`, if there) gets `greedy`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn agent_values_by_lanes<T: Real, const EF: usize>(
    h: &[T],
    row: &[T],
    qg: T,
    w1a: &[T],
    w2: &[T],
    b2: T,
    greedy: T,
    greedy_at: usize,
    out: &mut [T],
) {
    let (h, w1a, w2) = (fixed::<T, EF>(h), fixed::<T, EF>(w1a), fixed::<T, EF>(w2));
    let m = row.len().min(out.len()).min(ENTRY_LANES);
    let mut d = [T::zero(); ENTRY_LANES]; // idle lanes: delta 0 (the greedy joint action), dropped
    for l in 0..m {
        d[l] = row[l] - qg;
    }
    let mut acc = [T::zero(); ENTRY_LANES];
    for ((&hj, &wj), &vj) in h.iter().zip(w1a).zip(w2) {
        for l in 0..ENTRY_LANES {
            acc[l] = elu_fast(d[l].mul_add(wj, hj)).mul_add(vj, acc[l]);
        }
    }
    for l in 0..m {
        out[l] = if l == greedy_at { greedy } else { acc[l] + b2 };
    }
}

/// Q_tot of one network at every kept entry (a, k) of one state's subspace, into `out` (n·K;
/// entries not kept are left as they were, or hold numbers never read). The greedy joint action
/// is computed once and copied to its n entries; every other entry is a rank-one update of the
/// greedy hidden layer.
#[inline(always)]
fn subspace_q_tot<T: Real, const EF: usize>(
    q: &[T],
    g: &[usize],
    k: usize,
    mix: &StateMix<'_, T>,
    keep: &[bool],
    h: &mut [T],
    out: &mut [T],
) {
    let e = h.len();
    greedy_hidden::<T, EF>(q, g, k, mix, h);
    let h: &[T] = h;
    let greedy = rank_one_value::<T, EF, true>(h, T::zero(), h, mix.w2) + mix.b2;
    let by_lanes = k >= LANES_FROM_ACTIONS;
    for (a, &ga) in g.iter().enumerate() {
        let w1a = &mix.w1[a * e..(a + 1) * e];
        let row = &q[a * k..(a + 1) * k];
        let qg = row[ga];
        let (out, keep) = (&mut out[a * k..(a + 1) * k], &keep[a * k..(a + 1) * k]);
        if by_lanes {
            for (c, (rc, oc)) in row.chunks(ENTRY_LANES).zip(out.chunks_mut(ENTRY_LANES)).enumerate() {
                let at = ga.wrapping_sub(c * ENTRY_LANES); // >= ENTRY_LANES (no lane) unless here
                agent_values_by_lanes::<T, EF>(h, rc, qg, w1a, mix.w2, mix.b2, greedy, at, oc);
            }
        } else {
            for (kk, (o, &kp)) in out.iter_mut().zip(keep).enumerate() {
                if !kp {
                    continue;
                }
                *o = if kk == ga { greedy } else { rank_one_value::<T, EF, false>(h, row[kk] - qg, w1a, mix.w2) + mix.b2 };
            }
        }
    }
}

/// The greedy action of every agent of one state, as `subspace::greedy_of_state` (the first
/// maximum over available actions; the first NaN wins over any number), in two branch-free
/// passes over lanes of 16 actions: the maximum (and whether a NaN is there), then the first
/// action that attains it. Random utilities make a one-pass argmax's branches unpredictable.
#[inline(always)]
fn greedy_branch_free<T: Real>(q: &[T], avail: Option<&[u8]>, k: usize, g: &mut [usize]) {
    if k <= 8 {
        greedy_lanes::<T, 8>(q, avail, k, g)
    } else {
        greedy_lanes::<T, 16>(q, avail, k, g)
    }
}

/// [`greedy_branch_free`] over lanes of W actions.
#[inline(always)]
fn greedy_lanes<T: Real, const W: usize>(q: &[T], avail: Option<&[u8]>, k: usize, g: &mut [usize]) {
    for (a, ga) in g.iter_mut().enumerate() {
        let row = &q[a * k..(a + 1) * k];
        let av = avail.map(|av| &av[a * k..(a + 1) * k]);
        let lanes = |c: usize| {
            let (mut v, mut ok) = ([T::neg_infinity(); W], [false; W]);
            let chunk = &row[c * W..((c + 1) * W).min(k)];
            for l in 0..chunk.len() {
                v[l] = chunk[l];
                ok[l] = av.is_none_or(|av| av[c * W + l] != 0);
            }
            (v, ok)
        };
        let chunks = k.div_ceil(W);
        let (mut mx, mut nan) = ([T::neg_infinity(); W], [false; W]);
        for c in 0..chunks {
            let (v, ok) = lanes(c);
            for l in 0..W {
                nan[l] |= ok[l] & v[l].is_nan();
                mx[l] = if ok[l] && v[l] > mx[l] { v[l] } else { mx[l] };
            }
        }
        let any_nan = nan.iter().fold(false, |x, &y| x | y);
        let mut m = T::neg_infinity();
        let mut half = W;
        while half > 1 {
            // a tree of maxima (the maximum is exact in any order; NaN never enters mx)
            half /= 2;
            for l in 0..half {
                mx[l] = if mx[l + half] > mx[l] { mx[l + half] } else { mx[l] };
            }
        }
        m = if mx[0] > m { mx[0] } else { m };
        let mut best = usize::MAX;
        for c in 0..chunks {
            let (v, ok) = lanes(c);
            let mut first = W;
            for l in (0..W).rev() {
                let hit = ok[l] && (if any_nan { v[l].is_nan() } else { v[l] == m });
                first = if hit { l } else { first };
            }
            if first < W {
                best = c * W + first;
                break;
            }
        }
        // every agent has an available action (validated), so a hit exists; 0 is a safe default
        *ga = if best == usize::MAX { 0 } else { best };
    }
}

/// Per-task scratch of the fused target, allocated once per task (not per state).
struct Scratch<T> {
    g: Vec<usize>,
    h: Vec<T>,
    logits: Vec<T>,
    values: Vec<T>,
    weights: Vec<T>,
    keep: Vec<bool>,
}

impl<T: Real> Scratch<T> {
    fn new(n: usize, k: usize, e: usize) -> Self {
        Self {
            g: vec![0; n],
            h: vec![T::zero(); e],
            logits: vec![T::zero(); n * k],
            values: vec![T::zero(); n * k],
            weights: vec![T::zero(); n * k],
            keep: vec![false; n * k],
        }
    }
}

/// The inputs of the fused target that every task reads.
struct FusedArgs<'a, T> {
    agent_qs: &'a [T],
    target_agent_qs: &'a [T],
    mix: QMixWeights<'a, T>,
    target_mix: QMixWeights<'a, T>,
    avail: Option<&'a [u8]>,
    dims: Dims,
    beta: T,
    dedup: bool,
}

/// The states `first..first + out.len()`, one after the other (the body of one task).
/// `EF` is the embedding size when it is known at compile time (32, QMIX's default), else 0.
#[inline(always)]
fn fused_task_body<T: Real, const EF: usize>(args: &FusedArgs<'_, T>, first: usize, out: &mut [T], greedy_out: &mut [i64]) {
    let (n, k, per) = (args.dims.agents, args.dims.actions, args.dims.per_state());
    let mut sc = Scratch::<T>::new(n, k, args.mix.embed);
    for (i, o) in out.iter_mut().enumerate() {
        let s = first + i;
        let q = &args.agent_qs[s * per..(s + 1) * per];
        let qt = &args.target_agent_qs[s * per..(s + 1) * per];
        let av = args.avail.map(|av| &av[s * per..(s + 1) * per]);
        greedy_branch_free(q, av, k, &mut sc.g);
        for a in 0..n {
            for kk in 0..k {
                sc.keep[a * k + kk] = counts(av, &sc.g, a, kk, k, args.dedup);
            }
        }
        let (m, mt) = (args.mix.state(s, n), args.target_mix.state(s, n));
        subspace_q_tot::<T, EF>(q, &sc.g, k, &m, &sc.keep, &mut sc.h, &mut sc.logits);
        subspace_q_tot::<T, EF>(qt, &sc.g, k, &mt, &sc.keep, &mut sc.h, &mut sc.values);
        for z in sc.logits.iter_mut() {
            *z = args.beta * *z;
        }
        *o = softmax_mean(&sc.logits, &sc.values, &sc.keep, &mut sc.weights);
        for (dst, &src) in greedy_out[i * n..(i + 1) * n].iter_mut().zip(&sc.g) {
            *dst = src as i64;
        }
    }
}

#[inline(always)]
fn fused_task_e32<T: Real>(args: &FusedArgs<'_, T>, first: usize, out: &mut [T], greedy_out: &mut [i64]) {
    fused_task_body::<T, 32>(args, first, out, greedy_out)
}

#[inline(always)]
fn fused_task_any<T: Real>(args: &FusedArgs<'_, T>, first: usize, out: &mut [T], greedy_out: &mut [i64]) {
    fused_task_body::<T, 0>(args, first, out, greedy_out)
}

simd_dispatch!(fn fused_task_fixed<T>(args: &FusedArgs<'_, T>, first: usize, out: &mut [T], greedy_out: &mut [i64]) => fused_task_e32);
simd_dispatch!(fn fused_task_dyn<T>(args: &FusedArgs<'_, T>, first: usize, out: &mut [T], greedy_out: &mut [i64]) => fused_task_any);

/// One task: the constant-size path for E = 32, the general one otherwise.
fn fused_task<T: Real>(args: &FusedArgs<'_, T>, first: usize, out: &mut [T], greedy_out: &mut [i64]) {
    if args.mix.embed == 32 {
        fused_task_fixed(args, first, out, greedy_out)
    } else {
        fused_task_dyn(args, first, out, greedy_out)
    }
}

/// The fused RES target of QMIX (Eq. 19 over the greedy subspace, double estimators).
///
/// For each state s: g = greedy actions of `agent_qs` over available actions; for each counted
/// entry (a, k) of the subspace (see `subspace::counts`), logit = Q_tot(mix; agent_qs at the joint
/// action) and value = Q_tot(target_mix; target_agent_qs at the same joint action);
/// `out[s] = sum softmax(beta·logit)·value`, `greedy_out[s, :] = g`.
///
/// Shapes: agent_qs, target_agent_qs (S, n, K); avail (S, n, K) 0/1 bytes or None; out (S);
/// greedy_out (S, n). Results do not depend on the thread count: each state is one sequential
/// loop; the batch is split into tasks of `STATES_PER_TASK` states (see `tasks`).
#[allow(clippy::too_many_arguments)]
pub fn qmix_subspace_target<T: Real>(
    agent_qs: &[T],
    target_agent_qs: &[T],
    mix: QMixWeights<'_, T>,
    target_mix: QMixWeights<'_, T>,
    avail: Option<&[u8]>,
    dims: Dims,
    beta: f64,
    dedup: bool,
    out: &mut [T],
    greedy_out: &mut [i64],
) -> Result<()> {
    check_beta(beta)?;
    validate_subspace_buffers(agent_qs, target_agent_qs, avail, dims, out, greedy_out)?;
    mix.validate("mix", dims)?;
    target_mix.validate("target_mix", dims)?;
    if target_mix.embed != mix.embed {
        // Allowed in principle, but the scratch layout below assumes one E; say so clearly.
        return Err(KernelError::Shape(format!("target_mix.w1: embedding size {} differs from mix.w1's {}", target_mix.embed, mix.embed)));
    }
    let args = FusedArgs { agent_qs, target_agent_qs, mix, target_mix, avail, dims, beta: T::of(beta), dedup };
    let n = dims.agents;
    tasks::for_each_task_pair(out, STATES_PER_TASK, greedy_out, STATES_PER_TASK * n, |task, out, greedy_out| {
        fused_task(&args, task * STATES_PER_TASK, out, greedy_out);
    });
    Ok(())
}

/// Joint actions evaluated per faer product in the full-space target.
const JOINT_BLOCK: usize = 512;

/// Number of joint actions K^n, or an error above `max_joint_actions` (or on overflow).
pub fn joint_action_count(dims: Dims, max_joint_actions: usize) -> Result<usize> {
    let count = u32::try_from(dims.agents).ok().and_then(|n| dims.actions.checked_pow(n));
    match count {
        Some(c) if c <= max_joint_actions => Ok(c),
        _ => Err(KernelError::Value(format!(
            "full_space_target: K**n = {}**{} joint actions exceeds max_joint_actions = {max_joint_actions}; \
             use the greedy subspace (qmix_subspace_target) or raise max_joint_actions",
            dims.actions, dims.agents
        ))),
    }
}

/// Q_tot of a block of joint actions: `utilities` (J, n) -> `out` (J), through `hidden` (J, E).
fn mix_block<T: Real>(utilities: &[T], rows: usize, n: usize, mix: &StateMix<'_, T>, hidden: &mut [T], out: &mut [T]) {
    let e = mix.b1.len();
    let lhs = MatRef::from_row_major_slice(&utilities[..rows * n], rows, n);
    let rhs = MatRef::from_row_major_slice(mix.w1, n, e);
    let mut dst = MatMut::from_row_major_slice_mut(&mut hidden[..rows * e], rows, e);
    faer::linalg::matmul::matmul(&mut dst, Accum::Replace, lhs, rhs, T::one(), Par::Seq);
    for (j, o) in out[..rows].iter_mut().enumerate() {
        let row = &hidden[j * e..(j + 1) * e];
        let mut acc = T::zero();
        for ((&x, &b), &w) in row.iter().zip(mix.b1).zip(mix.w2) {
            acc += elu(x + b) * w;
        }
        *o = acc + mix.b2;
    }
}

/// Softmax over every joint action (K^n of them), double estimators:
/// `out[s] = sum_u softmax_u(beta·Q_tot(mix; agent_qs, u))·Q_tot(target_mix; target_agent_qs, u)`.
///
/// Shapes as [`qmix_subspace_target`], without availability. Joint actions are enumerated in
/// blocks; each block's hidden layer is one (J, n)·(n, E) product (faer, sequential).
#[allow(clippy::too_many_arguments)]
pub fn full_space_target<T: Real>(
    agent_qs: &[T],
    target_agent_qs: &[T],
    mix: QMixWeights<'_, T>,
    target_mix: QMixWeights<'_, T>,
    dims: Dims,
    beta: f64,
    max_joint_actions: usize,
    out: &mut [T],
) -> Result<()> {
    check_beta(beta)?;
    let joint = joint_action_count(dims, max_joint_actions)?;
    let per = dims.per_state();
    check_len("agent_qs", agent_qs.len(), dims.states * per)?;
    check_len("target_agent_qs", target_agent_qs.len(), dims.states * per)?;
    mix.validate("mix", dims)?;
    target_mix.validate("target_mix", dims)?;
    check_len("out", out.len(), dims.states)?;
    let (n, k) = (dims.agents, dims.actions);
    let beta = T::of(beta);
    // One task per state: a state is K**n joint actions, enough work to schedule on its own.
    tasks::for_each_item(out, 1, 1, |s, o| {
        let o = &mut o[0];
        let q = &agent_qs[s * per..(s + 1) * per];
        let qt = &target_agent_qs[s * per..(s + 1) * per];
        let (m, mt) = (mix.state(s, n), target_mix.state(s, n));
        let mut u = vec![T::zero(); JOINT_BLOCK * n];
        let mut ut = vec![T::zero(); JOINT_BLOCK * n];
        let mut hidden = vec![T::zero(); JOINT_BLOCK * mix.embed.max(target_mix.embed)];
        let (mut logits, mut values) = (vec![T::zero(); JOINT_BLOCK], vec![T::zero(); JOINT_BLOCK]);
        let mut acc = OnlineSoftmax::new();
        let mut start = 0;
        while start < joint {
            let rows = JOINT_BLOCK.min(joint - start);
            for r in 0..rows {
                // Joint action index in row-major order over agents: agent n-1 varies fastest.
                let mut code = start + r;
                for a in (0..n).rev() {
                    let act = code % k;
                    code /= k;
                    u[r * n + a] = q[a * k + act];
                    ut[r * n + a] = qt[a * k + act];
                }
            }
            mix_block(&u, rows, n, &m, &mut hidden, &mut logits);
            mix_block(&ut, rows, n, &mt, &mut hidden, &mut values);
            for r in 0..rows {
                acc.push(beta * logits[r], values[r]);
            }
            start += rows;
        }
        *o = acc.value();
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// n = 2, K = 2, E = 1: w1 = [1, 2], b1 = 0, w2 = 1, b2 = 0.5, q = [[0, 1], [-1, 0.5]].
    /// Greedy (1, 1): h = 1 + 1 = 2. Subspace entries (no dedup):
    /// a=0,k=0: h = 2 - 1 = 1 -> 1.5;  a=0,k=1: 2 -> 2.5;  a=1,k=0: 2 + 2(-1.5) = -1 -> e^-1 - 1 + 0.5;
    /// a=1,k=1: 2.5. With beta = 0 the target is the plain mean of the target values.
    #[allow(clippy::type_complexity)]
    fn case() -> ([f64; 4], [f64; 2], [f64; 1], [f64; 1], [f64; 1]) {
        ([0.0, 1.0, -1.0, 0.5], [1.0, 2.0], [0.0], [1.0], [0.5])
    }

    #[test]
    fn hand_computed_mean_at_beta_zero() {
        let (q, w1, b1, w2, b2) = case();
        let mix = QMixWeights { w1: &w1, b1: &b1, w2: &w2, b2: &b2, embed: 1 };
        let dims = Dims::new(1, 2, 2).unwrap();
        let (mut out, mut g) = ([0.0], [0i64; 2]);
        qmix_subspace_target(&q, &q, mix, mix, None, dims, 0.0, false, &mut out, &mut g).unwrap();
        let expect = (1.5 + 2.5 + ((-1f64).exp() - 0.5) + 2.5) / 4.0;
        assert!((out[0] - expect).abs() < 1e-12, "{} vs {expect}", out[0]);
        assert_eq!(g, [1, 1]);
        // dedup drops agent 1's copy of the greedy joint action
        qmix_subspace_target(&q, &q, mix, mix, None, dims, 0.0, true, &mut out, &mut g).unwrap();
        let expect = (1.5 + 2.5 + ((-1f64).exp() - 0.5)) / 3.0;
        assert!((out[0] - expect).abs() < 1e-12);
    }

    #[test]
    fn huge_beta_is_the_max() {
        let (q, w1, b1, w2, b2) = case();
        let mix = QMixWeights { w1: &w1, b1: &b1, w2: &w2, b2: &b2, embed: 1 };
        let dims = Dims::new(1, 2, 2).unwrap();
        let (mut out, mut g) = ([0.0], [0i64; 2]);
        qmix_subspace_target(&q, &q, mix, mix, None, dims, 1e4, false, &mut out, &mut g).unwrap();
        assert!((out[0] - 2.5).abs() < 1e-12);
        let mut full = [0.0];
        full_space_target(&q, &q, mix, mix, dims, 1e4, 16, &mut full).unwrap();
        assert!((full[0] - 2.5).abs() < 1e-12);
    }

    #[test]
    fn full_space_mean_at_beta_zero() {
        // All 4 joint actions: (0,0): h = 0 - 2 = -2; (0,1): 0 + 1 = 1; (1,0): 1 - 2 = -1; (1,1): 2.
        let (q, w1, b1, w2, b2) = case();
        let mix = QMixWeights { w1: &w1, b1: &b1, w2: &w2, b2: &b2, embed: 1 };
        let mut out = [0.0];
        full_space_target(&q, &q, mix, mix, Dims::new(1, 2, 2).unwrap(), 0.0, 4, &mut out).unwrap();
        let qs = [(-2f64).exp_m1(), 1.0, (-1f64).exp_m1(), 2.0];
        let expect = qs.iter().map(|x| x + 0.5).sum::<f64>() / 4.0;
        assert!((out[0] - expect).abs() < 1e-12);
    }

    #[test]
    fn full_space_refuses_large_spaces() {
        let dims = Dims::new(1, 20, 10).unwrap();
        assert!(joint_action_count(dims, 65536).is_err());
        assert!(joint_action_count(Dims::new(1, 100, 100).unwrap(), usize::MAX).is_err());
    }

    /// Deterministic pseudo-random numbers in [-1, 1).
    fn noise(seed: u64, len: usize) -> Vec<f64> {
        let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..len)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x >> 11) as f64 / (1u64 << 52) as f64 - 1.0
            })
            .collect()
    }

    /// The target computed the plain way: every counted entry's Q_tot from its full utility
    /// vector (libm's expm1), then the softmax with libm's exp.
    #[allow(clippy::too_many_arguments)]
    fn naive(
        q: &[f64],
        tq: &[f64],
        w: &[Vec<f64>; 4],
        tw: &[Vec<f64>; 4],
        av: Option<&[u8]>,
        s: usize,
        n: usize,
        k: usize,
        e: usize,
        beta: f64,
        dedup: bool,
    ) -> Vec<f64> {
        let q_tot = |u: &[f64], w: &[Vec<f64>; 4], st: usize| {
            let mut y = w[3][st];
            for j in 0..e {
                let mut x = w[1][st * e + j];
                for (a, &ua) in u.iter().enumerate() {
                    x += ua * w[0][(st * n + a) * e + j];
                }
                y += elu(x) * w[2][st * e + j];
            }
            y
        };
        (0..s)
            .map(|st| {
                let qs = &q[st * n * k..(st + 1) * n * k];
                let tqs = &tq[st * n * k..(st + 1) * n * k];
                let avs = av.map(|a| &a[st * n * k..(st + 1) * n * k]);
                let g: Vec<usize> = (0..n)
                    .map(|a| {
                        let mut best = usize::MAX;
                        for kk in 0..k {
                            if avs.is_none_or(|v| v[a * k + kk] != 0) && (best == usize::MAX || qs[a * k + kk] > qs[a * k + best]) {
                                best = kk;
                            }
                        }
                        best
                    })
                    .collect();
                let (mut zs, mut vs) = (vec![], vec![]);
                for a in 0..n {
                    for kk in 0..k {
                        if !counts(avs, &g, a, kk, k, dedup) {
                            continue;
                        }
                        let mut u: Vec<f64> = (0..n).map(|b| qs[b * k + g[b]]).collect();
                        let mut ut: Vec<f64> = (0..n).map(|b| tqs[b * k + g[b]]).collect();
                        u[a] = qs[a * k + kk];
                        ut[a] = tqs[a * k + kk];
                        zs.push(beta * q_tot(&u, w, st));
                        vs.push(q_tot(&ut, tw, st));
                    }
                }
                let m = zs.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let ws: Vec<f64> = zs.iter().map(|z| (z - m).exp()).collect();
                ws.iter().zip(&vs).map(|(w, v)| w * v).sum::<f64>() / ws.iter().sum::<f64>()
            })
            .collect()
    }

    fn weights(seed: u64, s: usize, n: usize, e: usize) -> [Vec<f64>; 4] {
        let abs = |v: Vec<f64>| v.into_iter().map(f64::abs).collect::<Vec<_>>();
        [abs(noise(seed, s * n * e)), noise(seed + 1, s * e), abs(noise(seed + 2, s * e)), noise(seed + 3, s)]
    }

    #[test]
    fn both_layouts_match_the_plain_computation() {
        // K = 5 (one entry at a time), K = 16 and K = 20 (entries in lanes, one partial block);
        // E = 32 (the constant-size path), E = 20 and E = 7 (the general path, partial lanes)
        for &(n, k, e) in &[(3, 5, 32), (10, 16, 32), (4, 20, 20), (2, 13, 7), (3, 5, 20), (1, 1, 1)] {
            let s = 70; // more than one task
            let q: Vec<f64> = noise(1, s * n * k).iter().map(|x| 3.0 * x).collect();
            let tq: Vec<f64> = noise(2, s * n * k).iter().map(|x| 3.0 * x).collect();
            let (w, tw) = (weights(10, s, n, e), weights(20, s, n, e));
            let av: Vec<u8> = noise(3, s * n * k).iter().enumerate().map(|(i, x)| u8::from(i % k == 0 || *x > -0.4)).collect();
            let mix = QMixWeights { w1: &w[0], b1: &w[1], w2: &w[2], b2: &w[3], embed: e };
            let tmix = QMixWeights { w1: &tw[0], b1: &tw[1], w2: &tw[2], b2: &tw[3], embed: e };
            let dims = Dims::new(s, n, k).unwrap();
            for (avail, dedup, beta) in [(None, false, 0.05), (Some(&av[..]), true, 5.0), (Some(&av[..]), false, 1e3)] {
                let (mut out, mut g) = (vec![0.0; s], vec![0i64; s * n]);
                qmix_subspace_target(&q, &tq, mix, tmix, avail, dims, beta, dedup, &mut out, &mut g).unwrap();
                let want = naive(&q, &tq, &w, &tw, avail, s, n, k, e, beta, dedup);
                for (i, (a, b)) in out.iter().zip(&want).enumerate() {
                    assert!((a - b).abs() <= 1e-11 * (1.0 + b.abs()), "n={n} K={k} E={e} state {i}: {a} vs {b}");
                }
            }
        }
    }

    #[test]
    fn same_bits_on_any_thread_count_and_nan_stays_in_its_state() {
        let (s, n, k, e) = (300, 10, 16, 32);
        let mut q: Vec<f32> = noise(5, s * n * k).iter().map(|&x| x as f32).collect();
        q[7 * n * k + 3] = f32::NAN; // state 7 only
        let w: Vec<Vec<f32>> = weights(30, s, n, e).iter().map(|v| v.iter().map(|&x| x as f32).collect()).collect();
        let mix = QMixWeights { w1: &w[0], b1: &w[1], w2: &w[2], b2: &w[3], embed: e };
        let dims = Dims::new(s, n, k).unwrap();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let (mut out, mut g) = (vec![0f32; s], vec![0i64; s * n]);
            pool.install(|| qmix_subspace_target(&q, &q, mix, mix, None, dims, 0.5, false, &mut out, &mut g)).unwrap();
            out
        };
        let (one, two, three) = (run(1), run(2), run(3));
        assert_eq!(one.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), two.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
        assert_eq!(one.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), three.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
        for (i, v) in one.iter().enumerate() {
            assert_eq!(v.is_nan(), i == 7, "state {i}: {v}");
        }
    }

    #[test]
    fn short_buffers_are_errors_not_panics() {
        let (q, w1, b1, w2, b2) = case();
        let mix = QMixWeights { w1: &w1[..1], b1: &b1, w2: &w2, b2: &b2, embed: 1 };
        let (mut out, mut g) = ([0.0], [0i64; 2]);
        let err = qmix_subspace_target(&q, &q, mix, mix, None, Dims::new(1, 2, 2).unwrap(), 1.0, false, &mut out, &mut g);
        assert!(matches!(err, Err(KernelError::Shape(m)) if m.contains("mix.w1")));
    }
}
