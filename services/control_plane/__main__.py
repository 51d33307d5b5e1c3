"""``python -m services.control_plane [flags]``: the same as ``cdc serve [flags]``."""
import argparse
import sys

from services.control_plane.serve import add_serve_args, cmd_serve


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.control_plane", description="the CDC-MAPF control plane")
    add_serve_args(p)
    args = p.parse_args(argv)
    try:
        return cmd_serve(args)
    except ValueError as e:
        print(f"cdc serve: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
