"""The client against the real `sqdm-learner serve`: a whole scan, errors, keys, affinity, probes,
the deploy/ settings and shutdown."""

from __future__ import annotations

import importlib.util
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from concurrent import futures

import grpc
import numpy as np
import pytest

import sqdm_learner as sq
from conftest import DRAIN_SECONDS, EXAMPLES, ROOT, STARTUP_SECONDS, find_binary, parse_serving

PIXELS, LINES = 16, 12


def load_example():
    spec = importlib.util.spec_from_file_location("sqdm_client_example", EXAMPLES / "sqdm_client.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


example = load_example()


def test_example_scan(server):
    """examples/python/sqdm_client.py's run_scan: one provisional per line, refined ones, increasing
    versions, and a model that beats repeat-the-last-line by 2x."""
    assert server.http_get("/healthz")[0] == 200
    logged: list[str] = []
    with sq.Client(server.grpc_addr) as client:
        client.wait_ready(10)
        image = example.synthetic_surface(PIXELS, LINES, 2.5, seed=3)
        result = example.run_scan(client, image, budget_seconds=2.0, max_evaluations=30, log=logged.append)
        assert not result.rejected, result.rejected
        assert not result.resumed, result.resumed
        preds = result.predictions
        provisional = [p for p in preds if p.kind == "provisional"]
        refined = [p for p in preds if p.kind == "refined"]
        assert [p.target_line for p in provisional] == list(range(1, LINES)), logged
        assert all(p.source_line + 1 == p.target_line for p in preds)
        assert {p.predictor for p in preds} <= {"gp", "previous_line", "linear"}, [p.predictor for p in preds]
        assert refined, "no refined prediction arrived:\n" + "\n".join(logged)
        assert all(p.fit is not None and p.fit.evaluations > 0 for p in refined)
        assert all(p.fit is None for p in provisional)
        for p in preds:
            assert isinstance(p.mean, np.ndarray) and p.mean.dtype == np.float64
            assert p.mean.shape == (PIXELS,) and p.variance.shape == (PIXELS,)
            assert np.all(np.isfinite(p.mean)) and np.all(p.variance >= 0.0)
            assert np.isfinite(p.noise_variance) and p.noise_variance > 0.0
            assert p.points_used > 0
        versions = [p.model_version for p in preds]
        assert all(a < b for a, b in zip(versions, versions[1:])), versions
        # Measured 1.8 mV against 6.4 mV for repeat-the-last-line.
        last = provisional[-1]
        truth, previous = image[last.target_line], image[last.source_line]
        rmse = np.sqrt(np.mean((last.mean - truth) ** 2))
        naive = np.sqrt(np.mean((previous - truth) ** 2))
        assert rmse < 0.5 * naive, f"rmse {rmse * 1e3:.2f} mV, repeat-last {naive * 1e3:.2f} mV"
        info = result.info
        assert info.session_id == result.session.id
        assert info.lines_received == LINES and info.last_line_index == LINES - 1
        assert info.state == "complete"
        assert info.model_version >= versions[-1]
        # Closed means gone, as a typed error.
        with pytest.raises(sq.NotFound) as e:
            result.session.info()
        assert e.value.code == grpc.StatusCode.NOT_FOUND and "GetSession" in str(e.value)


def test_example_cli(server, dead_address):
    """The script as a person starts it: exit 0 and the session's life in its output; an address
    where nothing listens is exit 2 with a message that names it."""
    script = str(EXAMPLES / "sqdm_client.py")
    env = {k: v for k, v in os.environ.items() if not k.startswith("SQDM_")}
    out = subprocess.run([sys.executable, script, "--target", server.grpc_addr, "--pixels", "8", "--lines", "4",
                          "--budget", "1"], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "refined" in out.stdout and "session closed" in out.stdout, out.stdout
    dead = dead_address
    out = subprocess.run([sys.executable, script, "--target", dead], capture_output=True, text=True, timeout=60,
                         env=env)
    assert out.returncode == 2, out.stdout + out.stderr
    assert dead in out.stderr and "UNAVAILABLE" in out.stderr, out.stderr


def test_bad_line_is_reported_and_stream_survives(server):
    with sq.Client(server.grpc_addr) as client:
        s = client.create_session(sq.session_config(PIXELS, LINES, 2.5, dip="v_plus", optimize=False))
        image = example.synthetic_surface(PIXELS, LINES, 2.5, seed=4)
        with s.scan() as stream:
            stream.send_line(0, image[0][:-1])  # one value short: the server's check
            ev = stream.next(10)
            assert isinstance(ev, sq.LineRejected), ev
            assert ev.code == grpc.StatusCode.INVALID_ARGUMENT and ev.line_index == 0
            assert "values" in ev.message, ev.message
            stream.send_line(0, image[0])
            ev = stream.next(10)
            assert isinstance(ev, sq.LinePrediction) and ev.kind == "provisional" and ev.target_line == 1
            # Non-finite values never leave the client.
            with pytest.raises(ValueError, match=r"values\[3\]"):
                stream.send_line(1, np.where(np.arange(PIXELS) == 3, np.nan, image[1]))
            with pytest.raises(ValueError, match="valid"):
                stream.send_line(1, image[1], valid=[True] * 3)
            with pytest.raises(ValueError, match="feedforward"):
                stream.send_line(1, image[1], feedforward=image[0][:-1])
        s.close()


def test_pixels_streamed_one_by_one_are_answered_and_the_last_completes_the_line(server):
    with sq.Client(server.grpc_addr) as client:
        # The pixel dwell and the ESC's time constant: the feedforward sent per pixel is used.
        s = client.create_session(sq.session_config(PIXELS, LINES, 2.5, optimize=False, feedforward="gp",
                                                    pixel_dwell_s=0.013, esc_tau_s=0.04))
        image = example.synthetic_surface(PIXELS, LINES, 2.5, seed=5)
        with s.scan() as stream:
            stream.send_line(0, image[0])
            stream.next_prediction(kind="provisional", target_line=1, timeout=10)
            for i in range(PIXELS):
                stream.send_pixels(1, i, image[1][i:i + 1], feedforward=image[1][i:i + 1] - 0.01)
                p = stream.next_pixel_prediction(timeout=10)
                assert isinstance(p, sq.PixelPrediction)
                assert (p.line_index, p.first_pixel) == (1, i + 1)
                assert p.current_mean.shape == (PIXELS - i - 1,) and p.current_mean.dtype == np.float64
                assert p.next_line == 2 and p.next_mean.shape == (PIXELS,)
                assert np.all(p.current_variance >= 0) and np.all(np.isfinite(p.next_mean))
                assert p.points_used == PIXELS + i + 1
            # The chunk that completed line 1 goes on as a line.
            prov = stream.next_prediction(kind="provisional", target_line=2, timeout=10)
            assert prov.source_line == 1
            # A bad chunk is rejected naming the field; the stream goes on.
            stream.send_pixels(2, 3, [image[2][3]])
            with pytest.raises(sq.InvalidArgument, match="first_pixel"):
                stream.next_pixel_prediction(timeout=10)
            stream.send_pixels(2, 0, image[2][:4])
            assert stream.next_pixel_prediction(timeout=10).first_pixel == 4
            with pytest.raises(ValueError, match="feedforward"):
                stream.send_pixels(2, 4, [0.1, 0.2], feedforward=[0.1])
        s.close()


def test_bad_config_is_invalid_argument_naming_the_field(server):
    with sq.Client(server.grpc_addr) as client:
        with pytest.raises(sq.InvalidArgument) as e:
            client.create_session(sq.session_config(1, LINES, 2.5))
        assert "pixels_per_line" in e.value.details
    with pytest.raises(ValueError, match="method"):
        sq.session_config(PIXELS, LINES, 2.5, method="kriging")
    with pytest.raises(ValueError, match="inducing_inputs"):
        sq.session_config(PIXELS, LINES, 2.5, inducing_inputs=[1.0, 2.0, 3.0])
    with sq.Client(server.grpc_addr) as client:
        for field in ("fit_budget_fraction", "selection_linear_margin"):
            with pytest.raises(sq.InvalidArgument) as e:
                client.create_session(sq.session_config(PIXELS, LINES, 2.5, **{field: 1.5}))
            assert field in e.value.details
        c = sq.session_config(PIXELS, LINES, 2.5, fit_budget_fraction=0.2, selection_linear_margin=0.6)
        assert (c.fit_budget_fraction, c.selection_linear_margin) == (0.2, 0.6)
        client.create_session(c).close()


def test_predict_takes_and_returns_numpy(server):
    with sq.Client(server.grpc_addr) as client:
        # The GP policy: the line's served mean is the model's (the default may serve the
        # previous line before it has scores).
        s = client.create_session(sq.session_config(PIXELS, LINES, 2.5, optimize=False, feedforward="gp"))
        with pytest.raises(sq.FailedPrecondition):
            s.predict([[0.0, 0.0]])
        with s.scan() as stream:
            stream.send_line(0, example.synthetic_surface(PIXELS, LINES, 2.5)[0])
            p = stream.next_prediction(kind="provisional", timeout=10)
        pts = np.array([[0.0, 0.0], [5.0, 2.5], [10.0, 7.5]])
        pr = s.predict(pts)
        assert pr.mean.shape == (3,) and pr.variance.shape == (3,) and pr.mean.dtype == np.float64
        line = s.predict_line(1)
        assert np.allclose(line.mean, p.mean, rtol=0, atol=1e-12)  # same model, same pixels
        with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
            s.predict(np.zeros((3, 3)))
        s.close()


def test_a_replica_stamps_its_id_and_every_later_call_carries_the_returned_id(start_server):
    """Behind the router (deploy/README.md) a replica started with --replica-id prefixes the ids
    it creates; the Session must send that id, not the key it asked for, or the router would
    not find the replica."""
    srv = start_server("--replica-id", "r3")
    with sq.Client(srv.grpc_addr) as client:
        s = client.create_session(sq.session_config(PIXELS, LINES, 2.5), affinity_key="control-pc-scan-0002")
        assert s.id == "r3-control-pc-scan-0002" == s.affinity_key
        assert (sq.AFFINITY_HEADER, s.id) in s.metadata()
        t = client.create_session(sq.session_config(PIXELS, LINES, 2.5))
        assert t.id.startswith("r3-") and len(t.id) == 3 + 32
        assert s.info().session_id == s.id
        s.close()
        t.close()


def test_affinity_key_is_the_session_id_and_unique(server):
    with sq.Client(server.grpc_addr) as client:
        s = client.create_session(sq.session_config(PIXELS, LINES, 2.5), affinity_key="control-pc-scan-0001")
        assert s.id == "control-pc-scan-0001" == s.affinity_key
        with pytest.raises(sq.AlreadyExists):
            client.create_session(sq.session_config(PIXELS, LINES, 2.5), affinity_key="control-pc-scan-0001")
        with pytest.raises(ValueError, match="affinity_key"):
            client.create_session(sq.session_config(PIXELS, LINES, 2.5), affinity_key="short")
        # Another client (a restarted control program) reattaches with id and token.
        with sq.Client(server.grpc_addr) as other:
            again = other.attach(s.id, s.token)
            assert again.info().session_id == s.id and again.affinity_key == s.id
            with pytest.raises(sq.PermissionDenied):
                other.attach(s.id, "not-the-token")
            with pytest.raises(sq.PermissionDenied):  # the Scan stream's verdict, not a retry loop
                other.attach(s.id, "not-the-token", config=s.config).scan()
        s.close()
        with pytest.raises(sq.NotFound):
            s.scan()


def test_api_key_is_sent_as_bearer(start_server):
    srv = start_server("--api-key", "k-0123456789abcdef")
    cfg = sq.session_config(PIXELS, LINES, 2.5, optimize=False)
    with sq.Client(srv.grpc_addr) as anon:
        with pytest.raises(sq.Unauthenticated) as e:
            anon.create_session(cfg)
        assert "api_key" in str(e.value)  # the hint says what to do
    with sq.Client(srv.grpc_addr, api_key="wrong") as wrong:
        with pytest.raises(sq.Unauthenticated):
            wrong.list_sessions()
    with sq.Client(srv.grpc_addr, api_key="k-0123456789abcdef") as client:
        s = client.create_session(cfg)
        assert [x.session_id for x in client.list_sessions()] == [s.id]
        with s.scan() as stream:
            stream.send_line(0, np.full(PIXELS, -0.6))
            assert isinstance(stream.next(10), sq.LinePrediction)
        s.close()
    assert srv.stop() == 0


def test_tls_with_a_trusted_self_signed_certificate(start_server, tmp_path):
    """--tls-cert/--tls-key on the server, root_certificates= on the client; a plaintext client
    gets a clear UNAVAILABLE instead of a hang."""
    key, crt = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                    "-nodes", "-keyout", str(key), "-out", str(crt), "-days", "1", "-subj", "/CN=localhost",
                    "-addext", "subjectAltName=IP:127.0.0.1"], check=True, capture_output=True, timeout=60)
    srv = start_server("--tls-cert", str(crt), "--tls-key", str(key))
    with sq.Client(srv.grpc_addr, root_certificates=crt.read_bytes()) as client:
        s = client.create_session(sq.session_config(PIXELS, LINES, 2.5, optimize=False))
        with s.scan() as stream:
            stream.send_line(0, np.full(PIXELS, -0.6))
            assert isinstance(stream.next(10), sq.LinePrediction)
        s.close()
    quick = sq.ReconnectPolicy(max_attempts=1, deadline=1.0)
    with sq.Client(srv.grpc_addr, reconnect=quick) as plain:
        with pytest.raises(sq.Unavailable):
            plain.list_sessions(timeout=5)
    assert srv.stop() == 0


def test_unreachable_server_is_a_clear_error(dead_address, monkeypatch):
    """Nothing listens at the address: a clear UNAVAILABLE naming it, and an idempotent call
    retried within the policy (its backoffs counted, not timed) before it gives up."""
    policy = sq.ReconnectPolicy(max_attempts=2, deadline=2.0)
    with sq.Client(dead_address, reconnect=policy) as client:
        with pytest.raises(sq.Unavailable) as e:
            client.wait_ready(1.0)
        assert dead_address in str(e.value)
        sleeps: list[float] = []
        real_sleep = time.sleep
        monkeypatch.setattr(time, "sleep", lambda s: (sleeps.append(s), real_sleep(s))[1])
        with pytest.raises(sq.Unavailable):
            client.list_sessions(timeout=2)
        monkeypatch.undo()
        assert len(sleeps) <= policy.max_attempts, sleeps
        assert sum(sleeps) <= policy.deadline, sleeps


def test_what_the_probes_rely_on(server):
    """deploy/ probes liveness with grpc.health.v1 (empty service name), readiness with GET
    /readyz, startup with GET /healthz; Envoy health-checks /readyz."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(server.grpc_addr) as ch:
        health = health_pb2_grpc.HealthStub(ch)
        for service in ("", "sqdm.learner.v1.Learner"):
            resp = health.Check(health_pb2.HealthCheckRequest(service=service), timeout=5)
            assert resp.status == health_pb2.HealthCheckResponse.SERVING, service
    assert server.http_get("/healthz")[0] == 200
    assert server.http_get("/readyz")[0] == 200
    status, body = server.http_get("/metrics")
    assert status == 200
    for name in ("sqdm_fit_duration_seconds_bucket", "sqdm_fits_total", "sqdm_lines_received_total",
                 "sqdm_predictions_sent_total", "sqdm_provisional_latency_seconds_bucket", "sqdm_sessions"):
        assert re.search(rf"^{name}[{{ ]", body, re.M), f"/metrics has no {name}"


def test_sigterm_drains_and_exits_zero(server):
    """Runs last among the tests using the module's server (pytest keeps file order): it stops it."""
    assert server.http_get("/readyz")[0] == 200
    client = sq.Client(server.grpc_addr, reconnect=sq.NO_RECONNECT)
    s = client.create_session(sq.session_config(PIXELS, LINES, 2.5))
    stream = s.scan()
    stream.send_line(0, example.synthetic_surface(PIXELS, LINES, 2.5)[0])
    assert isinstance(stream.next(10), sq.LinePrediction)
    server.proc.send_signal(signal.SIGTERM)
    codes = []
    # Until the event it waits for: a 503, the listener closing (OSError) or the process exiting.
    while server.proc.poll() is None and 503 not in codes:
        try:
            codes.append(server.http_get("/readyz")[0])
        except OSError:
            break
        time.sleep(0.02)
    assert 503 in codes, f"/readyz never answered 503 while draining: {codes}"
    # An open Scan stream does not hold the shutdown up: the server ends it; without reconnection
    # the stream reports that it cannot go on.
    with pytest.raises(sq.ScanClosed):
        while True:
            stream.next(DRAIN_SECONDS + 5)  # a refined prediction may still come first
    client.close()
    try:
        rc = server.proc.wait(timeout=DRAIN_SECONDS + 5)
    except subprocess.TimeoutExpired:
        pytest.fail(f"still running {DRAIN_SECONDS + 5} s after SIGTERM:\n{server.log()}")
    assert rc == 0, f"exit status {rc}:\n{server.log()}"
    assert any("shut down" in l for l in server.lines), server.log()


# --- the deploy/ settings against the real binary ----------------------------------------------

FILE_SETTINGS = {"SQDM_API_KEY_FILE", "SQDM_TLS_CERT", "SQDM_TLS_KEY"}


def deploy_settings() -> dict[str, dict[str, str]]:
    """Every SQDM_* assignment in deploy/, by file (commented-out examples included)."""
    pat = re.compile(r"^\s*#?\s*(?:Environment=|ENV\s+|- name: )?(SQDM_[A-Z_]+)[= ]\s*(\S*)", re.M)
    files = {
        "k8s/learner.env": ROOT / "deploy/k8s/learner.env",
        "systemd env example": ROOT / "deploy/systemd/sqdm-learner.env.example",
        "systemd unit": ROOT / "deploy/systemd/sqdm-learner.service",
        "Dockerfile": ROOT / "deploy/Dockerfile",
    }
    out = {name: dict(pat.findall(path.read_text())) for name, path in files.items()}
    sts = (ROOT / "deploy/k8s/statefulset.yaml").read_text()
    out["k8s/statefulset.yaml"] = dict(re.findall(r"- name: (SQDM_[A-Z_]+)\n\s+value: (\S+)", sts))
    return out


def test_deploy_settings_name_real_flags():
    binary = find_binary()
    help_text = subprocess.run([str(binary), "serve", "--help"], capture_output=True, text=True, check=True,
                               timeout=30).stdout
    known = set(re.findall(r"env: (SQDM_[A-Z_]+)", help_text))
    assert "SQDM_GRPC_ADDR" in known, help_text
    for name, settings in deploy_settings().items():
        assert settings, f"no SQDM_* settings found in {name}"
        unknown = set(settings) - known
        assert not unknown, f"{name} sets {sorted(unknown)}, which `sqdm-learner serve` does not know"


def test_server_starts_with_the_deploy_settings(tmp_path):
    """The values deploy/ gives (k8s ConfigMap, then the lab PC examples) are accepted: the
    server starts with them and stops cleanly. Listen addresses stay on loopback port 0."""
    binary = find_binary()
    settings = deploy_settings()
    for name in ("k8s/learner.env", "systemd env example"):
        env = {k: v for k, v in os.environ.items() if not k.startswith("SQDM_")}
        env.update({k: v.replace("%S", str(tmp_path)) for k, v in settings[name].items()
                    if v and k not in FILE_SETTINGS})
        env.update(SQDM_GRPC_ADDR="127.0.0.1:0", SQDM_HTTP_ADDR="127.0.0.1:0", SQDM_DRAIN_SECONDS="2",
                   SQDM_UNREADY_GRACE_SECONDS="0.2", SQDM_DATA_DIR=str(tmp_path / "data"))
        proc = subprocess.Popen([str(binary), "serve"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, env=env, cwd=tmp_path)
        out = []
        try:
            deadline = time.monotonic() + STARTUP_SECONDS
            while time.monotonic() < deadline:
                line = proc.stdout.readline()
                if not line:
                    break
                out.append(line)
                if "sqdm-learner serving" in line:
                    break
            serving = [l for l in out if "sqdm-learner serving" in l]
            assert serving, f"{name}: server did not start:\n{''.join(out)}"
            http_addr = parse_serving(serving[0])[1]
            with urllib.request.urlopen(f"http://{http_addr}/healthz", timeout=5) as r:
                assert r.status == 200
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=10) == 0, f"{name}: unclean exit:\n{''.join(out)}"
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)


# --- the affinity contract, against a recording stand-in server --------------------------------


def test_every_call_of_a_session_carries_one_affinity_key_and_the_api_key():
    """Envoy routes on x-sqdm-session-id: the same value on every call of a session, CreateSession
    included; the API key goes as `authorization: Bearer`. A stand-in Learner records it all."""
    pb2, pb2_grpc = sq.pb2, sq.pb2_grpc
    seen: list[tuple[str, str | None, str | None]] = []

    def rec(name, context):
        md = dict(context.invocation_metadata())
        seen.append((name, md.get(sq.AFFINITY_HEADER), md.get("authorization")))

    class Recorder(pb2_grpc.LearnerServicer):
        def CreateSession(self, request, context):
            rec("CreateSession", context)
            key = dict(context.invocation_metadata())[sq.AFFINITY_HEADER]
            return pb2.CreateSessionResponse(session_id=key, token="t", config=request.config)

        def Scan(self, request_iterator, context):
            rec("Scan", context)
            for req in request_iterator:
                if req.WhichOneof("kind") == "open":
                    yield pb2.ScanResponse(opened=pb2.ScanOpened(session_id=req.open.session_id, last_line_index=-1))

        def GetSession(self, request, context):
            rec("GetSession", context)
            return pb2.SessionInfo(session_id=request.session_id)

        def Predict(self, request, context):
            rec("Predict", context)
            n = len(request.points)
            return pb2.PredictResponse(mean=[0.0] * n, variance=[0.0] * n)

        def CloseSession(self, request, context):
            rec("CloseSession", context)
            return pb2.CloseSessionResponse()

    srv = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    pb2_grpc.add_LearnerServicer_to_server(Recorder(), srv)
    port = srv.add_insecure_port("127.0.0.1:0")
    srv.start()
    try:
        with sq.Client(f"127.0.0.1:{port}", api_key="secret") as client:
            s1 = client.create_session(sq.session_config(4, 4, 1.0))
            with s1.scan():
                pass
            s1.predict([(0.0, 0.0)])
            s1.info()
            s1.close()
            s2 = client.create_session(sq.session_config(4, 4, 1.0))
            s2.info()
    finally:
        srv.stop(0)
    calls = [c for c, _, _ in seen]
    assert calls == ["CreateSession", "Scan", "Predict", "GetSession", "CloseSession", "CreateSession", "GetSession"]
    keys1 = {k for _, k, _ in seen[:5]}
    keys2 = {k for _, k, _ in seen[5:]}
    assert len(keys1) == 1 and None not in keys1, seen
    assert len(keys2) == 1 and None not in keys2, seen
    assert keys1 != keys2, "two sessions must not share an affinity key"
    assert {a for _, _, a in seen} == {"Bearer secret"}, seen

