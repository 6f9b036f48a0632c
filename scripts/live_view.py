"""The live page in a real browser: headless Chromium driven over the DevTools protocol.

Starts the real server binary with an API key, a simulated scan against it (the pixel path, at
wall-clock pace, so lines arrive while the page is open), opens the session's live page and
checks from the page's script and DOM:
  - an unauthorised request (no key, a wrong key; by HTTP and in the browser) sees nothing;
  - the page shows the session's lines as they arrive (its count matches the JSON session
    view's lines_received at several moments of the scan) and the line in progress pixel by pixel;
  - the +-2 sigma band is drawn (band pixels on the canvas);
  - a reload restores the state (after the scan, exactly: the same lines, predictions and fits);
and saves screenshots. Any failed check makes the exit code non-zero.

usage: live_view.py SERVER_BIN CLIENT_BIN CHROMIUM WORK_DIR
env:   SQDM_LIVE_SCAN_ARGS  extra `sqdm-client scan` arguments (default: a small R1 scan)
       SQDM_LIVE_SHOT       also save the mid-scan screenshot here (docs)
"""

import base64
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request

import websocket

KEY = "live-view-test-key"
WAIT = 90.0
failures = []


def check(ok, what):
    print(("ok   " if ok else "FAIL ") + what, flush=True)
    if not ok:
        failures.append(what)
    return ok


def wait_for(what, fn, timeout=WAIT, every=0.1):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = fn()
        if v:
            return v
        time.sleep(every)
    raise RuntimeError(f"timed out after {timeout:.0f} s waiting for {what}")


def http(url, key=KEY, auth=None):
    req = urllib.request.Request(url)
    if auth is not None:
        req.add_header("Authorization", auth)
    elif key is not None:
        req.add_header("Authorization", f"Bearer {key}")
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.read(200_000)
    except urllib.error.HTTPError as e:
        return e.code, e.read()


class Cdp:
    """One DevTools target: commands by id, events kept for the waits."""

    def __init__(self, ws_url):
        self.ws = websocket.create_connection(ws_url, timeout=WAIT, suppress_origin=True)
        self.next = 0
        # The page's uncaught exceptions and console errors, shown when a check fails.
        self.errors = []

    def send(self, method, **params):
        self.next += 1
        mid = self.next
        self.ws.send(json.dumps({"id": mid, "method": method, "params": params}))
        while True:
            m = json.loads(self.ws.recv())
            if m.get("method") == "Runtime.exceptionThrown":
                self.errors.append(m["params"]["exceptionDetails"].get("exception", {})
                                   .get("description", str(m["params"])))
            elif m.get("method") == "Runtime.consoleAPICalled" and m["params"]["type"] == "error":
                self.errors.append(str(m["params"]["args"]))
            if m.get("id") == mid:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m.get("result", {})

    def eval(self, expr):
        r = self.send("Runtime.evaluate", expression=expr, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expr}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def navigate(self, url):
        self.send("Page.navigate", url=url)
        wait_for(f"{url} to load", lambda: self.eval("document.readyState") == "complete")

    def screenshot(self, path):
        data = self.send("Page.captureScreenshot", format="png", captureBeyondViewport=True)["data"]
        with open(path, "wb") as f:
            f.write(base64.b64decode(data))
        print(f"     screenshot {path} ({os.path.getsize(path)} bytes)")


def start_server(server_bin, work):
    env = dict(os.environ, SQDM_API_KEY=KEY, RUST_LOG="info")
    log = open(os.path.join(work, "server.log"), "w")
    p = subprocess.Popen(
        [server_bin, "serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0",
         "--log-format", "json"],
        env=env, stdout=subprocess.PIPE, stderr=log, text=True)
    end = time.monotonic() + WAIT
    while time.monotonic() < end:
        line = p.stdout.readline()
        if not line:
            raise RuntimeError("the server exited before serving (see server.log)")
        log.write(line)
        f = json.loads(line).get("fields", {})
        if f.get("message") == "sqdm-learner serving":
            # Keep draining the log so the server never blocks on a full pipe.
            threading.Thread(target=lambda: shutil.copyfileobj(p.stdout, log), daemon=True).start()
            return p, f["grpc_addr"], f["http_addr"]
    raise RuntimeError("the server did not say it serves")


def start_chromium(chromium, profile):
    p = subprocess.Popen(
        [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
         "--no-first-run", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", "--disable-dev-shm-usage", f"--user-data-dir={profile}",
         "--remote-debugging-port=0", "--window-size=1300,1000", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    port_file = os.path.join(profile, "DevToolsActivePort")
    wait_for("Chromium's DevTools port", lambda: os.path.exists(port_file)
             and open(port_file).read().strip())
    port = open(port_file).read().split()[0]
    return p, f"http://127.0.0.1:{port}"


def new_page(devtools):
    req = urllib.request.Request(f"{devtools}/json/new?about:blank", method="PUT")
    with urllib.request.urlopen(req, timeout=10) as r:
        target = json.load(r)
    page = Cdp(target["webSocketDebuggerUrl"])
    page.send("Page.enable")
    page.send("Runtime.enable")
    page.send("Network.enable")
    page.send("Emulation.setDeviceMetricsOverride", width=1300, height=1000,
              deviceScaleFactor=1, mobile=False)
    return page


STATE = """(() => { const s = window.sqdmLive && window.sqdmLive.state;
  if (!s || !s.snapshots) return null;
  const d = window.sqdmLive.drawn;
  return { lines: s.lines.size, preds: s.preds.size, fits: s.fits.size, snapshots: s.snapshots,
    domLines: Number(document.getElementById('summary').dataset.lines || -1),
    rows: d.tableRows, mapRows: d.maps.measured || 0, band: d.band.points,
    pixels: s.pixels ? s.pixels.values.filter((v) => v !== null).length : null,
    closed: s.closed }; })()"""

# Pixels of the +-2 sigma band's fill (blue at 25 % over white) on the line plot.
BAND_PIXELS = """(() => { const c = document.getElementById('line-plot');
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n = 0;
  for (let i = 0; i < d.length; i += 4) {
    const [r, g, b] = [d[i], d[i + 1], d[i + 2]];
    if (d[i + 3] > 0 && b > 200 && b - r > 25 && b - g > 10 && r > 150) n++;
  }
  return n; })()"""

EVERYTHING = """JSON.stringify((() => { const s = window.sqdmLive.state;
  // A frame carries its place in the feed (seq, type), a snapshot's entries do not.
  const bare = (v) => { const { seq, type, ...rest } = v; return rest; };
  const sorted = (m) => [...m].sort((a, b) => a[0] - b[0]).map(([k, v]) => [k, bare(v)]);
  return [sorted(s.lines), sorted(s.preds), sorted(s.fits)]; })())"""


def main(argv):
    server_bin, client_bin, chromium, work = argv[1:5]
    os.makedirs(work, exist_ok=True)
    shot = os.environ.get("SQDM_LIVE_SHOT")
    scan_args = os.environ.get(
        "SQDM_LIVE_SCAN_ARGS",
        "--surface r1 --ff fitc-pixel --pixels 24 --pitch-nm 0.1 --scan-time 36 --real-time").split()
    procs, pages = [], []
    profile = tempfile.mkdtemp(prefix="sqdm-live-chromium-")
    try:
        server, grpc, http_addr = start_server(server_bin, work)
        procs.append(server)
        base = f"http://{http_addr}"
        scan_log = open(os.path.join(work, "scan.log"), "w")
        scan = subprocess.Popen(
            [client_bin, "scan", "--server", f"http://{grpc}", "--out",
             os.path.join(work, "scan-out"), "--keep-session", *scan_args],
            env=dict(os.environ, SQDM_API_KEY=KEY), stdout=scan_log, stderr=subprocess.STDOUT)
        procs.append(scan)

        def sessions():
            status, body = http(f"{base}/v1/sessions")
            return json.loads(body) if status == 200 else []

        sid = wait_for("the scan's session", lambda: (sessions() or [{}])[0].get("session_id"))
        view = lambda: json.loads(http(f"{base}/v1/sessions/{sid}")[1])
        grid_lines, ppl = view()["lines"], view()["pixels_per_line"]
        live = f"{base}/v1/sessions/{sid}/live"
        print(f"     session {sid}, {grid_lines} lines, page {live}")

        # Unauthorised: no key, a wrong key, a malformed one: 401 and nothing of the session.
        for name, kw in [("no key", {"key": None}), ("a wrong key", {"key": "not-the-key"}),
                         ("a wrong Basic password", {"auth": "Basic " + base64.b64encode(
                             b"viewer:nope").decode()})]:
            for path in ["/live", "/live/events", ""]:
                status, body = http(f"{base}/v1/sessions/{sid}{path}", **kw)
                check(status == 401 and b"measured" not in body and b"<canvas" not in body
                      and sid.encode() not in body,
                      f"{name}: GET /v1/sessions/<id>{path} is 401 and shows nothing ({status})")
        status, body = http(f"{base}/v1/live", key=None)
        check(status == 401 and sid.encode() not in body, f"no key: the index is 401 ({status})")
        # The key as a browser sends it after asking (Basic, the key as password) is accepted.
        status, _ = http(f"{base}/v1/live",
                         auth="Basic " + base64.b64encode(f"viewer:{KEY}".encode()).decode())
        check(status == 200, f"the key as a Basic password opens the index ({status})")

        chrome, devtools = start_chromium(chromium, profile)
        procs.append(chrome)
        stranger = new_page(devtools)
        stranger.send("Page.navigate", url=live)
        time.sleep(0)  # the navigation's answer is the 401 page; wait for it to settle
        wait_for("the unauthorised page", lambda: stranger.eval("document.readyState") == "complete")
        seen = stranger.eval("""({ live: typeof window.sqdmLive, canvases:
            document.querySelectorAll('canvas').length, text: document.body ? document.body.innerText : '' })""")
        check(seen["live"] == "undefined" and seen["canvases"] == 0 and sid not in seen["text"],
              f"in the browser without the key the page shows nothing ({seen})")

        page = new_page(devtools)
        pages.append(page)
        page.send("Network.setExtraHTTPHeaders", headers={"Authorization": f"Bearer {KEY}"})
        page.navigate(live)
        wait_for("the first snapshot", lambda: page.eval(STATE))

        # Lines as they arrive: the page's count equals the JSON view's at distinct moments.
        matched, partial, band_seen = set(), None, 0
        end = time.monotonic() + WAIT * 3
        shot_taken = False
        while time.monotonic() < end and scan.poll() is None and not (shot_taken and len(matched) >= 6):
            before = view()["lines_received"]
            st = page.eval(STATE)
            after = view()["lines_received"]
            if st and before == after == st["lines"] == st["domLines"] and st["lines"] > 0:
                matched.add(st["lines"])
            if st and st["pixels"] is not None and 0 < st["pixels"] < ppl:
                partial = partial or st["pixels"]
            if st and st["band"] == ppl:
                band_seen = max(band_seen, page.eval(BAND_PIXELS))
            if not shot_taken and st and st["lines"] >= grid_lines // 2 and st["band"] > 0:
                page.screenshot(os.path.join(work, "live-mid-scan.png"))
                if shot:
                    shutil.copy(os.path.join(work, "live-mid-scan.png"), shot)
                shot_taken = True
            time.sleep(0.05)
        check(len(matched) >= 3,
              f"the page's line count matched the session view's at distinct moments: {sorted(matched)}")
        check(partial is not None, f"the line in progress was shown pixel by pixel ({partial} pixels)")
        check(band_seen >= 10, f"the +-2 sigma band is drawn over the line ({band_seen} band pixels)")

        # A reload mid-scan restores the state from the session.
        st0 = page.eval(STATE)
        page.navigate(live)
        st1 = wait_for("the snapshot after a reload", lambda: page.eval(STATE))
        check(st1["snapshots"] == 1 and st1["lines"] >= st0["lines"] and st1["preds"] >= st0["preds"]
              and st1["fits"] >= st0["fits"] and st1["lines"] > 0,
              f"a reload mid-scan restores the state ({st0} -> {st1})")

        # After the scan: the page has every line, and a reload reproduces it exactly.
        code = scan.wait(timeout=WAIT * 4)
        check(code == 0, f"the scan finished (exit {code}; see scan.log)")
        wait_for("the session's last fit", lambda: not view()["fitting"], timeout=WAIT)
        v = view()
        final = wait_for("the page's last line", lambda: (lambda s: s if s and s["lines"] ==
                         v["lines_received"] else None)(page.eval(STATE)))
        check(final["lines"] == v["lines_received"] == grid_lines and final["rows"] == grid_lines
              and final["mapRows"] == grid_lines,
              f"the page shows all {grid_lines} lines, as the session view says ({final})")
        time.sleep(0.5)  # frames of the last fit
        before = page.eval(EVERYTHING)
        page.screenshot(os.path.join(work, "live-complete.png"))
        page.navigate(live)
        wait_for("the snapshot after the last reload", lambda: page.eval(STATE))
        after = page.eval(EVERYTHING)
        check(before == after, f"a reload after the scan restores the same lines, predictions and "
              f"fits ({len(before)} bytes of state)")
        band = page.eval(BAND_PIXELS)
        check(band >= 10, f"after the reload the band is drawn again ({band} band pixels)")
        status, body = http(f"{base}/v1/live")
        check(status == 200 and sid.encode() in body and f'data-lines="{grid_lines}"'.encode() in body,
              "the index lists the session with its lines")
    except Exception as e:  # noqa: BLE001 (any error is a failed check, with its message)
        check(False, f"the test ran to its end: {e}")
        for p in pages:
            try:
                status = p.eval("(document.getElementById('status') || {}).textContent")
                print(f"     page status: {status!r}, errors: {p.errors}")
            except Exception as why:  # noqa: BLE001
                print(f"     page not readable: {why}")
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
        shutil.rmtree(profile, ignore_errors=True)
    if failures:
        print(f"live view: {len(failures)} check(s) failed")
        return 1
    print("live view: all checks passed")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
