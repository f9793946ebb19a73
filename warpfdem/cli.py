"""Command line: `warpfdem demo` (the default case)."""
from __future__ import annotations

import argparse
import json
import sys

from .errors import WarpFDEMError


def main(argv=None):
    parser = argparse.ArgumentParser(prog="warpfdem", description="2-D FDEM simulation of fracturing rock on Warp")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="direct tension test of a mortar-like specimen, run to fracture")
    demo.add_argument("--out", default="runs/tension", help="output directory")
    demo.add_argument("--device", default=None, help="cpu | cuda (default: CUDA if present)")
    demo.add_argument("--precision", default="float32", choices=["float32", "float64"])
    demo.add_argument("--element-size", type=float, default=0.001, help="element size [m]")
    args = parser.parse_args(argv)
    try:
        if args.command == "demo":
            from .demo import direct_tension

            summary = direct_tension(args.out, element_size=args.element_size, device=args.device,
                                     precision=args.precision)
            print(json.dumps(summary, indent=2))
    except WarpFDEMError as err:
        print(f"warpfdem: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
