//! The softmax-weighted value over rows of precomputed logits and values.

use numpy::PyUntypedArrayMethods;
use pyo3::prelude::*;
use res_core_kernels as kernels;

use crate::convert::{expect_shape, float_pyfunction, run, slice, view, Output};
use crate::pool::worth_sharing_states;

float_pyfunction! {
    /// Softmax-weighted values, (R). logits, values (R, M) float; mask (R, M) uint8 or None.
    #[pyo3(signature = (logits, values, beta, mask=None))]
    fn softmax_value<'py, T: dtype_of(logits)>(
        py: Python<'py>,
        logits: &Bound<'py, PyAny>,
        values: &Bound<'py, PyAny>,
        beta: f64,
        mask: Option<&Bound<'py, PyAny>>,
    ) -> Bound<'py, PyAny> {
        let l = view::<T>(logits, "logits", 2)?;
        let shape = l.shape().to_vec();
        let v = view::<T>(values, "values", 2)?;
        expect_shape(&v, "values", &shape)?;
        let m = mask.map(|m| view::<u8>(m, "mask", 2)).transpose()?;
        if let Some(m) = &m {
            expect_shape(m, "mask", &shape)?;
        }
        let (ls, vs, ms) = (slice(&l, "logits")?, slice(&v, "values")?, m.as_ref().map(|m| slice(m, "mask")).transpose()?);
        let mut out = Output::new("softmax_value", &[shape[0]], T::zero())?;
        run(py, worth_sharing_states(shape[0]), || kernels::softmax_value(ls, vs, ms, shape[0], shape[1], beta, &mut out))?;
        out.into_any(py)
    }
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(softmax_value, m)?)?;
    Ok(())
}
