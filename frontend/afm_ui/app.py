"""The operator UI process: a viser server wired to the backend.

Threads, as VISER-NOTES recommends: ``asyncio.run(serve_ui(...))`` owns
the backend client (REST and the telemetry WebSocket), the loop model, the
command queue and the render loop; viser serves the browser from its own
thread and runs widget callbacks in its thread pool, and those callbacks
only hand work to the asyncio loop (:mod:`afm_ui.commands`).

Each browser tab gets its own GUI (``client.gui``): its own operator name
for the control lease, its own login (a tab is a viewer until it logs in
with the operator token), its own enabled/disabled controls, notifications
and downloads. The 3D probe is the server's, the same for every tab.

Every HTTP request and WebSocket handshake passes :mod:`afm_ui.http_guard`
(Host allow-list, Origin check, frame protection, one-time login links).
The operator token the UI may read at start (``config.token``) serves only
to log in the tab that opens a one-time login link; tabs never share it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import viser

from afm_shared.schemas import EventMsg, StateMsg, TelemetryFrame, TelemetryHello

from .backend_client import BackendClient, BackendError, Session, stream_telemetry
from .commands import Commands
from .http_guard import Guard, LoginLinks, default_allowed_hosts, guarded_serve, handshake_request
from .panels.commissioning import CommissioningPanel, add_commissioning_panel
from .panels.controls import ControlsPanel, add_controls_panel, add_retract_button
from .panels.designs import DesignsPanel, add_designs_panel
from .panels.live_plots import LivePlots, add_live_plots
from .panels.login import LoginPanel, add_login_panel
from .panels.probe_scene import SceneToggle, add_scene_toggle, configure_scene
from .panels.status import StatusPanel, add_status_panel
from .panels.sweeps import SweepsPanel, add_force_curve, add_sweeps_panel
from .state import LiveView, LoopModel, SampleRows, notification_for
from .tab import Tab, tab_name

log = logging.getLogger(__name__)


class UIError(Exception):
    """The UI cannot start as asked (the message says why)."""


@dataclass(frozen=True)
class UIConfig:
    backend_url: str = "http://127.0.0.1:8000"
    host: str = "127.0.0.1"
    port: int = 8080
    token: str | None = None  # only to redeem one-time login links (login_links)
    allowed_hosts: tuple[str, ...] = ()  # Host names besides loopback and --host (``name`` or ``name:port``)
    login_links: bool = False  # issue one-time login links (needs ``token``)
    telemetry_rate_hz: float = 1000.0
    window_s: float = 10.0
    render_hz: float = 30.0
    readout_hz: float = 5.0
    plot_points: int = 800  # per chart: a min/max pair per 1-2 pixel columns of the charts column
    lists_period_s: float = 5.0
    hostname: str = field(default_factory=socket.gethostname)


@dataclass
class TabPanels:
    """A tab and its panels, refreshed by the render loop."""

    tab: Tab
    status: StatusPanel
    login: LoginPanel
    controls: ControlsPanel
    plots: LivePlots
    sweeps: SweepsPanel
    designs: DesignsPanel
    commissioning: CommissioningPanel
    scene: SceneToggle


#: width of the charts column (px): the science gets the main area, the 3D view what is left; the operator
#: drags the divider or minimises the column (viser's dock), e.g. to enlarge the scene
CHARTS_WIDTH_PX = 760


def build_tab(tab: Tab) -> TabPanels:
    """The layout of one tab.

    Left, the control panel: status and Retract on top, then Live (controls,
    and the switch that shows the 3D view of the probe between the two
    columns) / Sweeps / Designs / Commissioning. Right, the charts column: position,
    Delta-f, voltage and Delta-f(z), one below the other. viser stacks its
    notifications at the top left, right of a left-docked column: over the
    scene or the charts, never over a control an operator must reach.
    """
    gui = tab.gui
    gui.configure_theme(control_width="large", show_logo=False, show_share_button=False, brand_color=(28, 126, 214))
    gui.main_panel.dock_left()
    status = add_status_panel(tab)
    login = add_login_panel(tab)
    add_retract_button(tab)
    charts = gui.add_panel()
    with charts.add_tab("Charts", viser.Icon.CHART_LINE):
        plots = add_live_plots(tab)
        curve = add_force_curve(tab)
    charts.dock_right()
    charts.set_width(CHARTS_WIDTH_PX)
    tabs = gui.add_tab_group()
    with tabs.add_tab("Live", viser.Icon.ADJUSTMENTS):
        controls = add_controls_panel(tab)
        scene = add_scene_toggle(tab)
    with tabs.add_tab("Sweeps", viser.Icon.WAVE_SINE):
        sweeps = add_sweeps_panel(tab, curve)
    with tabs.add_tab("Designs", viser.Icon.CPU):
        designs = add_designs_panel(tab)
    with tabs.add_tab("Commissioning", viser.Icon.MICROSCOPE):
        commissioning = add_commissioning_panel(tab, designs)
    return TabPanels(tab, status, login, controls, plots, sweeps, designs, commissioning, scene)


class OperatorUI:
    """Everything of one UI process once started; see :func:`serve_ui`."""

    def __init__(
        self,
        config: UIConfig,
        server: viser.ViserServer,
        backend: BackendClient,
        loop: asyncio.AbstractEventLoop,
        guard: Guard | None = None,
    ):
        self.config = config
        self.guard = guard
        self.server = server
        self.backend = backend
        self.loop = loop
        #: how often the tab holding control renews its lease: a third of the lease, once the backend said its length
        self._lease_renewal_s = 5.0
        self.model = LoopModel(config.window_s, config.telemetry_rate_hz)
        self.commands = Commands(loop)
        configure_scene(server)
        self.tabs: dict[int, TabPanels] = {}  # touched on the loop only
        self._lists_due = asyncio.Event()
        self._was_connected = False
        self.renders = 0
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)

    # --- viser threads ---
    def _on_connect(self, client: viser.ClientHandle) -> None:
        name = tab_name(self.config.hostname, self.config.port, client.client_id)
        tab = Tab(client, Session(name), self.model, self.backend, self.commands)
        panels = build_tab(tab)
        self.loop.call_soon_threadsafe(self._add_tab, client.client_id, panels)
        self._login_by_link(client, panels)

    def _login_by_link(self, client: viser.ClientHandle, panels: TabPanels) -> None:
        """Log the tab in if its handshake carried the binding of a one-time link no tab used yet."""
        guard, token = self.guard, self.config.token
        if guard is None or guard.links is None or token is None:
            return
        binding = guard.binding_of(handshake_request(self.server, client.client_id))
        if binding is None:
            return
        if binding != "used" and guard.links.claim(binding):
            panels.tab.background("Log in", lambda: panels.login.log_in(token, via="the one-time login link"))
        elif binding == "used":  # on the loop, like every other change of a tab's panels
            self.loop.call_soon_threadsafe(
                panels.login.refuse,
                "Log in: this login link was already used (it works once). Log in with the operator token.",
            )

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        self.loop.call_soon_threadsafe(self._drop_tab, client.client_id)

    # --- the loop ---
    def _add_tab(self, client_id: int, panels: TabPanels) -> None:
        self.tabs[client_id] = panels
        log.info("tab %s opened (%d open)", panels.tab.name, len(self.tabs))
        self._refresh_tab(panels, self.model.live_view(self.config.plot_points), full=True)
        self._lists_due.set()
        panels.tab.background("Identification", panels.commissioning.show_initial)

    def _drop_tab(self, client_id: int) -> None:
        panels = self.tabs.pop(client_id, None)
        if panels is not None:
            log.info("tab %s closed (%d open)", panels.tab.name, len(self.tabs))
        if panels is not None and self.model.lease_holder == panels.tab.name:
            # a closed tab must not keep the instrument locked for the lease's remaining time
            self.commands.now("Release control", lambda: self.backend.release_control(panels.tab.session), log.warning)

    def on_message(self, msg: TelemetryHello | TelemetryFrame | SampleRows | StateMsg | EventMsg) -> None:
        """Telemetry sink: feed the model; events become notifications in every tab."""
        if isinstance(msg, SampleRows | TelemetryFrame):
            self.model.on_frame(msg)
        elif isinstance(msg, StateMsg):
            self.model.on_state(msg)
        elif isinstance(msg, TelemetryHello):
            lost = self._was_connected and not self.model.connection.connected
            self.model.on_hello(msg)
            if lost:
                self._notify_all("Backend reconnected", f"Telemetry at {msg.rate_hz:g} samples/s.", "green", 4.0)
            self._was_connected = True
            self._lists_due.set()
        elif isinstance(msg, EventMsg):
            self.model.on_event(msg)
            note = notification_for(msg)
            if note is not None:
                title, body, colour = note
                self._notify_all(
                    title, body, colour, None if msg.kind in ("fault", "limit_hit", "storage_fault") else 6.0
                )
            if msg.kind in ("sweep_started", "sweep_done", "design_loaded", "job_progress", "storage_fault"):
                self._lists_due.set()
            if msg.kind in ("identification", "identification_done", "identification_failed"):
                for panels in self.tabs.values():  # every tab shows the run, whoever started it
                    panels.tab.background("Identification", panels.commissioning.show_initial)
            if msg.kind == "sweep_done":  # the backend commits the sweep's last block just after
                sweep_id = msg.detail.get("sweep_id")
                if isinstance(sweep_id, str):
                    for panels in self.tabs.values():
                        panels.sweeps.sweep_finished(sweep_id)
                self.loop.call_later(1.5, self._lists_due.set)

    def on_disconnected(self, reason: str, attempts: int, retry_in_s: float) -> None:
        first = self.model.connection.connected or attempts == 1
        self.model.on_disconnected(reason, attempts, retry_in_s)
        if first and self._was_connected:
            self._notify_all("Backend lost", f"{reason}. Reconnecting by itself.", "red", 8.0)
        for panels in self.tabs.values():
            panels.status.refresh()  # at once: the operator must not wait for the next tick

    def _notify_all(self, title: str, body: str, colour: str, auto_close_s: float | None) -> None:
        for panels in list(self.tabs.values()):
            panels.tab.notify(title, body, colour, auto_close_s)

    @staticmethod
    def _refresh_tab(panels: TabPanels, view: LiveView, *, full: bool) -> None:
        """The plots always; with ``full`` also the texts and the enabled states."""
        panels.plots.refresh(view)
        if full:
            panels.status.refresh()
            panels.login.refresh()
            panels.controls.refresh()
            panels.sweeps.refresh()
            panels.designs.refresh()
            panels.commissioning.refresh()

    async def render(self) -> None:
        """Push plots and the scene at ``render_hz``; text and enabled states at ``readout_hz`` (readable digits)."""
        period = 1.0 / self.config.render_hz
        every = max(1, round(self.config.render_hz / self.config.readout_hz))
        next_t = time.monotonic()
        report_t, report_renders, report_frames = next_t, 0, 0
        while True:
            if next_t - report_t >= 30.0:  # one line per half minute: is the UI keeping up?
                span = next_t - report_t
                log.info(
                    "render %.1f Hz, telemetry %.1f frames/s, %d tab(s)",
                    (self.renders - report_renders) / span,
                    (self.model.frames - report_frames) / span,
                    len(self.tabs),
                )
                report_t, report_renders, report_frames = next_t, self.renders, self.model.frames
            next_t += period
            tabs = list(self.tabs.values())
            if tabs:
                view = self.model.live_view(self.config.plot_points)
                full = self.renders % every == 0
                with self.server.atomic():  # plots and probe land in the browser in one frame
                    now = time.monotonic()
                    for panels in tabs:
                        self._refresh_tab(panels, view, full=full)
                        panels.scene.refresh(self.model, now)
                self.renders += 1
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
            if next_t < time.monotonic() - 1.0:
                next_t = time.monotonic()  # fell far behind (a stall): do not try to catch up

    async def keep_leases(self) -> None:
        """Renew the lease of the tab holding control (it lapses after its duration without requests).

        The renewal is queued like the tabs' own commands: after a "Release control" already queued, it
        finds the tab without its lease and does nothing (sent beside the release, it took the lease again).
        """
        while True:
            await asyncio.sleep(self._lease_renewal_s)
            holder = self.model.lease_holder
            for panels in list(self.tabs.values()):
                if panels.tab.name == holder and panels.tab.session.logged_in:
                    self.commands.control(
                        "Renew control", lambda s=panels.tab.session: self._renew(s),
                        lambda msg, who=holder: log.warning("lease renewal of %s: %s", who, msg),
                    )  # fmt: skip

    async def _renew(self, session: Session) -> None:
        if session.lease_id is None or not session.logged_in or self.model.lease_holder != session.name:
            return  # released (or taken away) since the renewal was queued
        info = await self.backend.take_control(session)
        self._lease_renewal_s = max(1.0, info.duration_s / 3)  # a third of the lease the backend granted

    async def refresh_lists(self) -> None:
        """Recorded sweeps, stored designs and what the loop runs on: on demand and every few seconds.

        On demand: events that change the lists, a new tab, a reconnected telemetry stream.
        """
        while True:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._lists_due.wait(), self.config.lists_period_s)
            self._lists_due.clear()
            if not self.tabs:
                continue
            try:
                sweeps, designs, health = await asyncio.gather(
                    self.backend.sweeps(), self.backend.designs(), self.backend.health()
                )
            except BackendError as exc:
                log.info("lists not refreshed: %s", exc)
                continue
            self.model.health = health  # a loop process started again may have moved to another port
            for panels in list(self.tabs.values()):
                panels.sweeps.set_sweeps(sweeps)
                panels.designs.set_designs(designs)
                if panels.designs.shown is None:
                    panels.tab.background("Show design", panels.designs.show_initial)

    def login_link(self) -> str | None:
        """A new one-time login link (``http://127.0.0.1:PORT/?login=NONCE``), or None without login links."""
        if self.guard is None or self.guard.links is None:
            return None
        host = self.config.host
        if host in ("0.0.0.0", "::", ""):
            host = "127.0.0.1"
        elif ":" in host and not host.startswith("["):
            host = f"[{host}]"
        return f"http://{host}:{self.config.port}/?login={self.guard.links.issue()}"

    async def run(self, stop: asyncio.Event) -> None:
        tasks = [
            asyncio.create_task(stream_telemetry(self.backend.telemetry_url, self.config.telemetry_rate_hz, self)),
            asyncio.create_task(self.commands.run()),
            asyncio.create_task(self.render()),
            asyncio.create_task(self.keep_leases()),
            asyncio.create_task(self.refresh_lists()),
        ]
        try:
            await stop.wait()
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            await self.commands.aclose()


def make_guard(config: UIConfig) -> Guard:
    links = LoginLinks() if config.login_links and config.token is not None else None
    return Guard(default_allowed_hosts(config.host, config.port, config.allowed_hosts), config.port, links)


def start_viser(config: UIConfig, guard: Guard | None = None) -> viser.ViserServer:
    """The viser server on exactly the asked port, behind ``guard`` (:mod:`afm_ui.http_guard`).

    viser silently takes the next free port when the asked one is busy
    (VISER-NOTES): a UI the operator cannot find is worse than a clear
    error, so a different port is one. A viser that no longer takes the
    guard's hooks is refused too: the UI never serves unguarded.
    """
    guard = guard or make_guard(config)
    with guarded_serve(guard):
        server = viser.ViserServer(host=config.host, port=config.port, label="AFM operator", verbose=False)
    if not guard.hooked:
        server.stop()
        raise UIError("this viser version did not take the UI's request checks (afm_ui.http_guard): not serving")
    got = server.get_port()
    if got != config.port:
        server.stop()
        raise UIError(f"port {config.port} is already in use on {config.host} (viser would have taken {got}); "
                      "stop the other program or choose another --port")  # fmt: skip
    return server


async def serve_ui(
    config: UIConfig,
    *,
    on_ready: Callable[[str | None], None] | None = None,
    stop: asyncio.Event | None = None,
) -> None:
    """Run the UI until SIGINT/SIGTERM (or ``stop`` is set).

    ``on_ready`` is called once it serves, with a one-time login link when
    ``config.login_links`` (and a token) asked for one, else None.
    """
    loop = asyncio.get_running_loop()
    stop = stop or asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):  # not in the main thread (tests)
            loop.add_signal_handler(sig, stop.set)
    guard = make_guard(config)
    server = start_viser(config, guard)
    backend = BackendClient(config.backend_url)
    try:
        ui = OperatorUI(config, server, backend, loop, guard)
        if on_ready is not None:
            on_ready(ui.login_link())
        await ui.run(stop)
    finally:
        await backend.aclose()
        server.stop()
