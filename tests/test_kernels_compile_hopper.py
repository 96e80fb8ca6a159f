"""The fused kernels compile for Hopper (sm_90) ahead of time, on a machine without a GPU.

The interpreter tests check what the kernels compute; they do not run Triton's compiler, which accepts less
(constexpr globals, static loop bounds, dtypes of ``tl.dot``). Compiling for ``sm_90`` here catches those
errors in CI, and checks that pool attention's products lower to Hopper's warp-group matrix instructions.
"""

from __future__ import annotations

import inspect

import pytest

triton = pytest.importorskip("triton", reason="triton is not installed")
from triton.backends.compiler import GPUTarget  # noqa: E402
from triton.compiler import ASTSource  # noqa: E402

from fvkv._spec import PolicyCode  # noqa: E402

HOPPER = GPUTarget("cuda", 90, 32)


def _compile(kernel, pointer_and_scalar_types: dict[str, str], constexprs: dict, **options):
    params = list(inspect.signature(kernel.fn).parameters)
    signature = {p: pointer_and_scalar_types.get(p, "constexpr") for p in params}
    missing = [p for p in params if signature[p] == "constexpr" and p not in constexprs]
    assert not missing, f"no type or constexpr value for {missing}"
    return triton.compile(ASTSource(kernel, signature, constexprs=constexprs), target=HOPPER, options=options)


@pytest.mark.parametrize("has_anchors", [False, True])
@pytest.mark.parametrize("policy", list(PolicyCode), ids=lambda p: p.name.lower())
def test_end_frame_compiles_for_hopper(policy, has_anchors):
    from fvkv.kernels.end_frame import _end_frame_kernel

    types = {
        "part": "*fp32",
        "proto": "*fp32",
        "dist": "*fp32",
        "slot_frame": "*i64",
        "slot_tier": "*i8",
        "write_slot": "*i64",
        "step": "*i64",
        "promote": "*u8",
        "dropped": "*i64",
        "B": "i32",
        "floor": "fp32",
        "seed": "i32",
        "tie_eps": "fp32",
    }
    # StreamVGGT's pool with M = 24 and 4 anchors: P = 1 + 4 + 24 + 1 slots, D = 64.
    consts = dict(
        P=30,
        D=64,
        R=64,
        M=24,
        RESERVE=1,
        KEEP_FIRST=True,
        POLICY=int(policy),
        HAS_ANCHORS=has_anchors,
        BLOCK_P=32,
        BLOCK_D=64,
        BLOCK_R=64,
    )
    compiled = _compile(_end_frame_kernel, types, consts, num_warps=4)
    assert compiled.asm.get("ptx")


@pytest.mark.parametrize("write_lse", [False, True], ids=["out", "out+lse"])
@pytest.mark.parametrize("tail_in_loop", [False, True])
@pytest.mark.parametrize("splits", [1, 7])
def test_pool_attention_compiles_for_hopper_with_warp_group_products(splits, tail_in_loop, write_lse):
    import torch

    from fvkv.kernels.pool_attention import _merge_splits_kernel, _pool_attention_kernel, tile_config

    cfg = tile_config(64, torch.bfloat16, False)
    pointers = {name: "*bf16" for name in ("q", "k", "v", "out")}
    pointers.update(
        {
            "valid": "*u8",
            "part_o": "*fp32",
            "part_lse": "*fp32",
            "lse_out": "*fp32",
            "H": "i32",
            "Nq": "i32",
            "qk_scale": "fp32",
        }
    )
    strides = [
        "s_qb",
        "s_qh",
        "s_qm",
        "s_qd",
        "s_kb",
        "s_kh",
        "s_kn",
        "s_kd",
        "s_vb",
        "s_vh",
        "s_vn",
        "s_vd",
        "s_sb",
        "s_sp",
        "s_ob",
        "s_oh",
        "s_om",
        "s_od",
    ]
    pointers.update({s: "i64" for s in strides})
    consts = dict(
        P=26,
        N=1041,
        D=64,
        SPLITS=splits,
        BLOCK_M=cfg["BLOCK_M"],
        BLOCK_N=cfg["BLOCK_N"],
        BLOCK_D=cfg["BLOCK_D"],
        UPCAST=False,
        IEEE=False,
        NEGATE_Q=False,
        TAIL_IN_LOOP=tail_in_loop,
        WRITE_LSE=write_lse,
    )
    compiled = _compile(
        _pool_attention_kernel, pointers, consts, num_warps=cfg["num_warps"], num_stages=cfg["num_stages"]
    )
    assert "wgmma" in compiled.asm["ptx"], "the bf16 products did not lower to warp-group MMA on sm_90"
    if splits > 1:
        merge_types = {
            "part_o": "*fp32",
            "part_lse": "*fp32",
            "out": "*bf16",
            "lse_out": "*fp32",
            "H": "i32",
            "Nq": "i32",
            "s_ob": "i64",
            "s_oh": "i64",
            "s_om": "i64",
            "s_od": "i64",
        }
        merged = _compile(
            _merge_splits_kernel,
            merge_types,
            dict(SPLITS=splits, D=64, BLOCK_M=64, BLOCK_D=64, WRITE_LSE=write_lse),
            num_warps=4,
        )
        assert merged.asm.get("ptx")
