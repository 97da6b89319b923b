"""The unit's MemoryDenyWriteExecute=yes: the agent's native stack must run with W^X enforced.

systemd enforces it with a seccomp filter; the kernel's PR_SET_MDWE (Linux 6.3+) refuses the
same mappings, so a child process that sets it and then runs onnxruntime, OpenCV, MAVSDK
(ctypes callbacks: libffi closures) against the emulator and a Zenoh put/subscribe shows that
none of them needs writable+executable memory. Skipped where the kernel lacks PR_SET_MDWE."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

PROBE = r'''
import ctypes, mmap, sys, asyncio, time, socket
libc = ctypes.CDLL(None, use_errno=True)
if libc.prctl(65, 1, 0, 0, 0) != 0:          # PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN
    print("NO_MDWE"); sys.exit(0)
try:
    mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
    sys.exit("W+X mapping allowed: MDWE not in force")
except OSError:
    pass
import numpy as np, onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper
g = helper.make_graph([helper.make_node("Gemm", ["obs", "W"], ["y"])], "g",
    [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["n", 38])],
    [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["n", 18])], [numpy_helper.from_array(np.ones((38, 18), np.float32), "W")])
m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]); m.ir_version = 8
so = ort.SessionOptions(); so.intra_op_num_threads = 1
assert ort.InferenceSession(m.SerializeToString(), so, providers=["CPUExecutionProvider"]).run(
    None, {"obs": np.ones((2, 38), np.float32)})[0].shape == (2, 18)
import cv2
assert cv2.GaussianBlur(np.zeros((64, 64, 3), np.uint8), (5, 5), 0).shape == (64, 64, 3)
from sim.mavlink_emulator import MavlinkVehicleEmulator
from edge_agent.vehicle.mavsdk_vehicle import MavsdkVehicle
from shared.clock import WallClock
from shared.groups import Group
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1", 0)); port = s.getsockname()[1]; s.close()
with MavlinkVehicleEmulator(f"udpout:127.0.0.1:{port}", Group.MEDIUM):
    async def go():
        v = MavsdkVehicle(f"udpin://127.0.0.1:{port}", Group.MEDIUM, WallClock())
        await v.connect(20.0); t = await v.telemetry(); await v.close(); return t
    assert asyncio.run(go()).gps_fix
from shared import keys
from shared.transport import TransportConfig, ZenohTransport, free_tcp_port
p = free_tcp_port()
with ZenohTransport(TransportConfig(listen=[f"tcp/127.0.0.1:{p}"])) as a, \
        ZenohTransport(TransportConfig(connect=[f"tcp/127.0.0.1:{p}"])) as b:
    box = a.inbox("probe/x")
    deadline = time.monotonic() + 10
    while not len(box) and time.monotonic() < deadline:
        b.put("probe/x", b"hi", keys.QOS_ASSIGNMENT); time.sleep(0.2)
    assert box.drain(), "zenoh delivered nothing"
print("MDWE_OK")
'''


@pytest.mark.skipif(importlib.util.find_spec("mavsdk") is None or importlib.util.find_spec("onnx") is None,
                    reason="needs mavsdk and onnx")
@pytest.mark.timeout(120)
def test_the_agent_stack_runs_with_write_xor_execute() -> None:
    r = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, cwd=ROOT, timeout=100,
                       env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    if "NO_MDWE" in r.stdout:
        pytest.skip("kernel without PR_SET_MDWE (Linux < 6.3)")
    assert r.returncode == 0 and "MDWE_OK" in r.stdout, r.stderr[-3000:]
