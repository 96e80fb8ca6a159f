"""Ray Serve: two replicas of a small model on the CPU with a local Ray instance, sessions pinned and routed.

Skips whole where Ray is not installed (CI: the wheel is large); run it with
``pip install -e ".[serve,ray]" && python -m pytest -q tests/test_serve_ray.py``.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

pytest.importorskip("uvicorn", reason="fvkv[serve] is not installed (uvicorn)")
ray = pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[serve,ray]' runs this test)")
pytest.importorskip("ray.serve", reason="Ray Serve is not installed (pip install -e '.[serve,ray]')")

ROOT = Path(__file__).resolve().parents[1]


def small_model():
    """The protocol model, the same weights in every replica (called inside each)."""
    from tests.fake_streamvggt import FakeStreamVGGT

    torch.manual_seed(0)
    return FakeStreamVGGT().eval()


@pytest.fixture(scope="module")
def router():
    from fvkv.serve.ray import deploy

    ray.init(num_cpus=4, include_dashboard=False, runtime_env={"env_vars": {"PYTHONPATH": str(ROOT)}})
    try:
        router = deploy(small_model, replicas=2, lanes=1, build_options={"mid_capacity": 3}, timeout=120)
        yield router
        router.shutdown()
    finally:
        from ray import serve

        serve.shutdown()
        ray.shutdown()


def test_new_sessions_go_to_the_replica_with_a_free_lane_and_stay_there(router):
    from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, revert_fvkv, stream

    urls = sorted(router.replicas().values())
    assert len(urls) == 2 and urls[0] != urls[1]
    frames = torch.rand(4, 3, 28, 42, generator=torch.Generator().manual_seed(1))
    first = router.session(depth="f32")
    second = router.session(depth="f32")  # the first replica's only lane is busy: the other replica
    try:
        assert {first.ws.remote_address[1], second.ws.remote_address[1]} == {int(u.rsplit(":", 1)[1]) for u in urls}
        results = [list(s.stream(frames)) for s in (first, second)]
    finally:
        first.close()
        second.close()
    model = small_model()
    apply_fvkv_to_streamvggt(model, mid_capacity=3)
    solo = list(stream(model, frames, outputs=("pose_enc", "depth"), progress=False))
    revert_fvkv(model)
    for got in results:  # each session ran whole on its replica: equal to the solo run
        for want, r in zip(solo, got, strict=True):
            torch.testing.assert_close(torch.from_numpy(r.depth), want["depth"][0], rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(torch.from_numpy(r.pose_enc), want["pose_enc"][0], rtol=1e-5, atol=1e-5)
    loads = router.loads()
    assert all(h["lanes_busy"] == 0 for h in loads.values())
