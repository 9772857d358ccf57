//! Errors of the kernels. Every failure on user input is one of these, never a panic.

use thiserror::Error;

use crate::real::Real;

/// An input the kernels refuse. The bindings map `Shape` and `Value` to Python `ValueError`.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum KernelError {
    /// A buffer's length or a dimension does not match what the other arguments imply.
    #[error("{0}")]
    Shape(String),
    /// A value outside its domain (beta < 0, gamma outside [0, 1], an action index >= K, ...).
    #[error("{0}")]
    Value(String),
    /// `avail_actions` leaves an agent with no available action.
    #[error("avail_actions: agent {agent} of state {state} has no available action")]
    NoAvailableAction { state: usize, agent: usize },
    /// `mask` excludes every entry of a row of `softmax_value`.
    #[error("mask: row {row} excludes every entry, its softmax is undefined")]
    EmptyRow { row: usize },
    /// The system refused a scratch buffer (the bindings map this to Python `MemoryError`).
    #[error("{0}")]
    Alloc(String),
}

pub type Result<T> = std::result::Result<T, KernelError>;

/// Checks that `buf` holds exactly `expected` elements.
pub(crate) fn check_len(name: &str, len: usize, expected: usize) -> Result<()> {
    if len != expected {
        return Err(KernelError::Shape(format!("{name}: expected {expected} elements, got {len}")));
    }
    Ok(())
}

/// The number of elements of a buffer of shape `dims` (sizes the caller passes as numbers), or
/// an error naming `name` if the product does not fit a usize.
pub(crate) fn elements(name: &str, dims: &[usize]) -> Result<usize> {
    dims.iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| KernelError::Value(format!("{name}: the shape {dims:?} overflows the address space")))
}

/// Checks that a scalar is finite and inside [lo, hi].
pub(crate) fn check_range(name: &str, value: f64, lo: f64, hi: f64) -> Result<()> {
    if !value.is_finite() || value < lo || value > hi {
        return Err(KernelError::Value(format!("{name} must be a finite number in [{lo}, {hi}], got {value}")));
    }
    Ok(())
}

/// Checks that beta (the inverse temperature) is finite and non-negative.
pub(crate) fn check_beta(beta: f64) -> Result<()> {
    if !beta.is_finite() || beta < 0.0 {
        return Err(KernelError::Value(format!("beta must be finite and >= 0, got {beta}")));
    }
    Ok(())
}

/// beta as the kernel's float type, checked: finite and >= 0 ([`check_beta`]) and finite in T
/// (1e39 is a fine f64 but infinite as f32). Any such beta is safe: the softmaxes compute
/// beta·(logit - max logit) <= 0, never beta·logit, which may overflow.
pub(crate) fn beta_as<T: Real>(beta: f64) -> Result<T> {
    check_beta(beta)?;
    let b = T::of(beta);
    if !b.is_finite() {
        return Err(KernelError::Value(format!(
            "beta = {beta} is not finite in {} (at most {:e})",
            std::any::type_name::<T>(),
            <T as num_traits::Float>::max_value().to_f64().unwrap_or(f64::MAX)
        )));
    }
    Ok(b)
}

/// A buffer of `len` copies of `fill`, or [`KernelError::Alloc`] (naming `what`) if the system
/// refuses the memory, instead of Rust's abort on allocation failure.
pub(crate) fn try_filled<T: Clone>(what: &str, len: usize, fill: T) -> Result<Vec<T>> {
    let mut buffer = Vec::new();
    buffer.try_reserve_exact(len).map_err(|_| KernelError::Alloc(format!("{what}: cannot allocate {len} elements of scratch")))?;
    buffer.resize(len, fill);
    Ok(buffer)
}
