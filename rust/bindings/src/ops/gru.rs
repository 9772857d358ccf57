//! The GRU recurrence over whole sequences (from the input projection gi) and its BPTT.

use numpy::{Element, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use res_core_kernels::{self as kernels, Real};

use crate::convert::{expect_shape, float_pyfunction, run, slice, view, Output};
use crate::pool::worth_sharing_rows;

/// The dims of a GRU call from a sequence array `seq` (N, T, width·H), named `seq_name`, and `h0`
/// (N, H), both checked (`gi` has width 3, `dout` width 1).
fn gru_dims<T: Real + Element>(
    seq: &PyReadonlyArrayDyn<'_, T>,
    seq_name: &str,
    width: usize,
    h0: &PyReadonlyArrayDyn<'_, T>,
) -> PyResult<kernels::GruDims> {
    let (n, t, hid) = (seq.shape()[0], seq.shape()[1], h0.shape()[1]);
    // validated first: it refuses an N·T·4H that overflows, so the products below cannot
    let dims = kernels::GruDims::new(n, t, hid).map_err(|e| PyValueError::new_err(e.to_string()))?;
    expect_shape(h0, "h0", &[n, hid])?;
    expect_shape(seq, seq_name, &[n, t, width * hid])?;
    Ok(dims)
}

float_pyfunction! {
    /// The GRU recurrence forward: gi (N, T, 3H), h0 (N, H), weight_hh (3H, H), bias_hh (3H) ->
    /// (out (N, T, H), saved (N, T, 4H) if `save` else None).
    fn gru_forward<'py, T: dtype_of(gi)>(
        py: Python<'py>,
        gi: &Bound<'py, PyAny>,
        h0: &Bound<'py, PyAny>,
        weight_hh: &Bound<'py, PyAny>,
        bias_hh: &Bound<'py, PyAny>,
        save: bool,
    ) -> (Bound<'py, PyAny>, Option<Bound<'py, PyAny>>) {
        let (giv, h0v) = (view::<T>(gi, "gi", 3)?, view::<T>(h0, "h0", 2)?);
        let d = gru_dims(&giv, "gi", 3, &h0v)?;
        let (wv, bv) = (view::<T>(weight_hh, "weight_hh", 2)?, view::<T>(bias_hh, "bias_hh", 1)?);
        expect_shape(&wv, "weight_hh", &[3 * d.hidden, d.hidden])?;
        expect_shape(&bv, "bias_hh", &[3 * d.hidden])?;
        let (g, h, w, b) = (slice(&giv, "gi")?, slice(&h0v, "h0")?, slice(&wv, "weight_hh")?, slice(&bv, "bias_hh")?);
        let mut out = Output::new("gru_forward", &[d.rows, d.steps, d.hidden], T::zero())?;
        let gates = [d.rows, d.steps, kernels::gru::SAVED_PER_STEP * d.hidden];
        let mut saved = if save { Some(Output::new("gru_forward", &gates, T::zero())?) } else { None };
        run(py, worth_sharing_rows(d.rows), || kernels::gru_forward(g, h, w, b, d, &mut out, saved.as_deref_mut()))?;
        Ok((out.into_any(py)?, saved.map(|s| s.into_any(py)).transpose()?))
    }
}

float_pyfunction! {
    /// The GRU recurrence backward (BPTT): dout (N, T, H), dh_last (N, H), h0 (N, H), out (N, T, H),
    /// saved (N, T, 4H), weight_hh (3H, H) -> (dgi (N, T, 3H), dgh (N·T, 3H), dh0 (N, H)); dgh has
    /// one row per (sequence, step), the layout of the weight gradient's product dgh^T·h_prev.
    fn gru_backward<'py, T: dtype_of(dout)>(
        py: Python<'py>,
        dout: &Bound<'py, PyAny>,
        dh_last: &Bound<'py, PyAny>,
        h0: &Bound<'py, PyAny>,
        out: &Bound<'py, PyAny>,
        saved: &Bound<'py, PyAny>,
        weight_hh: &Bound<'py, PyAny>,
    ) -> (Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>) {
        let (doutv, h0v) = (view::<T>(dout, "dout", 3)?, view::<T>(h0, "h0", 2)?);
        let d = gru_dims(&doutv, "dout", 1, &h0v)?;
        let (n, t, hid) = (d.rows, d.steps, d.hidden);
        let dlv = view::<T>(dh_last, "dh_last", 2)?;
        expect_shape(&dlv, "dh_last", &[n, hid])?;
        let outv = view::<T>(out, "out", 3)?;
        expect_shape(&outv, "out", &[n, t, hid])?;
        let sv = view::<T>(saved, "saved", 3)?;
        expect_shape(&sv, "saved", &[n, t, kernels::gru::SAVED_PER_STEP * hid])?;
        let wv = view::<T>(weight_hh, "weight_hh", 2)?;
        expect_shape(&wv, "weight_hh", &[3 * hid, hid])?;
        let (go, gl, h, o, s, w) = (
            slice(&doutv, "dout")?,
            slice(&dlv, "dh_last")?,
            slice(&h0v, "h0")?,
            slice(&outv, "out")?,
            slice(&sv, "saved")?,
            slice(&wv, "weight_hh")?,
        );
        let mut dgi = Output::new("gru_backward", &[n, t, 3 * hid], T::zero())?;
        let mut dgh = Output::new("gru_backward", &[n, t, 3 * hid], T::zero())?;
        let mut dh0 = Output::new("gru_backward", &[n, hid], T::zero())?;
        run(py, worth_sharing_rows(n), || kernels::gru_backward(go, gl, h, o, s, w, d, &mut dgi, &mut dgh, &mut dh0))?;
        Ok((dgi.into_any(py)?, dgh.reshaped(&[n * t, 3 * hid]).into_any(py)?, dh0.into_any(py)?))
    }
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(gru_forward, m)?)?;
    m.add_function(wrap_pyfunction!(gru_backward, m)?)?;
    Ok(())
}
