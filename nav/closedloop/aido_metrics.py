"""AIDO's lane-following metrics beside minor / major, from one episode of the harness (harness.drive's result).

    run_metrics(run, tile_size)   -> {'survival_s', 'distance_tiles', 'mean_speed_mps', 'mean_abs_dev_m', 'lap_time_s'}
    table_metrics(record)         -> the same over every episode of a results JSON (Tables II / III columns)

The AI Driving Olympics score a lane-following episode by its survival time (until the first crash or the end),
the distance driven along the lane, and the lateral deviation from the lane centre; speed and lap time follow
from them. Here: survival = seconds until the first major (the harness puts the robot back and drives on, AIDO
ends the episode), else the episode's length; distance = progress along the loop's road axis (infractions.Progress)
in tiles; deviation = the time-weighted mean of the laps' mean |distance| from the painted lane centre; speed =
distance / time; lap time = the mean of the completed laps. Pure functions of the stored JSON, so that files
written before these fields existed render the same columns.
"""
from __future__ import annotations


def _seconds(run: dict) -> float:
    return sum(lap["time"] for lap in run["laps"])


def _deviation(laps: list[dict]) -> float | None:
    weighted = [(lap["mean_abs_dist"], lap["time"]) for lap in laps if lap.get("mean_abs_dist") is not None]
    total = sum(t for _, t in weighted)
    return round(sum(d * t for d, t in weighted) / total, 4) if total > 0 else None


def run_metrics(run: dict, tile_size: float) -> dict:
    """AIDO's metrics of one episode (a run of harness.drive: its 'laps', 'events', 'progress_m')."""
    seconds = _seconds(run)
    majors = [e["t"] for e in run["events"] if e["kind"] == "major"] if "events" in run else []
    done = [lap["time"] for lap in run["laps"] if not lap.get("unfinished")]
    return {"survival_s": round(min(majors) if majors else seconds, 2),
            "distance_tiles": round(run["progress_m"] / tile_size, 2),
            "mean_speed_mps": round(run["progress_m"] / seconds, 4) if seconds > 0 else None,
            "mean_abs_dev_m": _deviation(run["laps"]),
            "lap_time_s": round(sum(done) / len(done), 2) if done else None}


def table_metrics(record: dict) -> dict:
    """{'mean_speed_mps', 'mean_abs_dev_m'} over every episode of a results JSON (nav.evaluate --json): total
    progress over total time, and the time-weighted deviation of all laps."""
    runs = record["runs"]
    seconds = sum(_seconds(r) for r in runs)
    progress = sum(r["progress_m"] for r in runs)
    return {"mean_speed_mps": round(progress / seconds, 4) if seconds > 0 else None,
            "mean_abs_dev_m": _deviation([lap for r in runs for lap in r["laps"]])}
