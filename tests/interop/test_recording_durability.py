"""A recording that cannot be written, seen from outside: the server is
started under a file-size limit (`ulimit -f`, as a full disk or a systemd
LimitFSIZE would leave it), and a grpcio client keeps scanning past it."""
import json
import urllib.request

import grpc
from conftest import Server
from mcap.exceptions import McapError
from mcap.records import Message
from mcap.stream_reader import StreamReader
from prometheus_client.parser import text_string_to_metric_families
from test_grpc_mcap import navigator

# The header, the schemas and the first exchanges fit; a few navigators of
# 24 x 24 x 16 noisy floats (each recorded with its Foxglove voxel grid) do not.
LIMIT = 192 << 10
NAVIGATORS = 12


def start(stub, pb2):
    plan = pb2.StackPlan(
        parallel=pb2.ParallelStack(orientation=pb2.SLICE_ORIENTATION_AXIAL, slices=NAVIGATORS),
        thickness_mm=3.0, spacing_mm=3.5,
    )
    return stub.StartSession(pb2.StartSessionRequest(client_name="grpcio", plan=plan))


def get(port, path):
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=10) as r:
        return r.read().decode()


def test_a_recording_that_hits_the_file_size_limit_stops_and_the_server_keeps_answering(tmp_path, stubs):
    pb2, pb2_grpc = stubs
    server = Server(tmp_path, file_size_limit=LIMIT)
    try:
        with grpc.insecure_channel(server.target) as ch:
            stub = pb2_grpc.PoseFeedbackStub(ch)
            sid = start(stub, pb2).session_id
            replies = [stub.Estimate(navigator(pb2, sid, k), timeout=60) for k in range(NAVIGATORS)]
            # Every navigator is answered with a pose, before and after the failure.
            assert [r.index for r in replies] == list(range(NAVIGATORS))
            assert all(r.status != pb2.STATUS_ERROR and r.HasField("pose") for r in replies), \
                [(r.index, pb2.Status.Name(r.status), r.reason) for r in replies]
            marked = [r for r in replies if "not recorded (recording write failed" in r.reason]
            assert marked, [r.reason for r in replies]
            # Once marked, every later reply says so: nothing pretends to be recorded.
            first = marked[0].index
            assert all("not recorded" in r.reason for r in replies[first:]), [r.reason for r in replies]
            assert first >= 1, "the first exchange fits under the limit"
            assert "File too large" in marked[0].reason, marked[0].reason

            # The operator sees it on /readyz and /metrics; the server stays ready.
            ready = json.loads(get(server.http_port, "/readyz"))
            assert ready["ready"] is True and ready["recording_failures"] == 1, ready
            families = {f.name: f for f in text_string_to_metric_families(get(server.http_port, "/metrics"))}
            failures = families["e3pose_recording_failures"].samples[0].value
            assert failures == 1, families["e3pose_recording_failures"]

            # Another session is served, and records, as if nothing happened.
            other = start(stub, pb2).session_id
            reply = stub.Estimate(navigator(pb2, other, 0), timeout=60)
            assert reply.status != pb2.STATUS_ERROR and "not recorded" not in reply.reason, reply.reason
            stub.EndSession(pb2.EndSessionRequest(session_id=other), timeout=30)
            stub.EndSession(pb2.EndSessionRequest(session_id=sid), timeout=30)
    finally:
        server.stop()
    # The limit did not kill the daemon (SIGXFSZ): it shut down cleanly on SIGTERM.
    log = server.proc.stderr.read().decode()
    assert server.proc.returncode == 0, log
    assert "recording write failed; recording stops" in log, log

    # The stopped recording still holds, whole, the exchanges written before the wall.
    with open(server.record_dir / f"{sid}.mcap", "rb") as f:
        channels, prescriptions = {}, 0
        try:
            for record in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                if isinstance(record, Message) and channels.get(record.channel_id) == "/prescription":
                    prescriptions += 1
                elif type(record).__name__ == "Channel":
                    channels[record.id] = record.topic
        except (McapError, EOFError):
            pass  # cut where the failed write left it
    assert 1 <= prescriptions <= first, (prescriptions, first)
