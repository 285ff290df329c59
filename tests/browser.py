"""Headless Chromium driven over its DevTools pipe (`--remote-debugging-pipe`): console lines and
screenshots of one page, with nothing but the standard library (no websocket client, no driver).

The protocol: JSON messages, each ended by a NUL byte, read by Chromium on fd 3 and written on fd 4.
"""

from __future__ import annotations

import base64
import json
import os
import queue
import subprocess
import threading


class Browser:
    def __init__(self, exe: str, profile: str, width: int = 1600, height: int = 900):
        cmd_r, cmd_w = os.pipe()
        out_r, out_w = os.pipe()

        def fds_3_and_4():  # in the child, before exec: Chromium's pipe ends at the fds it expects
            a, b = os.dup(cmd_r), os.dup(out_w)
            os.dup2(a, 3)
            os.dup2(b, 4)

        self.proc = subprocess.Popen(
            [exe, "--headless=new", "--no-sandbox", "--remote-debugging-pipe", "--no-first-run", "--disable-sync",
             "--disable-background-networking", "--disable-component-update", f"--user-data-dir={profile}",
             "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
             f"--window-size={width},{height}", "about:blank"],
            preexec_fn=fds_3_and_4, close_fds=False, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(cmd_r)
        os.close(out_w)
        self._w = os.fdopen(cmd_w, "wb", buffering=0)
        self._r = os.fdopen(out_r, "rb", buffering=0)
        self._id = 0
        self._replies: dict[int, dict] = {}
        self._events: queue.Queue = queue.Queue()
        self._cv = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()
        page = next(t for t in self.send("Target.getTargets")["targetInfos"] if t["type"] == "page")
        self.session = self.send("Target.attachToTarget", targetId=page["targetId"], flatten=True)["sessionId"]
        for domain in ("Runtime", "Log", "Page"):
            self.page(f"{domain}.enable")

    def __enter__(self) -> "Browser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _read(self) -> None:
        buf = b""
        while True:
            data = self._r.read(1 << 16)
            if not data:
                with self._cv:
                    self._cv.notify_all()
                return
            buf += data
            while b"\0" in buf:
                raw, buf = buf.split(b"\0", 1)
                msg = json.loads(raw)
                if "id" in msg:
                    with self._cv:
                        self._replies[msg["id"]] = msg
                        self._cv.notify_all()
                else:
                    self._events.put(msg)

    def send(self, method: str, session: str | None = None, timeout: float = 60, **params) -> dict:
        self._id += 1
        n = self._id
        msg = {"id": n, "method": method, "params": params, **({"sessionId": session} if session else {})}
        self._w.write(json.dumps(msg).encode() + b"\0")
        with self._cv:
            if not self._cv.wait_for(lambda: n in self._replies or self.proc.poll() is not None, timeout) \
                    or n not in self._replies:
                raise RuntimeError(f"chromium gave no answer to {method}")
            reply = self._replies.pop(n)
        if "error" in reply:
            raise RuntimeError(f"{method}: {reply['error']}")
        return reply["result"]

    def page(self, method: str, **params) -> dict:
        return self.send(method, session=self.session, **params)

    def open(self, url: str) -> None:
        self.page("Page.navigate", url=url)

    def console(self) -> list[tuple[str, str]]:
        """(level, text) of every console call and log entry since the last call."""
        out = []
        while True:
            try:
                e = self._events.get_nowait()
            except queue.Empty:
                return out
            if e.get("method") == "Runtime.consoleAPICalled":
                p = e["params"]
                out.append((p["type"], " ".join(str(a.get("value", a.get("description", ""))) for a in p["args"])))
            elif e.get("method") == "Log.entryAdded":
                out.append((e["params"]["entry"]["level"], e["params"]["entry"]["text"]))

    def screenshot(self, path) -> None:
        with open(path, "wb") as f:
            f.write(base64.b64decode(self.page("Page.captureScreenshot", format="png")["data"]))

    def close(self) -> None:
        try:
            self.send("Browser.close", timeout=10)
        except RuntimeError:
            pass
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._w.close()
