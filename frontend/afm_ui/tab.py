"""One browser tab: its own operator name, its own notifications, the shared model.

Each tab is its own backend client as far as the control lease goes (its
``X-AFM-Client`` name), so two tabs of the same UI are two operators: one
holds control, the other watches. A tab starts as a viewer: it operates
only once it logged in with the operator token, which its
:class:`~afm_ui.backend_client.Session` keeps (in the UI process, never in
the page). Panels receive the :class:`Tab` they
belong to explicitly; nothing in the UI is global.
"""

from __future__ import annotations

import re
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

import viser

from .backend_client import BackendClient, Session
from .commands import Commands
from .state import Availability, LoopModel, availability

_NAME_CHARS = re.compile(r"[^A-Za-z0-9._@:+-]")


def tab_name(host: str, port: int, client_id: int) -> str:
    """The tab's ``X-AFM-Client``: ``ui-<host>:<port>-tab-<id>`` (unique across UIs of a host).

    >>> tab_name("lab pc", 8080, 3)
    'ui-lab-pc:8080-tab-3'
    """
    host = _NAME_CHARS.sub("-", host).strip("-") or "host"
    suffix = f":{port}-tab-{client_id}"
    return "ui-" + host[: 64 - 3 - len(suffix)] + suffix


@dataclass
class Tab:
    """What a panel of one tab needs: the tab's client and name, the shared model, backend and commands."""

    client: viser.ClientHandle
    session: Session
    model: LoopModel
    backend: BackendClient
    commands: Commands

    @property
    def name(self) -> str:
        return self.session.name

    @property
    def gui(self) -> viser.GuiApi:
        return self.client.gui

    def availability(self) -> Availability:
        return availability(
            self.model.state, self.name, has_token=self.session.logged_in, connected=self.model.connection.connected
        )

    def notify(self, title: str, body: str, color: str | None = None, auto_close_s: float | None = 6.0) -> None:
        self.client.add_notification(title, body, color=color, auto_close_seconds=auto_close_s)  # type: ignore[arg-type]

    def error(self, message: str) -> None:
        """A refused or failed action: stays until read (an operator may be looking at the tip)."""
        self.notify("Not done", message, color="red", auto_close_s=15.0)

    def control(self, label: str, work: Callable[[], Awaitable[object]]) -> None:
        """Queue a control command of this tab (from a viser callback)."""
        self.commands.control(label, work, self.error)

    def urgent(self, label: str, work: Callable[[], Awaitable[object]]) -> None:
        """Start at once, ahead of the queue (retract)."""
        self.commands.now(label, work, self.error)

    def background(self, label: str, work: Callable[[], Awaitable[object]]) -> None:
        """Work that commands nothing (a download, following a job): started at once, errors shown."""
        self.commands.now(label, work, self.error)
