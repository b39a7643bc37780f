"""Screenshot a Rerun recording as the web viewer shows it, in headless Chromium (used by screenshots.sh).

    python scripts/rerun_screenshot.py REC.rrd full.png@120 scene.png@120:0,0,0.55,1 [--size 1600x1000]

Starts `rerun REC --web-viewer` and Chromium, both bound to 127.0.0.1 on free ports, drives Chromium
over the DevTools protocol (the `websockets` package: pip install websockets; the project's .venv has
it through mujoco), waits until the viewer has drawn the recording (a plain `chromium --screenshot`
catches only the loading logo), and writes one PNG per shot. `@STEP` puts the time cursor at that
step first (by clicking the time panel's scrubber: the viewer follows the stream to its end
otherwise), `:L,T,R,B` crops the page. Nothing listens beyond localhost; both processes are
stopped on exit.
"""
from __future__ import annotations

import argparse
import base64
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--hide-scrollbars", "--mute-audio")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, proc: subprocess.Popen, what: str, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            if proc.poll() is not None:
                raise SystemExit(f"{what} exited with code {proc.returncode}") from None
            if time.monotonic() > deadline:
                raise SystemExit(f"{what} did not open 127.0.0.1:{port} in {timeout:.0f} s") from None
            time.sleep(0.2)


class DevTools:
    """A minimal Chrome DevTools protocol client over one page's websocket."""

    def __init__(self, ws_url: str):
        from websockets.sync.client import connect

        self._connection = connect(ws_url, max_size=None, open_timeout=30)
        self.ws = self._connection.__enter__()
        self.next_id = 0

    def call(self, method: str, timeout: float = 60.0, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        deadline = time.monotonic() + timeout
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def evaluate(self, expression: str):
        """A JavaScript expression's value in the page (None where it throws)."""
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return None if "exceptionDetails" in r else r.get("result", {}).get("value")

    def screenshot(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def close(self) -> None:
        self._connection.__exit__(None, None, None)


def _looks_loaded(png: bytes) -> bool:
    """The loading screen is the Rerun logo on a flat background: few colours. A drawn recording
    (meshes, plots, panels with text) has thousands."""
    from PIL import Image

    img = Image.open(io.BytesIO(png)).convert("RGB").resize((400, 250))
    return len(img.getcolors(maxcolors=1 << 16) or range(1 << 16)) > 1500


def timeline_range(rrd: Path, timeline: str) -> tuple[int, int]:
    """First and last value of a sequence timeline in the recording."""
    import rerun.chunk as rc

    lo, hi = None, None
    for chunk in rc.RrdReader(str(rrd)).stream().to_chunks():
        if timeline in chunk.timeline_names:
            rb = chunk.to_record_batch()
            col = rb.column(rb.schema.get_field_index(timeline)).to_numpy()
            lo = int(col.min()) if lo is None else min(lo, int(col.min()))
            hi = int(col.max()) if hi is None else max(hi, int(col.max()))
    if lo is None:
        raise SystemExit(f"{rrd} has no {timeline!r} timeline")
    return lo, hi


def _scrubber(png: bytes) -> tuple[int, int, int]:
    """(y, x of the first time, x of the last time) of the time panel's scrubber: in the bottom
    strip, the longest run of dark pixels along a row (the line, a marker per logged time)."""
    import numpy as np
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.int32)
    h = img.shape[0]
    best = (0, 0, 0, 0)
    for y in range(h - 60, h):
        xs = np.flatnonzero(img[y] < 140)
        if len(xs) < 2:
            continue
        breaks = np.flatnonzero(np.diff(xs) > 4)            # gaps wider than 4 px end a run
        starts, ends = np.r_[xs[0], xs[breaks + 1]], np.r_[xs[breaks], xs[-1]]
        i = int(np.argmax(ends - starts))
        if ends[i] - starts[i] > best[0]:
            best = (int(ends[i] - starts[i]), y, int(starts[i]), int(ends[i]))
    if best[0] < img.shape[1] // 4:
        raise SystemExit("could not find the time panel's scrubber in the screenshot")
    return best[1], best[2], best[3]


def _blue_button(png: bytes, y: int, x_end: int) -> int | None:
    """x of the highlighted (blue) play/pause button left of the scrubber, i.e. while playing."""
    import numpy as np
    from PIL import Image

    row = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int32)[y, :x_end]
    blue = np.flatnonzero((row[:, 2] > 180) & (row[:, 0] < 90))
    return int(blue[:max(1, np.searchsorted(blue, blue[0] + 40))].mean()) if len(blue) else None


class Viewer:
    """`rerun REC --web-viewer` and headless Chromium on it, both on 127.0.0.1, for several shots."""

    def __init__(self, rrd: Path, size: tuple[int, int]):
        self.rrd, self.size, self.procs = rrd, size, []
        self.profile = tempfile.mkdtemp(prefix="rerun-shot-chromium-")
        rerun = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
        self.grpc_port, self.web_port, cdp_port = free_port(), free_port(), free_port()
        env = {**os.environ, "BROWSER": "true"}  # `rerun --web-viewer` would try to open a browser itself
        try:
            viewer = self._start([rerun, str(rrd), "--web-viewer", "--bind", "127.0.0.1", "--port",
                                  str(self.grpc_port), "--web-viewer-port", str(self.web_port)], env)
            wait_port(self.web_port, viewer, "rerun --web-viewer")
            wait_port(self.grpc_port, viewer, "rerun --web-viewer (gRPC)")
            browser = self._start([shutil.which("chromium") or "chromium", *CHROMIUM_FLAGS,
                                   f"--user-data-dir={self.profile}", f"--window-size={size[0]},{size[1]}",
                                   "--remote-debugging-address=127.0.0.1", f"--remote-debugging-port={cdp_port}",
                                   "about:blank"], None)
            wait_port(cdp_port, browser, "chromium")
            pages = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{cdp_port}/json/list", timeout=10).read())
            self.cdp = DevTools(next(p for p in pages if p.get("type") == "page")["webSocketDebuggerUrl"])
        except BaseException:
            self.close()
            raise

    def _start(self, cmd, env) -> subprocess.Popen:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                                start_new_session=True)
        self.procs.append(proc)
        return proc

    def load(self, settle_s: float, timeout_s: float) -> bytes:
        """Open the recording (light theme, nothing persisted) and wait for a still, drawn frame."""
        self.cdp.call("Page.enable")
        self.cdp.call("Emulation.setDeviceMetricsOverride", width=self.size[0], height=self.size[1],
                      deviceScaleFactor=1, mobile=False)
        source = urllib.parse.quote(f"rerun+http://127.0.0.1:{self.grpc_port}/proxy", safe="")
        self.cdp.call("Page.navigate", url=f"http://127.0.0.1:{self.web_port}/?url={source}&persist=0&theme=light")
        return self.still(settle_s, timeout_s)

    def still(self, settle_s: float, timeout_s: float) -> bytes:
        """The frame once the viewer runs (`window._handle` is set when the app has started) and has
        stopped changing: two equal looks for a drawing rich in colour, three for a sparse one."""
        deadline, previous, same = time.monotonic() + timeout_s, None, 0
        while time.monotonic() < deadline:
            time.sleep(settle_s)
            png = self.cdp.screenshot()
            same = same + 1 if png == previous else 0
            previous = png
            if self.cdp.evaluate("!!window._handle") and (same >= 2 or (same == 1 and _looks_loaded(png))):
                return png
        print(f"warning: the viewer still changed after {timeout_s:.0f} s; using the last frame", file=sys.stderr)
        return previous

    def click(self, x: int, y: int) -> None:
        self.cdp.call("Input.dispatchMouseEvent", type="mouseMoved", x=x, y=y)
        time.sleep(0.3)
        for kind, buttons in (("mousePressed", 1), ("mouseReleased", 0)):
            self.cdp.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", buttons=buttons,
                          clickCount=1)
            time.sleep(0.2)

    def key(self, key: str, code: str, keycode: int) -> None:
        for kind in ("keyDown", "keyUp"):
            self.cdp.call("Input.dispatchKeyEvent", type=kind, key=key, code=code, windowsVirtualKeyCode=keycode,
                          nativeVirtualKeyCode=keycode, text=key if kind == "keyDown" else "")
            time.sleep(0.1)

    def seek(self, png: bytes, value: int, first: int, last: int) -> None:
        """Put the time cursor at `value`: pause playback (the viewer plays a file's stream to its end)
        with the time panel's play button, click the scrubber there, and park the mouse on the top
        bar, where it raises no tooltip."""
        y, x0, x1 = _scrubber(png)
        x = int(round(x0 + (value - first) / max(1, last - first) * (x1 - x0)))
        self.click(x, y)                      # focus on the viewer's canvas, cursor near `value`
        if _blue_button(self.cdp.screenshot(), y, x0) is not None:
            self.key(" ", "Space", 32)        # playing: Space pauses
        self.click(x, y)                      # the cursor at `value` again, now paused
        self.cdp.call("Input.dispatchMouseEvent", type="mouseMoved", x=self.size[0] // 2, y=3)

    def close(self) -> None:
        if getattr(self, "cdp", None) is not None:
            self.cdp.close()
        for proc in reversed(self.procs):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(timeout=10)
        shutil.rmtree(self.profile, ignore_errors=True)


def save_png(img, out: Path) -> None:
    """A 256-colour palette PNG: the viewer's flat UI loses nothing visible, the file shrinks ~3x."""
    from PIL import Image

    img.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE) \
        .save(out, optimize=True)


def capture(rrd: Path, shots: list[tuple[int | None, Path, tuple | None]], size: tuple[int, int],
            settle_s: float = 4.0, timeout_s: float = 180.0, timeline: str = "step") -> list[Path]:
    """One viewer session; per shot (time on `timeline` or None for where it opens, PNG path, crop box
    (left, top, right, bottom) as fractions of the page or None) one screenshot."""
    from PIL import Image

    first, last = timeline_range(rrd, timeline)
    viewer = Viewer(rrd, size)
    written = []
    try:
        png = viewer.load(settle_s, timeout_s)
        for value, out, crop in shots:
            if value is not None:
                viewer.seek(png, value, first, last)
                png = viewer.still(settle_s, timeout_s)
            img = Image.open(io.BytesIO(png))
            if crop is not None:
                w, h = img.size
                img = img.crop(tuple(int(round(f * d)) for f, d in zip(crop, (w, h, w, h))))
            out.parent.mkdir(parents=True, exist_ok=True)
            save_png(img, out)
            written.append(out)
    finally:
        viewer.close()
    return written


def _interrupt(*_):
    raise KeyboardInterrupt


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("rrd", type=Path)
    p.add_argument("shots", nargs="+", metavar="OUT.png[@STEP][:L,T,R,B]",
                   help="a PNG per shot: @STEP puts the time cursor there first, :L,T,R,B crops to that box "
                        "(fractions of the page)")
    p.add_argument("--size", default="1600x1000", help="viewport WIDTHxHEIGHT in CSS pixels")
    p.add_argument("--timeline", default="step", help="the sequence timeline @STEP refers to")
    p.add_argument("--settle", type=float, default=4.0, help="seconds between the looks that must agree")
    p.add_argument("--timeout", type=float, default=180.0, help="give up waiting for a still frame after this")
    a = p.parse_args(argv)
    # SIGTERM (e.g. from `timeout`) unwinds like Ctrl-C, so the viewer and browser are stopped too.
    signal.signal(signal.SIGTERM, _interrupt)
    w, h = (int(v) for v in a.size.lower().split("x"))
    shots = []
    for spec in a.shots:
        spec, _, crop = spec.partition(":")
        out, _, when = spec.partition("@")
        shots.append((int(when) if when else None, Path(out),
                      tuple(float(v) for v in crop.split(",")) if crop else None))
    for out in capture(a.rrd.resolve(), shots, (w, h), a.settle, a.timeout, a.timeline):
        print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
