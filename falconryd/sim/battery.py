"""`falconryd battery`: scenarios × seeds × planners × backends, one CSV row per flight, on Dask.

Every flight is an independent lockstep run (`sim/lockstep.py`), so a battery
is embarrassingly parallel: the flights are Dask tasks on a `LocalCluster`
(every core by default, `--workers N`) or on a lab's cluster
(`--scheduler tcp://HOST:8786`; each worker needs the same falconryd
installed). A worker that dies loses only the flights it was running: the
scheduler runs them again elsewhere (Dask's `allowed-failures`, 3 by default);
a flight that killed its worker every time is a row with an `error`, never a
pass. Rows are appended to the CSV as flights finish, each row flushed, so an
interrupted battery keeps everything it finished and `--resume` flies only the
rest. With `--workers 1` (and no scheduler) the flights run in this process:
no Dask needed.

A row holds only what the flight determines (no timings, no worker names), so
the same jobs give the same rows whatever the worker count or order; floats
are written with `repr`, which reads back to the same number.

The summary: pass rate, every failed flight with its scenario and seed and the
one `falconryd sim --lockstep ...` command that replays it, and the 95 % upper
bound on the violation rate (`rate_upper_bound`).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from falconryd.errors import FalconrydError
from falconryd.progress import flight_progress

PLANNERS = ("smooth", "paper")
BACKENDS = ("crazyradio", "mavlink")
CONFIDENCE = 0.95

Job = tuple[str, int, str, str]  # (scenario, seed, planner, backend)
KEY = ("scenario", "seed", "planner", "backend")
# The metrics a row keeps (docs/metrics.md), after the verdict's columns.
METRICS = (
    "landed", "landing_success", "landing_error_m", "time_to_land_s", "min_chest_distance_m",
    "chest_margin_m", "closing_speed_max_mps", "peak_speed_mps", "interventions",
    "path_error_m", "stop_distance_m", "rmse_m", "lag_s", "behind_s",
)  # fmt: skip
COLUMNS = (
    *KEY, "passed", "failed_checks", "violations", "violation_kinds", "final_state",
    "sim_time_s", "error", *METRICS,
)  # fmt: skip


class BatteryError(FalconrydError):
    """A battery cannot run as asked (no Dask, a CSV of another battery, bad arguments)."""


# ------------------------------------------------------------------ one flight


def fly_row(job: Job) -> dict[str, str]:
    """One lockstep flight → its CSV row (runs in a Dask worker, or in this process).

    A flight that raises is a row with the error (and not passed): a bug in the
    simulator must show in the battery, not stop it.
    """
    from falconryd.sim.compare import flight_row
    from falconryd.sim.lockstep import run_scenario

    scenario, seed, planner, backend = job
    try:
        # The battery log's messages, in memory: the metrics read them, no file is kept
        # (`falconryd sim --lockstep` replays any row with its full log).
        r = run_scenario(
            scenario, seed=seed, planner=planner, backend=backend,  # type: ignore[arg-type]
            log_detail="memory",
        )  # fmt: skip
        flight = flight_row(r)
    except Exception as exc:  # (any failure of the flight is the row's)
        return error_row(job, f"{type(exc).__name__}: {exc}")
    m = flight["metrics"]
    kinds = sorted({str(v.get("kind", "?")) for v in m.get("violations") or []})
    row: dict[str, Any] = {
        "scenario": scenario, "seed": seed, "planner": planner, "backend": backend,
        "passed": flight["passed"], "failed_checks": ";".join(flight["failed_checks"]),
        "violations": flight["violations"], "violation_kinds": ";".join(kinds),
        "final_state": flight["final_state"], "sim_time_s": r.sim_time_s, "error": "",
    }  # fmt: skip
    row.update({k: m.get(k) for k in METRICS})
    return {k: cell(row.get(k)) for k in COLUMNS}


def error_row(job: Job, error: str) -> dict[str, str]:
    """The row of a flight that did not finish: failed, with why."""
    row = dict(zip(KEY, job, strict=True)) | {"passed": False, "error": " ".join(error.split())}
    return {k: cell(row.get(k)) for k in COLUMNS}


def cell(v: Any) -> str:
    """A CSV cell: repr for floats (reads back exactly), JSON for containers, '' for None."""
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else str(v)
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v, sort_keys=True)
    return str(v)


def replay_command(row: dict[str, str]) -> str:
    """The one command that flies this row's flight again (same world, same noise)."""
    return (
        f"falconryd sim --lockstep --scenario {row['scenario']} --seed {row['seed']} "
        f"--planner {row['planner']} --backend {row['backend']}"
    )


def job_key(row: dict[str, str]) -> tuple[str, str, str, str]:
    return (row["scenario"], row["seed"], row["planner"], row["backend"])


def jobs_of(
    scenarios: Iterable[str], seeds: Iterable[int], planners: Iterable[str],
    backends: Iterable[str],
) -> list[Job]:  # fmt: skip
    """Every combination, scenario-major (the order rows appear with one worker)."""
    seeds, planners, backends = list(seeds), list(planners), list(backends)
    return [(sc, s, p, b) for sc in scenarios for s in seeds for p in planners for b in backends]


# ------------------------------------------------------------------ the CSV


class RowFile:
    """The battery's CSV: a header, then one flushed row per finished flight."""

    def __init__(self, path: Path, *, resume: bool) -> None:
        self.path = path
        self.done: dict[tuple[str, str, str, str], dict[str, str]] = {}
        if path.exists() and path.stat().st_size > 0:
            header_only = _read_head(path) == ",".join(COLUMNS) + "\n"  # a battery that never flew
            if not resume and not header_only:
                raise BatteryError(f"{path} exists: --resume to continue it, or another --out")
            self._read_existing()
        elif resume and not path.exists():
            pass  # nothing to resume: a fresh battery
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fresh = not path.exists() or path.stat().st_size == 0
            self._f = open(path, "a", newline="", encoding="utf-8")  # noqa: SIM115 (until close)
        except OSError as exc:
            raise BatteryError(f"{path}: cannot write the results ({exc.strerror})") from None
        self._w = csv.DictWriter(self._f, fieldnames=COLUMNS, lineterminator="\n")
        if fresh:
            self._w.writeheader()
            self._f.flush()

    def _read_existing(self) -> None:
        data = self.path.read_bytes()
        if not data.endswith(b"\n"):
            # Interrupted in the middle of a row: that flight runs again.
            cut = data.rfind(b"\n") + 1
            with open(self.path, "r+b") as f:
                f.truncate(cut)
        with open(self.path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            if tuple(reader.fieldnames or ()) != COLUMNS:
                raise BatteryError(
                    f"{self.path}: not a battery CSV of this falconryd (columns differ); "
                    "another --out"
                )
            for row in reader:
                self.done[job_key(row)] = row

    def write(self, row: dict[str, str]) -> None:
        self._w.writerow(row)
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def _read_head(path: Path) -> str:
    with open(path, encoding="utf-8", errors="replace") as f:
        return f.read(len(",".join(COLUMNS)) + 2)


def read_rows(path: str | Path) -> list[dict[str, str]]:
    """The rows of a battery CSV."""
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


# ------------------------------------------------------------------ statistics


def _binom_cdf(k: int, n: int, p: float) -> float:
    """P(X ≤ k) for X ~ Binomial(n, p), summed in log space (n up to millions)."""
    if p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 1.0 if k >= n else 0.0
    lp, lq = math.log(p), math.log1p(-p)
    lg = math.lgamma
    base = lg(n + 1)
    terms = [base - lg(i + 1) - lg(n - i + 1) + i * lp + (n - i) * lq for i in range(k + 1)]
    top = max(terms)
    return min(1.0, math.exp(top) * sum(math.exp(t - top) for t in terms))


def rate_upper_bound(k: int, n: int, confidence: float = CONFIDENCE) -> float:
    """One-sided upper confidence bound on a rate seen k times in n (Clopper–Pearson).

    For k = 0 it is 1 − (1 − confidence)^(1/n) (the "rule of three" ≈ 3/n); otherwise
    the p at which k or fewer events in n have probability 1 − confidence.
    """
    if n <= 0:
        return 1.0
    if k <= 0:
        return 1.0 - (1.0 - confidence) ** (1.0 / n)
    if k >= n:
        return 1.0
    alpha = 1.0 - confidence
    lo, hi = k / n, 1.0  # the CDF falls with p: bisect for CDF(p) = alpha
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _binom_cdf(k, n, mid) > alpha:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12:
            break
    return hi


@dataclass
class Summary:
    """What a battery showed: counts, the failed flights, the bound on the violation rate."""

    n: int = 0
    passed: int = 0
    violations: int = 0  # flights with a safety violation (keep-out, speed, fence)
    errors: int = 0  # flights that did not finish (an exception, a worker that kept dying)
    failed: list[dict[str, str]] = field(default_factory=list)
    per_scenario: dict[str, dict[str, int]] = field(default_factory=dict)

    @property
    def pass_rate(self) -> float:
        return self.passed / self.n if self.n else math.nan

    @property
    def violation_bound(self) -> float:
        return rate_upper_bound(self.violations, self.n)

    @property
    def failure_bound(self) -> float:
        return rate_upper_bound(self.n - self.passed, self.n)

    def add(self, row: dict[str, str]) -> None:
        self.n += 1
        ok = row["passed"] == "true"
        viol = int(row["violations"] or 0) > 0
        self.passed += ok
        self.violations += viol
        self.errors += bool(row["error"])
        s = self.per_scenario.setdefault(row["scenario"], {"n": 0, "passed": 0, "violations": 0})
        s["n"] += 1
        s["passed"] += ok
        s["violations"] += viol
        if not ok or viol:
            self.failed.append(row)

    def as_dict(self) -> dict[str, Any]:
        return {
            "flights": self.n, "passed": self.passed, "pass_rate": self.pass_rate,
            "violations": self.violations, "errors": self.errors,
            "violation_rate_upper_95": self.violation_bound,
            "failure_rate_upper_95": self.failure_bound,
            "per_scenario": self.per_scenario,
            "failed": [
                {**{k: r[k] for k in (*KEY, "failed_checks", "violation_kinds", "error")},
                 "replay": replay_command(r)}
                for r in sorted(self.failed, key=_order)
            ],
        }  # fmt: skip

    def text(self) -> str:
        n = self.n
        if n == 0:
            return "battery: no flights"
        lines = [
            f"battery: {n} flights, {self.passed} passed ({self.pass_rate:.1%})"
            + (f", {self.errors} did not finish" if self.errors else ""),
            f"violations: {self.violations} flights; violation rate ≤ {self.violation_bound:.2e} "
            f"(95 % upper bound{', zero in ' + str(n) if not self.violations else ''})",
            f"failed expectations: {n - self.passed} flights; failure rate ≤ "
            f"{self.failure_bound:.2e} (95 % upper bound)",
            "",
            f"{'scenario':<22} {'flights':>7} {'passed':>7} {'violations':>10}",
        ]
        for sc, s in sorted(self.per_scenario.items()):
            lines.append(f"{sc:<22} {s['n']:>7} {s['passed']:>7} {s['violations']:>10}")
        if self.failed:
            lines += ["", "failed flights (replay each with the command shown):"]
            for r in sorted(self.failed, key=_order):
                why = r["error"] or ", ".join(
                    x for x in (r["failed_checks"], r["violation_kinds"]) if x
                )
                lines.append(f"  {r['scenario']} seed {r['seed']} {r['planner']} "
                             f"{r['backend']}: {why}")  # fmt: skip
                lines.append(f"    {replay_command(r)}")
        return "\n".join(lines)


def _order(row: dict[str, str]) -> tuple[str, int, str, str]:
    return (row["scenario"], int(row["seed"]), row["planner"], row["backend"])


def summarise(rows: Iterable[dict[str, str]]) -> Summary:
    s = Summary()
    for r in rows:
        s.add(r)
    return s


# ------------------------------------------------------------------ running


def _in_process(jobs: list[Job]) -> Iterator[dict[str, str]]:
    for j in jobs:
        yield fly_row(j)


@contextlib.contextmanager
def dask_client(workers: int | None, scheduler: str | None) -> Iterator[Any]:
    """A Dask client: of the cluster at `scheduler`, or of a LocalCluster of `workers`
    single-threaded worker processes (every core by default)."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise BatteryError(
            "Dask is not installed: pip install 'falconryd[cluster]' (or --workers 1 to fly "
            "in this process)"
        ) from None
    if scheduler:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise BatteryError(f"no Dask scheduler at {scheduler} ({exc})") from None
        try:
            _check_workers(client)
            yield client
        finally:
            client.close()
        return
    n = workers or os.cpu_count() or 1
    # Processes, one thread each: a flight is pure Python (the GIL), and a worker that dies
    # takes only its own flight with it.
    with LocalCluster(
        n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
        silence_logs=logging.ERROR,
    ) as cluster, Client(cluster) as client:  # fmt: skip
        yield client


def _check_workers(client: Any) -> None:
    """Every worker of a remote cluster runs this falconryd (else its rows would differ)."""
    from falconryd import __version__

    def version() -> str:
        import falconryd

        return str(falconryd.__version__)

    try:
        seen = client.run(version)
    except Exception as exc:  # (a worker without falconryd at all)
        raise BatteryError(f"the Dask workers cannot run falconryd ({exc})") from None
    other = {w: v for w, v in seen.items() if v != __version__}
    if other:
        raise BatteryError(
            f"Dask workers run another falconryd ({', '.join(sorted(set(other.values())))}; "
            f"this is {__version__}): install the same on every worker"
        )
    if not seen:
        raise BatteryError("the Dask cluster has no workers")


def _on_dask(client: Any, jobs: list[Job]) -> Iterator[dict[str, str]]:
    from dask.distributed import as_completed

    futures = {
        client.submit(fly_row, j, key=f"flight-{j[0]}-{j[1]}-{j[2]}-{j[3]}", pure=False): j
        for j in jobs
    }
    for fut in as_completed(futures):
        job = futures.pop(fut)
        try:
            row = fut.result()
        except Exception as exc:  # (KilledWorker: it died every time it flew)
            row = error_row(job, f"{type(exc).__name__}: {exc}")
        fut.release()
        yield row


@dataclass
class BatteryRun:
    """What `run_battery` did: the summary of every row in the file, and this run's share."""

    summary: Summary
    flown: int  # flights flown by this run (the rest were already in the file)
    skipped: int
    wall_s: float
    where: str  # "in-process" | "LocalCluster of N workers" | the scheduler's address


def run_battery(
    jobs: list[Job],
    out: str | Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    progress: bool = False,
    dask: bool | None = None,
    on_row: Callable[[dict[str, str]], None] | None = None,
) -> BatteryRun:
    """Fly `jobs` (those not already in `out` when resuming), appending each row to `out`.

    `dask`: None = in this process for `workers == 1` without a scheduler, else on Dask;
    True forces Dask (a LocalCluster of one worker, for the scale bench).
    """
    if workers is not None and workers < 1:
        raise BatteryError(f"--workers must be ≥ 1, got {workers}")
    if workers is not None and scheduler is not None:
        raise BatteryError("--workers is the local cluster's size: not with --scheduler")
    path = Path(out)
    rows = RowFile(path, resume=resume)
    try:
        wanted = {(sc, str(s), p, b) for sc, s, p, b in jobs}
        todo = [j for j in jobs if (j[0], str(j[1]), j[2], j[3]) not in rows.done]
        summary = summarise(r for k, r in rows.done.items() if k in wanted)
        use_dask = dask if dask is not None else (scheduler is not None or workers != 1)
        t0 = time.monotonic()
        with contextlib.ExitStack() as stack:
            if use_dask and todo:
                client = stack.enter_context(dask_client(workers, scheduler))
                n = len(client.scheduler_info().get("workers", {}))
                where = scheduler or f"LocalCluster of {n} workers"
                stream = _on_dask(client, todo)
            else:
                where = "in-process"
                stream = _in_process(todo)
            with flight_progress(len(todo), "battery", enabled=progress) as advance:
                for row in stream:
                    rows.write(row)
                    summary.add(row)
                    if on_row is not None:
                        on_row(row)
                    advance(note=f"pass {summary.pass_rate:.1%}")
        return BatteryRun(summary, len(todo), len(jobs) - len(todo), time.monotonic() - t0, where)
    finally:
        rows.close()


# ------------------------------------------------------------------ the command


def _names(text: str, known: Iterable[str], what: str) -> list[str]:
    known = list(known)
    names = [x.strip() for x in text.split(",") if x.strip()]
    if names == ["all"]:
        return known
    bad = [x for x in names if x not in known]
    if bad or not names:
        raise BatteryError(f"unknown {what} {', '.join(bad) or '(none given)'}: one of "
                           f"{', '.join(known)} (or all)")  # fmt: skip
    return list(dict.fromkeys(names))


def run_battery_cli(args: argparse.Namespace) -> int:
    from falconryd.sim.scenarios import list_scenarios

    scenarios = _names(args.scenarios, list_scenarios(), "scenario")
    planners = _names(args.planners, PLANNERS, "planner")
    backends = _names(args.backends, BACKENDS, "backend")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    jobs = jobs_of(scenarios, seeds, planners, backends)
    if not args.json:
        print(
            f"battery: {len(jobs)} flights ({len(scenarios)} scenarios × {len(seeds)} seeds × "
            f"{len(planners)} planners × {len(backends)} backends) → {args.out}",
            file=sys.stderr, flush=True,
        )  # fmt: skip
    run = run_battery(
        jobs, args.out, workers=args.workers, scheduler=args.scheduler, resume=args.resume,
        progress=not args.json,
    )  # fmt: skip
    rate = run.flown / run.wall_s if run.wall_s > 0 else math.nan
    where = f"{run.flown} flown ({run.where}) in {run.wall_s:.0f} s, {rate:.2f} flights/s"
    if run.skipped:
        where += f"; {run.skipped} already in {args.out}"
    if args.json:
        extra = {"flown": run.flown, "skipped": run.skipped, "wall_s": run.wall_s,
                 "where": run.where, "csv": str(args.out)}  # fmt: skip
        print(json.dumps({**run.summary.as_dict(), **extra}))
    else:
        print(run.summary.text())
        print(f"\n{where}")
    return 0 if run.summary.passed == run.summary.n else 1


def register(sub: argparse._SubParsersAction) -> None:
    from falconryd.sim.cli import _nonnegative_int, _positive_int

    b = sub.add_parser(
        "battery",
        help="a lockstep battery: scenarios × seeds × planners × backends, one CSV row per "
        "flight, on Dask",
    )
    b.add_argument("--scenarios", default="all", help="comma-separated names, or all (default)")
    b.add_argument("--seeds", type=_positive_int, default=20, help="seeds per scenario (20)")
    b.add_argument("--first-seed", type=_nonnegative_int, default=0, help="first seed (0)")
    b.add_argument("--planners", default="smooth", help="smooth, paper or all (default smooth)")
    b.add_argument(
        "--backends", default="crazyradio", help="crazyradio, mavlink or all (default crazyradio)"
    )
    b.add_argument(
        "--workers", type=_positive_int, default=None,
        help="local Dask worker processes (default: every core; 1: in this process, no Dask)",
    )  # fmt: skip
    b.add_argument(
        "--scheduler", metavar="tcp://HOST:8786",
        help="run on this Dask cluster instead (every worker needs this falconryd)",
    )  # fmt: skip
    b.add_argument("--out", default="battery.csv", help="the rows, CSV (default battery.csv)")
    b.add_argument(
        "--resume", action="store_true", help="keep the rows already in --out, fly the rest"
    )
    b.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    b.set_defaults(func=run_battery_cli)
