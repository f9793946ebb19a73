#!/usr/bin/env python3
"""Registers and spill bytes per thread of the step kernels on CUDA, without a GPU.

split_step sits near a register cliff on sm_90: above 128 registers per thread only one
256-thread block fits on an SM, and the kernel takes ~1.6x as long (see its docstring).
Small source edits move the count by 10-20 registers either way, so check it after
editing kernels/step.py, kernels/cst.py or kernels/joints.py. Warp compiles the modules
ahead of time with NVRTC (which ships with warp-lang: no driver needed) to a cubin, and
this script reads each kernel's register count (EIATTR_REGCOUNT) and frame size (the
spill stack, EIATTR_FRAME_SIZE) from the cubin's .nv.info section. The counts equal
what cuFuncGetAttribute reports on the device (bench_core's registers table): split_step
126 / 40 B and joint_forces 86 / 0 B at 8b4bf5c, both ways.

    python3 studies/bench_core/cuda_registers.py                 # float32 and float64, sm_90
    python3 studies/bench_core/cuda_registers.py --arch 80 --precision float32
"""

import argparse
import os
import struct
import tempfile

EIATTR_FRAME_SIZE = 0x11
EIATTR_REGCOUNT = 0x2F
KERNELS = ("split_step", "joint_forces", "fused_step", "fused_step_unbounded", "fused_step_loop",
           "fused_step_loop_unbounded")  # fused: kernels/fused.py


def _sections(data):
    """{name: (offset, size)} of an ELF64 file's sections."""
    shoff = struct.unpack_from("<Q", data, 0x28)[0]
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)
    heads = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * shentsize) for i in range(shnum)]
    names_at = heads[shstrndx][4]
    name = lambda at: data[names_at + at: data.index(b"\0", names_at + at)].decode()  # noqa: E731
    return {name(h[0]): (h[4], h[5]) for h in heads}


def cubin_resources(path):
    """{kernel symbol: {"registers": n, "frame_bytes": n}} from a cubin's .nv.info section."""
    data = open(path, "rb").read()
    if data[:4] != b"\x7fELF":
        raise ValueError(f"{path} is not a cubin (ELF)")
    sec = _sections(data)
    sym_at, sym_size = sec[".symtab"]
    str_at, _ = sec[".strtab"]
    symbols = []
    for i in range(sym_size // 24):
        at = struct.unpack_from("<I", data, sym_at + 24 * i)[0]
        symbols.append(data[str_at + at: data.index(b"\0", str_at + at)].decode())
    out = {}
    at, size = sec[".nv.info"]
    i, end = at, at + size
    while i < end:  # records: format, attribute, (size, value) for format 4
        fmt, attr = data[i], data[i + 1]
        if fmt != 4:
            i += 4
            continue
        n = struct.unpack_from("<H", data, i + 2)[0]
        if n == 8 and attr in (EIATTR_REGCOUNT, EIATTR_FRAME_SIZE):
            sym, value = struct.unpack_from("<II", data, i + 4)
            key = "registers" if attr == EIATTR_REGCOUNT else "frame_bytes"
            out.setdefault(symbols[sym], {})[key] = value
        i += 4 + n
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--arch", type=int, default=90, help="SM architecture (90: H100, H200)")
    p.add_argument("--precision", default="float32,float64")
    args = p.parse_args(argv)
    import warp as wp

    wp.config.quiet = True
    wp.init()
    from warpfdem.kernels import kernels_for  # the installed package (the source tree has no warpfdem/kernels)
    from warpfdem.kernels.fused import make_fused

    with tempfile.TemporaryDirectory() as tmp:
        for precision in args.precision.split(","):
            scalar = wp.float32 if precision == "float32" else wp.float64
            k = kernels_for(scalar)
            where = dict(split_step=k.step, joint_forces=k.joints)
            for name in KERNELS:
                kernel = getattr(where[name], name) if name in where else make_fused(scalar).variants[name]
                paths = wp.compile_aot_module(kernel.module, arch=args.arch, module_dir=os.path.join(tmp, precision + name),
                                              use_ptx=False)
                for path in paths:
                    if str(path).endswith(".cubin"):
                        for sym, r in cubin_resources(path).items():
                            if sym.endswith("_cuda_kernel_forward"):
                                print(f"{precision} sm_{args.arch} {name}: {r['registers']} registers, "
                                      f"{r.get('frame_bytes', 0)} B spilled")


if __name__ == "__main__":
    main()
