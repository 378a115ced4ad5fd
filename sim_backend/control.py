"""The simulator's control channel: one JSON request runs one of its fault hooks or truth queries
(`stewart sim --control-stdin`, the tests' `call_sim_process`; in-process the same function)."""

from __future__ import annotations

from typing import Any

import numpy as np

CONTROL_CALLS = frozenset({
    "drop_encoder", "freeze_encoder", "encoder_alarm", "stop_heartbeat", "send_emcy", "stick_leg", "cmm_fault",
    "clear_faults", "true_pose", "true_readings", "true_balls", "endpoints", "cmm_measurements", "ipp_fault",
    "ipp_stats", "disconnect_bus", "bus_timing",
})


def control_call(sim: Any, request: dict[str, Any]) -> dict[str, Any]:  # sim: a Simulator
    """Run one control request {"call": NAME, "args": [...], "kwargs": {...}} (fault hooks, truth for tests)."""
    name = request.get("call")
    if name not in CONTROL_CALLS:
        return {"ok": False, "error": f"unknown call {name!r}; allowed: {', '.join(sorted(CONTROL_CALLS))}"}
    try:
        result = getattr(sim, str(name))(*request.get("args", []), **request.get("kwargs", {}))
    except (TypeError, ValueError, KeyError) as exc:
        return {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
    return {"ok": True, "result": _jsonable(result)}


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    return value
