"""``ros2 run sim_node keygen [PATH] [--overwrite]``: create the run's message-auth key file.

Writes 32 random bytes (hex) to PATH, or to ``$RCCMARL_AUTH_KEY_FILE`` when no PATH is given,
with mode 0600. Every node of the run (sim, agents, driver) reads it through its
``auth_key_file`` parameter or that variable; see docs/security.md. An existing key file is
refused unless ``--overwrite`` is given. Errors are one line and exit status 2.
"""

from __future__ import annotations

import argparse
import sys

from rccmarl_common.auth import ENV_KEY_FILE, AuthError, create_key_file, resolve_key_file


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ros2 run sim_node keygen``."""
    parser = argparse.ArgumentParser(prog="keygen", description=__doc__.splitlines()[0])
    parser.add_argument("path", nargs="?", default="",
                        help=f"key file to create (default: ${ENV_KEY_FILE})")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing key")
    args = parser.parse_args(argv)
    path = resolve_key_file(args.path)
    if not path:
        print(f"keygen: no PATH given and ${ENV_KEY_FILE} is not set", file=sys.stderr)
        return 2
    try:
        created = create_key_file(path, overwrite=args.overwrite)
    except (AuthError, OSError) as exc:
        print(f"keygen: {exc}", file=sys.stderr)
        return 2
    print(f"wrote a new key to {created} (mode 0600); restart the nodes that use the old one")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
