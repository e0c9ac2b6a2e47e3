"""The viewer's viser server, started so that only the viewer's own page can connect to it, and so that a failure of
its server thread ends the command instead of leaving it waiting.

Origin rule: the server binds 127.0.0.1, but any web page open in the user's browser can open a WebSocket to
127.0.0.1 (WebSockets are not subject to the same-origin policy), and the scene it is sent is the user's data. So
a WebSocket handshake is accepted only when its `Origin` header is the viewer's own page, `http://127.0.0.1:PORT`
or `http://localhost:PORT` (PORT: the port the server is bound to), or absent (a client that is not a browser:
browsers always send one); every other origin (`http://evil.example`, `null`, `file://`, another port) gets
`403 Forbidden` before anything is sent. viser 1.x has no option for this, so the check wraps the
`process_request` hook that viser passes to `websockets.asyncio.server.serve`, and the server refuses to start
when the wrap did not happen (a viser that starts its server some other way).
"""

from __future__ import annotations

import contextlib
import http
import threading

from imupose.core.errors import InputError

ALLOWED_HOSTS = ("127.0.0.1", "localhost")
START_TIMEOUT_S = 120.0  # the server thread binds within milliseconds; this only guards against a lost signal

def origin_allowed(origins: list[str], port: int) -> bool:
    """Whether a WebSocket handshake carrying these `Origin` header values may connect to the viewer on `port`."""
    if not origins:
        return True  # not a browser (browsers always send Origin on a WebSocket handshake)
    if len(origins) > 1:
        return False
    return origins[0].strip() in {f"http://{h}:{int(port)}" for h in ALLOWED_HOSTS}


def _guard(process_request):
    def guarded(connection, request):
        # Every request with an Origin (a WebSocket handshake always has one from a browser; the page's own
        # scripts carry the viewer's origin), whatever its Upgrade header says.
        origins = request.headers.get_all("Origin")
        port = connection.local_address[1]
        if not origin_allowed(origins, port):
            return connection.respond(http.HTTPStatus.FORBIDDEN,
                                      f"imupose view: origin {origins[0][:100]!r} is not allowed; open "
                                      f"http://127.0.0.1:{port}/ in the browser\n")
        return None if process_request is None else process_request(connection, request)

    return guarded


@contextlib.contextmanager
def _guarded_serve(installed: list):
    """While active, `websockets.asyncio.server.serve` wraps its `process_request` with the origin check."""
    import websockets.asyncio.server as wss

    original = wss.serve

    def serve(*args, process_request=None, **kwargs):
        installed.append(True)
        return original(*args, process_request=_guard(process_request), **kwargs)

    wss.serve = serve
    try:
        yield
    finally:
        if wss.serve is serve:
            wss.serve = original


class ServerFailure:
    """Records an exception raised in the viser server thread (through `threading.excepthook`): while starting,
    in any thread started since (viser's), afterwards in its server thread only."""

    def __init__(self):
        self.error: BaseException | None = None
        self.event = threading.Event()
        self.before = set(threading.enumerate())
        self.threads: set[threading.Thread] | None = None  # None: any thread not in `before`
        self._old = threading.excepthook
        threading.excepthook = self._hook

    def _hook(self, args):
        ours = args.thread not in self.before if self.threads is None else args.thread in self.threads
        if not ours:
            self._old(args)
            return
        if self.error is None:
            self.error = args.exc_value
        self.event.set()

    def close(self):
        if threading.excepthook == self._hook:
            threading.excepthook = self._old


def start(port: int, label: str):
    """A started `viser.ViserServer` on 127.0.0.1:`port` (0: a free port) with the origin check, and its
    `ServerFailure` watcher.

    Raises:
      InputError: the server thread failed while starting (e.g. `--port 65535` when that port is taken:
        viser tries the next port, 65536), naming --port and the error.
    """
    import viser

    failure = ServerFailure()
    box: dict = {}
    installed: list = []
    done = threading.Event()

    def build():
        try:
            with _guarded_serve(installed):
                box["server"] = viser.ViserServer(host="127.0.0.1", port=int(port), label=label, verbose=False)
        except BaseException as e:  # noqa: BLE001 - handed to the main thread
            box["error"] = e
        finally:
            done.set()

    threading.Thread(target=build, name="imupose-view-start", daemon=True).start()
    waited = 0.0
    while not done.wait(0.05) and not failure.event.is_set() and waited < START_TIMEOUT_S:
        waited += 0.05
    if not done.is_set() or "error" in box:
        failure.close()
    where = f"--port {port}" if int(port) else "the viewer"
    if not done.is_set():
        err = failure.error
        what = f"{type(err).__name__}: {err}" if err is not None else f"not started after {START_TIMEOUT_S:g} s"
        raise InputError(f"{where}: the viewer's server failed to start ({what}); choose another port, or 0 for "
                         f"a free one")
    if "error" in box:
        e = box["error"]
        if isinstance(e, OSError):
            raise InputError(f"{where}: the viewer's server failed to start ({e.strerror or e})") from None
        raise e
    server = box["server"]
    if not installed:
        server.stop()
        failure.close()
        raise RuntimeError("viser started its server without websockets.asyncio.server.serve: the viewer's origin "
                           "check is not installed, so it refuses to serve (a viser version imupose does not know)")
    failure.threads = {server._websock_server._server_thread}
    return server, failure


def check_alive(server, failure: ServerFailure) -> None:
    """Raises `InputError` (one line) if the viser server thread has ended or raised."""
    thread = server._websock_server._server_thread
    if failure.error is not None or (thread is not None and not thread.is_alive()):
        err = failure.error
        raise InputError(f"the viewer's server stopped ({type(err).__name__}: {err})" if err is not None
                         else "the viewer's server stopped unexpectedly")
