"""The web app: a viser server, the simulation thread and a render thread.

Three threads, none waiting on another:

- the loop thread (`SimLoop`) steps the simulation at real time x speed or flat out, once the
  controller's kernels are compiled (or loaded from numba's cache) by a thread of their own, so that
  the page is up at once on a first launch;
- the render thread reads the latest snapshot ~15 times a second and updates the scene handles
  in one `server.atomic()` block, the status panel 4 times a second, the plots twice a second
  and the GP picture every 2 s;
- viser's own threads run the GUI callbacks, which only `post()` commands to the simulation.

Snapshots and commands are the only way between the simulation and the viewer (`snapshot()`,
`post()`): nothing here reads or writes the simulation's attributes. Errors of the viewer's own
threads are counted in the run's faults by `fault` commands.
"""

from __future__ import annotations

import contextlib
import io
import ipaddress
import socket
import sys
import threading
import time
import traceback

import viser

from ..control import warm_up
from ..sim.config import SimConfig
from ..sim.loop import SimLoop
from ..sim.simulation import Simulation
from ..sim.snapshot import Snapshot
from ..threads import limit_blas_threads
from ._camera import Cameras
from ._gui import ControlPanel
from ._scene import SceneLayers
from ._views import RateMeter

RENDER_HZ = 15.0
STATUS_PERIOD = 0.25
PLOT_PERIOD = 0.5
HEATMAP_PERIOD = 2.0


def show_error(server: viser.ViserServer | None, message: str, client: viser.ClientHandle | None = None) -> None:
    """A red notification with `message` to `client`, or to every client of `server`; never raises."""
    if server is None:
        return
    for c in [client] if client is not None else list(server.get_clients().values()):
        try:
            c.add_notification("Error", message, color="red", auto_close_seconds=8.0)
        except Exception:
            pass


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and localhost: reachable from this machine only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class ServedApp:
    """What the live app and the replay share: a viser server on (host, port), its URL, `with`.

    Subclasses set `host`, `_port` (`_check_port`) and `server` (None until `start`), and define
    `start` and `stop`."""

    host: str
    _port: int
    server: viser.ViserServer | None

    def _check_port(self, host: str, port) -> None:
        self.host, self._port = host, check_port_number(port)

    @property
    def port(self) -> int:
        return self.server.get_port() if self.server is not None else self._port

    @property
    def url(self) -> str:
        host = self.host
        if host in ("0.0.0.0", "::", ""):
            host = "127.0.0.1"
        elif ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}"

    def _open_server(self, label: str, exposure: str) -> viser.ViserServer:
        """Limit this process's BLAS to one thread (`rhalc_viz.threads`, as `run`, `sweep` and
        `reproduce` do), warn when anyone on the network can `exposure`, and open the server on
        exactly the port asked for (viser would silently take the next)."""
        limit_blas_threads(1)
        if not is_loopback(self.host):
            print(f"warning: serving on {self.host}: anyone who can reach this machine can {exposure}",
                  file=sys.stderr)
        if self._port != 0:
            check_port_free(self.host, self._port)
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: our own line gives the URL
            server = viser.ViserServer(host=self.host, port=self._port, label=label, verbose=False)
        if self._port != 0 and server.get_port() != self._port:  # taken between the check and the bind
            server.stop()
            raise OSError(f"port {self._port} on {self.host} is in use; choose another with --port")
        return server

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


class ViewerApp(ServedApp):
    """The simulation of `sim_config` served at http://host:port, stepped at `speed` x real time.

    `speed` is simulated seconds per wall-clock second; 0 or inf runs as fast as the controller
    allows. Binds 127.0.0.1 unless `host` says otherwise (port 0 picks a free port). With
    `wait_for_browser` the simulation starts when the first tab connects (`started`), so that it is
    seen from its first step; either way not before the controller is compiled (`compiled`).
    """

    def __init__(self, sim_config: SimConfig, host: str = "127.0.0.1", port: int = 8080,
                 speed: float = 1.0, wait_for_browser: bool = False) -> None:
        if not isinstance(sim_config, SimConfig):
            raise TypeError(f"sim_config must be a SimConfig, got {type(sim_config).__name__}")
        self._check_port(host, port)
        self.sim = Simulation(sim_config)
        """The simulation the loop steps; the viewer only calls its `snapshot()` and `post()`."""
        self.loop = SimLoop(self.sim, speed, on_error=self._on_loop_error)
        self.server: viser.ViserServer | None = None
        self.scene: SceneLayers | None = None
        self.panel: ControlPanel | None = None
        self.wait_for_browser = wait_for_browser
        self.started = threading.Event()
        """Set once the loop runs: when `compiled`, and with `wait_for_browser` a tab has connected."""
        self.compiled = threading.Event()
        """Set once the controller's kernels are compiled or loaded (`control.warm_up`), after `start`."""
        self._compiling = threading.Event()  # set when the kernels take long enough to be a compile
        self._browser_seen = False
        self._start_lock = threading.Lock()
        self._stop = threading.Event()
        self._render_thread: threading.Thread | None = None
        self._compile_thread: threading.Thread | None = None
        self._rate: float | None = None
        self.render_errors = 0
        """Errors of the render thread (also counted in the run's faults), to thin their notifications."""
        self.frames = 0
        """Scene updates pushed so far."""

    # ------------------------------------------------------------------ the channel to the simulation

    def snapshot(self) -> Snapshot:
        """The simulation after its latest step."""
        return self.sim.snapshot()

    def post(self, name: str, value=None) -> int:
        """Queue a command for the simulation's next step; returns its id (`Snapshot.applied`)."""
        return self.sim.post(name, value)

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> "ViewerApp":
        """Start the server (`ServedApp._open_server`), build the scene and the panel, then the loop
        and render threads."""
        if self.server is not None:
            raise RuntimeError("ViewerApp.start() called twice")
        self.server = self._open_server("RHALC", "drive the app (there is no login); use --host 127.0.0.1 "
                                                 "to keep it local")
        try:
            self.server.scene.set_up_direction("+z")
            self.scene = SceneLayers(self.server, self.snapshot().car)
            self.cameras = Cameras(self.server, lambda: self.scene.track_points, self.report_error)
            self.cameras.start(self.snapshot().state[:2])
            self.scene.on_track_change = lambda position, look_at: self.cameras.track_changed()
            self.panel = ControlPanel(self)
            self.server.on_client_connect(self._on_connect)
            self.server.on_client_disconnect(self.cameras.on_disconnect)
            with self.server.atomic():
                self.scene.update(self.snapshot())
            self._render_thread = threading.Thread(target=self._render_loop, name="rhalc-render", daemon=True)
            self._render_thread.start()
            self._compile_thread = threading.Thread(target=self._compile, name="rhalc-compile", daemon=True)
            self._compile_thread.start()
        except BaseException:
            self._shutdown_server()
            raise
        return self

    def stop(self) -> None:
        """Stop the loop and render threads (joined), then the server; the port is free afterwards. A
        compile under way is waited for: numba cannot be interrupted, and an interpreter that exits
        in the middle of one hangs."""
        with self._start_lock:  # no loop starts after this
            if self._stop.is_set():
                return
            self._stop.set()
        if self._compile_thread is not None and self._compile_thread.is_alive():
            print("rhalc viewer: waiting for the controller's compile to finish ...", file=sys.stderr, flush=True)
            self._compile_thread.join()
        errors = []
        try:
            self.loop.stop()
        except RuntimeError as exc:
            errors.append(exc)
        if self._render_thread is not None:
            self._render_thread.join(10.0)
            if self._render_thread.is_alive():
                errors.append(RuntimeError("the render thread did not stop within 10 s"))
        self._shutdown_server()
        if errors:
            raise errors[0]

    def _shutdown_server(self) -> None:
        if self.panel is not None:
            self.panel.close()
        if self.server is not None:
            self.server.stop()

    # ------------------------------------------------------------------ clients and errors

    @property
    def compiling(self) -> bool:
        """Whether the controller's kernels are being compiled (not just loaded from the cache): the
        run waits for them, and the status says so."""
        return self._compiling.is_set() and not self.compiled.is_set()

    def _compile(self) -> None:
        """The controller's kernels (`control.warm_up`, saying so on the command line when it compiles),
        then the loop, if nothing else holds it back."""
        def notify(message: str) -> None:
            print(f"rhalc viewer: {message}", file=sys.stderr, flush=True)
            self._compiling.set()

        try:
            warm_up(notify)
        except Exception as exc:  # the controller then falls back on every step, which the status shows
            self.report_error(f"compiling the controller failed: {exc}")
        self.compiled.set()
        self._start_loop()

    def _start_loop(self) -> None:
        """Start the loop once the kernels are compiled and, with `wait_for_browser`, a tab has connected."""
        with self._start_lock:
            ready = self.compiled.is_set() and (self._browser_seen or not self.wait_for_browser)
            if ready and not self.started.is_set() and not self._stop.is_set():
                self.loop.start()
                self.started.set()

    def _on_connect(self, client: viser.ClientHandle) -> None:
        if not self._browser_seen:
            self._browser_seen = True
            if self.wait_for_browser:
                when = "" if self.compiled.is_set() else " once the controller is compiled"
                print(f"rhalc viewer: a browser connected; the run starts{when}", file=sys.stderr, flush=True)
            self._start_loop()

    def report_error(self, message: str, client: viser.ClientHandle | None = None,
                     count: str | None = "callback_errors") -> None:
        """Count an error in the run's faults[count] (a `fault` command, unless None), print it and
        show it to `client` (or every client)."""
        if count is not None:
            self.post("fault", count)
        print(f"rhalc viewer: {message}", file=sys.stderr)
        traceback.print_exc()
        show_error(self.server, message, client)

    def _on_loop_error(self, message: str) -> None:
        self.report_error(f"the simulation paused: {message}", count=None)  # SimLoop counts it

    # ------------------------------------------------------------------ render thread

    def _render_loop(self) -> None:
        period = 1.0 / RENDER_HZ
        last_snap = None
        next_status = next_plots = next_heat = 0.0
        rate = RateMeter()
        while not self._stop.wait(period):
            try:
                now = time.perf_counter()
                snap = self.snapshot()
                if snap is not last_snap:
                    with self.server.atomic():
                        self.scene.update(snap)
                    last_snap = snap
                    self.frames += 1
                self.cameras.follow(snap.state[:2])  # also aims a new tab while paused
                if now >= next_status:
                    next_status = now + STATUS_PERIOD
                    if self.loop.paused or not self.started.is_set():  # keep showing the rate it ran at
                        rate.restart()
                    elif (measured := rate.add(now, self.loop.steps_done)) is not None:
                        self._rate = measured
                    self.panel.sync_from_sim(snap)
                    self.panel.update_status(snap, self._rate)
                if now >= next_plots:
                    next_plots = now + PLOT_PERIOD
                    self.panel.update_plots(snap)
                if now >= next_heat:
                    next_heat = now + HEATMAP_PERIOD
                    self.panel.update_heatmap(snap)
            except Exception as exc:  # a drawing bug must not take the app down
                self.render_errors += 1
                if self.render_errors <= 5 or self.render_errors % 100 == 0:
                    self.report_error(f"render: {type(exc).__name__}: {exc}", count="render_errors")
                time.sleep(0.5)


def check_port_number(port) -> int:
    """The port as an int, or ValueError outside 0..65535 (0 = any free port), the one range of every
    command and of `ViewerApp`."""
    if isinstance(port, bool) or int(port) != port or not 0 <= port < 65536:
        raise ValueError(f"--port must be in 0..65535 (0 = any free port), got {port}")
    return int(port)


def check_port_free(host: str, port: int) -> None:
    """Fail with a clear message when (host, port) is not a port number or cannot be bound (viser
    would silently take the next)."""
    port = check_port_number(port)
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError as exc:
            raise OSError(f"port {port} on {host} is in use or not allowed ({exc.strerror}); "
                          "choose another with --port") from None


def serve(sim_config: SimConfig, host: str = "127.0.0.1", port: int = 8080, speed: float = 1.0,
          start_now: bool = False) -> None:
    """Run the app until Ctrl-C, then stop it cleanly. The run starts when the first browser tab
    connects, or at once with `start_now`."""
    app = ViewerApp(sim_config, host=host, port=port, speed=speed, wait_for_browser=not start_now).start()
    when = "running" if start_now else "waiting for a browser: the run starts when the first tab opens"
    print(f"RHALC viewer at {app.url}  ({when}; Ctrl-C to stop)", flush=True)
    serve_until_interrupted(app)


def serve_until_interrupted(app: ServedApp) -> None:
    """Keep a started app running until Ctrl-C, then stop it."""
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        print("stopping ...", file=sys.stderr)
    finally:
        app.stop()
