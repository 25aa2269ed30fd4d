"""The scanner bridges against independent peers: an ERTI client written
here from the protocol facts with the struct module, and an MRD client built
on the `ismrmrd` PyPI package (its ImageHeader, Image and Protocol
(De)Serializer). Geometry is checked through the recording: the navigator
the server decoded must carry the affine the client meant (within 1e-4 mm)
and, at every voxel, the value the client put at that world point."""
import ctypes
import json
import re
import socket
import struct
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from conftest import BRIDGE_SLICES, ROOT

# RtExternalImageInfo, in order, as Python's struct lays it out natively
# (no prefix = native sizes and alignment, as x86-64 C does).
ERTI_FIELDS = [
    ("magic", "5s"), ("headerVersion", "i"), ("seriesUID", "64s"), ("scanType", "64s"),
    ("imageType", "16s"), ("note", "256s"), ("dataType", "16s"), ("isLittleEndian", "?"),
    ("isMosaic", "?"), ("pixelSpacingReadMM", "d"), ("pixelSpacingPhaseMM", "d"),
    ("pixelSpacingSliceMM", "d"), ("sliceGapMM", "d"), ("numPixelsRead", "i"),
    ("numPixelsPhase", "i"), ("numSlices", "i"), ("voxelToWorldMatrix", "16f"),
    ("repetitionTimeMS", "i"), ("repetitionDelayMS", "i"), ("currentTR", "i"), ("totalTR", "i"),
    ("isMotionCorrected", "?"), ("mcOrder", "5s"), ("mcTranslationXMM", "d"),
    ("mcTranslationYMM", "d"), ("mcTranslationZMM", "d"), ("mcRotationXRAD", "d"),
    ("mcRotationYRAD", "d"), ("mcRotationZRAD", "d"),
]
ERTI_FORMAT = "".join(f for _, f in ERTI_FIELDS)


class RtExternalImageInfo(ctypes.Structure):
    _fields_ = [
        ("magic", ctypes.c_char * 5), ("headerVersion", ctypes.c_int32),
        ("seriesUID", ctypes.c_char * 64), ("scanType", ctypes.c_char * 64),
        ("imageType", ctypes.c_char * 16), ("note", ctypes.c_char * 256),
        ("dataType", ctypes.c_char * 16), ("isLittleEndian", ctypes.c_bool),
        ("isMosaic", ctypes.c_bool), ("pixelSpacingReadMM", ctypes.c_double),
        ("pixelSpacingPhaseMM", ctypes.c_double), ("pixelSpacingSliceMM", ctypes.c_double),
        ("sliceGapMM", ctypes.c_double), ("numPixelsRead", ctypes.c_int32),
        ("numPixelsPhase", ctypes.c_int32), ("numSlices", ctypes.c_int32),
        ("voxelToWorldMatrix", ctypes.c_float * 16), ("repetitionTimeMS", ctypes.c_int32),
        ("repetitionDelayMS", ctypes.c_int32), ("currentTR", ctypes.c_int32),
        ("totalTR", ctypes.c_int32), ("isMotionCorrected", ctypes.c_bool),
        ("mcOrder", ctypes.c_char * 5), ("mcTranslationXMM", ctypes.c_double),
        ("mcTranslationYMM", ctypes.c_double), ("mcTranslationZMM", ctypes.c_double),
        ("mcRotationXRAD", ctypes.c_double), ("mcRotationYRAD", ctypes.c_double),
        ("mcRotationZRAD", ctypes.c_double),
    ]


def rust_fields(path):
    """(name, offset, size) rows of a codec's `field::ALL` table."""
    text = (ROOT / path).read_text()
    consts = {m[1]: int(m[2]) for m in re.finditer(r"pub const (\w+): usize = (\d+);", text)}
    consts["super::HEADER_SIZE"] = consts.get("HEADER_SIZE")
    consts["super::IMAGE_HEADER_SIZE"] = consts.get("IMAGE_HEADER_SIZE")
    rows = []
    table = text[text.index("pub const ALL"):]
    table = table[:table.index("];")]
    for m in re.finditer(r'\("([^"]+)", ([\w:]+)(?: \+ (\d+))?, (\d+)\)', table):
        off = consts[m[2]] + int(m[3] or 0)
        rows.append((m[1], off, int(m[4])))
    return rows


def test_erti_header_is_616_bytes_as_struct_ctypes_and_the_server_lay_it_out():
    assert struct.calcsize(ERTI_FORMAT) == 616
    assert ctypes.sizeof(RtExternalImageInfo) == 616
    rows = {name: (off, size) for name, off, size in rust_fields("server/src/bridge/erti.rs")}
    assert rows.pop("<end>") == (616, 0)
    for n, ((name, fmt), (cname, _)) in enumerate(zip(ERTI_FIELDS, RtExternalImageInfo._fields_)):
        assert name == cname
        # struct's native offset: the aligned size of everything before, plus this field, less it.
        before = "".join(f for _, f in ERTI_FIELDS[:n])
        start = struct.calcsize(before + fmt) - struct.calcsize(fmt)
        field = getattr(RtExternalImageInfo, name)
        assert field.offset == start, name
        assert rows[name] == (field.offset, field.size), name
    assert len(rows) == len(ERTI_FIELDS)


def test_mrd_image_header_matches_the_ismrmrd_package():
    import ismrmrd

    assert ctypes.sizeof(ismrmrd.ImageHeader) == 198
    rows = {name: (off, size) for name, off, size in rust_fields("server/src/bridge/mrd.rs")}
    assert rows.pop("<end>") == (198, 0)
    names = [n for n, _ in ismrmrd.ImageHeader._fields_]
    assert sorted(names) == sorted(rows)
    for name in names:
        field = getattr(ismrmrd.ImageHeader, name)
        assert rows[name] == (field.offset, field.size), name


# ---- a navigator the clients mean, as a function of the world point ----

def rotation(a, b, c):
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return rz @ ry @ rx


def intensity(world):
    """A blob the untrained model can work with, plus a ramp that makes every
    axis and sign distinguishable."""
    c = np.array([12.0, -20.0, 30.0])
    d = world - c
    r = np.sqrt((d[..., 0] / 36) ** 2 + (d[..., 1] / 42) ** 2 + (d[..., 2] / 30) ** 2)
    return 100.0 + 400.0 * (r < 1) + 0.5 * world[..., 0] + 0.3 * world[..., 1] - 0.2 * world[..., 2]


def world_of(affine, shape):
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1)
    return idx @ affine[:3, :3].T + affine[:3, 3]


def recorded_navigators(record_dir, pb2):
    navs = []
    for f in sorted(Path(record_dir).glob("*.mcap")):
        with open(f, "rb") as fh:
            for _, channel, message in make_reader(fh).iter_messages(topics=["/navigator"]):
                navs.append(pb2.Navigator.FromString(message.data))
    return navs


def recorded_topics(record_dir):
    topics = {}
    for f in sorted(Path(record_dir).glob("*.mcap")):
        with open(f, "rb") as fh:
            for _, channel, _ in make_reader(fh).iter_messages():
                topics[channel.topic] = topics.get(channel.topic, 0) + 1
    return topics


def check_decoded(nav, affine, values, dtype):
    got_affine = np.array(nav.affine).reshape(4, 4)
    assert np.abs(got_affine - affine).max() < 1e-4, got_affine - affine
    dims = tuple(nav.dims)
    assert dims == values.shape
    vox = np.frombuffer(nav.voxels, dtype=dtype).reshape(dims, order="F")  # i fastest
    assert np.array_equal(vox, values)


# ---- ERTI ----

def erti_header(series, sizes, spacing, affine, mosaic, tr):
    values = {
        "magic": b"ERTI", "headerVersion": 1, "seriesUID": series, "scanType": b"EPI",
        "imageType": b"3D", "note": b"", "dataType": b"int16_t", "isLittleEndian": True,
        "isMosaic": mosaic, "pixelSpacingReadMM": spacing[0], "pixelSpacingPhaseMM": spacing[1],
        "pixelSpacingSliceMM": spacing[2], "sliceGapMM": 0.0, "numPixelsRead": sizes[0],
        "numPixelsPhase": sizes[1], "numSlices": sizes[2], "repetitionTimeMS": 3000,
        "repetitionDelayMS": 0, "currentTR": tr, "totalTR": 10, "isMotionCorrected": False,
        "mcOrder": b"", "mcTranslationXMM": 0.0, "mcTranslationYMM": 0.0,
        "mcTranslationZMM": 0.0, "mcRotationXRAD": 0.0, "mcRotationYRAD": 0.0,
        "mcRotationZRAD": 0.0,
    }
    args = []
    for name, fmt in ERTI_FIELDS:
        if name == "voxelToWorldMatrix":
            args.extend(affine.astype(np.float32).ravel().tolist())
        else:
            args.append(values[name])
    return struct.pack(ERTI_FORMAT, *args)


def erti_image(k, mosaic, pre_header):
    """An image whose V indices map to the world through `affine` (V's
    meaning per layout as the protocol facts give it). Returns the message
    bytes, the affine, and V as the server should see it."""
    nr, nphase, ns = 30, 26, 20  # read, phase, slices: all different
    spacing = np.array([6.0, 5.0, 4.0])  # along read, phase, slice
    R = rotation(0.2 + 0.1 * k, -0.15, 0.3)
    affine = np.eye(4)
    if mosaic:
        # V[read, phase, slice]: V's axes are read, phase, slice.
        shape = (nr, nphase, ns)
        affine[:3, :3] = R * spacing
    else:
        # V[slice, phase, read]: V's axes are slice, phase, read.
        shape = (ns, nphase, nr)
        affine[:3, :3] = R * spacing[::-1]
    centre = np.array([10.0 + k, -22.0, 31.0])
    affine[:3, 3] = centre - affine[:3, :3] @ ((np.array(shape) - 1) / 2)
    V = np.round(intensity(world_of(affine, shape))).astype(np.int16)
    if mosaic:
        n = int(np.ceil(np.sqrt(ns)))
        image = np.zeros((n * nr, n * nphase), dtype="<i2")
        for s in range(ns):
            tr_, tc = divmod(s, n)
            image[tr_ * nr:(tr_ + 1) * nr, tc * nphase:(tc + 1) * nphase] = V[:, :, s]
        pixels = image.tobytes()
    else:
        A = np.ascontiguousarray(np.swapaxes(V, 0, 2))  # A[read, phase, slice]
        pixels = A.astype("<i2").tobytes()
    header = erti_header(b"1.3.12.2.1107.5.2.43", (nr, nphase, ns), spacing, affine, mosaic, k + 1)
    msg = header + pixels
    if pre_header:
        msg = struct.pack("<ii", len(header), len(pixels)) + msg
    return msg, affine, V


def ping(sock):
    sock.sendall(b"ping")
    out = b""
    while not out.endswith(b"\0"):
        chunk = sock.recv(4096)
        assert chunk, "transform port closed"
        out += chunk
    return out[:-1].decode("ascii")


def test_erti_images_decode_to_the_meant_geometry_and_pings_answer(bridge_server, stubs):
    pb2, _ = stubs
    ports = bridge_server.ports
    layouts = [(False, False), (False, True), (True, True), (True, False)]
    sent = []
    with socket.create_connection(("127.0.0.1", ports["transforms"]), timeout=30) as tsock:
        assert ping(tsock) == "none"
        with socket.create_connection(("127.0.0.1", ports["images"]), timeout=30) as isock:
            for k, (mosaic, pre) in enumerate(layouts):
                msg, affine, V = erti_image(k, mosaic, pre)
                isock.sendall(msg)
                sent.append((affine, V))
                deadline = time.time() + 60
                while True:
                    answer = ping(tsock)
                    if answer not in ("none", "busy"):
                        break
                    assert time.time() < deadline, "no matrix within 60 s"
                    time.sleep(0.02)
                numbers = [float(x) for x in answer.split()]
                assert len(numbers) == 16, answer
                assert re.fullmatch(r"(-?\d+\.\d{9} ){16}", answer), "C's %0.9f, a space after each"
                M = np.array(numbers).reshape(4, 4)
                assert np.allclose(M[3], [0, 0, 0, 1])
                assert np.allclose(M[:3, :3].T @ M[:3, :3], np.eye(3), atol=1e-6)
                assert ping(tsock) == "none", "each matrix is handed out once"
        tsock.sendall(b"PING")
        reply = tsock.recv(4096)
        assert reply.startswith(b"unrecognized request") and reply.endswith(b"\0")
    bridge_server.stop()
    navs = recorded_navigators(bridge_server.record_dir, pb2)
    assert [n.index for n in navs] == list(range(BRIDGE_SLICES))
    for nav, (affine, V) in zip(navs, sent):
        assert nav.voxel_type == pb2.VOXEL_TYPE_INT16
        check_decoded(nav, affine, V, "<i2")
    topics = recorded_topics(bridge_server.record_dir)
    assert topics["/prescription"] == len(layouts)
    assert topics["/bridge"] >= 2 * len(layouts) + 2


def test_erti_bad_magic_is_refused_and_the_listener_keeps_serving(bridge_server):
    ports = bridge_server.ports
    msg, _, _ = erti_image(0, False, False)
    with socket.create_connection(("127.0.0.1", ports["images"]), timeout=30) as s:
        s.sendall(b"JUNK" + msg[4:])
        try:
            hung_up = s.recv(1) == b""
        except ConnectionResetError:  # it hung up with our bytes unread
            hung_up = True
        assert hung_up, "the server hangs up on a wrong magic"
    with socket.create_connection(("127.0.0.1", ports["transforms"]), timeout=30) as tsock:
        with socket.create_connection(("127.0.0.1", ports["images"]), timeout=30) as s:
            s.sendall(msg)
            deadline = time.time() + 60
            while ping(tsock) in ("none", "busy"):
                assert time.time() < deadline
                time.sleep(0.02)
    with urllib_get(bridge_server.http_port, "/metrics") as text:
        assert re.search(r'e3pose_bridge_errors_total\{kind="frame",protocol="erti"\} 1', text), text


class urllib_get:
    def __init__(self, port, path):
        import urllib.request
        self.text = urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=10).read().decode()

    def __enter__(self):
        return self.text

    def __exit__(self, *a):
        return False


# ---- MRD ----

def mrd_navigator(k):
    """An ismrmrd Image and the affine its header means: x along read_dir,
    y along phase_dir, z along slice_dir, position = the FOV centre."""
    import ismrmrd

    nx, ny, nz = 30, 26, 20
    spacing = np.array([6.0, 5.0, 4.0])
    R = rotation(-0.1, 0.25 - 0.05 * k, 0.4)
    centre = np.array([8.0, -18.0 + k, 28.0])
    affine = np.eye(4)
    affine[:3, :3] = R * spacing
    affine[:3, 3] = centre - affine[:3, :3] @ ((np.array([nx, ny, nz]) - 1) / 2)
    V = intensity(world_of(affine, (nx, ny, nz))).astype(np.float32)  # V[x, y, z]
    data = np.ascontiguousarray(V.transpose(2, 1, 0))[None]  # [channels, z, y, x]
    img = ismrmrd.Image.from_array(
        data,
        field_of_view=tuple(float(v) for v in spacing * [nx, ny, nz]),
        position=tuple(float(v) for v in centre),
        read_dir=tuple(float(v) for v in R[:, 0]),
        phase_dir=tuple(float(v) for v in R[:, 1]),
        slice_dir=tuple(float(v) for v in R[:, 2]),
        image_index=k,
    )
    return img, affine, V


def test_mrd_client_from_the_ismrmrd_package_gets_prescriptions(bridge_server, stubs):
    import ismrmrd

    pb2, _ = stubs
    sent = []
    with socket.create_connection(("127.0.0.1", bridge_server.ports["mrd"]), timeout=60) as s:
        w, r = s.makefile("wb"), s.makefile("rb")
        out = ismrmrd.ProtocolSerializer(w)
        out.serialize(ismrmrd.serialization.ConfigFile("e3pose"))
        out.serialize(ismrmrd.serialization.ConfigText("<config/>"))
        for k in range(BRIDGE_SLICES):
            img, affine, V = mrd_navigator(k)
            out.serialize(img)
            sent.append((affine, V))
        out.close()  # CLOSE, flushed
        replies = [json.loads(t) for t in ismrmrd.ProtocolDeserializer(r).deserialize()]
    # One TEXT per image (maybe out of order), then the server's CLOSE ended the generator.
    assert sorted(x["image_index"] for x in replies) == list(range(BRIDGE_SLICES))
    by_index = {x["image_index"]: x for x in replies}
    bridge_server.stop()
    # Recorded as answered (a superseded navigator is answered first): match by index.
    navs = sorted(recorded_navigators(bridge_server.record_dir, pb2), key=lambda n: n.index)
    assert [n.index for n in navs] == list(range(BRIDGE_SLICES))
    for nav, (affine, V) in zip(navs, sent):
        assert nav.voxel_type == pb2.VOXEL_TYPE_FLOAT32
        check_decoded(nav, affine, V, "<f4")
    for k in range(BRIDGE_SLICES):
        x = by_index[k]
        assert x["type"] == "e3pose.prescription" and x["index"] == k
        if x["status"] == "ERROR":
            continue
        # A superseded navigator may reuse an earlier pose, but every matrix
        # must be a slice frame: a rotation plus the centre.
        M = np.array(x["matrix"]).reshape(4, 4)
        assert np.allclose(M[:3, :3].T @ M[:3, :3], np.eye(3), atol=1e-6)
        assert np.allclose(M[:3, 3], x["plane"]["origin"])
    topics = recorded_topics(bridge_server.record_dir)
    assert topics["/prescription"] == BRIDGE_SLICES
    assert topics["/bridge"] == 3  # CONFIG_FILE, CONFIG_TEXT, CLOSE


def test_mrd_unknown_message_id_gets_a_reason_and_close(bridge_server):
    import ismrmrd

    with socket.create_connection(("127.0.0.1", bridge_server.ports["mrd"]), timeout=30) as s:
        s.sendall(struct.pack("<H", 777))
        got = list(ismrmrd.ProtocolDeserializer(s.makefile("rb")).deserialize())
    assert len(got) == 1 and "unknown MRD message id 777" in json.loads(got[0])["reason"]
