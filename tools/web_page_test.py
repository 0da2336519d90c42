#!/usr/bin/env python3
"""Page-level test of web/: serves the folder, opens it in headless Chromium through chromedriver
(the W3C WebDriver protocol over HTTP, standard library only), gives the page's file input the
sample frame's files (examples/frames/0002: the three JPEG cameras and ego.json, as a person
choosing them would), and reads the plan back from the page: the JSON line in #plan-json must
name the native build's vocabulary entry for the frame (web/tests/native_plans.json, which
tests/demo_drives.rs checks against the native engine), and the overlay canvas must hold the
plan's red line. Then plans the frame a few more times with the page's sample button, once more
with f16 weight storage (the same entry), and prints the load, shader compilation and
per-frame times.

    tools/web_page_test.py [--chromedriver /usr/bin/chromedriver] [--timeout 600] [--repeats 3]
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
import urllib.error
import urllib.request

ROOT = pathlib.Path(__file__).resolve().parent.parent
WEB = ROOT / "web"
# The frame the page plans (tools/build_web.sh also copies it to web/pkg/sample).
SAMPLE = "0002"
FRAME_FILES = ["CAM_L0.jpg", "CAM_F0.jpg", "CAM_R0.jpg", "ego.json"]
# The W3C name of an element reference.
ELEMENT = "element-6066-11e4-a52e-4f735466cecf"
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
    try:
        with urllib.request.urlopen(req, timeout=120) as r:
            return json.loads(r.read() or b"null")["value"]
    except urllib.error.HTTPError as e:
        sys.exit(f"FAIL: WebDriver {method} {path}: {e.code} {e.read().decode(errors='replace')[:2000]}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--chromedriver", default="/usr/bin/chromedriver")
    ap.add_argument("--timeout", type=float, default=600, help="seconds the page may take to plan")
    ap.add_argument("--repeats", type=int, default=3, help="plans after the first, for the timing")
    args = ap.parse_args()
    if not (WEB / "pkg" / "dsup_wgpu_web_bg.wasm").exists():
        sys.exit("web/pkg is missing: run tools/build_web.sh first")
    want = json.loads((WEB / "tests" / "native_plans.json").read_text())[SAMPLE]
    flags = json.loads((WEB / "webdriver.json").read_text())["goog:chromeOptions"]["args"]
    files = [ROOT / "examples" / "frames" / SAMPLE / f for f in FRAME_FILES]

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

        def script(code, *script_args):
            return call(base, "POST", s + "/execute/sync", {"script": code, "args": list(script_args)})

        def wait_for(states):
            started = time.time()
            state = None
            while time.time() - started < args.timeout:
                state = script("return document.body.dataset.state || null")
                if state in states:
                    return state
                time.sleep(0.25)
            return state

        def plan_shown():
            return json.loads(script("return document.getElementById('plan-json').textContent"))

        call(base, "POST", s + "/url", {"url": f"http://127.0.0.1:{port}/"})
        state = wait_for(("ready", "error"))
        if state != "ready":
            sys.exit(f"FAIL: the page did not get ready ({state!r}): "
                     + script("return document.getElementById('status').textContent"))
        chooser = call(base, "POST", s + "/element", {"using": "css selector", "value": "#images"})
        started = time.time()
        call(base, "POST", f"{s}/element/{chooser[ELEMENT]}/value",
             {"text": "\n".join(str(f) for f in files)})
        state = wait_for(("done", "error"))
        first_s = time.time() - started
        status = script("return document.getElementById('status').textContent")
        if state != "done":
            sys.exit(f"FAIL: the page ended in state {state!r}: {status}")
        page = script("""
            const c = document.getElementById('overlay');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let red = 0;
            for (let i = 0; i < d.length; i += 4) {
              if (d[i] === arguments[0][0] && d[i + 1] === arguments[0][1] && d[i + 2] === arguments[0][2]) red++;
            }
            return {red, width: c.width, height: c.height,
                    load: document.getElementById('load').textContent,
                    adapter: document.getElementById('adapter').textContent};
        """, list(PLAN_RGB))
        plan = plan_shown()
        print(f"adapter: {page['adapter']}")
        print(f"load: {page['load']}")
        print(f"first plan: {plan['ms']:.0f} ms (submit to plans back), {first_s:.1f} s from choosing "
              f"the files to the drawn plan; vocabulary entry {plan['vocab_index']}, score "
              f"{plan['score']}; overlay {page['width']}x{page['height']} with {page['red']} plan pixels")
        if plan["vocab_index"] != want["vocab_index"]:
            sys.exit(f"FAIL: the page planned entry {plan['vocab_index']}, the native build "
                     f"{want['vocab_index']}")
        if page["red"] < 50:
            sys.exit(f"FAIL: the overlay shows {page['red']} pixels of the plan's colour")
        times = []
        for _ in range(args.repeats):
            script("document.body.dataset.state = 'clicked'; document.getElementById('sample').click();")
            if wait_for(("done", "error")) != "done":
                sys.exit("FAIL: planning again ended in: "
                         + script("return document.getElementById('status').textContent"))
            again = plan_shown()
            if again["vocab_index"] != want["vocab_index"]:
                sys.exit(f"FAIL: planned again, the page chose {again['vocab_index']}")
            times.append(again["ms"])
        if times:
            times.sort()
            print(f"again x{len(times)}: median {times[len(times) // 2]:.0f} ms per frame "
                  f"(min {times[0]:.0f}, max {times[-1]:.0f}), same entry each time")
        # f16 weight storage: a new planner replaces the f32 one (which the page frees).
        script("document.getElementById('half').checked = true; "
               "document.body.dataset.state = 'clicked'; document.getElementById('sample').click();")
        if wait_for(("done", "error")) != "done":
            sys.exit("FAIL: planning with f16 weights ended in: "
                     + script("return document.getElementById('status').textContent"))
        half = plan_shown()
        half_load = script("return document.getElementById('load').textContent")
        print(f"f16 weights: load {half_load}; "
              f"plan {half['ms']:.0f} ms, vocabulary entry {half['vocab_index']}, score {half['score']}")
        if half["vocab_index"] != want["vocab_index"]:
            sys.exit(f"FAIL: with f16 weights the page chose {half['vocab_index']}")
        print("ok: the page's plan is the native build's (f32 and f16 weights), and it is drawn")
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
