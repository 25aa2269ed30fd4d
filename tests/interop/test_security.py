"""TLS and the bearer token against independent peers: grpcio's own TLS
stack (BoringSSL) with a metadata token, and Python's urllib/ssl for HTTP,
talking to the real `e3pose serve`. The CA and the server certificate are
made here by the openssl command line, valid for a day, and thrown away."""
import http.client
import json
import os
import ssl
import subprocess
import urllib.error
import urllib.request

import grpc
import pytest

from conftest import Server, _binary

TOKEN = "interop-" + "7d1e0c5b9a3f4e2d8c6b"


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_pki(d):
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.crt", "-days", "1",
             "-subj", "/CN=e3pose interop test CA (throwaway)",
             "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d)
    _openssl("req", *ec, "-keyout", "server.key", "-out", "server.csr",
             "-subj", "/CN=localhost", cwd=d)
    (d / "ext.cnf").write_text(
        "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
        "keyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth\n")
    _openssl("x509", "-req", "-in", "server.csr", "-CA", "ca.crt", "-CAkey", "ca.key",
             "-CAcreateserial", "-out", "server.crt", "-days", "1",
             "-extfile", "ext.cnf", cwd=d)
    os.chmod(d / "server.key", 0o600)
    return d / "ca.crt", d / "server.crt", d / "server.key"


@pytest.fixture
def secure_server(tmp_path):
    pki = tmp_path / "pki"
    pki.mkdir()
    ca, cert, key = make_pki(pki)
    token = tmp_path / "token"
    token.write_text(TOKEN + "\n")
    os.chmod(token, 0o600)
    s = Server(tmp_path, f'[auth]\ntoken_file = "{token}"\n'
                         f'[tls]\ncert_file = "{cert}"\nkey_file = "{key}"\n')
    s.ca = ca.read_bytes()
    s.ca_file = str(ca)
    yield s
    s.stop()


def _start(stub, pb2, **kw):
    plan = pb2.StackPlan(
        parallel=pb2.ParallelStack(orientation=pb2.SLICE_ORIENTATION_AXIAL, slices=3),
        thickness_mm=3.0, spacing_mm=3.5)
    return stub.StartSession(pb2.StartSessionRequest(client_name="grpcio tls", plan=plan),
                             timeout=20, **kw)


def test_grpc_needs_tls_and_the_token(secure_server, stubs):
    pb2, pb2_grpc = stubs
    creds = grpc.ssl_channel_credentials(root_certificates=secure_server.ca)
    good = [("authorization", f"Bearer {TOKEN}")]
    with grpc.secure_channel(secure_server.target, creds) as ch:
        stub = pb2_grpc.PoseFeedbackStub(ch)
        started = _start(stub, pb2, metadata=good)
        assert len(started.planned_slices) == 3
        ended = stub.EndSession(pb2.EndSessionRequest(session_id=started.session_id),
                                metadata=good, timeout=20)
        assert ended.navigators == 0
        for bad in (None, [("authorization", "Bearer not-the-token-0000000")],
                    [("authorization", TOKEN)]):
            with pytest.raises(grpc.RpcError) as e:
                _start(stub, pb2, metadata=bad)
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED, bad
            assert "bearer token" in e.value.details()
    # Plaintext against the TLS port: no call gets through.
    with grpc.insecure_channel(secure_server.target) as ch:
        with pytest.raises(grpc.RpcError) as e:
            _start(pb2_grpc.PoseFeedbackStub(ch), pb2, metadata=good)
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE


def _get(url, token=None, context=None):
    req = urllib.request.Request(url)
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    with urllib.request.urlopen(req, timeout=20, context=context) as r:
        return r.status, r.read().decode()


def test_http_needs_tls_and_the_token(secure_server):
    ctx = ssl.create_default_context(cafile=secure_server.ca_file)
    base = f"https://127.0.0.1:{secure_server.http_port}"
    status, body = _get(base + "/readyz", TOKEN, ctx)
    assert status == 200 and '"ready":true' in body
    status, body = _get(base + "/metrics", TOKEN, ctx)
    assert status == 200 and "e3pose_" in body
    for bad in (None, "not-the-token-0000000"):
        with pytest.raises(urllib.error.HTTPError) as e:
            _get(base + "/readyz", bad, ctx)
        assert e.value.code == 401
        assert e.value.headers["WWW-Authenticate"].lower().startswith("bearer")
    # Liveness is open (it says only "ok"), but still over TLS.
    assert _get(base + "/healthz", None, ctx) == (200, "ok\n")
    # A client that does not trust the test CA refuses the server itself.
    with pytest.raises(urllib.error.URLError) as e:
        _get(base + "/healthz", None, ssl.create_default_context())
    assert isinstance(e.value.reason, ssl.SSLCertVerificationError)
    # Plaintext HTTP gets no HTTP answer (a TLS alert, or a closed connection).
    with pytest.raises((http.client.HTTPException, urllib.error.URLError, OSError)):
        _get(f"http://127.0.0.1:{secure_server.http_port}/healthz")


def _sim(*args, env=None):
    sim = _binary().parent / "e3pose-sim"
    assert sim.exists(), "e3pose-sim not built: run cargo build -p e3pose-client-sim first"
    return subprocess.run([str(sim), *args], capture_output=True, text=True, timeout=600,
                          env={**os.environ, **(env or {})})


def test_simulator_and_replay_reach_a_secured_server(secure_server, tmp_path):
    """The project's own clients (e3pose-sim scan and soak, e3pose replay
    --against) speak TLS and send the token, and fail clearly without them."""
    s = secure_server
    token_file = tmp_path / "client-token"
    token_file.write_text(TOKEN + "\n")
    scan = ["scan", "--server", s.target, "--slices", "2", "--fast", "--seed", "5"]

    ok = _sim(*scan, "--out", str(tmp_path / "ok"), "--token-file", str(token_file),
              "--tls-ca", s.ca_file, "--tls-domain", "localhost")
    assert ok.returncode == 0, ok.stderr + ok.stdout
    study = json.loads((tmp_path / "ok" / "scan.json").read_text())
    stack = study["stacks"][0]
    assert [x["index"] for x in stack["slices"]] == [0, 1]

    # The token from the environment, as the server itself can take it.
    env_ok = _sim(*scan, "--out", str(tmp_path / "env"), "--tls-ca", s.ca_file,
                  "--tls-domain", "localhost", env={"E3POSE_TOKEN": TOKEN})
    assert env_ok.returncode == 0, env_ok.stderr + env_ok.stdout

    no_token = _sim(*scan, "--out", str(tmp_path / "nt"), "--tls-ca", s.ca_file,
                    "--tls-domain", "localhost", env={"E3POSE_TOKEN": ""})
    assert no_token.returncode != 0
    # An empty E3POSE_TOKEN is refused by the client before any call.
    assert "token" in no_token.stderr.lower(), no_token.stderr

    wrong = tmp_path / "wrong-token"
    wrong.write_text("not-the-token-0000000\n")
    refused = _sim(*scan, "--out", str(tmp_path / "wt"), "--token-file", str(wrong),
                   "--tls-ca", s.ca_file, "--tls-domain", "localhost")
    assert refused.returncode != 0
    assert "Unauthenticated" in refused.stderr or "bearer token" in refused.stderr, refused.stderr

    plaintext = _sim(*scan, "--out", str(tmp_path / "pt"), "--token-file", str(token_file))
    assert plaintext.returncode != 0, "a plaintext client was served by a TLS server"

    soak = _sim("soak", "--server", s.target, "--sessions", "1", "--duration", "4s", "--tr", "1s",
                "--pool", "2", "--out", str(tmp_path / "soak"), "--token-file", str(token_file),
                "--tls-ca", s.ca_file, "--tls-domain", "localhost")
    assert soak.returncode == 0, soak.stderr + soak.stdout

    # Replay of the recorded session against the same secured server.
    recording = stack["recording"]
    report = tmp_path / "replay.json"
    rep = subprocess.run(
        [str(_binary().parent / "e3pose-lab"), "replay", recording, "--against", s.target, "--token-file", str(token_file),
         "--tls-ca", s.ca_file, "--tls-domain", "localhost",
         "--max-rot-deg", "1e-6", "--max-trans-mm", "1e-6", "--json", str(report)],
        capture_output=True, text=True, timeout=600)
    assert rep.returncode == 0, rep.stderr + rep.stdout
    r = json.loads(report.read_text())
    assert (r["compared"], r["failed"]) == (2, 0), rep.stdout
    rep = subprocess.run(
        [str(_binary().parent / "e3pose-lab"), "replay", recording, "--against", s.target, "--tls-ca", s.ca_file,
         "--tls-domain", "localhost"],
        capture_output=True, text=True, timeout=600, env={**os.environ, "E3POSE_TOKEN": ""})
    assert rep.returncode != 0
