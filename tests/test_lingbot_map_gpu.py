"""The adapter against LingBot-Map at full size (518x378, random weights) on a CUDA device.

Skipped without CUDA or without LingBot-Map (see ``tests/test_lingbot_map.py`` for where it is imported
from); the FlashInfer comparison also needs ``flashinfer``. fp32 comparisons run with TF32 off.
"""

from __future__ import annotations

import pytest
import torch

from fvkv.integrations.lingbot_map import apply_fvkv_to_lingbot_map, revert_fvkv

pytestmark = pytest.mark.gpu
if not torch.cuda.is_available():
    pytest.skip("needs a CUDA device (full-size LingBot-Map)", allow_module_level=True)

from tests.test_lingbot_map import _import_lingbot  # noqa: E402 (skips the module when LingBot-Map is absent)

GCTStream, _, _ = _import_lingbot()
SCALE, FRAMES, KEYS = 2, 8, ("pose_enc", "depth", "depth_conf")


@pytest.fixture(autouse=True)
def _no_tf32():
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved


def _model(window: int, use_sdpa: bool = True):
    torch.manual_seed(0)
    model = GCTStream(
        img_size=518, patch_size=14, enable_3d_rope=True, max_frame_num=64, kv_cache_sliding_window=window,
        kv_cache_scale_frames=SCALE, use_sdpa=use_sdpa, camera_num_iterations=4, use_gradient_checkpoint=False,
    )  # fmt: skip
    return model.cuda().eval()


@pytest.fixture(scope="module")
def images():
    torch.manual_seed(1)
    return torch.rand(FRAMES, 3, 378, 518, device="cuda")


def _run(model, images, amp=None):
    with torch.no_grad(), torch.autocast("cuda", dtype=amp, enabled=amp is not None):
        out = model.inference_streaming(images, num_scale_frames=SCALE)
    return {k: out[k].float() for k in KEYS}


def _max_err(a, b):
    return max((a[k] - b[k]).abs().max().item() for k in KEYS)


@pytest.mark.parametrize("window,capacity,policy", [(16, FRAMES, "kcenter"), (3, 2, "fifo")], ids=["all", "fifo"])
def test_full_size_fp32_equals_sdpa_path(images, window, capacity, policy):
    model = _model(window)
    ref = _run(model, images)
    # the host's camera head remembers every frame whatever its window: bound it only when nothing is evicted
    apply_fvkv_to_lingbot_map(
        model, mid_capacity=capacity, policy=policy, camera="bounded" if window > FRAMES else "host"
    )
    out = _run(model, images)
    revert_fvkv(model)
    assert _max_err(out, ref) < 1e-4, _max_err(out, ref)


def test_full_size_bf16_within_its_own_bf16_error(images):
    model = _model(3)
    fp32 = _run(model, images)
    own = _max_err(_run(model, images, torch.bfloat16), fp32)
    apply_fvkv_to_lingbot_map(model, mid_capacity=2, policy="fifo", camera="host")
    ours = _max_err(_run(model, images, torch.bfloat16), fp32)
    revert_fvkv(model)
    assert ours <= 2 * own + 1e-3, (ours, own)


def test_full_size_equals_flashinfer_path(images):
    pytest.importorskip("flashinfer", reason="flashinfer is not installed (pip install flashinfer-python)")
    model = _model(3, use_sdpa=False)
    model.aggregator.kv_cache_force_fp32 = True  # its paged cache gathered and attended in fp32: comparable
    ref = _run(model, images)
    apply_fvkv_to_lingbot_map(model, mid_capacity=2, policy="fifo", camera="host")
    out = _run(model, images)
    assert model.aggregator.kv_cache_manager is None or model.aggregator.kv_cache_manager.num_frames == 0
    revert_fvkv(model)
    assert _max_err(out, ref) < 1e-4, _max_err(out, ref)


@pytest.mark.parametrize("anchors", [0, 2], ids=["no_anchors", "anchors"])
def test_full_size_cuda_graphs_equal_the_eager_stream(anchors):
    from fvkv.integrations.lingbot_map import streaming as lingbot_map_stream
    from fvkv.integrations.lingbot_map.graph import CudaGraphs

    torch.manual_seed(2)
    frames = torch.rand(24, 3, 378, 518, device="cuda")
    model = _model(3)
    options = dict(mid_capacity=2, special_capacity=2, num_anchors=anchors, anchor_gap=3, tau_conf=0.0, tau_novel=0.0)
    handle = apply_fvkv_to_lingbot_map(model, **options)
    keys = ("pose_enc", "depth")

    class Recording(CudaGraphs):
        def capture(self, fn, host=None):
            self.step = host
            return super().capture(fn, host)

    def run(graphs):
        with torch.no_grad():
            args = (model, handle, frames, keys, torch.device("cuda"), graphs is not None, False, torch.bfloat16, 1)
            return [{k: r[k].float() for k in keys} for r in lingbot_map_stream._run(*args, None, 1, graphs=graphs)]

    eager = run(None)
    graphs = Recording()
    replayed = run(graphs)
    revert_fvkv(model)
    replays = graphs.step.replays
    assert replays.get(("warmup", True), 0) >= 1 and replays.get(("steady", True), 0) >= 1, replays
    for i, (got, want) in enumerate(zip(replayed, eager)):
        for k in keys:
            if not anchors:
                # the same programs on the same data in the same phases: equal up to the kernels' nondeterminism
                err = (got[k] - want[k]).abs().max().item()
                assert err < 1e-3, (i, k, err)
            else:
                # the host learns of the fill up to two frames late, so a frame or two attend through the masked
                # copy where the eager stream already splits: the same keys, summed in another order in bf16
                rel = ((got[k] - want[k]).norm() / want[k].norm()).item()
                assert rel < 2e-2, (i, k, rel)


def test_full_size_compiled_replay_is_within_bf16_error_of_the_uncompiled_one():
    """stream()'s default on CUDA (blocks compiled by inductor inside the replayed step, bf16 weights cast once)
    against the same replay uncompiled; and the model given back bit for bit. Compiles for about a minute."""
    from fvkv.integrations.lingbot_map import stream

    torch.manual_seed(2)
    frames = torch.rand(16, 3, 378, 518, device="cuda")
    model = _model(3)
    before = {name: (t, t.detach().clone()) for name, t in model.state_dict(keep_vars=True).items()}
    options = dict(mid_capacity=2, special_capacity=2, progress=False, cuda_graph=True, outputs=("pose_enc", "depth"))

    def run(compile_):
        with torch.no_grad():
            return [
                {k: r[k].float() for k in ("pose_enc", "depth")}
                for r in stream(model, frames, compile=compile_, **options)
            ]

    plain, compiled = run(False), run(True)
    for i, (got, want) in enumerate(zip(compiled, plain)):
        for k in got:
            rel = ((got[k] - want[k]).norm() / want[k].norm()).item()
            assert rel < 2e-2, (i, k, rel)  # the same bf16 products, fused and summed in another order
    after = model.state_dict(keep_vars=True)
    assert all(after[n] is t and torch.equal(after[n], v) for n, (t, v) in before.items())
