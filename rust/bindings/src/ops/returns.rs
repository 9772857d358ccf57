//! Returns over episodes (B, T): discounted, PyMARL's TD(lambda), truncation-aware lambda.

use numpy::{Element, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use res_core_kernels::{self as kernels, Real};

use crate::convert::{expect_shape, float_pyfunction, run, slice, view, Output};
use crate::pool::worth_sharing_steps;

/// Views of equally shaped (B, T) arrays named by `names`.
fn same_shape_views<'py, T: Real + Element>(arrays: &[(&Bound<'py, PyAny>, &str)]) -> PyResult<Vec<PyReadonlyArrayDyn<'py, T>>> {
    let mut views: Vec<PyReadonlyArrayDyn<'py, T>> = Vec::with_capacity(arrays.len());
    for (obj, name) in arrays {
        let v = view::<T>(obj, name, 2)?;
        if let Some(first) = views.first() {
            expect_shape(&v, name, first.shape())?;
        }
        views.push(v);
    }
    Ok(views)
}

float_pyfunction! {
    /// Discounted returns, (B, T). rewards, mask (B, T).
    fn discounted_returns<'py, T: dtype_of(rewards)>(
        py: Python<'py>,
        rewards: &Bound<'py, PyAny>,
        mask: &Bound<'py, PyAny>,
        gamma: f64,
    ) -> Bound<'py, PyAny> {
        let v = same_shape_views::<T>(&[(rewards, "rewards"), (mask, "mask")])?;
        let (b, t) = (v[0].shape()[0], v[0].shape()[1]);
        let (r, m) = (slice(&v[0], "rewards")?, slice(&v[1], "mask")?);
        let mut out = Output::new("discounted_returns", &[b, t], T::zero())?;
        run(py, worth_sharing_steps(b * t), || kernels::discounted_returns(r, m, b, t, gamma, &mut out))?;
        out.into_any(py)
    }
}

float_pyfunction! {
    /// PyMARL TD(lambda) targets, (B, T-1, A). rewards, terminated, mask (B, T-1); target_qs (B, T, A).
    fn td_lambda_targets<'py, T: dtype_of(rewards)>(
        py: Python<'py>,
        rewards: &Bound<'py, PyAny>,
        terminated: &Bound<'py, PyAny>,
        mask: &Bound<'py, PyAny>,
        target_qs: &Bound<'py, PyAny>,
        gamma: f64,
        td_lambda: f64,
    ) -> Bound<'py, PyAny> {
        let v = same_shape_views::<T>(&[(rewards, "rewards"), (terminated, "terminated"), (mask, "mask")])?;
        let (b, steps) = (v[0].shape()[0], v[0].shape()[1]);
        let q = view::<T>(target_qs, "target_qs", 3)?;
        let width = q.shape()[2];
        expect_shape(&q, "target_qs", &[b, steps + 1, width])?;
        let (r, d, m, qs) = (slice(&v[0], "rewards")?, slice(&v[1], "terminated")?, slice(&v[2], "mask")?, slice(&q, "target_qs")?);
        // allocated before B·(T-1)·A is formed below: the allocation checked that it fits
        let mut out = Output::new("td_lambda_targets", &[b, steps, width], T::zero())?;
        run(py, worth_sharing_steps(b * steps * width), || {
            kernels::td_lambda_targets(r, d, m, qs, b, steps + 1, width, gamma, td_lambda, &mut out)
        })?;
        out.into_any(py)
    }
}

float_pyfunction! {
    /// Truncation-aware lambda-returns, (B, T). All inputs (B, T).
    fn lambda_returns<'py, T: dtype_of(rewards)>(
        py: Python<'py>,
        rewards: &Bound<'py, PyAny>,
        next_values: &Bound<'py, PyAny>,
        terminated: &Bound<'py, PyAny>,
        mask: &Bound<'py, PyAny>,
        gamma: f64,
        td_lambda: f64,
    ) -> Bound<'py, PyAny> {
        let names = [(rewards, "rewards"), (next_values, "next_values"), (terminated, "terminated"), (mask, "mask")];
        let v = same_shape_views::<T>(&names)?;
        let (b, t) = (v[0].shape()[0], v[0].shape()[1]);
        let (r, nv, d, m) = (slice(&v[0], "rewards")?, slice(&v[1], "next_values")?, slice(&v[2], "terminated")?, slice(&v[3], "mask")?);
        let mut out = Output::new("lambda_returns", &[b, t], T::zero())?;
        run(py, worth_sharing_steps(b * t), || kernels::lambda_returns(r, nv, d, m, b, t, gamma, td_lambda, &mut out))?;
        out.into_any(py)
    }
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(discounted_returns, m)?)?;
    m.add_function(wrap_pyfunction!(td_lambda_targets, m)?)?;
    m.add_function(wrap_pyfunction!(lambda_returns, m)?)?;
    Ok(())
}
