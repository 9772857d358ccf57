//! The fused RES targets: QMIX and VDN over the greedy subspace, and the full joint action space.

use numpy::{Element, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use res_core_kernels::{self as kernels, Dims, Real};

use super::{agent_view, avail_view};
use crate::convert::{expect_shape, float_pyfunction, run, slice, view, Output};
use crate::pool::worth_sharing_states;

/// The four QMIX weight arrays of `mix` (a tuple (w1, b1, w2, b2)), checked against `dims`.
struct MixViews<'py, T: Element> {
    w1: PyReadonlyArrayDyn<'py, T>,
    b1: PyReadonlyArrayDyn<'py, T>,
    w2: PyReadonlyArrayDyn<'py, T>,
    b2: PyReadonlyArrayDyn<'py, T>,
    embed: usize,
}

impl<'py, T: Real + Element> MixViews<'py, T> {
    fn new(mix: &Bound<'py, PyAny>, name: &str, dims: Dims) -> PyResult<Self> {
        let part = |i: usize| mix.get_item(i).map_err(|_| PyTypeError::new_err(format!("{name}: expected a tuple (w1, b1, w2, b2)")));
        let w1 = view::<T>(&part(0)?, &format!("{name}.w1"), 3)?;
        let embed = w1.shape()[2];
        expect_shape(&w1, &format!("{name}.w1"), &[dims.states, dims.agents, embed])?;
        let b1 = view::<T>(&part(1)?, &format!("{name}.b1"), 2)?;
        expect_shape(&b1, &format!("{name}.b1"), &[dims.states, embed])?;
        let w2 = view::<T>(&part(2)?, &format!("{name}.w2"), 2)?;
        expect_shape(&w2, &format!("{name}.w2"), &[dims.states, embed])?;
        let b2 = view::<T>(&part(3)?, &format!("{name}.b2"), 1)?;
        expect_shape(&b2, &format!("{name}.b2"), &[dims.states])?;
        Ok(Self { w1, b1, w2, b2, embed })
    }

    fn weights(&self) -> PyResult<kernels::QMixWeights<'_, T>> {
        Ok(kernels::QMixWeights {
            w1: slice(&self.w1, "w1")?,
            b1: slice(&self.b1, "b1")?,
            w2: slice(&self.w2, "w2")?,
            b2: slice(&self.b2, "b2")?,
            embed: self.embed,
        })
    }
}

/// target_agent_qs, checked to have agent_qs' shape.
fn target_view<'py, T: Real + Element>(obj: &Bound<'py, PyAny>, q: &PyReadonlyArrayDyn<'_, T>) -> PyResult<PyReadonlyArrayDyn<'py, T>> {
    let tq = view::<T>(obj, "target_agent_qs", 3)?;
    expect_shape(&tq, "target_agent_qs", q.shape())?;
    Ok(tq)
}

float_pyfunction! {
    /// Fused QMIX RES target: (values (S), greedy (S, n)). mix/target_mix are (w1, b1, w2, b2) tuples.
    #[pyo3(signature = (agent_qs, target_agent_qs, mix, target_mix, beta, avail_actions=None, dedup=false))]
    fn qmix_subspace_target<'py, T: dtype_of(agent_qs)>(
        py: Python<'py>,
        agent_qs: &Bound<'py, PyAny>,
        target_agent_qs: &Bound<'py, PyAny>,
        mix: &Bound<'py, PyAny>,
        target_mix: &Bound<'py, PyAny>,
        beta: f64,
        avail_actions: Option<&Bound<'py, PyAny>>,
        dedup: bool,
    ) -> (Bound<'py, PyAny>, Bound<'py, PyAny>) {
        let (qv, dims) = agent_view::<T>(agent_qs, "agent_qs")?;
        let tq = target_view::<T>(target_agent_qs, &qv)?;
        let (m, mt) = (MixViews::<T>::new(mix, "mix", dims)?, MixViews::<T>::new(target_mix, "target_mix", dims)?);
        let av = avail_view(avail_actions, dims)?;
        let (qs, tqs) = (slice(&qv, "agent_qs")?, slice(&tq, "target_agent_qs")?);
        let (mw, mtw) = (m.weights()?, mt.weights()?);
        let avs = av.as_ref().map(|a| slice(a, "avail_actions")).transpose()?;
        let mut out = Output::new("qmix_subspace_target", &[dims.states], T::zero())?;
        let mut greedy = Output::new("qmix_subspace_target", &[dims.states, dims.agents], 0i64)?;
        run(py, worth_sharing_states(dims.states), || {
            kernels::qmix_subspace_target(qs, tqs, mw, mtw, avs, dims, beta, dedup, &mut out, &mut greedy)
        })?;
        Ok((out.into_any(py)?, greedy.into_any(py)?))
    }
}

float_pyfunction! {
    /// Fused VDN RES target: (values (S), greedy (S, n)).
    #[pyo3(signature = (agent_qs, target_agent_qs, beta, avail_actions=None, dedup=false))]
    fn vdn_subspace_target<'py, T: dtype_of(agent_qs)>(
        py: Python<'py>,
        agent_qs: &Bound<'py, PyAny>,
        target_agent_qs: &Bound<'py, PyAny>,
        beta: f64,
        avail_actions: Option<&Bound<'py, PyAny>>,
        dedup: bool,
    ) -> (Bound<'py, PyAny>, Bound<'py, PyAny>) {
        let (qv, dims) = agent_view::<T>(agent_qs, "agent_qs")?;
        let tq = target_view::<T>(target_agent_qs, &qv)?;
        let av = avail_view(avail_actions, dims)?;
        let (qs, tqs) = (slice(&qv, "agent_qs")?, slice(&tq, "target_agent_qs")?);
        let avs = av.as_ref().map(|a| slice(a, "avail_actions")).transpose()?;
        let mut out = Output::new("vdn_subspace_target", &[dims.states], T::zero())?;
        let mut greedy = Output::new("vdn_subspace_target", &[dims.states, dims.agents], 0i64)?;
        run(py, worth_sharing_states(dims.states), || {
            kernels::vdn_subspace_target(qs, tqs, avs, dims, beta, dedup, &mut out, &mut greedy)
        })?;
        Ok((out.into_any(py)?, greedy.into_any(py)?))
    }
}

float_pyfunction! {
    /// Softmax over all K^n joint actions: values (S).
    #[pyo3(signature = (agent_qs, target_agent_qs, mix, target_mix, beta, max_joint_actions=65536))]
    fn full_space_target<'py, T: dtype_of(agent_qs)>(
        py: Python<'py>,
        agent_qs: &Bound<'py, PyAny>,
        target_agent_qs: &Bound<'py, PyAny>,
        mix: &Bound<'py, PyAny>,
        target_mix: &Bound<'py, PyAny>,
        beta: f64,
        max_joint_actions: usize,
    ) -> Bound<'py, PyAny> {
        let (qv, dims) = agent_view::<T>(agent_qs, "agent_qs")?;
        let tq = target_view::<T>(target_agent_qs, &qv)?;
        let (m, mt) = (MixViews::<T>::new(mix, "mix", dims)?, MixViews::<T>::new(target_mix, "target_mix", dims)?);
        let (qs, tqs) = (slice(&qv, "agent_qs")?, slice(&tq, "target_agent_qs")?);
        let (mw, mtw) = (m.weights()?, mt.weights()?);
        let mut out = Output::new("full_space_target", &[dims.states], T::zero())?;
        run(py, dims.states > 1, || kernels::full_space_target(qs, tqs, mw, mtw, dims, beta, max_joint_actions, &mut out))?;
        out.into_any(py)
    }
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(qmix_subspace_target, m)?)?;
    m.add_function(wrap_pyfunction!(vdn_subspace_target, m)?)?;
    m.add_function(wrap_pyfunction!(full_space_target, m)?)?;
    Ok(())
}
