"""Test helpers: a headless Chromium driven over the DevTools protocol, and UI servers on 127.0.0.1.

Pages are waited for by a condition on their DOM, evaluated until it holds or a bounded time runs
out, never by a fixed sleep alone. Frames of other origins (the MLflow UI previews an HTML artifact
in a sandboxed blob iframe) are reached as targets of their own.
"""

import base64
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
import warnings
from pathlib import Path

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """A UI server process on 127.0.0.1 (``command`` gets ``--port``), up once ``health`` answers."""

    def __init__(
        self, command: list[str], log: Path, health: str = "/health", env: dict | None = None, port_args=None
    ):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        port_args = port_args or (lambda port: ["--port", str(port)])  # make takes SERVER_PORT=N instead
        self.command, self.log, self.health, self.env = [*command, *port_args(self.port)], log, health, env
        self.proc = None

    def start(self, seconds: float = 90):
        out = open(self.log, "ab")
        env = {**os.environ, **(self.env or {})}
        self.proc = subprocess.Popen(self.command, stdout=out, stderr=out, env=env, start_new_session=True)
        deadline = time.time() + seconds
        while time.time() < deadline:
            try:
                urllib.request.urlopen(self.url + self.health, timeout=2)
                return self
            except OSError:
                assert self.proc.poll() is None, Path(self.log).read_text()[-2000:]
                time.sleep(0.2)
        raise AssertionError(f"{self.command[0]} did not answer in {seconds} s")

    def stop(self, seconds: float = 60):
        """SIGTERM to the server's process group; one still up after ``seconds`` is killed, with a
        warning that carries its log's end (a stop is the harness's business, not the test's)."""
        if self.proc is None or self.proc.poll() is not None:
            return
        os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(timeout=seconds)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=30)
            tail = Path(self.log).read_text(errors="replace")[-3000:]
            warnings.warn(
                f"{self.command[:3]} ignored SIGTERM for {seconds} s and was killed; its log ends:\n{tail}",
                stacklevel=2,
            )


def mlflow_ui(db: Path, log: Path) -> Server:
    """``mlflow ui`` as ``make ui`` runs it: loopback, the background job runner off."""
    command = [str(BIN / "mlflow"), "ui", "--backend-store-uri", f"sqlite:///{db}", "--host", "127.0.0.1"]
    return Server(command, log, env={"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"})


class Browser:
    """Headless Chromium with one page, driven over the DevTools protocol."""

    def __init__(self):
        import websocket

        self.profile = tempfile.mkdtemp(prefix="clfnet-chromium-")
        flags = [
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            "--disable-sync",
            "--disable-background-networking",
            "--disable-component-update",
            "--window-size=1400,1000",
            f"--user-data-dir={self.profile}",
            "--remote-debugging-port=0",
            "about:blank",
        ]
        self.proc = subprocess.Popen([CHROMIUM, *flags], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        active = Path(self.profile) / "DevToolsActivePort"
        deadline = time.time() + 30
        while not (active.is_file() and "\n" in active.read_text()) and time.time() < deadline:
            time.sleep(0.05)
        port = int(active.read_text().split()[0])
        pages = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=10))
        page = next(t for t in pages if t["type"] == "page")
        self.ws = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=60)
        self.next_id, self.frames = 0, {}  # frames: session id -> target info of an attached iframe
        self.send("Target.setAutoAttach", autoAttach=True, waitForDebuggerOnStart=False, flatten=True)

    def send(self, method: str, session: str | None = None, **params) -> dict:
        self.next_id += 1
        message = {"id": self.next_id, "method": method, "params": params}
        if session:
            message["sessionId"] = session
        self.ws.send(json.dumps(message))
        while True:
            reply = json.loads(self.ws.recv())
            if reply.get("method") == "Target.attachedToTarget":
                self.frames[reply["params"]["sessionId"]] = reply["params"]["targetInfo"]
            elif reply.get("method") == "Target.detachedFromTarget":
                self.frames.pop(reply["params"]["sessionId"], None)
            if reply.get("id") == self.next_id:
                return reply.get("result", {})

    def goto(self, url: str) -> None:
        """Load ``url`` afresh (a single-page app may ignore a change of the part after ``#``)."""
        self.send("Page.navigate", url="about:blank")
        self.frames.clear()
        self.send("Page.navigate", url=url)

    def evaluate(self, expression: str, session: str | None = None):
        result = self.send("Runtime.evaluate", session=session, expression=expression, returnByValue=True)
        return result.get("result", {}).get("value")

    def wait_for(self, expression: str, seconds: float = 60, frames: bool = False):
        """Poll ``expression`` in the page (or, with ``frames``, in each attached iframe) until it
        is truthy; its value, or an AssertionError with the page text after ``seconds``."""
        deadline = time.time() + seconds
        while time.time() < deadline:
            self.evaluate("0")  # the replies carry the events that announce new frames
            sessions = list(self.frames) if frames else [None]
            for session in sessions:
                value = self.evaluate(expression, session)
                if value:
                    return value
            time.sleep(0.2)
        text = self.evaluate("document.body ? document.body.innerText.slice(0, 1500) : ''")
        raise AssertionError(f"not seen in {seconds} s: {expression}\npage text: {text}")

    def screenshot(self, path: Path) -> Path:
        data = self.send("Page.captureScreenshot", format="png")["data"]
        path.write_bytes(base64.b64decode(data))
        return path

    def close(self):
        self.ws.close()
        self.proc.kill()
        self.proc.wait(timeout=30)
        shutil.rmtree(self.profile, ignore_errors=True)
