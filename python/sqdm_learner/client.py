"""The connection and the session; the Scan stream is in :mod:`.scan`."""

from __future__ import annotations

import re
import time
import uuid
from typing import Any, Sequence

import grpc
import numpy.typing as npt

from . import errors
from ._stubs import pb2, pb2_grpc
from .reconnect import ReconnectPolicy
from .scan import ScanStream
from .types import (
    Grid,
    Prediction,
    SessionConfig,
    SessionInfo,
    SessionSummary,
    points_array,
)

#: The gRPC metadata a Kubernetes/Envoy deployment routes sessions by (deploy/k8s). The server
#: takes its value as the session id, so a session's id and its routing key are the same string.
AFFINITY_HEADER = "x-sqdm-session-id"
_AFFINITY_KEY = re.compile(r"^[A-Za-z0-9_-]{16,64}$")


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
                       prior: "Session | tuple[str, str] | None" = None,
                       prior_map: npt.ArrayLike | None = None,
                       timeout: float = 10.0) -> "Session":
        """Creates a session (the server fills in every default of ``config``).

        Args:
            config: A :class:`SessionConfig` (or the ``SessionConfig`` message itself).
            prior: Prime the session with another session's scan (the other dip of the same
                image, same grid): a :class:`Session` or ``(session_id, token)``; its lines
                become this session's prior map (docs/design/primed-dips.md).
            prior_map: Prime it with a map instead: ``(lines, pixels_per_line)`` volts, NaN
                where not measured.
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
        req = pb2.CreateSessionRequest(config=config)
        if prior is not None and prior_map is not None:
            raise errors.InvalidInput("prior and prior_map are exclusive: pass one")
        if prior is not None:
            sid, token = (prior.id, prior.token) if isinstance(prior, Session) else prior
            req.prior_session.session_id = str(sid)
            req.prior_session.token = str(token)
        if prior_map is not None:
            import numpy as np

            m = np.asarray(prior_map, dtype=np.float64)
            g = req.config.grid
            if m.shape != (g.lines, g.pixels_per_line):
                raise errors.InvalidInput(
                    f"prior_map has shape {m.shape}, expected (lines, pixels_per_line) = "
                    f"({g.lines}, {g.pixels_per_line})")
            flat = m.ravel()
            ok = np.isfinite(flat)
            req.config.prior.values.extend(np.where(ok, flat, 0.0).tolist())
            if not ok.all():
                req.config.prior.valid.extend(ok.tolist())
        resp = self._unary("CreateSession", req, md, timeout, False)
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
