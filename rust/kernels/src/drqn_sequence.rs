//! PyMARL's DRQN agent (`RNNAgent`: fc -> ReLU -> GRU -> fc) over whole sequences, forward and
//! backward, one call each: the learner's passes over a batch of episodes.
//!
//! ```text
//! a_t  = relu(x_t·W_1^T + b_1)                (N, T, H)
//! gi_t = a_t·W_ih^T + b_ih                    (N, T, 3H)
//! h_t  = GRU cell(gi_t, h_(t-1))              (N, T, H)   (the equations of `crate::gru`)
//! q_t  = h_t·W_2^T + b_2                      (N, T, K)
//! ```
//!
//! Through torch, the backward of this network is ~20 operators and autograd nodes around the
//! recurrence kernel, each a pass over a (N·T, 3H) or (N·T, H) array in memory: at the learner's
//! size (N = 96, T = 26, H = 64) they cost about as much as their matmuls. Here every block of
//! [`ROWS_PER_TASK`] sequences runs the whole network (its products over the block's T steps at
//! once, the recurrence step by step) on buffers of the block's size, and the backward adds up
//! each block's weight gradients, in block order, so the results do not depend on the thread count.
//!
//! Layout (row-major): `x` (N, T, I), `h0` (N, H); weights as PyTorch stores them (see
//! [`DrqnParams`]); the parameter gradients as one flat buffer in the order of [`DrqnParams`]'s
//! fields (see [`DrqnSequenceDims::param_sizes`]).

use faer::{Accum, MatMut, MatRef, Par};

use crate::drqn::{add_bias, add_bias_relu, DrqnDims, DrqnParams};
use crate::error::{try_filled, KernelError, Result};
use crate::gru::{
    backward_block_body, check_shape, forward_block_body, product, BackwardArgs, ForwardArgs, GruDims, ROWS_PER_TASK, SAVED_PER_STEP,
};
use crate::real::{simd_dispatch, Real};
use crate::scratch;
use crate::tasks::for_each_item_set;

/// Sizes of a batch of sequences through the DRQN: N rows (sequences), T steps, I inputs, H hidden
/// units, K actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DrqnSequenceDims {
    pub rows: usize,
    pub steps: usize,
    pub inputs: usize,
    pub hidden: usize,
    pub actions: usize,
}

impl DrqnSequenceDims {
    pub fn new(rows: usize, steps: usize, inputs: usize, hidden: usize, actions: usize) -> Result<Self> {
        if inputs == 0 || hidden == 0 || actions == 0 {
            return Err(KernelError::Shape(format!(
                "the input, hidden and action sizes must be at least 1, got I = {inputs}, H = {hidden}, K = {actions}"
            )));
        }
        // every buffer must be indexable: those of one DRQN step over the N·T rows (N·T·I,
        // N·T·3H, N·T·K, the weights) and the GRU's saved gates (N, T, 4H); the products of sizes
        // the kernels and the bindings form are then free of overflow
        let fits = rows.checked_mul(steps).is_some_and(|nt| DrqnDims::new(nt, inputs, hidden, actions).is_ok())
            && GruDims::new(rows, steps, hidden).is_ok();
        if !fits {
            return Err(KernelError::Value(format!(
                "N = {rows}, T = {steps}, I = {inputs}, H = {hidden}, K = {actions} overflow the address space"
            )));
        }
        Ok(Self { rows, steps, inputs, hidden, actions })
    }

    /// These sizes through [`DrqnSequenceDims::new`]'s checks (the fields are public: a caller
    /// can skip them, and the kernels check again before they index).
    pub fn checked(self) -> Result<Self> {
        Self::new(self.rows, self.steps, self.inputs, self.hidden, self.actions)
    }

    /// The element counts of the eight parameters, in the order of [`DrqnParams`]'s fields:
    /// fc1 weight (H·I), fc1 bias (H), W_ih (3H·H), b_ih (3H), W_hh (3H·H), b_hh (3H), fc2 weight
    /// (K·H), fc2 bias (K). Their sum is the length of the backward's flat gradient buffer.
    pub fn param_sizes(&self) -> [usize; 8] {
        let (i, h, k) = (self.inputs, self.hidden, self.actions);
        [h * i, h, 3 * h * h, 3 * h, 3 * h * h, 3 * h, k * h, k]
    }

    fn gru(&self, rows: usize) -> GruDims {
        GruDims { rows, steps: self.steps, hidden: self.hidden }
    }
}

/// dst (c1, c2) = lhs^T·rhs for row-major lhs (rows, c1) and rhs (rows, c2): a weight gradient,
/// summed over the rows.
fn product_tn<T: Real>(dst: &mut [T], lhs: &[T], rhs: &[T], rows: usize, c1: usize, c2: usize) {
    let lhs = MatRef::from_row_major_slice(&lhs[..rows * c1], rows, c1).transpose();
    let rhs = MatRef::from_row_major_slice(&rhs[..rows * c2], rows, c2);
    let mut dst = MatMut::from_row_major_slice_mut(&mut dst[..c1 * c2], c1, c2);
    faer::linalg::matmul::matmul(&mut dst, Accum::Replace, lhs, rhs, T::one(), Par::Seq);
}

/// dst (c) = the column sums of src (rows, c), rows in order.
fn column_sums<T: Real>(dst: &mut [T], src: &[T]) {
    dst.fill(T::zero());
    for row in src.chunks_exact(dst.len()) {
        for (d, &v) in dst.iter_mut().zip(row) {
            *d += v;
        }
    }
}

/// The activations and gates the backward needs: `activations` (N, T, H) = a_t, `gates`
/// (N, T, 4H) = the GRU's saved r, z, n, gh[n] (`crate::gru::SAVED_PER_STEP`).
pub struct DrqnSaved<'a, T> {
    pub activations: &'a mut [T],
    pub gates: &'a mut [T],
}

struct SequenceArgs<'a, T> {
    x: &'a [T],
    h0: &'a [T],
    p: &'a DrqnParams<'a, T>,
    d: DrqnSequenceDims,
}

/// Scratch of one forward block of m rows: a (m·T, H) when not saved, gi (m·T, 3H), h (m, H),
/// gh (m, 3H); from the thread's pool (`crate::scratch`): each is written before it is read.
struct ForwardScratch<T> {
    a: Vec<T>,
    gi: Vec<T>,
    h: Vec<T>,
    gh: Vec<T>,
}

/// The forward of the rows from `first` on (`out.len() / (T·H)` of them).
#[inline(always)]
fn forward_task_body<T: Real>(
    args: &SequenceArgs<'_, T>,
    first: usize,
    q: &mut [T],
    out: &mut [T],
    saved: Option<(&mut [T], &mut [T])>,
    s: &mut ForwardScratch<T>,
) {
    let DrqnSequenceDims { steps, inputs, hidden: hid, actions, .. } = args.d;
    let p = args.p;
    let m = out.len() / (steps * hid);
    let mt = m * steps; // the block's rows of every per-step product
    let x = &args.x[first * steps * inputs..][..mt * inputs];
    let h0 = &args.h0[first * hid..][..m * hid];
    let (a, gates) = match saved {
        Some((a, gates)) => (a, Some(gates)),
        None => (&mut s.a[..mt * hid], None),
    };
    let w1_t = MatRef::from_row_major_slice(p.fc1_weight, hid, inputs).transpose(); // (I, H)
    product(a, Accum::Replace, x, w1_t, mt); // (m·T, H)
    add_bias_relu(a, p.fc1_bias);
    let w_ih_t = MatRef::from_row_major_slice(p.weight_ih, 3 * hid, hid).transpose(); // (H, 3H)
    product(&mut s.gi, Accum::Replace, a, w_ih_t, mt); // (m·T, 3H)
    add_bias(&mut s.gi, p.bias_ih);
    let gru = ForwardArgs { gi: &s.gi, h0, w_hh: p.weight_hh, b_hh: p.bias_hh, d: args.d.gru(m) };
    forward_block_body(&gru, 0, out, gates, &mut s.h, &mut s.gh); // out (m, T, H)
    let w2_t = MatRef::from_row_major_slice(p.fc2_weight, actions, hid).transpose(); // (H, K)
    product(q, Accum::Replace, out, w2_t, mt); // (m·T, K)
    add_bias(q, p.fc2_bias);
}

simd_dispatch!(fn forward_task<T>(args: &SequenceArgs<'_, T>, first: usize, q: &mut [T], out: &mut [T], saved: Option<(&mut [T], &mut [T])>, s: &mut ForwardScratch<T>) => forward_task_body);

/// The forward pass (equations in the module docs).
///
/// Shapes: `x` (N, T, I), `h0` (N, H); writes `q` (N, T, K), `out` (N, T, H) = h_1..h_T and, when
/// given, `saved` (what [`drqn_sequence_backward`] needs).
pub fn drqn_sequence_forward<T: Real>(
    x: &[T],
    h0: &[T],
    p: &DrqnParams<'_, T>,
    d: DrqnSequenceDims,
    q: &mut [T],
    out: &mut [T],
    saved: Option<DrqnSaved<'_, T>>,
) -> Result<()> {
    let d = d.checked()?;
    let DrqnSequenceDims { rows: n, steps, inputs, hidden: hid, actions } = d;
    check_shape("inputs", x.len(), &[n, steps, inputs])?;
    check_shape("h0", h0.len(), &[n, hid])?;
    p.check_sizes(inputs, hid, actions)?;
    check_shape("q", q.len(), &[n, steps, actions])?;
    check_shape("out", out.len(), &[n, steps, hid])?;
    if let Some(s) = saved.as_ref() {
        check_shape("activations", s.activations.len(), &[n, steps, hid])?;
        check_shape("gates", s.gates.len(), &[n, steps, SAVED_PER_STEP * hid])?;
    }
    if n == 0 || steps == 0 {
        return Ok(());
    }
    let args = SequenceArgs { x, h0, p, d };
    let rows_of = |per_row: usize| ROWS_PER_TASK * steps * per_row;
    let saved_blocks: Vec<Option<(&mut [T], &mut [T])>> = match saved {
        Some(s) => s.activations.chunks_mut(rows_of(hid)).zip(s.gates.chunks_mut(rows_of(SAVED_PER_STEP * hid))).map(Some).collect(),
        None => out.chunks(rows_of(hid)).map(|_| None).collect(),
    };
    let keep_activations = saved_blocks.first().is_some_and(|s| s.is_some());
    let items: Vec<_> = q.chunks_mut(rows_of(actions)).zip(out.chunks_mut(rows_of(hid))).zip(saved_blocks).collect();
    let statuses = for_each_item_set(items, |task, ((q, o), s)| {
        let m = o.len() / (steps * hid);
        let what = "drqn_sequence_forward";
        let mut scratch = ForwardScratch {
            a: scratch::take(what, if keep_activations { 0 } else { m * steps * hid }, T::zero())?,
            gi: scratch::take(what, m * steps * 3 * hid, T::zero())?,
            h: scratch::take(what, m * hid, T::zero())?,
            gh: scratch::take(what, m * 3 * hid, T::zero())?,
        };
        forward_task(&args, task * ROWS_PER_TASK, q, o, s, &mut scratch);
        let ForwardScratch { a, gi, h, gh } = scratch;
        [a, gi, h, gh].into_iter().for_each(scratch::give);
        Ok(())
    });
    statuses.into_iter().collect()
}

struct BackwardInputs<'a, T> {
    dq: &'a [T],
    dh_last: &'a [T],
    activations: &'a [T],
    out: &'a [T],
    gates: &'a [T],
}

/// Scratch of one backward block of m rows: d_out, h_prev, d_a (m·T, H); dgi, dgh (m·T, 3H);
/// dgh_t (m, 3H); from the thread's pool (`crate::scratch`): each is written before it is read
/// (products that replace their destination, the BPTT's rows, h_prev's rows).
struct BackwardScratch<T> {
    dout: Vec<T>,
    h_prev: Vec<T>,
    da: Vec<T>,
    dgi: Vec<T>,
    dgh: Vec<T>,
    dgh_t: Vec<T>,
}

/// The backward of the rows from `first` on (`dh0.len() / H` of them): writes their `dh0` (and
/// `dx`) and this block's share of every parameter gradient into `grads` (flat, in
/// [`DrqnParams`] order).
#[inline(always)]
fn backward_task_body<T: Real>(
    args: &SequenceArgs<'_, T>,
    b: &BackwardInputs<'_, T>,
    first: usize,
    dx: Option<&mut [T]>,
    dh0: &mut [T],
    grads: &mut [T],
    s: &mut BackwardScratch<T>,
) {
    let DrqnSequenceDims { steps, inputs, hidden: hid, actions, .. } = args.d;
    let p = args.p;
    let m = dh0.len() / hid;
    let mt = m * steps;
    let x = &args.x[first * steps * inputs..][..mt * inputs];
    let h0 = &args.h0[first * hid..][..m * hid];
    let dq = &b.dq[first * steps * actions..][..mt * actions];
    let dh_last = &b.dh_last[first * hid..][..m * hid];
    let a = &b.activations[first * steps * hid..][..mt * hid];
    let out = &b.out[first * steps * hid..][..mt * hid];
    let gates = &b.gates[first * steps * SAVED_PER_STEP * hid..][..mt * SAVED_PER_STEP * hid];
    let [g_w1, g_b1, g_wih, g_bih, g_whh, g_bhh, g_w2, g_b2] = split_params(grads, args.d.param_sizes());

    // q = h·W_2^T + b_2
    let w2 = MatRef::from_row_major_slice(p.fc2_weight, actions, hid); // (K, H)
    product(&mut s.dout, Accum::Replace, dq, w2, mt); // dL/dh_t through q: (m·T, H)
    product_tn(g_w2, dq, out, mt, actions, hid); // (K, H) = sum dq^T h
    column_sums(g_b2, dq);
    // the recurrence (BPTT): dgi, dgh (m·T, 3H), dh0
    let gru = BackwardArgs { dout: &s.dout, dh_last, h0, out, saved: gates, w_hh: p.weight_hh, d: args.d.gru(m) };
    backward_block_body(&gru, 0, &mut s.dgi, &mut s.dgh, dh0, &mut s.dgh_t);
    for (i, row) in s.h_prev.chunks_exact_mut(steps * hid).enumerate() {
        row[..hid].copy_from_slice(&h0[i * hid..(i + 1) * hid]); // h_0, then h_1..h_(T-1)
        row[hid..].copy_from_slice(&out[i * steps * hid..((i + 1) * steps - 1) * hid]);
    }
    product_tn(g_whh, &s.dgh, &s.h_prev, mt, 3 * hid, hid); // (3H, H) = sum dgh^T h_(t-1)
    column_sums(g_bhh, &s.dgh);
    // gi = a·W_ih^T + b_ih
    product_tn(g_wih, &s.dgi, a, mt, 3 * hid, hid); // (3H, H) = sum dgi^T a
    column_sums(g_bih, &s.dgi);
    let w_ih = MatRef::from_row_major_slice(p.weight_ih, 3 * hid, hid); // (3H, H)
    product(&mut s.da, Accum::Replace, &s.dgi, w_ih, mt); // dL/da: (m·T, H)
                                                          // a = relu(x·W_1^T + b_1): the gradient passes where a > 0 (torch's threshold_backward)
    for (g, &v) in s.da.iter_mut().zip(a) {
        *g = if v > T::zero() { *g } else { T::zero() };
    }
    product_tn(g_w1, &s.da, x, mt, hid, inputs); // (H, I) = sum dpre^T x
    column_sums(g_b1, &s.da);
    if let Some(dx) = dx {
        let w1 = MatRef::from_row_major_slice(p.fc1_weight, hid, inputs); // (H, I)
        product(dx, Accum::Replace, &s.da, w1, mt); // (m·T, I)
    }
}

simd_dispatch!(fn backward_task<T>(args: &SequenceArgs<'_, T>, b: &BackwardInputs<'_, T>, first: usize, dx: Option<&mut [T]>, dh0: &mut [T], grads: &mut [T], s: &mut BackwardScratch<T>) => backward_task_body);

/// `grads` split into the eight parameters' gradients.
fn split_params<T>(grads: &mut [T], sizes: [usize; 8]) -> [&mut [T]; 8] {
    let mut rest = grads;
    sizes.map(|len| {
        let (head, tail) = std::mem::take(&mut rest).split_at_mut(len);
        rest = tail;
        head
    })
}

/// The backward pass of [`drqn_sequence_forward`].
///
/// Inputs: `dq` (N, T, K) = dL/dq, `dh_last` (N, H) = dL/dh_T through the final state, the
/// forward's `x`, `h0`, parameters, `out` and `saved`. Writes `dh0` (N, H) = dL/dh_0, `grads`
/// (the eight parameter gradients, flat, [`DrqnSequenceDims::param_sizes`]) and, when given, `dx`
/// (N, T, I) = dL/dx:
///
/// ```text
/// dh_t^q = dq_t·W_2                     dW_2 = sum dq_t^T h_t,      db_2 = sum dq_t
/// dgi, dgh, dh_0: the GRU's BPTT (crate::gru::gru_backward) from dh^q and dh_last
/// dW_hh = sum dgh_t^T h_(t-1)           db_hh = sum dgh_t
/// dW_ih = sum dgi_t^T a_t               db_ih = sum dgi_t
/// dz_t  = (dgi_t·W_ih) ⊙ [a_t > 0]      dW_1 = sum dz_t^T x_t,      db_1 = sum dz_t
/// dx_t  = dz_t·W_1
/// ```
/// Sums run over blocks of [`ROWS_PER_TASK`] rows, then over the blocks in order.
#[allow(clippy::too_many_arguments)]
pub fn drqn_sequence_backward<T: Real>(
    dq: &[T],
    dh_last: &[T],
    x: &[T],
    h0: &[T],
    p: &DrqnParams<'_, T>,
    activations: &[T],
    out: &[T],
    gates: &[T],
    d: DrqnSequenceDims,
    dx: Option<&mut [T]>,
    dh0: &mut [T],
    grads: &mut [T],
) -> Result<()> {
    let d = d.checked()?;
    let DrqnSequenceDims { rows: n, steps, inputs, hidden: hid, actions } = d;
    check_shape("dq", dq.len(), &[n, steps, actions])?;
    check_shape("dh_last", dh_last.len(), &[n, hid])?;
    check_shape("inputs", x.len(), &[n, steps, inputs])?;
    check_shape("h0", h0.len(), &[n, hid])?;
    p.check_sizes(inputs, hid, actions)?;
    check_shape("activations", activations.len(), &[n, steps, hid])?;
    check_shape("out", out.len(), &[n, steps, hid])?;
    check_shape("gates", gates.len(), &[n, steps, SAVED_PER_STEP * hid])?;
    check_shape("dh0", dh0.len(), &[n, hid])?;
    check_shape("grads", grads.len(), &[d.param_sizes().iter().sum()])?;
    if let Some(dx) = dx.as_deref() {
        check_shape("dx", dx.len(), &[n, steps, inputs])?;
    }
    grads.fill(T::zero());
    if n == 0 || steps == 0 {
        dh0.copy_from_slice(dh_last);
        return Ok(());
    }
    let args = SequenceArgs { x, h0, p, d };
    let inputs_b = BackwardInputs { dq, dh_last, activations, out, gates };
    let dx_blocks: Vec<Option<&mut [T]>> = match dx {
        Some(dx) => dx.chunks_mut(ROWS_PER_TASK * steps * inputs).map(Some).collect(),
        None => dh0.chunks(ROWS_PER_TASK * hid).map(|_| None).collect(),
    };
    let items: Vec<_> = dh0.chunks_mut(ROWS_PER_TASK * hid).zip(dx_blocks).collect();
    let total = grads.len();
    let parts = for_each_item_set(items, |task, (dh0, dx)| -> Result<Vec<T>> {
        let mt = dh0.len() / hid * steps;
        let mut part = try_filled("drqn_sequence_backward", total, T::zero())?;
        let what = "drqn_sequence_backward";
        let mut s = BackwardScratch {
            dout: scratch::take(what, mt * hid, T::zero())?,
            h_prev: scratch::take(what, mt * hid, T::zero())?,
            da: scratch::take(what, mt * hid, T::zero())?,
            dgi: scratch::take(what, mt * 3 * hid, T::zero())?,
            dgh: scratch::take(what, mt * 3 * hid, T::zero())?,
            dgh_t: scratch::take(what, dh0.len() * 3, T::zero())?,
        };
        backward_task(&args, &inputs_b, task * ROWS_PER_TASK, dx, dh0, &mut part, &mut s);
        let BackwardScratch { dout, h_prev, da, dgi, dgh, dgh_t } = s;
        [dout, h_prev, da, dgi, dgh, dgh_t].into_iter().for_each(scratch::give);
        Ok(part)
    });
    for part in parts {
        for (g, v) in grads.iter_mut().zip(part?) {
            *g += v; // block order: the same sums on any thread count
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gru::tests::fill;

    /// The network per element in f64 (libm), forward: (q, out, a) for every row and step.
    fn forward_reference(x: &[f64], h0: &[f64], w: &[Vec<f64>; 8], d: DrqnSequenceDims) -> (Vec<f64>, Vec<f64>) {
        let DrqnSequenceDims { rows: n, steps, inputs: ni, hidden: nh, actions: nk } = d;
        let [w1, b1, wih, bih, whh, bhh, w2, b2] = w;
        let dot = |w: &[f64], v: &[f64]| w.iter().zip(v).map(|(a, b)| a * b).sum::<f64>();
        let sig = |v: f64| 1.0 / (1.0 + (-v).exp());
        let (mut q, mut out) = (vec![0.0; n * steps * nk], vec![0.0; n * steps * nh]);
        for r in 0..n {
            let mut h: Vec<f64> = h0[r * nh..(r + 1) * nh].to_vec();
            for t in 0..steps {
                let xr = &x[(r * steps + t) * ni..][..ni];
                let a: Vec<f64> = (0..nh).map(|j| (dot(&w1[j * ni..(j + 1) * ni], xr) + b1[j]).max(0.0)).collect();
                let gi: Vec<f64> = (0..3 * nh).map(|j| dot(&wih[j * nh..(j + 1) * nh], &a) + bih[j]).collect();
                let gh: Vec<f64> = (0..3 * nh).map(|j| dot(&whh[j * nh..(j + 1) * nh], &h) + bhh[j]).collect();
                h = (0..nh)
                    .map(|j| {
                        let rg = sig(gi[j] + gh[j]);
                        let z = sig(gi[nh + j] + gh[nh + j]);
                        let nn = (gi[2 * nh + j] + rg * gh[2 * nh + j]).tanh();
                        (1.0 - z) * nn + z * h[j]
                    })
                    .collect();
                out[(r * steps + t) * nh..][..nh].copy_from_slice(&h);
                for k in 0..nk {
                    q[(r * steps + t) * nk + k] = dot(&w2[k * nh..(k + 1) * nh], &h) + b2[k];
                }
            }
        }
        (q, out)
    }

    fn params(d: DrqnSequenceDims, seed: u64) -> [Vec<f64>; 8] {
        let sizes = d.param_sizes();
        std::array::from_fn(|j| fill(sizes[j], seed + j as u64, 0.5))
    }

    fn as_params<T>(w: &[Vec<T>; 8]) -> DrqnParams<'_, T> {
        DrqnParams::from_slices(std::array::from_fn(|j| w[j].as_slice()))
    }

    struct Run {
        q: Vec<f64>,
        out: Vec<f64>,
        a: Vec<f64>,
        gates: Vec<f64>,
    }

    fn run_forward(x: &[f64], h0: &[f64], w: &[Vec<f64>; 8], d: DrqnSequenceDims) -> Run {
        let DrqnSequenceDims { rows: n, steps, hidden: h, actions: k, .. } = d;
        let mut r = Run {
            q: vec![0.0; n * steps * k],
            out: vec![0.0; n * steps * h],
            a: vec![0.0; n * steps * h],
            gates: vec![0.0; n * steps * 4 * h],
        };
        let saved = DrqnSaved { activations: &mut r.a, gates: &mut r.gates };
        drqn_sequence_forward(x, h0, &as_params(w), d, &mut r.q, &mut r.out, Some(saved)).unwrap();
        r
    }

    /// L = sum(c_q ⊙ q) + sum(c_h ⊙ h_T): its gradient is the backward of dq = c_q, dh_last = c_h.
    fn loss(x: &[f64], h0: &[f64], w: &[Vec<f64>; 8], d: DrqnSequenceDims, cq: &[f64], ch: &[f64]) -> f64 {
        let (q, out) = forward_reference(x, h0, w, d);
        let (steps, hid) = (d.steps, d.hidden);
        let last: f64 = (0..d.rows).map(|r| (0..hid).map(|j| ch[r * hid + j] * out[(r * steps + steps - 1) * hid + j]).sum::<f64>()).sum();
        q.iter().zip(cq).map(|(a, b)| a * b).sum::<f64>() + last
    }

    #[test]
    fn forward_matches_the_equations_with_and_without_saving() {
        // 70 rows: three blocks, the last one partial (under Miri, a thousand times slower: 33
        // rows, two blocks, of smaller sequences)
        let cases: &[(usize, usize, usize, usize, usize)] =
            if cfg!(miri) { &[(33, 2, 2, 3, 2), (1, 1, 1, 1, 1)] } else { &[(70, 4, 5, 6, 3), (1, 1, 1, 1, 1), (3, 7, 24, 16, 5)] };
        for &(n, t, i, h, k) in cases {
            let d = DrqnSequenceDims::new(n, t, i, h, k).unwrap();
            let w = params(d, 11);
            let (x, h0) = (fill(n * t * i, 1, 2.0), fill(n * h, 2, 1.0));
            let (q_ref, out_ref) = forward_reference(&x, &h0, &w, d);
            let r = run_forward(&x, &h0, &w, d);
            for (a, b) in r.q.iter().zip(&q_ref).chain(r.out.iter().zip(&out_ref)) {
                assert!((a - b).abs() <= 1e-12 * (1.0 + b.abs()), "{a} vs {b} at {d:?}");
            }
            let (mut q, mut out) = (vec![0.0; n * t * k], vec![0.0; n * t * h]);
            drqn_sequence_forward(&x, &h0, &as_params(&w), d, &mut q, &mut out, None).unwrap();
            assert_eq!((q, out), (r.q, r.out), "saving must not change a bit");
        }
    }

    #[test]
    #[cfg_attr(
        miri,
        ignore = "did not finish in 75 s under Miri (a forward per finite difference); gru::tests::backward_matches_finite_differences runs the recurrence's backward there"
    )]
    fn backward_is_the_gradient_of_the_equations() {
        // central differences of the f64 reference forward, for every parameter entry, h0 and x
        // two blocks (smaller sequences under Miri)
        let d = if cfg!(miri) { DrqnSequenceDims::new(33, 2, 2, 2, 2) } else { DrqnSequenceDims::new(35, 3, 4, 3, 2) }.unwrap();
        let (n, t, i, h, k) = (d.rows, d.steps, d.inputs, d.hidden, d.actions);
        let w = params(d, 5);
        let (x, h0) = (fill(n * t * i, 1, 2.0), fill(n * h, 2, 1.0));
        let (cq, ch) = (fill(n * t * k, 3, 1.0), fill(n * h, 4, 1.0));
        let r = run_forward(&x, &h0, &w, d);
        let total: usize = d.param_sizes().iter().sum();
        let (mut dx, mut dh0, mut grads) = (vec![0.0; n * t * i], vec![0.0; n * h], vec![0.0; total]);
        drqn_sequence_backward(&cq, &ch, &x, &h0, &as_params(&w), &r.a, &r.out, &r.gates, d, Some(&mut dx), &mut dh0, &mut grads).unwrap();
        let eps = 1e-6;
        let numeric = |f: &dyn Fn(f64) -> f64| (f(eps) - f(-eps)) / (2.0 * eps);
        // under Miri, where each loss costs a thousand times more, every 3rd parameter entry
        let (every, every_h0, every_x) = if cfg!(miri) { (3, 23, 31) } else { (1, 7, 11) };
        let mut offset = 0;
        for j in 0..8 {
            for e in (0..w[j].len()).step_by(every) {
                let g = numeric(&|delta| {
                    let mut wp = w.clone();
                    wp[j][e] += delta;
                    loss(&x, &h0, &wp, d, &cq, &ch)
                });
                assert!((grads[offset + e] - g).abs() < 1e-6 * (1.0 + g.abs()), "param {j}[{e}]: {} vs {g}", grads[offset + e]);
            }
            offset += w[j].len();
        }
        for e in (0..h0.len()).step_by(every_h0) {
            let g = numeric(&|delta| {
                let mut hp = h0.clone();
                hp[e] += delta;
                loss(&x, &hp, &w, d, &cq, &ch)
            });
            assert!((dh0[e] - g).abs() < 1e-6 * (1.0 + g.abs()), "h0[{e}]: {} vs {g}", dh0[e]);
        }
        for e in (0..x.len()).step_by(every_x) {
            let g = numeric(&|delta| {
                let mut xp = x.clone();
                xp[e] += delta;
                loss(&xp, &h0, &w, d, &cq, &ch)
            });
            assert!((dx[e] - g).abs() < 1e-6 * (1.0 + g.abs()), "x[{e}]: {} vs {g}", dx[e]);
        }
    }

    #[test]
    #[cfg_attr(
        miri,
        ignore = "did not finish in 75 s under Miri; forward_matches_the_equations_with_and_without_saving runs two tasks on the pool there"
    )]
    fn same_bits_on_any_thread_count_and_without_dx() {
        // four blocks (three of smaller sequences under Miri)
        let d = if cfg!(miri) { DrqnSequenceDims::new(65, 2, 3, 4, 2) } else { DrqnSequenceDims::new(100, 5, 6, 8, 4) }.unwrap();
        let w = params(d, 9);
        let (x, h0) = (fill(d.rows * d.steps * d.inputs, 1, 2.0), fill(d.rows * d.hidden, 2, 1.0));
        let (cq, ch) = (fill(d.rows * d.steps * d.actions, 3, 1.0), fill(d.rows * d.hidden, 4, 1.0));
        let total: usize = d.param_sizes().iter().sum();
        let backward = |with_dx: bool| {
            let r = run_forward(&x, &h0, &w, d);
            let (mut dx, mut dh0, mut grads) = (vec![0.0; x.len()], vec![0.0; h0.len()], vec![0.0; total]);
            let dx_arg = if with_dx { Some(dx.as_mut_slice()) } else { None };
            drqn_sequence_backward(&cq, &ch, &x, &h0, &as_params(&w), &r.a, &r.out, &r.gates, d, dx_arg, &mut dh0, &mut grads).unwrap();
            (r.q, dx, dh0, grads)
        };
        let pooled = backward(true);
        let alone = crate::tasks::on_calling_thread(|| backward(true));
        assert!(pooled == alone, "thread count changed a bit");
        let (q, _, dh0, grads) = backward(false);
        assert!(q == pooled.0 && dh0 == pooled.2 && grads == pooled.3);
    }

    #[test]
    fn stale_scratch_from_another_batch_changes_nothing() {
        // the same batch through a thread whose scratch pool is empty and through one whose pool
        // holds another batch's buffers (crate::scratch hands them out unwiped)
        let d = if cfg!(miri) { DrqnSequenceDims::new(33, 2, 3, 4, 2) } else { DrqnSequenceDims::new(40, 4, 5, 6, 3) }.unwrap();
        let w = params(d, 21);
        let batch = |seed: u64| (fill(d.rows * d.steps * d.inputs, seed, 2.0), fill(d.rows * d.hidden, seed + 1, 1.0));
        let total: usize = d.param_sizes().iter().sum();
        let run = move |x: &[f64], h0: &[f64]| {
            let r = run_forward(x, h0, &w, d);
            let (mut dx, mut dh0, mut grads) = (vec![0.0; x.len()], vec![0.0; h0.len()], vec![0.0; total]);
            let cq = fill(d.rows * d.steps * d.actions, 3, 1.0);
            drqn_sequence_backward(&cq, h0, x, h0, &as_params(&w), &r.a, &r.out, &r.gates, d, Some(&mut dx), &mut dh0, &mut grads).unwrap();
            (r.q, dx, dh0, grads)
        };
        let ((x1, h1), (x2, h2)) = (batch(1), batch(7));
        let fresh = std::thread::scope(|s| s.spawn(|| crate::tasks::on_calling_thread(|| run(&x2, &h2))).join().unwrap());
        let reused = std::thread::scope(|s| {
            s.spawn(|| {
                crate::tasks::on_calling_thread(|| {
                    run(&x1, &h1);
                    run(&x2, &h2)
                })
            })
            .join()
            .unwrap()
        });
        assert!(fresh == reused);
    }

    #[test]
    fn empty_batches_and_wrong_sizes() {
        let d = DrqnSequenceDims::new(3, 0, 2, 3, 4).unwrap();
        let w = params(d, 1);
        let (mut dh0, mut grads) = (vec![9.0; 9], vec![9.0; d.param_sizes().iter().sum()]);
        drqn_sequence_forward::<f64>(&[], &[0.0; 9], &as_params(&w), d, &mut [], &mut [], None).unwrap();
        drqn_sequence_backward(&[], &[1.0; 9], &[], &[0.0; 9], &as_params(&w), &[], &[], &[], d, None, &mut dh0, &mut grads).unwrap();
        assert!(dh0 == vec![1.0; 9] && grads.iter().all(|&g| g == 0.0), "T = 0: dh0 = dh_last, no parameter gradient");
        assert!(DrqnSequenceDims::new(1, 1, 0, 3, 4).is_err() && DrqnSequenceDims::new(1, 1, 2, 0, 4).is_err());
        assert!(DrqnSequenceDims::new(1, 1, 2, 3, 0).is_err());
        assert!(DrqnSequenceDims::new(usize::MAX / 2, 2, 2, 3, 4).is_err());
        assert!(DrqnSequenceDims::new(0, 2, 2, usize::MAX / 8, 4).is_err()); // no rows, but (3H, H) cannot exist
        let d = DrqnSequenceDims::new(2, 3, 2, 3, 4).unwrap();
        let (x, h0) = (vec![0.0; 12], vec![0.0; 6]);
        let (mut q, mut out) = (vec![0.0; 24], vec![0.0; 18]);
        assert!(drqn_sequence_forward(&x[..11], &h0, &as_params(&w), d, &mut q, &mut out, None).is_err());
        assert!(drqn_sequence_forward(&x, &h0, &as_params(&w), d, &mut q[..23], &mut out, None).is_err());
        let names = ["fc1_weight", "fc1_bias", "weight_ih", "bias_ih", "weight_hh", "bias_hh", "fc2_weight", "fc2_bias"];
        for j in 0..8 {
            let mut bad = w.clone();
            bad[j].pop();
            let err = drqn_sequence_forward(&x, &h0, &as_params(&bad), d, &mut q, &mut out, None).unwrap_err().to_string();
            assert!(err.contains(names[j]), "{err}");
        }
        let r = run_forward(&x, &h0, &w, d);
        let mut grads = vec![0.0; d.param_sizes().iter().sum::<usize>() - 1];
        let mut dh0 = vec![0.0; 6];
        let err = drqn_sequence_backward(&q, &h0, &x, &h0, &as_params(&w), &r.a, &r.out, &r.gates, d, None, &mut dh0, &mut grads);
        assert!(err.unwrap_err().to_string().contains("grads"));
    }
}
