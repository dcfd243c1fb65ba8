"""The client and the numpy runtime import, and work, in a process where torch cannot be imported."""

import subprocess
import sys
import textwrap

from tvfdit.runtime.fakes import FakeModel
from tvfdit.runtime.server import PolicyServer, ServerConfig, ServerThread

from .helpers import small_spec

CHILD = textwrap.dedent(
    """
    import importlib.abc
    import sys

    class BlockTorch(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch."):
                raise ImportError(f"{name} is blocked in this test")
            return None

    sys.meta_path.insert(0, BlockTorch())
    try:
        import torch  # noqa: F401
    except ImportError:
        pass
    else:
        raise SystemExit("the torch blocker does not work")

    import time
    import numpy as np
    import tvfdit
    import tvfdit.runtime.ensemble, tvfdit.runtime.async_runner, tvfdit.runtime.wire  # noqa: E401
    import tvfdit.runtime.control_loop, tvfdit.runtime.safety, tvfdit.runtime.robot  # noqa: E401
    import tvfdit.runtime.server, tvfdit.runtime.fakes, tvfdit.runtime.spec  # noqa: E401
    from tvfdit.client import PolicyClient, health

    uri = sys.argv[1]
    with PolicyClient(uri) as client:
        spec = client.spec
        img = np.zeros((*spec.image_size, 3), np.uint8)
        obs = {"images": {c: img for c in spec.cameras}, "qpos": np.zeros(spec.action_dim, np.float32)}
        with client.runner() as runner:
            for k in range(200):
                runner.observe(k, obs)
                result = runner.action(k)
                if result.source == "chunk":
                    break
                time.sleep(0.01)
        assert result.source == "chunk" and result.action[0] == k, result
    print(health(uri.replace("ws://", "http://") + "/healthz")["status"])
    assert not any(m == "torch" or m.startswith("torch.") for m in sys.modules)
    print("no torch")
    """
)


def test_client_works_without_torch():
    spec = small_spec()
    server = PolicyServer(FakeModel(spec), spec, ServerConfig(host="127.0.0.1", port=0))
    with ServerThread(server) as running:
        proc = subprocess.run(
            [sys.executable, "-c", CHILD, running.uri], capture_output=True, text=True, timeout=120
        )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["ok", "no", "torch"]
