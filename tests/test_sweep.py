"""uvs sweep on a real dask.distributed cluster: a scheduler and workers started as
separate processes on 127.0.0.1 (no mock), the rows against direct runs."""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from uvs.diagrams.config_io import ConfigError
from uvs.diagrams.runner import run_servo_task
from uvs.diagrams.scenario import scenario_from_mapping
from uvs.diagrams.sweep import (
    WORKER_DIED, ResultsFile, failure_reason, read_results, run_sweep, submission_order, summarize,
)
from uvs.diagrams.sweep_spec import SweepCase, spec_from_mapping, study_cases

SPEC = {
    "name": "t",
    "methods": ["ibuvs-c"],
    "base": "case1",
    "samples": 2,
    "seed": 5,
    "admissible_only": False,
    "vary": {
        "start_rotation": {"axis": "optical", "angle_deg": {"uniform": [-60, 60]}, "tilt_deg": {"uniform": [0, 10]}},
        "start_translation": {"length_m": {"uniform": [0.05, 0.15]}},
        "camera": {"focal_px": {"uniform": [260, 320]}},
    },
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Cluster:
    """`dask scheduler` and `dask worker` processes, as a user starts them."""

    def __init__(self, tmp: Path) -> None:
        self.port = _free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.env = dict(os.environ, DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES="1", OPENBLAS_NUM_THREADS="1",
                        DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED="False")
        self.tmp = tmp
        self.scheduler = subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port",
             str(self.port), "--no-dashboard"],
            env=self.env, stdout=subprocess.DEVNULL, stderr=(tmp / "scheduler.log").open("w"),
        )
        self.workers: list[subprocess.Popen] = []

    def start_worker(self) -> subprocess.Popen:
        worker = subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_worker", self.address, "--nthreads", "1", "--nworkers", "1",
             "--no-dashboard", "--no-nanny", "--host", "127.0.0.1"],
            env=self.env, stdout=subprocess.DEVNULL, stderr=(self.tmp / f"worker{len(self.workers)}.log").open("w"),
        )
        self.workers.append(worker)
        return worker

    def wait_for_workers(self, n: int, timeout_s: float = 60.0) -> None:
        from dask.distributed import Client

        with Client(self.address, timeout="30s") as client:
            client.wait_for_workers(n, timeout=timeout_s)

    def close(self) -> None:
        for p in [*self.workers, self.scheduler]:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in [*self.workers, self.scheduler]:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()


@pytest.fixture
def cluster(tmp_path):
    c = Cluster(tmp_path)
    c.start_worker()
    try:
        c.wait_for_workers(1)
        yield c
    finally:
        c.close()


def test_a_sweep_through_a_real_scheduler_and_worker_matches_direct_runs(cluster, tmp_path):
    """Each row is what the same run gives in this process (ground truth from the
    simulator); results.csv is complete and loadable; --resume runs nothing again;
    an --out that holds results is refused before any run."""
    spec = spec_from_mapping(SPEC)
    out = tmp_path / "out"
    seen: list[tuple[int, int]] = []
    outcome = run_sweep(spec, out, scheduler=cluster.address, on_row=lambda row, done, total: seen.append((done, total)))
    assert outcome.interrupted is None and seen[-1] == (2, 2)
    rows = {r["scenario"]: r for r in read_results(out / "results.csv")}
    assert set(rows) == {"t_0000", "t_0001"}
    cases, _ = study_cases(spec)
    for case in cases:
        direct = run_servo_task(scenario_from_mapping(case.scenario, name=case.name), "ibuvs-c", camera="ideal",
                                arm="kinematic").report
        row = rows[case.name]
        assert row["status"] == ("converged" if direct["converged"] else "failed")
        assert row["camera"] == "ideal" and row["arm"] == "kinematic" and int(row["worker"]) != os.getpid()
        for key in ("ee_path_ratio", "camera_path_ratio", "final_translation_error_m", "sim_time_s"):
            assert row[key] == pytest.approx(direct[key], rel=1e-9), key
        assert row["start_rotation_deg"] > 0 and 0.05 <= row["start_translation_m"] <= 0.15
        assert 260 <= row["vary.focal_px"] <= 320
    summary = json.loads((out / "summary.json").read_text())
    assert summary["methods"]["ibuvs-c"]["runs"] == 2
    assert "| ibuvs-c | 2 |" in (out / "summary.md").read_text()
    with (out / "results.csv").open() as fh:
        header = next(csv.reader(fh))
    assert header[:4] == ["scenario", "method", "status", "failure"]

    again = run_sweep(spec, out, scheduler=cluster.address, resume=True)
    assert len(again.rows) == 2 and again.meta["runs_done"] == 2
    with pytest.raises(ConfigError, match="--out .* holds a results.csv already"):
        run_sweep(spec, out, scheduler=cluster.address)
    with pytest.raises(ConfigError, match="another study"):
        run_sweep(spec_from_mapping(dict(SPEC, seed=6)), out, scheduler=cluster.address, resume=True)


@pytest.mark.slow
def test_the_sweep_hands_each_free_worker_the_next_run_in_order(tmp_path, monkeypatch):
    """On its LocalCluster one run per worker is with the scheduler at a time (the next
    goes when one finishes), so each free worker takes the next run in submission_order
    (tested above) instead of what dask placed on it up front."""
    import uvs.diagrams.sweep as sweep_module

    made = {}
    real_client = sweep_module._client

    def keep_client(workers, scheduler):  # the sweep's own LocalCluster and client, kept to look at
        made["client"], cluster = real_client(workers, scheduler)
        return made["client"], cluster

    monkeypatch.setattr(sweep_module, "_client", keep_client)
    spec = spec_from_mapping(dict(SPEC, methods=["ibuvs", "ibuvs-r"], samples=3))
    seen: list[tuple[str, str, int]] = []

    def on_row(row, done, total):
        if row["status"] != "refused":  # (refused draws are recorded before any client starts)
            tasks = made["client"].run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks))
            seen.append((row["scenario"], row["method"], tasks))

    outcome = run_sweep(spec, tmp_path / "out", workers=2, on_row=on_row)
    assert outcome.interrupted is None and len(seen) >= 4, seen
    # Two runs in flight (the finished one still counted) while the queue lasts, never the
    # queue itself (before: all of them at once).
    n = len(seen)
    assert [tasks for *_, tasks in seen] == [min(2, n - k) for k in range(n)], seen


def test_the_local_workers_run_without_the_statistical_profiler():
    """dask's profiler samples the task's frames from the worker's event loop; a rendering
    Context freed there with a frame it held made VTK warn "Unable to eglMakeCurrent" 279
    times (1 in ~4 demos, traced to the profile callback). The LocalCluster's workers run
    without it."""
    import dask

    from uvs.diagrams.sweep import _client

    client, cluster = _client(1, None)
    try:
        enabled = client.run(lambda: dask.config.get("distributed.worker.profile.enabled"))
        callbacks = client.run(lambda dask_worker: sorted(dask_worker.periodic_callbacks))
    finally:
        client.close()
        cluster.close()
    assert list(enabled.values()) == [False]
    assert [c for c in next(iter(callbacks.values())) if "profile" in c] == []


def test_a_worker_that_dies_loses_only_its_run(cluster, tmp_path):
    """Killed once, the run is retried on a new worker and converges; killed twice,
    it is a failed row 'worker died' and the sweep goes on to the end."""
    spec = spec_from_mapping(dict(SPEC, samples=1))
    from dask.distributed import Client

    def sweep_with_kills(kills: int, out: Path) -> list[dict]:
        result: dict = {}
        thread = threading.Thread(target=lambda: result.update(o=run_sweep(spec, out, scheduler=cluster.address)))
        with Client(cluster.address, timeout="30s") as client:
            thread.start()
            for _ in range(kills):
                deadline = time.monotonic() + 60
                while not any(client.processing().values()):
                    assert time.monotonic() < deadline, "no task started"
                    time.sleep(0.05)
                time.sleep(0.3)  # inside the run
                victim = next(w for w in cluster.workers if w.poll() is None)
                victim.kill()
                victim.wait()
                cluster.start_worker()
                client.wait_for_workers(1, timeout=60)
            thread.join(timeout=180)
        assert not thread.is_alive()
        return result["o"].rows

    rows = sweep_with_kills(1, tmp_path / "once")
    assert [r["status"] for r in rows] == ["converged"]
    rows = sweep_with_kills(2, tmp_path / "twice")
    assert [(r["status"], r["failure"]) for r in rows] == [("failed", WORKER_DIED)]


def test_failures_group_by_cause_and_the_summary_counts_them():
    rows = [
        {"method": "ibuvs", "status": "failed", "failure": "Jacobian singular (condition number 1.18e+05 > 10000)"},
        {"method": "ibuvs", "status": "failed", "failure": "Jacobian singular (condition number 2.5e+04 > 10000)"},
        {"method": "ibuvs", "status": "converged", "ee_path_ratio": 2.0, "ee_rotation_ratio": 1.0,
         "camera_path_ratio": 1.5, "camera_rotation_ratio": 1.0, "final_translation_error_m": 1e-4, "wall_time_s": 1.0},
        {"method": "ibuvs", "status": "refused", "failure": "scenario: features out of view"},
    ]
    rows[0]["max_joint_speed_ratio"], rows[2]["max_joint_speed_ratio"] = 0.97, 0.4
    s = summarize(rows, ["ibuvs"])["ibuvs"]
    assert (s["runs"], s["converged"], s["failed"], s["refused"]) == (4, 1, 2, 1)
    assert s["max_joint_speed_ratio"] == 0.97  # the fastest joint of every run, failed ones included
    assert s["failed_by_reason"] == {"Jacobian singular": 2}
    assert s["convergence_rate"] == pytest.approx(1 / 3)
    assert failure_reason("feature left the image: P3 at t=3.2 s") == "feature left the image: P# at t=# s"


def test_runs_go_to_the_workers_case_by_case_the_longest_preparation_first():
    """On two workers the demo's order (case1: IBUVS 11.6 s simulated, IBUVS-C 13.9,
    IBUVS-R 21.4; case2: 3.8, 17.0, 25.2) in the spec's method order ends after 58.2 s of
    the slower worker; each case's IBUVS-R first, then IBUVS-C, then IBUVS: 46.6 s, the
    best split of the six."""
    a, b = (SweepCase(n, {}, {}) for n in ("case1", "case2"))
    methods = ["ibuvs", "ibuvs-c", "pbvs", "ibuvs-r"]
    order = submission_order([(c, m) for c in (a, b) for m in methods])
    assert [(c.name, m) for c, m in order] == [(c, m) for c in ("case1", "case2")
                                               for m in ("ibuvs-r", "ibuvs-c", "ibuvs", "pbvs")]
    sim_s = {("case1", "ibuvs"): 11.6, ("case1", "ibuvs-c"): 13.85, ("case1", "ibuvs-r"): 21.35,
             ("case2", "ibuvs"): 3.8, ("case2", "ibuvs-c"): 17.0, ("case2", "ibuvs-r"): 25.2}

    def makespan(runs) -> float:  # two workers, each taking the next run when it is free
        free = [0.0, 0.0]
        for case, method in runs:
            free[free.index(min(free))] += sim_s[(case.name, method)]
        return max(free)

    demo = [(c, m) for c in (a, b) for m in ("ibuvs", "ibuvs-c", "ibuvs-r")]
    assert makespan(demo) == pytest.approx(58.15)
    assert makespan(submission_order(demo)) == pytest.approx(46.55)


def test_the_demo_runs_its_tasks_in_parallel_and_saves_each_run(tmp_path):
    """uvs demo through the sweep machinery (fast mode here; scripts/demo renders): every
    run's report and figures in its folder, the comparison table from those reports."""
    from uvs.cli import main

    out = tmp_path / "demo"
    assert main(["demo", "--camera", "ideal", "--scenarios", "case1", "--methods", "ibuvs", "ibuvs-c",
                 "--workers", "2", "--quiet", "--out", str(out)]) == 0
    reports = json.loads((out / "summary.json").read_text())
    assert [(r["scenario"], r["method"], r["converged"]) for r in reports] == [
        ("case1", "ibuvs", True), ("case1", "ibuvs-c", True)]
    for method in ("ibuvs", "ibuvs-c"):
        folder = out / f"case1_{method}"
        assert json.loads((folder / "report.json").read_text())["method"] == method
        assert (folder / "errors.png").stat().st_size > 10_000
    assert reports[1]["camera_path_ratio"] <= 1.02 < reports[0]["camera_path_ratio"]
    assert "| case1 | ur10e.urdf | ibuvs-c | yes |" in (out / "summary.md").read_text()


def test_ctrl_c_keeps_the_finished_rows_and_says_interrupted(cluster, tmp_path):
    spec = spec_from_mapping(dict(SPEC, samples=3))
    out = tmp_path / "out"

    def ctrl_c_after_first(row, done, total):
        raise KeyboardInterrupt

    outcome = run_sweep(spec, out, scheduler=cluster.address, on_row=ctrl_c_after_first)
    assert outcome.interrupted == "interrupted (Ctrl-C)"
    rows = read_results(out / "results.csv")
    assert len(rows) == 1 and rows[0]["status"] in ("converged", "failed", "refused")
    meta = json.loads((out / "summary.json").read_text())["meta"]
    assert meta["interrupted"] == "interrupted (Ctrl-C)" and meta["runs_done"] == 1 and meta["runs_total"] == 3
    assert "INTERRUPTED" in (out / "summary.md").read_text()
    resumed = run_sweep(spec, out, scheduler=cluster.address, resume=True)
    assert resumed.interrupted is None and len(resumed.rows) == 3


def test_resuming_a_folder_with_other_columns_names_them(tmp_path):
    path = tmp_path / "results.csv"
    path.write_text("scenario,method,status,wall_time_s\ns0,ibuvs,converged,1.0\n")
    with pytest.raises(ConfigError, match="this study adds max_joint_speed_ratio.*another version of uvs"):
        ResultsFile(path, ["scenario", "method", "status", "max_joint_speed_ratio", "wall_time_s"], resume=True)
    resumed = ResultsFile(path, ["scenario", "method", "status", "wall_time_s"], resume=True)
    assert list(resumed.done) == [("s0", "ibuvs")]


_RENDERED_SWEEP = """
import sys
from uvs.demo import SaveDemoRun
from uvs.diagrams.sweep import run_sweep
from uvs.diagrams.sweep_spec import spec_from_mapping
out = sys.argv[1]
spec = spec_from_mapping({"name": "t", "methods": ["ibuvs"], "scenarios": ["case2"]})
outcome = run_sweep(spec, __import__("pathlib").Path(out) / "sweep", workers=1, camera="rendered", arm="dynamic",
                    after_run=SaveDemoRun(out, replay=False))
print(outcome.rows[0]["status"], outcome.rows[0]["failure"])
"""


@pytest.mark.slow
def test_a_rendered_run_in_a_worker_is_saved_as_the_demo_saves_it(tmp_path):
    """A rendered run saved in a dask worker (as uvs demo does), in a process of its own:
    the row says how the run ended, the run's files are written, and VTK printed no
    'Unable to eglMakeCurrent' (279-367 lines in about 1 of 4 such runs while the workers'
    profiler could free a renderer in the event-loop thread)."""
    result = subprocess.run([sys.executable, "-c", _RENDERED_SWEEP, str(tmp_path)], capture_output=True, text=True,
                            timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().startswith("failed Jacobian singular")  # classical IBUVS fails Case II, as rendered
    report = json.loads((tmp_path / "case2_ibuvs" / "report.json").read_text())
    assert report["method"] == "ibuvs" and not report["converged"]
    assert (tmp_path / "case2_ibuvs" / "errors.png").stat().st_size > 10_000
    assert result.stderr.count("eglMakeCurrent") == 0, result.stderr[-2000:]
