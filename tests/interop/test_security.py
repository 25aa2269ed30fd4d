"""TLS and the bearer token against independent peers: grpcio's own TLS
stack (BoringSSL) with a metadata token, and Python's urllib/ssl for HTTP,
talking to the real `e3pose serve`. The CA and the server certificate are
made here by the openssl command line, valid for a day, and thrown away."""
import http.client
import os
import ssl
import subprocess
import urllib.error
import urllib.request

import grpc
import pytest

from conftest import Server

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
