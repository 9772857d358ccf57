//! Max-shifted softmax-weighted sums over the last axis (Eq. 19 with precomputed Q_tot values).

use crate::error::{beta_as, check_len, elements, KernelError, Result};
use crate::real::{simd_dispatch, softmax_mean, Real};
use crate::tasks::{self, STATES_PER_TASK};

/// The inputs every task of `softmax_value` reads.
struct SoftmaxArgs<'a, T> {
    logits: &'a [T],
    values: &'a [T],
    mask: Option<&'a [u8]>,
    width: usize,
    beta: T,
}

/// Rows `first..first + out.len()`: the two-pass max-shifted softmax of each row (vectorized
/// exps). The mask scratch is allocated once per task.
#[inline(always)]
fn softmax_task_body<T: Real>(args: &SoftmaxArgs<'_, T>, first: usize, out: &mut [T]) {
    let m = args.width;
    let mut keep = vec![true; m];
    for (i, o) in out.iter_mut().enumerate() {
        let r = first + i;
        let (lg, vs) = (&args.logits[r * m..(r + 1) * m], &args.values[r * m..(r + 1) * m]);
        if let Some(mask) = args.mask {
            for (kj, &b) in keep.iter_mut().zip(&mask[r * m..(r + 1) * m]) {
                *kj = b != 0;
            }
        }
        *o = softmax_mean(lg, args.beta, vs, &keep);
    }
}

simd_dispatch!(fn softmax_task<T>(args: &SoftmaxArgs<'_, T>, first: usize, out: &mut [T]) => softmax_task_body);

/// `out[r] = sum_j softmax(beta·logits[r, :])_j · values[r, j]` over the entries with `mask[r, j] != 0`.
///
/// Shapes: logits, values, mask (R, M) row-major; out (R). The softmax is max-shifted on the
/// logits (beta·(l - max l)), so any beta finite in T is safe, even where beta·l overflows. A row whose mask excludes every entry is an error.
pub fn softmax_value<T: Real>(
    logits: &[T],
    values: &[T],
    mask: Option<&[u8]>,
    rows: usize,
    width: usize,
    beta: f64,
    out: &mut [T],
) -> Result<()> {
    let beta = beta_as::<T>(beta)?;
    let size = elements("logits", &[rows, width])?;
    check_len("logits", logits.len(), size)?;
    check_len("values", values.len(), size)?;
    check_len("out", out.len(), rows)?;
    if let Some(m) = mask {
        check_len("mask", m.len(), size)?;
        if width > 0 {
            if let Some(row) = m.chunks_exact(width).position(|r| r.iter().all(|&x| x == 0)) {
                return Err(KernelError::EmptyRow { row });
            }
        }
    }
    if width == 0 && rows > 0 {
        return Err(KernelError::Shape("logits: the last axis is empty, its softmax is undefined".into()));
    }
    let args = SoftmaxArgs { logits, values, mask, width, beta };
    tasks::for_each_task(out, STATES_PER_TASK, |task, out| softmax_task(&args, task * STATES_PER_TASK, out));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_two_entries() {
        // beta = ln 3: weights 1/4, 3/4 on logits 0, 1 -> 0.25·10 + 0.75·20 = 17.5
        let mut out = [0.0f64];
        softmax_value(&[0.0, 1.0], &[10.0, 20.0], None, 1, 2, 3f64.ln(), &mut out).unwrap();
        assert!((out[0] - 17.5).abs() < 1e-12);
    }

    #[test]
    fn mask_and_huge_logits() {
        let mut out = [0.0f32];
        softmax_value(&[1e30, 5e3, 5e3], &[-1.0, 2.0, 4.0], Some(&[0, 1, 1]), 1, 3, 1e4, &mut out).unwrap();
        assert_eq!(out[0], 3.0);
    }

    #[test]
    fn empty_row_is_an_error() {
        let err = softmax_value(&[0.0f64; 4], &[0.0; 4], Some(&[1, 0, 0, 0]), 2, 2, 1.0, &mut [0.0; 2]).unwrap_err();
        assert_eq!(err, KernelError::EmptyRow { row: 1 });
    }

    #[test]
    fn negative_beta_is_an_error() {
        assert!(softmax_value(&[0.0f64], &[0.0], None, 1, 1, -1.0, &mut [0.0]).is_err());
    }
}
