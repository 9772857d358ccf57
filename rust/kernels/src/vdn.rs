//! The RES target for VDN (Q_tot = sum of utilities) over the greedy subspace.

use crate::error::{beta_as, Result};
use crate::real::{simd_dispatch, softmax_mean, Real};
use crate::subspace::{counts, greedy_of_state, validate_subspace_buffers, Dims};
use crate::tasks::{self, STATES_PER_TASK};

/// The inputs every task of the VDN target reads.
struct VdnArgs<'a, T> {
    agent_qs: &'a [T],
    target_agent_qs: &'a [T],
    avail: Option<&'a [u8]>,
    dims: Dims,
    beta: T,
    dedup: bool,
}

/// The states `first..first + out.len()` of one task, one after the other; scratch is
/// allocated once per task. Logits and values of all n·K entries first, then one two-pass
/// softmax whose exps vectorize.
#[inline(always)]
fn vdn_task_body<T: Real>(args: &VdnArgs<'_, T>, first: usize, out: &mut [T], greedy_out: &mut [i64]) {
    let (n, k, per) = (args.dims.agents, args.dims.actions, args.dims.per_state());
    let mut g = vec![0usize; n];
    let (mut z, mut v) = (vec![T::zero(); per], vec![T::zero(); per]);
    let mut keep = vec![false; per];
    for (i, o) in out.iter_mut().enumerate() {
        let s = first + i;
        let q = &args.agent_qs[s * per..(s + 1) * per];
        let qt = &args.target_agent_qs[s * per..(s + 1) * per];
        let av = args.avail.map(|av| &av[s * per..(s + 1) * per]);
        greedy_of_state(q, av, k, &mut g);
        let greedy_sum = (0..n).fold(T::zero(), |acc, a| acc + q[a * k + g[a]]);
        let target_greedy_sum = (0..n).fold(T::zero(), |acc, a| acc + qt[a * k + g[a]]);
        for a in 0..n {
            let (qg, qtg) = (q[a * k + g[a]], qt[a * k + g[a]]);
            for kk in 0..k {
                let j = a * k + kk;
                keep[j] = counts(av, &g, a, kk, k, args.dedup);
                z[j] = greedy_sum + (q[j] - qg);
                v[j] = target_greedy_sum + (qt[j] - qtg);
            }
            // greedy_sum + (q[j] - qg) is the joint action's sum only for a finite qg (a row of
            // -inf would give -inf - -inf = NaN): then sum the utilities themselves, as torch does
            if !qg.is_finite() {
                direct_sums(q, &g, a, k, &mut z[a * k..(a + 1) * k]);
            }
            if !qtg.is_finite() {
                direct_sums(qt, &g, a, k, &mut v[a * k..(a + 1) * k]);
            }
        }
        *o = softmax_mean(&z, args.beta, &v, &keep);
        for (dst, &src) in greedy_out[i * n..(i + 1) * n].iter_mut().zip(&g) {
            *dst = src as i64;
        }
    }
}

/// out[k] = sum_b q[b, g_b] with agent a's term replaced by q[a, k]: the VDN Q_tot of agent a's
/// K subspace entries, summed from the utilities (for a non-finite q[a, g_a]; rare).
#[cold]
fn direct_sums<T: Real>(q: &[T], g: &[usize], a: usize, k: usize, out: &mut [T]) {
    for (kk, o) in out.iter_mut().enumerate() {
        *o = g.iter().enumerate().fold(T::zero(), |acc, (b, &gb)| acc + if b == a { q[a * k + kk] } else { q[b * k + gb] });
    }
}

simd_dispatch!(fn vdn_task<T>(args: &VdnArgs<'_, T>, first: usize, out: &mut [T], greedy_out: &mut [i64]) => vdn_task_body);

/// Eq. 19 for VDN: logit of entry (a, k) = sum_b q[b, g_b] + q[a, k] - q[a, g_a], value the same
/// on `target_agent_qs` (at the greedy actions g of `agent_qs`).
///
/// Shapes: agent_qs, target_agent_qs (S, n, K); avail (S, n, K) or None; out (S); greedy_out (S, n).
#[allow(clippy::too_many_arguments)]
pub fn vdn_subspace_target<T: Real>(
    agent_qs: &[T],
    target_agent_qs: &[T],
    avail: Option<&[u8]>,
    dims: Dims,
    beta: f64,
    dedup: bool,
    out: &mut [T],
    greedy_out: &mut [i64],
) -> Result<()> {
    let beta = beta_as::<T>(beta)?;
    validate_subspace_buffers(agent_qs, target_agent_qs, avail, dims, out, greedy_out)?;
    let args = VdnArgs { agent_qs, target_agent_qs, avail, dims, beta, dedup };
    let n = dims.agents;
    tasks::for_each_task_pair(out, STATES_PER_TASK, greedy_out, STATES_PER_TASK * n, |task, out, greedy_out| {
        vdn_task(&args, task * STATES_PER_TASK, out, greedy_out)
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed() {
        // q = [[0, 2], [1, 1]] -> greedy (1, 0) (tie at agent 1 -> 0), sum 3.
        // entries: (0,0): 1, (0,1): 3, (1,0): 3, (1,1): 3. beta = 0 -> mean 2.5.
        let q = [0.0, 2.0, 1.0, 1.0f64];
        let (mut out, mut g) = ([0.0], [0i64; 2]);
        vdn_subspace_target(&q, &q, None, Dims::new(1, 2, 2).unwrap(), 0.0, false, &mut out, &mut g).unwrap();
        assert_eq!(g, [1, 0]);
        assert!((out[0] - 2.5).abs() < 1e-12);
        // dedup: (1,0) is the greedy copy of agent 1 -> mean of 1, 3, 3
        vdn_subspace_target(&q, &q, None, Dims::new(1, 2, 2).unwrap(), 0.0, true, &mut out, &mut g).unwrap();
        assert!((out[0] - 7.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn target_row_of_minus_inf_sums_to_minus_inf() {
        // target agent 1 all -inf: every joint action's target sum is -inf (not -inf - -inf = NaN)
        let q = [0.0, 2.0, 1.0, 0.5f64];
        let tq = [1.0, 1.0, f64::NEG_INFINITY, f64::NEG_INFINITY];
        let (mut out, mut g) = ([0.0], [0i64; 2]);
        vdn_subspace_target(&q, &tq, None, Dims::new(1, 2, 2).unwrap(), 1.0, false, &mut out, &mut g).unwrap();
        assert_eq!(out[0], f64::NEG_INFINITY);
        // -inf only at the greedy action of target agent 1 (g = (1, 0)): the entry (1, 1) is finite,
        // 1 + 3 = 4, and holds all the weight at a huge beta... of the current logits, which
        // prefer (0, 1), (1, 0) (2 + 1 = 3) over (1, 1) (2.5) and (0, 0) (1): values -inf there
        let tq = [1.0, 1.0, f64::NEG_INFINITY, 3.0];
        vdn_subspace_target(&q, &tq, None, Dims::new(1, 2, 2).unwrap(), 0.0, true, &mut out, &mut g).unwrap();
        assert_eq!(out[0], f64::NEG_INFINITY, "the greedy entry's target is -inf");
        let mask_free = [1u8, 1, 0, 1]; // drop (1, 0): the greedy copy of agent 1 counts via agent 0 only
        vdn_subspace_target(&q, &tq, Some(&mask_free), Dims::new(1, 2, 2).unwrap(), 0.0, false, &mut out, &mut g).unwrap();
        assert_eq!(g, [1, 1]);
        // g = (1, 1) now: entries (0, 0): 1 + 3 = 4, (0, 1) greedy: 1 + 3 = 4, (1, 1) greedy: 4 -> mean 4
        assert!((out[0] - 4.0).abs() < 1e-12, "{}", out[0]);
    }
}
