"""Logging a tab in as operator: the operator token typed into the page, or a one-time login link.

A fresh tab is a viewer: it sees everything (status, live plots, sweeps
and their CSV, designs) and can Retract, but every control is off until it
logs in. "Log in" reads the token field and clears it at once (viser's text
input has no password mode, so the token is not left on screen or in the
GUI state), has the backend check it, and keeps it in this tab's session
only (the UI process; nothing of it goes back to the page). "Log out"
releases this tab's control, if it holds it, and forgets the token.
"""

from __future__ import annotations

import html

import viser

from .. import display as d
from ..backend_client import BackendError
from ..tab import Tab


class LoginPanel:
    def __init__(self, tab: Tab):
        self._tab = tab
        gui = tab.gui
        self._state = gui.add_html("")
        self._token = gui.add_text("Operator token", "", hint="the operator token (DATA_DIR/operator-token)")
        # how much of a token this server holds (its length, never the token): a typed value travels from the
        # browser on its own throttled sender, so the operator, and a test, sees it arrived before "Log in"
        self._typed = gui.add_html("")
        self._token.on_update(lambda _: self._show_typed())
        self._login = gui.add_button("Log in", icon=viser.Icon.LOGIN, hint="operate the instrument from this tab")
        self._logout = gui.add_button("Log out", icon=viser.Icon.LOGOUT, visible=False)
        self._login.on_click(lambda _: self._submit())
        self._logout.on_click(lambda _: tab.control("Log out", self.log_out))
        self._busy = False
        self._problem: str | None = None  # the last refused login, shown until one succeeds (a notification passes)

    def refuse(self, message: str) -> None:
        """A login this tab asked for was refused: say so in a notification and, until a login succeeds, here."""
        self._problem = message
        self._tab.error(message)
        self.refresh()

    def _submit(self) -> None:
        token = self._token.value.strip()
        self._token.value = ""  # off the screen and out of the GUI state at once
        self._show_typed()
        if not token:
            self.refuse("Log in: type the operator token first.")
            return
        self._busy = True
        self._tab.background("Log in", lambda: self.log_in(token))

    async def log_in(self, token: str, *, via: str = "the operator token") -> None:
        """Check ``token`` with the backend; on success this tab operates (on the UI's loop)."""
        session = self._tab.session
        try:
            await self._tab.backend.verify_token(session, token)
        except BackendError as exc:
            if exc.status in (401, 403):
                self.refuse("Log in: the backend refused this operator token. This tab stays a viewer.")
                return
            raise BackendError(f"the token could not be checked: {exc}", exc.status) from None
        finally:
            self._busy = False
            self.refresh()
        session.token = token
        self._problem = None
        self._tab.notify("Logged in", f"This tab may operate ({via}). Take control to start.", "green", 5.0)
        self.refresh()

    async def log_out(self) -> None:
        session = self._tab.session
        try:
            if self._tab.model.lease_holder == session.name:
                info = await self._tab.backend.release_control(session)
                self._tab.model.set_lease_holder(info.holder)
        finally:
            session.log_out()
            self.refresh()
        self._tab.notify("Logged out", "This tab watches only (Retract still works).", "gray", 4.0)

    def _show_typed(self) -> None:
        n = len(self._token.value.strip())
        self._typed.content = (
            f'<div data-testid="token-typed" data-chars="{n}" style="font-size:0.85em">{n} characters typed</div>'
            if n
            else ""
        )

    def refresh(self) -> None:
        logged_in = self._tab.session.logged_in
        self._typed.visible = not logged_in
        self._token.visible = not logged_in
        self._login.visible = not logged_in
        self._login.disabled = self._busy
        self._logout.visible = logged_in
        if logged_in:
            text, colour = "Logged in: this tab may operate.", d.GREEN
        else:
            text, colour = "Viewer: log in with the operator token to operate (Retract needs no login).", d.GREY
        problem = (
            f'<div style="color:{d.RED}">{html.escape(self._problem)}</div>'
            if self._problem is not None and not logged_in
            else ""
        )
        self._state.content = (
            f'<div data-testid="login" data-in="{int(logged_in)}" style="color:{colour};font-size:0.9em">'
            f"{html.escape(text)}{problem}</div>"
        )


def add_login_panel(tab: Tab) -> LoginPanel:
    return LoginPanel(tab)
