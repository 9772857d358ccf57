//! One acting step of PyMARL's DRQN agent (`RNNAgent`: fc -> ReLU -> GRU cell -> fc) for a
//! batch of agents, in one call.
//!
//! ```text
//! a    = relu(x·W_1^T + b_1)                 (M, H)
//! gi   = a·W_ih^T + b_ih                      (M, 3H)
//! h'   = GRU cell(gi, h)                      (M, H)   (the equations of `crate::gru`)
//! q    = h'·W_2^T + b_2                       (M, K)
//! ```
//!
//! Rollouts take one such step per environment step for a few dozen agents (N environments x n
//! agents), where the torch path pays ~10 operator calls of fixed overhead each for ~1 MFLOP of
//! work. The step runs on the calling thread: four sequential faer products and the gate loop.
//!
//! Layout (row-major): `x` (M, I), `h` (M, H); weights as PyTorch stores them, `fc1_weight`
//! (H, I), `weight_ih` (3H, H), `weight_hh` (3H, H), `fc2_weight` (K, H), biases (H), (3H),
//! (3H), (K).

use faer::{Accum, MatRef};

use crate::error::{try_filled, KernelError, Result};
use crate::gru::{check_shape, gates_row, product};
use crate::real::{simd_dispatch, Real};

/// Sizes of one DRQN step: M rows (agents), I inputs, H hidden units, K actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DrqnDims {
    pub rows: usize,
    pub inputs: usize,
    pub hidden: usize,
    pub actions: usize,
}

impl DrqnDims {
    pub fn new(rows: usize, inputs: usize, hidden: usize, actions: usize) -> Result<Self> {
        if inputs == 0 || hidden == 0 || actions == 0 {
            return Err(KernelError::Shape(format!(
                "the input, hidden and action sizes must be at least 1, got I = {inputs}, H = {hidden}, K = {actions}"
            )));
        }
        // every buffer, (M, I), (M, 3H), (M, K), (3H, H), (H, I) and (K, H), must be indexable:
        // the products of sizes the kernel and the bindings form are then free of overflow
        let buffers = hidden.checked_mul(3).and_then(|h3| {
            Some([
                rows.checked_mul(inputs)?,
                rows.checked_mul(h3)?,
                rows.checked_mul(actions)?,
                h3.checked_mul(hidden)?,
                hidden.checked_mul(inputs)?,
                actions.checked_mul(hidden)?,
            ])
        });
        if buffers.is_none_or(|b| b.iter().any(|&n| n > isize::MAX as usize)) {
            return Err(KernelError::Value(format!("M = {rows}, I = {inputs}, H = {hidden}, K = {actions} overflow the address space")));
        }
        Ok(Self { rows, inputs, hidden, actions })
    }

    /// These sizes through [`DrqnDims::new`]'s checks (the fields are public: a caller can skip
    /// them, and the kernel checks again before it indexes).
    pub fn checked(self) -> Result<Self> {
        Self::new(self.rows, self.inputs, self.hidden, self.actions)
    }
}

/// The agent network's parameters, as PyTorch stores them (row-major).
#[derive(Clone, Copy, Debug)]
pub struct DrqnParams<'a, T> {
    pub fc1_weight: &'a [T],
    pub fc1_bias: &'a [T],
    pub weight_ih: &'a [T],
    pub bias_ih: &'a [T],
    pub weight_hh: &'a [T],
    pub bias_hh: &'a [T],
    pub fc2_weight: &'a [T],
    pub fc2_bias: &'a [T],
}

impl<'a, T> DrqnParams<'a, T> {
    /// From the eight buffers in the order of the fields (fc1 weight, fc1 bias, W_ih, b_ih, W_hh,
    /// b_hh, fc2 weight, fc2 bias).
    pub fn from_slices(w: [&'a [T]; 8]) -> Self {
        let [fc1_weight, fc1_bias, weight_ih, bias_ih, weight_hh, bias_hh, fc2_weight, fc2_bias] = w;
        Self { fc1_weight, fc1_bias, weight_ih, bias_ih, weight_hh, bias_hh, fc2_weight, fc2_bias }
    }

    fn check(&self, d: DrqnDims) -> Result<()> {
        self.check_sizes(d.inputs, d.hidden, d.actions)
    }

    /// Every buffer holds the elements of its shape for I inputs, H hidden units, K actions.
    pub(crate) fn check_sizes(&self, i: usize, h: usize, k: usize) -> Result<()> {
        check_shape("fc1_weight", self.fc1_weight.len(), &[h, i])?;
        check_shape("fc1_bias", self.fc1_bias.len(), &[h])?;
        check_shape("weight_ih", self.weight_ih.len(), &[3 * h, h])?;
        check_shape("bias_ih", self.bias_ih.len(), &[3 * h])?;
        check_shape("weight_hh", self.weight_hh.len(), &[3 * h, h])?;
        check_shape("bias_hh", self.bias_hh.len(), &[3 * h])?;
        check_shape("fc2_weight", self.fc2_weight.len(), &[k, h])?;
        check_shape("fc2_bias", self.fc2_bias.len(), &[k])
    }
}

/// `dst` (m, c) += `bias` (c) on every row.
#[inline(always)]
pub(crate) fn add_bias<T: Real>(dst: &mut [T], bias: &[T]) {
    for row in dst.chunks_exact_mut(bias.len()) {
        for (v, &b) in row.iter_mut().zip(bias) {
            *v += b;
        }
    }
}

/// `dst` (m, c) = relu(`dst` + `bias` (c)) on every row; NaN stays NaN, as in torch.
#[inline(always)]
pub(crate) fn add_bias_relu<T: Real>(dst: &mut [T], bias: &[T]) {
    for row in dst.chunks_exact_mut(bias.len()) {
        for (v, &b) in row.iter_mut().zip(bias) {
            let z = *v + b;
            *v = if z < T::zero() { T::zero() } else { z };
        }
    }
}

struct Scratch<T> {
    a: Vec<T>,
    gi: Vec<T>,
    gh: Vec<T>,
}

#[inline(always)]
fn step_body<T: Real>(x: &[T], h: &[T], p: &DrqnParams<'_, T>, d: DrqnDims, s: &mut Scratch<T>, q: &mut [T], h_next: &mut [T]) {
    let DrqnDims { rows: m, inputs, hidden: hid, actions } = d;
    let w1_t = MatRef::from_row_major_slice(p.fc1_weight, hid, inputs).transpose(); // (I, H)
    product(&mut s.a, Accum::Replace, x, w1_t, m); // (M, H)
    add_bias_relu(&mut s.a, p.fc1_bias);
    let w_ih_t = MatRef::from_row_major_slice(p.weight_ih, 3 * hid, hid).transpose(); // (H, 3H)
    product(&mut s.gi, Accum::Replace, &s.a, w_ih_t, m); // (M, 3H)
    add_bias(&mut s.gi, p.bias_ih);
    let w_hh_t = MatRef::from_row_major_slice(p.weight_hh, 3 * hid, hid).transpose(); // (H, 3H)
    product(&mut s.gh, Accum::Replace, h, w_hh_t, m); // (M, 3H), without b_hh (gates_row adds it)
    h_next.copy_from_slice(&h[..m * hid]);
    for i in 0..m {
        let gate = i * 3 * hid..(i + 1) * 3 * hid;
        gates_row(&s.gi[gate.clone()], &s.gh[gate], p.bias_hh, &mut h_next[i * hid..(i + 1) * hid], None);
    }
    let w2_t = MatRef::from_row_major_slice(p.fc2_weight, actions, hid).transpose(); // (H, K)
    product(q, Accum::Replace, h_next, w2_t, m); // (M, K)
    add_bias(q, p.fc2_bias);
}

simd_dispatch!(fn step<T>(x: &[T], h: &[T], p: &DrqnParams<'_, T>, d: DrqnDims, s: &mut Scratch<T>, q: &mut [T], h_next: &mut [T]) => step_body);

/// One DRQN step (equations in the module docs): `x` (M, I), `h` (M, H) -> `q` (M, K) and
/// `h_next` (M, H), on the calling thread.
pub fn drqn_step<T: Real>(x: &[T], h: &[T], p: &DrqnParams<'_, T>, d: DrqnDims, q: &mut [T], h_next: &mut [T]) -> Result<()> {
    let d = d.checked()?;
    let DrqnDims { rows: m, inputs, hidden: hid, actions } = d;
    check_shape("inputs", x.len(), &[m, inputs])?;
    check_shape("hidden", h.len(), &[m, hid])?;
    p.check(d)?;
    check_shape("q", q.len(), &[m, actions])?;
    check_shape("h_next", h_next.len(), &[m, hid])?;
    if m == 0 {
        return Ok(());
    }
    let mut scratch = Scratch {
        a: try_filled("drqn_step", m * hid, T::zero())?,
        gi: try_filled("drqn_step", m * 3 * hid, T::zero())?,
        gh: try_filled("drqn_step", m * 3 * hid, T::zero())?,
    };
    step(x, h, p, d, &mut scratch, q, h_next);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gru::tests::fill;

    /// The network written per element: dot products in f64, the GRU cell as in Cho et al.
    fn reference(x: &[f64], h: &[f64], w: &[Vec<f64>; 8], d: DrqnDims) -> (Vec<f64>, Vec<f64>) {
        let DrqnDims { rows: m, inputs: ni, hidden: nh, actions: nk } = d;
        let [w1, b1, wih, bih, whh, bhh, w2, b2] = w;
        let dot = |w: &[f64], v: &[f64]| w.iter().zip(v).map(|(a, b)| a * b).sum::<f64>();
        let sig = |v: f64| 1.0 / (1.0 + (-v).exp());
        let (mut q, mut hn) = (vec![0.0; m * nk], vec![0.0; m * nh]);
        for r in 0..m {
            let xr = &x[r * ni..(r + 1) * ni];
            let hr = &h[r * nh..(r + 1) * nh];
            let a: Vec<f64> = (0..nh).map(|j| (dot(&w1[j * ni..(j + 1) * ni], xr) + b1[j]).max(0.0)).collect();
            let gi: Vec<f64> = (0..3 * nh).map(|j| dot(&wih[j * nh..(j + 1) * nh], &a) + bih[j]).collect();
            let gh: Vec<f64> = (0..3 * nh).map(|j| dot(&whh[j * nh..(j + 1) * nh], hr) + bhh[j]).collect();
            for j in 0..nh {
                let rg = sig(gi[j] + gh[j]);
                let z = sig(gi[nh + j] + gh[nh + j]);
                let n = (gi[2 * nh + j] + rg * gh[2 * nh + j]).tanh();
                hn[r * nh + j] = (1.0 - z) * n + z * hr[j];
            }
            for k in 0..nk {
                q[r * nk + k] = dot(&w2[k * nh..(k + 1) * nh], &hn[r * nh..(r + 1) * nh]) + b2[k];
            }
        }
        (q, hn)
    }

    fn params(d: DrqnDims, seed: u64) -> [Vec<f64>; 8] {
        let DrqnDims { inputs: i, hidden: h, actions: k, .. } = d;
        let sizes = [h * i, h, 3 * h * h, 3 * h, 3 * h * h, 3 * h, k * h, k];
        std::array::from_fn(|j| fill(sizes[j], seed + j as u64, 0.5))
    }

    fn as_params<T>(w: &[Vec<T>; 8]) -> DrqnParams<'_, T> {
        DrqnParams::from_slices(std::array::from_fn(|j| w[j].as_slice()))
    }

    #[test]
    fn matches_the_equations_in_f64_and_f32() {
        // under Miri (a thousand times slower) only the small shapes
        let cases: &[(usize, usize, usize, usize)] =
            if cfg!(miri) { &[(1, 1, 1, 1), (7, 3, 9, 4)] } else { &[(1, 1, 1, 1), (24, 24, 64, 5), (7, 3, 9, 4), (70, 40, 16, 13)] };
        for &(m, i, h, k) in cases {
            let d = DrqnDims::new(m, i, h, k).unwrap();
            let w = params(d, 3);
            let (x, h0) = (fill(m * i, 1, 2.0), fill(m * h, 2, 1.0));
            let (q_ref, h_ref) = reference(&x, &h0, &w, d);
            let (mut q, mut hn) = (vec![0.0; m * k], vec![0.0; m * h]);
            drqn_step(&x, &h0, &as_params(&w), d, &mut q, &mut hn).unwrap();
            for (a, b) in q.iter().zip(&q_ref).chain(hn.iter().zip(&h_ref)) {
                assert!((a - b).abs() <= 1e-12 * (1.0 + b.abs()), "f64 {a} vs {b} at {d:?}");
            }
            let w32: [Vec<f32>; 8] = std::array::from_fn(|j| w[j].iter().map(|&v| v as f32).collect());
            let x32: Vec<f32> = x.iter().map(|&v| v as f32).collect();
            let h32: Vec<f32> = h0.iter().map(|&v| v as f32).collect();
            let (mut q32, mut hn32) = (vec![0f32; m * k], vec![0f32; m * h]);
            drqn_step(&x32, &h32, &as_params(&w32), d, &mut q32, &mut hn32).unwrap();
            for (a, b) in q32.iter().zip(&q_ref).chain(hn32.iter().zip(&h_ref)) {
                assert!((*a as f64 - b).abs() <= 2e-5 * (1.0 + b.abs()) * (h as f64).sqrt(), "f32 {a} vs {b} at {d:?}");
            }
        }
    }

    #[test]
    fn a_hand_computed_step() {
        // I = H = K = 1: a = relu(2·1 - 0.5) = 1.5; gi = 1.5·[1, 0, 2] + 0 = [1.5, 0, 3];
        // gh = 0 (h = 0) + b_hh [0.5, 0, 1]; r = sigmoid(2), z = sigmoid(0) = 0.5,
        // n = tanh(3 + r·1), h' = 0.5·n; q = 3·h' + 1
        let w: [Vec<f64>; 8] =
            [vec![2.0], vec![-0.5], vec![1.0, 0.0, 2.0], vec![0.0; 3], vec![0.0; 3], vec![0.5, 0.0, 1.0], vec![3.0], vec![1.0]];
        let d = DrqnDims::new(1, 1, 1, 1).unwrap();
        let (mut q, mut hn) = (vec![0.0], vec![0.0]);
        drqn_step(&[1.0], &[0.0], &as_params(&w), d, &mut q, &mut hn).unwrap();
        let r = 1.0 / (1.0 + (-2.0f64).exp());
        let h_expected = 0.5 * (3.0 + r).tanh();
        assert!((hn[0] - h_expected).abs() < 1e-15);
        assert!((q[0] - (3.0 * h_expected + 1.0)).abs() < 1e-14);
    }

    #[test]
    fn empty_and_wrong_sizes() {
        let d = DrqnDims::new(0, 2, 3, 4).unwrap();
        let w = params(d, 1);
        drqn_step::<f64>(&[], &[], &as_params(&w), d, &mut [], &mut []).unwrap();
        assert!(DrqnDims::new(1, 0, 3, 4).is_err() && DrqnDims::new(1, 2, 0, 4).is_err() && DrqnDims::new(1, 2, 3, 0).is_err());
        assert!(DrqnDims::new(usize::MAX / 2, 2, 3, 4).is_err());
        assert!(DrqnDims::new(0, 2, usize::MAX / 2, 4).is_err()); // no rows, but 3H overflows
        let d = DrqnDims::new(2, 2, 3, 4).unwrap();
        let (x, h) = (vec![0.0; 4], vec![0.0; 6]);
        let (mut q, mut hn) = (vec![0.0; 8], vec![0.0; 6]);
        assert!(drqn_step(&x[..3], &h, &as_params(&w), d, &mut q, &mut hn).is_err());
        assert!(drqn_step(&x, &h[..5], &as_params(&w), d, &mut q, &mut hn).is_err());
        assert!(drqn_step(&x, &h, &as_params(&w), d, &mut q[..7], &mut hn).is_err());
        for j in 0..8 {
            let mut bad = w.clone();
            bad[j].pop();
            let err = drqn_step(&x, &h, &as_params(&bad), d, &mut q, &mut hn).unwrap_err().to_string();
            let names = ["fc1_weight", "fc1_bias", "weight_ih", "bias_ih", "weight_hh", "bias_hh", "fc2_weight", "fc2_bias"];
            assert!(err.contains(names[j]), "{err}");
        }
    }
}
