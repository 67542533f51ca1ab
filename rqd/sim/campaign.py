"""Robustness campaigns: a scenario run many times in virtual time, each run on a plant whose
truth is drawn from an uncertainty profile (:mod:`rqd.drivers.fake.profiles`) with its own
seed, which is also the run's noise seed; ``rqd sim --scenario S --fast --profile P
--truth-seed SEED`` replays any run exactly.

The unit of work is :func:`run_one` (one :func:`rqd.sim.fast.run_fast`), a plain function of
a picklable :class:`RunSpec`, so the runs go to local worker processes
(:class:`concurrent.futures.ProcessPoolExecutor`) or to a Dask cluster
(``dask.distributed``, the ``campaign`` extra) unchanged. :func:`summarise` is pure: success
rate per scenario with its Wilson 95 % interval, percentiles of every criterion, the worst
runs with their seeds and replay commands; :func:`write_plots` draws a CDF per criterion and
each criterion against the deviations it follows most.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

PERCENTILES = (1, 5, 50, 95, 99)
Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile
WORST = 5  # worst runs listed per scenario


@dataclass(frozen=True)
class RunSpec:
    """One run: scenario (bundled name or file), truth/noise seed, profile, base config."""

    scenario: str
    seed: int
    profile: str
    config: str | None = None
    sets: tuple[tuple[str, float], ...] = ()


def replay_command(spec: RunSpec) -> str:
    """The command that replays ``spec`` (the same truth and noise)."""
    cmd = f"rqd sim --scenario {spec.scenario} --fast --profile {spec.profile} " \
          f"--truth-seed {spec.seed}"
    if spec.config:
        cmd += f" --config {spec.config}"
    for k, v in spec.sets:
        cmd += f" --set {k}={v:g}"
    return cmd


def flat_deviations(dev: dict[str, Any]) -> dict[str, float]:
    """Deviations as scalars: a tuple field ``f`` becomes ``f[0]``..; per-rotor fields also
    give their mean ``f.mean``; bools 0/1."""
    out: dict[str, float] = {}
    for k, v in dev.items():
        if isinstance(v, list | tuple):
            for i, x in enumerate(v):
                out[f"{k}[{i}]"] = float(x)
            if len(v) == 4:
                out[f"{k}.mean"] = float(sum(v)) / 4.0
        else:
            out[k] = float(v)
    return out


def run_one(spec: RunSpec) -> dict[str, Any]:
    """Run ``spec`` (in whatever process): the run's record for :func:`summarise`."""
    from rqd.cli.sim import scenario_config
    from rqd.drivers.fake.profiles import sample, with_truth
    from rqd.sim.fast import run_fast
    from rqd.sim.scenario import load_scenario

    t0 = time.perf_counter()
    sc = load_scenario(spec.scenario, dict(spec.sets) or None)
    cfg, _ = scenario_config(spec.config, sc.config_overrides, spec.seed)
    truth = sample(spec.profile, spec.seed)
    cfg = with_truth(cfg, truth)
    cfg = cfg.model_copy(update={"logging": cfg.logging.model_copy(update={"enabled": False})})
    res = run_fast(cfg, sc)
    crit = [{"metric": c["metric"], "op": c["op"], "value": c["value"], "gate": c["gate"],
             "measured": _num(c["measured"]), "pass": bool(c["pass"])} for c in res.criteria]
    return {"scenario": sc.name, "seed": spec.seed, "profile": spec.profile,
            "passed": bool(res.passed), "failure": res.failure, "criteria": crit,
            "deviations": flat_deviations(truth.model_dump(include=set(truth.deviations()))),
            "sim_time_s": res.sim_time, "wall_time_s": time.perf_counter() - t0,
            "replay": replay_command(spec)}


def _num(x: Any) -> float | None:
    if isinstance(x, bool):
        return float(x)
    if isinstance(x, int | float) and math.isfinite(x):
        return float(x)
    return None


# -- running -----------------------------------------------------------------------------------

def specs(scenarios: Iterable[str], runs: int, profile: str, *, seed0: int = 0,
          config: str | None = None) -> list[RunSpec]:
    """``runs`` specs per scenario, seeds seed0 .. seed0 + runs - 1 (the same truths for
    every scenario, so scenarios compare on the same vehicles)."""
    if runs < 1:
        raise ValueError(f"runs must be >= 1 (got {runs})")
    return [RunSpec(name, seed0 + i, profile, config) for name in scenarios
            for i in range(runs)]


def run_local(todo: list[RunSpec], workers: int) -> Iterator[dict[str, Any]]:
    """Run ``todo`` on ``workers`` local processes (1: in this process), records as they
    finish. The pool's processes are started fresh (spawn) and shut down on every exit."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1 (got {workers})")
    if workers == 1:
        for s in todo:
            yield run_one(s)
        return
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                             initializer=_worker_init) as pool:
        futs = [pool.submit(run_one, s) for s in todo]
        try:
            for f in as_completed(futs):
                yield f.result()
        finally:
            for f in futs:
                f.cancel()


def _worker_init() -> None:
    """A campaign worker runs at the lowest priority (the machine is shared)."""
    try:
        os.nice(19)
    except OSError:
        pass


def run_dask(todo: list[RunSpec], scheduler: Any) -> Iterator[dict[str, Any]]:
    """Run ``todo`` on a Dask cluster: ``scheduler`` is its address (``tcp://host:8786``) or
    a ``distributed.Client``. Records as they finish."""
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError:
        raise RuntimeError("--scheduler needs dask.distributed: pip install 'rqd[campaign]'") \
            from None
    own = not isinstance(scheduler, Client)
    client = Client(scheduler, timeout=30) if own else scheduler  # type: ignore[no-untyped-call]
    try:
        futs = [client.submit(run_one, s, pure=False) for s in todo]
        for f in dask_completed(futs):  # type: ignore[no-untyped-call]
            yield f.result()
    finally:
        if own:
            client.close()


class Progress:
    """A progress bar on stderr: done/total, passes, rate, time left."""

    def __init__(self, total: int, quiet: bool = False, width: int = 30) -> None:
        self.total, self.quiet, self.width = total, quiet, width
        self.done = self.passed = 0
        self.t0 = time.monotonic()
        self.tty = sys.stderr.isatty()
        self._last_line = -1

    def __call__(self, rec: dict[str, Any]) -> None:
        self.done += 1
        self.passed += bool(rec["passed"])
        if self.quiet:
            return
        el = time.monotonic() - self.t0
        left = el / self.done * (self.total - self.done)
        n = int(self.width * self.done / self.total)
        bar = "#" * n + "-" * (self.width - n)
        line = (f"[{bar}] {self.done}/{self.total} passed {self.passed} "
                f"({rec['scenario']} seed {rec['seed']}: {'pass' if rec['passed'] else 'FAIL'})"
                f" {60 * self.done / max(el, 1e-9):.1f} runs/min, {left:.0f} s left")
        if self.tty:
            print(f"\r\x1b[K{line}", end="" if self.done < self.total else "\n",
                  file=sys.stderr, flush=True)
        elif (10 * self.done) // self.total != self._last_line or self.done == self.total:
            self._last_line = (10 * self.done) // self.total
            print(line, file=sys.stderr, flush=True)


# -- the report ----------------------------------------------------------------------------------

def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a success rate k/n at z (default 95 %)."""
    if n <= 0:
        raise ValueError("wilson: n must be > 0")
    p = k / n
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)


def margin(c: dict[str, Any]) -> float:
    """How far a criterion's figure is inside its bar, relative to the bar (< 0: failed;
    a missing figure: -inf; report-only criteria: +inf)."""
    x, v, op = c["measured"], float(c["value"]), c["op"]
    x = None if x is None else float(x)
    if op == "report":
        return math.inf
    if x is None:
        return -math.inf
    scale = max(abs(v), 1.0)
    if op == "<=":
        return (v - x) / scale
    if op == ">=":
        return (x - v) / scale
    return -abs(x - v) / scale


def _by_scenario(records: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    by: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        by.setdefault(r["scenario"], []).append(r)
    return by


def _criterion(rs: list[dict[str, Any]], c0: dict[str, Any]) -> dict[str, Any]:
    """One criterion over the runs ``rs``: its bar, how many measured it and failed it, the
    percentiles and range of its figure."""
    m = c0["metric"]
    xs = [c["measured"] for r in rs for c in r["criteria"]
          if c["metric"] == m and c["measured"] is not None]
    fails = sum(1 for r in rs for c in r["criteria"] if c["metric"] == m and not c["pass"])
    entry: dict[str, Any] = {"op": c0["op"], "value": c0["value"], "measured": len(xs),
                             "fails": fails}
    if xs:
        a = np.asarray(xs, dtype=float)
        entry.update({f"p{q}": float(np.percentile(a, q)) for q in PERCENTILES})
        entry.update({"min": float(a.min()), "max": float(a.max())})
    return entry


def _worst_key(r: dict[str, Any]) -> tuple[int, float]:
    return (int(r["passed"]), min((margin(c) for c in r["criteria"]), default=math.inf))


def _worst(rs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The :data:`WORST` runs (failed first, then by their tightest margin)."""
    return [{"seed": r["seed"], "passed": r["passed"], "failure": r["failure"],
             "failed": [c["metric"] for c in r["criteria"] if not c["pass"]],
             "tightest": min(r["criteria"], key=margin)["metric"] if r["criteria"] else "",
             "replay": r["replay"]} for r in sorted(rs, key=_worst_key)[:WORST]]


def _scenario_summary(rs: list[dict[str, Any]]) -> dict[str, Any]:
    """One scenario's runs (sorted by seed here): success rate and interval, criteria,
    worst runs, time."""
    rs.sort(key=lambda r: r["seed"])
    k, n = sum(r["passed"] for r in rs), len(rs)
    lo, hi = wilson(k, n)
    crit = {c0["metric"]: _criterion(rs, c0) for c0 in rs[0]["criteria"]}
    return {"runs": n, "passed": k, "success_rate": k / n, "wilson95": [lo, hi],
            "criteria": crit, "worst": _worst(rs),
            "wall_time_s": sum(r["wall_time_s"] for r in rs),
            "sim_time_s": sum(r["sim_time_s"] for r in rs)}


def summarise(records: list[dict[str, Any]], profile: str) -> dict[str, Any]:
    """The campaign's report (JSON-able) from its run records."""
    return {"profile": profile, "runs": len(records),
            "scenarios": {name: _scenario_summary(rs)
                          for name, rs in sorted(_by_scenario(records).items())}}


def table(summary: dict[str, Any]) -> str:
    """The report as text: one block per scenario."""
    lines = [f"campaign: profile {summary['profile']}, {summary['runs']} runs"]
    for name, s in summary["scenarios"].items():
        lo, hi = s["wilson95"]
        lines.append("")
        lines.append(f"{name}: {s['passed']}/{s['runs']} passed ({100 * s['success_rate']:.1f} %,"
                     f" 95 % interval {100 * lo:.1f}-{100 * hi:.1f} %)")
        lines.append(f"  {'criterion':<28} {'bar':>10} {'p1':>9} {'p5':>9} {'p50':>9} "
                     f"{'p95':>9} {'p99':>9} {'fails':>5}")
        for m, c in s["criteria"].items():
            bar = "report" if c["op"] == "report" else f"{c['op']} {c['value']:g}"
            ps = " ".join(f"{c[f'p{q}']:9.4g}" if f"p{q}" in c else f"{'-':>9}"
                          for q in PERCENTILES)
            lines.append(f"  {m:<28} {bar:>10} {ps} {c['fails']:>5}")
        for w in s["worst"]:
            if not w["passed"]:
                why = ", ".join(w["failed"]) or w["failure"]
                lines.append(f"  worst: seed {w['seed']} FAIL ({why}); {w['failure']}"[:200])
                lines.append(f"     replay: {w['replay']}")
        if all(w["passed"] for w in s["worst"]) and s["worst"]:
            w = s["worst"][0]
            lines.append(f"  tightest: seed {w['seed']} ({w['tightest']}); replay: {w['replay']}")
    return "\n".join(lines)


def run_campaign(todo: list[RunSpec], *, workers: int = 1, scheduler: Any = None,
                 progress: Callable[[dict[str, Any]], None] | None = None
                 ) -> list[dict[str, Any]]:
    """Every run of ``todo`` (Dask when ``scheduler`` is given, else local workers)."""
    it = run_dask(todo, scheduler) if scheduler is not None else run_local(todo, workers)
    out = []
    for rec in it:
        out.append(rec)
        if progress is not None:
            progress(rec)
    return out


def write_plots(out: Path, records: list[dict[str, Any]], top: int = 4) -> list[Path]:
    """A CDF per criterion (every scenario on one axes) and, per scenario and criterion, the
    criterion against the ``top`` deviations it correlates with most (Spearman). Needs
    matplotlib (the plots extra)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    by = _by_scenario(records)
    metrics: dict[str, dict[str, Any]] = {}
    for r in records:
        for c in r["criteria"]:
            metrics.setdefault(c["metric"], c)
    paths = [p for m, c0 in metrics.items() if (p := _cdf(plt, out, m, c0, by)) is not None]
    for name, rs in sorted(by.items()):
        paths += _scatters(plt, out, name, rs, list(metrics), top)
    return paths


def _cdf(plt: Any, out: Path, m: str, c0: dict[str, Any],
         by: dict[str, list[dict[str, Any]]]) -> Path | None:
    """``cdf_<m>.png``: criterion ``m``'s CDF per scenario and its bar; None if no run
    measured it."""
    fig, ax = plt.subplots(figsize=(6, 4))
    drawn = False
    for name, rs in sorted(by.items()):
        xs = np.sort([c["measured"] for r in rs for c in r["criteria"]
                      if c["metric"] == m and c["measured"] is not None])
        if xs.size:
            ax.step(xs, np.arange(1, xs.size + 1) / xs.size, where="post", label=name)
            drawn = True
    if not drawn:
        plt.close(fig)
        return None
    if c0["op"] in ("<=", ">="):
        ax.axvline(float(c0["value"]), color="k", ls="--", lw=1, label=f"bar {c0['op']} "
                                                                      f"{c0['value']:g}")
    ax.set_xlabel(m)
    ax.set_ylabel("fraction of runs")
    ax.set_title(f"CDF of {m}")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    p = out / f"cdf_{m}.png"
    fig.tight_layout()
    fig.savefig(p, dpi=90)
    plt.close(fig)
    return p


def _scatters(plt: Any, out: Path, name: str, rs: list[dict[str, Any]], metrics: list[str],
              top: int) -> list[Path]:
    """Scenario ``name``'s scatter plots, one per criterion that varies (none under three
    runs or without deviations)."""
    keys = sorted({k for r in rs for k in r["deviations"]})
    if len(rs) < 3 or not keys:
        return []
    dev = np.array([[r["deviations"].get(k, 0.0) for k in keys] for r in rs])
    ok = np.array([r["passed"] for r in rs])
    paths = []
    for m in metrics:
        ys = [next((c["measured"] for c in r["criteria"] if c["metric"] == m), None)
              for r in rs]
        if any(y is None for y in ys) or np.ptp(np.asarray(ys, dtype=float)) == 0:
            continue
        y = np.asarray(ys, dtype=float)
        paths.append(_scatter(plt, out / f"scatter_{name}_{m}.png",
                              f"{name}: {m} against the deviations it follows most", m, keys,
                              dev, y, ok, top))
    return paths


def _scatter(plt: Any, p: Path, title: str, m: str, keys: list[str], dev: np.ndarray,
             y: np.ndarray, ok: np.ndarray, top: int) -> Path:
    """Criterion ``m`` (``y``) against the ``top`` deviations (columns of ``dev``) it
    follows most, passed and failed runs apart, to ``p``."""
    rho = [abs(_spearman(dev[:, j], y)) for j in range(len(keys))]
    order = np.argsort(rho)[::-1][:top]
    fig, axs = plt.subplots(1, len(order), figsize=(3.2 * len(order), 3), sharey=True)
    axs = np.atleast_1d(axs)
    for ax, j in zip(axs, order, strict=True):
        ax.scatter(dev[ok, j], y[ok], s=10, label="passed")
        ax.scatter(dev[~ok, j], y[~ok], s=14, c="r", marker="x", label="failed")
        ax.set_xlabel(f"{keys[j]} (rho {rho[j]:.2f})", fontsize=8)
        ax.grid(True, alpha=0.3)
    axs[0].set_ylabel(m, fontsize=8)
    axs[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(p, dpi=80)
    plt.close(fig)
    return p


def _spearman(x: np.ndarray, y: np.ndarray) -> float:
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        return 0.0
    rx = np.argsort(np.argsort(x)).astype(float)
    ry = np.argsort(np.argsort(y)).astype(float)
    return float(np.corrcoef(rx, ry)[0, 1])


def spec_dict(s: RunSpec) -> dict[str, Any]:
    """A spec as JSON."""
    return asdict(s)
