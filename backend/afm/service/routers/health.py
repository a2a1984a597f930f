"""``GET /api/health``: is the service up, and is its target?"""

from __future__ import annotations

import time

from fastapi import Request

import afm
from afm.service.deps import SettingsDep
from afm.service.routers import api_router
from afm.service.settings import Settings
from afm_shared.schemas import HealthResponse

router = api_router(prefix="/api", tags=["health"])


def target_health(settings: Settings, target: object | None) -> dict:
    """The target fields of :class:`HealthResponse`.

    Without a target object (``app.state.target`` is None) the loop is
    reported offline with zero counters; a target reports its own through
    ``target.health()`` (a mapping of ``target_online``, ``loop_mode``,
    ``loop_rate_hz``, ``deadline_misses``, ``worst_lateness_s``).
    """
    spec = settings.target_spec
    fields = {"target_kind": spec.kind, "target_address": spec.address, "loop_process": settings.loop_process}
    if settings.loop_process and target is not None:
        fields["target_address"] = target.address
    if target is None:
        return fields | {
            "target_online": False,
            "loop_mode": "offline",
            "loop_rate_hz": 0.0,
            "deadline_misses": 0,
            "worst_lateness_s": 0.0,
        }
    return fields | dict(target.health())


@router.get(
    "/health",
    summary="Service and target status",
    description="Always answers while the service runs; `status` is `degraded` when the target is offline.",
)
async def health(request: Request, settings: SettingsDep) -> HealthResponse:
    t = target_health(settings, request.app.state.target)
    return HealthResponse(
        status="ok" if t["target_online"] else "degraded",
        version=afm.__version__,
        uptime_s=time.monotonic() - request.app.state.started_at,
        **t,
    )
