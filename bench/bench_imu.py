"""Speed of the IMU prediction step (issue 17) against rosbags' deserialisation of the same ``sensor_msgs/Imu``.

Target (issue 17, "Speed"), measured in the same run: the IMU prediction step for one IMU message at most 1x one
rosbags deserialisation of a ``sensor_msgs/msg/Imu``.

What is timed, per call (best of interleaved rounds, so that a slow spell of the shared machine hits both sides of a
ratio alike; each round is 1000 calls):

* ``deserialise``: ``typestore.deserialize_cdr(bytes, "sensor_msgs/msg/Imu")`` on the CDR bytes of one message
  (written by :class:`lie_estimation.io.imu_cdr.ImuWriter`: 200 Hz-like rates, unknown covariances);
* ``predict``: ``eskf.restore_state(s0); eskf.predict_twist(reading, None, 0.005)`` on the filter ``make_eskf``
  builds for the ``imu`` model (the lean :class:`~lie_estimation.filter.fast_imu.FastImuESKF`), minus
  ``restore_state`` alone: the same step every time, so the cost does not drift with the estimate;
* the same on the generic :class:`~lie_estimation.filter.eskf.ESKF` (``fast=False``), and the lean step with the
  message's covariance (a read-only array reused, as a decoder hands it out while the bytes do not change), and
  the lean step with dt different on every message (real stamps jitter), as info;
* our own decoder of the same bytes (``decode_imu_cdr``), as info;
* the planar ``gyro_odometry`` step (one reading with the latest wheel speed and its covariance), lean
  (:class:`~lie_estimation.filter.fast_imu.FastGyroOdometryESKF`) and generic, as info (restore subtracted alike);
* ``batch_n``: the replay's batched prediction (``FastImuESKF.predict_batch``, filter/imu_batch.py) of a run of n
  readings, per reading (restore subtracted, divided by n): what one IMU message costs in ``localisation replay``,
  which predicts the readings between two landmark messages together. n = 50 is a 1 kHz IMU with landmarks at
  20 Hz (below ``MIN_BATCH`` = 100 the batch hands the readings to the lean step, as here), 128 a 200 Hz IMU with
  landmarks every 0.64 s, 256 the replay's cap (sparse landmarks). The node predicts each message as it arrives
  (the lean step above), because it publishes a pose per message.

Called by ``bench/run.py`` through :func:`run`, or directly: ``python bench/bench_imu.py``.
"""

from __future__ import annotations

import json
import os
import timeit
from pathlib import Path
from typing import Any, Callable

import numpy as np

RESULTS_PATH = Path(__file__).resolve().parent / "results" / "imu.json"
ROUNDS = 21
NUMBER = 1000


def _best(fns: dict[str, Callable[[], Any]], number: int, rounds: int) -> dict[str, float]:
    """Seconds per call of each function, the best of ``rounds`` interleaved rounds of ``number`` calls (after one
    warm-up call each)."""
    timers = {name: timeit.Timer(fn) for name, fn in fns.items()}
    samples: dict[str, list] = {name: [] for name in fns}
    for name, fn in fns.items():
        fn()
    for _ in range(rounds):
        for name, timer in timers.items():
            samples[name].append(timer.timeit(number) / number)
    return {name: min(v) for name, v in samples.items()}


def _costs(rounds: int = ROUNDS, number: int = NUMBER) -> dict:
    """µs per call of the functions of the module docstring, measured interleaved in this run."""
    from rosbags.typesys import Stores, get_typestore  # deferred: rosbags

    from lie_estimation import SE2, SE23, SO3
    from lie_estimation.filter.factory import make_eskf
    from lie_estimation.filter.imu import GyroOdometryModel, ImuModel, gyro_odometry_state, imu_state
    from lie_estimation.io.imu_cdr import IMU, ImuWriter, decode_imu_cdr

    store = get_typestore(Stores.ROS2_JAZZY)
    gyro, accel = (0.01, -0.02, 0.3), (0.1, 0.2, 9.8)
    data = ImuWriter("imu_link").message(1_000_000_005, gyro, accel)
    reading = np.array(accel + gyro)
    cov = np.diag([4e-4, 4e-4, 4e-4, 2e-5, 2e-5, 2e-5])
    cov.setflags(write=False)
    E = SE23.from_parts(SO3.from_rpy(0.1, -0.05, 0.7), [1.0, 2.0, 0.5], [0.3, -0.1, 0.0])
    X, P = imu_state(E, np.eye(9) * 1e-2, 1e-2, 1e-1)
    model = ImuModel()
    lean = make_eskf(X, P, process_model=model)
    generic = make_eskf(X, P, process_model=model, fast=False)

    def step(flt: Any, c: Any, jitter: bool = False) -> Callable[[], None]:
        s0 = flt.save_state()
        dts = [0.005 * (1.0 + 1e-4 * k) for k in range(7)] if jitter else [0.005]
        pick = iter(range(1 << 62))

        def go() -> None:
            flt.restore_state(s0)
            flt.predict_twist(reading, c, dts[next(pick) % len(dts)])
        return go

    s_lean, s_generic = lean.save_state(), generic.save_state()
    # the planar gyro-aided odometry (gyro_odometry): one IMU reading with the latest wheel speed
    Xg, Pg = gyro_odometry_state(SE2.from_xytheta(1.0, 2.0, 0.3), np.eye(3) * 1e-2, 1e-2)
    gyro = {fast: make_eskf(Xg, Pg, process_model=GyroOdometryModel(), fast=fast) for fast in (True, False)}
    wheel = np.array([1.0, 0.05, 0.0, 0.0, 0.0, 0.3])
    wheel_cov = np.diag([1e-2, 1e-2, 0.0, 0.0, 0.0, 4e-2])
    wheel_cov.setflags(write=False)

    def gyro_step(fast: bool, predict: bool = True) -> Callable[[], None]:
        flt = gyro[fast]
        s0 = flt.save_state()

        def go() -> None:
            flt.restore_state(s0)
            if predict:
                flt.predict_twist(wheel, wheel_cov, 0.005)
        return go
    best = _best({
        "deserialise": lambda: store.deserialize_cdr(data, IMU),
        "restore": lambda: lean.restore_state(s_lean),
        "predict": step(lean, None),
        "restore_generic": lambda: generic.restore_state(s_generic),
        "predict_generic": step(generic, None),
        "predict_covariance": step(lean, cov),
        "predict_jitter": step(lean, None, True),
        "decode_ours": lambda: decode_imu_cdr(data),
        "gyro": gyro_step(True),
        "gyro_restore": gyro_step(True, False),
        "gyro_generic": gyro_step(False),
        "gyro_generic_restore": gyro_step(False, False),
    }, number, rounds)
    # the batches, interleaved with deserialisations of as many messages, each timed call about 1000 readings
    many = _best({"deserialise": lambda: [store.deserialize_cdr(data, IMU) for _ in range(1000)],
                  **{f"batch_{n}": _batch(lean, reading, n) for n in BATCHES}}, 1, rounds)
    batches = {f"predict_batch_{n}_us": (many[f"batch_{n}"] / BATCH_CALLS[n] - best["restore"]) / n * 1e6
               for n in BATCHES}
    return {**batches, "deserialise_imu_batch_round_us": many["deserialise"] / 1000 * 1e6,
        "deserialise_imu_us": best["deserialise"] * 1e6,
        "predict_us": (best["predict"] - best["restore"]) * 1e6,
        "predict_generic_us": (best["predict_generic"] - best["restore_generic"]) * 1e6,
        "predict_message_covariance_us": (best["predict_covariance"] - best["restore"]) * 1e6,
        "predict_dt_changing_us": (best["predict_jitter"] - best["restore"]) * 1e6,
        "decode_imu_ours_us": best["decode_ours"] * 1e6,
        "gyro_odometry_us": (best["gyro"] - best["gyro_restore"]) * 1e6,
        "gyro_odometry_generic_us": (best["gyro_generic"] - best["gyro_generic_restore"]) * 1e6,
        "lean_filter": type(lean).__name__, "generic_filter": type(generic).__name__,
    }


BATCHES = (50, 128, 256)
BATCH_CALLS = {n: max(1, 1000 // n) for n in BATCHES}
"""Batches per timed call: about as many readings per call as the single-step rows' NUMBER."""


def _batch(flt: Any, reading: np.ndarray, n: int) -> Callable[[], None]:
    """``BATCH_CALLS[n]`` batched predictions of n readings (each from the same state), as one timed call."""
    s0 = flt.save_state()
    rng = np.random.default_rng(n)
    readings = [reading + 1e-3 * rng.standard_normal(6) for _ in range(n)]  # a moving IMU, not one reading again
    covs, dts = [None] * n, [0.005] * n
    calls = range(BATCH_CALLS[n])

    def go() -> None:
        for _ in calls:
            flt.restore_state(s0)
            flt.predict_batch(readings, covs, dts)
    return go


def _fmt_row(cells: list) -> str:
    widths = (44, 10, 10, 7, 8, 8)
    return " | ".join(str(c).ljust(w) for c, w in zip(cells, widths))


def run(*, write_json: bool = True, quiet: bool = False) -> dict:
    c = _costs()
    peer = c["deserialise_imu_us"]
    rows = []
    for metric, key, target in (("IMU prediction step, lean (us)", "predict_us", 1.0),
                                ("  generic step (fast=False)", "predict_generic_us", None),
                                ("  lean, with the message's covariance", "predict_message_covariance_us", None),
                                ("  lean, dt different every message", "predict_dt_changing_us", None),
                                ("  our decode_imu_cdr of the same bytes", "decode_imu_ours_us", None),
                                *((f"  batched in replay, runs of {n}, per reading", f"predict_batch_{n}_us", None)
                                  for n in BATCHES),
                                ("gyro_odometry step, lean (us)", "gyro_odometry_us", None),
                                ("  generic step (fast=False)", "gyro_odometry_generic_us", None)):
        p = c["deserialise_imu_batch_round_us"] if key.startswith("predict_batch") else peer  # its own round's
        ratio = c[key] / p
        rows.append({"metric": metric, "ours": c[key], "peer": p, "ratio": ratio,
                     "target": "info" if target is None else f"<= {target}",
                     "met": None if target is None else ratio <= target})
    result: dict = {"load_average": os.getloadavg()[0], "costs": c, "rows": rows}
    if not quiet:
        lines = [["metric", "ours", "rosbags", "ratio", "target", "result"]]
        lines += [[r["metric"], f"{r['ours']:,.1f}", f"{r['peer']:,.1f}", f"{r['ratio']:.2f}", r["target"],
                   "info" if r["met"] is None else "met" if r["met"] else "NOT MET"] for r in rows]
        print(f"IMU bench | peer: rosbags deserialize_cdr of one sensor_msgs/Imu | load avg "
              f"{result['load_average']:.2f}")
        print("\n".join(_fmt_row(line) for line in lines))
    if write_json:  # replaced atomically: a reader never sees half a file
        from lie_estimation.io.atomic import write_text

        RESULTS_PATH.parent.mkdir(exist_ok=True)
        write_text(RESULTS_PATH, json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    run()
