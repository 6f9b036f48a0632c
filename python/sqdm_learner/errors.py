"""The exceptions the client raises: one hierarchy, rooted at :class:`SqdmError`.

- :class:`InvalidInput`: an argument refused here, before anything is sent (the message names
  it). Also a ``ValueError``.
- :class:`RpcError`: the server refused, in a subclass named after the gRPC status code, with the
  method, the code and the server's message (which names the offending field for
  INVALID_ARGUMENT), plus a hint for the codes a person at the microscope PC can act on. A
  refusal inside the Scan stream (a line or chunk the server did not take) is the same class
  with ``method == "Scan"`` and its ``line_index`` set; see :meth:`LineRejected.error`.
- :class:`ScanClosed` (and :class:`ReconnectFailed`): the Scan stream ended for good.
- :class:`ResponseTimeout`: nothing arrived in time; the stream is still usable.
"""

from __future__ import annotations

import grpc


class SqdmError(Exception):
    """Base class of every error this package raises."""


class InvalidInput(SqdmError, ValueError):
    """An argument this client refused before sending anything; the message names it."""


class RpcError(SqdmError):
    """A call failed with a gRPC status.

    Attributes:
        method: The RPC, e.g. ``"CreateSession"``.
        code: The :class:`grpc.StatusCode`.
        details: The server's (or the transport's) message.
        target: The address the client talks to.
        line_index: For a refusal inside the Scan stream, the line it was about; else None.
    """

    hint = ""

    def __init__(self, method: str, code: grpc.StatusCode, details: str, target: str = "",
                 line_index: int | None = None) -> None:
        self.method, self.code, self.details, self.target = method, code, details or "", target
        self.line_index = line_index
        what = method if line_index is None else f"{method} line {line_index}"
        msg = f"{what} failed: {code.name}: {self.details or '(no message)'}"
        if self.hint:
            msg += f" ({self.hint.format(target=target or 'the server')})"
        super().__init__(msg)


class InvalidArgument(RpcError, ValueError):
    """The request was malformed; the message names the field (INVALID_ARGUMENT). Also a
    ``ValueError``, as :class:`InvalidInput` is."""


class NotFound(RpcError):
    """No such session: unknown, closed, or evicted after its TTL (NOT_FOUND)."""

    hint = "the session is gone: create a new one"


class AlreadyExists(RpcError):
    """The affinity key asked for as session id is taken (ALREADY_EXISTS)."""


class PermissionDenied(RpcError):
    """Wrong or missing session token (PERMISSION_DENIED)."""

    hint = "the session token does not match the session id"


class Unauthenticated(RpcError):
    """The server needs an API key, or the one sent is wrong (UNAUTHENTICATED)."""

    hint = "the server needs an API key: pass api_key=... (sent as 'authorization: Bearer <key>')"


class ResourceExhausted(RpcError):
    """Too many sessions or requests; the message gives the limit (RESOURCE_EXHAUSTED)."""


class FailedPrecondition(RpcError):
    """The call is not possible yet, e.g. Predict before any line (FAILED_PRECONDITION)."""


class OutOfRange(RpcError):
    """A message above the server's size limit (OUT_OF_RANGE)."""


class Unavailable(RpcError):
    """The server could not be reached or went away (UNAVAILABLE)."""

    hint = "is sqdm-learner running at {target}, and does the address, TLS setting and port match?"


class DeadlineExceeded(RpcError):
    """No answer within the call's timeout (DEADLINE_EXCEEDED)."""

    hint = "no answer from {target} in time"


_BY_CODE: dict[grpc.StatusCode, type[RpcError]] = {
    grpc.StatusCode.INVALID_ARGUMENT: InvalidArgument,
    grpc.StatusCode.NOT_FOUND: NotFound,
    grpc.StatusCode.ALREADY_EXISTS: AlreadyExists,
    grpc.StatusCode.PERMISSION_DENIED: PermissionDenied,
    grpc.StatusCode.UNAUTHENTICATED: Unauthenticated,
    grpc.StatusCode.RESOURCE_EXHAUSTED: ResourceExhausted,
    grpc.StatusCode.FAILED_PRECONDITION: FailedPrecondition,
    grpc.StatusCode.OUT_OF_RANGE: OutOfRange,
    grpc.StatusCode.UNAVAILABLE: Unavailable,
    grpc.StatusCode.DEADLINE_EXCEEDED: DeadlineExceeded,
}


def from_status(method: str, code: grpc.StatusCode, details: str, target: str = "",
                line_index: int | None = None) -> RpcError:
    """The :class:`RpcError` subclass for a status code."""
    return _BY_CODE.get(code, RpcError)(method, code, details, target, line_index)


def from_grpc(method: str, err: grpc.RpcError, target: str = "") -> RpcError:
    """The :class:`RpcError` subclass for a raw ``grpc.RpcError``."""
    code = err.code() if hasattr(err, "code") else grpc.StatusCode.UNKNOWN
    details = err.details() if hasattr(err, "details") else str(err)
    return from_status(method, code, details or "", target)


class ScanClosed(SqdmError):
    """The Scan stream ended and cannot be resumed (e.g. the session is gone).

    Attributes:
        cause: The :class:`RpcError` that ended it, if any.
    """

    def __init__(self, message: str, cause: RpcError | None = None) -> None:
        super().__init__(message)
        self.cause = cause


class _ClosedByClient(ScanClosed):
    """The stream ended because this client closed it (iteration over the stream stops here)."""


class ReconnectFailed(ScanClosed):
    """The Scan stream broke and every reconnection attempt within the policy's bounds failed."""


class ResponseTimeout(SqdmError, TimeoutError):
    """No Scan response arrived within the time asked for. The stream itself is still usable."""
