//! The recurrence of a one-layer GRU over whole sequences, forward and backward (BPTT), for the
//! DRQN agent of PyMARL-family learners (Cho et al. 2014, with PyTorch's `nn.GRU` equations).
//!
//! The input projection `gi = x·W_ih^T + b_ih` is one large product over every step, so the
//! caller does it (and its gradient) with one matmul; what must run step by step is the
//! recurrence, which is here:
//!
//! ```text
//! gh_t = h_(t-1)·W_hh^T + b_hh                         (N, 3H), gate order r | z | n
//! r_t  = sigmoid(gi_t[r] + gh_t[r])
//! z_t  = sigmoid(gi_t[z] + gh_t[z])
//! n_t  = tanh(gi_t[n] + r_t ⊙ gh_t[n])
//! h_t  = n_t + z_t ⊙ (h_(t-1) - n_t)                    (= (1 - z_t) ⊙ n_t + z_t ⊙ h_(t-1))
//! ```
//!
//! Layout (batch-major rows, every buffer row-major): `gi` (N, T, 3H), `h0` (N, H), `w_hh`
//! (3H, H) and `b_hh` (3H) as PyTorch stores them, outputs `out` (N, T, H) = h_1..h_T. Rows are
//! independent sequences, so the work is split over blocks of [`ROWS_PER_TASK`] rows, each block
//! one sequential loop over time with one faer product per step: the split is fixed, so the
//! results do not depend on the thread count.

use faer::{Accum, MatMut, MatRef, Par};

use crate::error::{try_filled, KernelError, Result};
use crate::real::{simd_dispatch, Real};
use crate::tasks::for_each_item_set;

/// Rows (sequences) per task. A product of 32 rows runs at most of the speed of a larger one
/// (faer's kernels tile by rows of 8 to 48), and 96 rows (32 teams of 3) still make 3 tasks.
pub const ROWS_PER_TASK: usize = 32;

/// Sizes of a batch of sequences: N rows (sequences), T steps, H hidden units.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct GruDims {
    pub rows: usize,
    pub steps: usize,
    pub hidden: usize,
}

/// Elements each saved step holds per row: r, z, n and gh[n] (4H).
pub const SAVED_PER_STEP: usize = 4;

impl GruDims {
    pub fn new(rows: usize, steps: usize, hidden: usize) -> Result<Self> {
        if hidden == 0 {
            return Err(KernelError::Shape("h0: the hidden size must be at least 1".into()));
        }
        // the largest buffers, saved (N, T, 4H) and weight_hh (3H, H), must be indexable: every
        // product of sizes the kernels and bindings form is then free of overflow
        let saved = rows.checked_mul(steps).and_then(|x| x.checked_mul(hidden.checked_mul(SAVED_PER_STEP)?));
        let weights = hidden.checked_mul(3).and_then(|x| x.checked_mul(hidden));
        if saved.is_none_or(|x| x > isize::MAX as usize) || weights.is_none_or(|x| x > isize::MAX as usize) {
            return Err(KernelError::Value(format!("N·T·4H = {rows}·{steps}·4·{hidden} overflows the address space")));
        }
        Ok(Self { rows, steps, hidden })
    }

    /// These sizes through [`GruDims::new`]'s checks (the fields are public: a caller can skip
    /// them, and the kernels check again before they index).
    pub fn checked(self) -> Result<Self> {
        Self::new(self.rows, self.steps, self.hidden)
    }
}

/// Checks that `name` holds exactly the elements of `shape` (the message shows the shape); a
/// shape whose product overflows holds more elements than any buffer.
pub(crate) fn check_shape(name: &str, len: usize, shape: &[usize]) -> Result<()> {
    let Some(expected) = shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d)) else {
        return Err(KernelError::Value(format!("{name}: the shape {shape:?} overflows the address space")));
    };
    if len != expected {
        return Err(KernelError::Shape(format!("{name}: expected {expected} elements (shape {shape:?}), got {len}")));
    }
    Ok(())
}

fn check_weights<T>(w_hh: &[T], b_hh: &[T], d: GruDims) -> Result<()> {
    check_shape("weight_hh", w_hh.len(), &[3 * d.hidden, d.hidden])?;
    check_shape("bias_hh", b_hh.len(), &[3 * d.hidden])
}

/// sigmoid(x) = 1 / (1 + exp(-x)), through exp(-|x|) <= 1 (never overflows), branch-free.
#[inline(always)]
fn sigmoid<T: Real>(x: T) -> T {
    let e = T::exp_nonpositive(-x.abs());
    let s = T::one() / (T::one() + e);
    if x >= T::zero() {
        s
    } else {
        e * s
    }
}

/// tanh(x) = sign(x)·(1 - e) / (1 + e), e = exp(-2|x|) <= 1, branch-free. Its absolute error is
/// a few ulp of 1 (the relative error grows as |x| -> 0, where tanh(x) ~ x is small).
#[inline(always)]
fn tanh<T: Real>(x: T) -> T {
    let two = T::one() + T::one();
    let e = T::exp_nonpositive(-two * x.abs());
    let t = (T::one() - e) / (T::one() + e);
    if x >= T::zero() {
        t
    } else {
        -t
    }
}

/// dst = lhs (m, k) · rhs (k, c) (`accum` = Replace) or dst += it (Add); all row-major slices.
pub(crate) fn product<T: Real>(dst: &mut [T], accum: Accum, lhs: &[T], rhs: MatRef<'_, T>, m: usize) {
    let (k, c) = (rhs.nrows(), rhs.ncols());
    let lhs = MatRef::from_row_major_slice(&lhs[..m * k], m, k);
    let mut dst = MatMut::from_row_major_slice_mut(&mut dst[..m * c], m, c);
    faer::linalg::matmul::matmul(&mut dst, accum, lhs, rhs, T::one(), Par::Seq);
}

/// The gates of one step for one row: `gi` (3H) the row's input projection at t, `gh` (3H) its
/// h_(t-1)·W_hh^T (without b_hh), `h` (H) h_(t-1) on entry, h_t on return; `saved` (4H) gets
/// r, z, n and gh[n] + b_hh[n] when given.
#[inline(always)]
pub(crate) fn gates_row<T: Real>(gi: &[T], gh: &[T], b_hh: &[T], h: &mut [T], saved: Option<&mut [T]>) {
    let hid = h.len();
    // exact-length slices: the loops below then run without bounds checks, and vectorize
    let (gi_r, gi_z, gi_n) = (&gi[..hid], &gi[hid..2 * hid], &gi[2 * hid..3 * hid]);
    let (gh_r, gh_z, gh_n) = (&gh[..hid], &gh[hid..2 * hid], &gh[2 * hid..3 * hid]);
    let (b_r, b_z, b_n) = (&b_hh[..hid], &b_hh[hid..2 * hid], &b_hh[2 * hid..3 * hid]);
    match saved {
        Some(saved) => {
            let (s_r, rest) = saved[..4 * hid].split_at_mut(hid);
            let (s_z, rest) = rest.split_at_mut(hid);
            let (s_n, s_ghn) = rest.split_at_mut(hid);
            let (s_n, s_ghn) = (&mut s_n[..hid], &mut s_ghn[..hid]);
            for j in 0..hid {
                let r = sigmoid(gi_r[j] + (gh_r[j] + b_r[j]));
                let z = sigmoid(gi_z[j] + (gh_z[j] + b_z[j]));
                let ghn = gh_n[j] + b_n[j];
                let n = tanh(gi_n[j] + r * ghn);
                h[j] = n + z * (h[j] - n);
                (s_r[j], s_z[j], s_n[j], s_ghn[j]) = (r, z, n, ghn);
            }
        }
        None => {
            for j in 0..hid {
                let r = sigmoid(gi_r[j] + (gh_r[j] + b_r[j]));
                let z = sigmoid(gi_z[j] + (gh_z[j] + b_z[j]));
                let n = tanh(gi_n[j] + r * (gh_n[j] + b_n[j]));
                h[j] = n + z * (h[j] - n);
            }
        }
    }
}

pub(crate) struct ForwardArgs<'a, T> {
    pub(crate) gi: &'a [T],
    pub(crate) h0: &'a [T],
    pub(crate) w_hh: &'a [T],
    pub(crate) b_hh: &'a [T],
    pub(crate) d: GruDims,
}

/// The forward recurrence of the rows from `first` on (`out.len() / (T·H)` of them), with
/// scratch `h` (m, H) and `gh` (m, 3H). Rows index `args.gi` and `args.h0` from `first`, the
/// outputs from 0 (`crate::drqn_sequence` passes a block's own buffers and `first` = 0).
#[inline(always)]
pub(crate) fn forward_block_body<T: Real>(
    args: &ForwardArgs<'_, T>,
    first: usize,
    out: &mut [T],
    mut saved: Option<&mut [T]>,
    h: &mut [T],
    gh: &mut [T],
) {
    let GruDims { steps, hidden: hid, .. } = args.d;
    let m = h.len() / hid;
    h.copy_from_slice(&args.h0[first * hid..(first + m) * hid]);
    let w_t = MatRef::from_row_major_slice(args.w_hh, 3 * hid, hid).transpose(); // (H, 3H)
    for t in 0..steps {
        product(gh, Accum::Replace, h, w_t, m); // (m, 3H) = h_(t-1)·W_hh^T
        for i in 0..m {
            let row = first + i;
            let gi = &args.gi[(row * steps + t) * 3 * hid..][..3 * hid];
            let h_row = &mut h[i * hid..(i + 1) * hid];
            let saved_row = saved.as_deref_mut().map(|s| &mut s[(i * steps + t) * SAVED_PER_STEP * hid..][..SAVED_PER_STEP * hid]);
            gates_row(gi, &gh[i * 3 * hid..(i + 1) * 3 * hid], args.b_hh, h_row, saved_row);
            out[(i * steps + t) * hid..][..hid].copy_from_slice(h_row);
        }
    }
}

simd_dispatch!(fn forward_block<T>(args: &ForwardArgs<'_, T>, first: usize, out: &mut [T], saved: Option<&mut [T]>, h: &mut [T], gh: &mut [T]) => forward_block_body);

/// The forward recurrence over every step (equations in the module docs).
///
/// Shapes: `gi` (N, T, 3H), `h0` (N, H), `w_hh` (3H, H), `b_hh` (3H); writes `out` (N, T, H)
/// (h_1..h_T) and, when given, `saved` (N, T, 4H): r_t, z_t, n_t and gh_t[n] + b_hh[n], what
/// [`gru_backward`] needs.
pub fn gru_forward<T: Real>(gi: &[T], h0: &[T], w_hh: &[T], b_hh: &[T], d: GruDims, out: &mut [T], saved: Option<&mut [T]>) -> Result<()> {
    let d = d.checked()?;
    let GruDims { rows: n, steps, hidden: hid } = d;
    check_shape("gi", gi.len(), &[n, steps, 3 * hid])?;
    check_shape("h0", h0.len(), &[n, hid])?;
    check_weights(w_hh, b_hh, d)?;
    check_shape("out", out.len(), &[n, steps, hid])?;
    if let Some(s) = saved.as_deref() {
        check_shape("saved", s.len(), &[n, steps, SAVED_PER_STEP * hid])?;
    }
    if n == 0 || steps == 0 {
        return Ok(());
    }
    let args = ForwardArgs { gi, h0, w_hh, b_hh, d };
    let block = ROWS_PER_TASK * steps * hid;
    let saved_blocks: Vec<Option<&mut [T]>> = match saved {
        Some(s) => s.chunks_mut(block * SAVED_PER_STEP).map(Some).collect(),
        None => out.chunks(block).map(|_| None).collect(),
    };
    let items: Vec<_> = out.chunks_mut(block).zip(saved_blocks).collect();
    let statuses = for_each_item_set(items, |task, (o, s)| {
        let m = o.len() / (steps * hid);
        let mut h = try_filled("gru_forward", m * hid, T::zero())?;
        let mut gh = try_filled("gru_forward", m * 3 * hid, T::zero())?;
        forward_block(&args, task * ROWS_PER_TASK, o, s, &mut h, &mut gh);
        Ok(())
    });
    statuses.into_iter().collect()
}

pub(crate) struct BackwardArgs<'a, T> {
    pub(crate) dout: &'a [T],
    pub(crate) dh_last: &'a [T],
    pub(crate) h0: &'a [T],
    pub(crate) out: &'a [T],
    pub(crate) saved: &'a [T],
    pub(crate) w_hh: &'a [T],
    pub(crate) d: GruDims,
}

/// One row's gradient at step t: `dh` (H) dL/dh_t on entry (the step's output gradient plus the
/// carry), `h_prev` (H) h_(t-1); writes the pre-activation gradients `dgi` (3H, = dL/dgi_t) and
/// `dgh` (3H, = dL/d(h_(t-1)·W_hh^T + b_hh)), and leaves in `dh` the direct part of dL/dh_(t-1),
/// dh ⊙ z (the product dgh·W_hh is added by the caller).
#[inline(always)]
fn gradient_row<T: Real>(saved: &[T], h_prev: &[T], dh: &mut [T], dgi: &mut [T], dgh: &mut [T]) {
    let hid = dh.len();
    // exact-length slices: no bounds checks in the loop, which vectorizes
    let (s_r, s_z, s_n, s_ghn) = (&saved[..hid], &saved[hid..2 * hid], &saved[2 * hid..3 * hid], &saved[3 * hid..4 * hid]);
    let h_prev = &h_prev[..hid];
    let (dgi_r, rest) = dgi[..3 * hid].split_at_mut(hid);
    let (dgi_z, dgi_n) = rest.split_at_mut(hid);
    let (dgh_r, rest) = dgh[..3 * hid].split_at_mut(hid);
    let (dgh_z, dgh_n) = rest.split_at_mut(hid);
    let (dgi_n, dgh_n) = (&mut dgi_n[..hid], &mut dgh_n[..hid]);
    let one = T::one();
    for j in 0..hid {
        let (r, z, n, ghn, g) = (s_r[j], s_z[j], s_n[j], s_ghn[j], dh[j]);
        let da_n = g * (one - z) * (one - n * n); // through n_t = tanh(a_n)
        let da_z = g * (h_prev[j] - n) * (z * (one - z)); // through z_t = sigmoid(a_z)
        let da_r = da_n * ghn * (r * (one - r)); // a_n = gi[n] + r ⊙ gh[n]
        (dgi_r[j], dgi_z[j], dgi_n[j]) = (da_r, da_z, da_n);
        (dgh_r[j], dgh_z[j], dgh_n[j]) = (da_r, da_z, da_n * r);
        dh[j] = g * z;
    }
}

/// The backward recurrence of the rows from `first` on: `dgi`, `dgh` (m, T, 3H), `dh0` (m, H),
/// with scratch `dgh_t` (m, 3H), step t's dgh.
#[inline(always)]
pub(crate) fn backward_block_body<T: Real>(
    args: &BackwardArgs<'_, T>,
    first: usize,
    dgi: &mut [T],
    dgh: &mut [T],
    dh0: &mut [T],
    dgh_t: &mut [T],
) {
    let GruDims { steps, hidden: hid, .. } = args.d;
    let m = dh0.len() / hid;
    let w = MatRef::from_row_major_slice(args.w_hh, 3 * hid, hid); // (3H, H)
    dh0.copy_from_slice(&args.dh_last[first * hid..(first + m) * hid]); // the carry dL/dh_t
    for t in (0..steps).rev() {
        for i in 0..m {
            let row = first + i;
            let dh = &mut dh0[i * hid..(i + 1) * hid];
            for (c, &g) in dh.iter_mut().zip(&args.dout[(row * steps + t) * hid..][..hid]) {
                *c += g;
            }
            let h_prev = if t == 0 { &args.h0[row * hid..][..hid] } else { &args.out[(row * steps + t - 1) * hid..][..hid] };
            let saved = &args.saved[(row * steps + t) * SAVED_PER_STEP * hid..][..SAVED_PER_STEP * hid];
            let at = (i * steps + t) * 3 * hid;
            gradient_row(saved, h_prev, dh, &mut dgi[at..at + 3 * hid], &mut dgh_t[i * 3 * hid..(i + 1) * 3 * hid]);
            dgh[at..at + 3 * hid].copy_from_slice(&dgh_t[i * 3 * hid..(i + 1) * 3 * hid]);
        }
        product(dh0, Accum::Add, dgh_t, w, m); // carry = dh ⊙ z + dgh_t·W_hh
    }
}

simd_dispatch!(fn backward_block<T>(args: &BackwardArgs<'_, T>, first: usize, dgi: &mut [T], dgh: &mut [T], dh0: &mut [T], dgh_t: &mut [T]) => backward_block_body);

/// The backward recurrence (BPTT) of [`gru_forward`].
///
/// Inputs: `dout` (N, T, H) = dL/dh_1..dL/dh_T through the outputs, `dh_last` (N, H) = dL/dh_T
/// through the final state, `h0` (N, H), the forward's `out` (N, T, H) and `saved` (N, T, 4H),
/// `w_hh` (3H, H). Writes `dgi` (N, T, 3H) = dL/dgi, `dgh` (N, T, 3H) = dL/dgh (the gradient of
/// the pre-activations h_(t-1)·W_hh^T + b_hh; the caller reduces it to dL/dW_hh = sum_t
/// dgh_t^T·h_(t-1) and dL/db_hh = sum_t dgh_t with one product) and `dh0` (N, H) = dL/dh_0:
///
/// ```text
/// dh_t   = dout_t + dh_t^carry           (dh_T^carry = dh_last)
/// da_n   = dh_t ⊙ (1 - z_t) ⊙ (1 - n_t²)
/// da_z   = dh_t ⊙ (h_(t-1) - n_t) ⊙ z_t ⊙ (1 - z_t)
/// da_r   = da_n ⊙ gh_t[n] ⊙ r_t ⊙ (1 - r_t)
/// dgi_t  = [da_r, da_z, da_n],  dgh_t = [da_r, da_z, da_n ⊙ r_t]
/// dh_(t-1)^carry = dh_t ⊙ z_t + dgh_t·W_hh
/// ```
#[allow(clippy::too_many_arguments)]
pub fn gru_backward<T: Real>(
    dout: &[T],
    dh_last: &[T],
    h0: &[T],
    out: &[T],
    saved: &[T],
    w_hh: &[T],
    d: GruDims,
    dgi: &mut [T],
    dgh: &mut [T],
    dh0: &mut [T],
) -> Result<()> {
    let d = d.checked()?;
    let GruDims { rows: n, steps, hidden: hid } = d;
    check_shape("dout", dout.len(), &[n, steps, hid])?;
    check_shape("dh_last", dh_last.len(), &[n, hid])?;
    check_shape("h0", h0.len(), &[n, hid])?;
    check_shape("out", out.len(), &[n, steps, hid])?;
    check_shape("saved", saved.len(), &[n, steps, SAVED_PER_STEP * hid])?;
    check_shape("weight_hh", w_hh.len(), &[3 * hid, hid])?;
    check_shape("dgi", dgi.len(), &[n, steps, 3 * hid])?;
    check_shape("dgh", dgh.len(), &[n, steps, 3 * hid])?;
    check_shape("dh0", dh0.len(), &[n, hid])?;
    if n == 0 {
        return Ok(());
    }
    let args = BackwardArgs { dout, dh_last, h0, out, saved, w_hh, d };
    let block = ROWS_PER_TASK * steps * 3 * hid;
    if steps == 0 {
        dh0.copy_from_slice(dh_last);
        return Ok(());
    }
    let items: Vec<_> = dgi.chunks_mut(block).zip(dgh.chunks_mut(block)).zip(dh0.chunks_mut(ROWS_PER_TASK * hid)).collect();
    let statuses = for_each_item_set(items, |task, ((a, b), c)| {
        let mut dgh_t = try_filled("gru_backward", c.len() * 3, T::zero())?;
        backward_block(&args, task * ROWS_PER_TASK, a, b, c, &mut dgh_t);
        Ok(())
    });
    statuses.into_iter().collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A deterministic pseudo-random fill in [-scale, scale] (also the DRQN step's tests).
    pub(crate) fn fill(len: usize, seed: u64, scale: f64) -> Vec<f64> {
        let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (0..len)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0) * scale
            })
            .collect()
    }

    /// The forward recurrence, straight from the equations in f64 with libm's exp and tanh.
    fn forward_reference(gi: &[f64], h0: &[f64], w: &[f64], b: &[f64], d: GruDims) -> Vec<f64> {
        let GruDims { rows: n, steps, hidden: hid } = d;
        let mut out = vec![0.0; n * steps * hid];
        for row in 0..n {
            let mut h: Vec<f64> = h0[row * hid..(row + 1) * hid].to_vec();
            for t in 0..steps {
                let gi = &gi[(row * steps + t) * 3 * hid..][..3 * hid];
                let gh: Vec<f64> = (0..3 * hid).map(|g| b[g] + (0..hid).map(|k| w[g * hid + k] * h[k]).sum::<f64>()).collect();
                let sig = |x: f64| 1.0 / (1.0 + (-x).exp());
                let next: Vec<f64> = (0..hid)
                    .map(|j| {
                        let r = sig(gi[j] + gh[j]);
                        let z = sig(gi[hid + j] + gh[hid + j]);
                        let nn = (gi[2 * hid + j] + r * gh[2 * hid + j]).tanh();
                        (1.0 - z) * nn + z * h[j]
                    })
                    .collect();
                h = next;
                out[(row * steps + t) * hid..][..hid].copy_from_slice(&h);
            }
        }
        out
    }

    fn case(d: GruDims, seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
        let GruDims { rows: n, steps, hidden: hid } = d;
        (
            fill(n * steps * 3 * hid, seed, 2.0),
            fill(n * hid, seed + 1, 1.0),
            fill(3 * hid * hid, seed + 2, 0.5),
            fill(3 * hid, seed + 3, 0.5),
        )
    }

    fn run_forward(gi: &[f64], h0: &[f64], w: &[f64], b: &[f64], d: GruDims) -> (Vec<f64>, Vec<f64>) {
        let mut out = vec![0.0; d.rows * d.steps * d.hidden];
        let mut saved = vec![0.0; d.rows * d.steps * SAVED_PER_STEP * d.hidden];
        gru_forward(gi, h0, w, b, d, &mut out, Some(&mut saved)).unwrap();
        (out, saved)
    }

    #[test]
    fn forward_matches_the_equations() {
        // 70 rows: three tasks, the last one partial (two, of shorter sequences, under Miri)
        let d = if cfg!(miri) { GruDims::new(33, 3, 4) } else { GruDims::new(70, 5, 6) }.unwrap();
        let (gi, h0, w, b) = case(d, 1);
        let (out, _) = run_forward(&gi, &h0, &w, &b, d);
        let expected = forward_reference(&gi, &h0, &w, &b, d);
        let worst = out.iter().zip(&expected).map(|(a, e)| (a - e).abs()).fold(0.0, f64::max);
        assert!(worst < 1e-14, "max |out - reference| = {worst:e}");
        let mut plain = vec![0.0; out.len()];
        gru_forward(&gi, &h0, &w, &b, d, &mut plain, None).unwrap();
        assert_eq!(plain, out, "saving the gates must not change the outputs");
    }

    #[test]
    fn a_hand_computed_step() {
        // H = 1, W_hh = 0, b_hh = 0, h0 = 0.5: r = sigmoid(0) = 0.5, z = sigmoid(0) = 0.5,
        // n = tanh(ln 3 / 2) = 0.5, h1 = 0.5 + 0.5·(0.5 - 0.5) = 0.5; with gi[z] = ln 3,
        // z = 0.75 and h1 = 0.5 still; with h0 = 1: h1 = 0.5 + 0.75·0.5 = 0.875.
        let d = GruDims::new(1, 1, 1).unwrap();
        let mut out = [0.0f64];
        gru_forward(&[0.0, 3f64.ln(), 3f64.ln() / 2.0], &[1.0], &[0.0; 3], &[0.0; 3], d, &mut out, None).unwrap();
        assert!((out[0] - 0.875).abs() < 1e-15, "{}", out[0]);
    }

    #[test]
    fn f32_is_close_to_f64() {
        let d = if cfg!(miri) { GruDims::new(3, 4, 8) } else { GruDims::new(40, 26, 64) }.unwrap();
        let (gi, h0, w, b) = case(d, 7);
        let (expected, _) = run_forward(&gi, &h0, &w, &b, d);
        let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        let mut out = vec![0f32; expected.len()];
        gru_forward(&f(&gi), &f(&h0), &f(&w), &f(&b), d, &mut out, None).unwrap();
        let worst = out.iter().zip(&expected).map(|(&a, e)| (a as f64 - e).abs()).fold(0.0, f64::max);
        assert!(worst < 2e-5, "max |f32 - f64| = {worst:e}");
    }

    /// L = sum(c_out ⊙ out) + sum(c_last ⊙ h_T): compare the backward to central differences.
    #[test]
    fn backward_matches_finite_differences() {
        let d = if cfg!(miri) { GruDims::new(33, 2, 2) } else { GruDims::new(35, 4, 3) }.unwrap();
        let GruDims { rows: n, steps, hidden: hid } = d;
        let (gi, h0, w, b) = case(d, 11);
        let c_out = fill(n * steps * hid, 20, 1.0);
        let c_last = fill(n * hid, 21, 1.0);
        let loss = |gi: &[f64], h0: &[f64], w: &[f64], b: &[f64]| {
            let out = forward_reference(gi, h0, w, b, d);
            let mut l: f64 = out.iter().zip(&c_out).map(|(a, c)| a * c).sum();
            for row in 0..n {
                for j in 0..hid {
                    l += out[(row * steps + steps - 1) * hid + j] * c_last[row * hid + j];
                }
            }
            l
        };
        let (out, saved) = run_forward(&gi, &h0, &w, &b, d);
        let (mut dgi, mut dgh, mut dh0) = (vec![0.0; gi.len()], vec![0.0; gi.len()], vec![0.0; h0.len()]);
        gru_backward(&c_out, &c_last, &h0, &out, &saved, &w, d, &mut dgi, &mut dgh, &mut dh0).unwrap();
        // dL/dW_hh[g, k] = sum over rows and steps of dgh[., t, g]·h_(t-1)[k]; dL/db_hh = sum dgh
        let mut dw = vec![0.0; w.len()];
        let mut db = vec![0.0; b.len()];
        for row in 0..n {
            for t in 0..steps {
                let h_prev = if t == 0 { &h0[row * hid..][..hid] } else { &out[(row * steps + t - 1) * hid..][..hid] };
                for g in 0..3 * hid {
                    let v = dgh[(row * steps + t) * 3 * hid + g];
                    db[g] += v;
                    for k in 0..hid {
                        dw[g * hid + k] += v * h_prev[k];
                    }
                }
            }
        }
        let eps = 1e-6;
        let check = |name: &str, analytic: &[f64], which: usize| {
            // every 7th entry (every 29th under Miri, where each loss costs a thousand times more)
            for (i, &a) in analytic.iter().enumerate().step_by(if cfg!(miri) { 29 } else { 7 }) {
                let mut args = [gi.clone(), h0.clone(), w.clone(), b.clone()];
                args[which][i] += eps;
                let up = loss(&args[0], &args[1], &args[2], &args[3]);
                args[which][i] -= 2.0 * eps;
                let down = loss(&args[0], &args[1], &args[2], &args[3]);
                let numeric = (up - down) / (2.0 * eps);
                assert!((a - numeric).abs() < 1e-7 * (1.0 + numeric.abs()), "{name}[{i}]: {a} vs {numeric}");
            }
        };
        check("gi", &dgi, 0);
        check("h0", &dh0, 1);
        check("w_hh", &dw, 2);
        check("b_hh", &db, 3);
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let d = if cfg!(miri) { GruDims::new(65, 3, 4) } else { GruDims::new(100, 6, 8) }.unwrap();
        let (gi, h0, w, b) = case(d, 3);
        let (out, saved) = run_forward(&gi, &h0, &w, &b, d);
        let (sequential, _) = crate::on_calling_thread(|| run_forward(&gi, &h0, &w, &b, d));
        assert_eq!(out, sequential);
        let dout = fill(out.len(), 5, 1.0);
        let dlast = fill(h0.len(), 6, 1.0);
        let grads = || {
            let (mut a, mut g, mut c) = (vec![0.0; gi.len()], vec![0.0; gi.len()], vec![0.0; h0.len()]);
            gru_backward(&dout, &dlast, &h0, &out, &saved, &w, d, &mut a, &mut g, &mut c).unwrap();
            (a, g, c)
        };
        assert_eq!(grads(), crate::on_calling_thread(grads));
    }

    #[test]
    fn empty_and_wrong_sizes() {
        let d = GruDims::new(0, 3, 2).unwrap();
        gru_forward::<f64>(&[], &[], &[0.0; 12], &[0.0; 6], d, &mut [], None).unwrap();
        let d = GruDims::new(2, 0, 2).unwrap();
        let (mut dgi, mut dgh, mut dh0) = (vec![], vec![], vec![0.0; 4]);
        gru_backward(&[], &[1.0, 2.0, 3.0, 4.0], &[0.0; 4], &[], &[], &[0.0; 12], d, &mut dgi, &mut dgh, &mut dh0).unwrap();
        assert_eq!(dh0, [1.0, 2.0, 3.0, 4.0], "with no step, dL/dh0 = dL/dh_T");
        assert!(GruDims::new(1, 1, 0).is_err());
        assert!(GruDims::new(usize::MAX / 2, 3, 2).is_err());
        assert!(GruDims::new(0, 3, usize::MAX / 2).is_err()); // no rows, but 4H and 3H·H overflow
        let d = GruDims::new(2, 3, 2).unwrap();
        let err = gru_forward::<f64>(&[0.0; 5], &[0.0; 4], &[0.0; 12], &[0.0; 6], d, &mut [0.0; 12], None).unwrap_err();
        assert!(err.to_string().starts_with("gi: expected 36 elements"), "{err}");
        let err = gru_forward::<f64>(&[0.0; 36], &[0.0; 4], &[0.0; 11], &[0.0; 6], d, &mut [0.0; 12], None).unwrap_err();
        assert!(err.to_string().starts_with("weight_hh:"), "{err}");
    }
}
