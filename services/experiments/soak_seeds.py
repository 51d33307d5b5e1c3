"""Soaks over seeds against batch mode over the same seeds: ``cdc bench service --combine FILE ...``.

Issue 25 asks that a soak's TNCT lie "inside batch mode's 95 % interval over 5 seeds". One seed's
TNCT is a draw, so the reading that fits is seeds against seeds: the soak at seeds s_1..s_n (one
``cdc bench service --seed S --json > FILE`` each; a 1,000-step soak at 256 agents takes 10–40 min
on a 2-core host, so they are run one by one) against batch mode at the same seeds. Every soak row
already carries batch mode's TNCT for its own seed and settings (``ul_attempts_per_step.batch_tnct``,
the run beside it), so combining needs no new runs:

- ``service`` and ``batch``: mean and 95 % t-interval of each side's TNCT;
- ``paired``: service − batch per seed (mean, 95 % interval, seeds above / equal / below): 0 when the
  deadlines changed nothing;
- ``inside``: the service mean inside batch mode's interval;
- the worst seed's steps on time, the messages lost unmodelled over all seeds, every seed faithful.

Rows must share their settings (map, agents, edge processes, steps, T_pkt, controller) and differ
in seed; anything else is a one-line error naming the file.
"""
from __future__ import annotations

import json
from pathlib import Path

from services.experiments.stats import mean_ci95, paired_diff

SAME = ("map", "agents", "edge_processes", "steps", "tpkt_s", "controller")


class SoakFileError(ValueError):
    """A soak row that cannot be combined (the CLI prints its one line, exit 2)."""


def load_row(path: str | Path) -> dict:
    """One soak row (``cdc bench service --json``'s output) with the fields combining reads."""
    p = Path(path)
    try:
        row = json.loads(p.read_text())
    except FileNotFoundError:
        raise SoakFileError(f"--combine: {p}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SoakFileError(f"--combine: {p}: not JSON ({e.__class__.__name__})") from None
    if not isinstance(row, dict):
        raise SoakFileError(f"--combine: {p}: not a soak row (a JSON object from cdc bench service --json)")
    for key in (*SAME, "seed", "tnct", "steps_meeting_deadlines", "messages_lost_unmodelled"):
        if key not in row:
            raise SoakFileError(f"--combine: {p}: no field '{key}' (not a soak row of this version)")
    batch = (row.get("ul_attempts_per_step") or {}).get("batch_tnct")
    if batch is None:
        raise SoakFileError(f"--combine: {p}: no 'ul_attempts_per_step.batch_tnct' (run without --no-batch-ul)")
    return row


def combine(rows: list[dict], names: list[str] | None = None) -> dict:
    """The seeds' service TNCTs against batch mode's at the same seeds (see the module)."""
    names = names or [f"row {i}" for i in range(len(rows))]
    if len(rows) < 2:
        raise SoakFileError(f"--combine: needs at least two soak rows, got {len(rows)}")
    first, seen = rows[0], {}
    for row, name in zip(rows, names):
        for key in SAME:
            if row[key] != first[key]:
                raise SoakFileError(f"--combine: {name}: {key} {row[key]!r} differs from {names[0]}'s {first[key]!r}")
        s = int(row["seed"])
        if s in seen:
            raise SoakFileError(f"--combine: {name}: seed {s} is {seen[s]}'s too")
        seen[s] = name
    rows = sorted(rows, key=lambda r: int(r["seed"]))
    service = [int(r["tnct"]) for r in rows]
    batch = [int(r["ul_attempts_per_step"]["batch_tnct"]) for r in rows]
    ms, hs = mean_ci95(service)
    mb, hb = mean_ci95(batch)
    d = paired_diff(service, batch)
    per_seed = [{"seed": int(r["seed"]), "tnct": int(r["tnct"]), "batch_tnct": b,
                 "steps_meeting_deadlines": r["steps_meeting_deadlines"],
                 "messages_lost_unmodelled": r["messages_lost_unmodelled"],
                 "faithful": r.get("timing_faithful"), "time_dilation": r.get("time_dilation"),
                 "wall_s": r.get("wall_s")} for r, b in zip(rows, batch)]
    return {**{k: first[k] for k in SAME}, "seeds": [p["seed"] for p in per_seed],
            "service": {"mean": round(ms, 1), "ci95": round(hs, 1)},
            "batch": {"mean": round(mb, 1), "ci95": round(hb, 1)},
            "paired": {"mean": round(d["mean"], 2), "ci95": round(d["ci95"], 2), "above": d["won"],
                       "equal": d["tied"], "below": d["lost"]},
            "inside": bool(mb - hb <= ms <= mb + hb),
            "steps_meeting_deadlines_min": min(p["steps_meeting_deadlines"] for p in per_seed),
            "messages_lost_unmodelled": sum(int(p["messages_lost_unmodelled"]) for p in per_seed),
            "all_faithful": all(p["faithful"] is True for p in per_seed),
            "per_seed": per_seed}


def combine_files(paths: list[str]) -> dict:
    return combine([load_row(p) for p in paths], [str(p) for p in paths])
