"""Train the RES family (and its baselines) on a multi-agent particle task: one readable loop.

    from res_core.app import TrainConfig, resolve
    from res_core.app.loop import train
    train(resolve(TrainConfig(env="predator_prey", algo="res_qmix", t_max=20_000, out="runs/pp")))

The loop, per rollout:
  1. roll out epsilon-greedy episodes with the current DRQN: one (env_suite mpe2) or batch_size_run
     in lockstep (env_suite paper: one batched DRQN step, greedy call and opponent call per step for
     all of them); environment seed f(run seed, episode index);
  2. store them in the episode replay buffer;
  3. learner steps once the buffer holds batch_size episodes (targets through the res_core operators;
     hard target update every target_update_interval episodes): runner "episode", one per collected
     episode (the paper's update-to-data ratio); runner "parallel", one per rollout (PyMARL's
     parallel runner);
  4. every test_interval steps: greedy test episodes, their returns, and q_estimate vs true_return
     (cut at the limit) and, on the paper suite, vs true_value (the episodes continued
     true_value_horizon steps past the limit, every true_value_interval-th round; the recurrent
     state restarts every episode_limit steps there unless true_value_recurrent is carry);
  5. every log_interval steps: one line of metrics.jsonl (appended and flushed);
  6. every save_interval episodes: checkpoint.pt, replaced atomically.
On t_max, Ctrl-C or SIGTERM: a final checkpoint, a final metrics line (marked "final", dropped on
resume), the plots. A non-finite loss stops the run and keeps the last good checkpoint.

The run directory (its files, the writer's lock, the resume checks) is owned by res_core.app.rundir:
one process at a time writes it, a fresh run refuses a directory that is not a run of ours, and a
resume refuses a checkpoint whose config differs from the run's.

Reproducibility: torch.manual_seed(seed) before the networks are built, and one numpy Generator per
purpose (exploration on the mpe2 suite, batch sampling), derived from the seed; each episode's
environment seed is derived from (seed, purpose, episode index), and on the paper suite so are its
exploration, sticky-action and opponent streams (so N episodes in lockstep equal N runs of one). All of it is saved in the checkpoint, so a resumed run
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
from res_core.app import provenance, rundir
from res_core.app.buffer import EpisodeBatch, EpisodeRecorder, ReplayBuffer
from res_core.app.config import TrainConfig, check_memory, upgrade_saved_config, validate
from res_core.app.learner import Learner, NonFiniteLossError, value_estimates
from res_core.app.rundir import (  # noqa: F401 - re-exported under their old names
    CHECKPOINT, CHECKPOINT_FORMAT, CONFIG, DONE, METRICS, TIMING_KEYS, MetricsWriter, RunDirError,
)

# Purposes of the derived seeds / generators.
SEED_TRAIN_ENV, SEED_TEST_ENV, SEED_EXPLORE, SEED_SAMPLE = 0, 1, 2, 3
# Paper suite: per-episode streams of the opponents and the sticky actions (train / test episodes).
SEED_OPPONENT, SEED_STICKY, SEED_TEST_OPPONENT = 4, 5, 6
EPISODE_LIMIT = 25  # all four particle tasks (PyMARL's episode_limit)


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
    actor = agent.actor(1, backend)
    hidden = actor.initial_hidden()  # (1, n, H)
    last_actions = np.full(info.n_agents, -1, np.int64)  # (n,)
    episode_return = 0.0
    for _ in range(info.episode_limit):
        obs, state, avail = env.get_obs(), env.get_state(), env.get_avail_actions()
        rec.add_observation(obs, state, avail)
        qs, hidden = actor.step(obs[None], last_actions[None], hidden)  # (1, n, K)
        actions = select_actions(torch.from_numpy(qs[0]), avail, epsilon, rng, backend)  # (n,)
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


@dataclass
class Rollout:
    """N episodes collected in lockstep (``run_paper_episodes``).

    batch: the first T steps, as the replay buffer stores them, (N, T+1, ...) (learn.buffer).
    returns: (N,) float64 undiscounted team return of those T steps.
    continued_reward, continued_mask: (N, T+H) float64 team rewards and real-step mask including the
        H steps past the time limit (H = 0: just the T steps).
    """
    batch: EpisodeBatch
    returns: np.ndarray
    continued_reward: np.ndarray
    continued_mask: np.ndarray


@torch.no_grad()
def run_paper_episodes(env, agent, opponent, to_world: Callable[[np.ndarray, np.ndarray], np.ndarray], *,
                       env_seeds: np.ndarray, opponent_seeds: np.ndarray, n_steps: int, n_extra_steps: int = 0,
                       epsilon: float = 0.0, explore_seeds: Optional[np.ndarray] = None,
                       sticky_prob: float = 0.0, sticky_seeds: Optional[np.ndarray] = None,
                       restart_every: Optional[int] = None, backend: str = "auto") -> Rollout:
    """N = len(env_seeds) epsilon-greedy episodes of a PaperVecEnv in lockstep.

    Per step, for all N episodes at once: one DRQN step on (N, n, input_dim) (``agent.actor``), one
    res_core.greedy_actions on the (N*n, K) stack, one opponent call on (N, nO, dO) float32,
    ``to_world(learner_actions (N, n), opponent_actions (N, nO)) -> (N, Na)`` (the action order), one
    ``env.step_world``. The first ``n_steps`` (T) steps are recorded; ``n_extra_steps`` (H) more are
    taken with the same policy, greedily, and only their rewards kept (the env needs episode_limit
    None for that). A step cut by the limit is not terminal (PyMARL: bootstrap).

    restart_every (R): in the continuation, the agents' recurrent state and last actions are reset
    at steps T, T+R, T+2R, ... as at the start of an episode, so the DRQN never runs more than R
    steps on one recurrent state (it was trained on T-step episodes only); the world runs on
    unchanged. None: the recurrent state runs on through the whole continuation.

    Randomness, all per episode so that an episode does not depend on the others beside it (N
    episodes == N runs of one): episode e explores with numpy.random.default_rng([explore_seeds[e], k])
    (k = 0: the epsilon coin, (T, n) uniforms; k = 1: the random action, argmax of (T, n, K) uniforms
    over the available actions), sticks with default_rng([sticky_seeds[e], 0]) and its opponent draws
    from opponent.reset(opponent_seeds). ``explore_seeds`` None: greedy.
    """
    from res_core.app.envs.paper.opponent_policies import draw_per_episode

    seeds = np.asarray(env_seeds, np.int64)  # (N,)
    N, T, info = len(seeds), int(n_steps), env.info
    n, K, d, S = info.n_agents, info.n_actions, info.obs_dim, info.state_dim
    L = T + int(n_extra_steps)
    env.reset(seeds)
    opponent.reset(np.asarray(opponent_seeds, np.int64), L)
    explore = explore_seeds is not None and epsilon > 0.0
    if explore:
        coin = draw_per_episode(explore_seeds, T, (n,), 0, lambda g, s: g.random(s))  # (N, T, n)
        scores = draw_per_episode(explore_seeds, T, (n, K), 1, lambda g, s: g.random(s))  # (N, T, n, K)
    sticky = sticky_prob > 0.0
    if sticky:
        stick = draw_per_episode(sticky_seeds, L, (n,), 0, lambda g, s: g.random(s)) < sticky_prob  # (N, L, n)
    obs_rec = np.zeros((N, T + 1, n, d), np.float32)
    state_rec = np.zeros((N, T + 1, S), np.float32)
    avail_rec = np.ones((N, T + 1, n, K), np.bool_)
    actions_rec = np.zeros((N, T, n), np.int64)
    terminated_rec = np.zeros((N, T), np.float32)
    rewards = np.zeros((N, L), np.float64)  # (N, T+H)
    real = np.zeros((N, L), np.float64)  # (N, T+H) 1 while the episode runs
    active = np.ones(N, np.bool_)  # (N,)
    actor = agent.actor(N, backend)
    hidden = actor.initial_hidden()  # (N, n, H)
    last_actions = np.full((N, n), -1, np.int64)  # (N, n)
    executed = last_actions
    opp_idx = list(env.opponent_world_idx)
    for t in range(L):
        if restart_every is not None and t >= T and (t - T) % restart_every == 0:
            hidden = actor.initial_hidden()  # (N, n, H): a fresh episode of the policy, from the world as it is
            last_actions = np.full((N, n), -1, np.int64)
        obs, avail = env.get_obs(), env.get_avail_actions()  # (N, n, d) float32, (N, n, K) bool
        if t <= T:  # o_t, s_t, avail_t (t = T: the s' of the last recorded step)
            obs_rec[:, t], state_rec[:, t], avail_rec[:, t] = obs, env.get_state(), avail
        qs, hidden = actor.step(obs, last_actions, hidden)  # (N, n, K) numpy
        chosen = res_core.greedy_actions(torch.from_numpy(qs).reshape(N * n, K), torch.from_numpy(avail).reshape(N * n, K),
                                         backend=backend).numpy().reshape(N, n)  # (N, n)
        if explore and t < T:
            random_actions = np.where(avail, scores[:, t], -1.0).argmax(axis=2)  # (N, n)
            chosen = np.where(coin[:, t] < epsilon, random_actions, chosen)
        executed = np.where(stick[:, t], executed, chosen) if sticky and t > 0 else chosen  # (N, n)
        world_obs = env.world_obs()
        opp_obs = np.stack([world_obs[j] for j in opp_idx], axis=1).astype(np.float32)  # (N, nO, dO)
        opp_actions = opponent.act(opp_obs, t)  # (N, nO)
        team_reward, terminated, _limit = env.step_world(to_world(executed, opp_actions))  # (N,) each
        rewards[:, t] = np.where(active, team_reward, 0.0)
        real[:, t] = active
        if t < T:
            actions_rec[:, t] = chosen
            terminated_rec[:, t] = active & terminated
        active = active & ~np.asarray(terminated, np.bool_)
        last_actions = chosen
        if not active.any():
            break
    if t + 1 <= T:  # the loop ended before recording the s' of its last step
        obs_rec[:, t + 1], state_rec[:, t + 1], avail_rec[:, t + 1] = env.get_obs(), env.get_state(), env.get_avail_actions()
    filled = real[:, :T].astype(np.float32)  # (N, T)
    batch = EpisodeBatch(
        obs=torch.from_numpy(obs_rec), state=torch.from_numpy(state_rec), avail=torch.from_numpy(avail_rec),
        actions=torch.from_numpy(actions_rec), reward=torch.from_numpy(rewards[:, :T].astype(np.float32)),
        terminated=torch.from_numpy(terminated_rec), filled=torch.from_numpy(filled))
    return Rollout(batch=batch, returns=rewards[:, :T].sum(axis=1), continued_reward=rewards, continued_mask=real)


def paper_to_world(cfg: TrainConfig) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """(learner_actions (N, nL), opponent_actions (N, nO)) -> world actions (N, Na), in cfg.action_order."""
    from res_core.app.envs.paper import world_actions
    return lambda learner, opp: world_actions(cfg.env, learner, opp, action_order=cfg.action_order)


@torch.no_grad()
def run_paper_test_round(cfg: TrainConfig, env, learner: Learner, opponent, to_world, test_round_index: int,
                         episode_limit: int, true_value_horizon: int) -> dict[str, Any]:
    """cfg.test_nepisode greedy episodes in lockstep, continued true_value_horizon steps past the
    limit (0: not continued, true_value None): test returns, q_estimate vs true_return (cut at the
    limit) and vs true_value (continued)."""
    E = cfg.test_nepisode
    ro = run_paper_episodes(
        env, learner.agent, opponent, to_world,
        env_seeds=np.array([derive_seed(cfg.seed, SEED_TEST_ENV, test_round_index, i) for i in range(E)]),
        opponent_seeds=np.array([derive_seed(cfg.seed, SEED_TEST_OPPONENT, test_round_index, i) for i in range(E)]),
        n_steps=episode_limit, n_extra_steps=true_value_horizon,
        restart_every=episode_limit if cfg.true_value_recurrent == "restart" else None, backend=cfg.backend)
    q_tot = learner.chosen_q_tot(ro.batch)  # (E, T)
    continued = {}
    if true_value_horizon > 0:
        continued = {"continued_reward": torch.from_numpy(ro.continued_reward),
                     "continued_mask": torch.from_numpy(ro.continued_mask)}
    est = value_estimates(q_tot, ro.batch.reward, ro.batch.filled, cfg.gamma, cfg.backend, **continued)
    return {"test_return_mean": float(np.mean(ro.returns)), "test_return_std": float(np.std(ro.returns)), **est}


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
def versions() -> dict[str, str]:
    """Python's, res_core's and the installed dependencies' versions."""
    return {**provenance.dependency_versions(), "res_core": getattr(res_core, "__version__", "unknown")}


def write_config(out: Path, cfg: TrainConfig, t_env: int = 0) -> None:
    """RUN_DIR/config.json: the resolved config, the versions it ran with and where its code came
    from (``code``: this start or resume at ``t_env``; ``code_history``: every start and resume)."""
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
        "code": code, "code_history": [*history, code]})


# ----------------------------------------------------------------------------- the loop
def _default_make_env(cfg: TrainConfig, seed: int):
    from res_core.app.envs import make_env
    return make_env(cfg.env, opponent=cfg.opponent, sticky_prob=cfg.sticky_prob, seed=seed)


def _default_make_vec_env(cfg: TrainConfig, n_envs: int, episode_limit: Optional[int]):
    from res_core.app.envs.paper import PaperVecEnv
    return PaperVecEnv(cfg.env, n_envs, episode_limit=episode_limit)


@dataclass
class RunEnvs:
    """The environments of one run and, on the paper suite, its opponents and action mapping."""

    paper: bool  #: env_suite == "paper": PaperVecEnvs stepped in lockstep
    env: Any  #: training env: an mpe2 TeamEnv, or a PaperVecEnv of batch_size_run environments
    test_env: Any  #: test env (paper suite: test_nepisode environments, None without test episodes)
    opponent: Any = None  #: paper suite: the opponents' policy for training episodes
    test_opponent: Any = None  #: paper suite: the same policy for test episodes (own random streams)
    to_world: Optional[Callable[[np.ndarray, np.ndarray], np.ndarray]] = None  #: (learner, opponent) -> world actions

    def close(self) -> None:
        if not self.paper:  # a PaperVecEnv holds nothing to release
            self.env.close()
            self.test_env.close()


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


def train(cfg: TrainConfig, *, resume: bool = False,
          make_env: Optional[Callable[[TrainConfig, int], Any]] = None,
          make_vec_env: Optional[Callable[[TrainConfig, int, Optional[int]], Any]] = None,
          stop_after_episodes: Optional[int] = None, plots: bool = True,
          learner_cls: type[Learner] = Learner) -> TrainResult:
    """Train with a resolved config (``res_core.app.resolve``); ``resume`` continues cfg.out.

    ``make_env(cfg, seed)`` builds an mpe2-suite environment (default: res_core.app.envs.make_env);
    ``make_vec_env(cfg, n_envs, episode_limit)`` a paper-suite PaperVecEnv of n_envs environments
    (episode_limit None: no limit, for the test episodes continued past it).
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
    make_vec_env = make_vec_env or _default_make_vec_env
    paper = cfg.env_suite == "paper"
    out = Path(cfg.out)
    ckpt_path = out / CHECKPOINT

    # --- seeding (before any network is built) ---
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    keep_freed_memory()
    if hasattr(res_core, "set_num_threads"):
        res_core.set_num_threads(cfg.threads)
    rng_explore = np.random.Generator(np.random.PCG64(np.random.SeedSequence([cfg.seed, SEED_EXPLORE])))
    rng_sample = np.random.Generator(np.random.PCG64(np.random.SeedSequence([cfg.seed, SEED_SAMPLE])))

    # --- environments, learner, buffer ---
    if paper:
        from res_core.app.envs.paper.opponent_policies import make_paper_opponent
        envs = RunEnvs(
            paper=True,
            env=make_vec_env(cfg, cfg.batch_size_run, EPISODE_LIMIT),
            test_env=(make_vec_env(cfg, cfg.test_nepisode, None if cfg.true_value_horizon > 0 else EPISODE_LIMIT)
                      if cfg.test_nepisode > 0 else None),
            opponent=make_paper_opponent(cfg.env, cfg.opponent),
            test_opponent=make_paper_opponent(cfg.env, cfg.opponent),
            to_world=paper_to_world(cfg))
    else:
        envs = RunEnvs(paper=False, env=make_env(cfg, derive_seed(cfg.seed, SEED_TRAIN_ENV)),
                       test_env=make_env(cfg, derive_seed(cfg.seed, SEED_TEST_ENV)))
    info = envs.env.info
    try:
        check_memory(cfg, info.n_agents, info.n_actions, info.obs_dim, info.state_dim, info.episode_limit)
        lock = rundir.claim(out, resume=resume)  # the one writer of out from here on
    except BaseException:
        envs.close()
        raise
    try:
        return _train_locked(cfg, resume, out, ckpt_path, envs, rng_explore, rng_sample,
                             stop_after_episodes, plots, learner_cls)
    finally:
        lock.release()


def _train_locked(cfg: TrainConfig, resume: bool, out: Path, ckpt_path: Path, envs: RunEnvs,
                  rng_explore: np.random.Generator, rng_sample: np.random.Generator,
                  stop_after_episodes: Optional[int], plots: bool, learner_cls: type[Learner]) -> TrainResult:
    """The body of ``train`` once ``out`` is locked."""
    paper, env, test_env = envs.paper, envs.env, envs.test_env
    opponent, test_opponent, to_world = envs.opponent, envs.test_opponent, envs.to_world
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
            rundir.check_checkpoint_matches({**ck, "config": upgrade_saved_config(ck["config"])},
                                            dataclasses.asdict(cfg), ckpt_path)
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
        write_config(out, cfg, c["t_env"])
    except BaseException:
        envs.close()
        raise

    def save_checkpoint() -> None:
        c["last_save_episode"] = c["episode"]
        rundir.save_checkpoint({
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
            **{k: last_test.get(k) for k in ("test_return_mean", "test_return_std", "q_estimate", "true_return", "bias", "normalized_bias",
                                             "true_value", "bias_value", "normalized_bias_value")},
            "test_t_env": last_test.get("t_env"),
            "loss": mean("loss"), "td_error_abs": mean("td_error_abs"), "reg_loss": mean("reg_loss"),
            "q_taken_mean": mean("q_taken_mean"), "target_mean": mean("target_mean"), "grad_norm": mean("grad_norm"),
            "n_updates": learner.n_updates,
            "epsilon": epsilon_at(cfg, c["t_env"]),
            "steps_per_s": (c["t_env"] - timer["t_env0"]) / elapsed,
            "update_ms": float(np.mean(timer["update_ms"])) if timer["update_ms"] else None,
            "rollout_ms": float(np.mean(timer["rollout_ms"])) if timer["rollout_ms"] else None,
            "test_ms": float(np.mean(timer["test_ms"])) if timer["test_ms"] else None,
            "time_s": time.perf_counter() - timer["start"],
            "final": final,
        }
        timer["t0"], timer["t_env0"], timer["update_ms"], timer["rollout_ms"], timer["test_ms"] = time.perf_counter(), c["t_env"], [], [], []
        acc["returns"], acc["train_stats"] = [], []
        return row

    timer = {"start": time.perf_counter(), "t0": time.perf_counter(), "t_env0": c["t_env"], "update_ms": [], "rollout_ms": [],
             "test_ms": []}

    def collect(epsilon: float) -> tuple[EpisodeBatch, list[float]]:
        """The next episodes: one (mpe2 suite) or batch_size_run in lockstep (paper suite)."""
        if not paper:
            seed = derive_seed(cfg.seed, SEED_TRAIN_ENV, c["episode"])
            episode, ep_return = run_episode(env, learner.agent, seed, epsilon, rng_explore, cfg.backend)
            return episode, [ep_return]
        idx = range(c["episode"], c["episode"] + cfg.batch_size_run)
        ro = run_paper_episodes(
            env, learner.agent, opponent, to_world,
            env_seeds=np.array([derive_seed(cfg.seed, SEED_TRAIN_ENV, e) for e in idx]),
            opponent_seeds=np.array([derive_seed(cfg.seed, SEED_OPPONENT, e) for e in idx]),
            explore_seeds=np.array([derive_seed(cfg.seed, SEED_EXPLORE, e) for e in idx]),
            sticky_prob=cfg.sticky_prob, sticky_seeds=np.array([derive_seed(cfg.seed, SEED_STICKY, e) for e in idx]),
            n_steps=EPISODE_LIMIT, epsilon=epsilon, backend=cfg.backend)
        return ro.batch, ro.returns.tolist()

    def test_round(final: bool = False) -> dict[str, Any]:
        t0 = time.perf_counter()
        if paper:
            # rounds k·interval (1-based): with the defaults every 10 000 steps, so a budget that is a
            # multiple of it ends on a measured round, and the first (untrained) round is not paid for
            measure_value = final or (c["test_rounds"] + 1) % cfg.true_value_interval == 0
            horizon = cfg.true_value_horizon if measure_value else 0
            result = run_paper_test_round(cfg, test_env, learner, test_opponent, to_world, c["test_rounds"],
                                          EPISODE_LIMIT, horizon)
        else:
            result = run_test_round(cfg, test_env, learner, c["test_rounds"])
        timer["test_ms"].append(1000 * (time.perf_counter() - t0))
        return {**result, "t_env": c["t_env"]}
    progress = None
    if cfg.progress:
        from tqdm import tqdm
        progress = tqdm(total=cfg.t_max, initial=min(c["t_env"], cfg.t_max), unit="step", dynamic_ncols=True,
                        desc=f"{cfg.algo} {cfg.env}", file=sys.stderr)

    rundir.clear_done(out)  # a resumed run is unfinished until it reaches its new t_max
    reason, episodes_this_call, row = "t_max", 0, None
    try:
        while c["t_env"] < cfg.t_max:
            # 1. epsilon-greedy episodes (one, or batch_size_run in lockstep), at the epsilon of their start
            epsilon = epsilon_at(cfg, c["t_env"])
            t_rollout = time.perf_counter()
            episodes, ep_returns = collect(epsilon)  # (N, T+1, ...), N returns
            timer["rollout_ms"].append(1000 * (time.perf_counter() - t_rollout))
            steps = int(episodes.filled.sum().item())
            # 2. store them
            buffer.insert(episodes)
            first_episode = c["episode"]
            c["t_env"] += steps
            c["episode"] += episodes.batch_size
            episodes_this_call += episodes.batch_size
            acc["returns"].extend(ep_returns)
            ep_return = ep_returns[-1]
            # 3. learner steps. runner "episode": one per collected episode e, from the episode at which
            # the buffer would have held batch_size of them (one-env timing); "parallel": one per rollout.
            if cfg.runner == "parallel":
                update_episodes = [c["episode"]] if buffer.can_sample(cfg.batch_size) else []
            else:
                update_episodes = [e for e in range(first_episode + 1, c["episode"] + 1)
                                   if min(e, cfg.buffer_size) >= cfg.batch_size]
            for update_episode in update_episodes:
                batch = buffer.sample(cfg.batch_size, rng_sample)  # (B, T+1, ...)
                t0 = time.perf_counter()
                try:
                    stats = learner.train(batch, update_episode)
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
                last_test = test_round()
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
                last_test = test_round(final=True)
            row = log_row(final=True)
            metrics.write(row)
    finally:
        if progress is not None:
            progress.close()
        metrics.close()
        envs.close()
        for sig, h in old_handlers.items():
            signal.signal(sig, h)

    # done.json first: the run is complete whatever happens to its plots
    if reason == "t_max":
        rundir.write_done(out, {"reason": reason, "t_env": c["t_env"], "episode": c["episode"], "time": time.time()})
    plot_paths: list[Path] = []
    if plots:
        try:
            from res_core.app.plots import plot_runs
            plot_paths = plot_runs([out], out / rundir.PLOTS)
        except ImportError as e:  # matplotlib missing: training results are still complete
            print(f"res-train: no plots ({e}); install matplotlib and run res-plot {out}", file=sys.stderr)
        except (OSError, RunDirError) as e:  # the run itself is complete and checkpointed
            print(f"res-train: warning: no plots ({e}); run res-plot {out} later", file=sys.stderr)
    return TrainResult(out=out, t_env=c["t_env"], episode=c["episode"], reason=reason, plots=plot_paths, last_metrics=row)
