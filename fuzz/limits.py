#!/usr/bin/env python3
"""Writes fuzz/limits/TARGET/*: one file per format whose header claims 10^12 points (or pixels),
for timing the rejection with the fuzz binaries (docs/fuzzing.md, "Limits"). The same headers are
built in tests/it/fuzz_regressions.rs, which proves they are refused before allocating."""
import pathlib
import struct
import zlib

root = pathlib.Path(__file__).resolve().parent
out = root / "limits"
T = 10**12


def write(target, name, data):
    (out / target).mkdir(parents=True, exist_ok=True)
    (out / target / name).write_bytes(data)


write("ply", "vertex-1e12.ply",
      b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000000\n"
      b"property float x\nproperty float y\nproperty float z\nend_header\n" + bytes(12))
for mode in ["ascii", "binary", "binary_compressed"]:
    for w, h in [(T, 1), (10**6, 10**6)]:
        write("pcd", f"{mode}-{w}x{h}.pcd",
              f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {w}\n"
              f"HEIGHT {h}\nPOINTS {T}\nDATA {mode}\n".encode() + bytes(12))
# LAS 1.4 keeps a 64-bit point count at byte 247; the legacy 32-bit one (byte 107) is 0.
for seed in ["las-1.4", "laz-1.4"]:
    las = bytearray((root / "seeds" / "las" / seed).read_bytes())
    las[107:111] = struct.pack("<I", 0)
    las[247:255] = struct.pack("<Q", T)
    write("las", seed + "-1e12", bytes(las))
ihdr = b"IHDR" + struct.pack(">II", 10**6, 10**6) + bytes([8, 0, 0, 0, 0])
png = (b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + ihdr + struct.pack(">I", zlib.crc32(ihdr))
       + b"\0\0\0\0IEND\xae\x42\x60\x82")
write("image", "1e6x1e6.png", png)
entries = [(256, 4, 10**6), (257, 4, 10**6), (258, 3, 32), (259, 3, 1), (262, 3, 1),
           (273, 4, 200), (279, 4, 4), (339, 3, 3)]
tiff = b"II*\0" + struct.pack("<I", 8) + struct.pack("<H", len(entries))
tiff += b"".join(struct.pack("<HHII", t, ty, 1, v) for t, ty, v in entries) + bytes(4)
write("image", "1e6x1e6.tiff", tiff.ljust(204, b"\0"))
write("image", "1e6x1e6.pfm", b"Pf\n1000000 1000000\n-1.0\n" + bytes(4))
