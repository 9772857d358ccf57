//! The greedy joint-action subspace of Algorithm 1 (appendix B.2): greedy actions,
//! the n·K joint actions (k for agent a, greedy for every other agent), and which of them count.
//!
//! Layout: `agent_qs` is a row-major (S, n, K) buffer, `avail` a (S, n, K) buffer of 0/1 bytes.

use crate::error::{check_len, KernelError, Result};
use crate::real::Real;

use crate::tasks::{for_each_item, STATES_PER_TASK};

/// Sizes of a batch of per-state agent utilities: S states, n agents, K actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    pub states: usize,
    pub agents: usize,
    pub actions: usize,
}

impl Dims {
    pub fn new(states: usize, agents: usize, actions: usize) -> Result<Self> {
        if agents == 0 || actions == 0 {
            return Err(KernelError::Shape(format!("agent_qs: need at least one agent and one action, got n={agents}, K={actions}")));
        }
        // every buffer index is below S·n·K·n (subspace_utilities' output): it must not wrap
        // (n·K·n first: with S = 0 the buffers are empty, but the kernels still form n·K)
        let per_state = agents.checked_mul(actions).and_then(|x| x.checked_mul(agents));
        if per_state.and_then(|x| x.checked_mul(states)).is_none() {
            return Err(KernelError::Value(format!("S·n·K·n = {states}·{agents}·{actions}·{agents} overflows the address space")));
        }
        Ok(Self { states, agents, actions })
    }

    /// These sizes through [`Dims::new`]'s checks: the fields are public, so a caller can build
    /// `Dims` without them, and every kernel taking `Dims` checks again before it indexes.
    pub fn checked(self) -> Result<Self> {
        Self::new(self.states, self.agents, self.actions)
    }

    /// Elements of one state's (n, K) block.
    #[inline(always)]
    pub fn per_state(&self) -> usize {
        self.agents * self.actions
    }
}

/// Checks `avail` (if given) has the shape of `dims` and leaves every agent an action.
///
/// A sequential pass so that the reported (state, agent) is always the first bad one.
pub fn validate_avail(avail: Option<&[u8]>, dims: Dims) -> Result<()> {
    let dims = dims.checked()?;
    let Some(avail) = avail else { return Ok(()) };
    check_len("avail_actions", avail.len(), dims.states * dims.per_state())?;
    for (row, actions) in avail.chunks_exact(dims.actions).enumerate() {
        if actions.iter().all(|&x| x == 0) {
            return Err(KernelError::NoAvailableAction { state: row / dims.agents, agent: row % dims.agents });
        }
    }
    Ok(())
}

/// Checks the buffers every subspace target shares: agent_qs and target_agent_qs (S, n, K),
/// avail (S, n, K) with an action per agent, out (S) and greedy_out (S, n).
pub(crate) fn validate_subspace_buffers<T>(
    agent_qs: &[T],
    target_agent_qs: &[T],
    avail: Option<&[u8]>,
    dims: Dims,
    out: &[T],
    greedy_out: &[i64],
) -> Result<()> {
    let dims = dims.checked()?;
    let per = dims.per_state();
    check_len("agent_qs", agent_qs.len(), dims.states * per)?;
    check_len("target_agent_qs", target_agent_qs.len(), dims.states * per)?;
    validate_avail(avail, dims)?;
    check_len("out", out.len(), dims.states)?;
    check_len("greedy_out", greedy_out.len(), dims.states * dims.agents)
}

/// Index of the largest available entry of `q` (length K); ties go to the lowest index and a
/// NaN wins over any number (as `torch.argmax`), so NaN utilities poison the state's target.
#[inline(always)]
pub(crate) fn argmax_available<T: Real>(q: &[T], avail: Option<&[u8]>) -> usize {
    let mut best = usize::MAX;
    let mut best_q = T::zero();
    for (k, &v) in q.iter().enumerate() {
        if let Some(av) = avail {
            if av[k] == 0 {
                continue;
            }
        }
        if best == usize::MAX || (!best_q.is_nan() && (v > best_q || v.is_nan())) {
            best = k;
            best_q = v;
        }
    }
    best
}

/// Greedy action of every agent of every state into `out` (S·n), one state's (n, K) block at a time.
pub(crate) fn greedy_of_state<T: Real>(q: &[T], avail: Option<&[u8]>, k: usize, out: &mut [usize]) {
    for (a, g) in out.iter_mut().enumerate() {
        let row = a * k..(a + 1) * k;
        *g = argmax_available(&q[row.clone()], avail.map(|av| &av[row]));
    }
}

/// Per-agent argmax over available actions: `out[s, a] = argmax_k {q[s, a, k] : avail[s, a, k]}`.
///
/// Shapes: q (S, n, K), avail (S, n, K) or None, out (S, n). Ties go to the lowest index.
pub fn greedy_actions<T: Real>(q: &[T], avail: Option<&[u8]>, dims: Dims, out: &mut [i64]) -> Result<()> {
    let dims = dims.checked()?;
    check_len("agent_qs", q.len(), dims.states * dims.per_state())?;
    check_len("out", out.len(), dims.states * dims.agents)?;
    validate_avail(avail, dims)?;
    let k = dims.actions;
    for_each_item(out, dims.agents, STATES_PER_TASK, |s, o| {
        let block = s * dims.per_state()..(s + 1) * dims.per_state();
        let av = avail.map(|av| &av[block.clone()]);
        for (a, g) in o.iter_mut().enumerate() {
            let row = a * k..(a + 1) * k;
            *g = argmax_available(&q[block.clone()][row.clone()], av.map(|av| &av[row])) as i64;
        }
    });
    Ok(())
}

/// Validates greedy indices (S, n) against K and returns them as usize.
fn checked_greedy(greedy: &[i64], dims: Dims) -> Result<()> {
    check_len("greedy", greedy.len(), dims.states * dims.agents)?;
    if let Some((i, &g)) = greedy.iter().enumerate().find(|(_, &g)| g < 0 || g as usize >= dims.actions) {
        return Err(KernelError::Value(format!(
            "greedy: entry {i} (state {}, agent {}) is {g}, outside [0, {})",
            i / dims.agents,
            i % dims.agents,
            dims.actions
        )));
    }
    Ok(())
}

/// Whether entry (a, k) of a state's subspace counts, given the greedy actions `g` of that state.
///
/// Unavailable actions never count. With `dedup` the greedy joint action, which appears once per
/// agent (at k = g[a]), is kept only at agent 0 (the set union of Algorithm 1); without it every
/// copy counts (the authors' released code).
#[inline(always)]
pub(crate) fn counts(avail: Option<&[u8]>, g: &[usize], a: usize, k: usize, n_actions: usize, dedup: bool) -> bool {
    if let Some(av) = avail {
        if av[a * n_actions + k] == 0 {
            return false;
        }
    }
    !(dedup && a > 0 && k == g[a])
}

/// Subspace mask: `out[s, a, k]` = entry (a, k) of state s's subspace counts (see [`counts`]).
///
/// Shapes: greedy (S, n) int64 in [0, K), avail (S, n, K) or None, out (S, n, K).
pub fn subspace_mask(greedy: &[i64], avail: Option<&[u8]>, dims: Dims, dedup: bool, out: &mut [bool]) -> Result<()> {
    let dims = dims.checked()?;
    checked_greedy(greedy, dims)?;
    check_len("out", out.len(), dims.states * dims.per_state())?;
    if let Some(av) = avail {
        check_len("avail_actions", av.len(), dims.states * dims.per_state())?;
    }
    let (n, k) = (dims.agents, dims.actions);
    for_each_item(out, dims.per_state(), STATES_PER_TASK, |s, o| {
        let g: Vec<usize> = greedy[s * n..(s + 1) * n].iter().map(|&x| x as usize).collect();
        let av = avail.map(|av| &av[s * n * k..(s + 1) * n * k]);
        for a in 0..n {
            for kk in 0..k {
                o[a * k + kk] = counts(av, &g, a, kk, k, dedup);
            }
        }
    });
    Ok(())
}

/// Utilities of every joint action of the subspace: `out[s, a, k, :]` is q[s, b, greedy[s, b]]
/// for b != a and q[s, a, k] for b = a.
///
/// Shapes: q (S, n, K), greedy (S, n), out (S, n, K, n).
pub fn subspace_utilities<T: Real>(q: &[T], greedy: &[i64], dims: Dims, out: &mut [T]) -> Result<()> {
    let dims = dims.checked()?;
    check_len("agent_qs", q.len(), dims.states * dims.per_state())?;
    checked_greedy(greedy, dims)?;
    let (n, k) = (dims.agents, dims.actions);
    check_len("out", out.len(), dims.states * n * k * n)?;
    for_each_item(out, n * k * n, STATES_PER_TASK, |s, o| {
        let qs = &q[s * n * k..(s + 1) * n * k];
        let g = &greedy[s * n..(s + 1) * n];
        for a in 0..n {
            for kk in 0..k {
                let joint = &mut o[(a * k + kk) * n..(a * k + kk + 1) * n];
                for (b, u) in joint.iter_mut().enumerate() {
                    *u = if b == a { qs[a * k + kk] } else { qs[b * k + g[b] as usize] };
                }
            }
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn greedy_breaks_ties_low_and_skips_unavailable() {
        // state 0: agent 0 ties at k=1,2 -> 1; agent 1 best k=0 unavailable -> k=2
        let q = [0.0, 3.0, 3.0, 9.0, 1.0, 2.0f64];
        let avail = [1u8, 1, 1, 0, 1, 1];
        let mut out = [0i64; 2];
        greedy_actions(&q, Some(&avail), Dims::new(1, 2, 3).unwrap(), &mut out).unwrap();
        assert_eq!(out, [1, 2]);
    }

    #[test]
    fn agent_without_actions_is_an_error() {
        let q = [0.0f32; 8];
        let avail = [1u8, 1, 1, 1, 1, 1, 0, 0];
        let err = greedy_actions(&q, Some(&avail), Dims::new(2, 2, 2).unwrap(), &mut [0; 4]).unwrap_err();
        assert_eq!(err, KernelError::NoAvailableAction { state: 1, agent: 1 });
    }

    #[test]
    fn mask_dedup_keeps_greedy_once() {
        let greedy = [1i64, 0];
        let mut out = [false; 4];
        subspace_mask(&greedy, None, Dims::new(1, 2, 2).unwrap(), true, &mut out).unwrap();
        assert_eq!(out, [true, true, false, true]);
        subspace_mask(&greedy, None, Dims::new(1, 2, 2).unwrap(), false, &mut out).unwrap();
        assert_eq!(out, [true; 4]);
    }

    #[test]
    fn utilities_replace_one_agent() {
        // q[a=0] = [1, 2], q[a=1] = [3, 4]; greedy (1, 0)
        let q = [1.0, 2.0, 3.0, 4.0f64];
        let mut out = [0.0; 8];
        subspace_utilities(&q, &[1, 0], Dims::new(1, 2, 2).unwrap(), &mut out).unwrap();
        assert_eq!(out, [1.0, 3.0, 2.0, 3.0, 2.0, 3.0, 2.0, 4.0]);
    }

    #[test]
    fn out_of_range_greedy_is_an_error() {
        let err = subspace_mask(&[2], None, Dims::new(1, 1, 2).unwrap(), false, &mut [false; 2]).unwrap_err();
        assert!(matches!(err, KernelError::Value(_)));
    }
}
