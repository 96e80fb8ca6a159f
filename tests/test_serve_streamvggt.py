"""``fvkv serve`` as a user starts it: the command with a tiny StreamVGGT on the CPU, three clients over WebSockets.

Skips without StreamVGGT's source (put its ``src/`` on PYTHONPATH); tests/test_serve.py is its CPU sibling with the
protocol model of tests.fake_streamvggt, which runs everywhere.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from tests._host import import_streamvggt

pytest.importorskip("uvicorn", reason="fvkv[serve] is not installed (uvicorn)")
import_streamvggt(("streamvggt.models.aggregator",))

ROOT = Path(__file__).resolve().parents[1]
TOL = dict(rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def served():
    """``(url, process)`` of ``fvkv serve --random-weights --model-size tiny --lanes 2`` on a free loopback port."""
    command = [sys.executable, "-m", "fvkv", "serve", "--random-weights", "--model-size", "tiny", "--lanes", "2",
               "--port", "0", "--device", "cpu", "--mid-capacity", "3"]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([*sys.path])}
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    lines = []
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if not line:
            break
        lines.append(line)
        found = re.search(r"listening on (ws://\S+)", line)
        if found:
            break
    else:
        found = None
    if not found:
        process.kill()
        pytest.fail("fvkv serve did not start: " + "".join(lines))
    threading.Thread(target=process.stdout.read, daemon=True).start()  # keep the pipe drained
    yield found.group(1), process
    process.terminate()
    process.wait(timeout=30)


def _solo(frames):
    from fvkv.diagnostics.stand_ins import random_streamvggt
    from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, stream

    model = random_streamvggt("tiny", device="cpu", seed=0)
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=3)
    runs = []
    for out in stream(model, frames, outputs=("pose_enc", "depth", "depth_conf"), progress=False):
        ids = handle.cache.frame_ids(handle.num_layers - 1)[0]
        runs.append((out, ids[ids >= 0].tolist()))
    return runs


def test_three_clients_with_joins_and_leaves_equal_their_solo_runs(served):
    from fvkv.serve import Client

    url, _ = served
    gen = torch.Generator().manual_seed(0)
    sources = [torch.rand(n, 3, 56, 70, generator=gen) for n in (5, 2, 3)]
    out = {}

    def client(i, pause):
        with Client(url, timeout=300).session(depth="f32") as session:
            results = []
            for frame in sources[i]:
                session.send(frame)
                results.append(session.receive())
                time.sleep(pause)
            out[i] = results

    threads = [threading.Thread(target=client, args=(i, p)) for i, p in enumerate((0.1, 0.0, 0.0))]
    for t in threads[:2]:
        t.start()
    time.sleep(0.5)
    threads[2].start()  # waits for a lane, then joins the one the short stream leaves
    for t in threads:
        t.join(timeout=600)
    assert sorted(out) == [0, 1, 2]
    for i, frames in enumerate(sources):
        for t, ((want, ids), got) in enumerate(zip(_solo(frames), out[i], strict=True)):
            assert got.frame == t and got.memory == ids
            torch.testing.assert_close(torch.from_numpy(got.pose_enc), want["pose_enc"][0], **TOL)
            torch.testing.assert_close(torch.from_numpy(got.depth), want["depth"][0], **TOL)
            torch.testing.assert_close(torch.from_numpy(got.depth_conf), want["depth_conf"][0], **TOL)


def test_the_readme_client_snippet_runs_against_the_server(served):
    from tests.test_readme import README_TEXT, _blocks

    url, _ = served
    snippets = [src for _, src in _blocks(README_TEXT, "python") if "fvkv.serve import Client" in src]
    assert len(snippets) == 1
    source = snippets[0].replace("ws://127.0.0.1:8765", url)
    namespace: dict = {}
    exec(compile(source, "README.md", "exec"), namespace)
    assert namespace["results"] and namespace["results"][-1].depth.shape == (56, 70)
