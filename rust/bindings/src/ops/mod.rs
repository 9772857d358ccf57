//! The operators, one module per family; each registers its own functions. Shared here: the
//! checked views of the per-agent arrays of the subspace and target operators.

use numpy::{Element, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use res_core_kernels::{Dims, Real};

use crate::convert::{expect_shape, view};

pub(crate) mod drqn;
pub(crate) mod gru;
pub(crate) mod particle;
pub(crate) mod returns;
pub(crate) mod smax;
pub(crate) mod softmax;
pub(crate) mod subspace;
pub(crate) mod targets;

/// agent_qs (S, n, K) and its dims.
fn agent_view<'py, T: Real + Element>(obj: &Bound<'py, PyAny>, name: &str) -> PyResult<(PyReadonlyArrayDyn<'py, T>, Dims)> {
    let q = view::<T>(obj, name, 3)?;
    let s = q.shape().to_vec();
    let dims = Dims::new(s[0], s[1], s[2]).map_err(|e| PyValueError::new_err(format!("{name}: {e}")))?;
    Ok((q, dims))
}

/// avail_actions (S, n, K) uint8, or None.
fn avail_view<'py>(obj: Option<&Bound<'py, PyAny>>, dims: Dims) -> PyResult<Option<PyReadonlyArrayDyn<'py, u8>>> {
    obj.map(|o| {
        let a = view::<u8>(o, "avail_actions", 3)?;
        expect_shape(&a, "avail_actions", &[dims.states, dims.agents, dims.actions])?;
        Ok(a)
    })
    .transpose()
}
