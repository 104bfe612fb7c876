"""``import client`` stays light: no torch (and no mujoco, pillow or server) in the SDK's imports."""

from __future__ import annotations

import subprocess
import sys

CHECK = """
import sys
import client, client.rollout, client.local_server, client.transports, client.video
heavy = sorted(m for m in ("torch", "mujoco", "PIL", "server", "sessions", "t2mem") if m in sys.modules)
print(",".join(heavy))
"""


def test_import_client_does_not_import_torch() -> None:
    out = subprocess.run([sys.executable, "-c", CHECK], check=True, capture_output=True, text=True)
    assert out.stdout.strip() == ""
