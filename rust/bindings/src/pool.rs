//! res_core's rayon pool: its size (`set_num_threads`, `get_num_threads`, RES_CORE_NUM_THREADS),
//! its rebuild in a `fork()`ed child, and when a job is worth sharing with it.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, RwLock};

use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use rayon::{ThreadPool, ThreadPoolBuilder};
use res_core_kernels as kernels;
use res_core_kernels::tasks::{STATES_PER_TASK, STEPS_PER_TASK};

/// Environment variable read when the pool is first needed.
const THREADS_ENV: &str = "RES_CORE_NUM_THREADS";
/// More threads than this is a typo, not a machine: refuse rather than spawn them.
const MAX_THREADS: usize = 1024;

/// The pool, with the fork generation it was built in (see `FORK_GENERATION`).
static POOL: RwLock<Option<(Arc<ThreadPool>, usize)>> = RwLock::new(None);

/// How many times this process is a `fork()`ed child of the process that loaded the module:
/// incremented in the child by a `pthread_atfork` handler. A pool built in an earlier
/// generation belongs to the parent: its worker threads do not exist in the child (fork copies
/// only the calling thread), so a job handed to it would wait forever.
static FORK_GENERATION: AtomicUsize = AtomicUsize::new(0);

/// The `pthread_atfork` child handler: only an atomic increment (async-signal-safe).
#[cfg(unix)]
extern "C" fn after_fork_in_child() {
    FORK_GENERATION.fetch_add(1, Ordering::SeqCst);
}

/// Registers [`after_fork_in_child`] once, when the module is initialized.
fn register_fork_handler() -> PyResult<()> {
    #[cfg(unix)]
    {
        static REGISTERED: std::sync::Once = std::sync::Once::new();
        let mut rc = 0;
        // SAFETY: registers a handler that only touches an atomic; no other preconditions.
        REGISTERED.call_once(|| rc = unsafe { libc::pthread_atfork(None, None, Some(after_fork_in_child)) });
        if rc != 0 {
            return Err(PyValueError::new_err(format!("res_core: pthread_atfork failed with error {rc}")));
        }
    }
    Ok(())
}

fn build_pool(threads: usize) -> PyResult<Arc<ThreadPool>> {
    ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("res_core-{i}"))
        .build()
        .map(Arc::new)
        .map_err(|e| PyValueError::new_err(format!("could not start {threads} threads: {e}")))
}

fn default_threads() -> PyResult<usize> {
    match std::env::var(THREADS_ENV) {
        Ok(text) => match text.trim().parse::<usize>() {
            Ok(n) if (1..=MAX_THREADS).contains(&n) => Ok(n),
            _ => Err(PyValueError::new_err(format!("{THREADS_ENV} must be an integer in [1, {MAX_THREADS}], got {text:?}"))),
        },
        Err(_) => Ok(std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)),
    }
}

/// The pool of this process: built on first use, and rebuilt with the same number of threads
/// in a `fork()`ed child, whose copy of the parent's pool has no workers. The parent's pool is
/// leaked in the child, not dropped: dropping it would signal threads that do not exist, through
/// locks a parent thread may have held at the fork.
pub(crate) fn pool() -> PyResult<Arc<ThreadPool>> {
    let generation = FORK_GENERATION.load(Ordering::SeqCst);
    if let Some((p, built_in)) = POOL.read().map_err(|_| PyValueError::new_err("thread pool lock poisoned"))?.as_ref() {
        if *built_in == generation {
            return Ok(p.clone());
        }
    }
    let mut slot = POOL.write().map_err(|_| PyValueError::new_err("thread pool lock poisoned"))?;
    let threads = match slot.as_ref() {
        Some((p, built_in)) if *built_in == generation => return Ok(p.clone()),
        Some((p, _)) => p.current_num_threads(), // the parent's setting, kept in the child
        None => default_threads()?,
    };
    if let Some(stale) = slot.replace((build_pool(threads)?, generation)) {
        std::mem::forget(stale);
    }
    Ok(slot.as_ref().expect("just set").0.clone())
}

/// Sets the number of threads the kernels use (default: RES_CORE_NUM_THREADS, else all cores).
#[pyfunction]
fn set_num_threads(threads: usize) -> PyResult<()> {
    if !(1..=MAX_THREADS).contains(&threads) {
        return Err(PyValueError::new_err(format!("set_num_threads: threads must be in [1, {MAX_THREADS}], got {threads}")));
    }
    let new = build_pool(threads)?;
    let generation = FORK_GENERATION.load(Ordering::SeqCst);
    let mut slot = POOL.write().map_err(|_| PyValueError::new_err("thread pool lock poisoned"))?;
    match slot.replace((new, generation)) {
        // a pool of the parent (this is a forked child): leak it, as in `pool`
        Some(stale) if stale.1 != generation => std::mem::forget(stale),
        _ => {}
    }
    Ok(())
}

/// The number of threads the kernels use.
#[pyfunction]
fn get_num_threads() -> PyResult<usize> {
    Ok(pool()?.current_num_threads())
}

/// Jobs of fewer tasks than this stay on the calling thread. A second thread saves at most half
/// of a job this small (under ~1 ms at MPE size: 13 tasks), and on a 2-vCPU machine shared with
/// torch's OpenMP threads, which spin after each torch op, it lost more: MPE size took 434 µs
/// on one thread and 802 µs shared with a second one in the interleaved benchmark (bench/ops.py).
const MIN_TASKS_TO_SHARE: usize = 16;

/// Whether a job over `states` states (or rows) of the per-state kernels is worth sharing.
pub(crate) fn worth_sharing_states(states: usize) -> bool {
    states.div_ceil(STATES_PER_TASK) >= MIN_TASKS_TO_SHARE
}

/// Whether a job over `steps` time steps (B·T) of the return kernels is worth sharing.
pub(crate) fn worth_sharing_steps(steps: usize) -> bool {
    steps.div_ceil(STEPS_PER_TASK) >= MIN_TASKS_TO_SHARE
}

/// Whether a GRU job is worth sharing: each task is a whole sequence block (~1 ms at MPE size).
pub(crate) fn worth_sharing_rows(rows: usize) -> bool {
    rows.div_ceil(kernels::gru::ROWS_PER_TASK) >= 2
}

/// The thread settings, and the fork handler that keeps the pool usable in a child.
pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    register_fork_handler()?;
    m.add_function(wrap_pyfunction!(set_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(get_num_threads, m)?)?;
    Ok(())
}
