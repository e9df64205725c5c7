"""Live-loop benchmark: full insertions of the smoothed DBS plan through ``needle-opt serve``, driven by
pyigtl's own OpenIGTLink client in another process (tracker + robot: the project's plant with its own
generator, σ = 0.5 mm tracker noise, one NaN frame per insertion).

Per insertion it reports the final error of the true tip, the server's own work per frame
(``compute_ms`` in each reply: estimate + control) and the round trip the client sees (send a
frame → receive its command). Baseline: the same session behind pyigtl's ``OpenIGTLinkServer``
(its communication thread and ``wait_for_message`` poll every 10 ms), whose round trip is the
ratio's denominator.

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/igt_loop.py [--insertions 5]``. Prints medians; never
fails on time.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CLIENT = ROOT / "tests" / "_igt_client.py"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_client(port: int, plan: Path, report: Path, seed: int) -> dict:
    run = subprocess.run([sys.executable, str(CLIENT), str(port), str(plan), str(report), "--noise", "0.5", "--seed", str(seed), "--nan-at", "10"],
                         capture_output=True, text=True, timeout=300)
    if run.returncode:
        raise SystemExit(f"client failed: {run.stderr[-2000:]}")
    return json.loads(report.read_text())


def serve_cli(plan: Path, out: Path, estimator: str) -> tuple[subprocess.Popen, int]:
    server = subprocess.Popen([sys.executable, "-m", "needle_opt", "serve", str(plan), "--port", "0", "--noise", "0.5", "--estimator", estimator,
                               "--out", str(out), "--idle-timeout", "60"], stdout=subprocess.PIPE, text=True, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    line = server.stdout.readline()
    match = re.search(r"on [\d.]+:(\d+)", line)
    if not match:
        raise SystemExit(f"serve did not start: {line!r}")
    return server, int(match.group(1))


def baseline_server(port: int, plan_file: str, estimator: str) -> None:
    """The same live session behind pyigtl's own (polling) server: the round trip's baseline."""
    import numpy as np
    import pyigtl

    from mpc import LookAheadController
    from needle_opt.loop.config import SimConfig
    from needle_opt.loop.live import LiveSession
    from needle_opt.loop.sensor import SensorOptions
    from needle_opt.plan import load_plan

    plan = load_plan(plan_file)
    session = LiveSession(plan, LookAheadController.for_plan(plan), SimConfig(sensor=SensorOptions(noise=0.5), estimator=estimator))
    server = pyigtl.OpenIGTLinkServer(port=port)
    while True:
        message = server.wait_for_message("NeedleTip", timeout=60)
        if message is None:
            break
        reply = session.frame(np.asarray(message.matrix, float)[:3, 3], message.timestamp)
        server.send_message(pyigtl.StringMessage(json.dumps(reply.message()), device_name="NeedleCommand"), wait=False)
        if session.ended:
            time.sleep(0.5)
            break
    server.stop()


def summarise(name: str, reports: list[dict]) -> dict:
    compute = [statistics.median(r["compute_ms"]) for r in reports]
    rt = [statistics.median(r["round_trip_ms"]) for r in reports]
    final = [r["final_error_mm"] for r in reports]
    print(f"{name:<34} final error median {statistics.median(final):.2f} mm (max {max(final):.2f}); compute_ms median {statistics.median(compute):.2f} "
          f"(per insertion {min(compute):.2f}-{max(compute):.2f}); round trip median {statistics.median(rt):.1f} ms (per insertion {min(rt):.1f}-{max(rt):.1f})")
    return {"compute": statistics.median(compute), "round_trip": statistics.median(rt)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--insertions", type=int, default=5)
    parser.add_argument("--baseline-server", nargs=3, metavar=("PORT", "PLAN", "ESTIMATOR"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.baseline_server:
        baseline_server(int(args.baseline_server[0]), args.baseline_server[1], args.baseline_server[2])
        return
    from needle_opt.reference_paths import dbs_plan

    work = Path(tempfile.mkdtemp(prefix="igt-bench-"))
    plan_file = work / "plan.toml"
    plan = dbs_plan("A")
    plan.save(plan_file)
    print(f"smoothed DBS plan A ({plan.length:.1f} mm, {len(plan.triplets)} arcs), look-ahead L=6, {args.insertions} insertions per row, "
          f"tracker sigma 0.5 mm, one NaN frame each; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    rows = {}
    for estimator in ("switch", "ekf"):
        reports = []
        for k in range(args.insertions):
            server, port = serve_cli(plan_file, work / f"out-{estimator}-{k}", estimator)
            report = run_client(port, plan_file, work / f"report-{estimator}-{k}.json", seed=k)
            server.wait(timeout=60)
            report["compute_ms"] = [r["compute_ms"] for r in report["replies"] if r["status"] != "hold"]
            reports.append(report)
        rows[f"serve, estimator {estimator}"] = summarise(f"needle-opt serve ({estimator})", reports)
        reports = []
        for k in range(args.insertions):
            port = free_port()
            server = subprocess.Popen([sys.executable, __file__, "--baseline-server", str(port), str(plan_file), estimator], env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
            report = run_client(port, plan_file, work / f"base-{estimator}-{k}.json", seed=k)
            server.wait(timeout=60)
            report["compute_ms"] = [r["compute_ms"] for r in report["replies"] if r["status"] != "hold"]
            reports.append(report)
        rows[f"pyigtl server, estimator {estimator}"] = summarise(f"pyigtl OpenIGTLinkServer ({estimator})", reports)
        print(f"  round trip ratio serve / pyigtl server ({estimator}): {rows[f'serve, estimator {estimator}']['round_trip'] / rows[f'pyigtl server, estimator {estimator}']['round_trip']:.2f}")


if __name__ == "__main__":
    main()
