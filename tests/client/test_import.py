"""``import t2mem_client`` stays light: no torch (and no mujoco, pillow or server) in the SDK's imports."""

from __future__ import annotations

import subprocess
import sys

CHECK = """
import sys
import t2mem_client, t2mem_client.rollout, t2mem_client.local_server, t2mem_client.transports
import t2mem_client.video
heavy = ("torch", "mujoco", "PIL", "t2mem_server", "t2mem_sessions", "t2mem")
heavy = sorted(m for m in heavy if m in sys.modules)
print(",".join(heavy))
"""


def test_import_client_does_not_import_torch() -> None:
    out = subprocess.run([sys.executable, "-c", CHECK], check=True, capture_output=True, text=True)
    assert out.stdout.strip() == ""
