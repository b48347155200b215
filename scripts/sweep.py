"""``uvs sweep``: a study of many starts x methods on dask.distributed, measured."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from uvs.diagrams.config_io import ConfigError

_DESCRIPTION = """\
Runs a study: every scenario of SPEC with every method, on a dask.distributed
cluster, and writes in --out as runs finish:

  results.csv     one row per (scenario, method): status (converged | failed |
                  refused), failure, the start (rotation angle, translation,
                  focal length, noise), every drawn parameter (vary.*), and the
                  report's metrics (ee_path_ratio, ee_rotation_ratio,
                  camera_path_ratio, camera_rotation_ratio, final errors,
                  sim_time_s, wall_time_s, ...)
  summary.json    per method: runs, converged, failed by reason, median and
  summary.md      95th-percentile path / rotation ratios, median wall time
  domain.png      convergence rate against the start rotation and translation
  path_ratios.png the path-ratio distributions of the converged runs
  sweep.json, cases.json   the study's identity and its drawn scenarios

A crash or Ctrl-C loses nothing finished (rows are written as they come; the
summary says 'interrupted'); --resume skips the runs results.csv holds.

SPEC (YAML), errors name the field:

  name: domain                    # optional, default: the file's stem
  methods: [ibuvs, ibuvs-c, ibuvs-r]   # the servo's methods, and the
                                  # calibrated baselines pbvs and 2.5d (a free
                                  # camera with K and its true pose: PBVS's
                                  # straight line + geodesic, 2.5-D VS with
                                  # t, x, y, theta-u_z), side by side
  base: case1                     # a built-in scenario or file: what is not varied
  samples: 300                    # draws, from ...
  seed: 7                         # ... this seed (same spec, same study)
  admissible_only: true           # redraw a start whose start or taught view
                                  # misses a mark (the redraws are counted);
                                  # false: such starts are 'refused' rows
  vary:
    start_rotation:               # start orientation relative to the taught one
      axis: optical               # optical | tool_z | random | [x, y, z]
      angle_deg: {uniform: [-170, 170]}
      tilt_deg: {uniform: [0, 25]}       # then tilted about a random axis across it
    start_translation:
      length_m: {uniform: [0, 0.3]}
      direction: random           # random | [x, y, z] (taught tool frame)
    camera:
      focal_px: {uniform: [240, 340]}
      aspect: {uniform: [0.97, 1.03]}    # fy / fx
      principal_offset_px: {uniform: [-15, 15]}   # cx and cy, each drawn
    hand_eye:                     # added to the base's mount, per component
      offset_m: {uniform: [-0.03, 0.03]}
      rotation_deg: {uniform: [-10, 10]}
    feature_noise_px: [0.0, 0.5]  # a list is a grid: every draw at each value
    faults:                       # injected into every draw, numbers drawn
      - kind: outlier             # occlude | outlier | freeze_frames | push
        features: {choose: 1, from: [dot_0, dot_1, dot_2, dot_3]}   # or a list
        offset_px: {uniform: [10, 50]}   # its size; the direction is drawn
        phase: track
        after_s: {uniform: [0.5, 3.0]}
        duration_s: 2.0           # omit: to the end
      - kind: push
        joint_offsets_deg: {uniform: [2, 4]}   # its size (norm over the joints), direction drawn
        after_s: 2.0

A value is a number (fixed), a list (grid), {uniform: [lo, hi]},
{normal: [mean, sd]} or {choice: [a, b, ...]}. Instead of base/samples/vary,
'scenarios: [a.yaml, starts/*.yaml]' runs listed files (relative to the SPEC's
folder, globs allowed), e.g. those of random_starts.py.

Modes: --camera ideal (default) is the fast mode: exact projections (plus the
scenario's noise) and a kinematic arm (the integrated command is the joint
state), both labelled stand-ins around the same servo systems; --camera
rendered runs the product (RenderEngineVtk + detector, MultibodyPlant arm).

Cluster: by default a LocalCluster of --workers processes on this machine;
--scheduler tcp://HOST:PORT submits to a cluster you started
('dask scheduler', then 'dask worker tcp://HOST:PORT --nthreads 1' where uvs
is installed). A run that raises is a failed row with its error; a worker that
dies loses only its run (retried once, then 'worker died').

'uvs sweep --plot DIR' redraws the figures and summary from DIR/results.csv.
"""


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "sweep", help="run a study (many starts x methods) on dask.distributed",
        description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("spec", nargs="?", type=Path, help="the study (YAML, see above)")
    parser.add_argument("--out", type=Path, help="folder for the results (required to run)")
    parser.add_argument("--workers", type=int, default=None, help="LocalCluster worker processes (default: the cores)")
    parser.add_argument("--scheduler", help="address of an existing dask scheduler, e.g. tcp://127.0.0.1:8786")
    parser.add_argument("--camera", choices=("ideal", "rendered"), default="ideal",
                        help="ideal: fast mode (ideal camera + kinematic arm, default); rendered: the product")
    parser.add_argument("--arm", choices=("kinematic", "dynamic"), default=None,
                        help="override the arm (default: kinematic with --camera ideal, dynamic when rendered)")
    parser.add_argument("--resume", action="store_true", help="go on with --out's results.csv, skipping finished runs")
    parser.add_argument("--plot", type=Path, metavar="DIR", help="redraw DIR's figures and summary from its results.csv")
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    parser.set_defaults(func=sweep)


class ProgressLine:
    """Runs done / total, converged so far, rate and time left, on one updating line."""

    def __init__(self, stream=sys.stderr, every_s: float = 5.0) -> None:
        self.stream = stream
        self.tty = stream.isatty()
        self.every_s = every_s
        self.t0 = time.perf_counter()
        self.first_done: int | None = None
        self.last = -1e9
        self.counts = {"converged": 0, "failed": 0, "refused": 0}

    def __call__(self, row: dict, done: int, total: int) -> None:
        self.counts[row.get("status", "failed")] = self.counts.get(row.get("status", "failed"), 0) + 1
        now = time.perf_counter()
        if self.first_done is None:  # the rate counts from the first finished run (start-up apart)
            self.first_done, self.t_first = done, now
        ran = done - self.first_done
        elapsed = now - self.t0
        rate = ran / (now - self.t_first) * 60.0 if ran > 0 and now > self.t_first else 0.0
        left = (total - done) / (rate / 60.0) if rate > 0 else float("inf")
        line = (
            f"[{done:>5}/{total}] converged {self.counts['converged']}, failed {self.counts['failed']}, "
            f"refused {self.counts['refused']}  {rate:5.1f} runs/min  elapsed {_hms(elapsed)}  left {_hms(left)}"
        )
        if self.tty:
            self.stream.write("\r" + line + "\033[K")
            if done == total:
                self.stream.write("\n")
            self.stream.flush()
        elif now - self.last >= self.every_s or done == total:
            print(line, file=self.stream, flush=True)
            self.last = now


def _hms(seconds: float) -> str:
    if seconds != seconds or seconds == float("inf"):
        return "--:--"
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


def redraw(folder: Path) -> int:
    """--plot: figures and summary again from results.csv."""
    import json

    from uvs.diagrams.sweep import read_results, summarize, summary_markdown
    from uvs.sweep_plots import write_sweep_figures

    if not folder.is_dir():
        raise FileNotFoundError(f"--plot {folder}: no such folder")
    rows = read_results(folder / "results.csv")
    meta_path = folder / "sweep.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    methods = meta.get("methods") or sorted({str(r["method"]) for r in rows})
    old = folder / "summary.json"
    if old.exists():
        meta = dict(json.loads(old.read_text()).get("meta", {}), **{k: v for k, v in meta.items() if k not in ("runs_done",)})
    meta["runs_done"] = len(rows)
    cases_path = folder / "cases.json"
    if not meta.get("runs_total") and cases_path.exists():
        meta["runs_total"] = len(json.loads(cases_path.read_text())) * len(methods)
    if meta.get("runs_done", 0) < meta.get("runs_total", 0) and not meta.get("interrupted"):
        meta["interrupted"] = "stopped before the end (resume with --resume)"
    summary = summarize(rows, methods)
    (folder / "summary.json").write_text(json.dumps({"meta": meta, "methods": summary}, indent=2))
    (folder / "summary.md").write_text(summary_markdown(summary, meta))
    for path in write_sweep_figures(rows, folder, methods):
        print(f"wrote {path}")
    print(f"wrote {folder / 'summary.md'}")
    return 0


def sweep(args: argparse.Namespace) -> int:
    if args.plot is not None:
        if args.spec is not None or args.out is not None:
            raise ConfigError("--plot DIR redraws an existing sweep: give no SPEC or --out with it")
        return redraw(args.plot)
    if args.spec is None or args.out is None:
        raise ConfigError("give a SPEC and --out DIR (or --plot DIR); see 'uvs sweep --help'")
    if args.scheduler and args.workers:
        raise ConfigError("--workers sizes the LocalCluster; with --scheduler the cluster's workers run the study")
    from uvs.diagrams.sweep import prepare_out, run_sweep
    from uvs.diagrams.sweep_spec import load_spec
    from uvs.sweep_plots import write_sweep_figures

    spec = load_spec(args.spec)
    prepare_out(args.out, args.resume)  # before drawing the study: fail fast
    progress = None if args.quiet else ProgressLine()
    outcome = run_sweep(
        spec, args.out, workers=args.workers, scheduler=args.scheduler, camera=args.camera, arm=args.arm,
        resume=args.resume, on_row=progress,
    )
    if outcome.rows:
        try:
            write_sweep_figures(outcome.rows, args.out, spec.methods)
        except Exception as err:  # noqa: BLE001 - figures must not cost the results
            print(f"uvs sweep: figures not drawn: {type(err).__name__}: {err}", file=sys.stderr)
    print((args.out / "summary.md").read_text())
    if outcome.interrupted:
        print(f"uvs sweep: {outcome.interrupted}; {len(outcome.rows)} runs kept in {args.out} "
              "(go on with --resume)", file=sys.stderr)
        return 130
    return 0
