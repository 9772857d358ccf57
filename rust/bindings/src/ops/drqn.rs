//! PyMARL's DRQN agent (fc -> relu -> GRU cell -> fc): one acting step, and whole sequences
//! forward and backward.

use numpy::{Element, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PySlice, PyTuple};
use res_core_kernels::{self as kernels, Real};

use crate::convert::{expect_shape, float_pyfunction, run, slice, view, Output};
use crate::pool::worth_sharing_rows;

/// The parameters of `drqn_step`, in argument order, with their numbers of dimensions.
const DRQN_PARAMS: [(&str, usize); 8] = [
    ("fc1_weight", 2),
    ("fc1_bias", 1),
    ("weight_ih", 2),
    ("bias_ih", 1),
    ("weight_hh", 2),
    ("bias_hh", 1),
    ("fc2_weight", 2),
    ("fc2_bias", 1),
];

/// Views of the eight DRQN parameters, a function's `*params` in `DRQN_PARAMS` order, each
/// checked for its ndim, and K (fc2_weight's rows). Their shapes are checked by
/// [`drqn_param_slices`] once the dims are known.
fn drqn_param_views<'py, T: Real + Element>(params: &Bound<'py, PyTuple>) -> PyResult<(Vec<PyReadonlyArrayDyn<'py, T>>, usize)> {
    if params.len() != DRQN_PARAMS.len() {
        let names: Vec<&str> = DRQN_PARAMS.iter().map(|(name, _)| *name).collect();
        return Err(PyTypeError::new_err(format!(
            "expected the {} DRQN parameters ({}), got {} arrays",
            DRQN_PARAMS.len(),
            names.join(", "),
            params.len()
        )));
    }
    let pv: Vec<PyReadonlyArrayDyn<'py, T>> =
        params.iter().zip(DRQN_PARAMS).map(|(p, (name, ndim))| view::<T>(&p, name, ndim)).collect::<PyResult<_>>()?;
    let k = pv[6].shape()[0];
    Ok((pv, k))
}

/// The parameters' slices, once each view has the shape of I inputs, H hidden units, K actions
/// (the dims struct that validated i, h, k was built first, so 3H cannot overflow).
fn drqn_param_slices<'a, T: Real + Element>(
    pv: &'a [PyReadonlyArrayDyn<'_, T>],
    i: usize,
    h: usize,
    k: usize,
) -> PyResult<kernels::DrqnParams<'a, T>> {
    let shapes: [&[usize]; 8] = [&[h, i], &[h], &[3 * h, h], &[3 * h], &[3 * h, h], &[3 * h], &[k, h], &[k]];
    for ((p, (name, _)), shape) in pv.iter().zip(DRQN_PARAMS).zip(shapes) {
        expect_shape(p, name, shape)?;
    }
    let s: Vec<&[T]> = pv.iter().zip(DRQN_PARAMS).map(|(p, (name, _))| slice(p, name)).collect::<PyResult<_>>()?;
    Ok(kernels::DrqnParams::from_slices([s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7]]))
}

float_pyfunction! {
    /// One DRQN step (fc -> relu -> GRU cell -> fc): inputs (M, I), hidden (M, H), then the eight
    /// parameters fc1_weight (H, I), fc1_bias (H), weight_ih (3H, H), bias_ih (3H), weight_hh (3H, H),
    /// bias_hh (3H), fc2_weight (K, H), fc2_bias (K) -> (q (M, K), next hidden (M, H)).
    #[pyo3(signature = (inputs, hidden, *params))]
    fn drqn_step<'py, T: dtype_of(inputs)>(
        py: Python<'py>,
        inputs: &Bound<'py, PyAny>,
        hidden: &Bound<'py, PyAny>,
        params: &Bound<'py, PyTuple>,
    ) -> (Bound<'py, PyAny>, Bound<'py, PyAny>) {
        let (xv, hv) = (view::<T>(inputs, "inputs", 2)?, view::<T>(hidden, "hidden", 2)?);
        let (m, i, h) = (xv.shape()[0], xv.shape()[1], hv.shape()[1]);
        let (pv, k) = drqn_param_views::<T>(params)?;
        let d = kernels::DrqnDims::new(m, i, h, k).map_err(|e| PyValueError::new_err(e.to_string()))?;
        expect_shape(&hv, "hidden", &[m, h])?;
        let p = drqn_param_slices(&pv, i, h, k)?;
        let (x, h0) = (slice(&xv, "inputs")?, slice(&hv, "hidden")?);
        let mut q = Output::new("drqn_step", &[m, k], T::zero())?;
        let mut h_next = Output::new("drqn_step", &[m, h], T::zero())?;
        run(py, false, || kernels::drqn_step(x, h0, &p, d, &mut q, &mut h_next))?;
        Ok((q.into_any(py)?, h_next.into_any(py)?))
    }
}

/// The dims of a sequence call from `inputs` (N, T, I), `h0` (N, H) and K, with h0's shape checked.
fn drqn_sequence_dims<T: Real + Element>(
    xv: &PyReadonlyArrayDyn<'_, T>,
    hv: &PyReadonlyArrayDyn<'_, T>,
    k: usize,
) -> PyResult<kernels::DrqnSequenceDims> {
    let (n, t, i, h) = (xv.shape()[0], xv.shape()[1], xv.shape()[2], hv.shape()[1]);
    let d = kernels::DrqnSequenceDims::new(n, t, i, h, k).map_err(|e| PyValueError::new_err(e.to_string()))?;
    expect_shape(hv, "h0", &[n, h])?;
    Ok(d)
}

/// (q, out, saved activations, saved gates) of `drqn_sequence_forward`.
type SequenceForward<'py> = (Bound<'py, PyAny>, Bound<'py, PyAny>, Option<Bound<'py, PyAny>>, Option<Bound<'py, PyAny>>);

float_pyfunction! {
    /// The DRQN over whole sequences: inputs (N, T, I), h0 (N, H), the eight parameters as for
    /// `drqn_step`, keyword `save` -> (q (N, T, K), out (N, T, H) = h_1..h_T, and if `save` the
    /// activations (N, T, H) and gates (N, T, 4H) the backward needs, else None).
    #[pyo3(signature = (inputs, h0, *params, save))]
    fn drqn_sequence_forward<'py, T: dtype_of(inputs)>(
        py: Python<'py>,
        inputs: &Bound<'py, PyAny>,
        h0: &Bound<'py, PyAny>,
        params: &Bound<'py, PyTuple>,
        save: bool,
    ) -> SequenceForward<'py> {
        let (xv, hv) = (view::<T>(inputs, "inputs", 3)?, view::<T>(h0, "h0", 2)?);
        let (pv, k) = drqn_param_views::<T>(params)?;
        let d = drqn_sequence_dims(&xv, &hv, k)?;
        let (n, t, i, h) = (d.rows, d.steps, d.inputs, d.hidden);
        let p = drqn_param_slices(&pv, i, h, k)?;
        let (x, h0) = (slice(&xv, "inputs")?, slice(&hv, "h0")?);
        let what = "drqn_sequence_forward";
        let mut q = Output::new(what, &[n, t, k], T::zero())?;
        let mut out = Output::new(what, &[n, t, h], T::zero())?;
        let mut saved = if save {
            Some((Output::new(what, &[n, t, h], T::zero())?, Output::new(what, &[n, t, kernels::gru::SAVED_PER_STEP * h], T::zero())?))
        } else {
            None
        };
        run(py, worth_sharing_rows(n), || {
            let s = saved.as_mut().map(|(a, g)| kernels::DrqnSaved { activations: a, gates: g });
            kernels::drqn_sequence_forward(x, h0, &p, d, &mut q, &mut out, s)
        })?;
        let (a, g) = match saved {
            Some((a, g)) => (Some(a.into_any(py)?), Some(g.into_any(py)?)),
            None => (None, None),
        };
        Ok((q.into_any(py)?, out.into_any(py)?, a, g))
    }
}

/// The eight parameter gradients, concatenated in `grads` as the kernel writes them, as a tuple of
/// arrays shaped as the parameters `pv`: views of the one buffer, so nothing is copied.
fn param_grads<'py, T: Element>(py: Python<'py>, grads: Output<T>, pv: &[PyReadonlyArrayDyn<'_, T>]) -> PyResult<Bound<'py, PyTuple>> {
    let flat = grads.into_array(py)?;
    let mut start = 0usize;
    let mut parts = Vec::with_capacity(pv.len());
    for p in pv {
        // the buffer holds every parameter's elements, so the offsets fit in isize
        let stop = start + p.len();
        let part = flat.get_item(PySlice::new(py, start as isize, stop as isize, 1))?.cast_into::<PyArrayDyn<T>>()?;
        parts.push(part.reshape(p.shape())?);
        start = stop;
    }
    PyTuple::new(py, parts)
}

/// (dx or None, dh0, the eight parameter gradients) of `drqn_sequence_backward`.
type SequenceBackward<'py> = (Option<Bound<'py, PyAny>>, Bound<'py, PyAny>, Bound<'py, PyTuple>);

float_pyfunction! {
    /// The backward of `drqn_sequence_forward`: dq (N, T, K), dh_last (N, H), the forward's inputs,
    /// h0 and parameters, keywords `activations`, `out`, `gates` (what the forward saved) and
    /// `input_grad` -> (dx (N, T, I) if `input_grad` else None, dh0 (N, H), the eight parameter
    /// gradients as a tuple in the parameters' order, each of its parameter's shape).
    #[pyo3(signature = (dq, dh_last, inputs, h0, *params, activations, out, gates, input_grad))]
    fn drqn_sequence_backward<'py, T: dtype_of(dq)>(
        py: Python<'py>,
        dq: &Bound<'py, PyAny>,
        dh_last: &Bound<'py, PyAny>,
        inputs: &Bound<'py, PyAny>,
        h0: &Bound<'py, PyAny>,
        params: &Bound<'py, PyTuple>,
        activations: &Bound<'py, PyAny>,
        out: &Bound<'py, PyAny>,
        gates: &Bound<'py, PyAny>,
        input_grad: bool,
    ) -> SequenceBackward<'py> {
        let (xv, hv) = (view::<T>(inputs, "inputs", 3)?, view::<T>(h0, "h0", 2)?);
        let (pv, k) = drqn_param_views::<T>(params)?;
        let d = drqn_sequence_dims(&xv, &hv, k)?;
        let (n, t, i, h) = (d.rows, d.steps, d.inputs, d.hidden);
        let p = drqn_param_slices(&pv, i, h, k)?;
        let (dqv, dlv) = (view::<T>(dq, "dq", 3)?, view::<T>(dh_last, "dh_last", 2)?);
        expect_shape(&dqv, "dq", &[n, t, k])?;
        expect_shape(&dlv, "dh_last", &[n, h])?;
        let names = ["activations", "out", "gates"];
        let widths = [h, h, kernels::gru::SAVED_PER_STEP * h];
        let saved = [activations, out, gates];
        let sv: Vec<PyReadonlyArrayDyn<'py, T>> = saved.iter().zip(names).map(|(a, name)| view::<T>(a, name, 3)).collect::<PyResult<_>>()?;
        for ((a, name), width) in sv.iter().zip(names).zip(widths) {
            expect_shape(a, name, &[n, t, width])?;
        }
        let (x, h0) = (slice(&xv, "inputs")?, slice(&hv, "h0")?);
        let (g_q, g_last) = (slice(&dqv, "dq")?, slice(&dlv, "dh_last")?);
        let (a, o, g) = (slice(&sv[0], names[0])?, slice(&sv[1], names[1])?, slice(&sv[2], names[2])?);
        let what = "drqn_sequence_backward";
        let mut dx = if input_grad { Some(Output::new(what, &[n, t, i], T::zero())?) } else { None };
        let mut dh0 = Output::new(what, &[n, h], T::zero())?;
        let mut grads = Output::new(what, &[d.param_sizes().iter().sum()], T::zero())?;
        run(py, worth_sharing_rows(n), || {
            kernels::drqn_sequence_backward(g_q, g_last, x, h0, &p, a, o, g, d, dx.as_deref_mut(), &mut dh0, &mut grads)
        })?;
        let dx = dx.map(|v| v.into_any(py)).transpose()?;
        Ok((dx, dh0.into_any(py)?, param_grads(py, grads, &pv)?))
    }
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(drqn_step, m)?)?;
    m.add_function(wrap_pyfunction!(drqn_sequence_forward, m)?)?;
    m.add_function(wrap_pyfunction!(drqn_sequence_backward, m)?)?;
    Ok(())
}
