"""The API's enums as Python enums, spelled as the proto spells them.

Each member's value is the proto name without its prefix, lower case (``Method.FITC.value ==
"fitc"``), so a member compares equal to that string and prints as it. ``.proto`` is the wire
number; :meth:`from_proto` maps a wire number back (an unknown number, from a newer server, is
``UNSPECIFIED``).
"""

from __future__ import annotations

from enum import Enum
from typing import Any, TypeVar

from ._stubs import pb2

E = TypeVar("E", bound="WireEnum")


class WireEnum(str, Enum):
    """Base of the enums below: a ``str`` enum tied to one proto enum by its name prefix."""

    _proto_enum: Any
    _prefix: str

    def __str__(self) -> str:
        return str(self.value)

    def __format__(self, spec: str) -> str:
        return format(str(self.value), spec)

    @property
    def proto(self) -> int:
        """The wire number."""
        return int(self._proto_enum.Value(self._prefix + self.value.upper()))

    @classmethod
    def from_proto(cls: type[E], number: int) -> E:
        try:
            name = cls._proto_enum.Name(number)
        except ValueError:
            return cls("unspecified")
        return cls(name.removeprefix(cls._prefix).lower())

    @classmethod
    def parse(cls: type[E], value: "E | str | int", field: str) -> E:
        """``value`` as a member: a member, or its string (``"sod-evolving"`` and
        ``"SOD_EVOLVING"`` too).

        Raises:
            InvalidInput: An unknown name; the message names ``field`` and the choices.
        """
        if isinstance(value, cls):
            return value
        if isinstance(value, int) and not isinstance(value, bool):
            m = cls.from_proto(value)
            if m.value != "unspecified" or value == 0:
                return m
        elif isinstance(value, str):
            key = value.lower().replace("-", "_")
            for m in cls:
                if m.value == key and key != "unspecified":
                    return m
        from .errors import InvalidInput

        choices = [m.value for m in cls if m.value != "unspecified"]
        raise InvalidInput(f"{field}={value!r}: expected one of {choices}")


def _bind(cls: type[WireEnum], proto_enum: Any, prefix: str) -> None:
    # Enum forbids new class attributes after creation except through type.__setattr__.
    type.__setattr__(cls, "_proto_enum", proto_enum)
    type.__setattr__(cls, "_prefix", prefix)
    names = {n.removeprefix(prefix).lower() for n in proto_enum.keys()}
    ours = {m.value for m in cls}
    assert ours == names, f"{cls.__name__} {sorted(ours ^ names)} differ from the proto"


class Method(WireEnum):
    """The GP method of a session."""

    UNSPECIFIED = "unspecified"
    FITC = "fitc"
    SSGPR = "ssgpr"
    EXACT = "exact"
    SOD_SLIDING_WINDOW = "sod_sliding_window"
    SOD_EVOLVING = "sod_evolving"
    SOD_CLUSTERED = "sod_clustered"
    KRONECKER = "kronecker"


class Dip(WireEnum):
    """The dip of the frequency-shift spectrum the ESC tracks."""

    UNSPECIFIED = "unspecified"
    V_MINUS = "v_minus"
    V_PLUS = "v_plus"


class KernelForm(WireEnum):
    """One length-scale, or one per axis."""

    UNSPECIFIED = "unspecified"
    ISOTROPIC = "isotropic"
    ARD = "ard"


class FeedforwardPolicy(WireEnum):
    """``GP``: every mean is the GP's (the paper). ``SELECT``: per line the GP, the previous line
    or linear extrapolation, by recent error (the server's default)."""

    UNSPECIFIED = "unspecified"
    GP = "gp"
    SELECT = "select"


class PredictionKind(WireEnum):
    """``PROVISIONAL`` at once, at the current hyperparameters; ``REFINED`` after the fit."""

    UNSPECIFIED = "unspecified"
    PROVISIONAL = "provisional"
    REFINED = "refined"


class Predictor(WireEnum):
    """What made a prediction's mean."""

    UNSPECIFIED = "unspecified"
    GP = "gp"
    PREVIOUS_LINE = "previous_line"
    LINEAR = "linear"
    MEASURED_LINE = "measured_line"
    #: The session's prior map (the other dip's scan): the previous line plus the map's scaled
    #: change.
    PRIOR = "prior"


class GuardReason(WireEnum):
    """Why the server's guard replaced a prediction by measured values (``NONE``: it did not)."""

    NONE = "none"
    NON_FINITE_MEAN = "non_finite_mean"
    VARIANCE = "variance"
    ENVELOPE = "envelope"
    STEP = "step"

    @classmethod
    def from_proto(cls, number: int) -> "GuardReason":
        try:
            return cls(cls._proto_enum.Name(number).removeprefix(cls._prefix).lower())
        except ValueError:
            return cls.NONE


class SessionState(WireEnum):
    """Where a session is in its scan."""

    UNSPECIFIED = "unspecified"
    WAITING = "waiting"
    ACTIVE = "active"
    FITTING = "fitting"
    COMPLETE = "complete"
    CLOSED = "closed"


_bind(Method, pb2.Method, "METHOD_")
_bind(Dip, pb2.Dip, "DIP_")
_bind(KernelForm, pb2.KernelForm, "KERNEL_FORM_")
_bind(FeedforwardPolicy, pb2.FeedforwardPolicy, "FEEDFORWARD_POLICY_")
_bind(PredictionKind, pb2.PredictionKind, "PREDICTION_KIND_")
_bind(Predictor, pb2.Predictor, "PREDICTOR_")
_bind(GuardReason, pb2.GuardReason, "GUARD_REASON_")
_bind(SessionState, pb2.SessionState, "SESSION_STATE_")
