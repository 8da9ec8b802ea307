"""``canloop keys``: the SecOC key that authenticates the actuator commands (docs/secoc.md).

canloop keys init            create ~/.config/canloop/secoc.key (or $CANLOOP_KEY_FILE)
canloop keys init --force    replace it (every node must then be restarted)
canloop keys show            where it is and its fingerprint (never the key itself)
"""

from __future__ import annotations

import argparse
import stat
import sys
from pathlib import Path

from bench.cli.commands import add_command
from canloop.com.secoc import (
    KEY_FILE_ENV,
    KeyFileError,
    KeyRing,
    create_key_file,
    default_key_path,
)


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = add_command(sub, "keys")
    parser.add_argument("action", choices=("init", "show"))
    parser.add_argument(
        "--file",
        type=Path,
        default=None,
        help=f"key file (default ${KEY_FILE_ENV} or ~/.config/canloop/secoc.key)",
    )
    parser.add_argument("--force", action="store_true", help="init: replace an existing key")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    path: Path = args.file or default_key_path()
    try:
        if args.action == "init":
            existed = path.exists()
            if existed and not args.force:
                KeyRing.load(path, create=False)  # still say if the existing one is unusable
                print(f"{path}: a key exists already (replace it with --force)")
                return 0
            create_key_file(path, force=args.force)
            ring = KeyRing.load(path, create=False)
            print(f"{path}: {'replaced' if existed else 'created'}, fingerprint {ring.fingerprint}")
            return 0
        ring = KeyRing.load(path, create=False)
    except (KeyFileError, OSError) as exc:
        print(f"canloop keys: {exc}", file=sys.stderr)
        return 2
    mode = stat.S_IMODE(path.stat().st_mode)
    assert ring.master is not None
    print(f"{path}: AES-{len(ring.master) * 8}, mode {mode:04o}, fingerprint {ring.fingerprint}")
    return 0
