"""Plain-Python views of the API's messages, with numpy arrays for every vector.

Units are the proto's: positions in nm, potentials in volts, variances in V^2, times in seconds.
Each view keeps the message it came from as ``raw``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any, Sequence, TypeVar

import grpc
import numpy as np
import numpy.typing as npt

from ._stubs import pb2
from .enums import (
    Dip,
    FeedforwardPolicy,
    GuardReason,
    KernelForm,
    Method,
    PredictionKind,
    Predictor,
    SessionState,
    WireEnum,
)
from .errors import InvalidInput, RpcError, from_status

W = TypeVar("W", bound=WireEnum)


def _wire(cls: type[W], value: W | str | int | None, field: str) -> Any:
    """The wire number of an enum argument (None = 0, the server's default). ``Any``: the
    generated stubs type enum fields by their wrapper, which takes the number at run time."""
    if value is None:
        return 0
    if isinstance(value, int) and not isinstance(value, str):
        return value
    return cls.parse(value, field).proto


def points_array(points: npt.ArrayLike, arg: str = "points") -> np.ndarray:
    """``points`` as a finite float64 array of shape (n, 2) (x, y in nm)."""
    a = np.asarray(points, dtype=np.float64)
    if a.ndim == 1 and a.size == 2:
        a = a.reshape(1, 2)
    if a.ndim != 2 or a.shape[1] != 2:
        raise InvalidInput(f"{arg} must have shape (n, 2) (x, y in nm), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InvalidInput(f"{arg} has non-finite entries")
    return a


@dataclass(frozen=True)
class Hyperparameters:
    """Starting hyperparameters in physical units.

    Attributes:
        length_scales: One length-scale (isotropic) or (ell_x, ell_y) (ARD), nm.
        signal_std: sigma_f, volts.
        noise_std: sigma_n, volts.
        mean: The constant mean c, volts.
    """

    length_scales: Sequence[float]
    signal_std: float
    noise_std: float
    mean: float = 0.0

    def to_proto(self) -> Any:
        return pb2.Hyperparameters(
            length_scales=[float(v) for v in self.length_scales],
            signal_std=float(self.signal_std),
            noise_std=float(self.noise_std),
            mean=float(self.mean),
        )


@dataclass(frozen=True)
class Grid:
    """The raster: pixel (i, line) sits at (origin_x + i * pitch_x, origin_y + line * pitch_y), nm."""

    pixels_per_line: int
    lines: int
    pitch_x: float
    pitch_y: float
    origin_x: float = 0.0
    origin_y: float = 0.0

    @classmethod
    def from_proto(cls, g: Any) -> "Grid":
        return cls(g.pixels_per_line, g.lines, g.pitch_x, g.pitch_y, g.origin_x, g.origin_y)

    def line_positions(self, line: int) -> np.ndarray:
        """The (pixels_per_line, 2) positions of one line's pixels, nm."""
        x = self.origin_x + np.arange(self.pixels_per_line) * self.pitch_x
        return np.column_stack([x, np.full_like(x, self.origin_y + line * self.pitch_y)])


@dataclass(frozen=True)
class SessionConfig:
    """A session's config, typed; :meth:`to_proto` builds the ``SessionConfig`` message.

    0 / None = the server's default. Build it directly, or from a grid's numbers with
    :meth:`for_grid`; derive variants with :meth:`with_` (a checked ``dataclasses.replace``).

    Attributes:
        grid: The raster (pixels per line >= 2, lines >= 2, pitches in nm).
        dip: The dip the ESC tracks.
        method: The GP method.
        kernel: Isotropic or ARD; None = the method's default.
        feedforward: ``GP`` (the paper's method) or ``SELECT``; None = the server's default,
            select: per line the GP, the previous line or linear extrapolation, whichever
            predicted the recent lines best.
        active_lines: Lines in the active training set.
        inducing_ratio: Inducing inputs (FITC) or spectral points (SSGPR) per training point.
        initial: Starting hyperparameters (else a data-driven guess).
        inducing_inputs: Fixed FITC inducing inputs, shape (m, 2), nm.
        optimize: Retrain the hyperparameters after each line (server default: True).
        max_evaluations: CG function evaluations per fit.
        seed: Seeds every random choice of the session.
        label: A name a person recognises the scan by.
        pixel_dwell_s, esc_tau_s: The scan's pixel dwell and the ESC's time constant, s (both 0 =
            unknown, else both > 0): the server then undoes the ESC's lag in the measured lines.
        fit_budget_fraction: Share of each line's ``budget_seconds`` a fit may use, in (0, 1];
            0 = the server's default (0.03 under select when ``max_evaluations`` is 0, else 1).
        selection_linear_margin: Select: linear extrapolation is chosen over the GP only below
            this fraction of the GP's recent error, in (0, 1]; 0 = the server's default.
        bias_limits_v: ``(min, max)``, volts: every mean the server serves lies within them.
            None: the server derives its envelope from the measured lines.
        max_step_v: Largest change of a served mean from the line measured last, volts; 0 =
            derived from the measured lines.

    Raises:
        InvalidInput: A field of the wrong type, shape or sign (the message names it); the
            server checks the rest and answers InvalidArgument naming the field.
    """

    grid: Grid
    dip: Dip = Dip.V_MINUS
    method: Method = Method.FITC
    kernel: KernelForm | None = None
    feedforward: FeedforwardPolicy | None = None
    active_lines: int = 0
    inducing_ratio: float = 0.0
    initial: Hyperparameters | None = None
    inducing_inputs: np.ndarray | None = None
    optimize: bool | None = None
    max_evaluations: int = 0
    seed: int = 0
    label: str = ""
    pixel_dwell_s: float = 0.0
    esc_tau_s: float = 0.0
    fit_budget_fraction: float = 0.0
    selection_linear_margin: float = 0.0
    bias_limits_v: tuple[float, float] | None = None
    max_step_v: float = 0.0

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # frozen: normalise once, here
        if not isinstance(self.grid, Grid):
            raise InvalidInput(f"grid must be a Grid, got {type(self.grid).__name__}")
        set_(self, "dip", Dip.parse(self.dip, "dip"))
        set_(self, "method", Method.parse(self.method, "method"))
        if self.kernel is not None:
            set_(self, "kernel", KernelForm.parse(self.kernel, "kernel"))
        if self.feedforward is not None:
            set_(self, "feedforward", FeedforwardPolicy.parse(self.feedforward, "feedforward"))
        for name in ("active_lines", "max_evaluations", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise InvalidInput(f"{name}={v!r}: must be an integer >= 0")
        for name in ("inducing_ratio", "pixel_dwell_s", "esc_tau_s", "fit_budget_fraction",
                     "selection_linear_margin", "max_step_v"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise InvalidInput(f"{name}={v!r}: must be a number")
            if not np.isfinite(v) or v < 0:
                raise InvalidInput(f"{name}={v!r}: must be finite and >= 0")
        if self.inducing_inputs is not None:
            set_(self, "inducing_inputs", points_array(self.inducing_inputs, "inducing_inputs"))
        if self.bias_limits_v is not None:
            lo, hi = (float(v) for v in self.bias_limits_v)
            set_(self, "bias_limits_v", (lo, hi))
        if not isinstance(self.label, str):
            raise InvalidInput(f"label must be a str, got {type(self.label).__name__}")

    @classmethod
    def for_grid(cls, pixels_per_line: int, lines: int, pitch_x: float, pitch_y: float | None = None, *,
                 origin: tuple[float, float] = (0.0, 0.0), **fields: Any) -> "SessionConfig":
        """A config for a grid given by its numbers (``pitch_y`` defaults to ``pitch_x``)."""
        py = pitch_x if pitch_y is None else pitch_y
        grid = Grid(int(pixels_per_line), int(lines), float(pitch_x), float(py), float(origin[0]), float(origin[1]))
        return cls(grid, **fields)

    def with_(self, **changes: Any) -> "SessionConfig":
        """A copy with ``changes`` applied and checked."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise InvalidInput(f"SessionConfig has no field {sorted(unknown)[0]!r}")
        return replace(self, **changes)

    def to_proto(self) -> pb2.SessionConfig:
        """The ``SessionConfig`` message."""
        g = self.grid
        cfg = pb2.SessionConfig(
            grid=pb2.GridGeometry(pixels_per_line=int(g.pixels_per_line), lines=int(g.lines),
                                  pitch_x=float(g.pitch_x), pitch_y=float(g.pitch_y),
                                  origin_x=float(g.origin_x), origin_y=float(g.origin_y)),
            dip=_wire(Dip, self.dip, "dip"),
            method=_wire(Method, self.method, "method"),
            kernel=_wire(KernelForm, self.kernel, "kernel"),
            feedforward=_wire(FeedforwardPolicy, self.feedforward, "feedforward"),
            active_lines=int(self.active_lines),
            inducing_ratio=float(self.inducing_ratio),
            max_evaluations=int(self.max_evaluations),
            pixel_dwell_s=float(self.pixel_dwell_s),
            esc_tau_s=float(self.esc_tau_s),
            fit_budget_fraction=float(self.fit_budget_fraction),
            selection_linear_margin=float(self.selection_linear_margin),
            max_step_v=float(self.max_step_v),
            seed=int(self.seed),
            label=self.label,
        )
        if self.initial is not None:
            cfg.initial.CopyFrom(self.initial.to_proto())
        if self.inducing_inputs is not None:
            for x, y in self.inducing_inputs:
                cfg.inducing_inputs.add(x=float(x), y=float(y))
        if self.optimize is not None:
            cfg.optimize = bool(self.optimize)
        if self.bias_limits_v is not None:
            cfg.bias_min_v, cfg.bias_max_v = self.bias_limits_v
        return cfg


def session_config(
    pixels_per_line: int,
    lines: int,
    pitch_x: float,
    pitch_y: float | None = None,
    *,
    origin: tuple[float, float] = (0.0, 0.0),
    dip: Dip | str = Dip.V_MINUS,
    method: Method | str = Method.FITC,
    kernel: KernelForm | str | None = None,
    feedforward: FeedforwardPolicy | str | None = None,
    **fields: Any,
) -> pb2.SessionConfig:
    """The ``SessionConfig`` message of ``SessionConfig.for_grid(...)``: the keyword form, for
    callers that build the message directly. Prefer :class:`SessionConfig`.

    Raises:
        InvalidInput: An unknown name or a wrong shape (the message names the argument).
    """
    return SessionConfig.for_grid(pixels_per_line, lines, pitch_x, pitch_y, origin=origin, dip=dip,
                                  method=method, kernel=kernel, feedforward=feedforward, **fields).to_proto()


@dataclass(frozen=True)
class Prediction:
    """A prediction at arbitrary points (``Session.predict``).

    Attributes:
        mean: Predicted potential per point, volts.
        variance: Predictive variance of the latent potential per point, V^2.
        noise_variance: sigma_n^2, V^2; add it to ``variance`` for a measurement's variance.
        model_version: The model that predicted.
        guard: Per point, ``"none"`` or why the server's guard replaced its mean by the
            measured value nearest to it (``"non_finite_mean"``, ``"variance"``,
            ``"envelope"``, ``"step"``).
    """

    mean: np.ndarray
    variance: np.ndarray
    noise_variance: float
    model_version: int
    guard: tuple[GuardReason, ...] = ()
    raw: Any = field(repr=False, compare=False, default=None)

    @classmethod
    def from_proto(cls, p: Any) -> "Prediction":
        return cls(
            np.asarray(p.mean, dtype=np.float64),
            np.asarray(p.variance, dtype=np.float64),
            p.noise_variance,
            p.model_version,
            tuple(GuardReason.from_proto(g) for g in p.guard),
            p,
        )


@dataclass(frozen=True)
class FitSummary:
    """What the last hyperparameter fit (or, before any, the initial guess) produced.

    Attributes:
        hyperparameters: By name in physical units: ``ell`` or ``ell_x``/``ell_y`` (nm),
            ``sf`` and ``sn`` (V), ``mean`` (V).
        nlml: Negative log marginal likelihood there (plus -log prior).
        failure: Empty, or why the fit or the conditioning failed.
    """

    hyperparameters: dict[str, float]
    nlml: float
    evaluations: int
    fit_seconds: float
    deadline_hit: bool
    converged: bool
    failure: str

    @classmethod
    def from_proto(cls, f: Any) -> "FitSummary":
        return cls(
            {h.name: h.value for h in f.hyperparameters},
            f.nlml,
            f.evaluations,
            f.fit_seconds,
            f.deadline_hit,
            f.converged,
            f.failure,
        )

    def length_scales(self) -> np.ndarray:
        """(ell_x, ell_y) in nm, whether the kernel is isotropic or ARD."""
        h = self.hyperparameters
        if "ell" in h:
            return np.array([h["ell"], h["ell"]])
        return np.array([h["ell_x"], h["ell_y"]])


@dataclass(frozen=True)
class PriorReport:
    """How a session's prior map fares (``SessionInfo.prior``).

    Attributes:
        status: ``"in_use"`` (offered as a candidate) or ``"rejected"`` (the session learns
            alone for the rest of the scan; ``reason`` says why).
        scale: The learned factor between this dip's changes and the map's.
        explained: Fraction of the measured changes the scaled map explains.
        lines_served: Predictions the prior made, this scan.
    """

    status: str
    reason: str
    scale: float
    explained: float
    lines_served: int

    @classmethod
    def from_proto(cls, r: Any) -> "PriorReport":
        name = pb2.PriorReport.Status.Name(r.status).removeprefix("STATUS_").lower()
        return cls(name, r.reason, r.scale, r.explained, r.lines_served)


@dataclass(frozen=True)
class SessionInfo:
    """``GetSession``'s answer.

    Attributes:
        method: ``"fitc"``, ``"ssgpr"``, ... (from the config).
        state: ``"waiting"``, ``"active"``, ``"fitting"``, ``"complete"`` or ``"closed"``.
        inducing_inputs: (m, 2). FITC: the learned inducing inputs, nm, in grid coordinates
            (empty when the config fixes them: the model uses ``config.inducing_inputs``).
            SSGPR: the spectral points scaled by the length-scales, s_r (dimensionless); the
            frequencies are :meth:`spectral_frequencies`. Empty (0, 2) for the other methods.
        last_fit: Its ``hyperparameters`` are the current model's.
        created_at, updated_at: Seconds since the Unix epoch.
        refined_on_time, refined_late, refined_skipped, fits_shared: The session's refined
            predictions by how they met their lines' deadlines: sent in time; ready too late and
            withheld; not fitted (no evaluation fitted in the budget); fits cut to a fair share
            of their window because other sessions' fits waited.
        guard_replacements: Predictions the server's guard replaced this scan, by reason.
        envelope_v: ``(min, max)`` volts a served mean may take now (None before a line).
        max_step_v: Largest served change from the line measured last, volts.
        prior: How the session's prior map fares (None without one).
    """

    session_id: str
    config: Any
    method: Method
    state: SessionState
    lines_received: int
    last_line_index: int
    model_version: int
    last_fit: FitSummary
    inducing_inputs: np.ndarray
    created_at: float
    updated_at: float
    active_points: int
    active_first_line: int
    active_last_line: int
    refined_on_time: int
    refined_late: int
    refined_skipped: int
    fits_shared: int
    guard_replacements: dict[str, int] = field(default_factory=dict)
    envelope_v: tuple[float, float] | None = None
    max_step_v: float = 0.0
    raw: Any = field(repr=False, compare=False, default=None)
    prior: PriorReport | None = None

    @classmethod
    def from_proto(cls, s: Any) -> "SessionInfo":
        pts = np.array([(p.x, p.y) for p in s.inducing_inputs], dtype=np.float64).reshape(-1, 2)
        return cls(
            s.session_id,
            s.config,
            Method.from_proto(s.config.method),
            SessionState.from_proto(s.state),
            s.lines_received,
            s.last_line_index,
            s.model_version,
            FitSummary.from_proto(s.last_fit),
            pts,
            s.created_at,
            s.updated_at,
            s.active_points,
            s.active_first_line,
            s.active_last_line,
            s.refined_on_time,
            s.refined_late,
            s.refined_skipped,
            s.fits_shared,
            {g.name: int(g.value) for g in s.guard_replacements},
            (s.envelope_min_v, s.envelope_max_v) if s.envelope_max_v > s.envelope_min_v else None,
            s.max_step_v,
            s,
            PriorReport.from_proto(s.prior) if s.HasField("prior") else None,
        )

    @property
    def grid(self) -> Grid:
        return Grid.from_proto(self.config.grid)

    def spectral_frequencies(self) -> np.ndarray:
        """SSGPR: the angular frequencies w_r = s_r / ell (rad/nm), shape (m, 2).

        The model is f(x) = sum_r a_r cos(w_r . x) + b_r sin(w_r . x), i.e. the covariance
        sf^2/m sum_r cos(w_r . (a - b)).

        Raises:
            InvalidInput: The session is not an SSGPR session.
        """
        if self.method is not Method.SSGPR:
            raise InvalidInput(f"spectral_frequencies() is for SSGPR sessions; this one is {self.method}")
        return self.inducing_inputs / self.last_fit.length_scales()


@dataclass(frozen=True)
class SessionSummary:
    """One entry of ``ListSessions``."""

    session_id: str
    label: str
    method: Method
    state: SessionState
    lines_received: int
    lines: int
    model_version: int

    @classmethod
    def from_proto(cls, s: Any) -> "SessionSummary":
        return cls(
            s.session_id,
            s.label,
            Method.from_proto(s.method),
            SessionState.from_proto(s.state),
            s.lines_received,
            s.lines,
            s.model_version,
        )


# --- Scan stream events ------------------------------------------------------------------------


@dataclass(frozen=True)
class LinePrediction:
    """The feedforward prediction of one line.

    Attributes:
        kind: ``"provisional"`` (at once, current hyperparameters) or ``"refined"`` (after the fit).
        mean: Predicted potential per pixel, volts.
        variance: Predictive variance of the latent potential per pixel, V^2.
        noise_variance: sigma_n^2, V^2.
        fit: The fit behind a refined prediction (None for a provisional one).
        predictor: What made ``mean``: ``"gp"``, ``"previous_line"``, ``"linear"`` (the
            server's select policy may serve another predictor than the GP) or
            ``"measured_line"`` (the measured line as measured: the guard's fallback, or the
            select policy's baseline when the ESC's lag is known).
        guard: ``"none"``, or why the server's guard replaced the prediction by the measured
            line (``"non_finite_mean"``, ``"variance"``, ``"envelope"``, ``"step"``).
    """

    target_line: int
    source_line: int
    kind: PredictionKind
    mean: np.ndarray
    variance: np.ndarray
    noise_variance: float
    model_version: int
    points_used: int
    fit: FitSummary | None
    predictor: Predictor = Predictor.GP
    guard: GuardReason = GuardReason.NONE
    raw: Any = field(repr=False, compare=False, default=None)

    @classmethod
    def from_proto(cls, p: Any) -> "LinePrediction":
        kind = PredictionKind.from_proto(p.kind)
        return cls(
            p.target_line,
            p.source_line,
            kind,
            np.asarray(p.mean, dtype=np.float64),
            np.asarray(p.variance, dtype=np.float64),
            p.noise_variance,
            p.model_version,
            p.points_used,
            FitSummary.from_proto(p.fit) if p.HasField("fit") and kind is PredictionKind.REFINED else None,
            Predictor.from_proto(p.predictor),
            GuardReason.from_proto(p.guard),
            p,
        )

    @property
    def std(self) -> np.ndarray:
        """Predictive standard deviation of the latent potential, volts."""
        return np.sqrt(np.maximum(self.variance, 0.0))


@dataclass(frozen=True)
class LineRejected:
    """The server did not take a line (or built no model for it); the stream carries on.

    Attributes:
        code: INVALID_ARGUMENT (bad line, the message names the field), FAILED_PRECONDITION
            (stored, but no model: no valid pixel yet, or the GP could not be built on the data
            so far and there is no earlier model), RESOURCE_EXHAUSTED (over the line rate or the
            session's memory budget, not stored).
    """

    line_index: int
    code: grpc.StatusCode
    message: str

    @classmethod
    def from_proto(cls, e: Any) -> "LineRejected":
        code = next((c for c in grpc.StatusCode if c.value[0] == e.code), grpc.StatusCode.UNKNOWN)
        return cls(e.line_index, code, e.message)

    def error(self, target: str = "") -> RpcError:
        """This refusal as the exception of its code (:class:`InvalidArgument`,
        :class:`FailedPrecondition`, :class:`ResourceExhausted`, ...), with ``line_index`` set."""
        return from_status("Scan", self.code, self.message, target, self.line_index)


@dataclass(frozen=True)
class LastLineStored:
    """The grid's last line was stored (nothing is predicted beyond the grid)."""

    line_index: int
    lines_received: int
    model_version: int


@dataclass(frozen=True)
class Resumed:
    """The stream broke and was re-opened; the lines the server lacked were sent again.

    Attributes:
        lines_received: ``ScanOpened.lines_received`` of the new stream.
        last_line_index: ``ScanOpened.last_line_index`` of the new stream (-1 if none).
        resent: The line indices sent again, in the order sent.
        attempt: Which reconnection attempt succeeded (1 = the first).
        reason: Why the previous stream ended.
        line_in_progress: ``ScanOpened.line_in_progress``: the line the server holds a part of
            (-1 if none, e.g. after a restart: the line in progress is not stored).
        pixels_received: ``ScanOpened.pixels_received``: the pixels of it the server holds.
        resent_pixels: ``(line_index, first_pixel, count)`` of the chunk sent again with the
            pixels of the line in progress the server lacked, or None.
    """

    lines_received: int
    last_line_index: int
    resent: tuple[int, ...]
    attempt: int
    reason: str
    line_in_progress: int = -1
    pixels_received: int = 0
    resent_pixels: tuple[int, int, int] | None = None


@dataclass(frozen=True)
class PixelPrediction:
    """The answer to a pixel chunk: the rest of the line in progress and the next line.

    Attributes:
        line_index: The line in progress.
        first_pixel: The pixel ``current_mean[0]`` is for (the pixels received so far).
        current_mean: Mean of pixels ``first_pixel..pixels_per_line`` of the line, volts.
        current_variance: Their latent variance, V^2.
        next_line: The next line, or None at the grid's last line.
        next_mean: Its mean per pixel (empty without a next line), volts.
        next_variance: Its latent variance, V^2.
        noise_variance: sigma_n^2, V^2.
        model_version: The session's model version.
        points_used: Pixels in the window the prediction is conditioned on.
        current_guard, next_guard: ``"none"``, or why the server's guard replaced
            ``current_mean`` / ``next_mean`` by measured values.
    """

    line_index: int
    first_pixel: int
    current_mean: np.ndarray
    current_variance: np.ndarray
    next_line: int | None
    next_mean: np.ndarray
    next_variance: np.ndarray
    noise_variance: float
    model_version: int
    points_used: int
    current_guard: GuardReason = GuardReason.NONE
    next_guard: GuardReason = GuardReason.NONE
    raw: Any = field(repr=False, compare=False, default=None)

    @classmethod
    def from_proto(cls, p: Any) -> "PixelPrediction":
        return cls(
            p.line_index,
            p.first_pixel,
            np.asarray(p.current_mean, dtype=np.float64),
            np.asarray(p.current_variance, dtype=np.float64),
            p.next_line if p.has_next_line else None,
            np.asarray(p.next_mean, dtype=np.float64),
            np.asarray(p.next_variance, dtype=np.float64),
            p.noise_variance,
            p.model_version,
            p.points_used,
            GuardReason.from_proto(p.current_guard),
            GuardReason.from_proto(p.next_guard),
            p,
        )


ScanEvent = LinePrediction | LineRejected | LastLineStored | Resumed | PixelPrediction


def finite_values(values: npt.ArrayLike, arg: str = "values") -> np.ndarray:
    """``values`` as a 1-D finite float64 array."""
    a = np.asarray(values, dtype=np.float64)
    if a.ndim != 1:
        raise InvalidInput(f"{arg} must be one-dimensional, got shape {a.shape}")
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise InvalidInput(f"{arg}[{bad[0]}] is {a[bad[0]]} (must be finite volts)")
    return a
