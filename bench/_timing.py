"""Timing helpers shared by the res_core benchmark scripts.

Method: every variant is called once as a warm-up (its time is kept as the first-call time,
which for a torch.compile'd function is the compile time), then an inner repeat count is
calibrated per variant so that one sample lasts at least `min_sample_s`. Samples are taken in
rounds; each round times every variant of the row once, in a rotated order, so that a slow
phase of a noisy shared machine hits all variants alike. The reported figure is the median
over rounds of (sample time / inner repeats).
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Optional


@dataclass
class Timing:
    """The timing of one variant of one benchmark row (seconds per call)."""

    median: Optional[float] = None
    p25: Optional[float] = None
    p75: Optional[float] = None
    rounds: int = 0
    number: int = 0
    first_call: Optional[float] = None  # warm-up call, the compile time for torch.compile
    error: Optional[str] = None
    samples: list = field(default_factory=list)
    cpu_median: Optional[float] = None  # process CPU time per call (all threads), robust to a busy machine
    cpu_samples: list = field(default_factory=list)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["samples"] = [round(x, 9) for x in self.samples]
        d["cpu_samples"] = [round(x, 9) for x in self.cpu_samples]
        return d


def _quantile(xs: list, q: float) -> float:
    xs = sorted(xs)
    if len(xs) == 1:
        return xs[0]
    pos = q * (len(xs) - 1)
    lo = int(pos)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def _short_error(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}".strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:160]


def time_row(variants: dict, *, min_sample_s: float = 0.005, rounds: int = 15, min_rounds: int = 3,
             budget_s: float = 10.0, warmup_calls: int = 2, slow_s: float = 1.0, outputs: Optional[dict] = None) -> dict:
    """Times every callable of `variants` (name -> zero-argument callable), interleaved.

    A variant whose warm-up raises is reported with `error` set and is not timed. Rounds stop
    after `rounds`, or once `budget_s` is spent and at least `min_rounds` were taken. A variant
    whose first call took longer than `slow_s` (and not because it compiled: its second call is
    slow too) is timed in the first round only. `outputs`, if given, receives each variant's
    first result (to check that the variants agree without calling them again).
    """
    out = {name: Timing() for name in variants}
    live, slow = {}, set()
    for name, fn in variants.items():
        try:
            t0 = time.perf_counter()
            result = fn()
            out[name].first_call = time.perf_counter() - t0
            if outputs is not None:
                outputs[name] = result
            for _ in range(warmup_calls - 1):
                t0 = time.perf_counter()
                fn()
                if time.perf_counter() - t0 > slow_s:
                    slow.add(name)
                    break
        except Exception as exc:  # noqa: BLE001 - report, don't crash the whole benchmark
            out[name].error = _short_error(exc)
            continue
        live[name] = fn
    # calibrate the inner repeat count of each variant
    numbers = {}
    for name, fn in live.items():
        number = 1
        while True:
            t0 = time.perf_counter()
            for _ in range(number):
                fn()
            dt = time.perf_counter() - t0
            if dt >= min_sample_s or number >= 1 << 20:
                break
            number = max(number * 2, int(number * min_sample_s / max(dt, 1e-9) * 1.2))
        numbers[name] = number
        out[name].number = number
    names = list(live)
    start = time.perf_counter()
    for r in range(rounds):
        order = names[r % len(names):] + names[:r % len(names)] if names else []
        for name in order:
            if name in slow and r > 0:
                continue
            fn, number = live[name], numbers[name]
            c0, t0 = time.process_time(), time.perf_counter()
            for _ in range(number):
                fn()
            t1, c1 = time.perf_counter(), time.process_time()
            out[name].samples.append((t1 - t0) / number)
            out[name].cpu_samples.append((c1 - c0) / number)
        if r + 1 >= min_rounds and time.perf_counter() - start > budget_s:
            break
    for name in names:
        s = out[name].samples
        out[name].rounds = len(s)
        out[name].median = statistics.median(s)
        out[name].p25 = _quantile(s, 0.25)
        out[name].p75 = _quantile(s, 0.75)
        out[name].cpu_median = statistics.median(out[name].cpu_samples)
    return out


def fmt_time(seconds: Optional[float]) -> str:
    if seconds is None:
        return "-"
    if seconds < 1e-3:
        return f"{seconds * 1e6:.1f} us"
    if seconds < 1.0:
        return f"{seconds * 1e3:.2f} ms"
    return f"{seconds:.2f} s"


def fmt_ratio(x: Optional[float]) -> str:
    if x is None:
        return "-"
    return f"{x:.1f}x" if x >= 10 else f"{x:.2f}x"


def _run(cmd: list) -> str:
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=20).stdout.strip()
    except Exception:  # noqa: BLE001
        return ""


def _dist_version(dist: str) -> Optional[str]:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def machine_info() -> dict:
    """CPU model, cores and the versions the numbers depend on.

    Imports neither torch nor res_core: a benchmark that did not import them (bench/env_speed.py --suite
    smax loads res_core's extension alone) gets their installed versions, and no torch capability.
    """
    import numpy

    torch = sys.modules.get("torch")
    res_core = sys.modules.get("res_core")
    model = ""
    for line in _run(["lscpu"]).splitlines():
        if line.startswith("Model name:"):
            model = line.split(":", 1)[1].strip()
    rustc = _run(["rustc", "--version"])
    info = {
        "cpu_model": model or platform.processor(),
        "cores": os.cpu_count(),
        "python": sys.version.split()[0],
        "torch": torch.__version__ if torch else _dist_version("torch"),
        "numpy": numpy.__version__,
        "res_core": getattr(res_core, "__version__", "?") if res_core else _dist_version("res_core"),
        "rustc": rustc,
        "torch_cpu_capability": getattr(torch.backends.cpu, "get_cpu_capability", lambda: "?")() if torch else None,
        "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"),
        "OPENBLAS_L2_SIZE": os.environ.get("OPENBLAS_L2_SIZE"),
        "RES_CORE_NUM_THREADS": os.environ.get("RES_CORE_NUM_THREADS"),
        "platform": platform.platform(),
        "loadavg_at_start": os.getloadavg(),
    }
    return info


def write_json(path: str, payload: dict) -> None:
    with open(path, "w") as f:
        json.dump(payload, f, indent=1, default=str)
        f.write("\n")


def print_table(headers: list, rows: list, file=None) -> None:
    """A plain fixed-width table (also valid GitHub markdown)."""
    file = file or sys.stdout
    cols = [[str(h)] + [str(r[i]) for r in rows] for i, h in enumerate(headers)]
    widths = [max(len(c) for c in col) for col in cols]
    line = "| " + " | ".join(str(h).ljust(w) for h, w in zip(headers, widths)) + " |"
    print(line, file=file)
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|", file=file)
    for r in rows:
        print("| " + " | ".join(str(x).ljust(w) for x, w in zip(r, widths)) + " |", file=file)
    file.flush()


def set_threads(n: int) -> None:
    """The same thread count for torch (intra-op) and the res_core kernels."""
    import torch

    import res_core

    torch.set_num_threads(n)
    res_core.set_num_threads(n)


Fn = Callable[[], object]
