"""Energy from battery-voltage logs: a LiPo cell with load sag, fitted to ``pm.vbat``.

A Crazyflie does not log its current, only the terminal voltage ``pm.vbat``. The voltage of a
loaded 1S LiPo is its open-circuit voltage at the present state of charge minus the sag over its
internal resistance:

    V(t) = OCV(SoC(t)) - R I(t),    I(t) = P / V(t),    dSoC/dt = -I(t) / Q

with ``Q`` the capacity (250 mAh for the Crazyflie 2.1) and ``OCV`` the discharge curve
(:data:`LIPO_OCV`, a typical 1S LiPo at rest). For each drone the log gives the rest voltage
before take-off (hence the initial state of charge), the airborne interval (the voltage drops by
more than ``sag_threshold_v`` when the motors spin up) and the loaded voltages in the air; the
electrical power ``P`` (assumed constant in the air) and the resistance ``R`` are fitted to those
voltages by least squares over a grid, refined twice. Rest samples long enough after landing
(``relaxed_after_s``) are fitted too, as open-circuit voltages of the final state of charge, which
pins ``P`` independently of ``R``. The energy is ``P`` times the airborne time.

:func:`compare_with_model` sets the fitted powers against the power model's hover power and
fits the model's efficiency ``eta`` to the log: ``eta_fit = eta * P_model / P_fit``.

Log formats read by :func:`load_vbat_log`: M-SET's executor log
(``elapsed_s,count,id,(vbat,),"status"``) and this package's telemetry CSV
(``t_s,drone,uri,vbat_v,x_m,y_m,z_m``).
"""

from __future__ import annotations

import csv
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..sim.energy import CRAZYFLIE_2_1, DronePreset
from ..files import parse_decimal, read_bounded

__all__ = ["LIPO_OCV", "MAX_LOG_BYTES", "ocv", "soc_from_ocv", "loaded_voltage", "capacity_c", "VbatLogError",
           "load_vbat_log", "DroneEnergy",
           "estimate_energy", "estimate_log", "ModelComparison", "compare_with_model"]

# A typical 1S LiPo discharge curve at rest: state of charge -> open-circuit voltage (V).
LIPO_OCV = np.array([
    (0.00, 3.27), (0.05, 3.61), (0.10, 3.69), (0.15, 3.71), (0.20, 3.73), (0.25, 3.75), (0.30, 3.77),
    (0.35, 3.78), (0.40, 3.79), (0.45, 3.80), (0.50, 3.82), (0.55, 3.84), (0.60, 3.85), (0.65, 3.87),
    (0.70, 3.91), (0.75, 3.95), (0.80, 3.98), (0.85, 4.02), (0.90, 4.08), (0.95, 4.11), (1.00, 4.20),
])


def ocv(soc):
    """Open-circuit voltage at state(s) of charge in [0, 1]."""
    return np.interp(np.clip(soc, 0.0, 1.0), LIPO_OCV[:, 0], LIPO_OCV[:, 1])


def soc_from_ocv(voltage):
    """State of charge of a cell resting at ``voltage`` (clipped to the curve's range)."""
    return np.interp(voltage, LIPO_OCV[:, 1], LIPO_OCV[:, 0])


def loaded_voltage(soc, power_w, resistance_ohm):
    """Terminal voltage of a cell at state of charge ``soc`` delivering ``power_w`` through its
    internal resistance: the larger root of ``V^2 - OCV V + P R = 0`` (``V = OCV - R P / V``)."""
    e = ocv(soc)
    return 0.5 * (e + np.sqrt(np.maximum(e * e - 4 * power_w * resistance_ohm, 0.0)))


def capacity_c(preset: DronePreset) -> float:
    """The battery's charge in coulombs."""
    return preset.battery_capacity_mah * 3.6


class VbatLogError(ValueError):
    """A voltage log that cannot be read; the message names the file, line and problem."""


MAX_LOG_BYTES = 256 * 2**20  # 64 drones logged at 10 Hz for an hour take about 150 MB
_CONTROL = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")  # in no text log


def _show(text: str, limit: int = 60) -> str:
    return repr(text if len(text) <= limit else text[: limit - 3] + "...")


def load_vbat_log(path: str | os.PathLike) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per drone, times (s) and battery voltages (V) of a log file. A file that is not a regular
    text file of at most :data:`MAX_LOG_BYTES`, a line cut short (a missing field, an unclosed
    quote or tuple), a value that is not a number or not a LiPo cell voltage, or a drone's time
    that does not increase raises :class:`VbatLogError` naming the file and the line."""
    path = Path(path)
    try:
        data = read_bounded(path, MAX_LOG_BYTES)
    except OSError as exc:
        raise VbatLogError(f"{path}: cannot read the log ({exc.strerror or exc})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise VbatLogError(f"{path}:{line}: not a text log (byte 0x{data[exc.start]:02x} is not UTF-8)") from None
    binary = _CONTROL.search(text)
    if binary:
        line = text.count("\n", 0, binary.start()) + 1
        raise VbatLogError(f"{path}:{line}: not a text log (control character {binary.group()!r})")
    reader = csv.reader(text.splitlines(), strict=True)
    rows: list[tuple[int, list[str]]] = []
    try:
        for row in reader:
            rows.append((reader.line_num, row))
    except csv.Error as exc:
        raise VbatLogError(f"{path}:{reader.line_num}: malformed CSV line ({exc}; cut short?)") from None
    series: dict[str, list[tuple[float, float]]] = {}
    header = rows[0][1] if rows else []
    telemetry = bool(header) and header[:4] == ["t_s", "drone", "uri", "vbat_v"]
    expected = "t_s,drone,uri,vbat_v,x_m,y_m,z_m" if telemetry else "elapsed_s,count,id,(vbat,),status"
    for lineno, row in rows[1:] if telemetry else rows:
        if not row or not "".join(row).strip():
            continue
        try:
            if telemetry:
                if len(row) != 7:
                    raise ValueError
                t, drone, v = parse_decimal(row[0]), row[1].strip(), parse_decimal(row[3])
                for value in row[4:]:
                    parse_decimal(value)
            else:  # the tuple "(3.81,)" is split by its comma: "(3.81", ")", then the status
                if len(row) < 6 or not row[3].strip().startswith("(") or row[4].strip() != ")":
                    raise ValueError
                t, drone, v = parse_decimal(row[0]), row[2].strip(), parse_decimal(row[3].strip()[1:])
                if not row[1].strip().isascii() or not row[1].strip().isdigit():
                    raise ValueError(row[1])
        except ValueError:
            raise VbatLogError(f"{path}:{lineno}: expected {expected}, got {_show(','.join(row))}") from None
        if not math.isfinite(t):
            raise VbatLogError(f"{path}:{lineno}: time {row[0]!r} is not a finite number")
        if not (math.isfinite(v) and 0.0 < v < 5.0):
            raise VbatLogError(f"{path}:{lineno}: battery voltage {v!r} V at t={t!r} is not a LiPo cell voltage")
        samples = series.setdefault(drone, [])
        if samples and t <= samples[-1][0]:
            raise VbatLogError(f"{path}:{lineno}: time {row[0].strip()!r} s of drone {drone} does not follow its "
                               f"previous sample at {samples[-1][0]!r} s; a log's times increase")
        samples.append((t, v))
    if not rows:
        raise VbatLogError(f"{path}: the log is empty (no voltage samples)")
    if not series:
        raise VbatLogError(f"{path}:{len(rows)}: no voltage samples in the log's {len(rows)} line(s)")
    out = {}
    for drone, samples in sorted(series.items(), key=lambda kv: (len(kv[0]), kv[0])):
        arr = np.array(samples)
        out[drone] = (arr[:, 0], arr[:, 1])
    return out


@dataclass(frozen=True)
class DroneEnergy:
    """What one drone's voltage log says about its flight."""

    drone: str
    samples: int
    rest_v: float
    takeoff_s: float
    landing_s: float
    airborne_s: float
    power_w: float
    resistance_ohm: float
    energy_j: float
    soc_start: float
    soc_end: float
    rms_v: float

    def as_dict(self) -> dict:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def _simulate(times, airborne, soc0, power_w, resistance, charge_c):
    """Terminal voltages at ``times`` (last axis) for constant-power loads while airborne; ``power_w``
    and ``resistance`` broadcast together (one simulation per pair)."""
    p, r = np.broadcast_arrays(np.asarray(power_w, np.float64), np.asarray(resistance, np.float64))
    soc = np.full(p.shape, float(soc0))
    out = np.empty(p.shape + (len(times),))
    prev = times[0]
    for k, t in enumerate(times):
        if airborne[k]:
            v = loaded_voltage(soc, p, r)
            soc = soc - p / v * (t - prev) / charge_c
            out[..., k] = v
        else:
            out[..., k] = ocv(soc)
        prev = t
    return out


def estimate_energy(times, volts, drone: str = "0", preset: DronePreset = CRAZYFLIE_2_1,
                    sag_threshold_v: float = 0.15, relaxed_after_s: float = 15.0) -> DroneEnergy:
    """Fit power and internal resistance to one drone's voltage series (see the module docstring)."""
    t = np.asarray(times, dtype=np.float64)
    v = np.asarray(volts, dtype=np.float64)
    if t.size < 3:
        raise ValueError(f"drone {drone}: {t.size} voltage sample(s); at least 3 are needed")
    rest = float(np.median(v[: max(1, min(5, t.size // 4))]))
    low = v < rest - sag_threshold_v
    if not low.any():
        raise ValueError(f"drone {drone}: the voltage never drops by {sag_threshold_v} V below its rest "
                         f"value {rest:.3f} V; no flight in this log")
    first = int(np.argmax(low))
    # Landing: the largest voltage rise after take-off (the load goes away at once).
    rises = np.diff(v[first:])
    if rises.size and rises.max() > 0.5 * sag_threshold_v:
        last = first + int(np.argmax(rises))
    else:
        last = t.size - 1  # still in the air when the log ends
    takeoff = float(0.5 * (t[first - 1] + t[first])) if first > 0 else float(t[0])
    landing = float(0.5 * (t[last] + t[last + 1])) if last + 1 < t.size else float(t[-1])
    if not landing > takeoff:
        raise ValueError(f"drone {drone}: the voltage sags at t = {takeoff:g} s and recovers at once; "
                         f"no airborne time in this log")
    airborne = np.zeros(t.size, bool)
    airborne[first:last + 1] = True
    # The flight's samples, and the rest samples after landing that have relaxed.
    use = airborne | (t >= landing + relaxed_after_s)
    use[:first] = False
    ts, vs, air = np.concatenate([[takeoff], t[use]]), np.concatenate([[rest], v[use]]), np.concatenate([[False], airborne[use]])
    soc0 = float(soc_from_ocv(rest))
    charge_c = capacity_c(preset)

    def fit(p_grid, r_grid):
        pp, rr = np.meshgrid(p_grid, r_grid, indexing="ij")
        err = np.mean((_simulate(ts, air, soc0, pp, rr, charge_c)[..., 1:] - vs[1:]) ** 2, axis=-1)
        i, j = np.unravel_index(int(np.argmin(err)), err.shape)
        return float(err[i, j]), float(pp[i, j]), float(rr[i, j])

    err, p, r = fit(np.linspace(0.5, 40.0, 80), np.linspace(0.01, 1.0, 100))
    for span_p, span_r in ((0.5, 0.01), (0.02, 0.0005)):
        err, p, r = fit(np.linspace(max(p - span_p, 0.05), p + span_p, 41),
                        np.linspace(max(r - span_r, 0.0005), r + span_r, 41))
    airborne_s = landing - takeoff
    model_v = _simulate(ts, air, soc0, p, r, charge_c)
    soc_end = soc0 - p * airborne_s / (float(np.mean(model_v[1:][air[1:]])) * charge_c)  # charge drawn
    return DroneEnergy(drone=str(drone), samples=int(t.size), rest_v=rest, takeoff_s=takeoff, landing_s=landing,
                       airborne_s=airborne_s, power_w=float(p), resistance_ohm=float(r),
                       energy_j=float(p * airborne_s), soc_start=soc0, soc_end=float(soc_end),
                       rms_v=math.sqrt(err))


def estimate_log(path: str | os.PathLike, preset: DronePreset = CRAZYFLIE_2_1, **kwargs) -> list[DroneEnergy]:
    """:func:`estimate_energy` for every drone of a log file."""
    out = []
    for drone, (t, v) in load_vbat_log(path).items():
        try:
            out.append(estimate_energy(t, v, drone=drone, preset=preset, **kwargs))
        except ValueError as exc:
            raise VbatLogError(f"{path}: {exc}") from None
    return out


@dataclass(frozen=True)
class ModelComparison:
    drones: list[DroneEnergy]
    model_power_w: float
    model_energy_j: list[float]
    efficiency: float
    fitted_efficiency: float
    fitted_efficiency_per_drone: list[float]

    def table(self) -> str:
        lines = ["drone  airborne s  power W  R ohm  energy J  model J  ratio  eta fit  rms V"]
        for d, m, eta in zip(self.drones, self.model_energy_j, self.fitted_efficiency_per_drone):
            lines.append(f"{d.drone:<5}  {d.airborne_s:10.1f}  {d.power_w:7.2f}  {d.resistance_ohm:5.3f}  "
                         f"{d.energy_j:8.0f}  {m:7.0f}  {d.energy_j / m:5.2f}  {eta:7.3f}  {d.rms_v:5.3f}")
        total, model = sum(d.energy_j for d in self.drones), sum(self.model_energy_j)
        lines.append(f"total  {sum(d.airborne_s for d in self.drones):10.1f}  {'':7}  {'':5}  {total:8.0f}  "
                     f"{model:7.0f}  {total / model:5.2f}  {self.fitted_efficiency:7.3f}")
        lines.append(f"model: hover {self.model_power_w:.2f} W at efficiency {self.efficiency:.3f}; fitted to this "
                     f"log: efficiency {self.fitted_efficiency:.3f} (hover {self.model_power_w * self.efficiency / self.fitted_efficiency:.2f} W)")
        return "\n".join(lines)

    def as_dict(self) -> dict:
        return {"drones": [d.as_dict() for d in self.drones], "model_power_w": self.model_power_w,
                "model_energy_j": self.model_energy_j, "efficiency": self.efficiency,
                "fitted_efficiency": self.fitted_efficiency,
                "fitted_efficiency_per_drone": self.fitted_efficiency_per_drone}


def compare_with_model(drones: list[DroneEnergy], preset: DronePreset = CRAZYFLIE_2_1) -> ModelComparison:
    """The power model's hover estimate for each drone's airborne time, and the efficiency that makes
    the model match the log (per drone, and for the swarm's total energy)."""
    model_p = preset.power.hover_power_w()
    eta = preset.power.efficiency
    model_e = [model_p * d.airborne_s for d in drones]
    per = [eta * model_p / d.power_w for d in drones]
    total = sum(d.energy_j for d in drones)
    return ModelComparison(drones=list(drones), model_power_w=model_p, model_energy_j=model_e, efficiency=eta,
                           fitted_efficiency=eta * sum(model_e) / total, fitted_efficiency_per_drone=per)
