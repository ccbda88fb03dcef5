"""The panel shell: the bus into the store, the store out over HTTP, telemetry mirrored.

It subscribes to what the page shows (heartbeats and liveliness through
``handover.shared.health.HealthMonitor``, grasp estimates, the tasker's state, the robot's state, trial
records, controls) and feeds :class:`~handover.services.panel.store.PanelStore`; it serves
:func:`~handover.services.panel.app.create_app` with uvicorn on ``panel.host:panel.port`` (127.0.0.1
unless configured).

Why uvicorn runs on a thread. ``handover.shared.runtime`` owns SIGTERM/SIGINT for every service (a
wakeup pipe that sets the stop event). uvicorn installs its own handlers only when it runs on
the main thread, so on a worker thread it leaves ours alone; the main loop waits for the stop
event and then asks uvicorn to exit, with a short graceful timeout so open event streams do not
hold the process past the 2 s every service stops within.

Why the panel mirrors the robot and the operator into telemetry. It already hears RobotState and
TaskerState for the page, so with telemetry on it draws the robot from its URDF at the state's
joints and logs each operator change: the recording shows them whatever the other services log.

Time. The controls the panel sends, and the page's "now", are stamped on the service's clock
(``ctx.clock``, handover.shared.clock), the one time base of the run, so the page's timeline, the
"sent at" of a control and rerun's ``stamp`` axis show the same instants; the page writes them in
UTC with milliseconds and the zone named, not in the browser's zone, so they read the same
wherever the page is opened.

Token. ``panel.token`` when set; else one is generated for the run and written to
``panel.token_file`` (default ``<cache_dir>/runs/panel-<cell>.token``, mode 600), since the
person at the page needs it to press a button. Only its first characters and the file's path are
printed and logged (``auth.announce``): the whole token never appears in start-up output.

Trials. The shell opens the SQLite ledger (``ledger.open_ledger``; in memory, said in the
heartbeat, when the file cannot be used) and hands it to the store, which loads it: a restarted
panel shows the same Table I. Records are taken only from the tasker's ``trial`` topic, through
the store's intake (``intake.py``: validation, announcement, rate and total caps, counted), and
from the tasker's ``tasker/trials`` backlog, asked at start and every ``panel.catch_up_s``: a
record put while this panel was down reaches it there.
"""

from __future__ import annotations

import logging
import threading

import uvicorn

from handover.services.panel.app import create_app
from handover.services.panel.auth import announce, new_token, store_token
from handover.services.panel.ledger import open_ledger, runs_dir
from handover.services.panel.outbox import BusOutbox
from handover.services.panel.store import PanelStore
from handover.shared import topics
from handover.shared.bus import BusError
from handover.shared.codec import DecodeError
from handover.shared.health import HealthMonitor
from handover.shared.messages import TrialsQuery
from handover.shared.runtime import ServiceContext, service_main
from handover.shared.telemetry import open_telemetry

NAME = "panel"
log = logging.getLogger("handover.panel")


def wire(bus, store: PanelStore) -> None:
    """Feed ``store`` from ``bus``. Trial records come in on the tasker's ``trial`` topic only,
    and the trials they name are announced on the tasker's ``tasker/state``: this is the one
    way a record reaches the store (the API tests wire their store the same way)."""
    bus.subscribe(topics.STATUS, store.on_status)
    bus.watch_alive(store.on_alive)
    bus.subscribe(topics.GRASP, store.on_grasp)
    bus.subscribe(topics.TASKER_STATE, store.on_tasker)
    bus.subscribe(topics.ROBOT_STATE, store.on_robot)
    bus.subscribe(topics.TRIAL, store.on_trial)
    bus.subscribe(topics.CONTROL, store.on_control)


def setup(ctx: ServiceContext):
    cfg = ctx.settings.panel
    telemetry = open_telemetry(ctx.settings, NAME)
    telemetry.robot_model()
    health = HealthMonitor(ctx.bus)
    ledger = open_ledger(ctx.settings)
    store = PanelStore(ctx.settings, health, telemetry, ledger=ledger, clock=ctx.clock.now_ns)
    if ledger.persistent:
        log.info("trials kept in %s (%d loaded)", ledger.path, len(store.trials().trials))
    wire(ctx.bus, store)

    token, path, problem = cfg.token, None, None
    generated = not token
    if generated:
        token = new_token()
        path = cfg.token_file or runs_dir(ctx.settings) / f"panel-{ctx.settings.cell}.token"
        try:
            store_token(token, path)
        except OSError as exc:
            problem = f"{type(exc).__name__}: {exc}"
    line = announce(token, generated, path, problem)
    print(line, flush=True)
    if generated:
        log.warning("%s", line)
    shutdown = threading.Event()
    app = create_app(store, BusOutbox(ctx.bus, health), token, shutdown, clock=ctx.clock.now_ns)  # controls in the run's time base
    server = uvicorn.Server(uvicorn.Config(
        app, host=cfg.host, port=cfg.port, log_level="warning", access_log=False, lifespan="off",
        timeout_graceful_shutdown=1, timeout_keep_alive=5,
    ))
    state = {"error": None}

    def serve() -> None:
        try:
            server.run()
        except BaseException as exc:  # e.g. the port is taken: say so in the heartbeat, stay alive
            state["error"] = f"{type(exc).__name__}: {exc}"
        if not ctx.stop.is_set() and not server.started:
            ctx.state = f"http failed: {state['error'] or 'could not bind'} on {cfg.host}:{cfg.port}"
            ctx.bus.counters.last_error = ctx.state
            log.error("%s", ctx.state)

    web = threading.Thread(target=serve, name="panel-http", daemon=True)
    ctx.detail_fn = lambda: {
        "url": f"http://{cfg.host}:{cfg.port}/",
        "http": "up" if server.started else "down",
        "version": store.version,
        "trials": store.trials_version,
        "trials_db": ledger.path if ledger.problem is None else f"memory ({ledger.problem})"[:200],
        "trials_refused": sum(v for k, v in store.intake.refused.items() if k != "duplicate"),
        "telemetry": ctx.settings.telemetry.sink,
    }

    def catch_up() -> None:
        """The tasker's latest records, for the ones this panel missed (down when they were put)."""
        try:
            reply = ctx.bus.query(topics.TRIALS, TrialsQuery(stamp_ns=ctx.clock.now_ns(), cell=ctx.settings.cell), timeout=2.0)
        except BusError as exc:  # no tasker yet, or it is restarting: the next round asks again
            log.debug("no trial backlog: %s", exc)
            return
        except DecodeError as exc:  # a reply that is no TrialBacklog: counted, and asked again later
            ctx.bus.counters.error("TrialBacklog", f"{exc}", decode_error=True)
            return
        except Exception as exc:  # the session closing under a query at shutdown, say
            if not ctx.stop.is_set():
                ctx.bus.counters.error("trial backlog", f"{type(exc).__name__}: {exc}", decode_error=False)
            return
        added = store.catch_up(reply.records)
        if added:
            log.info("took %d trial record(s) this panel had missed, from the tasker's backlog", added)

    def catching_up() -> None:
        catch_up()
        while not ctx.stop.wait(cfg.catch_up_s):
            catch_up()

    def loop() -> None:
        web.start()
        log.info("panel on http://%s:%d/ (cell %s)", cfg.host, cfg.port, ctx.settings.cell)
        if cfg.catch_up_s > 0:  # on its own thread: a query may wait, the stop may not
            threading.Thread(target=catching_up, name="panel-catch-up", daemon=True).start()
        ctx.stop.wait()
        shutdown.set()
        server.should_exit = True
        web.join(timeout=1.5)
        telemetry.close()
        ledger.close()

    return loop


def main(argv: list[str] | None = None) -> int:
    return service_main(NAME, setup, argv)
