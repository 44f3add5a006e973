"""The ``gavatar`` command."""

from __future__ import annotations

import argparse
import sys


def _info(_args) -> int:
    import pyopencl as cl
    import torch

    import gavatar_cl
    from gavatar_cl.cl import get_runtime

    print(f"gavatar_cl {gavatar_cl.__version__}, torch {torch.__version__}, "
          f"backend in force: {gavatar_cl.get_backend()}")
    try:
        platforms = cl.get_platforms()
    except cl.Error:
        platforms = []
    for p in platforms:
        for i, d in enumerate(p.get_devices()):
            print(f"  [{p.name.strip()}:{i}] {d.name.strip()} ({cl.device_type.to_string(d.type)})")
    try:
        rt = get_runtime()
    except RuntimeError as exc:
        print(f"OpenCL: {exc}")
        return 1
    print(f"OpenCL device used: {rt.name} (choose another with PYOPENCL_CTX)")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gavatar", description="GaussianAvatar on OpenCL")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("info", help="list OpenCL devices and the one gavatar_cl uses")
    args = parser.parse_args(argv)
    return {"info": _info}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
