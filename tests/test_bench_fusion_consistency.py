"""``tools.bench.fusion.consistency``: the roll-sigma consistency figure of ``fieldroll bench fusion``, on a small
written log with known errors and sigmas."""

from __future__ import annotations

import math
from pathlib import Path

from logs import contract as lc
from logs.writer import LogWriter
from tools.bench.fusion import consistency
from tools.evaluate import evaluate_log

NEES_TOL = 1e-9


def test_consistency_of_known_errors(tmp_path: Path) -> None:
    p = str(tmp_path / "cons.mcap")
    t0 = 1_000_000_000
    n = 20
    with LogWriter(p) as w:
        for i in range(n):
            t = t0 + i * 100_000_000
            w.write_vector3(lc.TOPIC_TRUTH, t, (0.01 * i, 0.0, 0.0))
            # fused: error 0.003 rad, sigma 0.001 rad at every point -> (err/sigma)^2 = 9, none within 2 sigma
            w.write_vector3("/fieldroll/fused/rpy", t, (0.01 * i + 0.003, 0.0, 0.0))
            w.write_vector3("/fieldroll/fused/sigma", t, (0.001, 0.001, 1.0e3))
            # smoothed: error alternating +-0.001 rad, sigma 0.002 rad -> 0.25; an 'unknown' sigma is skipped
            w.write_vector3("/fieldroll/smoothed/rpy", t, (0.01 * i + (0.001 if i % 2 else -0.001), 0.0, 0.0))
            w.write_vector3("/fieldroll/smoothed/sigma", t, (1.0e3 if i == 0 else 0.002, 0.002, 1.0e3))
    res = consistency(evaluate_log(p, points=True))
    assert "imu" not in res  # no output of that estimator in the log
    assert res["fused"]["n"] == n
    assert abs(res["fused"]["mean_nees"] - 9.0) < NEES_TOL
    assert abs(res["fused"]["median_sigma_deg"] - math.degrees(0.001)) < NEES_TOL
    assert res["fused"]["frac_within_2sigma"] == 0.0
    assert res["smoothed"]["n"] == n - 1
    assert abs(res["smoothed"]["mean_nees"] - 0.25) < NEES_TOL
    assert res["smoothed"]["frac_within_2sigma"] == 1.0
