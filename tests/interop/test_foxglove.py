"""The Foxglove views against independent peers: a real `e3pose serve`
records a session, and the Python mcap reader with the official
foxglove-schemas-protobuf classes decodes every Foxglove topic of it; the
live view is read by a plain `websockets` client speaking the Foxglove
WebSocket protocol (subprotocol foxglove.sdk.v1)."""
import base64
import json
import struct
import time

import grpc
import numpy as np
from conftest import ROOT, Server, _free_port
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.VoxelGrid_pb2 import VoxelGrid
from google.protobuf import descriptor_pb2
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from test_grpc_mcap import K, navigator, start, vec
from websockets.sync.client import connect

DIMS = (24, 24, 16)
SPACING = 6.0
ORIGIN = np.array([-70.0, -70.0, -45.0])

FOXGLOVE_TOPICS = {
    "/head_pose": ("foxglove.PoseInFrame", PoseInFrame),
    "/navigator_centre_slice": ("foxglove.RawImage", RawImage),
    "/navigator_grid": ("foxglove.VoxelGrid", VoxelGrid),
    "/tf": ("foxglove.FrameTransform", FrameTransform),
    "/scene": ("foxglove.SceneUpdate", SceneUpdate),
    "/brain_mask": ("foxglove.VoxelGrid", VoxelGrid),
}


def rotation(q):
    """The rotation matrix of a foxglove Quaternion (x, y, z, w)."""
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def check_grid_is_the_navigator(grid, nav):
    """A navigator's VoxelGrid: its cells are its voxels, where its affine puts them."""
    assert grid.frame_id == "lps"
    assert (grid.column_count, grid.row_count) == DIMS[:2]
    assert vec(grid.cell_size).tolist() == [SPACING] * 3
    assert (grid.cell_stride, grid.row_stride, grid.slice_stride) == (4, 4 * DIMS[0], 4 * DIMS[0] * DIMS[1])
    assert len(grid.data) == 4 * np.prod(DIMS) == len(nav.voxels)
    assert [(f.name, f.offset, f.type) for f in grid.fields] == [("intensity", 0, 7)]  # FLOAT32
    # The axis-aligned affine: the cells are the voxels byte for byte (i fastest),
    # and the grid's corner is half a voxel before voxel 0's centre.
    assert grid.data == nav.voxels
    assert np.allclose(vec(grid.pose.position), ORIGIN - SPACING / 2)
    assert np.allclose(rotation(grid.pose.orientation), np.eye(3))


def test_every_foxglove_topic_of_a_real_recording_decodes_and_matches_the_exchange(server, stubs):
    pb2, pb2_grpc = stubs
    sent = {}
    with grpc.insecure_channel(server.target) as ch:
        stub = pb2_grpc.PoseFeedbackStub(ch)
        sid = start(stub, pb2).session_id
        replies = []
        for k in range(K):
            n = navigator(pb2, sid, k, dims=DIMS, spacing=SPACING)
            sent[k] = n
            replies.append(stub.Estimate(n))
        # A navigator's brain mask is handed to the recorder just after its
        # reply goes out; give the last one that moment before closing.
        time.sleep(0.5)
        end = stub.EndSession(pb2.EndSessionRequest(session_id=sid))
    assert all(r.HasField("pose") for r in replies), [r.reason for r in replies]

    by_topic = {}
    with open(end.recording, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            if channel.topic in FOXGLOVE_TOPICS:
                name, cls = FOXGLOVE_TOPICS[channel.topic]
                assert (schema.name, schema.encoding, channel.message_encoding) == (name, "protobuf", "protobuf")
                # The file's own schema (mcap-protobuf) and the official classes agree.
                official = cls.FromString(message.data)
                assert official.SerializeToString(deterministic=True) == cls.FromString(
                    decoded.SerializeToString()).SerializeToString(deterministic=True)
                decoded = official
            by_topic.setdefault(channel.topic, []).append((message.log_time, decoded))
    # The e3pose.v1 topics are as before.
    assert len(by_topic["/navigator"]) == K and len(by_topic["/prescription"]) == K
    # One of each view per exchange (the mask once the reply is sent).
    for topic in FOXGLOVE_TOPICS:
        assert len(by_topic.get(topic, [])) == K, (topic, len(by_topic.get(topic, [])))

    prescriptions = {t: p for t, p in by_topic["/prescription"]}
    for t, tf in by_topic["/tf"]:
        # Written with the prescription: same log time, same pose.
        p = prescriptions[t]
        assert (tf.parent_frame_id, tf.child_frame_id) == ("lps", "head")
        assert np.allclose(vec(tf.translation), vec(p.pose.translation), atol=1e-9)
        assert np.allclose(rotation(tf.rotation), np.array(p.pose.rotation).reshape(3, 3), atol=1e-9)
        assert tf.timestamp.ToNanoseconds() == t

    for t, grid in by_topic["/navigator_grid"]:
        check_grid_is_the_navigator(grid, sent[prescriptions[t].index])

    for t, img in by_topic["/navigator_centre_slice"]:
        assert img.encoding == "32FC1" and (img.width, img.height) == DIMS[:2]
        vox = np.frombuffer(sent[prescriptions[t].index].voxels, "<f4").reshape(DIMS, order="F")
        assert np.array_equal(np.frombuffer(img.data, "<f4").reshape(DIMS[1], DIMS[0]).T, vox[:, :, DIMS[2] // 2])

    for t, scene in by_topic["/scene"]:
        p = prescriptions[t]
        ents = {e.id: e for e in scene.entities}
        assert set(ents) == {"planned", "prescribed", "head_axes"}
        assert all(e.frame_id == "lps" for e in ents.values())
        assert len(ents["planned"].cubes) == K
        cube = ents["prescribed"].cubes[0]
        assert np.allclose(vec(cube.pose.position), vec(p.next_plane.origin), atol=1e-9)
        R = rotation(cube.pose.orientation)
        assert np.allclose(R[:, 2], vec(p.next_plane.normal), atol=1e-9)
        assert np.allclose(R[:, 0], vec(p.next_plane.read), atol=1e-9)
        assert abs(cube.size.z - 3.0) < 1e-12  # the plan's slice thickness
        # The prescribed plane is one of the planned stack's cubes.
        assert any(np.allclose(vec(c.pose.position), vec(p.next_plane.origin), atol=1e-9)
                   for c in ents["planned"].cubes)
        pose_R = np.array(p.pose.rotation).reshape(3, 3)
        for axis, arrow in enumerate(ents["head_axes"].arrows):
            assert np.allclose(vec(arrow.pose.position), vec(p.pose.translation), atol=1e-9)
            assert np.allclose(rotation(arrow.pose.orientation)[:, 0], pose_R[:, axis], atol=1e-9)

    check_the_layout_against(by_topic)

    # The masks follow their prescriptions, in order: brain cells times the
    # cell volume is the brain volume the prescription reports.
    masks = [m for _, m in by_topic["/brain_mask"]]
    ordered = [p for _, p in sorted(by_topic["/prescription"], key=lambda tp: tp[0])]
    for mask, p in zip(masks, ordered):
        assert [(f.name, f.type) for f in mask.fields] == [("red", 1), ("green", 1), ("blue", 1), ("alpha", 1)]
        cells = np.frombuffer(mask.data, np.uint8).reshape(-1, 4)
        assert mask.slice_stride == 4 * mask.row_count * mask.column_count
        assert len(mask.data) % mask.slice_stride == 0
        cell_ml = np.prod(vec(mask.cell_size)) / 1000.0
        assert abs((cells[:, 3] > 0).sum() * cell_ml - p.brain_volume_ml) < 1e-6 * max(1.0, p.brain_volume_ml)


def check_the_layout_against(by_topic):
    """Every topic the shipped layout shows is in the recording, and every
    plotted path reads a number from that topic's messages."""
    layout = json.loads((ROOT / "deploy" / "foxglove" / "e3pose-layout.json").read_text())
    panels = layout["configById"]
    kinds = {pid.split("!")[0] for pid in panels}
    assert {"3D", "Image", "Plot"} <= kinds, kinds
    shown = set()
    for pid, cfg in panels.items():
        if pid.startswith("3D!"):
            assert cfg["followTf"] in ("lps", "head")
            shown |= {t for t, c in cfg["topics"].items() if c.get("visible")}
        if pid.startswith("Image!"):
            shown.add(cfg["imageMode"]["imageTopic"])
        if pid.startswith("RawMessages!"):
            shown.add(cfg["topicPath"])
        if pid.startswith("Plot!"):
            for path in cfg["paths"]:
                topic, *fields = path["value"].split(".")
                shown.add(topic)
                _, msg = by_topic[topic][0]
                for f in fields:
                    msg = getattr(msg, f)
                assert isinstance(msg, (int, float)), (path["value"], msg)
    assert {"/navigator_grid", "/brain_mask", "/scene", "/navigator_centre_slice", "/prescription"} <= shown
    missing = shown - set(by_topic)
    assert not missing, missing


def _ws_messages(ws, until, timeout_s=60):
    """Reads the live view until `until(text_or_binary)` says stop."""
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        try:
            msg = ws.recv(timeout=max(0.1, deadline - time.time()))
        except TimeoutError:
            break
        if until(msg):
            return
    raise AssertionError("the live view did not send what was expected in time")


def test_the_live_view_streams_the_new_topics_to_a_plain_websocket_client(tmp_path, stubs):
    pb2, pb2_grpc = stubs
    port = _free_port()
    s = Server(tmp_path, f'[foxglove]\nlive = true\nlive_bind = "127.0.0.1:{port}"\n')
    try:
        with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                     max_size=None, open_timeout=30) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            channels = {}

            def advertised(msg):
                if isinstance(msg, str):
                    m = json.loads(msg)
                    if m.get("op") == "advertise":
                        for c in m["channels"]:
                            channels[c["topic"]] = c
                return {"/navigator_grid", "/tf", "/scene", "/brain_mask", "/prescription"} <= set(channels)

            _ws_messages(ws, advertised, timeout_s=30)
            grid_channel = channels["/navigator_grid"]
            assert grid_channel["encoding"] == "protobuf" and grid_channel["schemaName"] == "foxglove.VoxelGrid"
            # The schema comes along (a base64 FileDescriptorSet naming the type).
            fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(grid_channel["schema"]))
            assert any(m.name == "VoxelGrid" for f in fds.file for m in f.message_type)
            wanted = {"/navigator_grid": VoxelGrid, "/tf": FrameTransform, "/scene": SceneUpdate,
                      "/brain_mask": VoxelGrid, "/prescription": None}
            subs = {i + 1: topic for i, topic in enumerate(wanted)}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": channels[topic]["id"]} for i, topic in subs.items()]}))
            time.sleep(1.0)  # the subscription reaches the server before the exchange

            with grpc.insecure_channel(s.target) as ch:
                stub = pb2_grpc.PoseFeedbackStub(ch)
                sid = start(stub, pb2).session_id
                nav = navigator(pb2, sid, 0, dims=DIMS, spacing=SPACING)
                reply = stub.Estimate(nav)
                assert reply.HasField("pose"), reply.reason
                got = {}

                def received(msg):
                    if isinstance(msg, bytes) and msg[0] == 0x01:  # message data
                        sub, _log_time = struct.unpack_from("<IQ", msg, 1)
                        topic = subs[sub]
                        payload = msg[13:]
                        cls = wanted[topic]
                        got[topic] = cls.FromString(payload) if cls else pb2.Prescription.FromString(payload)
                    return set(wanted) <= set(got)

                _ws_messages(ws, received)
                stub.EndSession(pb2.EndSessionRequest(session_id=sid))
        check_grid_is_the_navigator(got["/navigator_grid"], nav)
        tf = got["/tf"]
        assert (tf.parent_frame_id, tf.child_frame_id) == ("lps", "head")
        assert np.allclose(vec(tf.translation), vec(reply.pose.translation), atol=1e-9)
        assert np.allclose(rotation(tf.rotation), np.array(reply.pose.rotation).reshape(3, 3), atol=1e-9)
        assert got["/prescription"].index == 0 and got["/prescription"].session_id == sid
        assert {e.id for e in got["/scene"].entities} == {"planned", "prescribed", "head_axes"}
        assert got["/brain_mask"].fields[3].name == "alpha"
    finally:
        s.stop()
    # The server logged no volume data: its log is small and names the live view.
    log = s.proc.stderr.read().decode()
    assert "Foxglove live view listening" in log
    assert len(log) < 50_000, len(log)


def test_a_live_view_beyond_loopback_is_refused_at_start(tmp_path):
    port = _free_port()
    try:
        Server(tmp_path, f'[foxglove]\nlive = true\nlive_bind = "0.0.0.0:{port}"\n')
        raise AssertionError("a non-loopback live view must be refused without allow_remote")
    except RuntimeError as e:
        assert "foxglove.live_bind" in str(e) and "allow_remote" in str(e), e
