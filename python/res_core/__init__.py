"""res_core: fast, exact RES targets (Regularized Softmax deep multi-agent Q-learning,
Pan et al., NeurIPS 2021) for PyMARL-family learners.

The operators take torch tensors and run in Rust on CPU (pure PyTorch on CUDA); see
`res_core.ops` for the equations and shapes, `res_core.reference` for the PyTorch version and
`res_core.compat` for PyMARL adapters.
"""

from . import ops
from .ops import (
    QMixWeights,
    discounted_returns,
    drqn_sequence,
    drqn_step,
    full_space_target,
    get_num_threads,
    greedy_actions,
    gru_sequence,
    lambda_returns,
    qmix_subspace_target,
    set_num_threads,
    softmax_value,
    subspace_mask,
    subspace_utilities,
    td_lambda_targets,
    vdn_subspace_target,
)

__version__ = "0.1.0"

__all__ = list(ops.__all__)  # the operators, QMixWeights and the thread controls
