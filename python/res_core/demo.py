"""`python -m res_core.demo`: RES targets on a random MPE-sized batch, with both backends timed.

A quick check that the native module works on this machine; `make train` is the real main job.
"""

from __future__ import annotations

import statistics
import time

import torch

import res_core
from res_core import reference


def _median_ms(fn, repeats: int = 30) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def main() -> None:
    torch.manual_seed(0)
    b, t, n, k, e = 32, 25, 3, 5, 32  # PyMARL batch of 32 episodes of 25 steps, predator-prey
    agent_qs = torch.randn(b, t, n, k)  # (B, T, n, K)
    target_agent_qs = torch.randn(b, t, n, k)

    def weights() -> res_core.QMixWeights:
        return res_core.QMixWeights(torch.rand(b, t, n, e), torch.randn(b, t, e), torch.rand(b, t, e), torch.randn(b, t))

    mix, target_mix = weights(), weights()
    beta = 0.05
    rust, greedy = res_core.qmix_subspace_target(agent_qs, target_agent_qs, mix, target_mix, beta, backend="rust")
    torch_values, _ = res_core.qmix_subspace_target(agent_qs, target_agent_qs, mix, target_mix, beta, backend="torch")
    print(f"RES-QMIX targets, batch (B={b}, T={t}), n={n} agents, K={k} actions, E={e}, beta={beta}")
    print("first episode, first 5 steps:", [round(x, 4) for x in rust[0, :5].tolist()])
    print("greedy joint actions:        ", greedy[0, :5].tolist())
    print(f"max |rust - torch| = {(rust - torch_values).abs().max().item():.2e}")
    rust_ms = _median_ms(lambda: res_core.qmix_subspace_target(agent_qs, target_agent_qs, mix, target_mix, beta, backend="rust"))
    torch_ms = _median_ms(lambda: reference.qmix_subspace_target(agent_qs, target_agent_qs, mix, target_mix, beta))
    print(f"median time: rust {rust_ms:.3f} ms ({res_core.get_num_threads()} threads), "
          f"torch reference {torch_ms:.3f} ms ({torch.get_num_threads()} threads), ratio {torch_ms / rust_ms:.1f}x")


if __name__ == "__main__":
    main()
