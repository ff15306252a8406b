"""A finished run's results as bench-queries keeps them: its evaluation curve (read_curve), its final
score, its mechanism columns, finished runs grouped into cells, and the results' CSV tables."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from . import paths

if TYPE_CHECKING:
    from .runner import Run


def _float(value: str | None) -> float:
    return float(value) if value not in (None, "") else math.nan


def read_curve(path: Path) -> list[dict]:
    with open(path) as handle:
        return [
            {
                "step": int(r["step"]),
                "eval_return": float(r["eval_return"]),
                "queries": int(r["queries"]),
                "sessions": int(r.get("sessions") or 0),
                "success": _float(r.get("eval_success")),
                "onpolicy_accuracy": _float(r.get("onpolicy_accuracy")),
                "onpolicy_rank_corr": _float(r.get("onpolicy_rank_corr")),
                "heldout_accuracy": _float(r.get("heldout_accuracy")),
                "heldout_rank_corr": _float(r.get("heldout_rank_corr")),
            }
            for r in csv.DictReader(handle)
        ]


def heldout_rows(curve: list[dict]) -> bool:
    """Whether a curve carries the held-out mechanism columns (runs from before issue 37 do not)."""
    return any(np.isfinite(p["heldout_accuracy"]) for p in curve)


def scored_by_success(env: str) -> bool:
    """Whether a task is scored by its success rate: Meta-World's (`drawer-open`) are; dm_control's
    (`walker_walk`) and Gymnasium's (`Hopper-v5`, whose name has a hyphen too) by their return."""
    from trainer.envs import is_metaworld

    return is_metaworld(env)


def final_scores(members: list[Run]) -> np.ndarray:
    """Final return per seed (success rate on Meta-World tasks)."""
    curves = [read_curve(r.result) for r in members]
    metaworld = scored_by_success(members[0].env)
    return np.array([c[-1]["success"] if metaworld else c[-1]["eval_return"] for c in curves])


def late_scores(members: list[Run], last: int = 3) -> np.ndarray:
    """Per seed, the mean return over a run's last `last` evaluations (50k, 55k and 60k steps on the
    fair profile): a steadier reading than the final one where a single evaluation swings by
    hundreds (Hopper's falls), beside it and not instead of it."""
    return np.array([np.mean([p["eval_return"] for p in read_curve(r.result)[-last:]]) for r in members])


def return_at(run: Run, step: int) -> float:
    return next((p["eval_return"] for p in read_curve(run.result) if p["step"] == step), math.nan)


def run_accuracy(curve: list[dict], until_step: int | None = None, key: str = "onpolicy_accuracy") -> float:
    """A run's mean on-policy accuracy (or another mechanism column, `key`) over its evaluations
    after its first label (up to `until_step`), as the summary's `onpolicy_accuracy_mean`; nan
    where it has none."""
    values = [
        p[key]
        for p in curve
        if p["queries"] > 0 and np.isfinite(p[key]) and (until_step is None or p["step"] <= until_step)
    ]
    return float(np.mean(values)) if values else math.nan


def mean_or_blank(values: list[float]) -> float | str:
    """The mean of the finite values, rounded; blank where there is none (runs from before a column)."""
    finite = [v for v in values if np.isfinite(v)]
    return round(float(np.mean(finite)), 4) if finite else ""


def sac_numerics(members: list[Run]) -> dict[str, int]:
    """How many of a cell's seeds ran SAC under bf16 autocast, in float32, or left no record."""
    kept = [
        json.loads(path.read_text()).get("sac_bf16")
        if (path := r.result.with_suffix(".machine.json")).exists()
        else None
        for r in members
    ]
    return {
        "sac_bf16_runs": kept.count(True),
        "sac_float32_runs": kept.count(False),
        "sac_numerics_unrecorded": sum(k is None for k in kept),
    }


def groups(runs: list[Run]) -> dict[tuple[str, str, str], list[Run]]:
    """Finished runs grouped by (part, env, label), in plan order."""
    grouped: dict[tuple[str, str, str], list[Run]] = {}
    for run in runs:
        if run.result.exists():
            grouped.setdefault((run.part, run.env, run.label), []).append(run)
    return grouped


def write_csv(name: str, rows: list[dict], empty_header: str | None = None) -> None:
    """One of the results' tables, `paths.RESULTS/name`; with no rows, just the header `empty_header`
    (a table that may be empty before its runs are in)."""
    with open(paths.RESULTS / name, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]) if rows else [empty_header])
        writer.writeheader()
        writer.writerows(rows)
