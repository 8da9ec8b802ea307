"""python-can's own back-to-back interface suite, unchanged, run on the embedded bus.

``tests/files/python_can_test/`` holds python-can's ``test/back2back_test.py`` and the
``config.py`` it imports, as released in python-can 4.6.1 (the version installed here; LGPL-3.0,
see tests/files/README.md). Each class below is that suite's own way of testing an interface:
subclass ``Back2BackTestCase`` (or ``TestThreadSafeBus``) and name the interface and channel.
Nothing of the upstream tests is changed or skipped here.

- ``bitrate=500000`` (the suite's own BITRATE) runs the embedded bus with its CAN timing model:
  each frame takes its wire time at 500 kbit/s and frames contend by identifier.
- ``BITRATE = 0`` runs it without timing (frames forwarded as they come).
- ``TIMEOUT`` is the suite's receive timeout: 0.1 s upstream, 1.0 s where the runtime is slow
  (PyPy). This machine is shared with whole scenario runs, so it gets the slow value.
"""

from __future__ import annotations

import os

from tests.files.python_can_test import back2back_test as upstream

_CHANNEL = f"pcb2b{os.getpid()}"  # one bus per xdist worker


class TestEmbeddedBusTimed(upstream.Back2BackTestCase):
    INTERFACE_1 = INTERFACE_2 = "canloop"
    CHANNEL_1 = CHANNEL_2 = f"{_CHANNEL}t"
    TIMEOUT = 1.0


class TestEmbeddedBusUntimed(upstream.Back2BackTestCase):
    INTERFACE_1 = INTERFACE_2 = "canloop"
    CHANNEL_1 = CHANNEL_2 = f"{_CHANNEL}u"
    BITRATE = 0
    TIMEOUT = 1.0


class TestEmbeddedThreadSafeBus(upstream.TestThreadSafeBus):
    INTERFACE_1 = INTERFACE_2 = "canloop"
    CHANNEL_1 = CHANNEL_2 = f"{_CHANNEL}s"
    TIMEOUT = 1.0
