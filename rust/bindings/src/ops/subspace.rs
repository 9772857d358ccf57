//! The greedy subspace: greedy actions, the mask of counted entries, the joint actions' utilities.

use numpy::PyUntypedArrayMethods;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use res_core_kernels::{self as kernels, Dims};

use super::{agent_view, avail_view};
use crate::convert::{expect_shape, float_pyfunction, run, slice, view, Output};
use crate::pool::worth_sharing_states;

float_pyfunction! {
    /// Greedy actions, (S, n) int64. agent_qs (S, n, K) float; avail_actions (S, n, K) uint8 or None.
    #[pyo3(signature = (agent_qs, avail_actions=None))]
    fn greedy_actions<'py, T: dtype_of(agent_qs)>(
        py: Python<'py>,
        agent_qs: &Bound<'py, PyAny>,
        avail_actions: Option<&Bound<'py, PyAny>>,
    ) -> Bound<'py, PyAny> {
        let (qv, dims) = agent_view::<T>(agent_qs, "agent_qs")?;
        let av = avail_view(avail_actions, dims)?;
        let (qs, avs) = (slice(&qv, "agent_qs")?, av.as_ref().map(|a| slice(a, "avail_actions")).transpose()?);
        let mut out = Output::new("greedy_actions", &[dims.states, dims.agents], 0i64)?;
        run(py, worth_sharing_states(dims.states), || kernels::greedy_actions(qs, avs, dims, &mut out))?;
        out.into_any(py)
    }
}

/// Subspace mask, (S, n, K) bool. greedy (S, n) int64; avail_actions (S, n, K) uint8 or None.
#[pyfunction]
#[pyo3(signature = (greedy, n_actions, avail_actions=None, dedup=false))]
fn subspace_mask<'py>(
    py: Python<'py>,
    greedy: &Bound<'py, PyAny>,
    n_actions: usize,
    avail_actions: Option<&Bound<'py, PyAny>>,
    dedup: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let g = view::<i64>(greedy, "greedy", 2)?;
    let dims = Dims::new(g.shape()[0], g.shape()[1], n_actions).map_err(|e| PyValueError::new_err(format!("greedy: {e}")))?;
    let av = avail_view(avail_actions, dims)?;
    let (gs, avs) = (slice(&g, "greedy")?, av.as_ref().map(|a| slice(a, "avail_actions")).transpose()?);
    let mut out = Output::new(&format!("subspace_mask (n_actions = {n_actions})"), &[dims.states, dims.agents, dims.actions], false)?;
    run(py, worth_sharing_states(dims.states), || kernels::subspace_mask(gs, avs, dims, dedup, &mut out))?;
    out.into_any(py)
}

float_pyfunction! {
    /// Subspace utilities, (S, n, K, n). agent_qs (S, n, K); greedy (S, n) int64.
    fn subspace_utilities<'py, T: dtype_of(agent_qs)>(
        py: Python<'py>,
        agent_qs: &Bound<'py, PyAny>,
        greedy: &Bound<'py, PyAny>,
    ) -> Bound<'py, PyAny> {
        let (qv, dims) = agent_view::<T>(agent_qs, "agent_qs")?;
        let g = view::<i64>(greedy, "greedy", 2)?;
        expect_shape(&g, "greedy", &[dims.states, dims.agents])?;
        let (qs, gs) = (slice(&qv, "agent_qs")?, slice(&g, "greedy")?);
        let mut out = Output::new("subspace_utilities", &[dims.states, dims.agents, dims.actions, dims.agents], T::zero())?;
        run(py, worth_sharing_states(dims.states), || kernels::subspace_utilities(qs, gs, dims, &mut out))?;
        out.into_any(py)
    }
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(greedy_actions, m)?)?;
    m.add_function(wrap_pyfunction!(subspace_mask, m)?)?;
    m.add_function(wrap_pyfunction!(subspace_utilities, m)?)?;
    Ok(())
}
