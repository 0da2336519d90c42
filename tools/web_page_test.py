#!/usr/bin/env python3
"""Page-level test of web/: serves the folder, opens it in headless Chromium through chromedriver
(the W3C WebDriver protocol over HTTP, standard library only), lets the page plan its sample
frame (`?sample`), and reads the plan back from the page: the JSON line in #plan-json must name
the native build's vocabulary entry for the frame (web/tests/native_plans.json, which
tests/demo_drives.rs checks against the native engine), and the overlay canvas must hold the
plan's red line. Prints the page's load and plan times.

    tools/web_page_test.py [--chromedriver /usr/bin/chromedriver] [--timeout 600]
"""
import argparse
import functools
import http.server
import json
import pathlib
import socket
import subprocess
import sys
import threading
import time
import urllib.request

ROOT = pathlib.Path(__file__).resolve().parent.parent
WEB = ROOT / "web"
# The sample frame the page plans (tools/build_web.sh copies examples/frames/0002).
SAMPLE = "0002"
# The overlay's plan colour (src/io/overlay.rs PLANNED).
PLAN_RGB = (255, 70, 50)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass

    def guess_type(self, path):
        # Browsers refuse a wasm module served as anything else.
        return "application/wasm" if str(path).endswith(".wasm") else super().guess_type(path)


def serve(folder):
    port = free_port()
    server = http.server.ThreadingHTTPServer(("127.0.0.1", port),
                                             functools.partial(Quiet, directory=str(folder)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, port


def call(base, method, path, body=None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, method=method,
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=120) as r:
        return json.loads(r.read() or b"null")["value"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--chromedriver", default="/usr/bin/chromedriver")
    ap.add_argument("--timeout", type=float, default=600, help="seconds the page may take to plan")
    args = ap.parse_args()
    if not (WEB / "pkg" / "dsup_wgpu_web_bg.wasm").exists():
        sys.exit("web/pkg is missing: run tools/build_web.sh first")
    want = json.loads((WEB / "tests" / "native_plans.json").read_text())[SAMPLE]
    flags = json.loads((WEB / "webdriver.json").read_text())["goog:chromeOptions"]["args"]

    server, port = serve(WEB)
    driver_port = free_port()
    driver = subprocess.Popen([args.chromedriver, f"--port={driver_port}"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{driver_port}"
    session = None
    try:
        for _ in range(100):
            try:
                call(base, "GET", "/status")
                break
            except OSError:
                time.sleep(0.1)
        caps = {"capabilities": {"alwaysMatch": {"goog:chromeOptions": {"args": flags}}}}
        session = call(base, "POST", "/session", caps)["sessionId"]
        s = f"/session/{session}"
        call(base, "POST", s + "/timeouts", {"script": int(args.timeout * 1000)})
        started = time.time()
        call(base, "POST", s + "/url", {"url": f"http://127.0.0.1:{port}/?sample"})
        state = None
        while time.time() - started < args.timeout:
            state = call(base, "POST", s + "/execute/sync",
                         {"script": "return document.body.dataset.state || null", "args": []})
            if state in ("done", "error"):
                break
            time.sleep(0.5)
        status = call(base, "POST", s + "/execute/sync",
                      {"script": "return document.getElementById('status').textContent", "args": []})
        if state != "done":
            sys.exit(f"FAIL: the page ended in state {state!r}: {status}")
        page = call(base, "POST", s + "/execute/sync", {"script": """
            const c = document.getElementById('overlay');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let red = 0;
            for (let i = 0; i < d.length; i += 4) {
              if (d[i] === arguments[0][0] && d[i + 1] === arguments[0][1] && d[i + 2] === arguments[0][2]) red++;
            }
            return {plan: document.getElementById('plan-json').textContent, red,
                    width: c.width, height: c.height,
                    load: document.getElementById('load').textContent,
                    adapter: document.getElementById('adapter').textContent};
        """, "args": [list(PLAN_RGB)]})
        plan = json.loads(page["plan"])
        print(f"adapter: {page['adapter']}")
        print(f"load: {page['load']}")
        print(f"plan: {plan['ms']:.0f} ms (submit to plans back), vocabulary entry {plan['vocab_index']}, "
              f"score {plan['score']}; overlay {page['width']}x{page['height']} with {page['red']} plan pixels")
        if plan["vocab_index"] != want["vocab_index"]:
            sys.exit(f"FAIL: the page planned entry {plan['vocab_index']}, the native build "
                     f"{want['vocab_index']}")
        if page["red"] < 50:
            sys.exit(f"FAIL: the overlay shows {page['red']} pixels of the plan's colour")
        print("ok: the page's plan is the native build's, and it is drawn")
    finally:
        if session:
            try:
                call(base, "DELETE", f"/session/{session}")
            except OSError:
                pass
        driver.terminate()
        server.shutdown()


if __name__ == "__main__":
    main()
