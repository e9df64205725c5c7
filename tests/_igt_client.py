"""A tracker and a robot on pyigtl's own OpenIGTLink client, for tests and benchmarks of ``serve``.

Run as a program (its own process): the true needle is the project's plant with its own seeded
generator (the server never sees it), the tracker adds Gaussian noise; it sends ``NeedleTip``
frames, executes every ``NeedleCommand`` and writes a JSON report. Faults on request: a NaN frame,
a stale (out-of-order) frame, a reconnect, at given command steps.

    python tests/_igt_client.py PORT PLAN REPORT [--seed S] [--noise MM] [--nan-at K] [--stale-at K] [--reconnect-at K]
                                [--curvature-scale S] [--torsional-lag DEG]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import pyigtl

from needle_opt.plan import load_plan
from needle_opt.loop.config import SimConfig
from needle_opt.loop.plant import NeedlePlant, PlantOptions
from needle_opt.loop.sensor import SensorOptions, TipSensor
from needle_opt.loop.simulate import _perturbed_entry


def connect(port: int, timeout: float = 20.0) -> pyigtl.OpenIGTLinkClient:
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
    start = time.monotonic()
    while not client.is_connected():
        if time.monotonic() - start > timeout:
            raise SystemExit(f"no server on port {port}")
        time.sleep(0.005)
    return client


def frame(position, timestamp=None) -> pyigtl.TransformMessage:
    matrix = np.eye(4)
    matrix[:3, 3] = position
    return pyigtl.TransformMessage(matrix, device_name="NeedleTip", timestamp=timestamp)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("port", type=int)
    parser.add_argument("plan")
    parser.add_argument("report")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", type=float, default=1.0)
    parser.add_argument("--nan-at", type=int, default=-1)
    parser.add_argument("--stale-at", type=int, default=-1)
    parser.add_argument("--reconnect-at", type=int, default=-1)
    parser.add_argument("--after-done", action="store_true", help="send one more frame after done")
    parser.add_argument("--curvature-scale", type=float, default=1.0, help="the true needle bends this times the modelled curvature")
    parser.add_argument("--torsional-lag", type=float, default=0.0, help="the true needle's base-to-tip backlash, degrees")
    args = parser.parse_args(argv)

    plan = load_plan(args.plan)
    init_rng, sensor_rng, plant_rng = np.random.default_rng([args.seed, 99]).spawn(3)
    plant = NeedlePlant(_perturbed_entry(plan.entry, SimConfig(), init_rng), plan.needle, PlantOptions(curvature_scale=args.curvature_scale, torsional_lag=np.radians(args.torsional_lag)), plant_rng)
    sensor = TipSensor(SensorOptions(noise=args.noise), sensor_rng)
    client = connect(args.port)
    replies, round_trips, sent = [], [], []
    oldest_timestamp = None

    def exchange(message) -> dict:
        start = time.perf_counter()
        client.send_message(message, wait=False)
        reply = client.wait_for_message("NeedleCommand", timeout=10.0)
        if reply is None:
            raise SystemExit("no NeedleCommand within 10 s")
        round_trips.append(time.perf_counter() - start)
        data = json.loads(reply.string)
        replies.append(data)
        return data

    def measured():
        m = sensor.measure(plant.pose.position)
        return m.position if m.position is not None else np.full(3, np.nan)

    first = frame(measured())
    oldest_timestamp = first.timestamp
    data = exchange(first)
    steps = 0
    while data["status"] in ("continue", "hold"):
        if data["status"] == "continue":
            plant.execute(data["theta"], data["length"], data["curvature"])
            steps += 1
            if steps == args.reconnect_at:
                client.stop()
                time.sleep(0.05)
                client = connect(args.port)
            if steps == args.nan_at:
                sent.append("nan")
                data = exchange(frame(np.full(3, np.nan)))
                if data["status"] != "hold":
                    raise SystemExit(f"a NaN frame got {data}")
            if steps == args.stale_at:
                sent.append("stale")
                data = exchange(frame(measured(), timestamp=oldest_timestamp))
                if data["status"] != "hold":
                    raise SystemExit(f"a stale frame got {data}")
        data = exchange(frame(measured()))
        if len(replies) > 2000:
            raise SystemExit("more than 2000 replies")
    if args.after_done:
        exchange(frame(measured()))
    estimate = client.wait_for_message("NeedleTipEstimate", timeout=2.0)
    client.stop()
    report = {
        "final_status": data["status"],
        "final_error_mm": float(np.linalg.norm(plant.pose.position - plan.target)),
        "steps": steps,
        "round_trip_ms": [1e3 * t for t in round_trips],
        "replies": replies,
        "faults": sent,
        "last_estimate_matrix": None if estimate is None else np.asarray(estimate.matrix, float).tolist(),
    }
    with open(args.report, "w") as handle:
        json.dump(report, handle)
    return 0


if __name__ == "__main__":
    sys.exit(main())
