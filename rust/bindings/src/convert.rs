//! The checks and conversions between numpy arrays and the kernels' flat buffers.
//!
//! Every input goes through [`view`] (numpy array, dtype, number of dimensions, C-contiguity)
//! and [`expect_shape`] before [`slice`] hands the kernels its memory; every output is an
//! [`Output`], allocated fallibly and returned as a numpy array of its shape without a copy;
//! [`run`] releases the GIL around the kernel and maps [`KernelError`]s to Python exceptions;
//! [`float_pyfunction!`] writes the float32/float64 dispatch of a generic body.

use std::ops::{Deref, DerefMut};

use numpy::ndarray::{ArrayD, IxDyn};
use numpy::{Element, PyArray, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::exceptions::{PyMemoryError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use res_core_kernels as kernels;
use res_core_kernels::KernelError;

use crate::pool::pool;

// ---------------------------------------------------------------------------------------------
// Inputs

/// A read-only, C-contiguous view of `obj` as an array of `T` with `ndim` dimensions.
pub(crate) fn view<'py, T: Element>(obj: &Bound<'py, PyAny>, name: &str, ndim: usize) -> PyResult<PyReadonlyArrayDyn<'py, T>> {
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

/// The memory of a checked view, row-major.
pub(crate) fn slice<'a, T: Element>(array: &'a PyReadonlyArrayDyn<'_, T>, name: &str) -> PyResult<&'a [T]> {
    array.as_slice().map_err(|e| PyValueError::new_err(format!("{name}: {e}")))
}

/// Fails unless `array`'s shape equals `expected`.
pub(crate) fn expect_shape<T: Element>(array: &PyReadonlyArrayDyn<'_, T>, name: &str, expected: &[usize]) -> PyResult<()> {
    if array.shape() != expected {
        return Err(PyValueError::new_err(format!("{name}: expected shape {expected:?}, got {:?}", array.shape())));
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Dtype dispatch

/// The float dtype of `obj` (float32 or float64), for dispatch.
pub(crate) enum Float {
    F32,
    F64,
}

pub(crate) fn float_kind(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Float> {
    if obj.cast::<PyArrayDyn<f32>>().is_ok() {
        Ok(Float::F32)
    } else if obj.cast::<PyArrayDyn<f64>>().is_ok() {
        Ok(Float::F64)
    } else {
        let got = obj.cast::<PyUntypedArray>().map(|a| a.dtype().to_string()).unwrap_or_else(|_| type_name(obj));
        Err(PyTypeError::new_err(format!("{name}: expected float32 or float64, got {got}")))
    }
}

/// A `#[pyfunction]` over float32 or float64 arrays, written once as a body generic in `T`:
///
/// ```ignore
/// float_pyfunction! {
///     /// docs
///     #[pyo3(signature = (x, y=None))]
///     fn name<'py, T: dtype_of(x)>(py: Python<'py>, x: &Bound<'py, PyAny>, ...) -> Ret { body }
/// }
/// ```
///
/// expands to `fn name<'py>(py, x, ...) -> PyResult<Ret>` that compiles `body` for `T = f32` and
/// `T = f64` (`T: Real + Element`) and runs the one matching `x`'s dtype; any other dtype is a
/// `TypeError` naming `x`. `Ret` must not depend on `T`: the body returns its arrays as
/// `Bound<'py, PyAny>` (see [`Output::into_any`]).
macro_rules! float_pyfunction {
    (
        $(#[$attr:meta])*
        fn $name:ident<$lt:lifetime, $T:ident: dtype_of($lead:ident)>($py:ident: Python<$lt2:lifetime> $(, $arg:ident: $ty:ty)* $(,)?)
            -> $ret:ty
        $body:block
    ) => {
        #[pyo3::pyfunction]
        $(#[$attr])*
        #[allow(clippy::too_many_arguments)]
        fn $name<$lt>($py: pyo3::Python<$lt2> $(, $arg: $ty)*) -> pyo3::PyResult<$ret> {
            #[allow(clippy::too_many_arguments)]
            fn generic<$lt, $T: res_core_kernels::Real + numpy::Element>($py: pyo3::Python<$lt2> $(, $arg: $ty)*) -> pyo3::PyResult<$ret>
                $body
            match $crate::convert::float_kind($lead, stringify!($lead))? {
                $crate::convert::Float::F32 => generic::<f32>($py $(, $arg)*),
                $crate::convert::Float::F64 => generic::<f64>($py $(, $arg)*),
            }
        }
    };
}
pub(crate) use float_pyfunction;

// ---------------------------------------------------------------------------------------------
// Outputs

/// A zero-filled output buffer of a row-major `shape`, which a kernel fills through `&mut [T]`
/// (deref) and [`Output::into_array`] hands to Python as an array of that shape.
pub(crate) struct Output<T> {
    data: Vec<T>,
    shape: Vec<usize>,
}

impl<T: Clone> Output<T> {
    /// The buffer for `what` (the function and, when a size argument alone decides it, that
    /// argument), allocated fallibly: a size whose byte count overflows the address space is a
    /// `ValueError`, an allocation the system refuses a `MemoryError` (instead of Rust's abort on
    /// allocation failure). Sizes depend on user input (`subspace_mask`'s `n_actions` on nothing
    /// else), so every output goes through here.
    pub(crate) fn new(what: &str, shape: &[usize], zero: T) -> PyResult<Self> {
        let too_big = || PyValueError::new_err(format!("{what}: an output of shape {shape:?} exceeds the address space"));
        let len = shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d)).ok_or_else(too_big)?;
        // bytes over the nonzero dims, as numpy counts them: numpy refuses an empty array whose
        // other dims overflow, a failure the numpy crate's constructor does not check (a crash)
        let bytes = shape
            .iter()
            .filter(|&&d| d != 0)
            .try_fold(std::mem::size_of::<T>(), |acc, &d| acc.checked_mul(d))
            .filter(|&b| b <= isize::MAX as usize)
            .ok_or_else(too_big)?;
        let mut data = Vec::new();
        data.try_reserve_exact(len)
            .map_err(|_| PyMemoryError::new_err(format!("{what}: cannot allocate the output of shape {shape:?} ({bytes} bytes)")))?;
        data.resize(len, zero);
        Ok(Self { data, shape: shape.to_vec() })
    }
}

impl<T> Output<T> {
    /// The same buffer under another shape of as many elements (checked by `into_array`).
    pub(crate) fn reshaped(mut self, shape: &[usize]) -> Self {
        self.shape = shape.to_vec();
        self
    }
}

impl<T: Element> Output<T> {
    /// The buffer as a numpy array of its shape, owning the memory (no copy, no reshape call).
    pub(crate) fn into_array(self, py: Python<'_>) -> PyResult<Bound<'_, PyArrayDyn<T>>> {
        // cannot fail: `new` sized the buffer from this shape; an error rather than a panic anyway
        let array = ArrayD::from_shape_vec(IxDyn(&self.shape), self.data)
            .map_err(|e| PyValueError::new_err(format!("an output of shape {:?}: {e}", self.shape)))?;
        Ok(PyArray::from_owned_array(py, array))
    }

    /// [`Output::into_array`] with the element type erased, so both dtype arms agree.
    pub(crate) fn into_any(self, py: Python<'_>) -> PyResult<Bound<'_, PyAny>> {
        Ok(self.into_array(py)?.into_any())
    }
}

impl<T> Deref for Output<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        &self.data
    }
}

impl<T> DerefMut for Output<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        &mut self.data
    }
}

// ---------------------------------------------------------------------------------------------
// Running a kernel

/// Runs `work` with the GIL released on the calling thread, joined by res_core's pool workers
/// when `share` (the job is worth it) and the pool has more than one thread. The caller never
/// waits for a worker to wake (`pool.install` would: 7 µs when that vCPU is busy, 50–100 µs when
/// it is idle, more than a small job takes). Kernel errors become `MemoryError` (a refused
/// scratch allocation) or `ValueError`.
pub(crate) fn run<R: Send>(py: Python<'_>, share: bool, work: impl FnOnce() -> Result<R, KernelError> + Send) -> PyResult<R> {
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
