//! Errors of the kernels. Every failure on user input is one of these, never a panic.

use thiserror::Error;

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
}

pub type Result<T> = std::result::Result<T, KernelError>;

/// Checks that `buf` holds exactly `expected` elements.
pub(crate) fn check_len(name: &str, len: usize, expected: usize) -> Result<()> {
    if len != expected {
        return Err(KernelError::Shape(format!("{name}: expected {expected} elements, got {len}")));
    }
    Ok(())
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
