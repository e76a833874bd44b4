"""The paper's tables as results.json's objects and as results.md, each of our cells beside the paper's.

`build_tables` makes results.json's `table1` and `table2` from the models' trial rows (`stats.cell_stats`
per scene, or pooled over TS1-TS3 for Table II); `results_markdown` writes results.md from results.json's
object: a header with the command and its settings, Table I, Table II (pooled and per scene), the models,
how it was measured, placeholders for the prose a person writes (`PLACEHOLDER`) and the per-trial CSVs.
"""

from __future__ import annotations

import shlex
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from typing import Any

from lab.reproduce.paper import (
    MODEL_TITLES,
    PAPER_TABLE1,
    PAPER_TABLE2,
    SCENE_TITLES,
    SCENES,
    TABLE1_MODELS,
    TABLE2_MODELS,
    TABLES,
)
from lab.reproduce.plan import SAME_MODEL, ModelEntry, ReproduceConfig, display_path
from lab.reproduce.stats import cell_stats
from sim.world.setpoint_metrics import SETPOINT_METRICS

PLACEHOLDER = "TO WRITE (lead)"
"""Marks the prose of results.md that a person writes; the command never invents it."""


def entry_for(entries: Sequence[ModelEntry], model: str) -> ModelEntry:
    """The evaluated entry whose trials fill a table model."""
    return next(e for e in entries if model in e.fills)

def build_tables(config: ReproduceConfig, entries: Sequence[ModelEntry]) -> dict[str, Any]:
    """results.json's table1 and table2 (those chosen): our cells, each beside the paper's."""
    tables: dict[str, Any] = {}
    if "table1" in TABLES[config.table]:
        rows = []
        for scene in SCENES:
            for model in TABLE1_MODELS:
                e = entry_for(entries, model)
                paper = PAPER_TABLE1[(model, scene)]
                ours = cell_stats([r for r in e.rows if r["mission"] == scene]) if e.rows is not None else None
                rows.append({"scene": scene, "model": model, "evaluated_as": e.name, "status": e.status,
                             "ours": ours, "paper": asdict(paper)})
        tables["table1"] = {"scenes": list(SCENES), "models": list(TABLE1_MODELS), "rows": rows}
    if "table2" in TABLES[config.table]:
        rows = []
        for model in TABLE2_MODELS:
            e = entry_for(entries, model)
            pooled = cell_stats(e.rows) if e.rows is not None else None
            per_scene = {s: cell_stats([r for r in e.rows if r["mission"] == s]) for s in SCENES} \
                if e.rows is not None else None
            rows.append({"model": model, "evaluated_as": e.name, "status": e.status, "ours": pooled,
                         "per_scene": per_scene, "paper": asdict(PAPER_TABLE2[model])})
        tables["table2"] = {"scenes_pooled": list(SCENES), "models": list(TABLE2_MODELS), "rows": rows}
    return tables


# ---- formatting -------------------------------------------------------------------------------------

def fmt_rate(stat: Mapping[str, Any]) -> str:
    """'93.0 % [86.3, 96.6]': a rate in percent with its Wilson 95 % interval."""
    return f"{100 * stat['value']:.1f} % [{100 * stat['ci95_low']:.1f}, {100 * stat['ci95_high']:.1f}]"


def fmt_mean(stat: Mapping[str, Any], digits: int = 3, unit: str = "") -> str:
    """'0.543 [0.501, 0.585]': a mean with its t 95 % interval; 'NA' with no trial, no interval with one."""
    if stat["value"] is None:
        return "NA"
    value = f"{stat['value']:.{digits}f}{unit}"
    if stat["ci95_low"] is None:
        return f"{value} [n = 1]"
    return f"{value} [{stat['ci95_low']:.{digits}f}, {stat['ci95_high']:.{digits}f}]"


def _paper(value: float | None, unit: str = "") -> str:
    return "NA" if value is None else f"{value:g}{unit}"


def _status_cell(row: Mapping[str, Any]) -> str:
    return {"missing": "missing actor", "interrupted": "interrupted", "not_run": "not run",
            "pending": "not run", "failed": "training failed"}.get(row["status"], row["status"])


def _table1_markdown(table: Mapping[str, Any]) -> list[str]:
    # The paper's columns first; the last three are snakefly's setpoint metrics, which the paper does not report.
    lines = ["| scene | model | avg. acceleration (m/s²) | paper | avg. curvature (1/m) | paper | success | paper | "
             "trials (paper) | setpoint change (m/s)* | setpoint change p95 (m/s)* | lateral power > 1 Hz* |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in table["rows"]:
        paper = row["paper"]
        head = f"| {SCENE_TITLES[row['scene']]} | {MODEL_TITLES[row['model']]} |"
        p_acc, p_cur = _paper(paper["avg_acceleration_mps2"]), _paper(paper["avg_curvature_per_m"])
        p_succ = _paper(paper["success_percent"], " %")
        ours = row["ours"]
        if ours is None:
            status = _status_cell(row)
            lines.append(f"{head} {status} | {p_acc} | {status} | {p_cur} | {status} | {p_succ} | — "
                         f"({paper['trials']}) | {status} | {status} | {status} |")
            continue
        lines.append(f"{head} {fmt_mean(ours['avg_acceleration_mps2'])} | {p_acc} | "
                     f"{fmt_mean(ours['avg_curvature_per_m'])} | {p_cur} | {fmt_rate(ours['success_rate'])} | "
                     f"{p_succ} | {ours['trials']} ({paper['trials']}) | {_setpoint_cells(ours)} |")
    return lines


def _setpoint_cells(ours: Mapping[str, Any]) -> str:
    """The three setpoint-metric cells of a row; 'NA' where an older trials.csv has no such column."""
    cells = [fmt_mean(ours[name]) if name in ours else "NA" for name in SETPOINT_METRICS]
    return " | ".join(cells)


def _table2_markdown(table: Mapping[str, Any]) -> list[str]:
    lines = ["| model | success rate | paper | CAC | paper | trials (paper) |", "|---|---|---|---|---|---|"]
    for row in table["rows"]:
        paper, ours = row["paper"], row["ours"]
        head = f"| {MODEL_TITLES[row['model']]} |"
        p_sr, p_cac = _paper(paper["success_percent"], " %"), _paper(paper["cac_percent"], " %")
        if ours is None:
            status = _status_cell(row)
            lines.append(f"{head} {status} | {p_sr} | {status} | {p_cac} | — ({paper['trials']}) |")
            continue
        lines.append(f"{head} {fmt_rate(ours['success_rate'])} | {p_sr} | "
                     f"{fmt_mean(ours['cac_percent'], 1, ' %')} | {p_cac} | {ours['trials']} ({paper['trials']}) |")
    return lines


def _table2_per_scene_markdown(table: Mapping[str, Any]) -> list[str]:
    head = " | ".join(f"{SCENE_TITLES[s]} success | {SCENE_TITLES[s]} CAC" for s in SCENES)
    lines = [f"| model | {head} |", "|---|" + "---|" * (2 * len(SCENES))]
    for row in table["rows"]:
        if row["per_scene"] is None:
            cells = " | ".join([_status_cell(row)] * (2 * len(SCENES)))
        else:
            cells = " | ".join(f"{fmt_rate(row['per_scene'][s]['success_rate'])} | "
                               f"{fmt_mean(row['per_scene'][s]['cac_percent'], 1, ' %')}" for s in SCENES)
        lines.append(f"| {MODEL_TITLES[row['model']]} | {cells} |")
    return lines


def _models_markdown(results: Mapping[str, Any]) -> list[str]:
    lines = ["| model | fills | actor | sha256 | trained on | env steps | checkpoint | status |",
             "|---|---|---|---|---|---|---|---|"]
    for name, m in results["models"].items():
        facts = m["facts"]
        fills = ", ".join(MODEL_TITLES[f] for f in m["fills"])
        sha = f"`{facts['sha256'][:12]}`" if facts.get("sha256") else "—"
        if facts.get("untrained"):
            trained = "untrained (random weights)"
        else:
            trained = facts.get("train_mission") or facts.get("mission") or "—"
        steps = facts.get("env_steps") if facts.get("env_steps") is not None else facts.get("train_steps", "—")
        checkpoint = facts.get("checkpoint") or "—"
        if facts.get("selected_on"):
            checkpoint += f" (chosen on {', '.join(facts['selected_on'])})"
        status = m["status"] + (f": {m['note']}" if m["note"] else "")
        bundle = display_path(facts.get("bundle", "—"))
        lines.append(f"| {name} | {fills} | `{bundle}` | {sha} | {trained} | {steps} | {checkpoint} | {status} |")
    return lines


def results_markdown(results: Mapping[str, Any]) -> str:
    """results.md: header, Table I, Table II, the models, how it was measured, and the lead's placeholders."""
    s = results["settings"]
    seeds = f"{s['seed']}-{s['seed'] + s['trials_per_scene'] - 1}" if s["trials_per_scene"] > 1 else str(s["seed"])
    lines = [
        "# snakefly against the paper's Tables I and II", "",
        "The paper: *Smooth Trajectory Collision Avoidance through Deep Reinforcement Learning* (Tables I and II). "
        f"Generated by `snakefly reproduce` on {results['date']}; every number below is recomputed from the "
        "per-trial CSVs listed at the end, beside the paper's own.", "",
        f"- **Command:** `{shlex.join(results['command'])}`",
        f"- **Pipeline:** {s['pipeline']} ("
        + ("SITL + MAVLink + bridge + EKF, as `snakefly fly` flies" if s["pipeline"] == "full"
           else "the Gymnasium env in process, not the full pipeline") + ")",
        f"- **Trials:** {s['trials_per_scene']} per scene and model; trial i of every scene uses seed "
        f"{s['seed']} + i (seeds {seeds}), the same for every model",
        "- **Actors:** " + (f"shipped ({display_path(s['actors_dir'])})" if s["use_shipped"]
                            else "trained by this command (runs/ in the output directory)"),
    ]
    if s["time_limit_s"] is not None:
        lines.append(f"- **Time limit:** {s['time_limit_s']:g} s per trial instead of the scenes' own (not the "
                     "paper's setting)")
    lines += [f"- **Machine:** {results['machine']}"
              + (f"; {'trials' if s['use_shipped'] else 'trainings and trials'} on the {s['cluster']}"
                 if s.get("cluster") else ""),
              "- **Versions:** " + ", ".join(f"{k} {v}" for k, v in results["versions"].items()),
              f"- **Wall time:** {results['wall_s']:.0f} s"]
    if results["status"] != "complete":
        incomplete = [f"{n} ({_status_cell(m)}{': ' + m['note'] if m['note'] else ''})"
                      for n, m in results["models"].items() if m["status"] != "evaluated"]
        lines += ["", f"**Incomplete ({results['status']}):** not evaluated: {', '.join(incomplete)}."]
    tables = results["tables"]
    if "table1" in tables:
        lines += ["", "## Table I: with and without R_smooth", "",
                  "Average acceleration and curvature are means over the successful trials of the scene (NA: none "
                  "succeeded), with Student-t 95 % intervals; success is over all trials, with Wilson 95 % intervals. "
                  "The paper ran 100 / 50 / 100 trials in TS1 / TS2 / TS3.", "",
                  "Columns marked * are snakefly's additions, not the paper's (docs/metrics.md): the commanded "
                  "velocity setpoints' mean and 95th-percentile change per policy step and the share of the lateral "
                  "setpoint's power above 1 Hz, means over all trials of the scene. The vehicle's velocity loop "
                  "filters an actor's chatter out of the flown path, so acceleration and curvature miss it.", "",
                  *_table1_markdown(tables["table1"])]
    if "table2" in tables:
        lines += ["", "## Table II: generalization (no R_smooth), pooled over TS1-TS3", "",
                  "Success rate (Wilson 95 %) and CAC (mean over all trials, Student-t 95 %) over the three scenes "
                  "together, as the paper pools them (its 63.67 % is 191 of 300).", "",
                  *_table2_markdown(tables["table2"]), "", "Per scene:", "",
                  *_table2_per_scene_markdown(tables["table2"])]
    same = [f"{MODEL_TITLES[m]} is evaluated as {MODEL_TITLES[src]}" for m, src in SAME_MODEL.items()
            if m in results["models"].get(src, {}).get("fills", [])]
    lines += ["", "## Models", "", *_models_markdown(results)]
    if same:
        lines.append("")
        lines.append(f"{'; '.join(same)}: it has exactly that model's reward config (shallow depth, unit vector, "
                     "no R_smooth; the paper's Table II leaves the smoothness term out), so one model's trials fill "
                     "both tables.")
    leaky = [n for n, m in results["models"].items()
             if set(m["facts"].get("selected_on") or []) & set(SCENES)
             or set(m["facts"].get("select_missions") or m["facts"].get("eval_missions") or []) & set(SCENES)]
    if leaky:
        lines.append("")
        lines.append(f"The checkpoint of {', '.join(leaky)} was chosen by evaluations that included test scenes, so "
                     "for it those scenes are not entirely unseen.")
    lines += ["", "## How it was measured", "",
              "- Metrics: `sim.world.metrics` (docs/metrics.md) on the true trajectory of the route-following segment; "
              "success = goal ball reached without collision within the time limit; CAC = share of the route flown "
              "before the first collision (100 % without one).",
              "- Intervals: Wilson score 95 % for rates; Student-t 95 % for means (mean ± t s/√n; the lower bound "
              "of a nonnegative quantity can fall below 0 with few trials). n = 1 gives no interval.",
              "- Hung or failed trials (full pipeline) count as unsuccessful; they have no metrics, so the means "
              "leave them out (their counts are in results.json, `outcomes`).",
              "", "## How snakefly differs from the paper", "",
              f"*[{PLACEHOLDER}: the simulator and vehicle (JSBSim quad, PX4-like SITL over MAVLink) against AirSim "
              "+ UE4.]*", "",
              f"*[{PLACEHOLDER}: training (budget, scenes, seeds, algorithm details) against the paper's.]*", "",
              f"*[{PLACEHOLDER}: measurement (sampling and smoothing of acceleration and curvature, trial counts).]*",
              "", f"*[{PLACEHOLDER}: where the numbers above differ from the paper's, and why.]*", "",
              "## Files", "", "Per-trial rows (one CSV per model, relative to the output directory):", ""]
    for name, m in results["models"].items():
        if m.get("trials_csv"):
            lines.append(f"- {name}: `{m['trials_csv']}`")
    return "\n".join(lines) + "\n"

