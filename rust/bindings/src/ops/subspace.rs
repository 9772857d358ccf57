//! The greedy subspace: greedy actions, the mask of counted entries, the joint actions' utilities.

use numpy::{Element, PyArray1, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use res_core_kernels::{self as kernels, Dims, Real};

use super::{agent_view, avail_view};
use crate::convert::{by_dtype, expect_shape, output, run, slice, view};
use crate::pool::worth_sharing_states;

fn greedy_actions_impl<'py, T: Real + Element>(
    py: Python<'py>,
    q: &Bound<'py, PyAny>,
    avail: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyArray1<i64>>> {
    let (qv, dims) = agent_view::<T>(q, "agent_qs")?;
    let av = avail_view(avail, dims)?;
    let (qs, avs) = (slice(&qv, "agent_qs")?, av.as_ref().map(|a| slice(a, "avail_actions")).transpose()?);
    let mut out = output("greedy_actions", &[dims.states, dims.agents], 0i64)?;
    run(py, worth_sharing_states(dims.states), || kernels::greedy_actions(qs, avs, dims, &mut out))?;
    Ok(PyArray1::from_vec(py, out))
}

/// Greedy actions, flat (S·n) int64. agent_qs (S, n, K) float; avail_actions (S, n, K) uint8 or None.
#[pyfunction]
#[pyo3(signature = (agent_qs, avail_actions=None))]
fn greedy_actions<'py>(
    py: Python<'py>,
    agent_qs: &Bound<'py, PyAny>,
    avail_actions: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    by_dtype!(agent_qs, "agent_qs", greedy_actions_impl(py, agent_qs, avail_actions))
}

fn greedy_view<'py>(greedy: &Bound<'py, PyAny>) -> PyResult<PyReadonlyArrayDyn<'py, i64>> {
    view::<i64>(greedy, "greedy", 2)
}

/// Subspace mask, flat (S·n·K) bool. greedy (S, n) int64; avail_actions (S, n, K) uint8 or None.
#[pyfunction]
#[pyo3(signature = (greedy, n_actions, avail_actions=None, dedup=false))]
fn subspace_mask<'py>(
    py: Python<'py>,
    greedy: &Bound<'py, PyAny>,
    n_actions: usize,
    avail_actions: Option<&Bound<'py, PyAny>>,
    dedup: bool,
) -> PyResult<Bound<'py, PyArray1<bool>>> {
    let g = greedy_view(greedy)?;
    let dims = Dims::new(g.shape()[0], g.shape()[1], n_actions).map_err(|e| PyValueError::new_err(format!("greedy: {e}")))?;
    let av = avail_view(avail_actions, dims)?;
    let (gs, avs) = (slice(&g, "greedy")?, av.as_ref().map(|a| slice(a, "avail_actions")).transpose()?);
    let mut out = output(&format!("subspace_mask (n_actions = {n_actions})"), &[dims.states, dims.agents, dims.actions], false)?;
    run(py, worth_sharing_states(dims.states), || kernels::subspace_mask(gs, avs, dims, dedup, &mut out))?;
    Ok(PyArray1::from_vec(py, out))
}

fn subspace_utilities_impl<'py, T: Real + Element>(
    py: Python<'py>,
    q: &Bound<'py, PyAny>,
    greedy: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray1<T>>> {
    let (qv, dims) = agent_view::<T>(q, "agent_qs")?;
    let g = greedy_view(greedy)?;
    expect_shape(&g, "greedy", &[dims.states, dims.agents])?;
    let (qs, gs) = (slice(&qv, "agent_qs")?, slice(&g, "greedy")?);
    let mut out = output("subspace_utilities", &[dims.states, dims.agents, dims.actions, dims.agents], T::zero())?;
    run(py, worth_sharing_states(dims.states), || kernels::subspace_utilities(qs, gs, dims, &mut out))?;
    Ok(PyArray1::from_vec(py, out))
}

/// Subspace utilities, flat (S·n·K·n). agent_qs (S, n, K); greedy (S, n) int64.
#[pyfunction]
fn subspace_utilities<'py>(py: Python<'py>, agent_qs: &Bound<'py, PyAny>, greedy: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
    by_dtype!(agent_qs, "agent_qs", subspace_utilities_impl(py, agent_qs, greedy))
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(greedy_actions, m)?)?;
    m.add_function(wrap_pyfunction!(subspace_mask, m)?)?;
    m.add_function(wrap_pyfunction!(subspace_utilities, m)?)?;
    Ok(())
}
