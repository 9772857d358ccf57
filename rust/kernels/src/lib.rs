//! res_core kernels: the target computations of RES (Regularized Softmax deep multi-agent
//! Q-learning, Pan et al., NeurIPS 2021) on flat row-major buffers, generic over f32 and f64.
//!
//! No pyo3 here: the bindings crate converts arrays, maps [`KernelError`] to Python exceptions and
//! picks the rayon pool. Every kernel validates its buffers first and never panics on user input;
//! work is split over tasks of consecutive states (rayon's current pool, or the calling thread:
//! see [`tasks`]), one state per sequential loop, so results are bitwise independent of the
//! thread count.

pub mod drqn;
pub mod drqn_sequence;
pub mod error;
pub mod gru;
pub mod jax_random;
mod packed;
pub mod particle;
pub mod qmix;
pub mod real;
#[cfg(test)]
mod regressions;
pub mod returns;
mod scratch;
pub mod smax;
pub mod softmax;
pub mod subspace;
pub mod tasks;
pub mod vdn;

pub use drqn::{drqn_step, DrqnDims, DrqnParams};
pub use drqn_sequence::{drqn_sequence_backward, drqn_sequence_forward, DrqnSaved, DrqnSequenceDims};
pub use error::{KernelError, Result};
pub use gru::{gru_backward, gru_forward, GruDims};
pub use particle::{particle_step, ParticleDims, ParticleOut, ParticleTables};
pub use qmix::{full_space_target, joint_action_count, qmix_subspace_target, QMixWeights};
pub use real::Real;
pub use returns::{discounted_returns, lambda_returns, td_lambda_targets};
pub use softmax::softmax_value;
pub use subspace::{greedy_actions, subspace_mask, subspace_utilities, validate_avail, Dims};
pub use tasks::on_calling_thread;
pub use vdn::vdn_subspace_target;
