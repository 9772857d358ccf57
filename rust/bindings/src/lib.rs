//! `res_core._core`: pyo3 bindings of `res_core_kernels`.
//!
//! This layer only converts arrays, checks everything memory safety depends on (dtype, ndim,
//! shape agreement, C-contiguity) before a slice is taken, maps kernel errors to `ValueError`,
//! and runs the kernels with the GIL released on the calling thread, joined by res_core's rayon
//! pool for jobs large enough to be worth it (see `run`; the pool is rebuilt in a `fork()`ed
//! child, see `pool`). Outputs are allocated fallibly (`output`): a refused allocation is a
//! `MemoryError`, never an abort. Python callers reach it through
//! `res_core.ops`, which flattens leading batch dimensions first, so every array here has a
//! fixed number of dimensions: agent_qs (S, n, K), w1 (S, n, E), b1 and w2 (S, E), b2 (S).

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, RwLock};

use numpy::{Element, PyArray1, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::exceptions::{PyMemoryError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyTuple;
use rayon::{ThreadPool, ThreadPoolBuilder};
use res_core_kernels as kernels;
use res_core_kernels::tasks::{STATES_PER_TASK, STEPS_PER_TASK};
use res_core_kernels::{Dims, KernelError, Real};

// ---------------------------------------------------------------------------------------------
// Thread pool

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
fn pool() -> PyResult<Arc<ThreadPool>> {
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

/// Runs `work` with the GIL released on the calling thread, joined by res_core's pool workers
/// when `share` (the job is worth it) and the pool has more than one thread. The caller never
/// waits for a worker to wake (`pool.install` would: 7 µs when that vCPU is busy, 50–100 µs when
/// it is idle, more than a small job takes).
fn run<R: Send>(py: Python<'_>, share: bool, work: impl FnOnce() -> Result<R, KernelError> + Send) -> PyResult<R> {
    let pool = pool()?;
    let result = if !share || pool.current_num_threads() == 1 {
        py.detach(|| kernels::on_calling_thread(work))
    } else {
        py.detach(|| kernels::tasks::sharing_with(&pool, work))
    };
    result.map_err(|e| match e {
        KernelError::Alloc(message) => PyMemoryError::new_err(message),
        other => PyValueError::new_err(other.to_string()),
    })
}

/// Jobs of fewer tasks than this stay on the calling thread. A second thread saves at most half
/// of a job this small (under ~1 ms at MPE size: 13 tasks), and on a 2-vCPU machine shared with
/// torch's OpenMP threads, which spin after each torch op, it lost more: MPE size took 434 µs
/// on one thread and 802 µs shared with a second one in the interleaved benchmark (bench/ops.py).
const MIN_TASKS_TO_SHARE: usize = 16;

/// Whether a job over `states` states (or rows) of the per-state kernels is worth sharing.
fn worth_sharing_states(states: usize) -> bool {
    states.div_ceil(STATES_PER_TASK) >= MIN_TASKS_TO_SHARE
}

/// Whether a job over `steps` time steps (B·T) of the return kernels is worth sharing.
fn worth_sharing_steps(steps: usize) -> bool {
    steps.div_ceil(STEPS_PER_TASK) >= MIN_TASKS_TO_SHARE
}

// ---------------------------------------------------------------------------------------------
// Output buffers

/// A zero-filled output buffer of `shape` (row-major) for `what` (the function and, when a
/// size argument alone decides it, that argument), allocated fallibly: a size whose byte count
/// overflows the address space is a `ValueError`, an allocation the system refuses a
/// `MemoryError` (instead of Rust's abort on allocation failure). Sizes depend on user input
/// (`subspace_mask`'s `n_actions` on nothing else), so every output goes through here.
fn output<T: Clone>(what: &str, shape: &[usize], zero: T) -> PyResult<Vec<T>> {
    let too_big = || PyValueError::new_err(format!("{what}: an output of shape {shape:?} exceeds the address space"));
    let len = shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d)).ok_or_else(too_big)?;
    let bytes = len.checked_mul(std::mem::size_of::<T>()).filter(|&b| b <= isize::MAX as usize).ok_or_else(too_big)?;
    let mut buffer = Vec::new();
    buffer
        .try_reserve_exact(len)
        .map_err(|_| PyMemoryError::new_err(format!("{what}: cannot allocate the output of shape {shape:?} ({bytes} bytes)")))?;
    buffer.resize(len, zero);
    Ok(buffer)
}

// ---------------------------------------------------------------------------------------------
// Array checks

/// A read-only, C-contiguous view of `obj` as an array of `T` with `ndim` dimensions.
fn view<'py, T: Element>(obj: &Bound<'py, PyAny>, name: &str, ndim: usize) -> PyResult<PyReadonlyArrayDyn<'py, T>> {
    let untyped = obj
        .cast::<PyUntypedArray>()
        .map_err(|_| PyTypeError::new_err(format!("{name}: expected a numpy array, got {}", type_name(obj))))?;
    let array = obj.cast::<PyArrayDyn<T>>().map_err(|_| {
        let want = numpy::dtype::<T>(obj.py());
        PyTypeError::new_err(format!("{name}: expected dtype {want}, got {}", untyped.dtype()))
    })?;
    if array.ndim() != ndim {
        return Err(PyValueError::new_err(format!("{name}: expected {ndim} dimensions, got shape {:?}", array.shape())));
    }
    if !array.is_c_contiguous() {
        return Err(PyValueError::new_err(format!("{name}: the array must be C-contiguous")));
    }
    array.try_readonly().map_err(|e| PyValueError::new_err(format!("{name}: {e}")))
}

fn type_name(obj: &Bound<'_, PyAny>) -> String {
    obj.get_type().name().map(|n| n.to_string()).unwrap_or_else(|_| "?".into())
}

fn slice<'a, T: Element>(array: &'a PyReadonlyArrayDyn<'_, T>, name: &str) -> PyResult<&'a [T]> {
    array.as_slice().map_err(|e| PyValueError::new_err(format!("{name}: {e}")))
}

/// Fails unless `array`'s shape equals `expected`.
fn expect_shape<T: Element>(array: &PyReadonlyArrayDyn<'_, T>, name: &str, expected: &[usize]) -> PyResult<()> {
    if array.shape() != expected {
        return Err(PyValueError::new_err(format!("{name}: expected shape {expected:?}, got {:?}", array.shape())));
    }
    Ok(())
}

/// The float dtype of `obj` (float32 or float64), for dispatch.
enum Float {
    F32,
    F64,
}

fn float_kind(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Float> {
    if obj.cast::<PyArrayDyn<f32>>().is_ok() {
        Ok(Float::F32)
    } else if obj.cast::<PyArrayDyn<f64>>().is_ok() {
        Ok(Float::F64)
    } else {
        let got = obj.cast::<PyUntypedArray>().map(|a| a.dtype().to_string()).unwrap_or_else(|_| type_name(obj));
        Err(PyTypeError::new_err(format!("{name}: expected float32 or float64, got {got}")))
    }
}

/// Calls `$f::<f32>` or `$f::<f64>` by the dtype of `$lead` (named `$name` in errors).
macro_rules! by_dtype {
    ($lead:expr, $name:expr, $f:ident($($arg:expr),*)) => {
        match float_kind($lead, $name)? {
            Float::F32 => $f::<f32>($($arg),*).map(AnyOut::any),
            Float::F64 => $f::<f64>($($arg),*).map(AnyOut::any),
        }
    };
}

/// Erases the element type of returned arrays, so both dtype arms of `by_dtype!` agree.
trait AnyOut<'py> {
    type Out;
    fn any(self) -> Self::Out;
}

impl<'py, T: Element> AnyOut<'py> for Bound<'py, PyArray1<T>> {
    type Out = Bound<'py, PyAny>;
    fn any(self) -> Self::Out {
        self.into_any()
    }
}

impl<'py, T: Element> AnyOut<'py> for Target<'py, T> {
    type Out = (Bound<'py, PyAny>, Bound<'py, PyAny>);
    fn any(self) -> Self::Out {
        (self.0.into_any(), self.1.into_any())
    }
}

impl<'py, T: Element> AnyOut<'py> for (Bound<'py, PyArray1<T>>, Option<Bound<'py, PyArray1<T>>>) {
    type Out = (Bound<'py, PyAny>, Option<Bound<'py, PyAny>>);
    fn any(self) -> Self::Out {
        (self.0.into_any(), self.1.map(Bound::into_any))
    }
}

impl<'py, T: Element> AnyOut<'py> for (Bound<'py, PyArray1<T>>, Bound<'py, PyArray1<T>>, Bound<'py, PyArray1<T>>) {
    type Out = (Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>);
    fn any(self) -> Self::Out {
        (self.0.into_any(), self.1.into_any(), self.2.into_any())
    }
}

/// agent_qs (S, n, K) and its dims.
fn agent_view<'py, T: Real + Element>(obj: &Bound<'py, PyAny>, name: &str) -> PyResult<(PyReadonlyArrayDyn<'py, T>, Dims)> {
    let q = view::<T>(obj, name, 3)?;
    let s = q.shape().to_vec();
    let dims = Dims::new(s[0], s[1], s[2]).map_err(|e| PyValueError::new_err(format!("{name}: {e}")))?;
    Ok((q, dims))
}

fn avail_view<'py>(obj: Option<&Bound<'py, PyAny>>, dims: Dims) -> PyResult<Option<PyReadonlyArrayDyn<'py, u8>>> {
    obj.map(|o| {
        let a = view::<u8>(o, "avail_actions", 3)?;
        expect_shape(&a, "avail_actions", &[dims.states, dims.agents, dims.actions])?;
        Ok(a)
    })
    .transpose()
}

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

type Target<'py, T> = (Bound<'py, PyArray1<T>>, Bound<'py, PyArray1<i64>>);

// ---------------------------------------------------------------------------------------------
// Subspace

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

// ---------------------------------------------------------------------------------------------
// Softmax

fn softmax_value_impl<'py, T: Real + Element>(
    py: Python<'py>,
    logits: &Bound<'py, PyAny>,
    values: &Bound<'py, PyAny>,
    beta: f64,
    mask: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyArray1<T>>> {
    let l = view::<T>(logits, "logits", 2)?;
    let shape = l.shape().to_vec();
    let v = view::<T>(values, "values", 2)?;
    expect_shape(&v, "values", &shape)?;
    let m = mask.map(|m| view::<u8>(m, "mask", 2)).transpose()?;
    if let Some(m) = &m {
        expect_shape(m, "mask", &shape)?;
    }
    let (ls, vs, ms) = (slice(&l, "logits")?, slice(&v, "values")?, m.as_ref().map(|m| slice(m, "mask")).transpose()?);
    let mut out = output("softmax_value", &[shape[0]], T::zero())?;
    run(py, worth_sharing_states(shape[0]), || kernels::softmax_value(ls, vs, ms, shape[0], shape[1], beta, &mut out))?;
    Ok(PyArray1::from_vec(py, out))
}

/// Softmax-weighted values, (R). logits, values (R, M) float; mask (R, M) uint8 or None.
#[pyfunction]
#[pyo3(signature = (logits, values, beta, mask=None))]
fn softmax_value<'py>(
    py: Python<'py>,
    logits: &Bound<'py, PyAny>,
    values: &Bound<'py, PyAny>,
    beta: f64,
    mask: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    by_dtype!(logits, "logits", softmax_value_impl(py, logits, values, beta, mask))
}

// ---------------------------------------------------------------------------------------------
// Fused targets

#[allow(clippy::too_many_arguments)]
fn qmix_subspace_target_impl<'py, T: Real + Element>(
    py: Python<'py>,
    agent_qs: &Bound<'py, PyAny>,
    target_agent_qs: &Bound<'py, PyAny>,
    mix: &Bound<'py, PyAny>,
    target_mix: &Bound<'py, PyAny>,
    beta: f64,
    avail: Option<&Bound<'py, PyAny>>,
    dedup: bool,
) -> PyResult<Target<'py, T>> {
    let (qv, dims) = agent_view::<T>(agent_qs, "agent_qs")?;
    let tq = view::<T>(target_agent_qs, "target_agent_qs", 3)?;
    expect_shape(&tq, "target_agent_qs", qv.shape())?;
    let (m, mt) = (MixViews::<T>::new(mix, "mix", dims)?, MixViews::<T>::new(target_mix, "target_mix", dims)?);
    let av = avail_view(avail, dims)?;
    let (qs, tqs) = (slice(&qv, "agent_qs")?, slice(&tq, "target_agent_qs")?);
    let (mw, mtw) = (m.weights()?, mt.weights()?);
    let avs = av.as_ref().map(|a| slice(a, "avail_actions")).transpose()?;
    let mut out = output("qmix_subspace_target", &[dims.states], T::zero())?;
    let mut greedy = output("qmix_subspace_target", &[dims.states, dims.agents], 0i64)?;
    run(py, worth_sharing_states(dims.states), || {
        kernels::qmix_subspace_target(qs, tqs, mw, mtw, avs, dims, beta, dedup, &mut out, &mut greedy)
    })?;
    Ok((PyArray1::from_vec(py, out), PyArray1::from_vec(py, greedy)))
}

/// Fused QMIX RES target: (values (S), greedy (S·n)). mix/target_mix are (w1, b1, w2, b2) tuples.
#[pyfunction]
#[pyo3(signature = (agent_qs, target_agent_qs, mix, target_mix, beta, avail_actions=None, dedup=false))]
#[allow(clippy::too_many_arguments)]
fn qmix_subspace_target<'py>(
    py: Python<'py>,
    agent_qs: &Bound<'py, PyAny>,
    target_agent_qs: &Bound<'py, PyAny>,
    mix: &Bound<'py, PyAny>,
    target_mix: &Bound<'py, PyAny>,
    beta: f64,
    avail_actions: Option<&Bound<'py, PyAny>>,
    dedup: bool,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    by_dtype!(agent_qs, "agent_qs", qmix_subspace_target_impl(py, agent_qs, target_agent_qs, mix, target_mix, beta, avail_actions, dedup))
}

fn vdn_subspace_target_impl<'py, T: Real + Element>(
    py: Python<'py>,
    agent_qs: &Bound<'py, PyAny>,
    target_agent_qs: &Bound<'py, PyAny>,
    beta: f64,
    avail: Option<&Bound<'py, PyAny>>,
    dedup: bool,
) -> PyResult<Target<'py, T>> {
    let (qv, dims) = agent_view::<T>(agent_qs, "agent_qs")?;
    let tq = view::<T>(target_agent_qs, "target_agent_qs", 3)?;
    expect_shape(&tq, "target_agent_qs", qv.shape())?;
    let av = avail_view(avail, dims)?;
    let (qs, tqs) = (slice(&qv, "agent_qs")?, slice(&tq, "target_agent_qs")?);
    let avs = av.as_ref().map(|a| slice(a, "avail_actions")).transpose()?;
    let mut out = output("vdn_subspace_target", &[dims.states], T::zero())?;
    let mut greedy = output("vdn_subspace_target", &[dims.states, dims.agents], 0i64)?;
    run(py, worth_sharing_states(dims.states), || kernels::vdn_subspace_target(qs, tqs, avs, dims, beta, dedup, &mut out, &mut greedy))?;
    Ok((PyArray1::from_vec(py, out), PyArray1::from_vec(py, greedy)))
}

/// Fused VDN RES target: (values (S), greedy (S·n)).
#[pyfunction]
#[pyo3(signature = (agent_qs, target_agent_qs, beta, avail_actions=None, dedup=false))]
fn vdn_subspace_target<'py>(
    py: Python<'py>,
    agent_qs: &Bound<'py, PyAny>,
    target_agent_qs: &Bound<'py, PyAny>,
    beta: f64,
    avail_actions: Option<&Bound<'py, PyAny>>,
    dedup: bool,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    by_dtype!(agent_qs, "agent_qs", vdn_subspace_target_impl(py, agent_qs, target_agent_qs, beta, avail_actions, dedup))
}

#[allow(clippy::too_many_arguments)]
fn full_space_target_impl<'py, T: Real + Element>(
    py: Python<'py>,
    agent_qs: &Bound<'py, PyAny>,
    target_agent_qs: &Bound<'py, PyAny>,
    mix: &Bound<'py, PyAny>,
    target_mix: &Bound<'py, PyAny>,
    beta: f64,
    max_joint_actions: usize,
) -> PyResult<Bound<'py, PyArray1<T>>> {
    let (qv, dims) = agent_view::<T>(agent_qs, "agent_qs")?;
    let tq = view::<T>(target_agent_qs, "target_agent_qs", 3)?;
    expect_shape(&tq, "target_agent_qs", qv.shape())?;
    let (m, mt) = (MixViews::<T>::new(mix, "mix", dims)?, MixViews::<T>::new(target_mix, "target_mix", dims)?);
    let (qs, tqs) = (slice(&qv, "agent_qs")?, slice(&tq, "target_agent_qs")?);
    let (mw, mtw) = (m.weights()?, mt.weights()?);
    let mut out = output("full_space_target", &[dims.states], T::zero())?;
    run(py, dims.states > 1, || kernels::full_space_target(qs, tqs, mw, mtw, dims, beta, max_joint_actions, &mut out))?;
    Ok(PyArray1::from_vec(py, out))
}

/// Softmax over all K^n joint actions: values (S).
#[pyfunction]
#[pyo3(signature = (agent_qs, target_agent_qs, mix, target_mix, beta, max_joint_actions=65536))]
fn full_space_target<'py>(
    py: Python<'py>,
    agent_qs: &Bound<'py, PyAny>,
    target_agent_qs: &Bound<'py, PyAny>,
    mix: &Bound<'py, PyAny>,
    target_mix: &Bound<'py, PyAny>,
    beta: f64,
    max_joint_actions: usize,
) -> PyResult<Bound<'py, PyAny>> {
    by_dtype!(agent_qs, "agent_qs", full_space_target_impl(py, agent_qs, target_agent_qs, mix, target_mix, beta, max_joint_actions))
}

// ---------------------------------------------------------------------------------------------
// Returns

/// Views of equally shaped (B, T) arrays named by `names`.
fn same_shape_views<'py, T: Real + Element>(arrays: &[(&Bound<'py, PyAny>, &str)]) -> PyResult<Vec<PyReadonlyArrayDyn<'py, T>>> {
    let mut views: Vec<PyReadonlyArrayDyn<'py, T>> = Vec::with_capacity(arrays.len());
    for (obj, name) in arrays {
        let v = view::<T>(obj, name, 2)?;
        if let Some(first) = views.first() {
            expect_shape(&v, name, first.shape())?;
        }
        views.push(v);
    }
    Ok(views)
}

fn discounted_returns_impl<'py, T: Real + Element>(
    py: Python<'py>,
    rewards: &Bound<'py, PyAny>,
    mask: &Bound<'py, PyAny>,
    gamma: f64,
) -> PyResult<Bound<'py, PyArray1<T>>> {
    let v = same_shape_views::<T>(&[(rewards, "rewards"), (mask, "mask")])?;
    let (b, t) = (v[0].shape()[0], v[0].shape()[1]);
    let (r, m) = (slice(&v[0], "rewards")?, slice(&v[1], "mask")?);
    let mut out = output("discounted_returns", &[b, t], T::zero())?;
    run(py, worth_sharing_steps(b * t), || kernels::discounted_returns(r, m, b, t, gamma, &mut out))?;
    Ok(PyArray1::from_vec(py, out))
}

/// Discounted returns, flat (B·T). rewards, mask (B, T).
#[pyfunction]
fn discounted_returns<'py>(
    py: Python<'py>,
    rewards: &Bound<'py, PyAny>,
    mask: &Bound<'py, PyAny>,
    gamma: f64,
) -> PyResult<Bound<'py, PyAny>> {
    by_dtype!(rewards, "rewards", discounted_returns_impl(py, rewards, mask, gamma))
}

#[allow(clippy::too_many_arguments)]
fn td_lambda_targets_impl<'py, T: Real + Element>(
    py: Python<'py>,
    rewards: &Bound<'py, PyAny>,
    terminated: &Bound<'py, PyAny>,
    mask: &Bound<'py, PyAny>,
    target_qs: &Bound<'py, PyAny>,
    gamma: f64,
    td_lambda: f64,
) -> PyResult<Bound<'py, PyArray1<T>>> {
    let v = same_shape_views::<T>(&[(rewards, "rewards"), (terminated, "terminated"), (mask, "mask")])?;
    let (b, steps) = (v[0].shape()[0], v[0].shape()[1]);
    let q = view::<T>(target_qs, "target_qs", 3)?;
    let width = q.shape()[2];
    expect_shape(&q, "target_qs", &[b, steps + 1, width])?;
    let (r, d, m, qs) = (slice(&v[0], "rewards")?, slice(&v[1], "terminated")?, slice(&v[2], "mask")?, slice(&q, "target_qs")?);
    let mut out = output("td_lambda_targets", &[b, steps, width], T::zero())?;
    run(py, worth_sharing_steps(b * steps * width), || {
        kernels::td_lambda_targets(r, d, m, qs, b, steps + 1, width, gamma, td_lambda, &mut out)
    })?;
    Ok(PyArray1::from_vec(py, out))
}

/// PyMARL TD(lambda) targets, flat (B·(T-1)·A). rewards, terminated, mask (B, T-1); target_qs (B, T, A).
#[pyfunction]
fn td_lambda_targets<'py>(
    py: Python<'py>,
    rewards: &Bound<'py, PyAny>,
    terminated: &Bound<'py, PyAny>,
    mask: &Bound<'py, PyAny>,
    target_qs: &Bound<'py, PyAny>,
    gamma: f64,
    td_lambda: f64,
) -> PyResult<Bound<'py, PyAny>> {
    by_dtype!(rewards, "rewards", td_lambda_targets_impl(py, rewards, terminated, mask, target_qs, gamma, td_lambda))
}

#[allow(clippy::too_many_arguments)]
fn lambda_returns_impl<'py, T: Real + Element>(
    py: Python<'py>,
    rewards: &Bound<'py, PyAny>,
    next_values: &Bound<'py, PyAny>,
    terminated: &Bound<'py, PyAny>,
    mask: &Bound<'py, PyAny>,
    gamma: f64,
    td_lambda: f64,
) -> PyResult<Bound<'py, PyArray1<T>>> {
    let v = same_shape_views::<T>(&[(rewards, "rewards"), (next_values, "next_values"), (terminated, "terminated"), (mask, "mask")])?;
    let (b, t) = (v[0].shape()[0], v[0].shape()[1]);
    let (r, nv, d, m) = (slice(&v[0], "rewards")?, slice(&v[1], "next_values")?, slice(&v[2], "terminated")?, slice(&v[3], "mask")?);
    let mut out = output("lambda_returns", &[b, t], T::zero())?;
    run(py, worth_sharing_steps(b * t), || kernels::lambda_returns(r, nv, d, m, b, t, gamma, td_lambda, &mut out))?;
    Ok(PyArray1::from_vec(py, out))
}

/// Truncation-aware lambda-returns, flat (B·T). All inputs (B, T).
#[pyfunction]
fn lambda_returns<'py>(
    py: Python<'py>,
    rewards: &Bound<'py, PyAny>,
    next_values: &Bound<'py, PyAny>,
    terminated: &Bound<'py, PyAny>,
    mask: &Bound<'py, PyAny>,
    gamma: f64,
    td_lambda: f64,
) -> PyResult<Bound<'py, PyAny>> {
    by_dtype!(rewards, "rewards", lambda_returns_impl(py, rewards, next_values, terminated, mask, gamma, td_lambda))
}

// ---------------------------------------------------------------------------------------------
// GRU recurrence

/// The dims of a GRU call from a sequence array `seq` (N, T, width·H), named `seq_name`, and `h0`
/// (N, H), both checked (`gi` has width 3, `dout` width 1).
fn gru_dims<T: Real + Element>(
    seq: &PyReadonlyArrayDyn<'_, T>,
    seq_name: &str,
    width: usize,
    h0: &PyReadonlyArrayDyn<'_, T>,
) -> PyResult<kernels::GruDims> {
    let (n, t, hid) = (seq.shape()[0], seq.shape()[1], h0.shape()[1]);
    let dims = kernels::GruDims::new(n, t, hid).map_err(|e| PyValueError::new_err(e.to_string()))?;
    expect_shape(h0, "h0", &[n, hid])?;
    expect_shape(seq, seq_name, &[n, t, width * hid])?;
    Ok(dims)
}

/// Whether a GRU job is worth sharing: each task is a whole sequence block (~1 ms at MPE size).
fn worth_sharing_rows(rows: usize) -> bool {
    rows.div_ceil(kernels::gru::ROWS_PER_TASK) >= 2
}

type GruForward<'py, T> = (Bound<'py, PyArray1<T>>, Option<Bound<'py, PyArray1<T>>>);

fn gru_forward_impl<'py, T: Real + Element>(
    py: Python<'py>,
    gi: &Bound<'py, PyAny>,
    h0: &Bound<'py, PyAny>,
    weight_hh: &Bound<'py, PyAny>,
    bias_hh: &Bound<'py, PyAny>,
    save: bool,
) -> PyResult<GruForward<'py, T>> {
    let (giv, h0v) = (view::<T>(gi, "gi", 3)?, view::<T>(h0, "h0", 2)?);
    let d = gru_dims(&giv, "gi", 3, &h0v)?;
    let (wv, bv) = (view::<T>(weight_hh, "weight_hh", 2)?, view::<T>(bias_hh, "bias_hh", 1)?);
    expect_shape(&wv, "weight_hh", &[3 * d.hidden, d.hidden])?;
    expect_shape(&bv, "bias_hh", &[3 * d.hidden])?;
    let (g, h, w, b) = (slice(&giv, "gi")?, slice(&h0v, "h0")?, slice(&wv, "weight_hh")?, slice(&bv, "bias_hh")?);
    let mut out = output("gru_forward", &[d.rows, d.steps, d.hidden], T::zero())?;
    let mut saved =
        if save { Some(output("gru_forward", &[d.rows, d.steps, kernels::gru::SAVED_PER_STEP * d.hidden], T::zero())?) } else { None };
    run(py, worth_sharing_rows(d.rows), || kernels::gru_forward(g, h, w, b, d, &mut out, saved.as_deref_mut()))?;
    Ok((PyArray1::from_vec(py, out), saved.map(|s| PyArray1::from_vec(py, s))))
}

/// The GRU recurrence forward: gi (N, T, 3H), h0 (N, H), weight_hh (3H, H), bias_hh (3H) ->
/// (out flat (N·T·H), saved flat (N·T·4H) if `save` else None).
#[pyfunction]
fn gru_forward<'py>(
    py: Python<'py>,
    gi: &Bound<'py, PyAny>,
    h0: &Bound<'py, PyAny>,
    weight_hh: &Bound<'py, PyAny>,
    bias_hh: &Bound<'py, PyAny>,
    save: bool,
) -> PyResult<(Bound<'py, PyAny>, Option<Bound<'py, PyAny>>)> {
    by_dtype!(gi, "gi", gru_forward_impl(py, gi, h0, weight_hh, bias_hh, save))
}

type GruBackward<'py, T> = (Bound<'py, PyArray1<T>>, Bound<'py, PyArray1<T>>, Bound<'py, PyArray1<T>>);

#[allow(clippy::too_many_arguments)]
fn gru_backward_impl<'py, T: Real + Element>(
    py: Python<'py>,
    dout: &Bound<'py, PyAny>,
    dh_last: &Bound<'py, PyAny>,
    h0: &Bound<'py, PyAny>,
    out: &Bound<'py, PyAny>,
    saved: &Bound<'py, PyAny>,
    weight_hh: &Bound<'py, PyAny>,
) -> PyResult<GruBackward<'py, T>> {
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
    let mut dgi = output("gru_backward", &[n, t, 3 * hid], T::zero())?;
    let mut dgh = output("gru_backward", &[n, t, 3 * hid], T::zero())?;
    let mut dh0 = output("gru_backward", &[n, hid], T::zero())?;
    run(py, worth_sharing_rows(n), || kernels::gru_backward(go, gl, h, o, s, w, d, &mut dgi, &mut dgh, &mut dh0))?;
    Ok((PyArray1::from_vec(py, dgi), PyArray1::from_vec(py, dgh), PyArray1::from_vec(py, dh0)))
}

/// The GRU recurrence backward (BPTT): dout (N, T, H), dh_last (N, H), h0 (N, H), out (N, T, H),
/// saved (N, T, 4H), weight_hh (3H, H) -> (dgi, dgh flat (N·T·3H), dh0 flat (N·H)).
#[pyfunction]
fn gru_backward<'py>(
    py: Python<'py>,
    dout: &Bound<'py, PyAny>,
    dh_last: &Bound<'py, PyAny>,
    h0: &Bound<'py, PyAny>,
    out: &Bound<'py, PyAny>,
    saved: &Bound<'py, PyAny>,
    weight_hh: &Bound<'py, PyAny>,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    by_dtype!(dout, "dout", gru_backward_impl(py, dout, dh_last, h0, out, saved, weight_hh))
}

// ---------------------------------------------------------------------------------------------
// DRQN acting step

/// (q, next hidden); a struct, as a tuple of two `PyArray1<T>` would overlap `Target`'s `AnyOut`.
struct DrqnStep<'py, T: Element>(Bound<'py, PyArray1<T>>, Bound<'py, PyArray1<T>>);

impl<'py, T: Element> AnyOut<'py> for DrqnStep<'py, T> {
    type Out = (Bound<'py, PyAny>, Bound<'py, PyAny>);
    fn any(self) -> Self::Out {
        (self.0.into_any(), self.1.into_any())
    }
}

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

fn drqn_step_impl<'py, T: Real + Element>(
    py: Python<'py>,
    inputs: &Bound<'py, PyAny>,
    hidden: &Bound<'py, PyAny>,
    params: &Bound<'py, PyTuple>,
) -> PyResult<DrqnStep<'py, T>> {
    let (xv, hv) = (view::<T>(inputs, "inputs", 2)?, view::<T>(hidden, "hidden", 2)?);
    let (m, i, h) = (xv.shape()[0], xv.shape()[1], hv.shape()[1]);
    let (pv, k) = drqn_param_views::<T>(params)?;
    let d = kernels::DrqnDims::new(m, i, h, k).map_err(|e| PyValueError::new_err(e.to_string()))?;
    expect_shape(&hv, "hidden", &[m, h])?;
    let p = drqn_param_slices(&pv, i, h, k)?;
    let (x, h0) = (slice(&xv, "inputs")?, slice(&hv, "hidden")?);
    let mut q = output("drqn_step", &[m, k], T::zero())?;
    let mut h_next = output("drqn_step", &[m, h], T::zero())?;
    run(py, false, || kernels::drqn_step(x, h0, &p, d, &mut q, &mut h_next))?;
    Ok(DrqnStep(PyArray1::from_vec(py, q), PyArray1::from_vec(py, h_next)))
}

/// One DRQN step (fc -> relu -> GRU cell -> fc): inputs (M, I), hidden (M, H), then the eight
/// parameters fc1_weight (H, I), fc1_bias (H), weight_ih (3H, H), bias_ih (3H), weight_hh (3H, H),
/// bias_hh (3H), fc2_weight (K, H), fc2_bias (K) -> (q flat (M·K), next hidden flat (M·H)).
#[pyfunction]
#[pyo3(signature = (inputs, hidden, *params))]
fn drqn_step<'py>(
    py: Python<'py>,
    inputs: &Bound<'py, PyAny>,
    hidden: &Bound<'py, PyAny>,
    params: &Bound<'py, PyTuple>,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    by_dtype!(inputs, "inputs", drqn_step_impl(py, inputs, hidden, params))
}

// ---------------------------------------------------------------------------------------------
// DRQN over whole sequences

/// (q, out, saved activations, saved gates); a struct for `AnyOut`, as `DrqnStep`.
struct DrqnSequenceForward<'py, T: Element>(
    Bound<'py, PyArray1<T>>,
    Bound<'py, PyArray1<T>>,
    Option<Bound<'py, PyArray1<T>>>,
    Option<Bound<'py, PyArray1<T>>>,
);

/// `DrqnSequenceForward` as Python objects.
type AnySequenceForward<'py> = (Bound<'py, PyAny>, Bound<'py, PyAny>, Option<Bound<'py, PyAny>>, Option<Bound<'py, PyAny>>);

impl<'py, T: Element> AnyOut<'py> for DrqnSequenceForward<'py, T> {
    type Out = AnySequenceForward<'py>;
    fn any(self) -> Self::Out {
        (self.0.into_any(), self.1.into_any(), self.2.map(Bound::into_any), self.3.map(Bound::into_any))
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

fn drqn_sequence_forward_impl<'py, T: Real + Element>(
    py: Python<'py>,
    inputs: &Bound<'py, PyAny>,
    h0: &Bound<'py, PyAny>,
    params: &Bound<'py, PyTuple>,
    save: bool,
) -> PyResult<DrqnSequenceForward<'py, T>> {
    let (xv, hv) = (view::<T>(inputs, "inputs", 3)?, view::<T>(h0, "h0", 2)?);
    let (pv, k) = drqn_param_views::<T>(params)?;
    let d = drqn_sequence_dims(&xv, &hv, k)?;
    let (n, t, i, h) = (d.rows, d.steps, d.inputs, d.hidden);
    let p = drqn_param_slices(&pv, i, h, k)?;
    let (x, h0) = (slice(&xv, "inputs")?, slice(&hv, "h0")?);
    let what = "drqn_sequence_forward";
    let mut q = output(what, &[n, t, k], T::zero())?;
    let mut out = output(what, &[n, t, h], T::zero())?;
    let mut saved = if save {
        Some((output(what, &[n, t, h], T::zero())?, output(what, &[n, t, kernels::gru::SAVED_PER_STEP * h], T::zero())?))
    } else {
        None
    };
    run(py, worth_sharing_rows(n), || {
        let s = saved.as_mut().map(|(a, g)| kernels::DrqnSaved { activations: a, gates: g });
        kernels::drqn_sequence_forward(x, h0, &p, d, &mut q, &mut out, s)
    })?;
    let (a, g) = match saved {
        Some((a, g)) => (Some(PyArray1::from_vec(py, a)), Some(PyArray1::from_vec(py, g))),
        None => (None, None),
    };
    Ok(DrqnSequenceForward(PyArray1::from_vec(py, q), PyArray1::from_vec(py, out), a, g))
}

/// The DRQN over whole sequences: inputs (N, T, I), h0 (N, H), the eight parameters as for
/// `drqn_step`, keyword `save` -> (q flat (N·T·K), out flat (N·T·H) = h_1..h_T, and if `save`
/// the activations flat (N·T·H) and gates flat (N·T·4H) the backward needs, else None).
#[pyfunction]
#[pyo3(signature = (inputs, h0, *params, save))]
fn drqn_sequence_forward<'py>(
    py: Python<'py>,
    inputs: &Bound<'py, PyAny>,
    h0: &Bound<'py, PyAny>,
    params: &Bound<'py, PyTuple>,
    save: bool,
) -> PyResult<AnySequenceForward<'py>> {
    by_dtype!(inputs, "inputs", drqn_sequence_forward_impl(py, inputs, h0, params, save))
}

/// (dx or None, dh0, the parameter gradients flat); a struct for `AnyOut`.
struct DrqnSequenceBackward<'py, T: Element>(Option<Bound<'py, PyArray1<T>>>, Bound<'py, PyArray1<T>>, Bound<'py, PyArray1<T>>);

/// `DrqnSequenceBackward` as Python objects.
type AnySequenceBackward<'py> = (Option<Bound<'py, PyAny>>, Bound<'py, PyAny>, Bound<'py, PyAny>);

impl<'py, T: Element> AnyOut<'py> for DrqnSequenceBackward<'py, T> {
    type Out = AnySequenceBackward<'py>;
    fn any(self) -> Self::Out {
        (self.0.map(Bound::into_any), self.1.into_any(), self.2.into_any())
    }
}

#[allow(clippy::too_many_arguments)]
fn drqn_sequence_backward_impl<'py, T: Real + Element>(
    py: Python<'py>,
    dq: &Bound<'py, PyAny>,
    dh_last: &Bound<'py, PyAny>,
    inputs: &Bound<'py, PyAny>,
    h0: &Bound<'py, PyAny>,
    params: &Bound<'py, PyTuple>,
    saved: [&Bound<'py, PyAny>; 3],
    input_grad: bool,
) -> PyResult<DrqnSequenceBackward<'py, T>> {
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
    let sv: Vec<PyReadonlyArrayDyn<'py, T>> = saved.iter().zip(names).map(|(a, name)| view::<T>(a, name, 3)).collect::<PyResult<_>>()?;
    for ((a, name), width) in sv.iter().zip(names).zip(widths) {
        expect_shape(a, name, &[n, t, width])?;
    }
    let (x, h0) = (slice(&xv, "inputs")?, slice(&hv, "h0")?);
    let (g_q, g_last) = (slice(&dqv, "dq")?, slice(&dlv, "dh_last")?);
    let (a, o, g) = (slice(&sv[0], names[0])?, slice(&sv[1], names[1])?, slice(&sv[2], names[2])?);
    let what = "drqn_sequence_backward";
    let mut dx = if input_grad { Some(output(what, &[n, t, i], T::zero())?) } else { None };
    let mut dh0 = output(what, &[n, h], T::zero())?;
    let mut grads = output(what, &[d.param_sizes().iter().sum()], T::zero())?;
    run(py, worth_sharing_rows(n), || {
        kernels::drqn_sequence_backward(g_q, g_last, x, h0, &p, a, o, g, d, dx.as_deref_mut(), &mut dh0, &mut grads)
    })?;
    Ok(DrqnSequenceBackward(dx.map(|v| PyArray1::from_vec(py, v)), PyArray1::from_vec(py, dh0), PyArray1::from_vec(py, grads)))
}

/// The backward of `drqn_sequence_forward`: dq (N, T, K), dh_last (N, H), the forward's inputs,
/// h0 and parameters, keywords `activations`, `out`, `gates` (what the forward saved) and
/// `input_grad` -> (dx flat (N·T·I) if `input_grad` else None, dh0 flat (N·H), the eight parameter
/// gradients concatenated flat, in the parameters' order).
#[pyfunction]
#[pyo3(signature = (dq, dh_last, inputs, h0, *params, activations, out, gates, input_grad))]
#[allow(clippy::too_many_arguments)]
fn drqn_sequence_backward<'py>(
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
) -> PyResult<AnySequenceBackward<'py>> {
    let saved = [activations, out, gates];
    by_dtype!(dq, "dq", drqn_sequence_backward_impl(py, dq, dh_last, inputs, h0, params, saved, input_grad))
}

// ---------------------------------------------------------------------------------------------
// Particle physics of the paper's tasks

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
    let mut new_pos = output("particle_step", &[n, ne, 2], 0.0)?;
    let mut new_vel = output("particle_step", &[n, na, 2], 0.0)?;
    let mut rel = output("particle_step", &[n, na, ne, 2], 0.0)?;
    let mut dist = output("particle_step", &[n, na, ne], 0.0)?;
    run(py, false, || {
        let out = kernels::ParticleOut { pos: &mut new_pos, vel: &mut new_vel, rel: &mut rel, dist: &mut dist };
        kernels::particle_step(d, tables, u, p, v, out)
    })?;
    Ok((
        PyArray1::from_vec(py, new_pos).reshape([n, ne, 2])?.into_any(),
        PyArray1::from_vec(py, new_vel).reshape([n, na, 2])?.into_any(),
        PyArray1::from_vec(py, rel).reshape([n, na, ne, 2])?.into_any(),
        PyArray1::from_vec(py, dist).reshape([n, na, ne])?.into_any(),
    ))
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    register_fork_handler()?;
    m.add_function(wrap_pyfunction!(set_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(get_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(greedy_actions, m)?)?;
    m.add_function(wrap_pyfunction!(subspace_mask, m)?)?;
    m.add_function(wrap_pyfunction!(subspace_utilities, m)?)?;
    m.add_function(wrap_pyfunction!(softmax_value, m)?)?;
    m.add_function(wrap_pyfunction!(qmix_subspace_target, m)?)?;
    m.add_function(wrap_pyfunction!(vdn_subspace_target, m)?)?;
    m.add_function(wrap_pyfunction!(full_space_target, m)?)?;
    m.add_function(wrap_pyfunction!(discounted_returns, m)?)?;
    m.add_function(wrap_pyfunction!(td_lambda_targets, m)?)?;
    m.add_function(wrap_pyfunction!(lambda_returns, m)?)?;
    m.add_function(wrap_pyfunction!(gru_forward, m)?)?;
    m.add_function(wrap_pyfunction!(gru_backward, m)?)?;
    m.add_function(wrap_pyfunction!(drqn_step, m)?)?;
    m.add_function(wrap_pyfunction!(drqn_sequence_forward, m)?)?;
    m.add_function(wrap_pyfunction!(drqn_sequence_backward, m)?)?;
    m.add_function(wrap_pyfunction!(particle_step, m)?)?;
    Ok(())
}
