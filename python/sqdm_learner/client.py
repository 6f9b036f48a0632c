"""The connection, the session and the resumable Scan stream."""

from __future__ import annotations

import queue
import random
import re
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Sequence

import grpc
import numpy as np
import numpy.typing as npt

from . import errors
from ._stubs import pb2, pb2_grpc
from .enums import PredictionKind
from .types import (
    Grid,
    LastLineStored,
    LinePrediction,
    LineRejected,
    PixelPrediction,
    Prediction,
    Resumed,
    ScanEvent,
    SessionConfig,
    SessionInfo,
    SessionSummary,
    finite_values,
    points_array,
)

#: The gRPC metadata a Kubernetes/Envoy deployment routes sessions by (deploy/k8s). The server
#: takes its value as the session id, so a session's id and its routing key are the same string.
AFFINITY_HEADER = "x-sqdm-session-id"
_AFFINITY_KEY = re.compile(r"^[A-Za-z0-9_-]{16,64}$")


@dataclass(frozen=True)
class ReconnectPolicy:
    """Bounded exponential backoff for re-opening a broken Scan stream (and retrying idempotent
    unary calls on UNAVAILABLE).

    The n-th wait is ``min(max_delay, initial_delay * multiplier**(n-1))`` times a random factor
    in [1 - jitter, 1]. It gives up after ``max_attempts`` attempts or once ``deadline`` seconds
    have passed since the stream broke, whichever comes first.
    """

    initial_delay: float = 0.1
    multiplier: float = 2.0
    max_delay: float = 2.0
    jitter: float = 0.2
    max_attempts: int = 20
    deadline: float = 30.0

    def delays(self) -> Iterator[float]:
        # One wait between two attempts: max_attempts attempts need max_attempts - 1 of them.
        d = self.initial_delay
        for _ in range(self.max_attempts - 1):
            yield d * (1.0 - self.jitter * random.random())
            d = min(self.max_delay, d * self.multiplier)


#: A policy that never reconnects.
NO_RECONNECT = ReconnectPolicy(max_attempts=0)


def _is_reset(code: grpc.StatusCode, details: str) -> bool:
    """A stream that died in transit (connection or HTTP/2 stream reset), not a server verdict."""
    if code == grpc.StatusCode.UNAVAILABLE:
        return True
    if code in (grpc.StatusCode.INTERNAL, grpc.StatusCode.UNKNOWN, grpc.StatusCode.CANCELLED):
        d = details.lower()
        return any(s in d for s in ("rst_stream", "stream removed", "socket closed", "connection reset",
                                    "broken pipe", "goaway"))
    return False


class Client:
    """A connection to one sqdm-learner (or to the router in front of several).

    Args:
        target: ``host:port`` of the gRPC listener, e.g. ``"127.0.0.1:50051"``.
        api_key: Sent as ``authorization: Bearer <key>`` (needed by CreateSession and
            ListSessions when the server has API keys).
        tls: Use TLS (the server's ``--tls-cert``). Implied by ``root_certificates``.
        root_certificates: PEM of the CA (or self-signed certificate) to trust; None = the
            system's roots.
        reconnect: Backoff for Scan streams and idempotent calls (GetSession, Predict,
            ListSessions) on UNAVAILABLE.
        max_message_bytes: gRPC message size limit both ways.

    Use as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        target: str,
        *,
        api_key: str | None = None,
        tls: bool = False,
        root_certificates: bytes | None = None,
        reconnect: ReconnectPolicy = ReconnectPolicy(),
        max_message_bytes: int = 16 << 20,
    ) -> None:
        self.target = target
        self.api_key = api_key
        self.reconnect = reconnect
        options = [
            ("grpc.max_receive_message_length", max_message_bytes),
            ("grpc.max_send_message_length", max_message_bytes),
            # Keeps a quiet Scan stream (a paused scan) alive through NAT and proxies.
            ("grpc.keepalive_time_ms", 30_000),
            ("grpc.keepalive_timeout_ms", 10_000),
            # gRPC's own reconnect backoff (default 1 s growing to 120 s) would outlast ours.
            ("grpc.initial_reconnect_backoff_ms", int(reconnect.initial_delay * 1000) or 100),
            ("grpc.min_reconnect_backoff_ms", int(reconnect.initial_delay * 1000) or 100),
            ("grpc.max_reconnect_backoff_ms", int(reconnect.max_delay * 1000) or 1000),
        ]
        if tls or root_certificates is not None:
            creds = grpc.ssl_channel_credentials(root_certificates=root_certificates)
            self.channel = grpc.secure_channel(target, creds, options=options)
        else:
            self.channel = grpc.insecure_channel(target, options=options)
        self.stub = pb2_grpc.LearnerStub(self.channel)

    def close(self) -> None:
        """Closes the channel (open streams end)."""
        self.channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_ready(self, timeout: float = 10.0) -> None:
        """Waits until the channel is connected.

        Raises:
            Unavailable: Not connected within ``timeout`` seconds.
        """
        try:
            grpc.channel_ready_future(self.channel).result(timeout=timeout)
        except grpc.FutureTimeoutError:
            raise errors.Unavailable(
                "connect", grpc.StatusCode.UNAVAILABLE, f"not connected within {timeout:g} s", self.target
            ) from None

    def auth_metadata(self) -> list[tuple[str, str]]:
        return [("authorization", f"Bearer {self.api_key}")] if self.api_key else []

    def _unary(self, method: str, request: Any, metadata: Sequence[tuple[str, str]], timeout: float,
               idempotent: bool) -> Any:
        delays = self.reconnect.delays() if idempotent else iter(())
        start = time.monotonic()
        while True:
            try:
                return getattr(self.stub, method)(request, metadata=list(metadata), timeout=timeout)
            except grpc.RpcError as e:
                err = errors.from_grpc(method, e, self.target)
                delay = next(delays, None) if err.code == grpc.StatusCode.UNAVAILABLE else None
                if delay is None or time.monotonic() - start + delay > self.reconnect.deadline:
                    raise err from None
                time.sleep(delay)

    def create_session(self, config: SessionConfig | pb2.SessionConfig, *, affinity_key: str | None = None,
                       timeout: float = 10.0) -> "Session":
        """Creates a session (the server fills in every default of ``config``).

        Args:
            config: A :class:`SessionConfig` (or the ``SessionConfig`` message itself).
            affinity_key: The ``x-sqdm-session-id`` to send (16-64 of [A-Za-z0-9_-]); it
                becomes the session id (prefixed ``rN-`` by a replica with a replica id; every
                later call sends the id returned). Default: 32 random hex digits.

        Raises:
            InvalidArgument: A bad config (the message names the field).
            AlreadyExists: ``affinity_key`` is taken.
            Unauthenticated: The server needs an API key.
            ResourceExhausted: Too many sessions, or a config beyond the server's limits
                (pixels per line, grid, inducing inputs, per-session memory; the message
                names the limit and its flag).
        """
        key = affinity_key or uuid.uuid4().hex
        if not _AFFINITY_KEY.match(key):
            raise errors.InvalidInput(f"affinity_key={key!r}: must be 16-64 characters of [A-Za-z0-9_-]")
        md = [(AFFINITY_HEADER, key), *self.auth_metadata()]
        if isinstance(config, SessionConfig):
            config = config.to_proto()
        resp = self._unary("CreateSession", pb2.CreateSessionRequest(config=config), md, timeout, False)
        # Later calls carry the id the server returned: a replica started with --replica-id
        # prefixes it (`r1-<key>`), and the router routes on that prefix.
        return Session(self, resp.session_id, resp.token, resp.config, resp.session_id)

    def attach(self, session_id: str, token: str, *, config: Any = None, affinity_key: str | None = None) -> "Session":
        """A handle on an existing session (e.g. after the control program restarted).

        The config is fetched with GetSession when not given; the affinity key defaults to the
        session id (what this client sent as ``x-sqdm-session-id`` when it created it).
        """
        s = Session(self, session_id, token, config, affinity_key or session_id)
        if config is None:
            s.config = s.info().config
        return s

    def list_sessions(self, *, timeout: float = 10.0) -> list[SessionSummary]:
        """Every live session of the server (needs the API key if the server has keys)."""
        resp = self._unary("ListSessions", pb2.ListSessionsRequest(), self.auth_metadata(), timeout, True)
        return [SessionSummary.from_proto(s) for s in resp.sessions]


class Session:
    """One scan's session. Keep ``id`` and ``token`` (the token is shown once) to reattach.

    As a context manager it closes the session on exit (a session already closed, or evicted,
    is not an error there); without one, call :meth:`close`.

    Every call carries ``x-sqdm-session-id: <affinity_key>`` (the session id the server returned)
    so a router sends it to the replica holding the session.
    """

    def __init__(self, client: Client, session_id: str, token: str, config: Any, affinity_key: str) -> None:
        self.client = client
        self.id = session_id
        self.token = token
        self.config = config
        self.affinity_key = affinity_key
        self.closed = False

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *exc: object) -> None:
        if self.closed:
            return
        try:
            self.close()
        except errors.NotFound:
            self.closed = True  # evicted or closed elsewhere: what exit asks for already holds

    def __repr__(self) -> str:
        return f"Session(id={self.id!r})"

    @property
    def grid(self) -> Grid:
        return Grid.from_proto(self.config.grid)

    def metadata(self) -> list[tuple[str, str]]:
        return [(AFFINITY_HEADER, self.affinity_key), *self.client.auth_metadata()]

    def info(self, *, timeout: float = 10.0) -> SessionInfo:
        """The session's config, state, hyperparameters and inducing inputs."""
        req = pb2.GetSessionRequest(session_id=self.id, token=self.token)
        return SessionInfo.from_proto(self.client._unary("GetSession", req, self.metadata(), timeout, True))

    def predict(self, points: npt.ArrayLike, *, timeout: float = 30.0) -> Prediction:
        """Predicts at ``points`` (shape (n, 2), nm) from the current model.

        Raises:
            InvalidInput: ``points`` is not a finite (n, 2) array.
            FailedPrecondition: No model yet (no line received), or the model cannot predict
                there.
            InvalidArgument: A point more than 1e12 nm from 0.
            ResourceExhausted: More points than the server's limit (``--max-points``).
        """
        pts = points_array(points)
        req = pb2.PredictRequest(
            session_id=self.id, token=self.token, points=[pb2.Point(x=float(x), y=float(y)) for x, y in pts]
        )
        return Prediction.from_proto(self.client._unary("Predict", req, self.metadata(), timeout, True))

    def predict_line(self, line: int, *, timeout: float = 30.0) -> Prediction:
        """Predicts the pixels of grid line ``line``."""
        return self.predict(self.grid.line_positions(line), timeout=timeout)

    def close(self, *, timeout: float = 10.0) -> None:
        """Ends the session; later calls on it raise :class:`NotFound`."""
        req = pb2.CloseSessionRequest(session_id=self.id, token=self.token)
        self.client._unary("CloseSession", req, self.metadata(), timeout, False)
        self.closed = True

    def scan(self, *, open_timeout: float = 10.0, reconnect: ReconnectPolicy | None = None) -> "ScanStream":
        """Opens the Scan stream (see :class:`ScanStream`), retrying an unreachable server with
        the policy's backoff.

        Raises:
            NotFound, PermissionDenied: Unknown session or wrong token.
            ReconnectFailed: The server could not be reached within the policy's bounds.
        """
        return ScanStream(self, open_timeout, self.client.reconnect if reconnect is None else reconnect)


_END = object()


class _Connection:
    """One gRPC Scan call: its request queue and the thread reading its responses."""

    def __init__(self, stream: "ScanStream") -> None:
        self.requests: queue.Queue = queue.Queue()
        s = stream.session
        self.requests.put(pb2.ScanRequest(open=pb2.OpenScan(session_id=s.id, token=s.token)))
        self.opened: queue.Queue = queue.Queue(maxsize=1)
        self.was_opened = False
        # Set by the reader if the stream ended before the ScanStream adopted it.
        self.died_unadopted = False
        self.call = s.client.stub.Scan(iter(self.requests.get, _END), metadata=s.metadata())
        self.reader = threading.Thread(target=stream._read, args=(self,), name="sqdm-scan-reader", daemon=True)
        self.reader.start()

    def end(self) -> None:
        self.requests.put(_END)



def _add_per_pixel(msg: Any, v: np.ndarray, valid: npt.ArrayLike | None,
                   feedforward: npt.ArrayLike | None) -> None:
    """Adds the optional per-pixel ``valid`` flags and ``feedforward`` to a ScanLine or ScanPixels
    message, each checked to have one entry per value (and the feedforward to be finite)."""
    if valid is not None:
        ok = np.asarray(valid, dtype=bool)
        if ok.shape != v.shape:
            raise errors.InvalidInput(f"valid has shape {ok.shape}, values {v.shape}")
        msg.valid.extend(ok.tolist())
    if feedforward is not None:
        ff = finite_values(feedforward, "feedforward")
        if ff.shape != v.shape:
            raise errors.InvalidInput(f"feedforward has shape {ff.shape}, values {v.shape}")
        msg.feedforward.extend(ff.tolist())

# The largest |V| the server accepts in a chunk (it refuses the chunk beyond).
_MAX_ABS_VOLTS = 100.0


@dataclass
class _PartialLine:
    """The line in progress as sent by chunks: what a resume sends again."""

    line_index: int
    values: list[float] = field(default_factory=list)
    valid: list[bool] = field(default_factory=list)
    masked: bool = False
    feedforward: list[float] = field(default_factory=list)
    budget_seconds: float = 0.0
    no_prediction: bool = False


class ScanStream:
    """The Scan stream of a session, resumed transparently when it breaks.

    Lines go out with :meth:`send_line`, partial lines with :meth:`send_pixels`; responses come
    back as events from :meth:`next`: :class:`LinePrediction`, :class:`PixelPrediction`,
    :class:`LineRejected`, :class:`LastLineStored`, and :class:`Resumed` after a reconnection.

    Reconnect and resume: when the stream fails with UNAVAILABLE, is reset in transit, or is
    ended by the server (a server shutting down ends streams with OK; the session survives if
    the server keeps a data dir), the stream is re-opened with the policy's bounded backoff.
    The new ``ScanOpened.lines_received`` says how many lines the server holds (lines
    0..lines_received-1 in a forward scan); every line sent with an index at or past it, and
    every line sent but not acknowledged by the old stream, is sent again in index order. The
    server answers resent lines like new ones. If the server says the session is gone or the
    token is wrong, or the policy's bounds run out, :meth:`next` raises :class:`ScanClosed` /
    :class:`ReconnectFailed`.

    Pixel chunks (:meth:`send_pixels`) are kept too, the line in progress's until the line is
    complete, then as that line until the server acknowledges it: after a re-open the server's
    ``ScanOpened`` says which line it holds a part of and how many pixels of it
    (``line_in_progress``, ``pixels_received``; a restarted server holds none). The pixels it
    lacks go again as one chunk (after the lines), from ``pixels_received`` or from pixel 0; a
    line completed by chunks and not acknowledged goes again as a line, as above. Chunks sent
    while the stream is re-opening are sent by the resume. The server acknowledges a chunk with
    its answer, but holds the line in progress in memory only (docs/design/durable-pixels.md): this
    resend is what makes an acknowledged pixel survive a restart of the server.

    The stream keeps every line sent (the last version of each index) for this; that is one
    image's worth of doubles.
    """

    def __init__(self, session: Session, open_timeout: float, policy: ReconnectPolicy) -> None:
        self.session = session
        self.policy = policy
        self.open_timeout = open_timeout
        self._lock = threading.Lock()
        self._events: queue.Queue = queue.Queue()
        self._sent: dict[int, Any] = {}
        self._unacked: dict[int, int] = {}
        # The line in progress as sent by chunks (see _PartialLine).
        self._partial: _PartialLine | None = None
        self._closing = False
        self._conn: _Connection | None = None
        self.reconnects = 0
        try:
            conn, opened = self._open_with_retry(reason="")
        except errors.ScanClosed as e:
            if e.cause is not None and not isinstance(e, errors.ReconnectFailed):
                raise e.cause from None  # NotFound, PermissionDenied, ...: the server's verdict
            raise
        self.opened = opened
        self._pixels_per_line = int(opened.pixels_per_line)
        with self._lock:
            self._conn = conn
            died = conn.died_unadopted
            if died:
                self._conn = None
        if died:
            threading.Thread(target=self._resume, args=("the stream ended right after it opened",),
                             daemon=True).start()

    # --- the public API ---------------------------------------------------------------------

    def send_line(
        self,
        line_index: int,
        values: npt.ArrayLike,
        *,
        valid: npt.ArrayLike | None = None,
        budget_seconds: float = 0.0,
        feedforward: npt.ArrayLike | None = None,
    ) -> None:
        """Sends one completed forward-scan line.

        Args:
            line_index: 0-based line of the grid (a line already sent is replaced).
            values: V per pixel, volts, ``pixels_per_line`` finite values.
            valid: Optional bools, False where the value is not to be trusted.
            budget_seconds: Time the server may spend refitting for this line (0 = default).
            feedforward: Optional: the feedforward the line was really scanned with, V per
                pixel (your own fallback, or a prediction other than the one served last); the
                server's lag correction then undoes that one. None = the mean it served.

        Raises:
            InvalidInput: Non-finite values, or ``valid`` or ``feedforward`` of a different
                length (checked here;
                the server checks the count against the grid).
            ScanClosed: The stream was closed or cannot be resumed.
        """
        v = finite_values(values)
        line = pb2.ScanLine(line_index=int(line_index), values=v.tolist(), budget_seconds=float(budget_seconds))
        _add_per_pixel(line, v, valid, feedforward)
        with self._lock:
            if self._closing:
                raise errors.ScanClosed("send_line on a closed ScanStream")
            self._sent[line.line_index] = line
            self._unacked[line.line_index] = self._unacked.get(line.line_index, 0) + 1
            if self._partial is not None and self._partial.line_index == line.line_index:
                self._partial = None  # the line replaces the pixels sent for it, as on the server
            if self._conn is not None:
                self._conn.requests.put(pb2.ScanRequest(line=line))
            # else: reconnecting; the resume sends it.

    def send_pixels(
        self,
        line_index: int,
        first_pixel: int,
        values: npt.ArrayLike,
        *,
        valid: npt.ArrayLike | None = None,
        feedforward: npt.ArrayLike | None = None,
        no_prediction: bool = False,
        budget_seconds: float = 0.0,
    ) -> None:
        """Sends a chunk of the line being scanned (any size down to one pixel), answered by a
        :class:`PixelPrediction` (unless ``no_prediction``) or a :class:`LineRejected`. The chunk
        that completes its line then goes on as a line would (provisional, then refined
        :class:`LinePrediction`).

        Args:
            line_index: The line in progress (a new line starts at pixel 0).
            first_pixel: Where the previous chunk of the line ended (no gap, no overlap).
            values: V per pixel, volts, finite.
            valid: Optional bools, one per value.
            feedforward: Optional V_FF each pixel was measured with, one per value, on every
                chunk of the line or on none: with the ESC's lag known
                (``session_config(pixel_dwell_s=, esc_tau_s=)``) the server undoes the lag with it.
            no_prediction: Store the chunk without an answer.
            budget_seconds: The line's fit budget if this chunk completes it (0 = default).

        After a reconnection the pixels of the line in progress the server lacks are sent
        again (see the class). Raises InvalidInput for non-finite values or mismatched lengths
        (checked here), ScanClosed when the stream is closed.
        """
        v = finite_values(values)
        chunk = pb2.ScanPixels(line_index=int(line_index), first_pixel=int(first_pixel), values=v.tolist(),
                               no_prediction=bool(no_prediction), budget_seconds=float(budget_seconds))
        _add_per_pixel(chunk, v, valid, feedforward)
        with self._lock:
            if self._closing:
                raise errors.ScanClosed("send_pixels on a closed ScanStream")
            self._keep(chunk)
            if self._conn is not None:
                self._conn.requests.put(pb2.ScanRequest(pixels=chunk))
            # else: reconnecting; the resume sends the pixels the server lacks.

    def next_pixel_prediction(self, *, timeout: float = 10.0,
                              on_other: Callable[[ScanEvent], None] | None = None) -> PixelPrediction:
        """The next :class:`PixelPrediction` within ``timeout`` seconds; other events go to
        ``on_other``.

        Raises:
            RpcError: The server refused the chunk: the subclass of its code
                (:class:`InvalidArgument`, :class:`FailedPrecondition`,
                :class:`ResourceExhausted`), with ``line_index`` and the server's message.
            ResponseTimeout, ScanClosed: As :meth:`next`.
        """
        deadline = time.monotonic() + timeout
        while True:
            ev = self.next(max(0.0, deadline - time.monotonic()))
            if isinstance(ev, PixelPrediction):
                return ev
            if isinstance(ev, LineRejected):
                raise ev.error(self.session.client.target)
            if on_other is not None:
                on_other(ev)

    def next(self, timeout: float) -> ScanEvent:
        """The next event.

        Raises:
            ResponseTimeout: Nothing within ``timeout`` seconds (the stream stays usable).
            ScanClosed, ReconnectFailed: The stream has ended for good (every later call too).
        """
        try:
            item = self._events.get(timeout=timeout)
        except queue.Empty:
            raise errors.ResponseTimeout(f"no Scan response within {timeout:g} s") from None
        if isinstance(item, errors.ScanClosed):
            self._events.put(item)
            raise item
        return item

    def next_prediction(self, *, kind: PredictionKind | str | None = None, target_line: int | None = None,
                        timeout: float = 30.0, on_other: Callable[[ScanEvent], None] | None = None
                        ) -> LinePrediction:
        """The next :class:`LinePrediction` matching ``kind``/``target_line``, within ``timeout``
        seconds overall; other events go to ``on_other`` (or are dropped)."""
        want = None if kind is None else PredictionKind.parse(kind, "kind")
        deadline = time.monotonic() + timeout
        while True:
            ev = self.next(max(0.0, deadline - time.monotonic()))
            if isinstance(ev, LinePrediction) and want in (None, ev.kind) and target_line in (None, ev.target_line):
                return ev
            if on_other is not None:
                on_other(ev)

    def close(self, timeout: float = 10.0) -> None:
        """Half-closes the stream and waits (at most ``timeout`` s) for the server to end it."""
        with self._lock:
            self._closing = True
            conn = self._conn
        if conn is not None:
            conn.end()
            conn.reader.join(timeout)
            if conn.reader.is_alive():
                conn.call.cancel()

    def events(self, timeout: float | None = None) -> Iterator[ScanEvent]:
        """The stream's events as they come, until :meth:`close` ends the stream (``for ev in
        scan`` is ``scan.events()``).

        Args:
            timeout: At most this long for each event, seconds; None waits as long as it takes.

        Raises:
            ResponseTimeout: No event within ``timeout`` (the stream stays usable).
            ScanClosed, ReconnectFailed: The stream ended other than by :meth:`close` (the
                session is gone, the server could not be reached again).
        """
        while True:
            try:
                if timeout is None:
                    item = self._events.get()
                    if isinstance(item, errors.ScanClosed):
                        self._events.put(item)
                        raise item
                    ev = item
                else:
                    ev = self.next(timeout)
            except errors._ClosedByClient:
                return
            yield ev

    def __iter__(self) -> Iterator[ScanEvent]:
        return self.events()

    def __enter__(self) -> "ScanStream":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- internals ----------------------------------------------------------------------------

    def _read(self, conn: _Connection) -> None:
        """Reader thread of one connection: events out, acknowledgements noted, reconnect on a break."""
        reason: str | None = None
        err: errors.RpcError | None = None
        try:
            for resp in conn.call:
                kind = resp.WhichOneof("kind")
                if kind == "opened":
                    if not conn.was_opened:
                        conn.was_opened = True
                        conn.opened.put(resp.opened)
                    continue
                ev: ScanEvent
                if kind == "prediction":
                    pred = LinePrediction.from_proto(resp.prediction)
                    if pred.kind is PredictionKind.PROVISIONAL:
                        self._ack(pred.source_line)
                    ev = pred
                elif kind == "error":
                    rej = LineRejected.from_proto(resp.error)
                    self._ack(rej.line_index)
                    ev = rej
                elif kind == "pixel_prediction":
                    ev = PixelPrediction.from_proto(resp.pixel_prediction)
                elif kind == "last_line":
                    ll = resp.last_line
                    ev = LastLineStored(ll.line_index, ll.lines_received, ll.model_version)
                    self._ack(ev.line_index)
                else:
                    continue
                self._events.put(ev)
            reason = "the server ended the stream"
        except grpc.RpcError as e:
            err = errors.from_grpc("Scan", e, self.session.client.target)
            reason = str(err)
        if not conn.was_opened:
            # The open itself failed: tell the opener.
            conn.opened.put(err or errors.ScanClosed(reason or "stream ended before ScanOpened"))
            return
        with self._lock:
            if self._closing:
                self._events.put(errors._ClosedByClient("the stream was closed"))
                return
            if self._conn is not conn:
                conn.died_unadopted = True  # the adopter sees it and resumes
                return
            self._conn = None
        if err is not None and not _is_reset(err.code, err.details):
            self._events.put(errors.ScanClosed(f"Scan stream ended: {err}", err))
            return
        self._resume(reason or "")

    def _keep(self, chunk: Any) -> None:
        """Notes a chunk sent (under the lock): appended to the line in progress if the server
        will take it (the same line, no gap, no overlap, values within its range), a line that
        it completes kept as a sent line until acknowledged."""
        n = len(chunk.values)
        if any(abs(v) > _MAX_ABS_VOLTS for v in chunk.values):
            return  # refused by the server: nothing to resend
        p = self._partial
        if p is None:
            if chunk.first_pixel != 0:
                return
        elif p.line_index != chunk.line_index or chunk.first_pixel != len(p.values):
            return
        elif bool(p.feedforward) != bool(chunk.feedforward):
            return  # feedforward on every chunk of a line or on none
        if self._pixels_per_line and chunk.first_pixel + n > self._pixels_per_line:
            return
        if p is None:
            p = self._partial = _PartialLine(chunk.line_index)
        p.values.extend(chunk.values)
        p.valid.extend(chunk.valid if chunk.valid else [True] * n)
        p.masked = p.masked or bool(chunk.valid)
        p.feedforward.extend(chunk.feedforward)
        p.budget_seconds, p.no_prediction = chunk.budget_seconds, chunk.no_prediction
        if len(p.values) == self._pixels_per_line:
            line = pb2.ScanLine(line_index=p.line_index, values=p.values, budget_seconds=p.budget_seconds)
            if p.masked:
                line.valid.extend(p.valid)
            line.feedforward.extend(p.feedforward)
            self._sent[p.line_index] = line
            self._unacked[p.line_index] = self._unacked.get(p.line_index, 0) + 1
            self._partial = None

    def _pixels_to_resend(self, opened: Any) -> Any | None:
        """The chunk with the pixels of the line in progress the server that sent ``opened``
        lacks (from ``pixels_received`` if it holds a part of the line, else from pixel 0)."""
        p = self._partial
        if p is None:
            return None
        start = opened.pixels_received if opened.line_in_progress == p.line_index else 0
        if start >= len(p.values):
            return None
        c = pb2.ScanPixels(line_index=p.line_index, first_pixel=start, values=p.values[start:],
                           no_prediction=p.no_prediction, budget_seconds=p.budget_seconds)
        if p.masked:
            c.valid.extend(p.valid[start:])
        c.feedforward.extend(p.feedforward[start:])
        return c

    def _ack(self, index: int) -> None:
        with self._lock:
            n = self._unacked.get(index, 0)
            if n <= 1:
                self._unacked.pop(index, None)
            else:
                self._unacked[index] = n - 1

    def _open_once(self) -> tuple[_Connection, Any]:
        try:
            conn = _Connection(self)
        except ValueError as e:  # grpc: "Cannot invoke RPC: Channel closed!"
            raise errors.ScanClosed(f"cannot open the Scan stream: {e} (the Client was closed)") from None
        try:
            got = conn.opened.get(timeout=self.open_timeout)
        except queue.Empty:
            conn.call.cancel()
            raise errors.DeadlineExceeded(
                "Scan", grpc.StatusCode.DEADLINE_EXCEEDED, f"no ScanOpened within {self.open_timeout:g} s",
                self.session.client.target,
            ) from None
        if isinstance(got, Exception):
            raise got
        return conn, got

    def _open_with_retry(self, reason: str) -> tuple[_Connection, Any]:
        """Opens a stream, retrying transport failures with the policy's backoff."""
        start = time.monotonic()
        delays = self.policy.delays()
        attempt = 0
        while True:
            attempt += 1
            try:
                conn, opened = self._open_once()
                self._last_attempt = attempt
                return conn, opened
            except errors.RpcError as e:
                retriable = _is_reset(e.code, e.details) or e.code == grpc.StatusCode.DEADLINE_EXCEEDED
                if not retriable:
                    raise errors.ScanClosed(f"cannot open the Scan stream: {e}", e) from None
                last: errors.SqdmError = e
            except errors.ScanClosed as e:
                if "Client was closed" in str(e):
                    raise
                last = e  # ended with OK before ScanOpened (a server draining)
            delay = next(delays, None)
            if delay is None or time.monotonic() - start + delay > self.policy.deadline:
                why = f" after {reason}" if reason else ""
                raise errors.ReconnectFailed(
                    f"could not (re)open the Scan stream{why}: {attempt} attempts in "
                    f"{time.monotonic() - start:.1f} s, last: {last}",
                    last if isinstance(last, errors.RpcError) else None,
                ) from None
            with self._lock:
                if self._closing:
                    raise errors.ScanClosed("the stream was closed while reconnecting")
            time.sleep(delay)

    def _resume(self, reason: str) -> None:
        """Re-opens after a break and sends what the server lacks (in the dead stream's thread)."""
        if self.policy.max_attempts <= 0:
            self._events.put(errors.ScanClosed(f"Scan stream ended ({reason}); reconnection is off"))
            return
        try:
            conn, opened = self._open_with_retry(reason)
        except errors.ScanClosed as e:
            self._events.put(e)
            return
        with self._lock:
            if self._closing:
                conn.end()
                return
            resend = sorted(i for i in self._sent if i >= opened.lines_received or i in self._unacked)
            for i in resend:
                self._unacked[i] = 1  # sends on the dead stream will never be acknowledged
                conn.requests.put(pb2.ScanRequest(line=self._sent[i]))
            chunk = self._pixels_to_resend(opened)
            if chunk is not None:
                conn.requests.put(pb2.ScanRequest(pixels=chunk))
            resent_pixels = None if chunk is None else (chunk.line_index, chunk.first_pixel, len(chunk.values))
            self._conn = conn
            self.opened = opened
            self.reconnects += 1
            died = conn.died_unadopted
            if died:
                self._conn = None
        self._events.put(Resumed(opened.lines_received, opened.last_line_index, tuple(resend),
                                 getattr(self, "_last_attempt", 1), reason, opened.line_in_progress,
                                 opened.pixels_received, resent_pixels))
        if died:
            self._resume("the stream ended right after it re-opened")
