"""Train the RES family (and its baselines) on a multi-agent particle task: one readable loop.

    from res_core.learn import TrainConfig, resolve
    from res_core.train import train
    train(resolve(TrainConfig(env="predator_prey", algo="res_qmix", t_max=20_000, out="runs/pp")))

The loop, per episode (PyMARL's episode runner, one episode per training step):
  1. roll out one epsilon-greedy episode with the current DRQN, environment seed f(run seed, episode);
  2. store it in the episode replay buffer;
  3. once the buffer holds batch_size episodes: sample a batch, one learner step (targets through the
     res_core operators; hard target update every target_update_interval episodes);
  4. every test_interval steps: greedy test episodes, their returns, and q_estimate vs true_return;
  5. every log_interval steps: one line of metrics.jsonl (appended and flushed);
  6. every save_interval episodes: checkpoint.pt, replaced atomically.
On t_max, Ctrl-C or SIGTERM: a final checkpoint, a final metrics line (marked "final", dropped on
resume), the plots. A non-finite loss stops the run and keeps the last good checkpoint.

The run directory (its files, the writer's lock, the resume checks) is owned by res_core.rundir:
one process at a time writes it, a fresh run refuses a directory that is not a run of ours, and a
resume refuses a checkpoint whose config differs from the run's.

Reproducibility: torch.manual_seed(seed) before the networks are built, and one numpy Generator per
purpose (exploration, batch sampling), derived from the seed; each episode's environment seed is
derived from (seed, purpose, episode index). All of it is saved in the checkpoint, so a resumed run
continues exactly like one that was never stopped (same seed, machine and thread count).
"""
from __future__ import annotations

import dataclasses
import platform
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
import torch

import res_core
from res_core import rundir
from res_core.learn.buffer import EpisodeBatch, EpisodeRecorder, ReplayBuffer
from res_core.learn.config import TrainConfig, check_memory, validate
from res_core.learn.learner import Learner, NonFiniteLossError, value_estimates
from res_core.rundir import (  # noqa: F401 - re-exported under their old names
    CHECKPOINT, CHECKPOINT_FORMAT, CONFIG, DONE, METRICS, TIMING_KEYS, MetricsWriter, RunDirError,
)

# Purposes of the derived seeds / generators.
SEED_TRAIN_ENV, SEED_TEST_ENV, SEED_EXPLORE, SEED_SAMPLE = 0, 1, 2, 3

def derive_seed(seed: int, purpose: int, *index: int) -> int:
    """A 31-bit seed that depends on (run seed, purpose, index...) only."""
    return int(np.random.SeedSequence([seed, purpose, *index]).generate_state(1, np.uint32)[0] >> 1)


def epsilon_at(cfg: TrainConfig, t_env: int) -> float:
    """PyMARL's linear schedule: epsilon_start -> epsilon_finish over epsilon_anneal_time steps."""
    if cfg.epsilon_anneal_time <= 0:
        return cfg.epsilon_finish
    frac = min(1.0, t_env / cfg.epsilon_anneal_time)
    return cfg.epsilon_start + frac * (cfg.epsilon_finish - cfg.epsilon_start)


class StopTraining(Exception):
    """Raised by the loop to stop with a message (exit code 1)."""


@dataclass
class TrainResult:
    out: Path
    t_env: int
    episode: int
    reason: str  # "t_max", "signal" or "non_finite_loss"
    plots: list[Path] = field(default_factory=list)
    last_metrics: Optional[dict] = None


# ----------------------------------------------------------------------------- rollouts
def select_actions(agent_qs: torch.Tensor, avail: np.ndarray, epsilon: float, rng: Optional[np.random.Generator],
                   backend: str = "auto") -> np.ndarray:
    """Epsilon-greedy over the available actions. agent_qs (n, K), avail (n, K) -> actions (n,).

    Greedy actions come from res_core.greedy_actions. With rng None (test mode) no randomness is used.
    """
    avail_t = torch.from_numpy(avail)  # (n, K) bool
    greedy = res_core.greedy_actions(agent_qs, avail_t, backend=backend).numpy()  # (n,)
    if rng is None or epsilon <= 0.0:
        return greedy
    n, K = avail.shape
    explore = rng.random(n) < epsilon  # (n,)
    scores = np.where(avail, rng.random((n, K)), -1.0)  # (n, K): uniform among available actions
    random_actions = scores.argmax(axis=1)  # (n,)
    return np.where(explore, random_actions, greedy).astype(np.int64)


@torch.no_grad()
def run_episode(env, agent, seed: int, epsilon: float, rng: Optional[np.random.Generator],
                backend: str = "auto") -> tuple[EpisodeBatch, float]:
    """One episode with the DRQN ``agent``; returns it as a batch of one and its (undiscounted) return."""
    info = env.info
    rec = EpisodeRecorder(info.n_agents, info.n_actions, info.obs_dim, info.state_dim, info.episode_limit)
    env.reset(seed)
    hidden = agent.init_hidden(1)  # (1, n, H)
    last_actions = np.full(info.n_agents, -1, np.int64)  # (n,)
    episode_return = 0.0
    for _ in range(info.episode_limit):
        obs, state, avail = env.get_obs(), env.get_state(), env.get_avail_actions()
        rec.add_observation(obs, state, avail)
        inputs = agent.build_inputs(torch.from_numpy(obs)[None], torch.from_numpy(last_actions)[None])  # (1, n, in)
        qs, hidden = agent.step(inputs, hidden)  # (1, n, K)
        actions = select_actions(qs[0], avail, epsilon, rng, backend)  # (n,)
        reward, terminated, step_info = env.step(actions)
        # PyMARL: a step that ends the episode by the time limit is not terminal (bootstrap from s').
        rec.add_transition(actions, reward, terminated and not step_info.get("episode_limit", False))
        episode_return += reward
        last_actions = actions
        if terminated or step_info.get("episode_limit", False):
            break
    rec.add_observation(env.get_obs(), env.get_state(), env.get_avail_actions())  # s' of the last step
    return rec.to_batch(), episode_return


def concat_batches(batches: list[EpisodeBatch]) -> EpisodeBatch:
    return EpisodeBatch(**{f.name: torch.cat([getattr(b, f.name) for b in batches]) for f in dataclasses.fields(EpisodeBatch)})


@torch.no_grad()
def run_test_round(cfg: TrainConfig, env, learner: Learner, test_round_index: int) -> dict[str, Any]:
    """Greedy test episodes: returns, and the mixer's Q_tot of the taken joint actions against the
    discounted return actually collected from each step (q_estimate, true_return)."""
    batches, returns = [], []
    for i in range(cfg.test_nepisode):
        seed = derive_seed(cfg.seed, SEED_TEST_ENV, test_round_index, i)
        ep, ret = run_episode(env, learner.agent, seed, epsilon=0.0, rng=None, backend=cfg.backend)
        batches.append(ep)
        returns.append(ret)
    batch = concat_batches(batches)  # (E, T+1, ...)
    q_tot = learner.chosen_q_tot(batch)  # (E, T)
    est = value_estimates(q_tot, batch.reward, batch.filled, cfg.gamma, cfg.backend)
    return {"test_return_mean": float(np.mean(returns)), "test_return_std": float(np.std(returns)), **est}


# ----------------------------------------------------------------------------- files
def atomic_torch_save(obj: Any, path: Path) -> None:
    """Write a checkpoint atomically (res_core.rundir.save_checkpoint: tmp + fsync + os.replace)."""
    rundir.save_checkpoint(obj, path)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A checked res-train checkpoint (res_core.rundir.load_checkpoint); RunDirError if unusable."""
    return rundir.load_checkpoint(path)


def versions() -> dict[str, str]:
    v = {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
         "res_core": getattr(res_core, "__version__", "unknown")}
    try:
        from importlib.metadata import version
        v["mpe2"] = version("mpe2")
    except Exception:  # noqa: BLE001 - optional
        pass
    return v


def write_config(out: Path, cfg: TrainConfig) -> None:
    """RUN_DIR/config.json: the resolved config and the versions it ran with."""
    rundir.write_config(out, dataclasses.asdict(cfg), {
        "versions": versions(), "seed": cfg.seed, "platform": platform.platform(), "torch_threads": torch.get_num_threads()})


# ----------------------------------------------------------------------------- the loop
def _default_make_env(cfg: TrainConfig, seed: int):
    from res_core.envs import make_env
    return make_env(cfg.env, opponent=cfg.opponent, sticky_prob=cfg.sticky_prob, seed=seed)


def train(cfg: TrainConfig, *, resume: bool = False,
          make_env: Optional[Callable[[TrainConfig, int], Any]] = None,
          stop_after_episodes: Optional[int] = None, plots: bool = True,
          learner_cls: type[Learner] = Learner) -> TrainResult:
    """Train with a resolved config (``res_core.learn.resolve``); ``resume`` continues cfg.out.

    ``make_env(cfg, seed)`` builds an environment (default: res_core.envs.make_env).
    ``learner_cls`` is the learner to build: a ``Learner`` subclass with its constructor, e.g. an
    alternative target for a benchmark (bench/update.py).
    ``stop_after_episodes`` simulates a Ctrl-C after that many episodes of this call (tests).
    ``plots`` False skips the plots at the end (res-plot draws them later).

    Raises ConfigError (bad settings, sizes beyond this machine's memory), RunDirError (cfg.out
    cannot be written: a file, a foreign directory, another writer, an unusable checkpoint, a full
    disk) or StopTraining (a non-finite loss).
    """
    validate(cfg)
    make_env = make_env or _default_make_env
    out = Path(cfg.out)
    ckpt_path = out / CHECKPOINT

    # --- seeding (before any network is built) ---
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    if hasattr(res_core, "set_num_threads"):
        res_core.set_num_threads(cfg.threads)
    rng_explore = np.random.Generator(np.random.PCG64(np.random.SeedSequence([cfg.seed, SEED_EXPLORE])))
    rng_sample = np.random.Generator(np.random.PCG64(np.random.SeedSequence([cfg.seed, SEED_SAMPLE])))

    # --- environments, learner, buffer ---
    env = make_env(cfg, derive_seed(cfg.seed, SEED_TRAIN_ENV))
    test_env = make_env(cfg, derive_seed(cfg.seed, SEED_TEST_ENV))
    info = env.info
    try:
        check_memory(cfg, info.n_agents, info.n_actions, info.obs_dim, info.state_dim, info.episode_limit)
        lock = rundir.claim(out, resume=resume)  # the one writer of out from here on
    except BaseException:
        env.close()
        test_env.close()
        raise
    try:
        return _train_locked(cfg, resume, out, ckpt_path, env, test_env, rng_explore, rng_sample,
                             stop_after_episodes, plots, learner_cls)
    finally:
        lock.release()


def _train_locked(cfg: TrainConfig, resume: bool, out: Path, ckpt_path: Path, env, test_env,
                  rng_explore: np.random.Generator, rng_sample: np.random.Generator,
                  stop_after_episodes: Optional[int], plots: bool, learner_cls: type[Learner]) -> TrainResult:
    """The body of ``train`` once ``out`` is locked."""
    info = env.info
    learner = learner_cls(cfg, info.n_agents, info.n_actions, info.obs_dim, info.state_dim)
    buffer = ReplayBuffer(cfg.buffer_size, info.n_agents, info.n_actions, info.obs_dim, info.state_dim, info.episode_limit)

    # --- counters and per-interval accumulators (all checkpointed) ---
    c = {"t_env": 0, "episode": 0, "last_log_t": 0, "last_test_t": 0, "test_rounds": 0, "last_save_episode": 0}
    acc: dict[str, Any] = {"returns": [], "train_stats": []}
    last_test: dict[str, Any] = {}

    try:
        if resume:
            ck = rundir.load_checkpoint(ckpt_path)
            rundir.check_checkpoint_matches(ck, dataclasses.asdict(cfg), ckpt_path)
            try:
                learner.load_state_dict(ck["learner"])
                buffer.load_state_dict(ck["buffer"])
                torch.set_rng_state(ck["rng"]["torch"])
                rng_explore.bit_generator.state = ck["rng"]["explore"]
                rng_sample.bit_generator.state = ck["rng"]["sample"]
            except (KeyError, ValueError, RuntimeError, TypeError) as e:
                first = (str(e).splitlines() or [type(e).__name__])[0][:160]
                raise RunDirError(f"{ckpt_path} does not fit this run ({cfg.algo} on {cfg.env}): {first}") from None
            c.update(ck["counters"])
            acc = ck["acc"]
            last_test = ck["last_test"]
            metrics = MetricsWriter(out / METRICS, keep_rows=int(ck["metrics_lines"]))
        else:
            metrics = MetricsWriter(out / METRICS, keep_rows=None)
        write_config(out, cfg)
    except BaseException:
        env.close()
        test_env.close()
        raise

    def save_checkpoint() -> None:
        c["last_save_episode"] = c["episode"]
        atomic_torch_save({
            "format": CHECKPOINT_FORMAT,
            "config": dataclasses.asdict(cfg),
            "learner": learner.state_dict(),
            "buffer": buffer.state_dict(),
            "rng": {"torch": torch.get_rng_state(), "explore": rng_explore.bit_generator.state,
                    "sample": rng_sample.bit_generator.state},
            "counters": dict(c),
            "acc": {"returns": list(acc["returns"]), "train_stats": [dict(s) for s in acc["train_stats"]]},
            "last_test": dict(last_test),
            "metrics_lines": metrics.n_rows,
        }, ckpt_path)

    # --- Ctrl-C / SIGTERM: finish the current episode, checkpoint, exit cleanly ---
    stop = {"requested": False}

    def on_signal(signum, frame):  # noqa: ARG001
        if stop["requested"] and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C: stop now (the last checkpoint stays intact)
        stop["requested"] = True
        print(f"\nres-train: signal {signum}: stopping after this episode and writing a checkpoint "
              "(Ctrl-C again to stop at once)", file=sys.stderr)

    old_handlers = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            old_handlers[sig] = signal.signal(sig, on_signal)
        except ValueError:  # not the main thread
            pass

    def log_row(final: bool) -> dict[str, Any]:
        stats = acc["train_stats"]
        mean = lambda k: float(np.mean([s[k] for s in stats])) if stats else None  # noqa: E731
        elapsed = max(time.perf_counter() - timer["t0"], 1e-9)
        row = {
            "t_env": c["t_env"], "episode": c["episode"],
            "return_mean": float(np.mean(acc["returns"])) if acc["returns"] else None,
            "return_std": float(np.std(acc["returns"])) if acc["returns"] else None,
            "n_episodes": len(acc["returns"]),
            **{k: last_test.get(k) for k in ("test_return_mean", "test_return_std", "q_estimate", "true_return", "bias", "normalized_bias")},
            "test_t_env": last_test.get("t_env"),
            "loss": mean("loss"), "td_error_abs": mean("td_error_abs"), "reg_loss": mean("reg_loss"),
            "q_taken_mean": mean("q_taken_mean"), "target_mean": mean("target_mean"), "grad_norm": mean("grad_norm"),
            "n_updates": learner.n_updates,
            "epsilon": epsilon_at(cfg, c["t_env"]),
            "steps_per_s": (c["t_env"] - timer["t_env0"]) / elapsed,
            "update_ms": float(np.mean(timer["update_ms"])) if timer["update_ms"] else None,
            "time_s": time.perf_counter() - timer["start"],
            "final": final,
        }
        timer["t0"], timer["t_env0"], timer["update_ms"] = time.perf_counter(), c["t_env"], []
        acc["returns"], acc["train_stats"] = [], []
        return row

    timer = {"start": time.perf_counter(), "t0": time.perf_counter(), "t_env0": c["t_env"], "update_ms": []}
    progress = None
    if cfg.progress:
        from tqdm import tqdm
        progress = tqdm(total=cfg.t_max, initial=min(c["t_env"], cfg.t_max), unit="step", dynamic_ncols=True,
                        desc=f"{cfg.algo} {cfg.env}", file=sys.stderr)

    rundir.clear_done(out)  # a resumed run is unfinished until it reaches its new t_max
    reason, episodes_this_call, row = "t_max", 0, None
    try:
        while c["t_env"] < cfg.t_max:
            # 1. one epsilon-greedy episode
            epsilon = epsilon_at(cfg, c["t_env"])
            seed = derive_seed(cfg.seed, SEED_TRAIN_ENV, c["episode"])
            episode, ep_return = run_episode(env, learner.agent, seed, epsilon, rng_explore, cfg.backend)
            steps = int(episode.filled.sum().item())
            # 2. store it
            buffer.insert(episode)
            c["t_env"] += steps
            c["episode"] += 1
            episodes_this_call += 1
            acc["returns"].append(ep_return)
            # 3. one learner step
            if buffer.can_sample(cfg.batch_size):
                batch = buffer.sample(cfg.batch_size, rng_sample)  # (B, T+1, ...)
                t0 = time.perf_counter()
                try:
                    stats = learner.train(batch, c["episode"])
                except NonFiniteLossError as e:
                    reason = "non_finite_loss"
                    good = f"{ckpt_path} ({rundir.describe_checkpoint(ckpt_path)})" if ckpt_path.exists() else "none was written yet"
                    raise StopTraining(
                        f"stopping: {e} at t_env={c['t_env']}, episode={c['episode']}. "
                        f"Nothing was saved after it; the last good checkpoint is {good}. "
                        f"Try a smaller --lr, --grad-norm-clip or --res-beta, then --resume (or start anew).") from None
                timer["update_ms"].append(1000 * (time.perf_counter() - t0))
                acc["train_stats"].append(stats)
            # 4. greedy test episodes: returns and value estimates
            if cfg.test_nepisode > 0 and c["t_env"] - c["last_test_t"] >= cfg.test_interval:
                last_test = {**run_test_round(cfg, test_env, learner, c["test_rounds"]), "t_env": c["t_env"]}
                c["test_rounds"] += 1
                c["last_test_t"] = c["t_env"]
            # 5. metrics line
            if c["t_env"] - c["last_log_t"] >= cfg.log_interval:
                row = log_row(final=False)
                metrics.write(row)
                c["last_log_t"] = c["t_env"]
            # 6. checkpoint
            if c["episode"] - c["last_save_episode"] >= cfg.save_interval:
                save_checkpoint()
            if progress is not None:
                progress.update(min(c["t_env"], cfg.t_max) - progress.n)
                progress.set_postfix(eps=f"{epsilon:.2f}", ret=f"{np.mean(acc['returns'] or [ep_return]):.1f}",
                                     test=f"{last_test.get('test_return_mean', float('nan')):.1f}", refresh=False)
            if stop_after_episodes is not None and episodes_this_call >= stop_after_episodes:
                stop["requested"] = True
            if stop["requested"]:
                reason = "signal"
                break

        # --- the end (t_max or a signal): checkpoint, then a final line that resume drops ---
        save_checkpoint()
        if acc["returns"] or c["last_log_t"] != c["t_env"]:
            if cfg.test_nepisode > 0 and c["last_test_t"] != c["t_env"]:
                last_test = {**run_test_round(cfg, test_env, learner, c["test_rounds"]), "t_env": c["t_env"]}
            row = log_row(final=True)
            metrics.write(row)
    finally:
        if progress is not None:
            progress.close()
        metrics.close()
        env.close()
        test_env.close()
        for sig, h in old_handlers.items():
            signal.signal(sig, h)

    plot_paths: list[Path] = []
    if plots:
        try:
            from res_core.plots import plot_runs
            plot_paths = plot_runs([out], out / rundir.PLOTS)
        except ImportError as e:  # matplotlib missing: training results are still complete
            print(f"res-train: no plots ({e}); install matplotlib and run res-plot {out}", file=sys.stderr)
        except (OSError, RunDirError) as e:  # the run itself is complete and checkpointed
            print(f"res-train: warning: no plots ({e}); run res-plot {out} later", file=sys.stderr)
    if reason == "t_max":
        rundir.write_done(out, {"reason": reason, "t_env": c["t_env"], "episode": c["episode"], "time": time.time()})
    return TrainResult(out=out, t_env=c["t_env"], episode=c["episode"], reason=reason, plots=plot_paths, last_metrics=row)
