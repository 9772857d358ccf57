//! Fused RES targets for QMIX: Eq. 19 over the greedy subspace (Algorithm 1), and the softmax over
//! the whole joint action space (for small problems and Theorem 1).
//!
//! Q_tot(q) = elu(q·w1 + b1)·w2 + b2 per state, with w1 (n, E), b1 (E), w2 (E), b2 scalar.
//! The subspace kernel never builds the (n, K, n) joint actions: the hidden layer of joint action
//! (k for agent a, greedy for the others) is h_greedy + (q[a, k] - q[a, g_a])·w1[a, :].

use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

use crate::error::{check_beta, check_len, KernelError, Result};
use crate::real::{elu, OnlineSoftmax, Real};
use crate::subspace::{counts, greedy_of_state, validate_avail, Dims, STATES_PER_TASK};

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

/// Hidden pre-activation of the greedy joint action: h = b1 + sum_a q[a, g_a]·w1[a, :].
#[inline(always)]
fn greedy_hidden<T: Real>(q: &[T], g: &[usize], k: usize, mix: &StateMix<'_, T>, h: &mut [T]) {
    let e = h.len();
    h.copy_from_slice(mix.b1);
    for (a, &ga) in g.iter().enumerate() {
        let qa = q[a * k + ga];
        for (hj, &w) in h.iter_mut().zip(&mix.w1[a * e..(a + 1) * e]) {
            *hj = *hj + qa * w;
        }
    }
}

/// Q_tot of the joint action whose hidden layer is h + delta·w1a: elu(h + delta·w1a)·w2 + b2.
#[inline(always)]
fn mixed_value<T: Real>(h: &[T], delta: T, w1a: &[T], w2: &[T], b2: T) -> T {
    let mut acc = T::zero();
    for ((&hj, &w), &v) in h.iter().zip(w1a).zip(w2) {
        acc = acc + elu(hj + delta * w) * v;
    }
    acc + b2
}

/// The fused RES target of QMIX (Eq. 19 over the greedy subspace, double estimators).
///
/// For each state s: g = greedy actions of `agent_qs` over available actions; for each counted
/// entry (a, k) of the subspace (see `subspace::counts`), logit = Q_tot(mix; agent_qs at the joint
/// action) and value = Q_tot(target_mix; target_agent_qs at the same joint action);
/// `out[s] = sum softmax(beta·logit)·value`, `greedy_out[s, :] = g`.
///
/// Shapes: agent_qs, target_agent_qs (S, n, K); avail (S, n, K) 0/1 bytes or None; out (S);
/// greedy_out (S, n). Results do not depend on the thread count.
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
    let per = dims.per_state();
    check_len("agent_qs", agent_qs.len(), dims.states * per)?;
    check_len("target_agent_qs", target_agent_qs.len(), dims.states * per)?;
    mix.validate("mix", dims)?;
    target_mix.validate("target_mix", dims)?;
    validate_avail(avail, dims)?;
    check_len("out", out.len(), dims.states)?;
    check_len("greedy_out", greedy_out.len(), dims.states * dims.agents)?;
    if target_mix.embed != mix.embed {
        // Allowed in principle, but the scratch layout below assumes one E; say so clearly.
        return Err(KernelError::Shape(format!(
            "target_mix.w1: embedding size {} differs from mix.w1's {}",
            target_mix.embed, mix.embed
        )));
    }
    let (n, k, e) = (dims.agents, dims.actions, mix.embed);
    let beta = T::of(beta);
    out.par_chunks_mut(STATES_PER_TASK)
        .zip(greedy_out.par_chunks_mut(STATES_PER_TASK * n))
        .enumerate()
        .for_each(|(chunk, (out, greedy_out))| {
            let mut g = vec![0usize; n];
            let mut h = vec![T::zero(); e];
            let mut ht = vec![T::zero(); e];
            for (i, o) in out.iter_mut().enumerate() {
                let s = chunk * STATES_PER_TASK + i;
                let q = &agent_qs[s * per..(s + 1) * per];
                let qt = &target_agent_qs[s * per..(s + 1) * per];
                let av = avail.map(|av| &av[s * per..(s + 1) * per]);
                greedy_of_state(q, av, k, &mut g);
                let (m, mt) = (mix.state(s, n), target_mix.state(s, n));
                greedy_hidden(q, &g, k, &m, &mut h);
                greedy_hidden(qt, &g, k, &mt, &mut ht);
                let mut acc = OnlineSoftmax::new();
                for a in 0..n {
                    let (w1a, tw1a) = (&m.w1[a * e..(a + 1) * e], &mt.w1[a * e..(a + 1) * e]);
                    let (qg, qtg) = (q[a * k + g[a]], qt[a * k + g[a]]);
                    for kk in 0..k {
                        if !counts(av, &g, a, kk, k, dedup) {
                            continue;
                        }
                        let logit = mixed_value(&h, q[a * k + kk] - qg, w1a, m.w2, m.b2);
                        let value = mixed_value(&ht, qt[a * k + kk] - qtg, tw1a, mt.w2, mt.b2);
                        acc.push(beta * logit, value);
                    }
                }
                *o = acc.value();
                for (dst, &src) in greedy_out[i * n..(i + 1) * n].iter_mut().zip(&g) {
                    *dst = src as i64;
                }
            }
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
            acc = acc + elu(x + b) * w;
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
    out.par_iter_mut().enumerate().for_each(|(s, o)| {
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

    #[test]
    fn short_buffers_are_errors_not_panics() {
        let (q, w1, b1, w2, b2) = case();
        let mix = QMixWeights { w1: &w1[..1], b1: &b1, w2: &w2, b2: &b2, embed: 1 };
        let (mut out, mut g) = ([0.0], [0i64; 2]);
        let err = qmix_subspace_target(&q, &q, mix, mix, None, Dims::new(1, 2, 2).unwrap(), 1.0, false, &mut out, &mut g);
        assert!(matches!(err, Err(KernelError::Shape(m)) if m.contains("mix.w1")));
    }
}
