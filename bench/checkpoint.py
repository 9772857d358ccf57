#!/usr/bin/env python
"""What a checkpoint of the replay buffer costs: the packed layout against the padded one it replaced.

    python bench/checkpoint.py            # the cases below (~1-2 min, a few GB of temporary files)
    python bench/checkpoint.py --quick    # fewer rounds

res-train checkpoints every ``save_interval`` episodes (200 by default), and the checkpoint holds
the whole replay buffer, ``buffer_size`` = 5000 episodes, so that a resume is exact. Since
checkpoint format 3, ``ReplayBuffer.state_dict`` keeps each episode's filled steps only; before,
it kept every slot whole, padded to the episode limit. Each case fills a ``ReplayBuffer`` of 5000
episodes of that env's shapes with episodes of the lengths given, and times, interleaved in one
process (bench/_timing.time_row), one checkpoint written the way res-train writes it
(``rundir.save_checkpoint``, fsync included) to a temporary directory beside this script:

  * packed: ``{"buffer": buffer.state_dict()}``, what res-train writes now;
  * padded: ``{"buffer": {"data": {field: slots[:size].clone()}, ...}}``, the layout before
    (formats 1 and 2, which ``load_state_dict`` still reads).

The cases: SMAX 3m (limit 101) with the episode lengths of the experiment's RES-QMIX run late in
training (uniform over 10-20 steps, mean 15, like its buffer's 14.4) and of a random policy
(uniform 10-26, mean 18); and the paper's predator-prey (limit 25), whose episodes always run to
the limit, so that packing saves nothing there. Reported: median seconds per checkpoint, its size,
and padded over packed. Writes bench/checkpoint.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from res_core.app import rundir  # noqa: E402
from res_core.app.buffer import FIELDS, EpisodeBatch, ReplayBuffer  # noqa: E402

from _timing import fmt_ratio, fmt_time, machine_info, print_table, time_row, write_json  # noqa: E402

BUFFER_SIZE = 5000
INSERT_BATCH = 100  # episodes per insert while filling
# name -> (n_agents, n_actions, obs_dim, state_dim, episode_limit, lowest length, highest length)
CASES = {
    "smax 3m, late training": (3, 8, 75, 72, 101, 10, 20),
    "smax 3m, random policy": (3, 8, 75, 72, 101, 10, 26),
    "paper predator_prey (always full)": (3, 5, 16, 62, 25, 25, 25),
}


def filled_buffer(shape: tuple, seed: int = 0) -> ReplayBuffer:
    """A ReplayBuffer of BUFFER_SIZE random episodes with lengths uniform in [lo, hi]."""
    n, k, d, s, limit, lo, hi = shape
    buffer = ReplayBuffer(BUFFER_SIZE, n, k, d, s, limit)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(BUFFER_SIZE // INSERT_BATCH):
        B = INSERT_BATCH
        lengths = torch.randint(lo, hi + 1, (B,), generator=gen)  # (B,)
        filled = (torch.arange(limit) < lengths[:, None]).float()  # (B, T)
        buffer.insert(EpisodeBatch(
            obs=torch.randn(B, limit + 1, n, d, generator=gen), state=torch.randn(B, limit + 1, s, generator=gen),
            avail=torch.rand(B, limit + 1, n, k, generator=gen) < 0.8,
            actions=torch.randint(k, (B, limit, n), generator=gen), reward=torch.randn(B, limit, generator=gen),
            terminated=torch.zeros(B, limit), filled=filled))
    return buffer


def padded_state_dict(buffer: ReplayBuffer) -> dict:
    """The buffer's checkpoint as formats 1 and 2 wrote it: every stored slot whole."""
    return {"data": {f: buffer.data[f][: buffer.size].clone() for f in FIELDS}, "index": buffer.index,
            "size": buffer.size, "episodes_seen": buffer.episodes_seen}


class Saver:
    """One call: one checkpoint of the buffer, written atomically to ``path``; returns its bytes."""

    def __init__(self, buffer: ReplayBuffer, layout: str, path: Path) -> None:
        self.buffer, self.layout, self.path = buffer, layout, path

    def __call__(self) -> int:
        sd = self.buffer.state_dict() if self.layout == "packed" else padded_state_dict(self.buffer)
        rundir.save_checkpoint({"buffer": sd}, self.path)
        return self.path.stat().st_size


def check_round_trip(buffer: ReplayBuffer, shape: tuple, path: Path) -> None:
    """The packed checkpoint restores every slot bit for bit (else the timing would mean nothing)."""
    restored = ReplayBuffer(BUFFER_SIZE, *shape[:5])
    restored.load_state_dict(torch.load(path, weights_only=True)["buffer"])
    for f in FIELDS:
        if not torch.equal(restored.data[f], buffer.data[f]):
            raise SystemExit(f"checkpoint: the packed buffer's field {f!r} did not round-trip")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer rounds")
    parser.add_argument("--out", default=os.path.join(HERE, "checkpoint.json"))
    args = parser.parse_args()
    rounds, budget = (3, 20.0) if args.quick else (9, 60.0)
    machine = machine_info()
    rows, table = [], []
    with tempfile.TemporaryDirectory(dir=HERE, prefix=".checkpoint-") as tmp:
        for case, shape in CASES.items():
            buffer = filled_buffer(shape)
            variants = {layout: Saver(buffer, layout, Path(tmp) / f"{layout}.pt") for layout in ("padded", "packed")}
            sizes: dict = {}
            timings = time_row(variants, min_sample_s=0.0, rounds=rounds, min_rounds=3, budget_s=budget,
                               warmup_calls=1, slow_s=60.0, outputs=sizes)
            check_round_trip(buffer, shape, Path(tmp) / "packed.pt")
            lengths = buffer.data["filled"].sum(1)
            for layout, tm in timings.items():
                ratio = timings["padded"].median / tm.median
                rows.append({"case": case, "layout": layout, "seconds_per_checkpoint": tm.median, "p25": tm.p25,
                             "p75": tm.p75, "rounds": tm.rounds, "bytes": sizes[layout],
                             "mean_episode_length": float(lengths.mean()), "episode_limit": shape[4],
                             "padded_over_this": ratio})
                table.append([case, layout, fmt_time(tm.median), f"{sizes[layout] / 1e6:,.0f} MB", fmt_ratio(ratio)])
            del buffer
    print(f"\nOne checkpoint of a {BUFFER_SIZE}-episode replay buffer, written atomically (medians)\n")
    print_table(["case", "layout", "time per checkpoint", "size", "padded / this"], table)
    machine["loadavg_at_end"] = os.getloadavg()
    write_json(args.out, {"machine": machine, "buffer_size": BUFFER_SIZE, "rows": rows})
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
