#!/usr/bin/env python
"""Raw SMAX speed: res_core's native SMAX against JaxMARL 0.2.0's jitted, vmapped SMAX, N = 1, 8, 64.

The ``--suite smax`` half of bench/env_speed.py:

    make bench-smax                                   # its venv from the lock, then the script
    .venv-smax-bench/bin/python bench/env_speed.py --suite smax [--quick] [--maps 3m 2s3z] [--n 1 8]
    .venv-smax-bench/bin/python bench/env_speed.py --suite smax --baseline-ref REF   # and commit REF's native SMAX

Needs jaxmarl and jax (the ``smax-record`` extra) and res_core's extension in one process;
``make bench-smax`` syncs .venv-smax-bench from the committed lock with that extra and the project
(its base dependencies, torch among them, resolve with jaxmarl's pins). Only res_core's extension
(``res_core._core``) and numpy are imported, not torch: ``res_core/__init__`` imports torch for
the operators, which this benchmark does not use (see :func:`load_core`).

For each map (HeuristicEnemySMAX with its defaults), in one process and interleaved
(bench/_timing.time_row), one call is one lockstep env step of N battles, each ally taking an
action drawn uniformly among its available ones (argmax of uniforms over the available
actions, the same rule on both sides), and every battle that ended restarting at once
(auto-reset) with a fresh seed:

  * jaxmarl N: ``jax.jit`` of ``jax.vmap(env.step)`` (its own auto-reset) with the action draw,
    ``get_avail_actions`` and the key splits inside the one compiled call; then the obs
    (N, n, d), world state (N, S), avail (N, n, K), team reward (N,) and done (N,) copied to
    numpy (``jax.block_until_ready`` then ``np.asarray``), what a torch learner reads each step;
  * native N: ``res_core._core.SmaxBatch`` (the kernel of the smax suite's ``SmaxVecEnv``):
    ``step(actions)`` (actions checked against avail), ``reset(seeds, mask=done)`` for the
    battles that ended, ``observe()`` (obs, world state, avail as numpy arrays), with the
    actions drawn by numpy from pre-drawn uniforms.

  * native REF N (``--baseline-ref REF``): the same on commit REF's extension (bench/_baseline.py
    builds it once, with ``--baseline-profile``, default ``dist`` as `make bench-smax` builds this
    one), the same actions and seeds, so the same battles: what a kernel change bought.

Reported: median time per call, env steps per second (N / time per call), the process CPU time
per call, native over jaxmarl steps per second at the same N, and with a baseline, native over
native REF. Both run on one thread
(RES_CORE_NUM_THREADS=1, XLA_FLAGS=--xla_cpu_multi_thread_eigen=false, unless set). The mean
episode length each side saw is kept in the JSON (the two sides play the same random policy, so
their episodes should be alike). Each side first takes 101 untimed calls (the episode limit), so
that the timed calls see battles at every stage and their resets, as a long rollout does.
Writes bench/env_speed_smax.json.
"""

from __future__ import annotations

import argparse
import glob
import importlib.machinery
import importlib.util
import os
import sys

os.environ.setdefault("RES_CORE_NUM_THREADS", "1")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from _baseline import build_checkout  # noqa: E402
from _timing import fmt_ratio, fmt_time, machine_info, print_table, time_row, write_json  # noqa: E402

MAPS = ("3m", "2s3z", "3s5z", "27m_vs_30m")
N_VALUES = (1, 8, 64)
BURN_IN = 101  # untimed calls first (SMAX's episode limit): battles at mixed stages, resets in every sample
PREDRAWN_FLOATS = 1 << 22  # the native side's pre-drawn uniforms, cycled (16 MiB)
N_PREDRAWN = 4096  # steps of them at most


def load_core():
    """res_core's extension module alone, without running ``res_core/__init__`` (which imports torch)."""
    if "res_core._core" in sys.modules:
        return sys.modules["res_core._core"]
    spec = importlib.util.find_spec("res_core")  # finds the package, does not import it
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("env_speed --suite smax: res_core is not installed (make bench-smax installs it)")
    paths = [p for d in spec.submodule_search_locations for p in glob.glob(os.path.join(d, "_core*.so"))]
    if not paths:
        raise SystemExit("env_speed --suite smax: res_core's extension res_core/_core*.so is not built")
    return load_extension(paths[0], "res_core._core")


def load_extension(path: str, name: str):
    """The extension module at ``path`` under the module name ``name`` (its last part must be
    ``_core``, the name its init function has): a second build loads beside the first."""
    loader = importlib.machinery.ExtensionFileLoader(name, path)
    core = importlib.util.module_from_spec(importlib.util.spec_from_file_location(name, path, loader=loader))
    loader.exec_module(core)
    return core


class NativeStepper:
    """One ``SmaxBatch`` of N battles: each call is one step, then the ended battles restart."""

    def __init__(self, core, map_name: str, n_envs: int, seed: int = 0) -> None:
        self.batch = core.SmaxBatch(map_name, n_envs)
        self.n = n_envs
        self.arange = np.arange(n_envs, dtype=np.int64)
        self.next_seed = n_envs
        self.batch.reset(self.arange.copy())
        self.obs, self.state, self.avail = self.batch.observe()
        na, k = self.batch.n_allies, self.batch.n_actions
        steps = max(16, min(N_PREDRAWN, PREDRAWN_FLOATS // (n_envs * na * k)))
        rng = np.random.default_rng(seed)
        self.u = 1.0 - rng.random((steps, n_envs, na, k), dtype=np.float32)  # (P, N, n, K) in (0, 1]
        self.i = 0
        self.steps = 0
        self.episodes = 0

    def __call__(self):
        u = self.u[self.i % len(self.u)]
        self.i += 1
        actions = np.argmax(self.avail * u, axis=-1)  # (N, n) int64, uniform among the available
        reward, done, _, _ = self.batch.step(actions)
        if done.any():
            self.batch.reset(self.next_seed + self.arange, done)
            self.next_seed += self.n
            self.episodes += int(done.sum())
        self.steps += self.n
        self.obs, self.state, self.avail = self.batch.observe()
        return self.obs, self.state, self.avail, reward, done


class JaxmarlStepper:
    """``jax.jit(jax.vmap(env.step))`` over N battles, the outputs copied to numpy every call."""

    def __init__(self, jax, env, n_envs: int, seed: int = 0) -> None:
        jnp = jax.numpy
        agents = list(env.agents)
        self.n = n_envs

        def one(key, state, avail):  # one battle; avail (n, K) bool
            k_act, k_step = jax.random.split(key)
            u = 1.0 - jax.random.uniform(k_act, avail.shape)  # (n, K) in (0, 1]
            a = jnp.argmax(jnp.where(avail, u, 0.0), axis=-1)  # (n,), uniform among the available
            obs, state, rew, done, _ = env.step(k_step, state, {ag: a[i] for i, ag in enumerate(agents)})
            av = env.get_avail_actions(state)
            out = (jnp.stack([obs[ag] for ag in agents]), obs["world_state"], jnp.stack([av[ag] for ag in agents]),
                   rew[agents[0]], done["__all__"])  # every ally gets the team's reward
            return state, out

        def step(key, state, avail):
            key, sub = jax.random.split(key)
            state, out = jax.vmap(one)(jax.random.split(sub, n_envs), state, avail)
            return key, state, out

        def reset(key):
            _, state = jax.vmap(env.reset)(jax.random.split(key, n_envs))
            av = jax.vmap(env.get_avail_actions)(state)
            # reset's state has weak-typed ints, step's does not: strong types now spare step a second compile
            state = jax.tree.map(lambda x: jax.lax.convert_element_type(x, x.dtype), state)
            return state, jnp.stack([av[ag] for ag in agents], axis=1)

        self.step = jax.jit(step, donate_argnums=(1,))  # the state only: the outputs reach numpy
        self.key, k0 = jax.random.split(jax.random.PRNGKey(seed))
        self.state, self.avail = jax.jit(reset)(k0)
        self.block = jax.block_until_ready
        self.steps = 0
        self.episodes = 0

    def __call__(self):
        self.key, self.state, out = self.step(self.key, self.state, self.avail)
        self.avail = out[2]
        out = tuple(np.asarray(x) for x in self.block(out))  # obs, world state, avail, reward, done
        self.steps += self.n
        self.episodes += int(out[4].sum())
        return out


def check_alike(native_out: tuple, jax_out: tuple, map_name: str, n: int) -> dict:
    """Both sides hand the learner the same arrays (obs, state, avail, reward, done): equal shapes.
    Returns their dtypes per side."""
    dtypes = {}
    for name, a, b in zip(("obs", "state", "avail", "reward", "done"), native_out, jax_out):
        if a.shape != b.shape:
            raise SystemExit(f"{map_name} N={n}: {name} is {a.shape} natively, {b.shape} in jaxmarl")
        dtypes[name] = {"native": str(a.dtype), "jaxmarl": str(b.dtype)}
    return dtypes


def run_map(core, jax, make_env, map_name: str, n_values, rounds: int, budget: float, baseline=None) -> list:
    """The rows of one map; ``baseline``: (REF, its extension module) or None."""
    env = make_env(map_name)
    variants = {}
    for n in n_values:
        variants[f"jaxmarl N={n}"] = JaxmarlStepper(jax, env, n)
        variants[f"native N={n}"] = NativeStepper(core, map_name, n)
        if baseline is not None:
            variants[f"native {baseline[0]} N={n}"] = NativeStepper(baseline[1], map_name, n)
    for v in variants.values():  # the steady state of auto-reset, as in a long rollout
        for _ in range(BURN_IN):
            v()
        v.steps = v.episodes = 0
    outputs = {}
    timings = time_row(variants, min_sample_s=0.02, rounds=rounds, budget_s=budget, outputs=outputs)
    rows = []
    for n in n_values:
        jname, nname = f"jaxmarl N={n}", f"native N={n}"
        bname = f"native {baseline[0]} N={n}" if baseline is not None else None
        dtypes = check_alike(outputs[nname], outputs[jname], map_name, n) if jname in outputs and nname in outputs else None
        jax_sps = n / timings[jname].median if timings[jname].median else None
        base_sps = n / timings[bname].median if bname and timings[bname].median else None
        for name in (jname, nname) + ((bname,) if bname else ()):
            tm, v = timings[name], variants[name]
            sps = n / tm.median if tm.median else None
            rows.append({
                "map": map_name, "variant": name, "n_envs": n, "seconds_per_call": tm.median, "p25": tm.p25,
                "p75": tm.p75, "cpu_seconds_per_call": tm.cpu_median, "rounds": tm.rounds, "number": tm.number,
                "first_call_s": tm.first_call, "error": tm.error, "env_steps_per_s": sps,
                "ratio_to_jaxmarl": sps / jax_sps if sps and jax_sps else None,
                "ratio_to_baseline": sps / base_sps if name == nname and sps and base_sps else None,
                "env_steps_timed": v.steps, "episodes_ended_timed": v.episodes,
                "mean_episode_length": v.steps / v.episodes if v.episodes else None, "dtypes": dtypes,
            })
    return rows


def main(argv: list[str] | None = None, prog: str | None = None) -> None:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer rounds")
    parser.add_argument("--maps", nargs="*", default=list(MAPS))
    parser.add_argument("--n", nargs="*", type=int, default=list(N_VALUES), help="numbers of battles N")
    parser.add_argument("--out", default=os.path.join(HERE, "env_speed_smax.json"))
    parser.add_argument("--baseline-ref", default=None, help="a commit whose native SMAX runs beside this one (built once)")
    parser.add_argument("--baseline-profile", default="dist", help="the cargo profile the baseline is built with")
    args = parser.parse_args(argv)
    core = load_core()
    baseline = None
    if args.baseline_ref:
        python_dir = build_checkout(args.baseline_ref, args.baseline_profile)
        baseline = (args.baseline_ref[:12], load_extension(os.path.join(python_dir, "res_core", "_core.abi3.so"), "baseline._core"))
    bad = [m for m in args.maps if m not in core.SMAX_MAPS]
    if bad or any(n < 1 for n in args.n):
        parser.error(f"--maps: unknown map {bad[0]!r}" if bad else f"--n: expected N >= 1, got {args.n}")
    try:
        import jax
        import jaxmarl
        from jaxmarl.environments.smax import map_name_to_scenario
    except ImportError as exc:
        raise SystemExit(f"env_speed --suite smax: needs jaxmarl and jax (make bench-smax): {exc}") from None
    machine = machine_info()  # before the timing: the load average at the start
    rounds, budget = (5, 3.0) if args.quick else (15, 10.0)
    results, table = [], []
    for map_name in args.maps:
        rows = run_map(core, jax, lambda m: jaxmarl.make("HeuristicEnemySMAX", scenario=map_name_to_scenario(m)),
                       map_name, args.n, rounds, budget, baseline)
        results += rows
        for r in rows:
            sps = r["env_steps_per_s"]
            table.append([r["map"], r["variant"], fmt_time(r["seconds_per_call"]), fmt_time(r["cpu_seconds_per_call"]),
                          f"{sps:,.0f}" if sps else r["error"], fmt_ratio(r["ratio_to_jaxmarl"])]
                         + ([fmt_ratio(r["ratio_to_baseline"])] if baseline else []))
    print("\nRaw SMAX speed, 1 thread, random available actions, auto-reset and host copies included (medians)\n")
    print_table(["map", "variant", "time per call", "CPU per call", "env steps/s", "vs jaxmarl"]
                + ([f"vs {baseline[0]}"] if baseline else []), table)
    machine.update(jax=jax.__version__, jaxlib=_version("jaxlib"), jaxmarl=_version("jaxmarl"),
                   XLA_FLAGS=os.environ.get("XLA_FLAGS"), loadavg_at_end=os.getloadavg())
    write_json(args.out, {"machine": machine, "rows": results, "baseline_ref": args.baseline_ref,
                          "baseline_profile": args.baseline_profile if args.baseline_ref else None})
    print(f"\nwrote {args.out}")


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "?"
