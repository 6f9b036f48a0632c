"""The resumable Scan stream: lines and pixel chunks out, predictions in, re-opened and resumed
after a broken connection or a server restart."""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Iterator

import grpc
import numpy as np
import numpy.typing as npt

from . import errors
from ._stubs import pb2
from .enums import PredictionKind
from .reconnect import ReconnectPolicy, _is_reset
from .types import (
    LastLineStored,
    LinePrediction,
    LineRejected,
    PixelPrediction,
    Resumed,
    ScanEvent,
    finite_values,
)

if TYPE_CHECKING:
    from .client import Session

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
