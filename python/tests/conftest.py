"""Shared fixtures: the real `sqdm-learner serve` binary on loopback, and a cuttable TCP proxy.

The binary is `$SQDM_LEARNER_BIN` (scripts/test-python-client.sh builds it and sets it), else
`$CARGO_TARGET_DIR/debug/sqdm-learner`. Servers listen on 127.0.0.1 only; each is stopped by its
PID (SIGTERM, then SIGKILL after a bounded wait), and dies with the test process if that is
killed: it is started through util-linux's `setpriv --pdeathsig KILL`, which sets
PR_SET_PDEATHSIG and execs the server. (No `preexec_fn`: Python code between fork and exec in a
process with threads, as pytest with gRPC and reader threads is, can deadlock the child before
it ever prints its address.)
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import threading
import urllib.error
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples" / "python"
STARTUP_SECONDS = 120.0  # a bound on the serving line, not a speed claim: generous for a loaded machine
DRAIN_SECONDS = 3.0


def find_binary() -> Path:
    env = os.environ.get("SQDM_LEARNER_BIN")
    if env:
        return Path(env)
    target = Path(os.environ.get("CARGO_TARGET_DIR") or ROOT / "target")
    return target / "debug" / "sqdm-learner"


class DeadAddress:
    """A loopback address where nothing listens, reserved while the object lives: its socket is
    bound but never listens, so connections are refused and no other process can take the port
    (a port picked and released could be bound by another test's server in between)."""

    def __init__(self) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.addr = f"127.0.0.1:{self.sock.getsockname()[1]}"

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def dead_address():
    d = DeadAddress()
    try:
        yield d.addr
    finally:
        d.close()


def port_of(addr: str) -> int:
    """The port of a `host:port` a server reported in its "serving" line."""
    return int(addr.rsplit(":", 1)[1])


def die_with_parent(argv: list[str]) -> list[str]:
    """``argv`` run so that the child gets SIGKILL when this process dies (where setpriv exists)."""
    setpriv = shutil.which("setpriv")
    return [setpriv, "--pdeathsig", "KILL", "--", *argv] if setpriv else argv


def parse_serving(line: str) -> tuple[str, str]:
    """The addresses from the JSON (or, failing that, text) "sqdm-learner serving" log line."""
    line = re.sub(r"\x1b\[[0-9;]*m", "", line)
    try:
        fields = json.loads(line).get("fields", {})
        return fields["grpc_addr"], fields["http_addr"]
    except (ValueError, KeyError, AttributeError):
        g = re.search(r"grpc_addr=(\S+)", line)
        h = re.search(r"http_addr=(\S+)", line)
        if not (g and h):
            raise AssertionError(f"cannot parse addresses from {line!r}") from None
        return g.group(1), h.group(1)


class Server:
    """A `sqdm-learner serve` child process and what it logged."""

    def __init__(self, cwd: Path, *extra: str, grpc_port: int = 0, drain: float = DRAIN_SECONDS) -> None:
        binary = find_binary()
        assert binary.exists(), f"{binary} not found: build it (scripts/test-python-client.sh does)"
        self.lines: list[str] = []
        self.drain = drain
        self._ready = threading.Event()
        self.grpc_addr: str | None = None
        self.http_addr: str | None = None
        env = {k: v for k, v in os.environ.items() if not k.startswith("SQDM_")}
        env["RUST_LOG"] = "info"
        self.proc = subprocess.Popen(
            die_with_parent(
                [str(binary), "serve", "--grpc-addr", f"127.0.0.1:{grpc_port}", "--http-addr", "127.0.0.1:0",
                 "--log-format", "json", "--drain-seconds", str(drain), "--unready-grace-seconds", "0.2",
                 "--fit-threads", "1", "--max-sessions", "8", *extra]),
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=cwd,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        if not self._ready.wait(STARTUP_SECONDS) or self.grpc_addr is None:
            self.kill()
            raise AssertionError("server did not report its addresses:\n" + self.log())

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            if self.grpc_addr is None and "sqdm-learner serving" in line:
                self.grpc_addr, self.http_addr = parse_serving(line)
                self._ready.set()
        self._ready.set()

    def log(self) -> str:
        return "\n".join(self.lines[-40:])

    def http_get(self, path: str) -> tuple[int, str]:
        try:
            with urllib.request.urlopen(f"http://{self.http_addr}{path}", timeout=5) as r:
                return r.status, r.read().decode()
        except urllib.error.HTTPError as e:
            return e.code, e.read().decode()

    def stop(self) -> int:
        """SIGTERM, then SIGKILL if it has not exited within its drain time + 5 s; the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(self.drain + 5)
            except subprocess.TimeoutExpired:
                self.kill()
        return self.proc.wait(5)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):
    srv = Server(tmp_path_factory.mktemp("server"))
    try:
        yield srv
    finally:
        srv.kill()


@pytest.fixture
def start_server(tmp_path: Path):
    """Starts servers for one test (`start_server(*flags, grpc_port=...)`); all stopped after it."""
    started: list[Server] = []

    def start(*extra: str, grpc_port: int = 0) -> Server:
        # Port 0 lets the server pick (it says which in its "serving" line); a restart passes
        # the port the first run reported, freed by its exit.
        s = Server(tmp_path, *extra, grpc_port=grpc_port)
        started.append(s)
        return s

    yield start
    for s in started:
        s.kill()


class CutProxy:
    """A loopback TCP proxy whose open connections can be reset at once (`cut`), while it keeps
    accepting new ones: a network blip between the control PC and the server."""

    def __init__(self, upstream: str) -> None:
        host, port = upstream.rsplit(":", 1)
        self.upstream = (host, int(port))
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(16)
        self.addr = f"127.0.0.1:{self.sock.getsockname()[1]}"
        self.accepted = 0
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        self._closed = False
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self._closed:
            try:
                down, _ = self.sock.accept()
            except OSError:
                return
            try:
                up = socket.create_connection(self.upstream, timeout=5)
            except OSError:
                down.close()
                continue
            with self._lock:
                self.accepted += 1
                self._conns += [down, up]
            for a, b in ((down, up), (up, down)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def cut(self) -> None:
        """Resets every open connection (RST, not FIN)."""
        with self._lock:
            conns, self._conns = self._conns, []
        for c in conns:
            try:
                c.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                # shutdown wakes the pump blocked in recv (a bare close from another thread would
                # not); the close with linger 0 then resets.
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            c.close()

    def close(self) -> None:
        self._closed = True
        self.sock.close()
        self.cut()


@pytest.fixture
def cut_proxy():
    proxies: list[CutProxy] = []

    def make(upstream: str) -> CutProxy:
        p = CutProxy(upstream)
        proxies.append(p)
        return p

    yield make
    for p in proxies:
        p.close()
