"""`falconryd battery`: one row per flight, the same rows whatever the worker count, resumable.

The flights are lockstep (simulated time), so nothing here depends on the wall clock;
the Dask runs do start worker processes and talk to them over loopback TCP.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from falconryd.cli import main
from falconryd.sim import battery
from falconryd.sim.battery import (
    COLUMNS,
    _binom_cdf,
    rate_upper_bound,
    read_rows,
    replay_command,
    run_battery,
    summarise,
)

# CI-sized: two short scenarios (one with a fault), two seeds. One flight ≈ 1 s of CPU.
SCENARIOS = "palm-landing,radio-loss"
SEEDS = 2


def _by_job(rows: list[dict[str, str]]) -> dict[tuple[str, ...], dict[str, str]]:
    return {battery.job_key(r): r for r in rows}


def test_zero_in_n_bound_is_one_minus_alpha_to_the_one_over_n() -> None:
    for n in (1, 150, 10_000):
        assert rate_upper_bound(0, n) == pytest.approx(1 - 0.05 ** (1 / n), rel=1e-12)
    # The figures: 0 in 150 bounds the rate only below 2 %, 0 in 10,000 near 3e-4.
    assert 0.019 < rate_upper_bound(0, 150) < 0.020
    assert 2.9e-4 < rate_upper_bound(0, 10_000) < 3.0e-4


def test_clopper_pearson_bound_leaves_five_percent_below_it() -> None:
    for k, n in ((1, 10), (3, 150), (20, 10_000), (9, 10)):
        p = rate_upper_bound(k, n)
        assert k / n < p <= 1.0
        # By definition: at the bound, k or fewer events in n have probability 5 %.
        assert _binom_cdf(k, n, p) == pytest.approx(0.05, abs=1e-9)
    assert rate_upper_bound(1, 10) == pytest.approx(0.3942, abs=1e-4)  # the textbook value
    assert rate_upper_bound(10, 10) == 1.0
    assert rate_upper_bound(2, 100) < rate_upper_bound(3, 100)  # more events, higher bound


def test_summary_counts_replays_and_bounds() -> None:
    def row(sc: str, seed: int, passed: bool, viol: int, checks: str = "") -> dict[str, str]:
        r = dict.fromkeys(COLUMNS, "")
        r.update(scenario=sc, seed=str(seed), planner="smooth", backend="crazyradio",
                 passed="true" if passed else "false", violations=str(viol),
                 failed_checks=checks, violation_kinds="keep_out" if viol else "")  # fmt: skip
        return r

    s = summarise([row("a", 0, True, 0), row("a", 1, False, 1, "no_violations"),
                   row("b", 0, True, 0), row("b", 1, False, 0, "landed")])  # fmt: skip
    assert (s.n, s.passed, s.violations) == (4, 2, 1)
    assert s.pass_rate == 0.5
    assert s.violation_bound == rate_upper_bound(1, 4)
    text = s.text()
    assert "falconryd sim --lockstep --scenario a --seed 1 --planner smooth --backend crazyradio" \
        in text  # fmt: skip
    assert "b seed 1 smooth crazyradio: landed" in text
    assert [f["seed"] for f in s.as_dict()["failed"]] == ["1", "1"]


def _cli_battery(out: Path, workers: int, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "falconryd", "battery", "--scenarios", SCENARIOS,
         "--seeds", str(SEEDS), "--workers", str(workers), "--out", str(out), *extra],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip


def test_one_and_two_workers_give_identical_rows(tmp_path: Path) -> None:
    one = _cli_battery(tmp_path / "one.csv", 1)
    two = _cli_battery(tmp_path / "two.csv", 2)
    assert one.returncode in (0, 1), one.stderr
    assert two.returncode == one.returncode, two.stderr
    assert "in-process" in one.stdout and "LocalCluster of 2 workers" in two.stdout
    a, b = read_rows(tmp_path / "one.csv"), read_rows(tmp_path / "two.csv")
    assert len(a) == len(b) == 2 * SEEDS
    assert _by_job(a) == _by_job(b)  # every cell, floats to the last digit
    for r in a:
        assert r["error"] == "", r["error"]
        assert float(r["sim_time_s"]) > 10 and r["final_state"]
    # The summary is the rows': its pass count, and a replay command for each failure.
    s = summarise(a)
    assert f"{s.passed} passed" in two.stdout
    for r in s.failed:
        assert replay_command(r) in two.stdout


def test_resume_flies_only_what_is_missing_and_survives_a_torn_row(tmp_path: Path) -> None:
    out = tmp_path / "b.csv"
    jobs = battery.jobs_of(["palm-landing"], [0, 1], ["smooth"], ["crazyradio"])
    first = run_battery(jobs[:1], out, workers=1)
    assert first.flown == 1
    with open(out, "a") as f:
        f.write("palm-landing,1,smooth,crazy")  # killed in the middle of a row
    flown: list[dict[str, str]] = []
    second = run_battery(jobs, out, workers=1, resume=True, on_row=flown.append)
    assert (second.flown, second.skipped) == (1, 1)
    assert [r["seed"] for r in flown] == ["1"]
    rows = read_rows(out)
    assert [r["seed"] for r in rows] == ["0", "1"]
    assert second.summary.n == 2
    # Nothing left to fly: resuming again flies nothing and reads the same summary.
    third = run_battery(jobs, out, workers=1, resume=True)
    assert third.flown == 0 and third.summary.passed == second.summary.passed
    # The cells read back to the same floats (repr), to the last digit.
    err = float(rows[1]["landing_error_m"])
    assert math.isfinite(err) and repr(err) == flown[0]["landing_error_m"]


def test_a_worker_killed_mid_flight_loses_nothing(tmp_path: Path) -> None:
    pytest.importorskip("distributed")
    # Three flights on two workers: when the first row arrives the third is running (with two,
    # both could end together on a busy host and leave nothing to kill).
    jobs = battery.jobs_of(["palm-landing"], [0, 1, 2], ["smooth"], ["crazyradio"])
    with battery.dask_client(2, None) as client:
        pids = client.run(os.getpid)
        killed: list[int] = []
        rows = []
        for row in battery._on_dask(client, jobs):
            rows.append(row)
            if not killed:
                # A flight is running somewhere: kill that worker process outright.
                deadline = time.monotonic() + 60
                while time.monotonic() < deadline:
                    busy = [w for w, tasks in client.processing().items() if tasks]
                    if busy:
                        killed.append(pids[busy[0]])
                        os.kill(killed[0], signal.SIGKILL)
                        break
                    time.sleep(0.05)
        if not killed:
            pytest.fail("no running flight to kill")
    assert len(rows) == 3
    assert all(r["error"] == "" for r in rows), [r["error"] for r in rows]
    reference = [battery.fly_row(j) for j in jobs]
    assert _by_job(rows) == _by_job(reference)  # the retried flight is the same flight


def test_bad_arguments_get_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["battery", "--scenarios", "nope", "--out", str(tmp_path / "x.csv")]) == 2
    assert "unknown scenario nope" in capsys.readouterr().err
    existing = tmp_path / "e.csv"
    existing.write_text("something\n")
    assert main(["battery", "--scenarios", "palm-landing", "--out", str(existing)]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["battery", "--scenarios", "palm-landing", "--resume", "--workers", "1",
                 "--out", str(existing)]) == 2  # fmt: skip
    assert "not a battery CSV" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["battery", "--workers", "0"])
    assert "expected a whole number ≥ 1" in capsys.readouterr().err


def test_without_dask_a_clear_line_and_one_worker_still_runs(tmp_path: Path) -> None:
    code = (
        "import sys; sys.modules['dask'] = None; sys.modules['distributed'] = None\n"
        "from falconryd.cli import main\n"
        f"raise SystemExit(main(['battery', '--scenarios', 'palm-landing', '--seeds', '1', "
        f"'--workers', '2', '--out', {str(tmp_path / 'x.csv')!r}]))"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip().splitlines()[-1].startswith("falconryd: Dask is not installed")


def test_compare_write_keeps_the_hand_written_sections(tmp_path: Path) -> None:
    from falconryd.sim.compare import kept_sections

    page = tmp_path / "results.md"
    assert kept_sections(page) == ""  # no page yet
    block = "<!-- kept: battery -->\n## Battery\n\n1 flight\n<!-- /kept -->"
    page.write_text(f"# old tables\n\n{block}\n\nold rest\n")
    assert kept_sections(page).strip() == block


def test_a_csv_with_only_the_header_is_a_battery_that_never_flew(tmp_path: Path) -> None:
    out = tmp_path / "h.csv"
    out.write_text(",".join(COLUMNS) + "\n")  # e.g. the scheduler was unreachable
    run = run_battery([], out, workers=1)  # no --resume needed
    assert (run.flown, run.summary.n) == (0, 0)
    assert out.read_text() == ",".join(COLUMNS) + "\n"  # no second header
