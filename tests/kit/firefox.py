"""Drive Debian's Firefox from the tests over WebDriver BiDi, its built-in remote agent.

No geckodriver and no Playwright build of Firefox (neither can be fetched offline): Firefox is
started with ``--remote-debugging-port=0``, writes the port it chose to
``<profile>/WebDriverBiDiServer.json``, and this module talks the W3C protocol to it over one
websocket (``websockets``, already a dependency of uvicorn[standard]).

Firefox's own ``--headless`` mode creates no WebGL context at all (Mozilla bug 1375585; 153 ESR
reports "Exhausted GL driver options"), whatever MOZ_WEBRENDER or LIBGL_ALWAYS_SOFTWARE say. On a
private Xvfb display it gets WebGL2 from Mesa's llvmpipe: `virtual_display` starts one.
"""
from __future__ import annotations

import base64
import contextlib
import json
import os
import select
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

FIREFOX = shutil.which("firefox-esr") or shutil.which("firefox")
XVFB = shutil.which("Xvfb")

# The remote agent applies its recommended automation prefs itself; these keep a fresh profile
# from reaching for the network or showing first-run pages.
PREFS = {
    "browser.shell.checkDefaultBrowser": False,
    "browser.startup.homepage_override.mstone": "ignore",
    "browser.aboutwelcome.enabled": False,
    "datareporting.policy.dataSubmissionEnabled": False,
    "toolkit.telemetry.reportingpolicy.firstRun": False,
    "app.update.disabledForTesting": True,
    "network.captive-portal-service.enabled": False,
    "network.connectivity-service.enabled": False,
}


class BiDiError(RuntimeError):
    """Firefox answered a command with an error, or did not answer in time."""


class ScriptError(BiDiError):
    """A script evaluated in the page threw."""


@contextlib.contextmanager
def virtual_display(width: int = 1280, height: int = 1024, timeout: float = 10.0) -> Iterator[str]:
    """An Xvfb X display (24-bit, GLX) of its own; yields its name, e.g. ``":3"``.

    Raises
    ------
    BiDiError
        When Xvfb is missing or does not report a display within `timeout` seconds.
    """
    if XVFB is None:
        raise BiDiError("Xvfb is not installed (apt-get install xvfb)")
    r, w = os.pipe()
    proc = subprocess.Popen([XVFB, "-displayfd", str(w), "-screen", "0", f"{width}x{height}x24",
                             "-nolisten", "tcp", "-noreset"], pass_fds=(w,), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    os.close(w)
    try:
        out = b""
        deadline = time.monotonic() + timeout
        while not out.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([r], [], [], left)[0]:
                raise BiDiError(f"Xvfb reported no display in {timeout} s")
            chunk = os.read(r, 64)
            if not chunk:
                raise BiDiError(f"Xvfb exited ({proc.wait()}) before reporting a display")
            out += chunk
        yield f":{int(out)}"
    finally:
        os.close(r)
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _local_value(v: Any) -> dict:
    """A Python value as a BiDi LocalValue (script arguments)."""
    if v is None:
        return {"type": "null"}
    if isinstance(v, bool):
        return {"type": "boolean", "value": v}
    if isinstance(v, (int, float)):
        return {"type": "number", "value": v}
    if isinstance(v, str):
        return {"type": "string", "value": v}
    if isinstance(v, (list, tuple)):
        return {"type": "array", "value": [_local_value(x) for x in v]}
    if isinstance(v, dict):
        return {"type": "object", "value": [[str(k), _local_value(x)] for k, x in v.items()]}
    raise TypeError(f"cannot pass {type(v).__name__} to a page script")


def _python_value(r: dict) -> Any:
    """A BiDi RemoteValue as Python: primitives, arrays, plain objects; anything else (nodes,
    functions) stays the RemoteValue dict, whose ``sharedId`` names a node."""
    t = r["type"]
    if t in ("undefined", "null"):
        return None
    if t == "number":
        v = r["value"]
        return float(v.replace("Infinity", "inf")) if isinstance(v, str) else v  # NaN, -0, +-Infinity
    if t in ("string", "boolean"):
        return r["value"]
    if t == "bigint":
        return int(r["value"])
    if t in ("array", "set"):
        return [_python_value(x) for x in r.get("value", [])]
    if t in ("object", "map"):
        return {(k if isinstance(k, str) else json.dumps(_python_value(k))): _python_value(x)
                for k, x in r.get("value", [])}
    return r


class Firefox:
    """One Firefox process with a fresh profile, driven over WebDriver BiDi; one tab.

    Parameters
    ----------
    profile_dir : Path
        Folder for the new profile (created; the browser's log goes to ``firefox.log`` beside it).
    display : str or None
        An X display (from `virtual_display`) to draw on; None runs Firefox ``--headless``.
    prefs : dict
        Preferences added to `PREFS`.
    timeout : float
        Seconds to wait for the remote agent, and for each command's answer.

    Attributes
    ----------
    log : list of dict
        Every ``log.entryAdded`` event of the tab (console messages and uncaught errors).
    responses : list of dict
        Every ``network.responseCompleted`` event's response (``url``, ``status``, ...).
    """

    def __init__(self, profile_dir: Path, display: str | None = None, prefs: dict | None = None,
                 timeout: float = 30.0):
        if FIREFOX is None:
            raise BiDiError("Firefox is not installed (apt-get install firefox-esr)")
        self.timeout = timeout
        self.log: list[dict] = []
        self.responses: list[dict] = []
        self._next_id = 0
        self._stack = contextlib.ExitStack()
        profile = Path(profile_dir)
        profile.mkdir(parents=True, exist_ok=True)
        (profile / "user.js").write_text("".join(f"user_pref({json.dumps(k)}, {json.dumps(v)});\n"
                                                 for k, v in {**PREFS, **(prefs or {})}.items()))
        env = {k: v for k, v in os.environ.items() if k not in ("MOZ_HEADLESS", "DISPLAY")}
        if display is not None:
            env["DISPLAY"] = display
        args = [FIREFOX, "--no-remote", "--profile", str(profile), "--remote-debugging-port=0"]
        args += [] if display is not None else ["--headless"]
        self.log_path = profile.parent / f"{profile.name}-firefox.log"
        with open(self.log_path, "wb") as out:
            # its own session: the browser and its content processes, to stop together
            self.proc = subprocess.Popen(args + ["about:blank"], env=env, stdout=out,
                                         stderr=subprocess.STDOUT, start_new_session=True)
        try:
            self._connect(profile / "WebDriverBiDiServer.json")
        except BaseException:
            self.close()
            raise

    def _connect(self, server_json: Path) -> None:
        from websockets.sync.client import connect

        deadline = time.monotonic() + self.timeout
        while True:
            try:
                where = json.loads(server_json.read_text())
                break
            except (FileNotFoundError, json.JSONDecodeError):
                if self.proc.poll() is not None:
                    raise BiDiError(f"Firefox exited ({self.proc.returncode}): {self.log_tail()}") from None
                if time.monotonic() > deadline:
                    raise BiDiError(f"no remote agent after {self.timeout} s: {self.log_tail()}") from None
                time.sleep(0.05)
        self.ws = self._stack.enter_context(connect(
            f"ws://{where['ws_host']}:{where['ws_port']}/session", max_size=None, proxy=None,
            open_timeout=self.timeout))
        self.capabilities = self.command("session.new", capabilities={})["capabilities"]
        self.context = self.command("browsingContext.getTree")["contexts"][0]["context"]
        self.command("session.subscribe", events=["log.entryAdded", "network.responseCompleted"],
                     contexts=[self.context])

    def log_tail(self, n: int = 3000) -> str:
        """The end of the browser's stdout and stderr."""
        return self.log_path.read_text(errors="replace")[-n:] if self.log_path.exists() else ""

    def _event(self, message: dict) -> None:
        params = message.get("params", {})
        if message.get("method") == "log.entryAdded":
            self.log.append(params)
        elif message.get("method") == "network.responseCompleted":
            self.responses.append(params.get("response", {}))

    def command(self, method: str, timeout: float | None = None, **params) -> dict:
        """Send one BiDi command and return its result, keeping the events that arrive meanwhile.

        Raises
        ------
        BiDiError
            On an error answer, or no answer within `timeout` (default: the browser's) seconds.
        """
        self._next_id += 1
        self.ws.send(json.dumps({"id": self._next_id, "method": method, "params": params}))
        deadline = time.monotonic() + (timeout or self.timeout)
        while True:
            try:
                message = json.loads(self.ws.recv(timeout=max(0.0, deadline - time.monotonic())))
            except TimeoutError:
                raise BiDiError(f"{method}: no answer in {timeout or self.timeout} s") from None
            if message.get("id") == self._next_id:
                if message.get("type") == "error":
                    raise BiDiError(f"{method}: {message.get('error')}: {message.get('message')}")
                return message["result"]
            if message.get("type") == "event":
                self._event(message)

    def navigate(self, url: str) -> None:
        """Load `url` in the tab and wait for its load event."""
        self.command("browsingContext.navigate", context=self.context, url=url, wait="complete")

    def set_viewport(self, width: int, height: int) -> None:
        """The tab's viewport in CSS pixels."""
        self.command("browsingContext.setViewport", context=self.context,
                     viewport={"width": width, "height": height})

    def _unwrap(self, result: dict, what: str) -> Any:
        if result["type"] == "exception":
            d = result["exceptionDetails"]
            raise ScriptError(f"{what}: {d.get('text')} (line {d.get('lineNumber')})")
        return _python_value(result["result"])

    def evaluate(self, expression: str, timeout: float | None = None) -> Any:
        """The value of a JavaScript expression in the page (promises awaited), as Python."""
        r = self.command("script.evaluate", timeout=timeout, expression=expression,
                         target={"context": self.context}, awaitPromise=True)
        return self._unwrap(r, expression[:80])

    def call(self, function: str, *args: Any, timeout: float | None = None) -> Any:
        """Call a JavaScript function declaration (``"(a, b) => a + b"``) with Python `args`."""
        r = self.command("script.callFunction", timeout=timeout, functionDeclaration=function,
                         arguments=[_local_value(a) for a in args], target={"context": self.context},
                         awaitPromise=True)
        return self._unwrap(r, function[:80])

    def wait_for(self, expression: str, timeout: float = 30.0, poll: float = 0.1) -> Any:
        """Poll `expression` until it is truthy; returns its value.

        Raises
        ------
        BiDiError
            When it is still falsy after `timeout` seconds.
        """
        deadline = time.monotonic() + timeout
        while True:
            value = self.evaluate(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise BiDiError(f"still false after {timeout} s: {expression}")
            time.sleep(poll)

    def element(self, selector: str) -> dict:
        """A reference to the page's first element matching a CSS selector (``{"sharedId": ...}``)."""
        node = self.call("(s) => document.querySelector(s)", selector)
        if not isinstance(node, dict) or "sharedId" not in node:
            raise BiDiError(f"no element matches {selector!r}")
        return {"sharedId": node["sharedId"]}

    def screenshot(self, selector: str | None = None) -> bytes:
        """PNG bytes of the viewport, or of the element matching `selector`, as composited."""
        params = {"context": self.context}
        if selector is not None:
            params["clip"] = {"type": "element", "element": self.element(selector)}
        return base64.b64decode(self.command("browsingContext.captureScreenshot", **params)["data"])

    def drag(self, selector: str, from_xy: tuple[float, float], to_xy: tuple[float, float],
             steps: int = 8) -> None:
        """Press the mouse at `from_xy`, move it in `steps` to `to_xy` and release it; the points
        are CSS pixels from the centre of the element matching `selector`."""
        origin = {"type": "element", "element": self.element(selector)}
        moves = [{"type": "pointerMove", "origin": origin, "duration": 20,
                  "x": round(from_xy[0] + (to_xy[0] - from_xy[0]) * s / steps),
                  "y": round(from_xy[1] + (to_xy[1] - from_xy[1]) * s / steps)} for s in range(1, steps + 1)]
        actions = [{"type": "pointerMove", "origin": origin, "x": round(from_xy[0]), "y": round(from_xy[1])},
                   {"type": "pointerDown", "button": 0}, *moves, {"type": "pointerUp", "button": 0}]
        self.command("input.performActions", context=self.context,
                     actions=[{"type": "pointer", "id": "mouse", "parameters": {"pointerType": "mouse"},
                               "actions": actions}])

    def errors(self) -> list[str]:
        """Console errors and uncaught exceptions of the tab so far, as text."""
        self.evaluate("0")  # a round trip, so events already sent are read
        return [f"{e.get('type')}: {e.get('text')}" for e in self.log if e.get("level") == "error"]

    def close(self) -> None:
        """Close the browser (its process group, if it does not leave by itself)."""
        with contextlib.suppress(Exception):
            if getattr(self, "ws", None) is not None:
                self.command("browser.close", timeout=10)
        self._stack.close()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            pass
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()

    def __enter__(self) -> Firefox:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
