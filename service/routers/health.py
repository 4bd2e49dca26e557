"""``GET /health``: liveness, and whether the robot is connected."""

from __future__ import annotations

import time

from fastapi import APIRouter, Depends

from service.deps import get_ctx
from service.schemas import HealthDoc, doc

router = APIRouter(tags=["health"])


@router.get("/health", summary="Liveness and robot connection", response_model=None,
            responses={200: doc(HealthDoc)})
async def health(ctx=Depends(get_ctx)) -> dict:
    state = ctx.hal.read()
    age = state.age_s() if state is not None else None
    fresh = age is not None and age <= ctx.settings.stale_s
    return {
        "status": "ok",
        "robot_connected": bool(ctx.hal.connected and fresh),
        "odometry_age_s": round(age, 4) if age is not None else None,
        "hal": ctx.hal.name,
        "hal_error": ctx.hal_error,
        "control_loop": {"alive": ctx.loop.alive, "hz": ctx.loop.hz},
        "active_mission": ctx.missions.active_id,
        "prefix": ctx.keys.prefix,
        "uptime_s": round(time.time() - ctx.started_at, 3),
        "version": "0.1.0",
    }
