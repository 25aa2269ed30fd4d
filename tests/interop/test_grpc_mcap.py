"""The server against independent peers: a grpcio client with stubs from
grpcio-tools, and the Python mcap + mcap-protobuf-support readers."""
import json
import queue
import signal
import subprocess
import time

import urllib.request

import grpc
import pytest
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from prometheus_client.parser import text_string_to_metric_families
import numpy as np
from mcap.reader import make_reader
from mcap.exceptions import EndOfFile
from mcap.records import Message
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from conftest import Server, _binary, assert_served

K = 4
THICKNESS, SPACING = 3.0, 3.5
# The burst's first navigator: 96 x 96 x 64 voxels (2.4 MB), slow to estimate.
BIG = (96, 96, 64)


def navigator(pb2, session_id, k, dims=(24, 24, 16), spacing=6.0):
    rng = np.random.default_rng(k)
    i, j, kk = np.meshgrid(*[np.arange(d) for d in dims], indexing="ij")
    c = [(d - 1) / 2 + 0.7 * k for d in dims]
    r = np.sqrt(((i - c[0]) / 6) ** 2 + ((j - c[1]) / 7) ** 2 + ((kk - c[2]) / 5) ** 2)
    vol = (100 + 400 * (r < 1) + rng.normal(0, 5, dims)).astype(np.float32)
    a = np.eye(4)
    a[:3, :3] *= spacing
    a[:3, 3] = [-70.0, -70.0, -45.0]
    return pb2.Navigator(
        session_id=session_id, index=k, acquisition_time_s=3.0 * k, dims=list(dims),
        voxel_type=pb2.VOXEL_TYPE_FLOAT32,
        voxels=vol.astype("<f4").tobytes(order="F"),  # i fastest
        affine=a.ravel().tolist(),
    )


def start(stub, pb2):
    plan = pb2.StackPlan(
        parallel=pb2.ParallelStack(orientation=pb2.SLICE_ORIENTATION_AXIAL, slices=K),
        thickness_mm=THICKNESS, spacing_mm=SPACING,
    )
    return stub.StartSession(pb2.StartSessionRequest(client_name="grpcio", plan=plan))


def vec(v):
    return np.array([v.x, v.y, v.z])


@pytest.fixture
def one_worker_server(tmp_path):
    """One worker (pinned, not left to the default) and no deadline shedding:
    the conditions under which the burst below must supersede."""
    s = Server(tmp_path, "[workers]\nthreads = 1\nreply_budget_ms = 0\n")
    yield s
    s.stop()


def test_stream_session_matches_T_times_P(one_worker_server, stubs):
    server = one_worker_server
    pb2, pb2_grpc = stubs
    with grpc.insecure_channel(server.target) as ch:
        stub = pb2_grpc.PoseFeedbackStub(ch)
        started = start(stub, pb2)
        sid = started.session_id
        assert len(started.planned_slices) == K
        # Scanner cadence: the next navigator goes once the last reply is back.
        requests = queue.Queue()
        stream = stub.Stream(iter(requests.get, None))
        replies = []
        for k in range(K):
            requests.put(navigator(pb2, sid, k))
            replies.append(next(stream))
        requests.put(None)
        assert list(stream) == []
        assert [r.index for r in replies] == list(range(K))
        for r in replies:
            # The untrained model's axes may be flagged (LOW_CONFIDENCE/FALLBACK);
            # whatever pose a reply carries, its plane must be T·P of that pose.
            assert r.status != pb2.STATUS_ERROR and r.HasField("pose"), r.reason
            R = np.array(r.pose.rotation).reshape(3, 3)
            t = vec(r.pose.translation)
            assert np.allclose(R.T @ R, np.eye(3), atol=1e-6) and abs(np.linalg.det(R) - 1) < 1e-6
            # Axial slice k of the plan, in the head frame: normal e_z, offset along it.
            offset = (r.index - (K - 1) / 2) * SPACING
            origin_h = np.array([0, 0, offset])
            assert np.allclose(vec(r.next_plane.origin), R @ origin_h + t, atol=1e-6)
            assert np.allclose(vec(r.next_plane.read), R[:, 0], atol=1e-9)
            assert np.allclose(vec(r.next_plane.phase), R[:, 1], atol=1e-9)
            assert np.allclose(vec(r.next_plane.normal), R[:, 2], atol=1e-9)
            assert np.allclose(vec(r.next_fov_centre), t)
        # Bad input over the same channel: the right codes, with reasons.
        bad = navigator(pb2, sid, 0)
        bad.dims[:] = [24, 24, 15]
        try:
            stub.Estimate(bad)
            raise AssertionError("wrong size must be refused")
        except grpc.RpcError as e:
            assert e.code() == grpc.StatusCode.INVALID_ARGUMENT and "bytes" in e.details()
        try:
            stub.Estimate(navigator(pb2, "nope", 0))
            raise AssertionError("unknown session must be refused")
        except grpc.RpcError as e:
            assert e.code() == grpc.StatusCode.NOT_FOUND
        # A burst faster than the worker: every navigator still gets exactly
        # one reply; the waiting ones are superseded by the newest. The rule
        # (worker.rs, `submit`): a navigator that arrives while an older one
        # of its session still waits for a worker replaces it, and the older
        # is answered at once. Superseding is certain here: there is one
        # worker, and the burst's navigator 0 is BIG (590k voxels, which its
        # decode and preprocessing each pass over: its estimate took 0.24 to
        # 0.6 s in five debug-build runs on a 2-core machine, a small one
        # 0.03 s), while navigators 1..3 (36 KB each) follow it on the same
        # stream at once. Either the worker has taken navigator 0 when 1
        # arrives (then 1 waits behind that long estimate and 2 replaces it;
        # what those runs gave: 1 and 2 superseded), or it has not (then 1
        # replaces 0). No shedding (reply_budget_ms = 0) and a queue with room,
        # so no navigator is answered unestimated for another reason.
        first = navigator(pb2, sid, 0, dims=BIG, spacing=144.0 / BIG[0])
        burst = list(stub.Stream(iter([first] + [navigator(pb2, sid, k) for k in range(1, K)])))
        assert sorted(r.index for r in burst) == list(range(K))
        superseded = [r for r in burst if "superseded" in r.reason]
        assert superseded, [(r.index, r.reason) for r in burst]
        # The newest is never superseded: nothing came after it.
        assert all(r.index != K - 1 for r in superseded), [(r.index, r.reason) for r in burst]
        # The safety table: a superseded navigator keeps the session's last
        # confirmed pose (FALLBACK); without one it is an ERROR without a pose.
        # Only an OK reply confirms a pose, and this untrained model's
        # estimates are implausible (LOW_CONFIDENCE, never the reference).
        confirmed_before = any(r.status == pb2.STATUS_OK for r in replies)
        never_confirmed = not any(r.status == pb2.STATUS_OK for r in replies + burst)
        for r in superseded:
            assert r.status in (pb2.STATUS_FALLBACK, pb2.STATUS_ERROR), r.reason
            assert r.HasField("pose") == (r.status == pb2.STATUS_FALLBACK), r.reason
            if confirmed_before:
                assert r.status == pb2.STATUS_FALLBACK, r.reason
                assert r.reason.startswith(
                    "superseded by a newer navigator; keeping the last confirmed pose"), r.reason
            if never_confirmed:
                assert r.status == pb2.STATUS_ERROR, r.reason
                assert r.reason == "superseded by a newer navigator", r.reason
        end = stub.EndSession(pb2.EndSessionRequest(session_id=sid))
        assert end.navigators == 2 * K + 1 and end.prescriptions == 2 * K

    # The whole recording decodes with the independent readers.
    with open(end.recording, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        topics = {}
        fox_poses = 0
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
            assert schema.encoding == "protobuf"
            assert type(decoded).DESCRIPTOR.full_name == schema.name
            if channel.topic == "/navigator":
                sizes = (24 * 24 * 16 * 4, BIG[0] * BIG[1] * BIG[2] * 4)
                assert len(decoded.voxels) in sizes or decoded.dims[2] == 15
            if channel.topic == "/head_pose":
                # The official Foxglove classes read our bytes the same way.
                official = PoseInFrame.FromString(message.data)
                assert official.frame_id == "lps" and abs(official.pose.orientation.w) <= 1
                fox_poses += 1
            if channel.topic == "/navigator_centre_slice":
                img = RawImage.FromString(message.data)
                assert img.encoding == "32FC1" and len(img.data) == img.step * img.height
        expected = {"/session": 1, "/navigator": 2 * K + 1, "/prescription": 2 * K, "/error": 1, "/session_end": 1}
        assert {t: n for t, n in topics.items() if t in expected} == expected
        # Every processed navigator (the K at cadence, at least one of the burst) has its views.
        assert K + 1 <= fox_poses == topics["/navigator_centre_slice"] <= 2 * K


def test_metrics_parse_as_prometheus_text(server, stubs):
    pb2, pb2_grpc = stubs
    with grpc.insecure_channel(server.target) as ch:
        stub = pb2_grpc.PoseFeedbackStub(ch)
        sid = start(stub, pb2).session_id
        for k in range(2):
            stub.Estimate(navigator(pb2, sid, k))
        bad = navigator(pb2, sid, 2)
        bad.voxel_type = 77
        try:
            stub.Estimate(bad)
        except grpc.RpcError:
            pass
    text = urllib.request.urlopen(f"http://127.0.0.1:{server.http_port}/metrics", timeout=10).read().decode()
    families = {f.name: f for f in text_string_to_metric_families(text)}
    assert sum(s.value for s in families["e3pose_navigators"].samples if s.name.endswith("_total")) == 3
    replies = sum(s.value for s in families["e3pose_replies"].samples if s.name.endswith("_total"))
    assert replies == 2
    rejected = {s.labels["code"]: s.value for s in families["e3pose_rejected"].samples if s.name.endswith("_total")}
    assert rejected == {"InvalidArgument": 1}
    stages = {s.labels["stage"] for s in families["e3pose_stage_seconds"].samples}
    assert {"queue", "decode", "preprocess", "segment", "crop", "rotate", "total"} <= stages
    ready = urllib.request.urlopen(f"http://127.0.0.1:{server.http_port}/readyz", timeout=10)
    assert ready.status == 200


def test_sigkill_mid_session_leaves_a_readable_recording(server, stubs):
    pb2, pb2_grpc = stubs
    with grpc.insecure_channel(server.target) as ch:
        stub = pb2_grpc.PoseFeedbackStub(ch)
        sid = start(stub, pb2).session_id
        for k in range(3):
            stub.Estimate(navigator(pb2, sid, k))
    time.sleep(0.5)  # the writer thread flushes each exchange's chunk
    server.proc.send_signal(signal.SIGKILL)
    server.proc.wait(timeout=10)
    path = server.record_dir / f"{sid}.mcap"
    seen = {}
    with open(path, "rb") as f:
        # No footer or summary after a crash: read the records as a stream.
        records = StreamReader(f, skip_magic=False, emit_chunks=False).records
        try:
            for record in records:
                if isinstance(record, Message):
                    seen[record.channel_id] = seen.get(record.channel_id, 0) + 1
        except EndOfFile:
            pass  # no footer: the process died before closing the file
    assert sum(seen.values()) >= 1 + 2 * 3, f"messages recovered per channel: {seen}"

    # `e3pose replay` reads the same crashed file: it says where it stops and
    # replays the three exchanges before that point through the same model.
    report = server.record_dir.parent / "crash-replay.json"
    rep = subprocess.run(
        [str(_binary()), "replay", str(path), "--model", str(server.model), "--backend", "cpu",
         "--max-rot-deg", "1e-6", "--max-trans-mm", "1e-6", "--json", str(report)],
        capture_output=True, text=True, timeout=300,
    )
    assert rep.returncode == 0, rep.stderr + rep.stdout
    assert "recording cut off" in rep.stdout, rep.stdout
    r = json.loads(report.read_text())
    assert r["truncated"] and "stops mid-record" in r["truncated"], r["truncated"]
    assert (r["navigators"], r["compared"], r["failed"]) == (3, 3, 0), rep.stdout


def test_standard_health_and_reflection_services(server):
    ident = lambda b: b  # noqa: E731 — raw protobuf bytes, encoded by hand below
    with grpc.insecure_channel(server.target) as ch:
        check = ch.unary_unary("/grpc.health.v1.Health/Check", request_serializer=ident, response_deserializer=ident)
        # HealthCheckRequest{service=""} is empty; HealthCheckResponse{status=SERVING(1)} is 08 01.
        assert check(b"", timeout=10) == b"\x08\x01"
        named = b"\x0a" + bytes([len(b"e3pose.v1.PoseFeedback")]) + b"e3pose.v1.PoseFeedback"
        assert check(named, timeout=10) == b"\x08\x01"
        reflect = ch.stream_stream(
            "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
            request_serializer=ident, response_deserializer=ident,
        )
        # ServerReflectionRequest{list_services=""}: field 7, length 0.
        replies = list(reflect(iter([b"\x3a\x00"]), timeout=10))
        assert len(replies) == 1 and b"e3pose.v1.PoseFeedback" in replies[0]


def test_sigterm_closes_open_recordings(server, stubs):
    pb2, pb2_grpc = stubs
    with grpc.insecure_channel(server.target) as ch:
        stub = pb2_grpc.PoseFeedbackStub(ch)
        sid = start(stub, pb2).session_id
        stub.Estimate(navigator(pb2, sid, 0))
    server.stop()  # SIGTERM, then wait for a clean exit
    assert server.proc.returncode == 0, server.proc.stderr.read().decode()
    with open(server.record_dir / f"{sid}.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count >= 4
        ends = [d for _, c, _, d in reader.iter_decoded_messages(topics=["/session_end"])]
        assert len(ends) == 1 and ends[0].why == "server shutdown" and ends[0].navigators == 1


def constant_calibration(p30: float, p15: float, views: int = 1) -> dict:
    """A confidence.json whose models ignore the signals: P = the given constants."""
    logit = lambda p: float(np.log(p / (1 - p)))  # noqa: E731
    return {"format": "e3pose-confidence/1", "views": views,
            "miss_30": {"intercept": logit(p30), "terms": []},
            "miss_15": {"intercept": logit(p15), "terms": []},
            "max_miss_probability": 0.5, "provenance": "interop test"}


def test_confidence_and_tracking_fields_reach_grpcio_and_the_recording(tmp_path, stubs):
    pb2, pb2_grpc = stubs
    # The permissive bundle's estimates fail the agreement check; with it
    # off, the constant calibration alone decides (0.2 < 0.5: OK).
    s = Server(tmp_path, "[safety]\nmin_axis_agreement = 0.0\nmax_orthogonality_residual = 4.0\nmax_brain_ml = 1.0e6\n",
               calibration=constant_calibration(0.2, 0.4))
    try:
        with grpc.insecure_channel(s.target) as ch:
            stub = pb2_grpc.PoseFeedbackStub(ch)
            plan = pb2.StackPlan(
                parallel=pb2.ParallelStack(orientation=pb2.SLICE_ORIENTATION_AXIAL, slices=K),
                thickness_mm=THICKNESS, spacing_mm=SPACING)
            started = stub.StartSession(pb2.StartSessionRequest(
                client_name="grpcio", plan=plan,
                options=pb2.SessionOptions(tracking=pb2.TRACKING_PREDICTED)))
            replies = []
            for k in range(K):
                # One head that does not move (the untrained model's estimates
                # of moving blobs jump about): every estimate passes the table.
                n = navigator(pb2, started.session_id, 0)
                n.index, n.acquisition_time_s = k, 3.0 * k
                replies.append(stub.Estimate(n))
            end = stub.EndSession(pb2.EndSessionRequest(session_id=started.session_id))
        for k, r in enumerate(replies):
            assert_served(pb2, r, k)
            assert r.HasField("p_error_over_30") and abs(r.p_error_over_30 - 0.2) < 1e-9
            assert abs(r.p_error_over_15 - 0.4) < 1e-9
            assert r.HasField("estimated_pose")
            # The held first estimate goes out as it is; the track begins
            # when the next navigator confirms it.
            if k == 0:
                assert r.pose_source == pb2.POSE_SOURCE_ESTIMATE and r.predicted_ahead_s == 0.0
            else:
                assert r.pose_source == pb2.POSE_SOURCE_PREDICTED and r.predicted_ahead_s == 1.0
            assert r.timings.confidence_ms > 0  # one view ran
        with open(end.recording, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            recorded = {}
            for _, channel, _, decoded in reader.iter_decoded_messages():
                recorded.setdefault(channel.topic, []).append(decoded)
        assert recorded["/session"][0].tracking == pb2.TRACKING_PREDICTED
        assert recorded["/session"][0].slice_delay_s == 1.0
        assert [p.p_error_over_30 for p in recorded["/prescription"]] == [r.p_error_over_30 for r in replies]
        assert [p.pose_source for p in recorded["/prescription"]] == [r.pose_source for r in replies]
        # /metrics counts them.
        text = urllib.request.urlopen(f"http://127.0.0.1:{s.http_port}/metrics", timeout=10).read().decode()
        families = {f.name: f for f in text_string_to_metric_families(text)}
        count = [x.value for x in families["e3pose_miss_probability"].samples if x.name.endswith("_count")]
        assert count == [K]
        sources = {x.labels["source"]: x.value for x in families["e3pose_pose_source"].samples
                   if x.name.endswith("_total")}
        assert sources == {"POSE_SOURCE_ESTIMATE": 1, "POSE_SOURCE_PREDICTED": K - 1}
        # A confident miss (P 0.9 > 0.5) is never OK.
    finally:
        s.stop()
    s2 = Server(tmp_path / "miss", "[safety]\nmin_axis_agreement = 0.0\nmax_orthogonality_residual = 4.0\nmax_brain_ml = 1.0e6\n",
                calibration=constant_calibration(0.9, 0.95, views=0))
    try:
        with grpc.insecure_channel(s2.target) as ch:
            stub = pb2_grpc.PoseFeedbackStub(ch)
            sid = start(stub, pb2).session_id
            r = stub.Estimate(navigator(pb2, sid, 0))
            assert r.status == pb2.STATUS_LOW_CONFIDENCE, r.reason
            assert r.reason.startswith("low confidence: P(error > 30°) = 0.90 > 0.50"), r.reason
    finally:
        s2.stop()


def test_bad_frames_inside_one_stream_are_answered_and_the_scan_goes_on(server, stubs):
    """Audit M7: over one grpcio Stream, a frame of the wrong size, one of an
    unknown voxel type, one with NaN, and one for an unknown session each get
    a STATUS_ERROR reply naming what was wrong; the good frames around them
    are answered as usual, and the stream ends cleanly."""
    pb2, pb2_grpc = stubs
    with grpc.insecure_channel(server.target) as ch:
        stub = pb2_grpc.PoseFeedbackStub(ch)
        sid = start(stub, pb2).session_id
        frames = [navigator(pb2, sid, 0)]
        short = navigator(pb2, sid, 1)
        short.voxels = short.voxels[:-4]
        frames.append(short)
        odd = navigator(pb2, sid, 2)
        odd.voxel_type = 77
        frames.append(odd)
        nan = navigator(pb2, sid, 3)
        vox = np.frombuffer(nan.voxels, dtype="<f4").copy()
        vox[5] = np.nan
        nan.voxels = vox.tobytes()
        frames.append(nan)
        frames.append(navigator(pb2, "no-such-session", 0))
        frames.append(navigator(pb2, sid, 3))
        requests = queue.Queue()
        stream = stub.Stream(iter(requests.get, None))
        replies = []
        for f in frames:  # at scanner cadence: one in flight at a time
            requests.put(f)
            replies.append(next(stream))
        requests.put(None)
        assert list(stream) == []
    assert [r.index for r in replies] == [0, 1, 2, 3, 0, 3]
    good = [replies[0], replies[5]]
    for r in good:
        assert r.status != pb2.STATUS_ERROR and r.HasField("pose"), r.reason
    bad = replies[1:5]
    for r in bad:
        assert r.status == pb2.STATUS_ERROR and not r.HasField("pose"), r
    assert "bytes" in bad[0].reason, bad[0].reason
    assert "voxel_type" in bad[1].reason and "77" in bad[1].reason, bad[1].reason
    assert "finite" in bad[2].reason.lower() or "nan" in bad[2].reason.lower(), bad[2].reason
    assert "unknown session" in bad[3].reason, bad[3].reason
    assert bad[3].session_id == "no-such-session"


def test_python_reflection_discovers_the_service_and_a_call_built_from_it_works(server):
    """Python's grpcio-reflection speaks reflection v1alpha: from the server's
    answers alone it finds e3pose.v1.PoseFeedback, builds the StartSession
    request type, and the call succeeds."""
    from google.protobuf import descriptor_pool, message_factory
    from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

    with grpc.insecure_channel(server.target) as ch:
        db = ProtoReflectionDescriptorDatabase(ch)
        assert "e3pose.v1.PoseFeedback" in db.get_services()
        pool = descriptor_pool.DescriptorPool(db)
        service = pool.FindServiceByName("e3pose.v1.PoseFeedback")
        method = service.FindMethodByName("StartSession")
        request_cls = message_factory.GetMessageClass(method.input_type)
        response_cls = message_factory.GetMessageClass(method.output_type)
        plan_cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("e3pose.v1.StackPlan"))
        request = request_cls(client_name="reflection", plan=plan_cls(
            parallel={"orientation": 3, "slices": 4}, thickness_mm=3.0, spacing_mm=3.5))
        call = ch.unary_unary(f"/{service.full_name}/{method.name}",
                              request_serializer=lambda m: m.SerializeToString(),
                              response_deserializer=response_cls.FromString)
        started = call(request, timeout=10)
        assert len(started.session_id) > 0 and len(started.planned_slices) == 4
