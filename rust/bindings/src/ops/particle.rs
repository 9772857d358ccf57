//! The particle physics of the paper's tasks: one step of N worlds (float64 only).

use numpy::{PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use res_core_kernels as kernels;

use crate::convert::{expect_shape, run, slice, view, Output};

/// The task's tables, checked against `na` agents: force_table (Na, K, 2), contact_dist
/// (Na, nC), max_speed (Na,) -> their views and (K, nC).
fn particle_table_views<'py>(
    force_table: &Bound<'py, PyAny>,
    contact_dist: &Bound<'py, PyAny>,
    max_speed: &Bound<'py, PyAny>,
    na: usize,
) -> PyResult<([PyReadonlyArrayDyn<'py, f64>; 3], usize, usize)> {
    let fv = view::<f64>(force_table, "force_table", 3)?;
    let cv = view::<f64>(contact_dist, "contact_dist", 2)?;
    let sv = view::<f64>(max_speed, "max_speed", 1)?;
    let (k, nc) = (fv.shape()[1], cv.shape()[1]);
    expect_shape(&fv, "force_table", &[na, k, 2])?;
    expect_shape(&cv, "contact_dist", &[na, nc])?;
    expect_shape(&sv, "max_speed", &[na])?;
    Ok(([fv, cv, sv], k, nc))
}

/// (pos, vel, rel, dist) after a particle step.
type ParticleStepOut<'py> = (Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>);

/// One physics step of N particle worlds (the fork's core.py, bit-identical to
/// res_core.envs.paper.physics): pos (N, Ne, 2) float64, vel (N, Na, 2) float64, actions (N, Na)
/// int64 in [0, K), force_table (Na, K, 2), contact_dist (Na, nC), max_speed (Na,) float64
/// -> (pos (N, Ne, 2), vel (N, Na, 2), rel (N, Na, Ne, 2), dist (N, Na, Ne)) after the step.
#[pyfunction]
fn particle_step<'py>(
    py: Python<'py>,
    pos: &Bound<'py, PyAny>,
    vel: &Bound<'py, PyAny>,
    actions: &Bound<'py, PyAny>,
    force_table: &Bound<'py, PyAny>,
    contact_dist: &Bound<'py, PyAny>,
    max_speed: &Bound<'py, PyAny>,
) -> PyResult<ParticleStepOut<'py>> {
    let (pv, vv, av) = (view::<f64>(pos, "pos", 3)?, view::<f64>(vel, "vel", 3)?, view::<i64>(actions, "actions", 2)?);
    let (n, ne, na) = (pv.shape()[0], pv.shape()[1], vv.shape()[1]);
    expect_shape(&pv, "pos", &[n, ne, 2])?;
    expect_shape(&vv, "vel", &[n, na, 2])?;
    expect_shape(&av, "actions", &[n, na])?;
    let ([fv, cv, sv], k, nc) = particle_table_views(force_table, contact_dist, max_speed, na)?;
    let d = kernels::ParticleDims::new(n, na, ne, nc, k).map_err(|e| PyValueError::new_err(e.to_string()))?;
    let tables = kernels::ParticleTables {
        force: slice(&fv, "force_table")?,
        contact_dist: slice(&cv, "contact_dist")?,
        max_speed: slice(&sv, "max_speed")?,
    };
    let (p, v, u) = (slice(&pv, "pos")?, slice(&vv, "vel")?, slice(&av, "actions")?);
    let mut new_pos = Output::new("particle_step", &[n, ne, 2], 0.0)?;
    let mut new_vel = Output::new("particle_step", &[n, na, 2], 0.0)?;
    let mut rel = Output::new("particle_step", &[n, na, ne, 2], 0.0)?;
    let mut dist = Output::new("particle_step", &[n, na, ne], 0.0)?;
    run(py, false, || {
        let out = kernels::ParticleOut { pos: &mut new_pos, vel: &mut new_vel, rel: &mut rel, dist: &mut dist };
        kernels::particle_step(d, tables, u, p, v, out)
    })?;
    Ok((new_pos.into_any(py)?, new_vel.into_any(py)?, rel.into_any(py)?, dist.into_any(py)?))
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(particle_step, m)?)?;
    Ok(())
}
