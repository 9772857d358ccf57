"""Train the RES family (and its baselines) on a team environment: one loop for every suite.

    from res_core.app import TrainConfig, resolve, train
    train(resolve(TrainConfig(env="predator_prey", algo="res_qmix", t_max=20_000, out="runs/pp")))

Per iteration (``train`` reads it top to bottom):
  1. collect batch_size_run epsilon-greedy episodes in lockstep (``collect``; one batched DRQN step
     for all of them per env step), each from its own seeds (``seeding``);
  2. store them in the episode replay buffer;
  3. learner updates once the buffer holds batch_size episodes: runner "episode", one per collected
     episode (the paper's update-to-data ratio); runner "parallel", one per rollout (PyMARL's
     parallel runner); hard target update every target_update_interval episodes;
  4. every test_interval steps a test round (``evaluate.evaluate``): greedy returns, and Q_tot
     against the cut return and, where the env continues past its limit, the continued value
     (every true_value_interval-th round);
  5. every log_interval steps a metrics.jsonl row (appended and flushed);
  6. every save_interval episodes checkpoint.pt (``state.checkpoint``), replaced atomically.
On t_max, Ctrl-C or SIGTERM: a final checkpoint, a final metrics row (marked "final", dropped on
resume), the plots. A non-finite loss stops the run and keeps the last good checkpoint.

Reproducibility: torch.manual_seed(seed) before the networks are built; every episode's streams
(world, opponents, sticky actions, exploration) derive from (seed, purpose, episode index), so N
episodes in lockstep equal N runs of one; the buffer's sampling generator and torch's RNG are in
the checkpoint, so a resumed run continues exactly like one never stopped (same machine and
thread count).
"""
from __future__ import annotations

import dataclasses
import platform
import signal
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
import torch

import res_core
from res_core.app import provenance, rundir
from res_core.app.buffer import ReplayBuffer
from res_core.app.collect import collect
from res_core.app.config import TrainConfig, check_env_sizes, env_options, validate
from res_core.app.controller import Controller
from res_core.app.envs.registry import make_team_env
from res_core.app.errors import ConfigError, EnvWarning
from res_core.app.evaluate import evaluate
from res_core.app.learner import Learner, NonFiniteLossError
from res_core.app.metrics import BATTLE_WON_KEY, TEST_ROUND_KEYS, TIMING_KEYS  # noqa: F401 - TIMING_KEYS re-exported
from res_core.app.rundir import CHECKPOINT, CONFIG, METRICS, MetricsWriter, RunDirError
from res_core.app.seeding import sample_generator, eval_episode_seeds, train_episode_seeds
from res_core.app.state import TrainState, checkpoint, restore
from res_core.app.tensorboard import TensorBoardWriter

__all__ = ["TrainResult", "StopTraining", "train", "epsilon_at", "default_make_env", "keep_freed_memory"]


class StopTraining(Exception):
    """Raised by the loop to stop with a message (exit code 1)."""


@dataclass
class TrainResult:
    out: Path
    t_env: int
    episode: int
    reason: str  # "t_max", "signal" or "non_finite_loss"
    plots: list[Path] = field(default_factory=list)
    last_metrics: Optional[dict] = None  #: the last row this call wrote, or the file's last row if it wrote none
    steps_this_call: int = 0  #: environment steps this call trained (0: the run had reached t_max)


def epsilon_at(cfg: TrainConfig, t_env: int) -> float:
    """PyMARL's linear schedule: epsilon_start -> epsilon_finish over epsilon_anneal_time steps."""
    if cfg.epsilon_anneal_time <= 0:
        return cfg.epsilon_finish
    frac = min(1.0, t_env / cfg.epsilon_anneal_time)
    return cfg.epsilon_start + frac * (cfg.epsilon_finish - cfg.epsilon_start)


def default_make_env(cfg: TrainConfig, n_envs: int, horizon: int, train: bool):
    """The run's TeamVecEnv of ``n_envs`` episodes (``registry.make_team_env``)."""
    return make_team_env(env_options(cfg), n_envs, horizon=horizon, train=train)


# ----------------------------------------------------------------------------- the run's pieces
@dataclass
class Timers:
    """Wall-clock of the current metrics interval (not checkpointed: timings are not results)."""

    start: float = field(default_factory=time.perf_counter)
    cpu_start: float = field(default_factory=time.process_time)  # this process's CPU time (all threads)
    t0: float = field(default_factory=time.perf_counter)
    t_env0: int = 0
    ms: dict[str, list[float]] = field(default_factory=lambda: {"update": [], "rollout": [], "test": []})

    def start_interval(self, t_env: int) -> None:
        self.t0, self.t_env0 = time.perf_counter(), t_env
        self.ms = {k: [] for k in self.ms}


@dataclass
class Run:
    """One run's environments, learner, buffer, state and writer (see ``train``)."""

    cfg: TrainConfig
    out: Path
    train_env: Any
    test_env: Any  # None without test episodes
    learner: Learner
    buffer: ReplayBuffer
    controller: Controller
    rng_sample: np.random.Generator
    state: TrainState
    metrics: MetricsWriter
    tensorboard: Optional[TensorBoardWriter] = None  # --use-tensorboard
    timers: Timers = field(default_factory=Timers)

    def save(self) -> None:
        self.state.last_save_episode = self.state.episode
        rundir.save_checkpoint(checkpoint(self.cfg, self.state, self.learner, self.buffer, self.rng_sample,
                                          self.metrics.n_rows), self.out / CHECKPOINT)

    def close(self) -> None:
        self.metrics.close()
        if self.tensorboard is not None:
            self.tensorboard.close()
        for env in (self.train_env, self.test_env):
            if env is not None:
                env.close()


def test_round_keys(env) -> tuple[str, ...]:
    """The test-round keys of a run's metrics rows: the win rate only where the env fights battles
    (smax), so the rows of every other suite keep the keys (and bytes) they always had."""
    return TEST_ROUND_KEYS if hasattr(env, "battle_won") else tuple(k for k in TEST_ROUND_KEYS if k != BATTLE_WON_KEY)


def metrics_row(run: Run, final: bool) -> dict[str, Any]:
    """The metrics row of the interval since the last one (no side effects)."""
    st, timers, now = run.state, run.timers, time.perf_counter()
    mean = lambda k: float(np.mean([s[k] for s in st.train_stats])) if st.train_stats else None  # noqa: E731
    ms = {k: float(np.mean(v)) if v else None for k, v in timers.ms.items()}
    return {
        "t_env": st.t_env, "episode": st.episode,
        "return_mean": float(np.mean(st.returns)) if st.returns else None,
        "return_std": float(np.std(st.returns)) if st.returns else None,
        "n_episodes": len(st.returns),
        **{k: st.last_test.get(k) for k in test_round_keys(run.train_env)},
        "test_t_env": st.last_test.get("t_env"),
        **{k: mean(k) for k in ("loss", "td_error_abs", "reg_loss", "q_taken_mean", "target_mean", "grad_norm")},
        "n_updates": run.learner.n_updates,
        "epsilon": epsilon_at(run.cfg, st.t_env),
        "steps_per_s": (st.t_env - timers.t_env0) / max(now - timers.t0, 1e-9),
        "update_ms": ms["update"], "rollout_ms": ms["rollout"], "test_ms": ms["test"],
        "time_s": now - timers.start, "cpu_s": time.process_time() - timers.cpu_start,
        "final": final,
    }


def write_row(run: Run, final: bool) -> dict[str, Any]:
    """Append the interval's metrics row and start the next interval."""
    row = metrics_row(run, final)
    run.metrics.write(row)
    if run.tensorboard is not None:
        run.tensorboard.write(row)
    run.state.last_log_t = run.state.t_env
    run.state.start_interval()
    run.timers.start_interval(run.state.t_env)
    return row


def run_test_round(run: Run, final: bool = False) -> dict[str, Any]:
    """cfg.test_nepisode greedy episodes; continued past the limit in rounds k·true_value_interval
    (1-based: with the defaults every 10 000 steps, so a budget that is a multiple of it ends on a
    measured round, and the untrained first round is not paid for) and in a final round."""
    cfg, st, t0 = run.cfg, run.state, time.perf_counter()
    measure = cfg.true_value_horizon > 0 and (final or (st.test_rounds + 1) % cfg.true_value_interval == 0)
    result = evaluate(run.test_env, run.learner, eval_episode_seeds(cfg.seed, st.test_rounds, cfg.test_nepisode),
                        continue_steps=cfg.true_value_horizon if measure else 0,
                        restart_every=run.test_env.info.episode_limit if cfg.true_value_recurrent == "restart" else None)
    run.timers.ms["test"].append(1000 * (time.perf_counter() - t0))
    return {**result, "t_env": st.t_env}


def update_episodes(cfg: TrainConfig, first_episode: int, episode: int, buffer: ReplayBuffer) -> list[int]:
    """The episode numbers of this rollout's learner updates. runner "episode": one per collected
    episode e, from the episode at which the buffer would have held batch_size of them (one-env
    timing); "parallel": one per rollout."""
    if cfg.runner == "parallel":
        return [episode] if buffer.can_sample(cfg.batch_size) else []
    return [e for e in range(first_episode + 1, episode + 1) if min(e, cfg.buffer_size) >= cfg.batch_size]


def learner_updates(run: Run, first_episode: int) -> None:
    """Step 3: the rollout's updates, each on a fresh batch from the buffer."""
    cfg, st = run.cfg, run.state
    for update_episode in update_episodes(cfg, first_episode, st.episode, run.buffer):
        batch = run.buffer.sample(cfg.batch_size, run.rng_sample)  # (B, T+1, ...)
        t0 = time.perf_counter()
        try:
            stats = run.learner.train(batch, update_episode)
        except NonFiniteLossError as e:
            ckpt = run.out / CHECKPOINT
            good = (f"the last good checkpoint is {ckpt} ({rundir.describe_checkpoint(ckpt)})" if ckpt.exists()
                    else "no checkpoint was written yet")
            raise StopTraining(
                f"stopping: {e} at t_env={st.t_env}, episode={st.episode}. Nothing was saved after it; {good}. "
                "Try a smaller --lr, --grad-norm-clip or --res-beta, then --resume (or start anew).") from None
        run.timers.ms["update"].append(1000 * (time.perf_counter() - t0))
        st.train_stats.append(stats)


def iterate(run: Run, stop: "StopRequest", progress, stop_after_episodes: Optional[int]) -> str:
    """Train until t_max or a stop request; returns the reason ("t_max" or "signal")."""
    cfg, st, episodes_this_call = run.cfg, run.state, 0
    while st.t_env < cfg.t_max:
        # 1. epsilon-greedy episodes in lockstep, at the epsilon of their start
        epsilon, t0 = epsilon_at(cfg, st.t_env), time.perf_counter()
        seeds, explore = train_episode_seeds(cfg.seed, st.episode, run.train_env.n_envs)
        rollout = collect(run.train_env, run.controller, seeds, explore_seeds=explore, epsilon=epsilon)
        run.timers.ms["rollout"].append(1000 * (time.perf_counter() - t0))
        # 2. store them
        run.buffer.insert(rollout.batch)
        first_episode = st.episode
        st.t_env += int(rollout.batch.filled.sum().item())
        st.episode += rollout.batch.batch_size
        episodes_this_call += rollout.batch.batch_size
        st.returns.extend(rollout.returns.tolist())
        # 3. learner updates
        learner_updates(run, first_episode)
        # 4. greedy test round: returns and value estimates
        if cfg.test_nepisode > 0 and st.t_env - st.last_test_t >= cfg.test_interval:
            st.last_test = run_test_round(run)
            st.test_rounds += 1
            st.last_test_t = st.t_env
        # 5. metrics row
        if st.t_env - st.last_log_t >= cfg.log_interval:
            write_row(run, final=False)
        # 6. checkpoint
        if st.episode - st.last_save_episode >= cfg.save_interval:
            run.save()
        if progress is not None:
            progress.update(min(st.t_env, cfg.t_max) - progress.n)
            progress.set_postfix(eps=f"{epsilon:.2f}", ret=f"{np.mean(st.returns or rollout.returns.tolist()):.1f}",
                                 test=f"{st.last_test.get('test_return_mean', float('nan')):.1f}", refresh=False)
        if stop_after_episodes is not None and episodes_this_call >= stop_after_episodes:
            stop.requested = True
        if stop.requested:
            return "signal"
    return "t_max"


def finish(run: Run) -> Optional[dict[str, Any]]:
    """The end (t_max or a signal): a checkpoint, then a final row (with a final test round between
    test points) that resume drops."""
    run.save()
    st = run.state
    if not (st.returns or st.last_log_t != st.t_env):
        return None
    if run.cfg.test_nepisode > 0 and st.last_test_t != st.t_env:
        st.last_test = run_test_round(run, final=True)
    return write_row(run, final=True)


# ----------------------------------------------------------------------------- setup and the loop
def start_run(cfg: TrainConfig, resume: bool, make_env: Callable, learner_cls: type[Learner]) -> tuple[Run, rundir.RunLock]:
    """Environments, the run directory's lock, learner, buffer, state (fresh or from the checkpoint)."""
    torch.manual_seed(cfg.seed)  # before any network is built
    torch.set_num_threads(cfg.threads)
    keep_freed_memory()
    res_core.set_num_threads(cfg.threads)
    rng_sample = sample_generator(cfg.seed)
    train_env = make_env(cfg, cfg.batch_size_run, None, True)
    test_env = None
    out = Path(cfg.out)
    try:
        T = train_env.info.episode_limit
        if cfg.test_nepisode > 0:
            test_env = make_env(cfg, cfg.test_nepisode, T + cfg.true_value_horizon, False)
        check_env_sizes(cfg, train_env.info)
        lock = rundir.claim(out, resume=resume)  # the one writer of out from here on
    except BaseException:
        for env in (train_env, test_env):
            if env is not None:
                env.close()
        raise
    try:
        info = train_env.info
        learner = learner_cls(cfg, info.n_agents, info.n_actions, info.obs_dim, info.state_dim)
        buffer = ReplayBuffer(cfg.buffer_size, info.n_agents, info.n_actions, info.obs_dim, info.state_dim, T)
        state, keep_rows = TrainState(), None
        if resume:
            check_env_unchanged(out, cfg, train_env)
            state, keep_rows = restore(out / CHECKPOINT, cfg, learner, buffer, rng_sample)
            if cfg.t_max < state.t_env:  # a run cannot be shortened: its record stays as it is
                raise ConfigError(f"cannot resume {out} with --t-max {cfg.t_max}: it has already trained {state.t_env} "
                                  f"steps (a run cannot be shortened); pass --t-max {state.t_env} or more")
        metrics = MetricsWriter(out / METRICS, keep_rows=keep_rows)
        tensorboard = None
        if cfg.use_tensorboard:
            tensorboard = TensorBoardWriter(out, purge_step=tensorboard_purge_step(out, state.t_env) if resume else None)
        write_config(out, cfg, state.t_env, train_env)
        run = Run(cfg, out, train_env, test_env, learner, buffer, Controller(learner.agent, train_env.n_envs, cfg.backend),
                  rng_sample, state, metrics, tensorboard)
        run.timers.start_interval(state.t_env)
        return run, lock
    except BaseException:
        lock.release()
        for env in (train_env, test_env):
            if env is not None:
                env.close()
        raise


def train(cfg: TrainConfig, *, resume: bool = False, make_env: Optional[Callable] = None,
          stop_after_episodes: Optional[int] = None, plots: bool = True,
          learner_cls: type[Learner] = Learner) -> TrainResult:
    """Train with a resolved config (``res_core.app.resolve``); ``resume`` continues cfg.out.

    ``make_env(cfg, n_envs, horizon, train) -> TeamVecEnv`` builds the run's environments
    (default: ``default_make_env``, the registry's suites): the training env (horizon None: the
    episode limit) and the test env (train False: no sticky actions; horizon T + true_value_horizon).
    ``learner_cls`` is the learner to build (a ``Learner`` subclass with its constructor).
    ``stop_after_episodes`` simulates a Ctrl-C after that many episodes of this call (tests).
    ``plots`` False skips the plots at the end (res-plot draws them later).

    Raises ConfigError (bad settings, sizes beyond this machine's memory, an env that cannot be
    served), RunDirError (cfg.out cannot be written: a file, a foreign directory, another writer,
    an unusable checkpoint, a full disk) or StopTraining (a non-finite loss).
    """
    validate(cfg)
    run, lock = start_run(cfg, resume, make_env or default_make_env, learner_cls)
    progress = None
    if cfg.progress:
        from tqdm import tqdm
        progress = tqdm(total=cfg.t_max, initial=min(run.state.t_env, cfg.t_max), unit="step", dynamic_ncols=True,
                        desc=f"{cfg.algo} {cfg.env}", file=sys.stderr)
    rundir.clear_done(run.out)  # a resumed run is unfinished until it reaches its new t_max
    t_env_at_start = run.state.t_env
    try:
        with StopRequest() as stop:
            reason = iterate(run, stop, progress, stop_after_episodes)
            row = finish(run)
    finally:
        if progress is not None:
            progress.close()
        run.close()
        lock.release()
    st = run.state
    if reason == "t_max":  # done.json first: the run is complete whatever happens to its plots
        rundir.write_done(run.out, {"reason": reason, "t_env": st.t_env, "episode": st.episode, "time": time.time()})
    plot_paths = draw_plots(run.out) if plots else []
    return TrainResult(out=run.out, t_env=st.t_env, episode=st.episode, reason=reason, plots=plot_paths,
                       last_metrics=row if row is not None else rundir.last_metrics(run.out),
                       steps_this_call=st.t_env - t_env_at_start)


# ----------------------------------------------------------------------------- around the loop
class StopRequest:
    """Ctrl-C / SIGTERM while training: finish the current iteration, checkpoint, exit cleanly (a
    second Ctrl-C stops at once; the last checkpoint stays intact)."""

    def __init__(self) -> None:
        self.requested = False
        self._old: dict[int, Any] = {}

    def _on_signal(self, signum, frame) -> None:  # noqa: ARG002
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested = True
        print(f"\nres-train: signal {signum}: stopping after this episode and writing a checkpoint "
              "(Ctrl-C again to stop at once)", file=sys.stderr)

    def __enter__(self) -> "StopRequest":
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._on_signal)
            except ValueError:  # not the main thread
                pass
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)


def draw_plots(out: Path) -> list[Path]:
    """RUN_DIR/plots; a missing matplotlib or an unwritable directory is a warning (the run is complete)."""
    try:
        from res_core.app.plots import plot_runs
        return plot_runs([out], out / rundir.PLOTS)
    except ImportError as e:
        print(f"res-train: no plots ({e}); install matplotlib and run res-plot {out}", file=sys.stderr)
    except (OSError, RunDirError) as e:
        print(f"res-train: warning: no plots ({e}); run res-plot {out} later", file=sys.stderr)
    return []


def versions() -> dict[str, str]:
    """Python's, res_core's and the installed dependencies' versions."""
    return {**provenance.dependency_versions(), "res_core": getattr(res_core, "__version__", "unknown")}


def tensorboard_purge_step(out: Path, checkpoint_t_env: int) -> int:
    """The first TensorBoard step a resumed run rewrites: one past the last metrics row it kept, or,
    with no row kept, the checkpoint's t_env (what the stopped process logged from there on is
    purged, so no step appears twice)."""
    kept = rundir.last_metrics(out)
    return int(kept["t_env"]) + 1 if kept else int(checkpoint_t_env)


def env_record(env) -> dict[str, Any]:
    """What config.json records of the run's env: its sizes (``EnvInfo``) and, where the env has
    one, the provenance of its code (the pettingzoo suite: the module's file and SHA-256)."""
    record: dict[str, Any] = {"info": dataclasses.asdict(env.info)}
    provenance_ = getattr(env, "provenance", None)
    if provenance_ is not None:
        record["module"] = dict(provenance_)
    return record


def check_env_unchanged(out: Path, cfg: TrainConfig, env) -> None:
    """Resume: the env must have the sizes the run was trained on (ConfigError naming each size that
    changed), and its module's file the same hash (a warning with both hashes; ConfigError with
    cfg.strict_env). Runs whose config.json predates the record are not checked."""
    recorded = rundir.read_config_meta(out).get("env")
    if not isinstance(recorded, dict):
        return
    now = env_record(env)
    old_info = recorded.get("info", {})
    changed = [f"{k} went from {old_info[k]} to {v}" for k, v in now["info"].items() if k in old_info and old_info[k] != v]
    if changed:
        raise ConfigError(f"cannot resume {out}: env {cfg.env} changed since the run started: {', '.join(changed)}")
    old_module, new_module = recorded.get("module"), now.get("module")
    if isinstance(old_module, dict) and new_module is not None and old_module.get("sha256") != new_module.get("sha256"):
        what = (f"env module {new_module['module']} ({new_module['file']}) changed since the run started: sha256 "
                f"{old_module.get('sha256')} then, {new_module.get('sha256')} now")
        if cfg.strict_env:
            raise ConfigError(f"cannot resume {out} with --strict-env: {what}")
        warnings.warn(EnvWarning(f"{what}; the run continues on the changed env (--strict-env refuses)"), stacklevel=2)


def write_config(out: Path, cfg: TrainConfig, t_env: int = 0, env=None) -> None:
    """RUN_DIR/config.json: the resolved config, the versions it ran with, where its code came
    from (``code``: this start or resume at ``t_env``; ``code_history``: every start and resume)
    and what its env is (``env``: ``env_record``)."""
    code = {**provenance.code_provenance(), "t_env": int(t_env), "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    history: list = []
    if t_env > 0 and (out / CONFIG).exists():
        try:
            old = rundir.read_json_object(out / CONFIG, "run config").get("_meta", {})
            history = [h for h in old.get("code_history", []) if isinstance(h, dict)] if isinstance(old, dict) else []
        except RunDirError:
            history = []
    rundir.write_config(out, dataclasses.asdict(cfg), {
        "versions": versions(), "seed": cfg.seed, "platform": platform.platform(), "torch_threads": torch.get_num_threads(),
        "code": code, "code_history": [*history, code], **({"env": env_record(env)} if env is not None else {})})


# glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


def keep_freed_memory() -> None:
    """Let glibc's malloc keep freed memory for reuse instead of returning it to the kernel.

    Every learner update allocates and frees the same ~10 MB of activations, in blocks above
    glibc's mmap threshold: each came back as fresh pages, ~800 page faults per update (measured
    with getrusage; ~5 % of the update). With a 256 MB mmap threshold and a 512 MB trim threshold
    the update takes ~5 page faults. Process-wide, idempotent, numerics-neutral; a no-op where the
    C library is not glibc.
    """
    if sys.platform != "linux" or platform.libc_ver()[0] != "glibc":
        return
    import ctypes
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    libc.mallopt(_M_MMAP_THRESHOLD, 256 << 20)
    libc.mallopt(_M_TRIM_THRESHOLD, 512 << 20)
