"""Recordings when things go wrong, seen from outside with grpcio and the
Python mcap reader: a disk that fills (the server started under a file-size
limit, `ulimit -f`, as a full disk or a systemd LimitFSIZE would leave it),
and a file cut short (a crash or a power loss at any byte)."""
import io
import json
import struct
import subprocess
import urllib.request

import grpc
from conftest import Server, _binary
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import make_reader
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


def test_a_finished_recording_cut_anywhere_in_its_last_two_chunks_yields_every_whole_exchange(server, stubs):
    """Cut the file at every byte from the start of its second-to-last
    exchange chunk to the end of its closing chunk, and through the summary
    and footer after it.
    The Python stream reader must give exactly the prescriptions of the
    chunks that are whole before the cut (read from the second-to-last chunk
    on at every cut, and from the magic at every chunk end and a stride), and
    `e3pose replay` the same exchanges, at each chunk's last byte and the
    byte before it."""
    pb2, pb2_grpc = stubs
    with grpc.insecure_channel(server.target) as ch:
        stub = pb2_grpc.PoseFeedbackStub(ch)
        sid = start(stub, pb2).session_id
        for k in range(5):
            stub.Estimate(navigator(pb2, sid, k, dims=(12, 12, 8), spacing=12.0), timeout=60)
        stub.EndSession(pb2.EndSessionRequest(session_id=sid), timeout=30)
    server.stop()
    path = server.record_dir / f"{sid}.mcap"
    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topic = {c.id: c.topic for c in summary.channels.values()}

    # Which prescriptions each chunk holds, and where it ends.
    answered = []  # (end offset of the chunk, navigator index)
    for c in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        end = c.chunk_start_offset + c.chunk_length
        chunk = io.BytesIO(data[c.chunk_start_offset:end])
        try:
            for record in StreamReader(chunk, skip_magic=True, emit_chunks=False).records:
                if isinstance(record, Message) and topic[record.channel_id] == "/prescription":
                    answered.append((end, decode_index(pb2, record.data)))
        except EndOfFile:
            pass  # one chunk alone has no footer after it
    assert [i for _, i in answered] == list(range(5)), answered
    ends = [e for e, _ in answered]
    assert len(set(ends)) == 5, "each exchange closes a chunk of its own"
    second_last = max(c.chunk_start_offset for c in summary.chunk_indexes
                      if c.chunk_start_offset + c.chunk_length == ends[-2])

    def whole_before(keep):
        return [i for e, i in answered if e <= keep]

    def prescriptions_in(stream, skip_magic):
        got = []
        try:
            for record in StreamReader(stream, skip_magic=skip_magic, emit_chunks=False).records:
                if isinstance(record, Message) and topic.get(record.channel_id) == "/prescription":
                    got.append(decode_index(pb2, record.data))
        except (McapError, struct.error):
            pass  # the reader stops at the cut (mid-record or mid-length field)
        return got

    # A stream reader meets the bytes in order, so what it yields before
    # `second_last` is the same for every later cut: read that part once from
    # the magic, then every cut's tail from there.
    before = prescriptions_in(io.BytesIO(data[:second_last]), skip_magic=False)
    assert before == whole_before(second_last), before
    # Every byte up to the end of the last chunk (the closing one); through the
    # summary after it (schemas and indexes, mostly) every 97th byte and the
    # footer's last 64.
    last_chunk_end = max(c.chunk_start_offset + c.chunk_length for c in summary.chunk_indexes)
    cuts = set(range(second_last, last_chunk_end + 1)) | set(range(last_chunk_end, len(data), 97))
    cuts |= set(range(len(data) - 64, len(data)))
    for keep in sorted(cuts):
        got = before + prescriptions_in(io.BytesIO(data[second_last:keep]), skip_magic=True)
        assert got == whole_before(keep), f"cut at {keep} of {len(data)}"
    # And from the magic, at each chunk end, the byte before it, and a stride.
    for keep in sorted(set(range(second_last, len(data), 4093)) | {e - 1 for e in ends} | set(ends)):
        got = prescriptions_in(io.BytesIO(data[:keep]), skip_magic=False)
        assert got == whole_before(keep), f"cut at {keep} of {len(data)}, read from the start"

    for keep in sorted({e - 1 for e in ends[-2:]} | set(ends[-2:]) | {len(data) - 1}):
        cut = server.record_dir.parent / f"cut-{keep}.mcap"
        cut.write_bytes(data[:keep])
        report = server.record_dir.parent / f"cut-{keep}.json"
        rep = subprocess.run(
            [str(_binary()), "replay", str(cut), "--model", str(server.model), "--backend", "cpu",
             "--max-rot-deg", "1e-6", "--max-trans-mm", "1e-6", "--json", str(report)],
            capture_output=True, text=True, timeout=300, check=False,
        )
        assert rep.returncode == 0, rep.stderr + rep.stdout
        r = json.loads(report.read_text())
        want = len(whole_before(keep))
        assert (r["navigators"], r["compared"], r["failed"]) == (want, want, 0), (keep, rep.stdout)
        assert r["truncated"], (keep, r)


def decode_index(pb2, data):
    p = pb2.Prescription()
    p.ParseFromString(data)
    return p.index
