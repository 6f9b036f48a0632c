"""The typed API: enums for kinds and predictors, the SessionConfig builder, the context-manager
Session, the iterable ScanStream and one exception hierarchy for every refusal."""

from __future__ import annotations

import threading

import grpc
import numpy as np
import pytest

import sqdm_learner as sq

PIXELS, LINES = 16, 8


def surface(line: int) -> np.ndarray:
    x = np.arange(PIXELS) * 2.5
    return -0.6 + 0.05 * np.sin(x / 9.0 + 0.3 * line)


# --- no server -------------------------------------------------------------------------------


def test_enums_are_the_protos_names_and_numbers():
    assert sq.Method.FITC.proto == sq.pb2.METHOD_FITC
    assert sq.Method.from_proto(sq.pb2.METHOD_SOD_EVOLVING) is sq.Method.SOD_EVOLVING
    assert sq.Predictor.from_proto(sq.pb2.PREDICTOR_MEASURED_LINE) is sq.Predictor.MEASURED_LINE
    assert sq.GuardReason.from_proto(sq.pb2.GUARD_REASON_STEP) is sq.GuardReason.STEP
    assert sq.PredictionKind.REFINED == "refined" and f"{sq.PredictionKind.REFINED}" == "refined"
    # An unknown number from a newer server is UNSPECIFIED, not an exception.
    assert sq.SessionState.from_proto(999) is sq.SessionState.UNSPECIFIED
    for enum in (sq.Method, sq.Dip, sq.KernelForm, sq.FeedforwardPolicy, sq.PredictionKind, sq.Predictor,
                 sq.GuardReason, sq.SessionState):
        for m in enum:
            assert enum.from_proto(m.proto) is m, m


def test_session_config_builds_the_message_the_keyword_function_built():
    cfg = sq.SessionConfig.for_grid(PIXELS, LINES, 2.5, 3.0, origin=(1.0, 2.0), method="sod-evolving",
                                    dip=sq.Dip.V_PLUS, kernel="ard", feedforward=sq.FeedforwardPolicy.GP,
                                    optimize=False, bias_limits_v=(-1, 0.5), max_evaluations=7)
    assert cfg.method is sq.Method.SOD_EVOLVING and cfg.kernel is sq.KernelForm.ARD
    msg = cfg.to_proto()
    assert msg.method == sq.pb2.METHOD_SOD_EVOLVING and msg.dip == sq.pb2.DIP_V_PLUS
    assert msg.kernel == sq.pb2.KERNEL_FORM_ARD and msg.feedforward == sq.pb2.FEEDFORWARD_POLICY_GP
    assert (msg.grid.pitch_y, msg.grid.origin_x, msg.grid.origin_y) == (3.0, 1.0, 2.0)
    assert msg.HasField("optimize") and not msg.optimize and (msg.bias_min_v, msg.bias_max_v) == (-1.0, 0.5)
    assert msg == sq.session_config(PIXELS, LINES, 2.5, 3.0, origin=(1.0, 2.0), method="sod_evolving",
                                    dip="v_plus", kernel="ard", feedforward="gp", optimize=False,
                                    bias_limits_v=(-1, 0.5), max_evaluations=7)
    # with_ derives a variant and checks it again.
    assert cfg.with_(method=sq.Method.SSGPR).to_proto().method == sq.pb2.METHOD_SSGPR
    with pytest.raises(sq.InvalidInput, match="no field 'methd'"):
        cfg.with_(methd="fitc")


@pytest.mark.parametrize("field, value, match", [
    ("method", "kriging", "method='kriging'"),
    ("dip", "v_middle", "dip="),
    ("active_lines", -1, "active_lines"),
    ("max_evaluations", 2.5, "max_evaluations"),
    ("esc_tau_s", float("nan"), "esc_tau_s"),
    ("inducing_inputs", [1.0, 2.0, 3.0], "inducing_inputs"),
])
def test_a_bad_config_field_is_refused_here_naming_it(field, value, match):
    with pytest.raises(sq.InvalidInput, match=match) as e:
        sq.SessionConfig.for_grid(PIXELS, LINES, 2.5, **{field: value})
    assert isinstance(e.value, sq.SqdmError) and isinstance(e.value, ValueError)


def test_every_refusal_is_an_sqdm_error_of_its_code():
    rej = sq.LineRejected(3, grpc.StatusCode.INVALID_ARGUMENT, "pixels.first_pixel is 3, expected 0")
    err = rej.error("127.0.0.1:1")
    assert isinstance(err, sq.InvalidArgument) and isinstance(err, sq.RpcError) and isinstance(err, ValueError)
    assert err.line_index == 3 and err.method == "Scan" and "first_pixel" in str(err)
    busy = sq.LineRejected(4, grpc.StatusCode.RESOURCE_EXHAUSTED, "over the session's rate").error()
    assert isinstance(busy, sq.ResourceExhausted) and busy.line_index == 4
    for cls in (sq.InvalidInput, sq.RpcError, sq.ScanClosed, sq.ReconnectFailed, sq.ResponseTimeout):
        assert issubclass(cls, sq.SqdmError), cls


# --- against the real server -----------------------------------------------------------------


def test_the_session_is_closed_when_its_block_ends(server):
    with sq.Client(server.grpc_addr) as client:
        config = sq.SessionConfig(sq.Grid(PIXELS, LINES, 2.5, 2.5), optimize=False)
        with client.create_session(config) as s:
            assert s.info().state is sq.SessionState.WAITING
            assert s.info().method is sq.Method.FITC
        assert s.closed
        with pytest.raises(sq.NotFound):
            s.info()
        # Closed inside the block: the exit does not fail on the session being gone.
        with client.create_session(config) as t:
            t.close()
        with pytest.raises(sq.NotFound):
            t.info()
        # An exception in the block still closes the session, and is not swallowed.
        with pytest.raises(RuntimeError, match="inside"):
            with client.create_session(config) as u:
                raise RuntimeError("inside")
        with pytest.raises(sq.NotFound):
            u.info()


def test_the_scan_stream_iterates_its_events_until_it_is_closed(server):
    with sq.Client(server.grpc_addr) as client:
        config = sq.SessionConfig.for_grid(PIXELS, LINES, 2.5, optimize=False, feedforward=sq.FeedforwardPolicy.GP)
        with client.create_session(config) as s:
            stream = s.scan()
            seen: list[sq.ScanEvent] = []
            got_three = threading.Event()
            ended = threading.Event()

            def read() -> None:
                for ev in stream:  # blocks on the queue: no timeout in the reader
                    seen.append(ev)
                    if sum(isinstance(e, sq.LinePrediction) for e in seen) >= 3:
                        got_three.set()
                ended.set()

            reader = threading.Thread(target=read, daemon=True)
            reader.start()
            for k in range(3):
                stream.send_line(k, surface(k))
            assert got_three.wait(60), seen
            stream.close()
            assert ended.wait(30), "iteration did not end when the stream was closed"
        preds = [e for e in seen if isinstance(e, sq.LinePrediction)]
        assert [p.target_line for p in preds] == [1, 2, 3], preds
        assert all(p.kind is sq.PredictionKind.PROVISIONAL for p in preds)
        assert all(p.predictor is sq.Predictor.GP for p in preds)  # the GP policy serves the GP's mean
        assert all(p.guard is sq.GuardReason.NONE for p in preds)
        # A closed stream stays ended: iterating again yields nothing.
        assert list(stream.events(timeout=5)) == []


def test_a_refused_chunk_raises_the_error_of_its_code(server):
    with sq.Client(server.grpc_addr) as client:
        with client.create_session(sq.SessionConfig.for_grid(PIXELS, LINES, 2.5, optimize=False)) as s:
            with s.scan() as stream:
                stream.send_line(0, surface(0))
                stream.next_prediction(kind=sq.PredictionKind.PROVISIONAL, target_line=1, timeout=30)
                stream.send_pixels(1, 3, surface(1)[3:4])  # a gap: pixels 0-2 never came
                with pytest.raises(sq.InvalidArgument, match="first_pixel") as e:
                    stream.next_pixel_prediction(timeout=30)
                assert e.value.line_index == 1 and e.value.code == grpc.StatusCode.INVALID_ARGUMENT
                # The stream goes on.
                stream.send_pixels(1, 0, surface(1)[:4])
                assert stream.next_pixel_prediction(timeout=30).first_pixel == 4
