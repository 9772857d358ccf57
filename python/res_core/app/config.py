"""Training configuration: one typed dataclass, the presets of the paper's ablation, per-task defaults.

Resolution order (later wins): dataclass defaults < preset < per-task defaults (appendix E.1)
< JSON config file < command line. ``resolve`` fills every ``None`` ("from the preset / task")
with a concrete value, and ``validate`` refuses bad values with one message listing every
problem, before anything is created. The resolved configuration is what ``config.json`` records,
and what ``--resume`` reloads, so a resumed run uses exactly the settings it started with. No
setting is derived from ``t_max``: a run extended with ``--resume --t-max Y`` equals a fresh run to Y.

Field names follow PyMARL where PyMARL has the setting. Each field's docstring (the string right
after it) is its ``--help`` text.
"""
from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import math
import os
import textwrap
from dataclasses import dataclass
from typing import Any, Optional

from res_core._validate import BACKENDS
from res_core.app import rundir
from res_core.app.errors import ConfigError
from res_core.app.envs.registry import SMAX_STATES, SUITES, EnvOptions, check_env_names, env_label
from res_core.ops import MAX_THREADS

MIXERS = ("qmix", "vdn")
TARGETS = ("max", "subspace", "full", "agentwise")
REGULARIZERS = ("none", "re", "re_plus")
#: true_value_recurrent: how the DRQN's recurrent state runs in the continuation past the limit.
TRUE_VALUE_RECURRENT = ("restart", "carry")
RUNNERS = ("episode", "parallel")
#: team_reward (pettingzoo suite): how the agents' rewards make the team reward.
TEAM_REWARDS = ("sum", "mean")
#: true_value: the neglected tail weight gamma^(H+1) of the last step's continued return is below this.
TRUE_VALUE_TAIL = 0.01


def invalid_configuration(errs: list[str]) -> ConfigError:
    """The one message of an invalid configuration: every problem found, on one line (the CLI
    prints it as its one error line)."""
    return ConfigError("invalid configuration: " + "; ".join(errs))


@dataclass(frozen=True)
class Preset:
    name: str
    mixer: str
    target: str
    regularizer: str
    double_q: bool
    target_update_interval: int
    description: str


# Target update interval: 800 episodes for QMIX-based learners, 200 for VDN (appendix E.1).
PRESETS: dict[str, Preset] = {
    p.name: p
    for p in [
        Preset("qmix", "qmix", "max", "none", True, 800, "QMIX, double-Q max target"),
        Preset("vdn", "vdn", "max", "none", True, 200, "VDN, double-Q max target"),
        Preset("s_qmix", "qmix", "subspace", "none", True, 800, "QMIX + greedy-subspace softmax target (Eq. 19), no regularizer"),
        Preset("re_qmix", "qmix", "max", "re", True, 800, "QMIX + regularizer lambda (Q_tot - R_t)^2, max target"),
        Preset("res_qmix", "qmix", "subspace", "re", True, 800, "RES-QMIX: subspace softmax target + regularizer"),
        Preset("res_vdn", "vdn", "subspace", "re", True, 200, "RES-VDN: subspace softmax target + regularizer"),
        Preset("re_plus_qmix", "qmix", "max", "re_plus", True, 800, "RE+-QMIX (app. A.3): clipped regularizer, penalises only Q_tot > R_t"),
        Preset("res_plus_qmix", "qmix", "subspace", "re_plus", True, 800, "RES-QMIX with the clipped regularizer RE+"),
        Preset("re_qmix_agentwise", "qmix", "agentwise", "re", True, 800, "RE-QMIX (softmax on Q_a) (app. B.3): f_s(sm(Q_1), ..., sm(Q_n)) target + regularizer"),
        Preset("res_qmix_single", "qmix", "subspace", "re", False, 800, "RES-QMIX (single) (app. E.9): subspace softmax without double estimators"),
        Preset("qmix_single", "qmix", "max", "none", False, 800, "QMIX (single): max target without double estimators"),
        Preset("res_qmix_full", "qmix", "full", "re", True, 800, "RES-QMIX with the softmax over the full joint action space (small tasks)"),
    ]
}

# Appendix E.1, RES-QMIX in the multi-agent particle environments: beta fixed at 0.05; lambda from a
# grid search over {0.01, 0.05, 0.1, 0.5}. The paper gives no separate MPE values for RES-VDN and the
# other variants: they use the same numbers.
TASK_DEFAULTS: dict[str, dict[str, float]] = {
    "predator_prey": {"res_beta": 0.05, "res_lambda": 0.05},
    "physical_deception": {"res_beta": 0.05, "res_lambda": 0.5},
    "world": {"res_beta": 0.05, "res_lambda": 0.05},
    "covert_communication": {"res_beta": 0.05, "res_lambda": 0.01},
}
_GENERIC_TASK_DEFAULTS = {"res_beta": 0.05, "res_lambda": 0.05}

# Appendix E.1, RES-QMIX in SMAC: beta 5.0 on every map; lambda 1e-2 on 3m and MMM2, 5e-2 on the
# others. The smax suite serves the same maps (MMM2 is not among SMAX's) and uses these numbers.
SMAX_RES_BETA = 5.0
SMAX_RES_LAMBDA: dict[str, float] = {"3m": 1e-2, "MMM2": 1e-2}
SMAX_DEFAULT_RES_LAMBDA = 5e-2
#: PyMARL's target update interval, which the paper keeps on SMAC (it tuned 800 for the particle tasks only).
SMAX_TARGET_UPDATE_INTERVAL = 200


def task_defaults(env_suite: str, env: str) -> dict[str, float]:
    """res_beta and res_lambda of a task when the run does not set them (appendix E.1)."""
    if env_suite == "smax":
        return {"res_beta": SMAX_RES_BETA, "res_lambda": SMAX_RES_LAMBDA.get(env, SMAX_DEFAULT_RES_LAMBDA)}
    return TASK_DEFAULTS.get(env, _GENERIC_TASK_DEFAULTS)


def default_target_update_interval(env_suite: str, preset: "Preset") -> int:
    """Episodes between target updates when the run does not set them: the preset's on the particle
    suites (appendix E.1: 800 for QMIX-based learners, 200 for VDN), PyMARL's 200 on smax."""
    return SMAX_TARGET_UPDATE_INTERVAL if env_suite == "smax" else preset.target_update_interval

# Appendix E.1: epsilon anneals over 50000 steps (the paper's "warmup").
PAPER_EPSILON_ANNEAL_TIME = 50_000
#: The largest run seed: torch.manual_seed takes a signed 64-bit integer.
MAX_SEED = 2**63 - 1


@dataclass
class TrainConfig:
    # ---- experiment ----
    env: str = "predator_prey"
    """Task: predator_prey, physical_deception, world or covert_communication (mpe2 also cooperative_navigation; res-train --list); env_suite pettingzoo: a module path MODULE[:FACTORY] (FACTORY defaults to parallel_env), e.g. pettingzoo.sisl.pursuit_v6."""
    algo: str = "res_qmix"
    """Preset (res-train --list): mixer + target operator + regularizer."""
    env_suite: str = "paper"
    """Task implementation: paper (the authors' MPE fork as they trained it, native and batched), mpe2 (PettingZoo's mpe2 1.1, N copies) or pettingzoo (any PettingZoo ParallelEnv with Discrete actions)."""
    opponent: Optional[str] = None
    """Policy of the opponents that do not learn. paper suite: maddpg (the authors' pretrained networks, default), scripted or random; mpe2 suite: scripted (default) or random; none where every agent learns (pettingzoo, cooperative_navigation)."""
    action_order: str = "by_role"
    """paper suite: by_role (each learner drives its own agent) or authors (the published runner's concat(learners, opponents) on world order, which hands the adversary / Eve to the learners in physical_deception and covert_communication; the paper's numbers for those two tasks)."""
    sticky_prob: float = 0.0
    """Sticky actions (appendix E.3): in training episodes each agent repeats its previous executed action with this probability (greedy test rounds run without)."""
    env_kwargs: str = "{}"
    """env_suite pettingzoo: a JSON object of keyword arguments for the env's factory, e.g. '{"max_cycles": 100}'."""
    team_reward: str = "sum"
    """env_suite pettingzoo: the team reward is the sum or the mean of the agents' rewards."""
    reward_scale: float = 1.0
    """env_suite smax: the team reward is SMAX's ally reward times this (SMAX's returns are at most 2, a tenth of SMAC's 20)."""
    smax_state: str = "smac"
    """env_suite smax: the mixer's state is SMAX's world state on the scale of its observations (smac: positions over the map's side, cooldowns over the weapon's, every feature in [0, 1], as SMAC's state) or as jaxmarl returns it (world_state: positions 0-32, on which QMIX's mixer starts at Q_tot of tens)."""
    episode_limit: Optional[int] = None
    """env_suite pettingzoo: the most steps of an episode, reaching it is truncation (bootstrapped); default: the env's max_cycles. The particle suites fix it at 25."""
    strict_env: bool = False
    """env_suite pettingzoo, on --resume: refuse to continue when the env module's file changed since the run started (by default a warning names both SHA-256 hashes)."""
    seed: int = 0
    """Run seed: network init, exploration, sampling and every episode's environment seed derive from it."""
    t_max: int = 200_000
    """Environment steps to train for (the team's steps; one episode is 25 steps)."""
    threads: int = 1
    """torch intra-op threads (results are reproducible for a given seed and thread count)."""
    out: Optional[str] = None
    """Run directory (default runs/<env>-<algo>-s<seed>)."""

    # ---- learner (None = from the preset / task defaults) ----
    mixer: Optional[str] = None
    """Mixing network: qmix or vdn (default: the preset's)."""
    target: Optional[str] = None
    """Target operator at s': max (double-Q max), subspace (Eq. 19 greedy-subspace softmax), full (softmax over all K^n joint actions) or agentwise (softmax on each agent's utility, app. B.3). Default: the preset's."""
    regularizer: Optional[str] = None
    """none, re (lambda (Q_tot - R_t)^2) or re_plus (lambda max(Q_tot - R_t, 0)^2). Default: the preset's."""
    double_q: Optional[bool] = None
    """Double estimators: softmax weights / greedy actions from the current network, values from the target network (default: the preset's, on except the *_single presets)."""
    res_beta: Optional[float] = None
    """Inverse temperature beta of the softmax operator (default: per task, appendix E.1: 0.05 on the particle tasks, 5.0 on smax)."""
    res_lambda: Optional[float] = None
    """Regularization coefficient lambda (default: per task, appendix E.1: smax 1e-2 on 3m, 5e-2 on the other maps; 0 when regularizer is none)."""
    full_space_max_joint_actions: int = 65_536
    """Refuse the full-space softmax when K^n exceeds this."""
    backend: str = "auto"
    """res_core operator backend: auto (Rust kernels on CPU), rust or torch (the pure-PyTorch reference)."""

    # ---- runner (PyMARL names) ----
    runner: str = "episode"
    """episode: one learner update per collected episode (the paper's update-to-data ratio; PyMARL's episode runner), the batch_size_run episodes still collected in lockstep; parallel: one update per batch_size_run episodes (PyMARL's parallel runner)."""
    batch_size_run: Optional[int] = None
    """Episodes collected in lockstep per rollout (one batched agent forward per step for all of them). Default: 8 on the paper suite, 1 on mpe2 and pettingzoo."""

    # ---- optimisation (PyMARL names) ----
    gamma: float = 0.99
    """Discount factor."""
    buffer_size: int = 5000
    """Replay buffer capacity, in episodes."""
    batch_size: int = 32
    """Episodes per training batch; training starts once the buffer holds this many (PyMARL's rule)."""
    lr: float = 5e-4
    """RMSprop learning rate."""
    optim_alpha: float = 0.99
    """RMSprop smoothing constant alpha."""
    optim_eps: float = 1e-5
    """RMSprop epsilon."""
    grad_norm_clip: float = 10.0
    """Gradient norm clipping threshold."""
    epsilon_start: float = 1.0
    """Initial exploration epsilon."""
    epsilon_finish: float = 0.05
    """Final exploration epsilon."""
    epsilon_anneal_time: Optional[int] = None
    """Steps of the linear epsilon anneal. Default: the paper's 50000 (appendix E.1), whatever t_max is; a short run that should also exploit sets it explicitly (make train uses 20000)."""
    target_update_interval: Optional[int] = None
    """Episodes between hard target-network updates. Default: the preset's (800 QMIX, 200 VDN; appendix E.1) on the particle suites, PyMARL's 200 on smax, whatever t_max is; a short run sets it explicitly (make train uses 160)."""

    # ---- networks ----
    rnn_hidden_dim: int = 64
    """DRQN hidden size (fc and GRU)."""
    mixing_embed_dim: int = 32
    """QMIX mixing embedding size E."""
    hypernet_embed: int = 64
    """Hidden size of the QMIX two-layer hypernetworks."""

    # ---- logging, testing, checkpoints ----
    test_interval: int = 2000
    """Env steps between greedy test rounds (which also measure q_estimate vs true_return)."""
    test_nepisode: int = 16
    """Greedy test episodes per test round (0 disables testing)."""
    true_value_horizon: Optional[int] = None
    """paper suite: steps each greedy test episode is continued past the time limit to measure true_value, the return Q_tot estimates (0 disables). Default: the smallest H with gamma^(H+1) < 0.01 (458 for gamma 0.99); 0 on suites whose episodes cannot run past their limit."""
    true_value_recurrent: str = "restart"
    """paper suite, the continuation past the limit: restart (the agents' recurrent state and last actions are reset every episode_limit steps, as at an episode's start, while the world runs on: the DRQN never runs longer on one state than it was trained to) or carry (the state runs on through all H steps; off its training horizon the policy decays, see docs/results). Runs written before this setting used carry."""
    true_value_interval: int = 5
    """Measure true_value in test rounds k·interval (1-based: with the defaults every 10 000 steps) and in a final round between test points; the other rounds log it as null. A continued round of 16 episodes cost 350 ms against 25 ms for a plain one (bench/train_speed.py)."""
    log_interval: int = 2000
    """Env steps between metrics.jsonl lines."""
    save_interval: int = 200
    """Episodes between checkpoints (a checkpoint is also written at the end and on Ctrl-C/SIGTERM)."""
    progress: bool = True
    """Show the tqdm progress bar."""
    use_tensorboard: bool = False
    """Also write every metrics row to RUN_DIR/tensorboard (PyMARL's name; res-train --tensorboard too). Needs the tensorboard extra."""


FIELDS: dict[str, dataclasses.Field] = {f.name: f for f in dataclasses.fields(TrainConfig)}

# Settings that may change on --resume: one definition, owned by the run directory's module.
RESUME_OVERRIDABLE = rundir.RESUME_OVERRIDABLE


def field_docs() -> dict[str, str]:
    """The docstring written after each TrainConfig field (used as --help text)."""
    try:
        src = textwrap.dedent(inspect.getsource(TrainConfig))
    except (OSError, TypeError):
        return {}
    docs: dict[str, str] = {}
    body = ast.parse(src).body[0].body  # type: ignore[attr-defined]
    for node, nxt in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            if isinstance(nxt, ast.Expr) and isinstance(getattr(nxt, "value", None), ast.Constant) and isinstance(nxt.value.value, str):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def field_type(name: str) -> tuple[type, bool]:
    """(base type, optional) of a field, from its annotation string."""
    ann = str(FIELDS[name].type).replace(" ", "")
    optional = ann.startswith("Optional[")
    base = ann[len("Optional["):-1] if optional else ann
    return {"int": int, "float": float, "str": str, "bool": bool}[base], optional


def coerce(name: str, value: Any) -> Any:
    """Check the JSON/CLI type of one field's value (ints are accepted for floats)."""
    if name not in FIELDS:
        raise ConfigError(f"unknown setting {name!r}; valid settings: {', '.join(FIELDS)}")
    typ, optional = field_type(name)
    if value is None:
        if optional:
            return None
        raise ConfigError(f"{name} cannot be null")
    if typ is bool:
        if isinstance(value, bool):
            return value
    elif typ is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
    elif typ is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif typ is str:
        if isinstance(value, str):
            return value
    raise ConfigError(f"{name} must be {typ.__name__}{' or null' if optional else ''}, got {value!r}")


def from_dict(d: dict[str, Any], base: Optional[TrainConfig] = None) -> TrainConfig:
    """A config from ``base`` (default: the defaults) with the entries of ``d`` replaced."""
    bad = [k for k in d if k not in FIELDS]
    if bad:
        raise ConfigError(f"unknown setting(s) {', '.join(map(repr, bad))}; valid settings: {', '.join(FIELDS)}")
    values = dataclasses.asdict(base or TrainConfig())
    for k, v in d.items():
        values[k] = coerce(k, v)
    return TrainConfig(**values)


def load_json(path: str) -> dict[str, Any]:
    """The settings in a JSON config file (``--config``; a run's config.json works too, its "_meta"
    is dropped). ConfigError naming the file if it is missing, a directory, unreadable, not UTF-8,
    not JSON or not an object."""
    try:
        d = rundir.read_json_object(path, "config file")
    except rundir.RunDirError as e:
        raise ConfigError(str(e)) from None
    d.pop("_meta", None)  # config.json written by a run carries versions there
    return d


def true_value_horizon_for(gamma: float) -> int:
    """The smallest H >= 0 with gamma^(H+1) < TRUE_VALUE_TAIL (0 when gamma is 0, 1 or not a number in [0, 1)).

    A test episode continued H steps past its limit T measures, from each step t < T, the discounted
    return over steps t .. T+H-1; the first neglected reward weighs gamma^(T+H-t) <= gamma^(H+1)
    (t = T-1), which for a constant reward is also the neglected fraction of the infinite-horizon value.
    """
    if not isinstance(gamma, (int, float)) or not 0.0 < gamma < 1.0:
        return 0
    return max(0, math.ceil(math.log(TRUE_VALUE_TAIL) / math.log(gamma)) - 1)


def _check_names(cfg: TrainConfig) -> list[str]:
    errs = check_env_names(cfg.env_suite, cfg.env, cfg.opponent, cfg.action_order)
    if cfg.algo not in PRESETS:
        errs.append(f"unknown algo {cfg.algo!r}; valid presets: {', '.join(PRESETS)}")
    if cfg.runner not in RUNNERS:
        errs.append(f"unknown runner {cfg.runner!r}; valid runners: {', '.join(RUNNERS)}")
    return errs


def resolve(cfg: TrainConfig) -> TrainConfig:
    """Fill every None from the preset, the suite and the task defaults; then validate.

    Nothing depends on t_max (so extending a run with a larger t_max equals a fresh run to it).

    Raises ConfigError listing every problem.
    """
    errs = _check_names(cfg)
    if errs:
        raise invalid_configuration(errs)
    p = PRESETS[cfg.algo]
    task = task_defaults(cfg.env_suite, cfg.env)
    suite = SUITES[cfg.env_suite]
    r = dataclasses.replace(cfg)
    if cfg.opponent is None:
        r.opponent = suite.opponent_names(cfg.env)[0]
    if cfg.batch_size_run is None:
        r.batch_size_run = suite.default_batch_size_run
    if cfg.true_value_horizon is None:
        r.true_value_horizon = true_value_horizon_for(cfg.gamma) if suite.can_continue else 0
    r.mixer = p.mixer if cfg.mixer is None else cfg.mixer
    r.target = p.target if cfg.target is None else cfg.target
    r.regularizer = p.regularizer if cfg.regularizer is None else cfg.regularizer
    r.double_q = p.double_q if cfg.double_q is None else cfg.double_q
    r.res_beta = task["res_beta"] if cfg.res_beta is None else cfg.res_beta
    if cfg.res_lambda is None:
        r.res_lambda = 0.0 if r.regularizer == "none" else task["res_lambda"]
    if cfg.epsilon_anneal_time is None:
        r.epsilon_anneal_time = PAPER_EPSILON_ANNEAL_TIME
    if cfg.target_update_interval is None:
        r.target_update_interval = default_target_update_interval(cfg.env_suite, p)
    if r.out is None:
        r.out = f"runs/{env_label(r.env)}-{r.algo}-s{r.seed}"
    validate(r)
    return r


def _check_suite_settings(cfg: TrainConfig, errs: list[str]) -> None:
    """The settings that exist only on some suites."""
    suite = SUITES.get(cfg.env_suite)
    if suite is None:
        return
    if not suite.can_continue and isinstance(cfg.true_value_horizon, int) and cfg.true_value_horizon != 0:
        errs.append(f"true_value_horizon needs the paper suite ({cfg.env_suite} episodes cannot run past their limit)")
    if suite.masks_actions and cfg.target == "full":
        errs.append(f"target 'full' (preset {cfg.algo!r}) does not support unavailable actions, which {cfg.env_suite} envs "
                    "have (agents that left, action masks); use target 'subspace' (res_qmix)")
    if cfg.env_suite != "pettingzoo":
        for name, default in (("env_kwargs", "{}"), ("team_reward", "sum"), ("episode_limit", None)):
            if getattr(cfg, name) != default:
                errs.append(f"{name} applies to the pettingzoo suite only (env_suite {cfg.env_suite!r})")
        return
    try:
        kwargs = json.loads(cfg.env_kwargs) if isinstance(cfg.env_kwargs, str) else None
    except json.JSONDecodeError as e:
        kwargs, why = None, f"not valid JSON ({e.msg})"
    else:
        why = "not a JSON object"
    if not isinstance(kwargs, dict):
        errs.append(f"env_kwargs must be a JSON object such as '{{\"max_cycles\": 100}}', got {cfg.env_kwargs!r}: {why}")
    if cfg.team_reward not in TEAM_REWARDS:
        errs.append(f"unknown team_reward {cfg.team_reward!r}; valid: {', '.join(TEAM_REWARDS)}")


def validate(cfg: TrainConfig) -> None:
    """Check a resolved config; raise ConfigError listing every problem."""
    errs = _check_names(cfg)

    def check(name: str, ok, why: str) -> None:
        v = getattr(cfg, name)
        if v is None:
            if name in FIELDS and field_type(name)[1]:
                errs.append(f"{name} is unresolved (None)")
        elif isinstance(v, float) and not math.isfinite(v):
            errs.append(f"{name} must be finite, got {v}")
        elif not ok(v):
            errs.append(f"{name} {why}, got {v}")

    for name in FIELDS:
        v = getattr(cfg, name)
        if v is None:
            continue
        try:
            coerce(name, v)
        except ConfigError as e:
            errs.append(str(e))
    if errs:
        raise invalid_configuration(errs)

    if cfg.mixer not in MIXERS:
        errs.append(f"unknown mixer {cfg.mixer!r}; valid mixers: {', '.join(MIXERS)}")
    if cfg.target not in TARGETS:
        errs.append(f"unknown target {cfg.target!r}; valid targets: {', '.join(TARGETS)}")
    if cfg.regularizer not in REGULARIZERS:
        errs.append(f"unknown regularizer {cfg.regularizer!r}; valid regularizers: {', '.join(REGULARIZERS)}")
    if cfg.backend not in BACKENDS:
        errs.append(f"unknown backend {cfg.backend!r}; valid backends: {', '.join(BACKENDS)}")
    if cfg.mixer == "vdn" and cfg.target == "full":
        errs.append("target 'full' needs the qmix mixer (use target 'subspace' with vdn)")
    check("t_max", lambda v: v > 0, "must be > 0")
    check("seed", lambda v: 0 <= v <= MAX_SEED, f"must be in [0, {MAX_SEED}] (torch.manual_seed's range)")
    check("threads", lambda v: 1 <= v <= MAX_THREADS, f"must be in [1, {MAX_THREADS}]")
    check("sticky_prob", lambda v: 0.0 <= v < 1.0, "must be in [0, 1)")
    check("reward_scale", lambda v: v > 0, "must be > 0")
    if cfg.env_suite != "smax" and cfg.reward_scale != 1.0:
        errs.append(f"reward_scale applies to the smax suite only (env_suite {cfg.env_suite!r})")
    if cfg.smax_state not in SMAX_STATES:
        errs.append(f"unknown smax_state {cfg.smax_state!r}; valid: {', '.join(SMAX_STATES)}")
    elif cfg.env_suite != "smax" and cfg.smax_state != "smac":
        errs.append(f"smax_state applies to the smax suite only (env_suite {cfg.env_suite!r})")
    if cfg.env_suite == "smax" and cfg.sticky_prob != 0.0:
        errs.append("sticky_prob: the smax suite has no sticky actions")
    check("gamma", lambda v: 0.0 <= v <= 1.0, "must be in [0, 1]")
    check("lr", lambda v: v > 0, "must be > 0")
    check("optim_alpha", lambda v: 0.0 <= v < 1.0, "must be in [0, 1)")
    check("optim_eps", lambda v: v > 0, "must be > 0")
    check("grad_norm_clip", lambda v: v > 0, "must be > 0")
    check("epsilon_start", lambda v: 0.0 <= v <= 1.0, "must be in [0, 1]")
    check("epsilon_finish", lambda v: 0.0 <= v <= 1.0, "must be in [0, 1]")
    check("epsilon_anneal_time", lambda v: v >= 0, "must be >= 0")
    check("target_update_interval", lambda v: v >= 1, "must be >= 1 (episodes)")
    check("res_beta", lambda v: v >= 0, "must be >= 0")
    check("res_lambda", lambda v: v >= 0, "must be >= 0")
    check("buffer_size", lambda v: v >= 1, "must be >= 1 (episodes)")
    check("batch_size", lambda v: v >= 1, "must be >= 1 (episodes)")
    check("full_space_max_joint_actions", lambda v: v >= 1, "must be >= 1")
    for name in ("rnn_hidden_dim", "mixing_embed_dim", "hypernet_embed", "test_interval", "log_interval", "save_interval"):
        check(name, lambda v: v >= 1, "must be >= 1")
    check("test_nepisode", lambda v: v >= 0, "must be >= 0")
    check("batch_size_run", lambda v: v >= 1, "must be >= 1 (episodes)")
    if cfg.episode_limit is not None:  # None: the env's own limit
        check("episode_limit", lambda v: v >= 1, "must be >= 1 (steps)")
    check("true_value_horizon", lambda v: v >= 0, "must be >= 0 (steps)")
    check("true_value_interval", lambda v: v >= 1, "must be >= 1 (test rounds)")
    if cfg.opponent is None:
        errs.append("opponent is unresolved (None)")
    if cfg.true_value_recurrent not in TRUE_VALUE_RECURRENT:
        errs.append(f"unknown true_value_recurrent {cfg.true_value_recurrent!r}; valid: {', '.join(TRUE_VALUE_RECURRENT)}")
    _check_suite_settings(cfg, errs)
    if isinstance(cfg.batch_size, int) and isinstance(cfg.buffer_size, int) and cfg.batch_size > cfg.buffer_size:
        errs.append(f"batch_size ({cfg.batch_size}) must not exceed buffer_size ({cfg.buffer_size})")
    if cfg.regularizer == "none" and isinstance(cfg.res_lambda, (int, float)) and cfg.res_lambda > 0:
        errs.append(f"res_lambda={cfg.res_lambda} has no effect with regularizer 'none' (preset {cfg.algo!r}); pass --regularizer re or choose a re*/res* preset")
    if not cfg.out:
        errs.append("out must be a directory path")
    if errs:
        raise invalid_configuration(errs)


def upgrade_saved_config(d: dict[str, Any]) -> dict[str, Any]:
    """A saved config (config.json, or a checkpoint's) written before a setting existed: fill the
    settings it predates with the values that run used. Before the paper suite (no env_suite): an
    mpe2 run; before true_value_recurrent: the continuation carried the recurrent state; before the
    pettingzoo suite and TensorBoard: their settings at their defaults."""
    if "env_suite" not in d:
        d = {**d, "env_suite": "mpe2", "batch_size_run": 1, "runner": "episode", "action_order": "by_role",
             "true_value_horizon": 0}
    if "true_value_recurrent" not in d:
        d = {**d, "true_value_recurrent": "carry"}
    if d.get("env_suite") == "smax" and "smax_state" not in d:
        d = {**d, "smax_state": "world_state"}  # the smax runs before the setting fed jaxmarl's state as it is
    for name, default in (("env_kwargs", "{}"), ("team_reward", "sum"), ("episode_limit", None), ("use_tensorboard", False),
                          ("strict_env", False), ("smax_state", "smac")):
        if name not in d:
            d = {**d, name: default}
    return d


def physical_memory_bytes() -> Optional[int]:
    """Memory this process may use: the machine's physical memory (os.sysconf), or the cgroup v2
    limit (/sys/fs/cgroup/memory.max, containers) when that is lower; None where unknown."""
    try:
        total = int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None
    try:
        with open("/sys/fs/cgroup/memory.max") as f:
            limit = f.read().strip()
        if limit.isdigit():
            total = min(total, int(limit))
    except OSError:
        pass
    return total


def _gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def check_memory(cfg: TrainConfig, n_agents: int, n_actions: int, obs_dim: int, state_dim: int,
                 episode_limit: int, memory_bytes: Optional[int] = None) -> None:
    """Refuse sizes this machine cannot hold, before anything is allocated (ConfigError).

    Rule: the replay buffer (preallocated, ``replay_buffer_bytes``) is held twice while a
    checkpoint is written (its state_dict is a copy), so 2 x buffer + the networks (current and
    target agent and mixer, gradients and RMSprop state: 4 copies of their float32 parameters,
    ``network_parameter_count``) must fit in ``memory_bytes`` (default: this machine's memory).
    """
    from res_core.app.buffer import replay_buffer_bytes

    memory = physical_memory_bytes() if memory_bytes is None else memory_bytes
    if memory is None:
        return
    per_episode = replay_buffer_bytes(1, n_agents, n_actions, obs_dim, state_dim, episode_limit)
    buffer_bytes = cfg.buffer_size * per_episode
    net_bytes = 4 * 4 * network_parameter_count(cfg, n_agents, n_actions, obs_dim, state_dim)
    need = 2 * buffer_bytes + net_bytes
    if need > memory:
        raise ConfigError(
            f"invalid configuration: buffer_size={cfg.buffer_size} episodes ({_gib(per_episode * 1.0)} each on {cfg.env}: "
            f"{_gib(buffer_bytes)}, held twice while checkpointing) and the networks (rnn_hidden_dim={cfg.rnn_hidden_dim}, "
            f"mixing_embed_dim={cfg.mixing_embed_dim}, hypernet_embed={cfg.hypernet_embed}: {_gib(net_bytes)}) need about "
            f"{_gib(need)}, more than this machine's {_gib(memory)} of memory: lower --buffer-size or the network sizes")


def env_options(cfg: TrainConfig) -> EnvOptions:
    """What the run's environments are built from (``registry.make_team_env``)."""
    return EnvOptions(env_suite=cfg.env_suite, env=cfg.env, opponent=cfg.opponent, action_order=cfg.action_order,
                      sticky_prob=cfg.sticky_prob, env_kwargs=cfg.env_kwargs, team_reward=cfg.team_reward,
                      episode_limit=cfg.episode_limit, reward_scale=cfg.reward_scale, smax_state=cfg.smax_state)


def check_env_sizes(cfg: TrainConfig, info: Any) -> None:
    """The rules that need the env's sizes (``info``: EnvInfo), before anything is allocated:
    ``check_memory``, and the full-space target's K^n <= full_space_max_joint_actions. ConfigError."""
    check_memory(cfg, info.n_agents, info.n_actions, info.obs_dim, info.state_dim, info.episode_limit)
    joint = info.n_actions ** info.n_agents
    if cfg.target == "full" and joint > cfg.full_space_max_joint_actions:
        raise ConfigError(
            f"invalid configuration: target 'full' needs K^n = {info.n_actions}^{info.n_agents} = {joint} joint actions "
            f"on {cfg.env}, more than full_space_max_joint_actions={cfg.full_space_max_joint_actions}")


def network_parameter_count(cfg: TrainConfig, n_agents: int, n_actions: int, obs_dim: int, state_dim: int) -> int:
    """Parameters of one DRQN agent + one mixer (res_core.nn layout): agent fc(in, H), GRU(H, H)
    (3 gates of H x H input and recurrent weights + biases), fc(H, K), in = obs + K + n; QMIX
    two-layer hypernetworks state -> hypernet_embed -> n x E (w1) and E (w_final), biases
    state -> E and state -> E -> 1; VDN has none."""
    H, E, Y = cfg.rnn_hidden_dim, cfg.mixing_embed_dim, cfg.hypernet_embed
    n_in = obs_dim + n_actions + n_agents
    agent = (n_in * H + H) + 2 * (3 * H * H + 3 * H) + (H * n_actions + n_actions)
    mixer = 0
    if cfg.mixer == "qmix":
        mixer = (state_dim * Y + Y + Y * n_agents * E + n_agents * E) + (state_dim * Y + Y + Y * E + E) \
            + (state_dim * E + E) + (state_dim * E + E + E + 1)
    return agent + mixer


def to_dict(cfg: TrainConfig) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def describe_presets() -> str:
    lines = ["presets (--algo):"]
    w = max(map(len, PRESETS))
    for p in PRESETS.values():
        dq = "double" if p.double_q else "single"
        lines.append(f"  {p.name:<{w}}  mixer={p.mixer:<4} target={p.target:<9} reg={p.regularizer:<7} {dq:<6} tui={p.target_update_interval:<3}  {p.description}")
    lines.append("")
    lines.append("per-task defaults (appendix E.1, RES-QMIX): " + "; ".join(
        f"{k}: beta={v['res_beta']}, lambda={v['res_lambda']}" for k, v in TASK_DEFAULTS.items()))
    lines.append(f"smax (appendix E.1, SMAC): beta={SMAX_RES_BETA} on every map, lambda="
                 + ", ".join(f"{v} on {k}" for k, v in SMAX_RES_LAMBDA.items() if k != "MMM2")
                 + f", {SMAX_DEFAULT_RES_LAMBDA} on the others; target_update_interval={SMAX_TARGET_UPDATE_INTERVAL} for every preset")
    return "\n".join(lines)
