//! `res_core._core`: pyo3 bindings of `res_core_kernels`.
//!
//! This layer only converts arrays, checks everything memory safety depends on (dtype, ndim,
//! shape agreement, C-contiguity) before a slice is taken, maps kernel errors to `ValueError`,
//! and runs the kernels with the GIL released on the calling thread, joined by res_core's rayon
//! pool for jobs large enough to be worth it (`convert::run`; the pool is rebuilt in a `fork()`ed
//! child, see `pool`). Outputs are allocated fallibly (`convert::Output`): a refused allocation
//! is a `MemoryError`, never an abort, and they come back as arrays of their shapes. Python
//! callers reach it through `res_core.ops`, which flattens leading batch dimensions first, so
//! every array here has a fixed number of dimensions: agent_qs (S, n, K), w1 (S, n, E), b1 and
//! w2 (S, E), b2 (S).
//!
//! Modules: `pool` (threads), `convert` (checks, outputs, dtype dispatch, GIL release) and one
//! module per operator family under `ops`, each registering its own functions.

mod convert;
mod ops;
mod pool;

use pyo3::prelude::*;

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    pool::register(m)?;
    ops::subspace::register(m)?;
    ops::softmax::register(m)?;
    ops::targets::register(m)?;
    ops::returns::register(m)?;
    ops::gru::register(m)?;
    ops::drqn::register(m)?;
    ops::particle::register(m)?;
    ops::smax::register(m)?;
    Ok(())
}
