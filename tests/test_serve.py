"""``fvkv serve`` end to end on the loopback address: a real uvicorn server, the real client, a small model.

The model is tests.fake_streamvggt (StreamVGGT's cache protocol, no host source needed), so this runs in CI;
tests/test_serve_streamvggt.py runs the same through the ``fvkv serve`` command with a tiny StreamVGGT.
"""

from __future__ import annotations

import json
import socket
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
import torch

pytest.importorskip("starlette", reason="fvkv[serve] is not installed (starlette)")
pytest.importorskip("uvicorn", reason="fvkv[serve] is not installed (uvicorn)")

from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, revert_fvkv, stream  # noqa: E402
from fvkv.serve import (  # noqa: E402
    Client,
    ServeError,
    ServeOptions,
    build_server,
    protocol,  # noqa: E402
)
from fvkv.serve.sessions import LaneSessions, LanesFull  # noqa: E402
from tests.fake_streamvggt import FakeStreamVGGT  # noqa: E402

H_IMG, W_IMG = 28, 42
OPTIONS = dict(mid_capacity=3, num_anchors=0)
TOL = dict(rtol=1e-5, atol=1e-5)
TOKEN = "s3cret-token"


def _model():
    torch.manual_seed(0)
    return FakeStreamVGGT().eval()


def _source(n, seed):
    gen = torch.Generator().manual_seed(700 + seed)
    return torch.rand(n, 3, H_IMG, W_IMG, generator=gen)


def _solo(frames):
    model = _model()
    handle = apply_fvkv_to_streamvggt(model, **OPTIONS)
    runs = []
    for out in stream(model, frames, outputs=("pose_enc", "depth", "depth_conf"), progress=False):
        ids = handle.cache.frame_ids(handle.num_layers - 1)[0]
        runs.append((out, ids[ids >= 0].tolist()))
    revert_fvkv(model)
    return runs


def _server(lanes=2, **limits):
    options = ServeOptions(port=0, token=TOKEN, session_timeout_s=30.0, **limits)
    return build_server(_model(), lanes=lanes, options=options, **OPTIONS)


def _assert_equal_to_solo(frames, results):
    solo = _solo(frames)
    assert [r.frame for r in results] == list(range(len(frames)))
    for t, ((want, ids), got) in enumerate(zip(solo, results, strict=True)):
        assert got.memory == ids, f"frame {t}: memory {got.memory} != solo {ids}"
        torch.testing.assert_close(torch.from_numpy(got.pose_enc), want["pose_enc"][0], **TOL)
        torch.testing.assert_close(torch.from_numpy(got.depth), want["depth"][0], **TOL)
        torch.testing.assert_close(torch.from_numpy(got.depth_conf), want["depth_conf"][0], **TOL)
        assert got.dropped == {"queue": 0, "rate": 0}


def _client(url, pause, frames, out, key):
    """Stream ``frames`` one at a time with pauses (the lane is held meanwhile); keep the results."""
    with Client(url, token=TOKEN, timeout=60).session(depth="f32") as session:
        results = []
        for i, frame in enumerate(frames):
            session.send(frame)
            results.append(session.receive())
            if pause and i % 2:
                time.sleep(pause)
        out[key] = results


def test_three_clients_with_joins_and_leaves_each_equal_their_solo_run():
    sources = [_source(7, 0), _source(4, 1), _source(5, 2)]
    out = {}
    with _server(lanes=2) as server:
        url = server.url
        threads = [
            threading.Thread(target=_client, args=(url, pause, frames, out, i))
            for i, (pause, frames) in enumerate(zip((0.05, 0.0, 0.02), sources))
        ]
        for t in threads[:2]:
            t.start()
        time.sleep(0.2)
        threads[2].start()  # both lanes busy: it waits in the queue, and joins the lane the short client leaves
        for t in threads:
            t.join(timeout=120)
        stats = server.sessions.snapshot()
    assert sorted(out) == [0, 1, 2]
    for i, frames in enumerate(sources):
        _assert_equal_to_solo(frames, out[i])
    assert stats["frames_total"] == 16 and stats["lanes_busy"] == 0 and stats["sessions_total"] == 3


def _raw_vanish(url):
    """Open a WebSocket by hand, start a binary frame of 1 MB, send 100 bytes of it and vanish."""
    import base64
    import os

    host, port = url[len("ws://") :].split(":")
    sock = socket.create_connection((host, int(port)), timeout=10)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        (
            f"GET /v1/stream HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\nAuthorization: Bearer {TOKEN}\r\n\r\n"
        ).encode()
    )
    assert b"101" in sock.recv(4096).split(b"\r\n")[0]

    def frame(opcode, data, fin=True):
        mask = os.urandom(4)
        head = bytes([0x80 * fin | opcode])
        n = len(data)
        head += bytes([0x80 | 126]) + n.to_bytes(2, "big") if n >= 126 else bytes([0x80 | n])
        if n >= 65536:
            head = bytes([0x80 * fin | opcode, 0x80 | 127]) + n.to_bytes(8, "big")
        return head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data))

    sock.sendall(frame(0x1, json.dumps({"type": "open", "depth": "f32"}).encode()))
    time.sleep(0.3)
    # A binary frame that announces 1 MB and stops after 100 bytes.
    sock.sendall(bytes([0x82, 0x80 | 127]) + (1 << 20).to_bytes(8, "big") + os.urandom(4) + b"x" * 100)
    sock.close()


def test_bad_messages_a_wrong_token_and_a_vanished_client_affect_only_their_session():
    good = _source(6, 3)
    out = {}
    with _server(lanes=2, max_frame_bytes=64 * 1024) as server:
        url = server.url
        runner = threading.Thread(target=_client, args=(url, 0.05, good, out, "good"))
        runner.start()
        with pytest.raises(ServeError, match="unauthorized"):
            Client(url, token="wrong", timeout=30).session()
        with pytest.raises(ServeError, match="unauthorized"):
            Client(url, timeout=30).session()
        bad = Client(url, token=TOKEN, timeout=60).session(depth="f32")
        bad.send_bytes(b"not a frame")
        with pytest.raises(ServeError, match="bad_header"):
            bad.receive()
        bad.send_bytes(protocol.pack({"seq": 1, "format": "raw", "dtype": "float32", "shape": [3, 2, 2]}, b"x" * 7))
        with pytest.raises(ServeError, match="bad_frame"):
            bad.receive()
        bad.send(np.full((3, H_IMG, W_IMG), np.nan, dtype=np.float32))
        with pytest.raises(ServeError, match="NaN"):
            bad.receive()
        bad.send(np.zeros((3, 90, 90), dtype=np.float32))  # 97 kB: past max_frame_bytes, within the WebSocket limit
        with pytest.raises(ServeError, match="frame_too_large"):
            bad.receive()
        bad.ws.send(json.dumps({"type": "dance"}))
        with pytest.raises(ServeError, match="bad_type"):
            bad.receive()
        # The session is still good after its errors: a frame of the right kind runs (as its stream's frame 0).
        bad.send(_source(1, 9)[0])
        assert bad.receive().frame == 0
        bad.send(np.zeros((3, 14, 14), dtype=np.float32))  # another size than the lanes'
        with pytest.raises(ServeError, match="frame_size"):
            bad.receive()
        summary = bad.close()
        assert summary["frames"] == 1
        _raw_vanish(url)
        runner.join(timeout=120)
        deadline = time.monotonic() + 20
        while server.sessions.snapshot()["lanes_busy"] and time.monotonic() < deadline:
            time.sleep(0.05)
        stats = server.sessions.snapshot()
    _assert_equal_to_solo(good, out["good"])
    assert stats["lanes_busy"] == 0 and stats["sessions_waiting"] == 0  # the vanished client's lane is free
    assert stats["errors_total"] >= 6


def test_a_session_is_refused_when_lanes_and_queue_are_full_and_health_and_metrics_report():
    with _server(lanes=1, max_waiting=0) as server:
        url = server.url
        client = Client(url, token=TOKEN, timeout=30)
        first = client.session()
        with pytest.raises(ServeError, match="busy: all 1 lanes are busy"):
            client.session()
        first.send(_source(1, 0)[0])
        first.receive()
        health = Client(url, timeout=30).health()  # no token needed for /health
        assert health == {"status": "ok", "lanes": 1, "lanes_busy": 1, "sessions_waiting": 0}
        text = client.metrics()
        with pytest.raises(urllib.error.HTTPError, match="401"):
            Client(url, timeout=30).metrics()
        first.close()
    assert "fvkv_lanes 1" in text and "fvkv_frames_total 1" in text and "fvkv_sessions_refused_total 1" in text
    assert 'fvkv_dropped_frames_total{reason="queue"} 0' in text and "fvkv_cache_bytes" in text


def test_drop_oldest_counts_drops_and_the_rate_limit_drops_past_max_fps():
    calls = []
    sessions = LaneSessions(None, None, lanes=1, outputs=(), max_waiting=1, queue_frames=2, max_fps=None)
    session, position = sessions.open(lambda *a: calls.append(a))
    assert position == 0 and session.lane == 0
    for seq in range(5):
        sessions.submit(session, seq, np.zeros((3, 2, 2), np.float32))
    assert [f.seq for f in session.inbox] == [3, 4] and session.dropped == {"queue": 3, "rate": 0}
    waiting, position = sessions.open(lambda *a: calls.append(("second", *a)))
    assert position == 1
    with pytest.raises(LanesFull, match="1 session"):
        sessions.open(lambda *a: None)
    sessions.close(session, drain=False)
    assert waiting.lane == 0 and ("second", "ready", 0) in calls  # the waiting session got the freed lane

    limited = LaneSessions(None, None, lanes=1, outputs=(), max_waiting=0, queue_frames=100, max_fps=2.0)
    s, _ = limited.open(lambda *a: None)
    for seq in range(10):  # at once: the burst allows 2 frames, the rest is over the rate
        limited.submit(s, seq, np.zeros((3, 2, 2), np.float32))
    assert len(s.inbox) == 2 and s.dropped == {"queue": 0, "rate": 8}


@pytest.mark.parametrize("encoding, tol", [("f32", 0.0), ("f16", 1e-3), ("png16", 1e-4)])
def test_maps_round_trip_in_each_encoding(encoding, tol):
    depth = np.random.default_rng(0).uniform(0.5, 4.0, size=(28, 42)).astype(np.float32)
    desc, data = protocol.encode_map(depth, encoding)
    back = protocol.decode_map(desc, data)
    assert back.dtype == np.float32 and back.shape == depth.shape
    np.testing.assert_allclose(back, depth, rtol=tol, atol=tol * 4)


def test_frames_decode_from_png_and_jpeg_and_malformed_ones_are_refused():
    import io

    from PIL import Image

    rgb = np.random.default_rng(1).integers(0, 256, size=(14, 28, 3), dtype=np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="PNG")
    header, payload = protocol.unpack(protocol.encode_frame(buffer.getvalue(), 3))
    frame = protocol.decode_frame(header, payload, max_pixels=10_000)
    assert header == {"seq": 3, "format": "png"}
    np.testing.assert_allclose(frame, rgb.transpose(2, 0, 1) / 255.0, atol=1e-6)
    with pytest.raises(protocol.ProtocolError, match="exceeds 100"):
        protocol.decode_frame(header, payload, max_pixels=100)
    with pytest.raises(protocol.ProtocolError, match="not a JPEG"):
        protocol.decode_frame({"seq": 0, "format": "jpeg"}, memoryview(buffer.getvalue()), max_pixels=10_000)
    with pytest.raises(protocol.ProtocolError, match="format"):
        protocol.decode_frame({"seq": 0, "format": "pickle"}, memoryview(b"\x80\x04"), max_pixels=10_000)
    with pytest.raises(protocol.ProtocolError, match=r"\[0, 1\]"):
        raw = np.full((3, 2, 2), 2.0, np.float32)
        protocol.decode_frame(*protocol.unpack(protocol.encode_frame(raw, 0)), max_pixels=10_000)
    with pytest.raises(ValueError, match="JPEG or PNG"):
        protocol.encode_frame(b"GIF89a...", 0)


def test_a_host_other_than_loopback_needs_a_token_and_the_cli_says_so_in_one_line(capsys):
    from fvkv.cli import main

    with pytest.raises(ValueError, match="token is required"):
        ServeOptions(host="0.0.0.0")
    assert ServeOptions(host="0.0.0.0", token="x").token == "x"
    assert ServeOptions(host="::1").token is None
    assert main(["serve", "--random-weights", "--host", "0.0.0.0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "token is required" in err


def test_fvkv_stream_to_a_server_writes_depth_conf_poses_and_a_log(tmp_path, capsys):
    from fvkv.cli import main
    from tests.streams import write_image_folder

    folder = write_image_folder(tmp_path / "frames", 3, size=(28, 42))
    out = tmp_path / "out"
    with _server(lanes=1) as server:
        assert main(["stream", str(folder), "--server", server.url, "--out", str(out), "--token", "wrong"]) == 2
        assert "unauthorized" in capsys.readouterr().err
        assert not (out / "log.json").exists() or json.loads((out / "log.json").read_text())["complete"] is False
        code = main(["stream", str(folder), "--server", server.url, "--out", str(out), "--token", TOKEN, "--overwrite"])
    assert code == 0, capsys.readouterr().err
    log = json.loads((out / "log.json").read_text())
    assert log["complete"] and log["frames"] == 3 and [f["memory"] for f in log["per_frame"]][-1] == [0, 1, 2]
    assert sorted(p.name for p in (out / "depth").iterdir()) == ["000000.npy", "000001.npy", "000002.npy"]
    assert len((out / "poses_tum.txt").read_text().splitlines()) >= 3
    assert main(["stream", str(folder), "--server", "http://x", "--out", str(tmp_path / "o2")]) == 2
    assert "--server must be ws://" in capsys.readouterr().err


def test_a_session_that_closes_while_it_waits_for_a_lane_ends_cleanly():
    with _server(lanes=1) as server:
        client = Client(server.url, token=TOKEN, timeout=30)
        first = client.session()
        from websockets.sync.client import connect

        ws = connect(server.url + "/v1/stream", additional_headers={"Authorization": f"Bearer {TOKEN}"})
        ws.send(json.dumps({"type": "open"}))
        assert json.loads(ws.recv(timeout=30)) == {"type": "queued", "position": 1}
        ws.send(json.dumps({"type": "close"}))
        assert json.loads(ws.recv(timeout=30)) == {"type": "closed", "frames": 0, "dropped": {"queue": 0, "rate": 0}}
        ws.close()
        assert server.sessions.snapshot()["sessions_waiting"] == 0
        first.close()


def test_the_worker_queues_the_next_step_before_reading_back_the_last_and_each_result_is_its_own_steps():
    """One step behind: with frames queued, step i + 1 is called before step i's results are delivered; each
    result carries its own step's row and memory even though the step writes one reused output buffer (as a
    replayed graph does); the last step is delivered without waiting for another frame."""
    events, delivered = [], threading.Event()
    out = torch.zeros(1, 2)  # the one output buffer every step overwrites
    memory = torch.full((1, 3), -1, dtype=torch.long)

    def step(tensors, joining, hold):
        value = float(tensors[0][0, 0, 0])
        events.append(("step", value))
        out.fill_(value)
        memory[0, 0] = int(value)
        return {"depth": out}

    sessions = LaneSessions(step, lambda: memory, lanes=1, outputs=("depth",), max_waiting=0, queue_frames=8,
                            max_fps=None)  # fmt: skip
    results = []

    def deliver(kind, payload):
        if kind == "result":
            events.append(("result", payload["seq"]))
            results.append(payload)
            if len(results) == 4:
                delivered.set()

    session, _ = sessions.open(deliver)
    for seq in range(4):  # queued before the worker starts: every step has a next frame waiting but the last
        sessions.submit(session, seq, np.full((3, 2, 2), 10.0 + seq, np.float32))
    sessions.start()
    try:
        assert delivered.wait(30), "the last step's results never came (the worker waited for another frame)"
    finally:
        sessions.stop()
    assert events == [("step", 10.0), ("step", 11.0), ("result", 0), ("step", 12.0), ("result", 1),
                      ("step", 13.0), ("result", 2), ("result", 3)]  # fmt: skip
    assert [float(r["outputs"]["depth"][0]) for r in results] == [10.0, 11.0, 12.0, 13.0]
    assert [r["memory"] for r in results] == [[10], [11], [12], [13]]
    assert [r["frame"] for r in results] == [0, 1, 2, 3]


def test_a_step_that_fails_tells_its_sessions_and_the_worker_goes_on():
    calls = []

    def step(tensors, joining, hold):
        if float(tensors[0][0, 0, 0]) == 1.0:
            raise RuntimeError("device fell over")
        return {"depth": torch.zeros(1, 2)}

    sessions = LaneSessions(step, lambda: [[0]], lanes=1, outputs=("depth",), max_waiting=0, queue_frames=8,
                            max_fps=None)  # fmt: skip
    done = threading.Event()

    def deliver(kind, payload):
        calls.append((kind, payload if kind != "result" else payload["seq"]))
        if kind == "result" and payload["seq"] == 2:
            done.set()

    session, _ = sessions.open(deliver)
    for seq in range(3):
        sessions.submit(session, seq, np.full((3, 2, 2), float(seq), np.float32))
    sessions.start()
    try:
        assert done.wait(30)
    finally:
        sessions.stop()
    assert calls == [("result", 0), ("fatal", ("step_failed", "the lane step failed: device fell over", 1)),
                     ("result", 2)]  # fmt: skip
    assert session.in_flight == 0 and sessions.errors_total == 1 and sessions.steps_total == 2


@pytest.mark.gpu
def test_streamed_sessions_on_cuda_graphs_equal_their_solo_runs_on_the_gpu():
    """The GPU path of the worker: pinned one-step-behind copies of a replayed graph's outputs, the lanes'
    frames through the pinned upload, several frames in flight per session (CPU sibling: the worker test above
    and test_three_clients_with_joins_and_leaves_each_equal_their_solo_run)."""
    if not torch.cuda.is_available():
        pytest.skip("needs a CUDA device")
    sources = [_source(9, 3), _source(6, 4)]
    options = ServeOptions(port=0, token=TOKEN, session_timeout_s=60.0)
    server = build_server(_model().cuda(), lanes=2, options=options, device="cuda", cuda_graph=True, **OPTIONS)
    out = {}

    def client(i):
        with Client(server.url, token=TOKEN, timeout=120).session(depth="f32") as session:
            out[i] = list(session.stream(sources[i]))

    with server:
        threads = [threading.Thread(target=client, args=(i,)) for i in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=300)
    assert sorted(out) == [0, 1]
    for i, frames in enumerate(sources):
        model = _model().cuda()
        handle = apply_fvkv_to_streamvggt(model, **OPTIONS)
        solo = []
        for got, want in zip(out[i], stream(model, frames, outputs=("depth",), device="cuda", cuda_graph=True,
                                            progress=False), strict=True):  # fmt: skip
            ids = handle.cache.frame_ids(handle.num_layers - 1)[0]
            solo.append(ids[ids >= 0].tolist())
            torch.testing.assert_close(torch.from_numpy(got.depth), want["depth"][0].cpu(), rtol=1e-4, atol=1e-4)
        assert [r.memory for r in out[i]] == solo
