//! Returns over batch-major episode tensors: time is axis 1 of (B, T) or (B, T, A), batch axis 0.

use crate::error::{check_len, check_range, elements, KernelError, Result};
use crate::real::Real;
use crate::tasks::{episodes_per_task, for_each_item};

/// Discounted Monte-Carlo return of the RES regularizer: R_t = sum_{j>=0} gamma^j r_{t+j}, summed
/// over the steps following t up to (excluding) the first step whose mask is 0; R_t = 0 where
/// mask[t] == 0.
///
/// Shapes: rewards, mask, out (B, T) row-major.
pub fn discounted_returns<T: Real>(rewards: &[T], mask: &[T], batch: usize, time: usize, gamma: f64, out: &mut [T]) -> Result<()> {
    check_range("gamma", gamma, 0.0, 1.0)?;
    let size = elements("rewards", &[batch, time])?;
    check_len("rewards", rewards.len(), size)?;
    check_len("mask", mask.len(), size)?;
    check_len("out", out.len(), size)?;
    if time == 0 {
        return Ok(());
    }
    let gamma = T::of(gamma);
    for_each_item(out, time, episodes_per_task(time), |b, o| {
        let (r, m) = (&rewards[b * time..(b + 1) * time], &mask[b * time..(b + 1) * time]);
        let mut ret = T::zero();
        for t in (0..time).rev() {
            ret = if m[t] != T::zero() { r[t] + gamma * ret } else { T::zero() };
            o[t] = ret;
        }
    });
    Ok(())
}

/// PyMARL's `build_td_lambda_targets`, step for step (its last-step handling included):
///
/// ret[T-1] = target_qs[T-1]·(1 - sum_t terminated[t]);
/// ret[t] = lambda·gamma·ret[t+1] + mask[t]·(r[t] + (1 - lambda)·gamma·target_qs[t+1]·(1 - terminated[t]));
/// out = ret[0..T-1].
///
/// Shapes: rewards, terminated, mask (B, T-1) (one value per step, broadcast over A);
/// target_qs (B, T, A); out (B, T-1, A).
#[allow(clippy::too_many_arguments)]
pub fn td_lambda_targets<T: Real>(
    rewards: &[T],
    terminated: &[T],
    mask: &[T],
    target_qs: &[T],
    batch: usize,
    time: usize,
    width: usize,
    gamma: f64,
    td_lambda: f64,
    out: &mut [T],
) -> Result<()> {
    check_range("gamma", gamma, 0.0, 1.0)?;
    check_range("td_lambda", td_lambda, 0.0, 1.0)?;
    if time == 0 {
        return Err(KernelError::Shape("target_qs: needs at least one time step (T >= 1)".into()));
    }
    let steps = time - 1;
    let per_step = elements("rewards", &[batch, steps])?;
    check_len("rewards", rewards.len(), per_step)?;
    check_len("terminated", terminated.len(), per_step)?;
    check_len("mask", mask.len(), per_step)?;
    check_len("target_qs", target_qs.len(), elements("target_qs", &[batch, time, width])?)?;
    check_len("out", out.len(), elements("out", &[batch, steps, width])?)?;
    // with B = 0 every buffer is empty whatever T and A are: their product may still overflow
    let per_episode = elements("out", &[steps, width])?;
    if steps == 0 || width == 0 {
        return Ok(());
    }
    // PyMARL multiplies the Python floats first: td_lambda * gamma and (1 - td_lambda) * gamma.
    let (lam_gamma, bootstrap) = (T::of(td_lambda * gamma), T::of((1.0 - td_lambda) * gamma));
    for_each_item(out, per_episode, episodes_per_task(per_episode), |b, o| {
        let r = &rewards[b * steps..(b + 1) * steps];
        let d = &terminated[b * steps..(b + 1) * steps];
        let m = &mask[b * steps..(b + 1) * steps];
        let q = &target_qs[b * time * width..(b + 1) * time * width];
        let alive = T::one() - d.iter().fold(T::zero(), |acc, &x| acc + x);
        let mut next: Vec<T> = q[steps * width..].iter().map(|&x| x * alive).collect();
        for t in (0..steps).rev() {
            for (j, nx) in next.iter_mut().enumerate() {
                let v = lam_gamma * *nx + m[t] * (r[t] + bootstrap * q[(t + 1) * width + j] * (T::one() - d[t]));
                o[t * width + j] = v;
                *nx = v;
            }
        }
    });
    Ok(())
}

/// Truncation-aware lambda-return:
/// G_t = r_t + gamma·(1 - d_t)·((1 - lambda)·V_{t+1} + lambda·G_{t+1}),
/// where V_{t+1} = next_values[t] and G_{t+1} is replaced by V_{t+1} at the last valid step of an
/// episode (mask[t+1] == 0 or t = T-1), so a time-limit cut bootstraps instead of being terminal.
/// G_t = 0 where mask[t] == 0.
///
/// Shapes: rewards, next_values, terminated, mask, out (B, T).
#[allow(clippy::too_many_arguments)]
pub fn lambda_returns<T: Real>(
    rewards: &[T],
    next_values: &[T],
    terminated: &[T],
    mask: &[T],
    batch: usize,
    time: usize,
    gamma: f64,
    td_lambda: f64,
    out: &mut [T],
) -> Result<()> {
    check_range("gamma", gamma, 0.0, 1.0)?;
    check_range("td_lambda", td_lambda, 0.0, 1.0)?;
    let size = elements("rewards", &[batch, time])?;
    for (name, buf) in [("rewards", rewards), ("next_values", next_values), ("terminated", terminated), ("mask", mask)] {
        check_len(name, buf.len(), size)?;
    }
    check_len("out", out.len(), size)?;
    if time == 0 {
        return Ok(());
    }
    let (gamma, lam) = (T::of(gamma), T::of(td_lambda));
    for_each_item(out, time, episodes_per_task(time), |b, o| {
        let row = b * time..(b + 1) * time;
        let (r, v, d, m) = (&rewards[row.clone()], &next_values[row.clone()], &terminated[row.clone()], &mask[row]);
        let mut next_return = T::zero();
        let mut next_valid = false;
        for t in (0..time).rev() {
            if m[t] == T::zero() {
                o[t] = T::zero();
                next_valid = false;
                continue;
            }
            let tail = if next_valid { next_return } else { v[t] };
            let g = r[t] + gamma * (T::one() - d[t]) * ((T::one() - lam) * v[t] + lam * tail);
            o[t] = g;
            next_return = g;
            next_valid = true;
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn discounted_stops_at_mask() {
        // gamma = 0.5, r = [1, 2, 4, 8], mask = [1, 1, 0, 1]: R = [1 + 0.5·2, 2, 0, 8]
        let mut out = [0.0f64; 4];
        discounted_returns(&[1.0, 2.0, 4.0, 8.0], &[1.0, 1.0, 0.0, 1.0], 1, 4, 0.5, &mut out).unwrap();
        assert_eq!(out, [2.0, 2.0, 0.0, 8.0]);
    }

    #[test]
    fn td_lambda_matches_hand_computation() {
        // B=1, T=3 (2 steps), A=1, gamma = 0.5, lambda = 0.5, no termination, full mask.
        // q = [10, 20, 40]; ret2 = 40; ret1 = 0.25·40 + (r1 + 0.25·40) = 20 + r1;
        // ret0 = 0.25·ret1 + (r0 + 0.25·20).
        let (r, d, m, q) = ([1.0, 2.0f64], [0.0, 0.0], [1.0, 1.0], [10.0, 20.0, 40.0]);
        let mut out = [0.0; 2];
        td_lambda_targets(&r, &d, &m, &q, 1, 3, 1, 0.5, 0.5, &mut out).unwrap();
        let ret1 = 0.25 * 40.0 + (2.0 + 0.25 * 40.0);
        let ret0 = 0.25 * ret1 + (1.0 + 0.25 * 20.0);
        assert_eq!(out, [ret0, ret1]);
    }

    #[test]
    fn lambda_returns_bootstrap_at_cut() {
        // gamma = 1, lambda = 1: G = r + V at the cut (t = 1, mask[2] = 0), then Monte Carlo.
        let (r, v, d, m) = ([1.0, 2.0, 5.0f64], [7.0, 3.0, 9.0], [0.0, 0.0, 0.0], [1.0, 1.0, 0.0]);
        let mut out = [0.0; 3];
        lambda_returns(&r, &v, &d, &m, 1, 3, 1.0, 1.0, &mut out).unwrap();
        assert_eq!(out, [1.0 + 2.0 + 3.0, 2.0 + 3.0, 0.0]);
        // terminated at t = 1: no bootstrap there
        lambda_returns(&r, &v, &[0.0, 1.0, 0.0], &m, 1, 3, 1.0, 1.0, &mut out).unwrap();
        assert_eq!(out, [3.0, 2.0, 0.0]);
    }

    #[test]
    fn gamma_out_of_range() {
        assert!(discounted_returns(&[0.0f32], &[1.0], 1, 1, 1.5, &mut [0.0]).is_err());
        assert!(lambda_returns(&[0.0f32], &[0.0], &[0.0], &[1.0], 1, 1, 0.9, -0.1, &mut [0.0]).is_err());
    }
}
