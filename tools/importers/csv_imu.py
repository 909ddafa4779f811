"""Import a plain CSV of IMU samples (and an optional inclinometer) into a fieldroll log.

The CSV format
--------------
Lines starting with ``#`` and blank lines are ignored. The first other line is the header; the delimiter
(``,``, ``;`` or tab) is taken from it. Column names are case-insensitive and carry their unit as a
suffix, ``name_unit`` or ``name [unit]``::

    t_s,gyro_x_deg_s,gyro_y_deg_s,gyro_z_deg_s,accel_x_g,accel_y_g,accel_z_g,roll_deg,pitch_deg
    0.000,0.12,-0.05,0.31,0.001,-0.070,0.998,-4.01,0.52
    0.005,0.10,-0.04,0.30,0.002,-0.071,0.997,,

=============  =====================================================  ==================================
column         names                                                  units (suffix)
=============  =====================================================  ==================================
time           ``t``, ``time``, ``timestamp``                          ``s``, ``ms``, ``us``, ``ns``
gyro x/y/z     ``gyro_x`` ... (also ``gyr_``, ``gyroscope_``)          ``rad_s``, ``deg_s`` (= ``dps``)
accel x/y/z    ``accel_x`` ... (also ``acc_``, ``accelerometer_``)     ``m_s2``, ``g`` (9.80665 m/s^2)
roll, pitch    ``roll``, ``pitch`` (optional, both or neither)          ``rad``, ``deg``
=============  =====================================================  ==================================

Bracketed units are normalised: ``[s]``, ``[rad/s]``, ``[deg/s]``, ``[m/s^2]``, ``[g]``, ``[deg]`` ...
Other columns are ignored and listed in the summary (so a misspelt optional column does not vanish
unnoticed; a misspelt required one is an error).

* Time must increase strictly. Decimal seconds are parsed exactly (no float rounding of long stamps).
* The IMU columns are the sensor's axes; the accelerometer must read **specific force** (about +1 g on
  the up axis at rest, not the gravity vector). ``--mount-rpy-deg R P Y`` gives the IMU's mounting as
  ``R_base_from_imu = Rz(Y) Ry(P) Rx(R)`` (written to ``/tf_static``; default identity: the IMU axes are
  base_link, x forward, y left, z up). A blank or ``nan`` IMU cell is written as a NaN sample (the
  estimator rejects and counts it). A median acceleration magnitude outside 0.5..2 g after unit conversion
  is an error (a ``_g`` column labelled ``_m_s2`` or the reverse).
* Roll/pitch are the body (base_link) attitude per :mod:`fusion.conventions` (roll + = right side down,
  pitch + = nose down). A blank cell means "no reading on this row"; ``nan`` is written as a NaN truth
  point. Readings faster than ``--truth-max-hz`` (50) are decimated.
"""

from __future__ import annotations

import csv
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TypedDict

import numpy as np

from fusion.conventions import GRAVITY_M_S2, R_world_from_body
from logs import contract as c
from logs.writer import LogWriter
from tools.importers.common import (
    DEFAULT_TRUTH_MAX_HZ,
    ImportSummary,
    check_output,
    decimation_step,
    tf_entry,
    write_import_metadata,
    write_merged,
)

_TIME_SCALE_NS = {"s": 1_000_000_000, "ms": 1_000_000, "us": 1_000, "ns": 1}
_GYRO_SCALE = {"rad_s": 1.0, "deg_s": math.pi / 180.0, "dps": math.pi / 180.0}
_ACCEL_SCALE = {"m_s2": 1.0, "g": GRAVITY_M_S2}
_ANGLE_SCALE = {"rad": 1.0, "deg": math.pi / 180.0}
_BRACKET_UNITS = {
    "s": "s", "sec": "s", "ms": "ms", "us": "us", "ns": "ns",
    "rad/s": "rad_s", "rad s^-1": "rad_s", "rad/sec": "rad_s", "deg/s": "deg_s", "°/s": "deg_s", "dps": "deg_s",
    "m/s^2": "m_s2", "m/s2": "m_s2", "m s^-2": "m_s2", "g": "g", "rad": "rad", "deg": "deg", "°": "deg",
}
_PATTERNS = {
    "time": re.compile(r"^(?:t|time|timestamp)_(s|ms|us|ns)$"),
    "gyro": re.compile(r"^(?:gyro|gyr|gyroscope)_([xyz])_(rad_s|deg_s|dps)$"),
    "accel": re.compile(r"^(?:accel|acc|accelerometer)_([xyz])_(m_s2|g)$"),
    "angle": re.compile(r"^(roll|pitch)_(rad|deg)$"),
}


@dataclass(frozen=True, slots=True)
class CsvColumns:
    """Where each quantity is in the CSV and its scale to SI (ns for time)."""

    time: int
    time_scale_ns: int
    gyro: tuple[int, int, int]
    gyro_scale: float
    accel: tuple[int, int, int]
    accel_scale: float
    roll: int | None
    pitch: int | None
    angle_scale: float
    ignored: tuple[str, ...]


def normalise_name(name: str) -> str:
    """``'Gyro_X [deg/s]'`` -> ``'gyro_x_deg_s'``; ``'accel_z_m_s2'`` unchanged."""
    s = name.strip().lower()
    m = re.match(r"^(.*?)\s*[\[(]\s*([^\])]*)\s*[\])]$", s)
    if m:
        base, unit = m.group(1).strip(), m.group(2).strip()
        unit = _BRACKET_UNITS.get(unit, unit.replace("/", "_").replace("^", "").replace(" ", "_"))
        s = f"{base}_{unit}"
    return re.sub(r"\s+", "_", s)


def parse_header(header: list[str], path: str) -> CsvColumns:
    """Locate the columns; raise ``ValueError`` naming the file and what is missing or inconsistent."""
    names = [normalise_name(h) for h in header]
    time: list[tuple[int, str]] = []
    gyro: dict[str, tuple[int, str]] = {}
    accel: dict[str, tuple[int, str]] = {}
    angle: dict[str, tuple[int, str]] = {}
    ignored = []
    for i, n in enumerate(names):
        if m := _PATTERNS["time"].match(n):
            time.append((i, m.group(1)))
        elif m := _PATTERNS["gyro"].match(n):
            gyro[m.group(1)] = (i, m.group(2))
        elif m := _PATTERNS["accel"].match(n):
            accel[m.group(1)] = (i, m.group(2))
        elif m := _PATTERNS["angle"].match(n):
            angle[m.group(1)] = (i, m.group(2))
        else:
            ignored.append(header[i].strip())
    if len(time) != 1:
        raise ValueError(f"{path}: header needs exactly one time column (t_s, t_ms, t_us or t_ns); "
                         f"found {len(time)} in {header}")
    for q, d, units in (("gyro", gyro, "rad_s|deg_s"), ("accel", accel, "m_s2|g")):
        missing = [a for a in "xyz" if a not in d]
        if missing:
            raise ValueError(f"{path}: header lacks {', '.join(f'{q}_{a}_<{units}>' for a in missing)}")
        if len({u for _, u in d.values()}) != 1:
            raise ValueError(f"{path}: {q} columns mix units {sorted({u for _, u in d.values()})}")
    if len(angle) == 1:
        raise ValueError(f"{path}: header has {next(iter(angle))} without its partner (roll and pitch go together)")
    if angle and angle["roll"][1] != angle["pitch"][1]:
        raise ValueError(f"{path}: roll and pitch columns use different units")
    return CsvColumns(
        time=time[0][0], time_scale_ns=_TIME_SCALE_NS[time[0][1]],
        gyro=(gyro["x"][0], gyro["y"][0], gyro["z"][0]), gyro_scale=_GYRO_SCALE[gyro["x"][1]],
        accel=(accel["x"][0], accel["y"][0], accel["z"][0]), accel_scale=_ACCEL_SCALE[accel["x"][1]],
        roll=angle["roll"][0] if angle else None, pitch=angle["pitch"][0] if angle else None,
        angle_scale=_ANGLE_SCALE[angle["roll"][1]] if angle else 1.0, ignored=tuple(ignored),
    )


def parse_time_ns(text: str, scale_ns: int) -> int:
    """A time cell in the column's unit to integer ns, exactly for plain decimals."""
    s = text.strip()
    m = re.fullmatch(r"([+-]?)(\d*)(?:\.(\d*))?", s)
    if m and (m.group(2) or m.group(3)):
        sign = -1 if m.group(1) == "-" else 1
        digits = len(str(scale_ns)) - 1  # scale is a power of ten
        frac = (m.group(3) or "")
        whole = int(m.group(2) or "0") * scale_ns
        frac_ns = int((frac + "0" * digits)[:digits] or "0") if digits else 0
        rest = frac[digits:]
        if rest and int(rest[0]) >= 5:
            frac_ns += 1
        return sign * (whole + frac_ns)
    v = float(s)  # scientific notation: float precision is all the file offers
    if not math.isfinite(v):
        raise ValueError(f"time {s!r} is not finite")
    return int(round(v * scale_ns))


def _cell_float(cell: str) -> float:
    s = cell.strip()
    return math.nan if s == "" else float(s)


ACCEL_NORM_RANGE_M_S2 = (0.5 * GRAVITY_M_S2, 2.0 * GRAVITY_M_S2)
"""The median specific-force magnitude of a recording must lie here; outside it the unit is wrong."""


def check_accel_units(accel_m_s2: np.ndarray, column: str, path: str) -> None:
    """Raise ``ValueError`` when the accelerometer's median magnitude is not about 1 g (wrong unit suffix)."""
    norm = np.linalg.norm(accel_m_s2, axis=1)
    norm = norm[np.isfinite(norm)]
    if len(norm) == 0:
        return
    med = float(np.median(norm))
    lo, hi = ACCEL_NORM_RANGE_M_S2
    if not lo <= med <= hi:
        hint = "_g" if med < lo else "_m_s2"
        raise ValueError(f"{path}: column {column}: median acceleration magnitude {med:.3g} m/s^2 after unit "
                         f"conversion is not about 1 g; is the unit suffix right (try {hint})?")


class CsvData(TypedDict):
    """What :func:`read_csv` returns."""

    t_ns: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray
    truth: tuple[np.ndarray, np.ndarray, np.ndarray]
    columns: CsvColumns


def read_csv(path: str | os.PathLike[str]) -> CsvData:
    """Parse the CSV: ``t_ns`` (N,), ``gyro_rad_s`` and ``accel_m_s2`` (N, 3), truth ``(t_ns, roll, pitch)``."""
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise ValueError(f"{p}: no such CSV file")
    with open(p, newline="", encoding="utf-8-sig") as f:
        lines = [(i, line) for i, line in enumerate(f, 1) if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise ValueError(f"{p}: no header line")
    head_no, head = lines[0]
    delim = max((",", ";", "\t"), key=head.count)
    header = next(csv.reader([head], delimiter=delim))
    cols = parse_header(header, p)
    n = len(lines) - 1
    if n == 0:
        raise ValueError(f"{p}: no data rows after the header (line {head_no})")
    t_ns = np.empty(n, dtype=np.int64)
    gyro = np.empty((n, 3))
    accel = np.empty((n, 3))
    tr_t: list[int] = []
    tr_r: list[float] = []
    tr_p: list[float] = []
    for k, row in enumerate(csv.reader((ln for _, ln in lines[1:]), delimiter=delim)):
        lineno = lines[k + 1][0]
        if len(row) < len(header):
            raise ValueError(f"{p}: line {lineno}: {len(row)} cells, header has {len(header)}")
        col = -1
        try:
            col = cols.time
            t_ns[k] = parse_time_ns(row[col], cols.time_scale_ns)
            for j in range(3):
                col = cols.gyro[j]
                gyro[k, j] = _cell_float(row[col]) * cols.gyro_scale
                col = cols.accel[j]
                accel[k, j] = _cell_float(row[col]) * cols.accel_scale
            if cols.roll is not None and cols.pitch is not None:
                rc, pc = row[cols.roll].strip(), row[cols.pitch].strip()
                if rc or pc:
                    col = cols.roll
                    r = _cell_float(rc) * cols.angle_scale
                    col = cols.pitch
                    pt = _cell_float(pc) * cols.angle_scale
                    tr_t.append(int(t_ns[k]))
                    tr_r.append(r)
                    tr_p.append(pt)
        except ValueError as e:
            raise ValueError(f"{p}: line {lineno}, column {header[col].strip()}: {e}") from None
        if k > 0 and t_ns[k] <= t_ns[k - 1]:
            raise ValueError(f"{p}: line {lineno}, column {header[cols.time].strip()}: time does not increase "
                             f"({t_ns[k - 1]} ns then {t_ns[k]} ns)")
    check_accel_units(accel, header[cols.accel[0]].strip(), p)
    return {"t_ns": t_ns, "gyro_rad_s": gyro, "accel_m_s2": accel,
            "truth": (np.array(tr_t, dtype=np.int64), np.array(tr_r), np.array(tr_p)), "columns": cols}


def import_csv(src: str | os.PathLike[str], out: str | os.PathLike[str], *, force: bool = False,
               mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0),
               truth_max_hz: float = DEFAULT_TRUTH_MAX_HZ) -> ImportSummary:
    """Convert the CSV ``src`` (format in the module docstring) into the field log ``out`` (``.mcap``)."""
    out_p = check_output(out)
    d = read_csv(src)
    t_ns = d["t_ns"]
    gyro = d["gyro_rad_s"]
    accel = d["accel_m_s2"]
    tr_t, tr_r, tr_p = d["truth"]
    cols = d["columns"]
    r_deg, p_deg, y_deg = (float(v) for v in mount_rpy_deg)
    if not all(math.isfinite(v) for v in (r_deg, p_deg, y_deg)):
        raise ValueError(f"mount_rpy_deg {r_deg:g} {p_deg:g} {y_deg:g}: must be finite angles")
    R_base_from_imu = R_world_from_body(math.radians(r_deg), math.radians(p_deg), math.radians(y_deg))
    truth_hz = 0.0
    if len(tr_t) > 1:
        rate = 1e9 / float(np.median(np.diff(tr_t)))
        step = decimation_step(rate, truth_max_hz)
        tr_t, tr_r, tr_p = tr_t[::step], tr_r[::step], tr_p[::step]
        truth_hz = rate / step
    n_bad = int(np.sum(~(np.all(np.isfinite(gyro), axis=1) & np.all(np.isfinite(accel), axis=1))))
    with LogWriter(out_p, force=force) as w:
        write_import_metadata(w, {
            "format": "csv", "source": Path(src).name, "mount_rpy_deg": [r_deg, p_deg, y_deg],
            "body_frame": "base_link = R_base_from_imu (--mount-rpy-deg) applied to the CSV axes",
            "ignored_columns": list(cols.ignored),
        })
        w.write_tf_static(c.TOPIC_TF_STATIC, int(t_ns[0]), [tf_entry(c.FRAME_BASE, c.FRAME_IMU, R_base_from_imu)])
        n_nan = write_merged(w, (t_ns, gyro, accel), (tr_t, tr_r, tr_p))
        counts = dict(w.counts)
    imu_hz = 1e9 / float(np.median(np.diff(t_ns))) if len(t_ns) > 1 else 0.0
    notes = []
    if cols.ignored:
        notes.append(f"ignored columns: {', '.join(cols.ignored)}")
    if n_bad:
        notes.append(f"{n_bad} IMU rows with blank or non-finite values written as NaN samples")
    if cols.roll is None:
        notes.append("no roll/pitch columns: no /truth/inclinometer")
    return ImportSummary(
        format="csv", source=os.fspath(src), output=out_p, counts=counts,
        duration_s=float((t_ns[-1] - t_ns[0]) / 1e9), imu_hz=imu_hz, truth_hz=truth_hz, truth_nan=n_nan,
        body_frame=f"R_base_from_imu = Rz({y_deg}) Ry({p_deg}) Rx({r_deg}) deg applied to the CSV axes",
        R_base_from_imu=R_base_from_imu.tolist(), notes=notes,
    )
