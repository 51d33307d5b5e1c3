"""UL attempts per step of a service run beside batch mode's at the same settings (the soak
bench's check that the service path sends what the batch model sends)."""
from __future__ import annotations

import dataclasses


def ul_beside_batch(cfg, service_summary: dict) -> dict:
    """Run batch mode with ``cfg``'s settings (same map, agents, seed, controller, channel, steps
    as the service run actually made) and put the two UL attempt rates side by side."""
    from services.runner.batch import run_batch

    steps = int(service_summary["steps"])
    b = run_batch(dataclasses.replace(cfg, mode="batch", steps=steps, record=None, time_dilation=None).validate())
    ul_s = (service_summary["packets"].get("ul") or {}).get("attempted", service_summary["packets"]["attempted"])
    ul_b = (b["packets"].get("ul") or {}).get("attempted", b["packets"]["attempted"])
    per_s, per_b = ul_s / max(steps, 1), ul_b / max(int(b["steps"]), 1)
    return {"service": round(per_s, 3), "batch": round(per_b, 3), "steps": steps,
            "ratio": round(per_s / per_b, 4) if per_b else None, "batch_tnct": b["tnct"]}
