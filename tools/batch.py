"""``fieldroll batch``: replay and evaluate a season of field logs, one task per log, in-process or on Dask.

Inputs are files or folders (searched recursively for ``*.mcap``; our own outputs are skipped: anything inside
the output folder, ``*replayed.mcap`` and ``*.tmp-*``). Every log becomes ONE independent task (replay, then
evaluate) that runs

* in-process, serially, without importing Dask (no ``--scheduler``);
* on a ``distributed.LocalCluster(n_workers=N, threads_per_worker=1, processes=True)`` (``--scheduler local``);
* on an existing Dask cluster (``--scheduler tcp://host:8786``); inputs and ``DIR`` must then be on storage
  that every worker sees under the same paths, and fieldroll must be installed on the workers.

Output folder::

    DIR/logs/<stem>-<hash8>/replayed.mcap   ``fieldroll replay`` output        (hash8: of the input's absolute path)
    DIR/logs/<stem>-<hash8>/evaluate.json   exactly ``fieldroll evaluate --json`` of replayed.mcap
    DIR/logs/<stem>-<hash8>/report/         per-log HTML page (``--pages``; ``tools.report.write_report``)
    DIR/logs/<stem>-<hash8>/result.json     manifest, written LAST: content key, numbers, |error| per truth point
    DIR/batch.json                          aggregated numbers: ``results`` (identical however it ran) + ``run``
    DIR/batch.html, DIR/batch_errors.png    the aggregated report and the pooled error histograms

Every file is written to a temporary name and renamed. A log is "complete and up to date" when its manifest
exists, its content key equals sha256(input bytes, resolved configuration, ``--remap`` items, fieldroll version)
and the files it lists are present with the recorded sizes; such logs are skipped on a rerun (``--force`` redoes
them). A log that fails is reported with a one-line reason and is retried on the next run; the batch always
completes. A log that replays but has no truth messages is "replayed, no truth": not a failure, not evaluated
(no ``evaluate.json``, no page), out of the pooled statistics, and up to date on a rerun as an evaluated log.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import hashlib
import html
import io
import json
import math
import os
import time
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from logs.contract import TOPIC_TRUTH
from logs.errors import LogFormatError

HELP = "replay and evaluate many logs (files or folders) in-process or on a Dask cluster, with one report"
EXAMPLE = "fieldroll batch season/ -o batch_out --scheduler local --workers 2"

ESTIMATORS = ("vision", "imu", "fused", "smoothed")
PERCENTILES = (50, 68, 90, 95, 99)
HIST_BIN_DEG = 0.05  # width of the pooled-error histogram bins (deg)
N_WORST_LOGS = 10
N_WORST_MOMENTS = 20
MAX_WARNINGS_PER_LOG = 10
MANIFEST = "result.json"
REPLAYED = "replayed.mcap"
EVALUATE = "evaluate.json"
REPORT_DIR = "report"
# evaluate_log keys copied into the compared part of batch.json (never its "log" path, never timings)
EVALUATE_KEYS = ("truth_topic", "n_truth", "estimators", "floor")
STATUS_DONE, STATUS_SKIPPED, STATUS_FAILED = "done", "skipped", "failed"
# what became of a log (``status`` of its entry in batch.json's results): the same however often it ran
LOG_EVALUATED, LOG_NO_TRUTH, LOG_FAILED = "evaluated", "replayed, no truth", "failed"


# -- value types -------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class LogJob:
    """Everything one task needs (picklable; no open files, no clients).

    input_path : absolute path of the input ``.mcap``.
    name : ``<stem>-<hash8>``, the log's folder name under ``DIR/logs``.
    out_dir : absolute ``DIR/logs/<name>``.
    config_toml : text of the ``--config`` file ('' = the defaults); shipped to the worker (no shared file needed).
    config_path : where that text came from (for error messages only).
    config_digest : sha256 of the resolved configuration (part of the content key).
    remap : the ``--remap OLD:=NEW`` items passed to the replay (part of the content key).
    version : fieldroll version (part of the content key).
    force : redo the log even when its outputs are complete and up to date.
    pages : also write the per-log HTML page (``tools.report.write_report``).
    cv_threads : OpenCV threads in the task (0 = OpenCV's default, all cores). Dask runs use 1: the cluster already
        runs one single-threaded worker process per core, more threads would only oversubscribe the cores.
    """

    input_path: str
    name: str
    out_dir: str
    config_toml: str = ""
    config_path: str = ""
    config_digest: str = ""
    remap: tuple[str, ...] = ()
    version: str = ""
    force: bool = False
    pages: bool = False
    cv_threads: int = 0


@dataclass(frozen=True, slots=True)
class LogResult:
    """What one task returns (and what the manifest stores).

    status : ``done`` (replayed now), ``skipped`` (outputs up to date) or ``failed`` (``reason`` says why).
    no_truth : replayed, but the log has no truth messages: not evaluated (``evaluate`` None, no errors), not a
        failure; ``reason`` says so.
    key : content key (sha256 hex of input bytes + resolved configuration + remaps + version); '' if not
        computed.
    evaluate : the ``evaluate_log`` dict of the replayed log (``None`` when failed or without truth).
    abs_errors_deg : per estimator, |roll error| at each truth point where it has an estimate (truth order), deg.
    worst_moments : per estimator, this log's ``N_WORST_MOMENTS`` largest errors, largest first: ``t_ns`` (stamp),
        ``t_s`` (since the first truth reading), ``actual_deg``, ``measured_deg``, ``abs_error_deg``.
    warnings : reader/replay warnings (first ``MAX_WARNINGS_PER_LOG``), e.g. recovered corrupt chunks.
    files : output file name -> size in bytes (relative to the log folder).
    timing_s : wall time of this task's steps (``work``, ``hash``, ``replay``, ``evaluate``), s; ``start_unix`` and
        ``end_unix``, the task's wall-clock start and end (UNIX s), to see where a cluster's time went.
    input_bytes : size of the input log, bytes.
    worker : ``host:pid`` of the process that ran the task.
    """

    input_path: str
    name: str
    status: str
    reason: str = ""
    no_truth: bool = False
    key: str = ""
    evaluate: dict[str, Any] | None = None
    abs_errors_deg: dict[str, list[float]] = field(default_factory=dict)
    worst_moments: dict[str, list[dict[str, float]]] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    files: dict[str, int] = field(default_factory=dict)
    timing_s: dict[str, float] = field(default_factory=dict)
    input_bytes: int = 0
    worker: str = ""

    def to_json(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__slots__}  # type: ignore[attr-defined]

    @staticmethod
    def from_json(d: dict[str, Any]) -> LogResult:
        return LogResult(**{k: d[k] for k in LogResult.__slots__ if k in d})  # type: ignore[attr-defined]


# -- small helpers -----------------------------------------------------------------------------------------
def _sha256_file(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def content_key(file_sha256: str, config_digest: str, version: str, remap: Iterable[str] = ()) -> str:
    """The key that decides "up to date": sha256 over the input's sha256, the resolved configuration, the version
    and the ``--remap`` items (in any order: remaps do not chain; none gives the key of a batch without them)."""
    remaps = "".join(f"remap {item}\n" for item in sorted(remap))
    return hashlib.sha256(f"fieldroll-batch\n{file_sha256}\n{config_digest}\n{version}\n{remaps}".encode()).hexdigest()


def log_name(input_path: str) -> str:
    """``<stem>-<hash8>``: the stem for people, 8 hex digits of the absolute path so equal stems never collide."""
    p = os.path.abspath(input_path)
    return f"{Path(p).stem}-{hashlib.sha256(p.encode()).hexdigest()[:8]}"


def _one_line(e: BaseException) -> str:
    """The first line of ``e``'s message; fieldroll's own errors (which name the file, topic or field) as they are,
    any other exception after its class name (a KeyError's message alone would be a bare key)."""
    from logs.errors import LogError
    from vision.errors import VisionError

    text = str(e).strip().splitlines()
    first = text[0] if text else ""
    if isinstance(e, (LogError, VisionError)) and first:
        return first
    return f"{type(e).__name__}: {first}".rstrip(": ")


def _atomic_write(path: str, data: str | bytes) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(data.encode("utf-8") if isinstance(data, str) else data)
    os.replace(tmp, path)


def _remove(path: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.remove(path)


def resolve_config(config_path: str | None) -> tuple[str, str]:
    """``(toml_text, digest)`` of ``--config``: the text is validated (unknown keys are errors) and the digest is
    sha256 of the RESOLVED replay configuration (every default filled in), so formatting never matters."""
    from tools.config_io import loads_config, to_toml
    from tools.replay import ReplayConfig

    if not config_path:
        return "", hashlib.sha256(to_toml(ReplayConfig()).encode()).hexdigest()
    try:
        text = Path(config_path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"{config_path}: no such configuration file") from None
    cfg = loads_config(text, ReplayConfig, src=config_path)
    return text, hashlib.sha256(to_toml(cfg).encode()).hexdigest()


# -- discovery ---------------------------------------------------------------------------------------------
def _is_our_output(p: Path) -> bool:
    return ".tmp-" in p.name or p.name == REPLAYED or p.name.endswith("_" + REPLAYED)


def discover(inputs: Sequence[str], out_dir: str) -> list[str]:
    """Absolute paths of the logs to process, sorted: files as given, folders searched for ``*.mcap``.

    Skipped in folders: files inside ``out_dir`` and our own outputs (``*replayed.mcap``, ``*.tmp-*``). A file
    named explicitly is always taken (unless it lies inside ``out_dir``). A missing input raises ``ValueError``.
    """
    out = Path(out_dir).resolve()
    found: set[str] = set()
    for item in inputs:
        p = Path(item).resolve()
        if p.is_dir():
            for f in p.rglob("*.mcap"):
                if f.is_file() and not f.is_relative_to(out) and not _is_our_output(f):
                    found.add(str(f))
        elif p.is_file():
            if not p.is_relative_to(out):
                found.add(str(p))
        else:
            raise ValueError(f"{item}: no such file or folder")
    return sorted(found)


# -- the per-log task --------------------------------------------------------------------------------------
def _load_complete(job: LogJob, key: str) -> LogResult | None:
    """The stored result if the log folder is complete for ``key``; otherwise ``None``."""
    try:
        with open(os.path.join(job.out_dir, MANIFEST), encoding="utf-8") as f:
            stored = LogResult.from_json(json.load(f))
    except (OSError, ValueError, TypeError):
        return None
    if stored.key != key or stored.status != STATUS_DONE:
        return None
    if job.pages and not stored.no_truth and not any(n.startswith(REPORT_DIR + "/") for n in stored.files):
        return None
    for rel, size in stored.files.items():
        p = os.path.join(job.out_dir, rel)
        if not os.path.isfile(p) or os.path.getsize(p) != size:
            return None
    return stored


def _replay(job: LogJob, out_path: str) -> list[str]:
    """``tools.replay.replay`` of the job's input with its configuration; returns replay's warnings."""
    from logs.reader import parse_remap
    from tools.config_io import loads_config
    from tools.replay import ReplayConfig, replay

    cfg = ReplayConfig()
    if job.config_toml:
        cfg = loads_config(job.config_toml, ReplayConfig, src=job.config_path or "<config>")
    summary = replay(job.input_path, out_path, cfg, remap=parse_remap(job.remap), force=True, show_progress=False)
    return [str(w) for w in summary.get("warnings", [])]


def _evaluate(replayed: str) -> tuple[dict[str, Any], dict[str, list[float]], dict[str, list[dict[str, float]]]]:
    """``evaluate_log`` of the replayed log (exactly ``fieldroll evaluate --json``), the |error| per truth point per
    estimator (computed as ``evaluate`` does, so pooled extremes equal its numbers) and the worst moments."""
    import numpy as np

    from tools.evaluate import evaluate_log

    ev = evaluate_log(replayed, points=True)
    pts = ev.pop("points")
    t_ns = np.asarray(pts["t_ns"], dtype=np.int64)
    truth = np.asarray(pts["truth_roll_rad"], dtype=float)
    abs_errors: dict[str, list[float]] = {}
    worst: dict[str, list[dict[str, float]]] = {}
    for e in ev["estimators"]:
        est = np.asarray(pts[f"{e}_roll_rad"], dtype=float)
        abs_deg = np.degrees(np.abs(est - truth))
        ok = np.flatnonzero(np.isfinite(abs_deg))
        abs_errors[e] = [float(v) for v in abs_deg[ok]]
        top = sorted(ok.tolist(), key=lambda i: (-abs_deg[i], int(t_ns[i])))[:N_WORST_MOMENTS]
        worst[e] = [{"t_ns": int(t_ns[i]), "t_s": float((t_ns[i] - t_ns[0]) / 1e9),
                     "actual_deg": float(np.degrees(truth[i])), "measured_deg": float(np.degrees(est[i])),
                     "abs_error_deg": float(abs_deg[i])} for i in top]
    return ev, abs_errors, worst


def process_log(job: LogJob) -> LogResult:
    """Replay and evaluate one log into ``job.out_dir`` (or reuse it when up to date). Never raises for a bad log:
    any failure becomes a ``failed`` result with a one-line reason."""
    t0 = time.perf_counter()
    timing: dict[str, float] = {"start_unix": time.time()}
    size = 0
    key = ""
    caught: list[warnings.WarningMessage] = []
    try:
        if job.cv_threads > 0:
            import cv2

            cv2.setNumThreads(job.cv_threads)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            size = os.path.getsize(job.input_path)
            key = content_key(_sha256_file(job.input_path), job.config_digest, job.version, job.remap)
            timing["hash"] = time.perf_counter() - t0
            if not job.force:
                stored = _load_complete(job, key)
                if stored is not None:
                    _finish(timing, t0)
                    return replace(stored, status=STATUS_SKIPPED, timing_s=timing, input_bytes=size,
                                   worker=_worker_id())
            os.makedirs(job.out_dir, exist_ok=True)
            _remove(os.path.join(job.out_dir, MANIFEST))  # the folder is incomplete from here until the end
            replayed = os.path.join(job.out_dir, REPLAYED)
            t1 = time.perf_counter()
            replay_warnings = _replay(job, replayed)
            t2 = time.perf_counter()
            timing["replay"] = t2 - t1
            try:
                ev, abs_errors, worst = _evaluate(replayed)
            except LogFormatError as e:
                if not _has_no_truth(e, replayed):
                    raise
                ev, abs_errors, worst = None, {}, {}
            from tools.common import dumps_json

            if ev is not None:
                _atomic_write(os.path.join(job.out_dir, EVALUATE), dumps_json(ev) + "\n")
            if job.pages and ev is not None:
                from tools.report import write_report

                write_report([replayed], os.path.join(job.out_dir, REPORT_DIR), str(ev["truth_topic"]), force=True)
            timing["evaluate"] = time.perf_counter() - t2
        files = {}
        for root, _dirs, names in os.walk(job.out_dir):
            for n in names:
                rel = os.path.relpath(os.path.join(root, n), job.out_dir).replace(os.sep, "/")
                if rel != MANIFEST and ".tmp-" not in rel:
                    files[rel] = os.path.getsize(os.path.join(root, n))
        _finish(timing, t0)
        no_truth = f"topic {TOPIC_TRUTH}: no truth messages; replayed, not evaluated" if ev is None else ""
        result = LogResult(job.input_path, job.name, STATUS_DONE, reason=no_truth, no_truth=bool(no_truth),
                           key=key, evaluate=_json_safe(ev),
                           abs_errors_deg=abs_errors, worst_moments=_json_safe(worst),
                           files=dict(sorted(files.items())), timing_s=timing,
                           input_bytes=size, worker=_worker_id(),
                           warnings=(replay_warnings + _warning_lines(caught))[:MAX_WARNINGS_PER_LOG])
        from tools.common import dumps_json

        _atomic_write(os.path.join(job.out_dir, MANIFEST), dumps_json(result.to_json()) + "\n")
        return result
    except Exception as e:  # a bad log is a result with a reason; the batch goes on
        with contextlib.suppress(OSError):
            os.rmdir(job.out_dir)  # only if empty: leave nothing behind for a log that never got going
        _finish(timing, t0)
        return LogResult(job.input_path, job.name, STATUS_FAILED, reason=_one_line(e), key=key,
                         warnings=_warning_lines(caught), timing_s=timing, input_bytes=size, worker=_worker_id())


def _has_no_truth(e: LogFormatError, replayed: str) -> bool:
    """Whether ``evaluate``'s error is only that the log has no messages on the truth topic (a log that was never
    measured against the level ruler), not a bad truth topic (messages of another type, none finite)."""
    from logs.reader import topic_summary

    return e.topic == TOPIC_TRUTH and topic_summary(replayed).get(TOPIC_TRUTH, ("", 0))[1] == 0


def _finish(timing: dict[str, float], t0: float) -> None:
    timing["work"] = time.perf_counter() - t0
    timing["end_unix"] = time.time()


def _worker_id() -> str:
    import socket

    return f"{socket.gethostname()}:{os.getpid()}"


def _warning_lines(caught: Iterable[warnings.WarningMessage]) -> list[str]:
    return [str(w.message).splitlines()[0] for w in caught][:MAX_WARNINGS_PER_LOG]


def _json_safe(obj: Any) -> Any:
    """The object as it will read back from JSON (so a fresh result and a stored one compare equal)."""
    from tools.common import dumps_json

    return json.loads(dumps_json(obj))


# -- aggregation (pure) ------------------------------------------------------------------------------------
def pooled_stats(errors_deg: Sequence[float]) -> dict[str, Any]:
    """The paper's statistics (mean/max/min |error|) plus RMSE, percentiles and a fixed-bin histogram, deg."""
    import numpy as np

    a = np.asarray(errors_deg, dtype=float)
    if a.size == 0:
        return {"n": 0}
    n_bins = max(1, math.ceil(float(a.max()) / HIST_BIN_DEG + 1e-9))
    counts, _ = np.histogram(a, bins=n_bins, range=(0.0, n_bins * HIST_BIN_DEG))
    return {
        "n": int(a.size), "mean_abs_deg": float(a.mean()), "max_abs_deg": float(a.max()),
        "min_abs_deg": float(a.min()), "rmse_deg": float(np.sqrt(np.mean(a * a))),
        "percentiles_deg": {f"p{p}": float(np.percentile(a, p)) for p in PERCENTILES},
        "histogram": {"bin_deg": HIST_BIN_DEG, "counts": [int(c) for c in counts]},
    }


def aggregate(results: Sequence[LogResult]) -> dict[str, Any]:
    """The compared part of ``batch.json``: depends only on the results, never on timing or order of completion."""
    rs = sorted(results, key=lambda r: r.input_path)
    ok = [r for r in rs if r.status != STATUS_FAILED and not r.no_truth]  # evaluated: pooled
    no_truth = [r for r in rs if r.status != STATUS_FAILED and r.no_truth]
    logs = []
    for r in rs:
        status = LOG_FAILED if r.status == STATUS_FAILED else LOG_NO_TRUTH if r.no_truth else LOG_EVALUATED
        entry: dict[str, Any] = {"input": r.input_path, "name": r.name, "ok": r.status != STATUS_FAILED,
                                 "status": status, "reason": r.reason, "warnings": list(r.warnings)}
        if r.evaluate is not None:
            entry.update({k: r.evaluate[k] for k in EVALUATE_KEYS if k in r.evaluate})
        logs.append(entry)
    estimators = [e for e in ESTIMATORS if any(r.abs_errors_deg.get(e) for r in ok)]
    estimators += sorted({e for r in ok for e, v in r.abs_errors_deg.items() if v} - set(estimators))
    pooled, worst_logs, worst_moments = {}, {}, {}
    for e in estimators:
        pooled_err: list[float] = []
        moments: list[dict[str, Any]] = []
        per_log: list[dict[str, Any]] = []
        for r in ok:
            errs = r.abs_errors_deg.get(e) or []
            if not errs:
                continue
            pooled_err += errs
            st = ((r.evaluate or {}).get("estimators") or {}).get(e) or {}  # the log's own evaluate numbers
            per_log.append({"input": r.input_path, "name": r.name, "n": len(errs),
                            "mean_abs_deg": st.get("mean_abs_deg", sum(errs) / len(errs)),
                            "max_abs_deg": st.get("max_abs_deg", max(errs))})
            moments += [{"input": r.input_path, "name": r.name, **m} for m in r.worst_moments.get(e, [])]
        st = pooled_stats(pooled_err)
        st["n_logs"] = len(per_log)
        st["mean_of_log_means_deg"] = sum(p["mean_abs_deg"] for p in per_log) / len(per_log)
        pooled[e] = st
        per_log.sort(key=lambda p: (-p["mean_abs_deg"], p["input"]))
        worst_logs[e] = per_log[:N_WORST_LOGS]
        moments.sort(key=lambda m: (-m["abs_error_deg"], m["input"], m["t_s"]))
        worst_moments[e] = moments[:N_WORST_MOMENTS]
    return {
        "n_logs": len(rs), "n_ok": len(ok), "n_no_truth": len(no_truth), "n_failed": len(rs) - len(ok) - len(no_truth),
        "estimators": pooled, "worst_logs": worst_logs, "worst_moments": worst_moments,
        "failures": [{"input": r.input_path, "name": r.name, "reason": r.reason} for r in rs
                     if r.status == STATUS_FAILED],
        "no_truth": [{"input": r.input_path, "name": r.name, "reason": r.reason} for r in no_truth],
        "logs": logs,
    }


# -- running the tasks -------------------------------------------------------------------------------------
def _run_in_process(jobs: Sequence[LogJob], show_progress: bool) -> list[LogResult]:
    from tools.common import progress

    return [process_log(j) for j in progress(jobs, total=len(jobs), desc="batch", unit="log", enabled=show_progress)]


def _warm_worker() -> bool:
    """Import the replay stack once per worker process (counted as start-up, not as the first task's work)."""
    import tools.evaluate  # noqa: F401
    import tools.replay  # noqa: F401
    import tools.report  # noqa: F401

    return True


def _run_dask(jobs: Sequence[LogJob], client: Any, show_progress: bool) -> list[LogResult]:
    from distributed import as_completed

    from tools.common import progress

    # biggest logs first (longest-processing-time-first keeps the tail short); results are sorted later anyway
    sizes = {j.name: _size_or_zero(j.input_path) for j in jobs}
    futures = {client.submit(process_log, j, pure=False, priority=sizes[j.name]): j for j in jobs}
    results = []
    for fut in progress(as_completed(futures), total=len(futures), desc="batch", unit="log", enabled=show_progress):
        job = futures[fut]
        try:
            results.append(fut.result())
        except Exception as e:  # the worker died or the task was lost: still a result with a reason
            results.append(LogResult(job.input_path, job.name, STATUS_FAILED, reason=f"task lost: {_one_line(e)}"))
        fut.release()
    return results


def _size_or_zero(path: str) -> int:
    try:
        return os.path.getsize(path)
    except OSError:
        return 0


@contextlib.contextmanager
def dask_client(scheduler: str, workers: int | None) -> Any:
    """A connected ``distributed.Client``: ``local`` starts a LocalCluster of ``workers`` single-threaded processes."""
    try:
        import logging

        from distributed import Client, LocalCluster
    except ImportError as e:
        raise ValueError("--scheduler needs Dask: pip install 'fieldroll[batch]' (dask, distributed)") from e
    if scheduler == "local":
        n = workers or os.cpu_count() or 1
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                               host="127.0.0.1", silence_logs=logging.ERROR)
        try:
            with Client(cluster) as client:
                yield client
        finally:
            cluster.close()
    else:
        with Client(scheduler, timeout="30s") as client:
            if workers:
                client.wait_for_workers(workers, timeout=120)
            yield client


def make_jobs(paths: Sequence[str], out_dir: str, *, config_path: str | None = None, force: bool = False,
              pages: bool = False, cv_threads: int = 0, remap: Sequence[str] = ()) -> list[LogJob]:
    from tools import build_id

    text, digest = resolve_config(config_path)
    logs_dir = os.path.join(os.path.abspath(out_dir), "logs")
    return [LogJob(p, log_name(p), os.path.join(logs_dir, log_name(p)), config_toml=text,
                   config_path=config_path or "", config_digest=digest, remap=tuple(remap), version=build_id(),
                   force=force, pages=pages, cv_threads=cv_threads)
            for p in paths]


def run_batch(inputs: Sequence[str], out_dir: str, *, scheduler: str | None = None, workers: int | None = None,
              config_path: str | None = None, force: bool = False, pages: bool = False,
              show_progress: bool = True, write_outputs: bool = True, remap: Sequence[str] = ()) -> dict[str, Any]:
    """Run the whole batch and write ``batch.json``/``batch.html``; return the ``batch.json`` content.

    ``scheduler``: ``None`` in-process (Dask not imported), ``"local"`` a LocalCluster of ``workers`` processes,
    otherwise the address of a running Dask scheduler (``workers``: wait for that many). ``remap``: ``--remap
    OLD:=NEW`` items, passed to every replay (validated as ``fieldroll replay`` does).
    """
    from logs.reader import parse_remap
    from tools import build_id

    t_start = time.perf_counter()
    if os.path.lexists(out_dir) and not os.path.isdir(out_dir):
        from logs.errors import LogWriteError

        raise LogWriteError("exists and is not a folder (the batch output is a folder)", path=out_dir)
    parse_remap(remap)  # a malformed item is an error before anything is written
    os.makedirs(out_dir, exist_ok=True)
    paths = discover(inputs, out_dir)
    if not paths:
        raise ValueError(f"no .mcap logs found in {', '.join(inputs)}")
    jobs = make_jobs(paths, out_dir, config_path=config_path, force=force, pages=pages,
                     cv_threads=0 if scheduler is None else 1, remap=remap)
    t_prepared = time.perf_counter()
    startup_s = 0.0
    if scheduler is None:
        t_run, t_run_unix = time.perf_counter(), time.time()
        results = _run_in_process(jobs, show_progress)
        n_workers = 1
    else:
        with dask_client(scheduler, workers) as client:
            try:
                client.run(_warm_worker)
            except ImportError as e:
                raise ValueError(f"a Dask worker cannot import fieldroll ({_one_line(e)}); install it on every "
                                 "worker") from e
            n_workers = len(client.scheduler_info()["workers"])
            t_run, t_run_unix = time.perf_counter(), time.time()
            startup_s = t_run - t_prepared
            results = _run_dask(jobs, client, show_progress)
    run_s = time.perf_counter() - t_run
    t_end_unix = time.time()
    results.sort(key=lambda r: r.input_path)
    work = [r.timing_s.get("work", 0.0) for r in results]
    doc: dict[str, Any] = {
        "version": build_id(),
        "config_digest": jobs[0].config_digest,
        "remap": list(jobs[0].remap),
        "results": aggregate(results),
        "run": {
            "scheduler": scheduler or "in-process", "workers": n_workers, "pages": pages,
            "n_done": sum(r.status == STATUS_DONE for r in results),
            "n_skipped": sum(r.status == STATUS_SKIPPED for r in results),
            "n_failed": sum(r.status == STATUS_FAILED for r in results),
            # prepare: discovery + configuration; startup: cluster + worker imports; run: the tasks; work: their sum
            "prepare_s": t_prepared - t_start, "startup_s": startup_s, "run_s": run_s, "work_s_sum": sum(work),
            "run_start_unix": t_run_unix, "run_end_unix": t_end_unix,
            "per_log": [{"name": r.name, "status": r.status, "input_bytes": r.input_bytes,
                         "output_bytes": sum(r.files.values()) if r.status == STATUS_DONE else 0,
                         "timing_s": r.timing_s, "worker": r.worker} for r in results],
        },
    }
    if write_outputs:
        write_outputs_files(doc, out_dir)
    doc["run"]["total_s"] = time.perf_counter() - t_start
    return doc


# -- report files ------------------------------------------------------------------------------------------
def histogram_png(results: dict[str, Any]) -> bytes | None:
    """Pooled |error| histograms per estimator (one panel), PNG bytes; ``None`` without data."""
    est = {e: s for e, s in results["estimators"].items() if s.get("n")}
    if not est:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tools.report import COLORS

    fig, ax = plt.subplots(figsize=(7, 3.6))
    for e, s in est.items():
        counts = s["histogram"]["counts"]
        edges = [i * s["histogram"]["bin_deg"] for i in range(len(counts) + 1)]
        frac = [c / s["n"] for c in counts]
        ax.stairs(frac, edges, label=f"{e} (n={s['n']}, mean {s['mean_abs_deg']:.2f})", color=COLORS.get(e))
    ax.set_xlabel("|roll error| at truth points (deg)")
    ax.set_ylabel("fraction per bin")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def _f(x: Any, nd: int = 2) -> str:
    return f"{x:.{nd}f}" if isinstance(x, (int, float)) and math.isfinite(x) else "-"


def render_html(doc: dict[str, Any], png: bytes | None) -> str:
    res, run = doc["results"], doc["run"]
    pages = bool(run.get("pages"))
    esc = html.escape
    rows = "".join(
        f"<tr><td>{esc(e)}</td><td>{s['n_logs']}</td><td>{s['n']}</td><td>{_f(s['mean_abs_deg'])}</td>"
        f"<td>{_f(s['max_abs_deg'])}</td><td>{_f(s['min_abs_deg'])}</td><td>{_f(s['rmse_deg'])}</td>"
        + "".join(f"<td>{_f(v)}</td>" for v in s["percentiles_deg"].values()) + "</tr>"
        for e, s in res["estimators"].items() if s.get("n"))
    pct_head = "".join(f"<th>p{p}</th>" for p in PERCENTILES)
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>fieldroll batch</title><style>{_CSS}</style>"
        f"</head><body><h1>fieldroll batch report</h1><p>fieldroll {esc(doc['version'])}: {res['n_logs']} logs, "
        f"{res['n_ok']} evaluated, {res['n_no_truth']} replayed without truth, {res['n_failed']} failed "
        f"({run['n_done']} replayed now, {run['n_skipped']} "
        f"up to date; {esc(run['scheduler'])}, {run['workers']} worker(s)). Errors are absolute roll errors against "
        "the level-ruler truth at its stamps, in degrees; the paper's field test: mean 0.61, max 0.97 "
        "(vision only).</p>",
        f"<h2>All logs, per estimator (all truth points pooled)</h2><table><tr><th>estimator</th><th>logs</th>"
        f"<th>points</th><th>mean</th><th>max</th><th>min</th><th>rmse</th>{pct_head}</tr>{rows}</table>",
    ]
    if png:
        b64 = base64.b64encode(png).decode()
        parts.append(f"<img alt='pooled error histograms' src='data:image/png;base64,{b64}'>")
    if res["failures"]:
        parts.append("<h2>Failures</h2><table><tr><th>log</th><th>reason</th></tr>" + "".join(
            f"<tr><td>{esc(f['input'])}</td><td>{esc(f['reason'])}</td></tr>" for f in res["failures"]) + "</table>")
    if res["no_truth"]:
        parts.append("<h2>Replayed, no truth</h2><p>Replayed (estimates in the log's <code>replayed.mcap</code>), "
                     "but without truth messages to evaluate against: not failures, not in the statistics.</p>"
                     "<table><tr><th>log</th><th>reason</th></tr>" + "".join(
                         f"<tr><td>{_link(n['name'], n['input'], False)}</td><td>{esc(n['reason'])}</td></tr>"
                         for n in res["no_truth"]) + "</table>")
    for e, worst in res["worst_logs"].items():
        parts.append(f"<h2>Worst logs: {esc(e)}</h2><table><tr><th>log</th><th>points</th><th>mean</th><th>max</th>"
                     "</tr>" + "".join(
                         f"<tr><td>{_link(w['name'], w['input'], pages)}</td><td>{w['n']}</td>"
                         f"<td>{_f(w['mean_abs_deg'])}</td><td>{_f(w['max_abs_deg'])}</td></tr>" for w in worst)
                     + "</table>")
        moments = res["worst_moments"].get(e, [])
        parts.append(f"<h3>Worst moments: {esc(e)}</h3><table><tr><th>log</th><th>t (s)</th><th>actual</th>"
                     "<th>measured</th><th>|error|</th></tr>" + "".join(
                         f"<tr><td>{_link(m['name'], m['input'], pages)}</td><td>{_f(m['t_s'], 1)}</td>"
                         f"<td>{_f(m['actual_deg'])}</td><td>{_f(m['measured_deg'])}</td>"
                         f"<td>{_f(m['abs_error_deg'])}</td></tr>" for m in moments) + "</table>")
    parts.append("<h2>Every log</h2><table><tr><th>log</th><th>truth points</th>" + "".join(
        f"<th>{e} mean</th><th>{e} max</th>" for e in res["estimators"]) + "<th>status</th></tr>")
    for lg in res["logs"]:
        est = lg.get("estimators") or {}
        cells = "".join(f"<td>{_f((est.get(e) or {}).get('mean_abs_deg'))}</td>"
                        f"<td>{_f((est.get(e) or {}).get('max_abs_deg'))}</td>" for e in res["estimators"])
        no_truth = lg.get("status") == LOG_NO_TRUTH
        status = LOG_NO_TRUTH if no_truth else "ok" if lg["ok"] else esc(lg["reason"])
        if lg["warnings"]:
            status += "<br><small>" + esc("; ".join(lg["warnings"])) + "</small>"
        parts.append(f"<tr><td>{_link(lg['name'], lg['input'], pages and not no_truth)}</td>"
                     f"<td>{lg.get('n_truth', '-')}</td>{cells}<td>{status}</td></tr>")
    parts.append("</table></body></html>")
    return "".join(parts)


def _link(name: str, input_path: str, pages: bool) -> str:
    target = f"logs/{name}/{REPORT_DIR}/index.html" if pages else f"logs/{name}/"
    return (f"<a href='{html.escape(target)}'>{html.escape(name)}</a>"
            f"<br><small>{html.escape(input_path)}</small>")


_CSS = """body{font-family:sans-serif;margin:24px;max-width:1200px}table{border-collapse:collapse;margin:8px 0 16px}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:right;font-size:13px}td:first-child{text-align:left}
img{max-width:100%}small{color:#666}"""


def write_outputs_files(doc: dict[str, Any], out_dir: str) -> dict[str, str]:
    from tools.common import dumps_json

    files = {"json": os.path.join(out_dir, "batch.json"), "html": os.path.join(out_dir, "batch.html")}
    png = histogram_png(doc["results"])
    if png:
        files["png"] = os.path.join(out_dir, "batch_errors.png")
        _atomic_write(files["png"], png)
    _atomic_write(files["json"], dumps_json(doc) + "\n")
    _atomic_write(files["html"], render_html(doc, png))
    doc["files"] = files
    return files


# -- CLI ---------------------------------------------------------------------------------------------------
def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="field logs (.mcap) or folders (searched recursively)")
    p.add_argument("-o", "--out", "--output", required=True, metavar="DIR",
                   help="output folder (created; reused by reruns)")
    p.add_argument("--scheduler", metavar="ADDRESS|local", default=None,
                   help="run on Dask: 'local' starts a LocalCluster, an address (tcp://host:8786) connects to one; "
                        "default: in-process, no Dask")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="LocalCluster worker processes (default: CPU count); with an address, wait for N workers")
    p.add_argument("--config", metavar="FILE.toml", default=None, help="configuration passed to every replay")
    from tools.common import add_remap_option

    add_remap_option(p)  # as fieldroll replay's (same syntax and checks); passed to every replay
    p.add_argument("--pages", action="store_true", help="also write a per-log HTML page (fieldroll report)")
    p.add_argument("--force", action="store_true", help="redo every log even when its outputs are up to date")
    p.add_argument("--json", action="store_true", help="print a JSON summary of the batch")


def run(args: argparse.Namespace) -> int:
    from tools.cli import CliError, UsageError
    from tools.common import print_json

    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers {args.workers}: must be >= 1")
    if args.workers is not None and args.scheduler is None:
        raise UsageError("--workers needs --scheduler local or an address")
    doc = run_batch(args.inputs, args.out, scheduler=args.scheduler, workers=args.workers, config_path=args.config,
                    force=args.force, pages=args.pages, show_progress=not args.json, remap=args.remap)
    res, rn = doc["results"], doc["run"]
    if args.json:
        print_json({"out": args.out, "files": doc["files"], "n_logs": res["n_logs"], "n_done": rn["n_done"],
                    "n_skipped": rn["n_skipped"], "n_failed": rn["n_failed"], "failures": res["failures"],
                    "n_no_truth": res["n_no_truth"], "no_truth": res["no_truth"],
                    "estimators": {e: {k: s.get(k) for k in ("n_logs", "n", "mean_abs_deg", "max_abs_deg",
                                                             "min_abs_deg")} for e, s in res["estimators"].items()},
                    "scheduler": rn["scheduler"], "workers": rn["workers"], "total_s": rn["total_s"]})
    else:
        logs = f"{res['n_logs']} log{'' if res['n_logs'] == 1 else 's'}"
        print(f"{logs}: {rn['n_done']} replayed, {rn['n_skipped']} up to date, {rn['n_failed']} failed "
              f"({rn['scheduler']}, {rn['workers']} worker(s), {rn['total_s']:.1f} s)"
              + (f"; {res['n_no_truth']} without truth (not evaluated)" if res["n_no_truth"] else ""))
        print(f"  {'estimator':10s} {'logs':>5s} {'points':>7s} {'mean':>6s} {'max':>6s} {'min':>6s}  (abs error, deg)")
        for e, s in res["estimators"].items():
            print(f"  {e:10s} {s['n_logs']:5d} {s['n']:7d} {_f(s['mean_abs_deg']):>6s} {_f(s['max_abs_deg']):>6s} "
                  f"{_f(s['min_abs_deg']):>6s}")
        for n in res["no_truth"]:
            print(f"  {LOG_NO_TRUTH}: {n['input']}")
        for f in res["failures"]:
            print(f"  failed: {f['input']}: {f['reason']}")
        print(f"report: {doc['files']['html']}")
    if res["n_failed"]:
        raise CliError(f"{res['n_failed']} of {res['n_logs']} logs failed (reasons in {doc['files']['json']})")
    return 0
