"""Seed corpora for the bridge fuzz targets: a few well-formed ERTI images
(plain, pre-header, mosaic) and MRD streams (CONFIG_FILE, HEADER, IMAGE with
and without attributes, TEXT, CLOSE), so the fuzzer starts past the magic
and the headers. Written from the protocol facts with `struct`.

    python3 make_seeds.py   # writes corpus/erti_framer/ and corpus/mrd_framer/
"""
import os
import struct

ERTI = "5si64s64s16s256s16s??ddddiii16fiiii?5sdddddd"  # native x86-64 alignment


def erti(mosaic=False):
    nr, np_, ns = 4, 4, 3
    affine = [2, 0, 0, -4, 0, 2, 0, -4, 0, 0, 2, -2, 0, 0, 0, 1]
    h = struct.pack(ERTI, b"ERTI", 1, b"1.2.3", b"nav", b"3D", b"", b"int16_t", True, mosaic,
                    2.0, 2.0, 2.0, 0.0, nr, np_, ns, *affine, 3000, 0, 1, 0, False, b"",
                    0, 0, 0, 0, 0, 0)
    h += b"\0" * (616 - len(h))
    n = (2 * nr) * (2 * np_) if mosaic else nr * np_ * ns
    return h, struct.pack("<%dh" % n, *range(n))


def mrd_image(attributes=b""):
    hdr = bytearray(198)
    struct.pack_into("<HH", hdr, 0, 1, 5)  # version, float32
    struct.pack_into("<3H", hdr, 16, 4, 4, 2)
    struct.pack_into("<3f", hdr, 22, 8.0, 8.0, 4.0)
    struct.pack_into("<H", hdr, 34, 1)
    struct.pack_into("<3f", hdr, 36, 1.0, 2.0, 3.0)
    for at, d in ((48, (1, 0, 0)), (60, (0, 1, 0)), (72, (0, 0, 1))):
        struct.pack_into("<3f", hdr, at, *d)
    struct.pack_into("<H", hdr, 124, 1)
    struct.pack_into("<I", hdr, 194, len(attributes))
    return (struct.pack("<H", 1022) + bytes(hdr) + struct.pack("<Q", len(attributes))
            + attributes + struct.pack("<32f", *range(32)))


def main():
    os.makedirs("corpus/erti_framer", exist_ok=True)
    os.makedirs("corpus/mrd_framer", exist_ok=True)
    h, px = erti()
    seeds = {
        "erti_framer/plain": h + px,
        "erti_framer/preheader": struct.pack("<ii", len(h), len(px)) + h + px,
        "erti_framer/mosaic": b"".join(erti(mosaic=True)),
    }
    xml = b"<ismrmrdHeader/>"
    stream = (struct.pack("<H", 1) + b"e3pose".ljust(1024, b"\0")
              + struct.pack("<HI", 3, len(xml)) + xml + mrd_image()
              + struct.pack("<HI", 5, 2) + b"hi" + struct.pack("<H", 4))
    seeds["mrd_framer/session"] = stream
    seeds["mrd_framer/image"] = mrd_image()
    seeds["mrd_framer/image_attr"] = mrd_image(b"<ismrmrdMeta/>")
    for name, data in seeds.items():
        with open(os.path.join("corpus", name), "wb") as f:
            f.write(data)


if __name__ == "__main__":
    main()
