"""The provisional prediction's latency with 0 and with N live-page watchers, in one run.

Starts the server binary once, runs `sqdm-client load` against it four times with the same
arguments, alternately with no watcher and with N server-sent-event readers on the load's sessions
(spread over them round robin, re-attached when an image ends and its session closes; every
second reader opens its stream and never reads it, as a stalled browser tab does). Prints the
runs' summary lines side by side. Standard library only.

usage: live_watchers_load.py SERVER_BIN CLIENT_BIN [WATCHERS] [-- LOAD ARGS...]
"""

import json
import re
import socket
import subprocess
import sys
import threading
import time
import urllib.request


def serve(server_bin):
    p = subprocess.Popen(
        [server_bin, "serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0",
         "--log-format", "json", "--session-rate", "0", "--key-rate", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    for line in p.stdout:
        f = json.loads(line).get("fields", {})
        if f.get("message") == "sqdm-learner serving":
            threading.Thread(target=lambda: [None for _ in p.stdout], daemon=True).start()
            return p, f["grpc_addr"], f["http_addr"]
    raise RuntimeError("the server did not start")


def watcher(http_addr, pick, stop, stalled, stats):
    """One browser: reads a session's event stream (or holds it open unread if `stalled`)."""
    host, port = http_addr.rsplit(":", 1)
    while not stop.is_set():
        sid = pick()
        if sid is None:
            time.sleep(0.1)
            continue
        try:
            s = socket.create_connection((host, int(port)), timeout=5)
            s.sendall(f"GET /v1/sessions/{sid}/live/events HTTP/1.1\r\nHost: {http_addr}\r\n"
                      "Accept: text/event-stream\r\n\r\n".encode())
            stats["opened"] += 1
            if stalled:
                # Never read: the server's socket buffer fills, its ring drops frames.
                while not stop.is_set() and sid in sessions_now(http_addr):
                    time.sleep(0.5)
            else:
                s.settimeout(1.0)
                while not stop.is_set():
                    try:
                        chunk = s.recv(65536)
                    except socket.timeout:
                        continue
                    if not chunk:
                        break
                    stats["bytes"] += len(chunk)
                    stats["frames"] += chunk.count(b"event: frame")
            s.close()
        except OSError:
            time.sleep(0.1)


def sessions_now(http_addr):
    try:
        with urllib.request.urlopen(f"http://{http_addr}/v1/sessions", timeout=5) as r:
            return [s["session_id"] for s in json.load(r)]
    except OSError:
        return []


def load(client_bin, grpc, args):
    out = subprocess.run([client_bin, "load", "--server", f"http://{grpc}", *args],
                         capture_output=True, text=True, check=True).stdout
    m = re.search(r"provisional p50/p99/max ([\d.]+)/([\d.]+)/([\d.]+) ms", out)
    s = re.search(r"server-side provisional p50/p99 <= ([\d.]+)/([\d.]+) ms", out)
    return out, m.groups() if m else None, s.groups() if s else None


def main(argv):
    server_bin, client_bin = argv[1:3]
    rest = argv[3:]
    n = int(rest.pop(0)) if rest and rest[0] != "--" else 20
    if rest and rest[0] == "--":
        rest.pop(0)
    args = rest or ["--microscopes", "4", "--duration", "30", "--pixels", "32",
                    "--line-period", "1"]
    server, grpc, http_addr = serve(server_bin)
    try:
        results = []
        # Alternated, so the machine's other load falls on both alike.
        for watchers in [0, n, 0, n]:
            stop = threading.Event()
            stats = {"opened": 0, "bytes": 0, "frames": 0}
            turn = [0]

            def pick():
                live = sessions_now(http_addr)
                if not live:
                    return None
                turn[0] += 1
                return live[turn[0] % len(live)]

            threads = [threading.Thread(target=watcher, daemon=True,
                                        args=(http_addr, pick, stop, i % 2 == 1, stats))
                       for i in range(watchers)]
            for t in threads:
                t.start()
            out, client_ms, server_ms = load(client_bin, grpc, args)
            stop.set()
            for t in threads:
                t.join(timeout=10)
            results.append((watchers, client_ms, server_ms, dict(stats), out))
        print(f"load {' '.join(args)}; {n} watchers = {n // 2 + n % 2} reading, {n // 2} stalled")
        print(f"{'watchers':>8} | {'provisional p50 / p99 / max (ms, client)':>40} | "
              f"{'server p50 / p99 <= (ms)':>24} | streams opened, frames read")
        for watchers, c, s, st, _ in results:
            print(f"{watchers:>8} | {' / '.join(c) if c else '?':>40} | "
                  f"{' / '.join(s) if s else '?':>24} | {st['opened']}, {st['frames']}")
        for watchers, *_, out in results:
            print(f"--- {watchers} watchers:\n{out.strip()}")
    finally:
        server.terminate()
        server.wait(timeout=10)


if __name__ == "__main__":
    main(sys.argv)
