"""The tester's side of a diagnostic description: a ready configuration for udsoncan's
``Client``, so the bench (and any test) talks to an ECU with the same DIDs, snapshot
layout, extended data size and seed-to-key algorithm as the ECU's own server.

udsoncan is imported only here: ECU code never needs it.
"""

from __future__ import annotations

from typing import Any, cast

import udsoncan
from udsoncan.configs import default_client_config
from udsoncan.typing import ClientConfig

from canloop.diag import security
from canloop.diag.description import Codec, DiagDescription
from canloop.diag.fault_memory import EXTENDED_DATA_SIZE


def udsoncan_config(description: DiagDescription, **overrides: Any) -> ClientConfig:
    """A udsoncan client config for ``description`` (``overrides`` win, e.g. timeouts)."""

    class DidCodec(udsoncan.DidCodec):
        def __init__(self, codec: Codec) -> None:
            self.codec = codec

        def encode(self, *values: Any) -> bytes:
            return self.codec.encode(values[0])

        def decode(self, payload: bytes) -> Any:
            return self.codec.decode(payload)

        def __len__(self) -> int:
            return self.codec.size

    secrets = {level: spec.secret for level, spec in description.security.items()}

    def security_algo(level: int, seed: bytes, params: Any = None) -> bytes:
        level = (level + 1) // 2  # udsoncan passes the requestSeed sub-function
        return security.key_for(secrets[level], level, seed)

    config: dict[str, Any] = dict(default_client_config)
    config.update(
        {
            "data_identifiers": {
                ident: DidCodec(did.codec) for ident, did in description.dids.items()
            },
            "dtc_snapshot_did_size": 2,
            "extended_data_size": EXTENDED_DATA_SIZE,
            "security_algo": security_algo,
            "standard_version": 2013,
            # The tester's own P2 with margin over the ECU's (P2client > P2server + the
            # network's delay): 3x, 150 ms for a 50 ms P2, a usual tester default. udsoncan
            # would otherwise take the ECU's 50 ms from the session reply as its own timeout
            # and call an answer a busy host delayed by a millisecond lost (seen here under
            # load); whether the ECU answers within its P2 is what the response-time figure
            # and tests judge, by bus timestamps.
            "use_server_timing": False,
            "p2_timeout": description.p2_s * 3,
            "p2_star_timeout": description.p2_star_s * 2,
        }
    )
    config.update(overrides)
    return cast("ClientConfig", config)
