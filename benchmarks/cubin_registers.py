"""Registers and code size of every kernel in compiled CUDA modules (reads the cubins; no GPU needed).

    python benchmarks/cubin_registers.py /tmp/cache/1.19.0        # a Warp kernel cache, e.g. of benchmarks/aot_cache.py

Per forward kernel: the register count (the .nv.info EIATTR_REGCOUNT attribute) and the size of
its .text section.  A kernel at 255 registers runs few warps per SM: session 11 found the one
density kernel there (680 KB of code), docs/performance.md.
"""
from __future__ import annotations

import struct
import sys
from pathlib import Path

EIATTR_REGCOUNT = 0x2F


def _sections(b: bytes):
    shoff = struct.unpack_from("<Q", b, 0x28)[0]
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", b, 0x3A)
    raw = [struct.unpack_from("<IIQQQQIIQQ", b, shoff + i * shentsize) for i in range(shnum)]
    stro = raw[shstrndx][4]

    def name(off):
        return b[stro + off : b.index(b"\0", stro + off)].decode()

    # (name, type, offset, size, link)
    return [(name(r[0]), r[1], r[4], r[5], r[6]) for r in raw]


def kernels(path: Path) -> dict[str, tuple[int, int]]:
    b = path.read_bytes()
    secs = _sections(b)
    symtab = next(s for s in secs if s[1] == 2)
    strtab = secs[symtab[4]]
    syms = []
    for o in range(symtab[2], symtab[2] + symtab[3], 24):
        st_name = struct.unpack_from("<I", b, o)[0]
        syms.append(b[strtab[2] + st_name : b.index(b"\0", strtab[2] + st_name)].decode())
    size = {s[0][len(".text.") :]: s[3] for s in secs if s[0].startswith(".text.")}
    out = {}
    for s in secs:
        if s[0] != ".nv.info":
            continue
        o, end = s[2], s[2] + s[3]
        while o < end:
            fmt, attr = b[o], b[o + 1]
            if fmt == 0x04:  # EIFMT_SVAL: 2-byte size, then the value
                n = struct.unpack_from("<H", b, o + 2)[0]
                if attr == EIATTR_REGCOUNT:
                    sym, regs = struct.unpack_from("<II", b, o + 4)
                    out[syms[sym]] = (regs, size.get(syms[sym], 0))
                o += 4 + n
            elif fmt == 0x03:  # EIFMT_HVAL
                o += 4
            elif fmt == 0x02:  # EIFMT_BVAL
                o += 3
            else:
                o += 2
    return out


def main(argv=None) -> int:
    roots = [Path(a) for a in (argv if argv is not None else sys.argv[1:])]
    if not roots:
        print(__doc__.strip().splitlines()[2].strip())
        return 2
    for cubin in sorted(p for r in roots for p in r.rglob("*.cubin")):
        for name, (regs, size) in sorted(kernels(cubin).items()):
            if "_backward" in name:
                continue
            print(f"{cubin.parent.name[:36]:36s} {name[:58]:58s} {regs:4d} regs {size / 1024:8.1f} KB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
