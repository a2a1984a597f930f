"""``/api/events``: the audit log, read-only (faults, safety trips, retracts with their origin, sweeps...).

What the loop reports is logged as it happens (``/ws/telemetry`` streams the
same events live); this is where a client that was not connected, or an
incident review, reads them back, page by page, newest first.
"""

from __future__ import annotations

import asyncio
from dataclasses import asdict
from typing import Annotated

from fastapi import Query, Request, Response

from afm.service.deps import StoreDep
from afm.service.routers import api_router
from afm_shared.schemas import EventEntry, EventPage

router = api_router(prefix="/api/events", tags=["events"])

#: the largest integer SQLite stores (a signed 64-bit value)
SQLITE_INT_MAX = 2**63 - 1


@router.get(
    "",
    response_model=EventPage,
    summary="The audit log, newest first",
    description="At most `limit` events; `before_id` (the previous page's `next_before_id`) continues with older "
    "ones, `kind` keeps one kind (e.g. `fault`).",
)
async def list_events(
    request: Request,
    store: StoreDep,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    # le: SQLite integers are 64-bit; a larger id made the query raise OverflowError (a 500)
    before_id: Annotated[
        int | None, Query(ge=1, le=SQLITE_INT_MAX, description="only events with a smaller id")
    ] = None,
    kind: Annotated[str | None, Query(min_length=1, max_length=64, pattern=r"^[a-z_]+$")] = None,
) -> Response:
    def page() -> bytes:
        records = store.events.page(limit + 1, before_id, kind)  # one more than asked: is there another page?
        more = len(records) > limit
        records = records[:limit]
        return (
            EventPage(
                events=[EventEntry(**asdict(r)) for r in records],
                next_before_id=records[-1].event_id if more else None,
            )
            .model_dump_json()
            .encode()
        )

    # built and encoded on the service's one reads thread, never several at once: clients asking for 1000
    # events each in a loop, each page on a thread of its own, slowed the retract several times over
    body = await asyncio.get_running_loop().run_in_executor(request.app.state.reads, page)
    return Response(body, media_type="application/json")
