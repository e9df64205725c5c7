"""Calibrating the needle in the tissue: how well one recorded insertion pins the curvature scale and
the torsional lag, and what the closed loop gains when it starts from that calibration.

Part 1, the calibration (``OUT/calibration.jsonl``): in each tissue (``nominal``, ``kmax-20%``: the
needle bends 20 % less than modelled, ``lag-30deg``: 30° of base-to-tip backlash) path A of the DBS
scene is inserted ``--records`` times with the default loop (look-ahead L=6, the default model bank;
σ = 1 mm imaging, 1 mm / 0.05 rad entry spread), each recording calibrated on its own
(:func:`needle_opt.calibrate`). Per tissue: the estimates against the truth, their reported
standard deviation, the spread over the records, the Cramér–Rao bound at the truth
(:func:`~needle_opt.loop.calibrate.fisher_information` with the true entry pose; with the
lag free, and with the lag known, the bound for a lag at its bound 0) and the coverage of the
nominal 95 % intervals.

Part 2, the loop (``OUT/calibration_loop.jsonl``): the eight paths of the controller study (A, B and
six random targets, ``studies/compare_controllers.py``), ``--trials`` trials each, paired seeds
(every loop sees the same entry error and noise per path, tissue and trial), in each tissue with
the default loop (``adaptive``), the curvature-scale bank (``adaptive-grid``) and the loop
started from a calibration (``calibrated``: ``SimConfig(calibration=...)``). Trial ``t`` of every
path uses the calibration of record ``t`` of part 1 made in the same tissue, so the cell integrates
over the calibration's own error.

Writes ``OUT/calibration.md``, ``calibration.csv`` / ``calibration_loop.csv`` and the results page
``docs/results/calibration.md`` with its provenance.

Run: ``needle-opt study calibration [--records 40] [--trials 10] [--targets 6] [--workers 2] [--out results]``.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from studies._common import add_page_option, markdown_table, out_dir, run_script, study_command, write_csv, write_results_page, at_least, study_parser

TISSUES = ("nominal", "kmax-20%", "lag-30deg")
TRUTH = {"nominal": (1.0, 0.0), "kmax-20%": (0.8, 0.0), "kmax+20%": (1.2, 0.0), "lag-30deg": (1.0, math.radians(30.0))}
LOOPS = ("adaptive", "adaptive-grid", "calibrated")
CALIBRATION_SEED = 28  # the recorded insertions of part 1
RECORD_CONTROLLER = "look-ahead L=6"


def tissue_config(tissue: str, loop: str = "adaptive", calibration=None):
    """The trial settings of ``tissue`` for ``loop`` (the controller study's, plus ``calibrated``)."""
    from studies.compare_controllers import sim_config

    return sim_config(tissue, loop, calibration=calibration)


def calibration_trial(condition: dict, rng: np.random.Generator) -> dict:
    """Record one insertion of path A in ``condition["tissue"]`` and calibrate from it."""
    from needle_opt.loop.calibrate import InsertionRecord, calibrate, fisher_information
    from needle_opt.loop.simulate import simulate
    from needle_opt.model.kinematics import Pose
    from needle_opt.reference_paths import dbs_plan
    from studies.compare_controllers import _controller

    tissue = condition["tissue"]
    plan = dbs_plan("A")
    config = tissue_config(tissue)
    trial = simulate(None, plan, _controller(RECORD_CONTROLLER), config, rng=rng)
    record = InsertionRecord.from_trial(trial, plan, config)
    t0 = time.perf_counter()
    calibration = calibrate(record)
    seconds = time.perf_counter() - t0
    scale, lag = TRUTH[tissue]
    information = fisher_information(record, scale, lag, Pose(trial.true_poses[0, :3], trial.true_poses[0, 3:]))
    bound = np.sqrt(np.diag(np.linalg.pinv(information))[:2])
    rest = [i for i in range(8) if i != 1]
    bound_lag_known = math.sqrt(np.linalg.pinv(information[np.ix_(rest, rest)])[0, 0])
    return {
        "scale": calibration.curvature_scale, "scale_sd": calibration.curvature_scale_sigma,
        "lag_deg": math.degrees(calibration.torsional_lag), "lag_sd_deg": math.degrees(calibration.torsional_lag_sigma),
        "correlation": calibration.correlation, "residual_rms": calibration.residual_rms, "converged": calibration.converged,
        "scale_crb": float(bound[0]), "lag_crb_deg": math.degrees(float(bound[1])), "scale_crb_lag_known": bound_lag_known,
        "calibrate_seconds": seconds, "frames": calibration.frames,
        "calibration": calibration.to_dict(),
    }


def loop_trial(condition: dict, rng: np.random.Generator) -> dict:
    """One closed-loop insertion of ``condition`` (path, tissue, loop, controller)."""
    from needle_opt.estimation.calibration import Calibration
    from needle_opt.loop.simulate import simulate
    from studies.compare_controllers import _controller, _plan

    plan = _plan(condition["_paths"], condition["path"])
    calibration = None
    if condition["loop"] == "calibrated":
        pool = condition["_calibrations"][condition["tissue"]]
        index = rng.bit_generator.seed_seq.spawn_key[-1] % len(pool)  # trial t: the calibration of record t
        calibration = Calibration.from_dict(pool[index])
    config = tissue_config(condition["tissue"], condition["loop"], calibration)
    trial = simulate(None, plan, _controller(condition["controller"]), config, rng=rng)
    return trial.metrics.as_dict()


def calibration_rows(records: list[dict]) -> list[dict]:
    from needle_opt.estimation.calibration import Calibration

    rows = []
    for tissue in TISSUES:
        cell = [r for r in records if r["tissue"] == tissue]
        if not cell:
            continue
        scale, lag = TRUTH[tissue]
        s = np.array([r["scale"] for r in cell])
        s_sd = np.array([r["scale_sd"] for r in cell])
        l = np.array([r["lag_deg"] for r in cell])
        l_sd = np.array([r["lag_sd_deg"] for r in cell])
        crb = np.array([r["scale_crb"] for r in cell])
        crb_known = np.array([r["scale_crb_lag_known"] for r in cell])
        lag_crb = np.array([r["lag_crb_deg"] for r in cell])
        loop = np.array([Calibration.from_dict(r["calibration"]).loop_prior() for r in cell])  # what the calibrated loop starts from
        rows.append({
            "tissue": tissue,
            "records": len(cell),
            "scale: truth / mean ± sd over records": f"{scale:.2f} / {s.mean():.3f} ± {s.std(ddof=1):.3f}",
            "scale within ±0.1": f"{np.mean(np.abs(s - scale) <= 0.1) * 100:.0f} %",
            "scale sd reported (median)": f"{np.median(s_sd):.3f}",
            "scale CRB, lag free / lag known (median)": f"{np.median(crb):.3f} / {np.median(crb_known):.3f}",
            "scale sd over records / CRB": f"{s.std(ddof=1) / np.median(crb):.2f} / {s.std(ddof=1) / np.median(crb_known):.2f}",
            "scale 95 % coverage": f"{np.mean(np.abs(s - scale) <= 1.96 * s_sd) * 100:.0f} %",
            "lag: truth / mean ± sd (deg)": f"{math.degrees(lag):.0f} / {l.mean():.1f} ± {l.std(ddof=1):.1f}",
            "lag within ±10°": f"{np.mean(np.abs(l - math.degrees(lag)) <= 10.0) * 100:.0f} %",
            "lag sd reported / CRB (median, deg)": f"{np.median(l_sd):.1f} / {np.median(lag_crb):.1f}",
            "lag 95 % coverage": f"{np.mean(np.abs(l - math.degrees(lag)) <= 1.96 * l_sd) * 100:.0f} %",
            "the loop's scale (mean ± sd) / keeps the lag": f"{loop[:, 0].mean():.3f} ± {loop[:, 0].std(ddof=1):.3f} / {np.mean(loop[:, 2] > 0) * 100:.0f} %",
            "fit time median (s)": f"{np.median([r['calibrate_seconds'] for r in cell]):.2f}",
        })
    return rows


def _cell(records, **where):
    return {(r["path"], r["trial"]): r for r in records if all(r.get(k) == v for k, v in where.items())}


def loop_rows(records: list[dict], controllers) -> tuple[list[dict], list[dict]]:
    """Per tissue, controller and loop: mean and final error, and the paired comparisons."""
    rows, paired = [], []
    for controller in controllers:
        own_nominal = {loop: _cell(records, tissue="nominal", loop=loop, controller=controller) for loop in LOOPS}
        for tissue in TISSUES:
            for loop in LOOPS:
                cell = _cell(records, tissue=tissue, loop=loop, controller=controller)
                if not cell:
                    continue
                v = list(cell.values())
                mean = np.array([r["mean_error"] for r in v])
                final = np.array([r["final_error"] for r in v])
                nominal = own_nominal[loop]
                ratio = mean.mean() / np.mean([r["mean_error"] for r in nominal.values()]) if nominal else math.nan
                rows.append({
                    "tissue": tissue, "controller": controller, "loop": loop, "trials": len(v),
                    "mean error (mm)": f"{mean.mean():.3f} ± {mean.std(ddof=1) / math.sqrt(len(v)):.3f}",
                    "final error (mm)": f"{final.mean():.3f} ± {final.std(ddof=1) / math.sqrt(len(v)):.3f}",
                    "mean error / own nominal": f"{ratio:.3f}",
                    "reached": f"{np.mean([bool(r['reached']) for r in v]) * 100:.0f} %",
                    "collisions": sum(bool(r["collided"]) for r in v),
                })
        for tissue in TISSUES:
            base = _cell(records, tissue="nominal", loop="adaptive", controller=controller)
            cal = _cell(records, tissue=tissue, loop="calibrated", controller=controller)
            today = _cell(records, tissue=tissue, loop="adaptive", controller=controller)
            keys = sorted(set(base) & set(cal))
            if not keys:
                continue
            row = {"tissue": tissue, "controller": controller, "pairs": len(keys)}
            for metric in ("mean_error", "final_error"):
                d = np.array([cal[k][metric] - base[k][metric] for k in keys])
                row[f"calibrated here − the default loop in nominal tissue, {metric.replace('_', ' ')} (mm)"] = f"{d.mean():+.4f} ± {d.std(ddof=1) / math.sqrt(d.size):.4f}"
                same = sorted(set(cal) & set(today))
                d2 = np.array([cal[k][metric] - today[k][metric] for k in same])
                row[f"calibrated − the default loop, same tissue, {metric.replace('_', ' ')} (mm)"] = f"{d2.mean():+.4f} ± {d2.std(ddof=1) / math.sqrt(d2.size):.4f}"
            paired.append(row)
    return rows, paired


def build_parser(prog=None) -> argparse.ArgumentParser:
    """The study's options."""
    parser = study_parser(prog, __doc__)
    parser.add_argument("--records", type=at_least(1), default=40, help="recorded insertions of path A per tissue (part 1; the first --trials are the loop's calibrations) (default: %(default)s)")
    parser.add_argument("--trials", type=at_least(1), default=10, help="loop trials per path, tissue and loop (part 2; <= --records) (default: %(default)s)")
    parser.add_argument("--targets", type=at_least(0), default=6, help="random targets besides paths A and B (default: %(default)s)")
    parser.add_argument("--controllers", default=RECORD_CONTROLLER, help="comma-separated: 'look-ahead L=6', 'MPC' (default: %(default)s)")
    parser.add_argument("--workers", type=at_least(1), default=None, help="processes (default: all cores)")
    parser.add_argument("--out", default="results", help="output folder (default results/)")
    add_page_option(parser)
    return parser


def parse_args(argv=None, prog=None) -> argparse.Namespace:
    """The study's options, every one checked (before any work: ``needle-opt study`` calls this first)."""
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    if args.trials > args.records:  # both >= 1 already (parsed as counts)
        parser.error(f"--trials {args.trials} must be <= --records {args.records} (trial t of the loop starts from the calibration of record t)")
    return args


def main(argv=None, prog=None) -> None:
    args = parse_args(argv, prog)
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    from needle_opt.experiments.runner import run_experiment
    from studies.compare_controllers import STUDY_SEED, prepare_paths

    out = out_dir(args.out)
    start = time.perf_counter()
    calibrations = run_experiment(
        calibration_trial, [{"tissue": t} for t in TISSUES], trials=args.records, seed=CALIBRATION_SEED,
        results=out / "calibration.jsonl", workers=args.workers, description="calibration",
    )
    write_csv(out / "calibration.csv", [{k: v for k, v in r.items() if k != "calibration"} for r in calibrations])
    pool = {t: [r["calibration"] for r in sorted((r for r in calibrations if r["tissue"] == t), key=lambda r: r["trial"])][: args.trials] for t in TISSUES}
    paths_dir = out / "paths"
    names = prepare_paths(paths_dir, args.targets)
    conditions = [
        {"controller": c, "path": p, "fault": t, "tissue": t, "loop": loop, "_paths": str(paths_dir.resolve()), "_calibrations": pool}
        for t in TISSUES for p in names for c in controllers for loop in LOOPS
    ]
    records = run_experiment(
        loop_trial, conditions, trials=args.trials, seed=STUDY_SEED, results=out / "calibration_loop.jsonl",
        pair_by=["path", "fault"], workers=args.workers, description="calibrated loop",
    )
    write_csv(out / "calibration_loop.csv", [{k: v for k, v in r.items() if not k.startswith("_")} for r in records])
    wall = time.perf_counter() - start
    rows, paired = loop_rows(records, controllers)
    seeds = (f"calibration records SeedSequence({CALIBRATION_SEED}) by tissue and record; loop trials the controller study's "
             f"SeedSequence({STUDY_SEED}) by path and tissue (paired across loops)")
    sections = [
        ("One recorded insertion of path A: the estimates against the truth and the Cramér–Rao bound",
         f"Each record: path A, {RECORD_CONTROLLER} with the default loop, σ = 1 mm imaging, entry spread 1 mm / 0.05 rad; "
         "the calibration fits the scale, the lag and the entry pose (MAP, the entry's spread as its prior). "
         "The CRB is at the truth with the true entry; 'lag known' is the bound when the lag is given (the relevant one when the true lag is 0, at its bound). "
         "'The loop's scale / keeps the lag': what the calibrated loop starts from (Calibration.loop_prior: the lag only when its likelihood-ratio evidence passes "
         "the chi-square 1 % point, else the scale fitted without a lag; the scale only when it differs from 1 at 5 %).\n\n"
         + markdown_table(calibration_rows(calibrations))),
        (f"The loop started from a calibration ({args.trials} trials × {len(names)} paths per cell, paired seeds)",
         "Trial t of every path uses the calibration of record t made in the same tissue; 'own nominal' is the same loop in nominal tissue "
         "(the calibrated loop with a calibration made in nominal tissue). Errors are mean ± standard error.\n\n"
         + markdown_table(rows)),
        ("Paired differences (± standard error)", markdown_table(paired)),
    ]
    text = "# Calibrating the needle in the tissue\n\n" + "\n".join(f"## {h}\n\n{body}\n" for h, body in sections)
    (out / "calibration.md").write_text(text)
    page = write_results_page("calibration", "Calibrating the needle in the tissue", sections, command=study_command("calibration", argv),
                              seeds=seeds, wall_seconds=wall, pages_dir=args.pages,
                              intro="How well one recorded insertion pins the needle's curvature scale and torsional lag, and what the closed loop gains when it starts from that calibration.")
    print(text)
    print(f"wrote {out}/calibration.md, calibration.csv, calibration_loop.csv; results page {page}; study time {wall:.1f} s")

if __name__ == "__main__":
    run_script(main)
