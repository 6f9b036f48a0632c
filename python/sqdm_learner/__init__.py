"""Python client of sqdm-learner: online sparse-GP feedforward for scanning quantum dot microscopy.

    import numpy as np
    import sqdm_learner as sq

    config = sq.SessionConfig(sq.Grid(64, 64, 2.5, 2.5), method=sq.Method.FITC)
    with sq.Client("127.0.0.1:50051", api_key=None) as client:
        with client.create_session(config) as session:   # closed on exit
            with session.scan() as scan:
                scan.send_line(0, np.full(64, -0.6))
                p = scan.next_prediction(kind=sq.PredictionKind.PROVISIONAL, timeout=10)
                print(p.predictor, p.mean, p.std)
            print(session.info().last_fit.hyperparameters)

Kinds, predictors, methods and states are ``str`` enums (:mod:`sqdm_learner.enums`):
``p.kind is sq.PredictionKind.REFINED``, and ``p.kind == "refined"`` holds too. A
:class:`ScanStream` is iterable (``for event in scan``) until it is closed. Every refusal is an
:class:`SqdmError`: an argument refused here is :class:`InvalidInput`, the server's refusal
(of a call, or of a line or chunk in the stream) the :class:`RpcError` subclass of its code.

Arrays in and out are numpy float64; units are the proto's (nm, V, V^2, s). The raw messages
(``sqdm_learner.pb2``) and stubs (``sqdm_learner.pb2_grpc``) are generated from
proto/sqdm/learner/v1/learner.proto when the package is built and ship inside it.
"""

from ._stubs import pb2, pb2_grpc
from ._stubs import source as _source
from .enums import Dip, FeedforwardPolicy, GuardReason, KernelForm, Method, PredictionKind, Predictor, SessionState
from .client import AFFINITY_HEADER, Client, Session
from .reconnect import NO_RECONNECT, ReconnectPolicy
from .scan import ScanStream
from .errors import (
    AlreadyExists,
    DeadlineExceeded,
    FailedPrecondition,
    InvalidArgument,
    InvalidInput,
    NotFound,
    OutOfRange,
    PermissionDenied,
    ReconnectFailed,
    ResourceExhausted,
    ResponseTimeout,
    RpcError,
    ScanClosed,
    SqdmError,
    Unauthenticated,
    Unavailable,
)
from .types import (
    FitSummary,
    Grid,
    Hyperparameters,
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
    session_config,
)

__version__ = "0.1.0"
#: sha256 of the learner.proto the bundled stubs were generated from.
PROTO_SHA256: str = _source.PROTO_SHA256

__all__ = [
    "Dip", "FeedforwardPolicy", "GuardReason", "InvalidInput", "KernelForm", "Method", "PredictionKind",
    "Predictor", "SessionConfig", "SessionState",
    "AFFINITY_HEADER", "NO_RECONNECT", "PROTO_SHA256", "AlreadyExists", "Client", "DeadlineExceeded",
    "FailedPrecondition", "FitSummary", "Grid", "Hyperparameters", "InvalidArgument", "LastLineStored",
    "LinePrediction", "LineRejected", "NotFound", "OutOfRange", "PermissionDenied", "PixelPrediction", "Prediction",
    "ReconnectFailed", "ReconnectPolicy", "ResourceExhausted", "ResponseTimeout", "Resumed", "RpcError",
    "ScanClosed", "ScanEvent", "ScanStream", "Session", "SessionInfo", "SessionSummary", "SqdmError",
    "Unauthenticated", "Unavailable", "pb2", "pb2_grpc", "session_config",
]
