"""EMP model, loss and optimiser: published sizes and init, equality with a straightforward reference
implementation (nn.MultiheadAttention, Conv1d, timm-style DropPath), padding that never leaks or NaNs,
any history/future length, the loss's winner-takes-all and masking, the AdamW groups and schedule."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from emp_model.cpu_kernels import fused_kernels, fused_ops_available
from emp_model.layers import Attention, AttnMask, LaneEncoder, use_kernels
from emp_model.loss import emp_loss
from emp_model.model import EMP, EMPConfig
from emp_model.optim import build_optimizer, parameter_groups
from emp_model.reference import RefLaneEncoder, reference_from
from emp_model.schedules import warmup_cosine_lr, warmup_cosine_scheduler
from emp_model.testing import random_batch

SMALL = dict(dim=32, encoder_depth=2, num_heads=4, decoder_depth=2)
TOL = 1e-5


@pytest.fixture(autouse=True)
def _one_thread():
    """The tensors here are small: one thread avoids OpenMP spin-waits on a busy shared machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def small_cfg(decoder: str = "mlp", H: int = 12, F: int = 9, **kw) -> EMPConfig:
    return EMPConfig(decoder=decoder, history_steps=H, future_steps=F, **{**SMALL, **kw})


def assert_outputs_close(a: dict, b: dict, tol: float = TOL) -> None:
    assert set(a) == set(b)
    for k in a:
        assert a[k].shape == b[k].shape, k
        assert torch.isfinite(a[k]).all(), k
        err = (a[k] - b[k]).abs().max().item() if a[k].numel() else 0.0
        assert err <= tol, f"{k}: max abs difference {err:.3g} > {tol}"


def sum_outputs(out: dict) -> torch.Tensor:
    # Weighted so that every output and every element counts differently in the gradient.
    return sum((v * torch.linspace(0.5, 1.5, v.numel()).view_as(v)).sum() for v in out.values())


# --- published architecture ----------------------------------------------------------------------


def test_parameter_counts_match_the_published_model():
    m = EMP(EMPConfig(decoder="mlp"))
    d = EMP(EMPConfig(decoder="detr"))
    assert m.num_parameters() == 2_015_601
    assert d.num_parameters() == 3_158_001

    def count(module):
        return sum(p.numel() for p in module.parameters())

    # The per-part table of the reference (emp_reference.md section 1.6).
    assert count(m.h_embed[0]) == 198_272
    assert count(d.decoder.agent_blocks[0]) == 198_784
    assert count(m.h_proj) + count(m.h_embed) == 793_856
    assert count(m.lane_embed) == 198_528
    assert count(m.pos_embed) == 17_152
    assert count(m.blocks) + count(m.norm) == 793_344
    assert m.actor_type_embed.numel() + m.lane_type_embed.numel() == 640
    assert count(m.dense_predictor) == 63_864
    assert count(m.decoder) == 148_217
    assert count(d.decoder) == 1_290_617


def test_published_config_and_init():
    cfg = EMPConfig()
    assert (cfg.dim, cfg.encoder_depth, cfg.num_heads, cfg.mlp_ratio, cfg.num_modes) == (128, 4, 8, 4.0, 6)
    m = EMP(cfg)
    assert [round(b.drop_path1.p, 4) for b in m.h_embed] == [0.0, 0.0667, 0.1333, 0.2]
    assert [round(b.drop_path2.p, 4) for b in m.blocks] == [0.0, 0.0667, 0.1333, 0.2]
    # xavier_uniform on nn.Linear: bound sqrt(6 / (fan_in + fan_out)), biases 0
    w = m.h_embed[0].mlp.fc1.weight
    assert w.abs().max() <= math.sqrt(6 / (128 + 512)) + 1e-7
    assert w.abs().max() > 0.9 * math.sqrt(6 / (128 + 512))
    assert m.h_embed[0].mlp.fc1.bias.abs().max() == 0
    assert m.h_embed[0].attn.in_proj_bias.abs().max() == 0
    # the 1x1 lane convolutions keep PyTorch's default (kaiming-uniform) init, bias not zero
    assert m.lane_embed.first_conv[3].bias.abs().max() > 0
    assert m.lane_embed.first_conv[3].weight.abs().max() <= 1 / math.sqrt(128) + 1e-7
    assert torch.equal(m.norm.weight, torch.ones(128)) and torch.equal(m.norm.bias, torch.zeros(128))
    assert 0.015 < m.actor_type_embed.std().item() < 0.025
    e = m.decoder.mode_embed.weight
    assert torch.allclose(e @ e.T, torch.eye(6), atol=1e-5)  # orthogonal rows
    q = EMP(EMPConfig(decoder="detr")).decoder.query_embed
    assert 0.01 < q.std().item() < 0.03


def test_real_size_forward_shapes_and_config_checks():
    b = random_batch(2, 5, 7, 50, 60, seed=0)
    for decoder in ("mlp", "detr"):
        model = EMP(EMPConfig(decoder=decoder)).eval()
        with torch.inference_mode():
            out = model(b)
        assert out["y_hat"].shape == (2, 6, 60, 2)
        assert out["pi"].shape == (2, 6)
        assert out["y_hat_others"].shape == (2, 4, 60, 2)
        assert all(torch.isfinite(v).all() for v in out.values())
    with pytest.raises(ValueError, match="history_steps=20"):
        EMP(EMPConfig(history_steps=20, future_steps=60))(b)
    with pytest.raises(ValueError, match="future_steps=30"):
        EMP(EMPConfig(history_steps=50, future_steps=30))(b)
    with pytest.raises(ValueError, match="decoder"):
        EMPConfig(decoder="transformer")
    with pytest.raises(ValueError, match="unknown EMPConfig keys: depth"):
        EMPConfig.from_dict({"depth": 3})
    assert EMPConfig.from_dict(EMPConfig(decoder="detr").to_dict()) == EMPConfig(decoder="detr")


@pytest.mark.parametrize(("H", "F"), [(20, 30), (50, 60), (7, 13), (1, 1)])
def test_any_history_and_future_length(H, F):
    b = random_batch(3, 4, 5, H, F, seed=H)
    for decoder in ("mlp", "detr"):
        model = EMP(small_cfg(decoder, H=H, F=F))
        out = model(b)
        assert out["y_hat"].shape == (3, 6, F, 2)
        assert out["y_hat_others"].shape == (3, 3, F, 2)
        loss = emp_loss(out, b)["loss"]
        loss.backward()
        assert torch.isfinite(loss)


# --- the fast layers equal straightforward ones ---------------------------------------------------


@pytest.mark.parametrize("fused", [False, True], ids=["autograd", "inference"])
def test_attention_equals_nn_multihead_attention(fused):
    g = torch.Generator().manual_seed(0)
    dim, heads = 32, 4
    ours = Attention(dim, heads)
    ref = torch.nn.MultiheadAttention(dim, heads, batch_first=True)
    with torch.no_grad():
        ours.in_proj_bias.normal_(generator=g)
        ours.out_proj.bias.normal_(generator=g)
    ref.load_state_dict(ours.state_dict())
    x = torch.randn(5, 11, dim, generator=g)
    kv = torch.randn(5, 7, dim, generator=g)
    kpm = torch.rand(5, 11, generator=g) < 0.4
    kpm[:, 3] = False
    kpm_kv = torch.rand(5, 7, generator=g) < 0.4
    kpm_kv[:, 0] = False
    res = torch.randn(5, 11, dim, generator=g)
    with torch.set_grad_enabled(not fused):
        self_attn = ours(x, mask=AttnMask.from_key_padding(kpm))
        self_res = ours(x, mask=AttnMask.from_key_padding(kpm), residual=res)
        cross = ours(x, kv, kv, mask=AttnMask.from_key_padding(kpm_kv))
        nomask = ours(x)
    ref_self = ref(x, x, x, key_padding_mask=kpm)[0]
    assert (self_attn - ref_self).abs().max() < TOL
    assert (self_res - (ref_self + res)).abs().max() < TOL
    assert (cross - ref(x, kv, kv, key_padding_mask=kpm_kv)[0]).abs().max() < TOL
    assert (nomask - ref(x, x, x)[0]).abs().max() < TOL


def test_fused_kernels_are_available_and_used_here():
    """This CPU build has oneDNN's fused linear ops, so the inference tests above exercise them."""
    assert fused_ops_available()
    x = torch.randn(4, 3, 16)
    attn = Attention(16, 2)
    with torch.inference_mode():
        with torch.profiler.profile() as prof:
            attn(x, residual=x)
    names = {e.name for e in prof.events()}
    assert "mkldnn::_linear_pointwise" in names
    with torch.inference_mode(), use_kernels(None):  # the kernel set swapped out: plain PyTorch only
        with torch.profiler.profile() as prof:
            plain = attn(x, residual=x)
    assert "mkldnn::_linear_pointwise" not in {e.name for e in prof.events()}
    with torch.inference_mode():
        assert (plain - attn(x, residual=x)).abs().max() < TOL


def test_attention_with_every_key_masked_gives_zero_context_not_nan():
    ours = Attention(16, 2)
    x = torch.randn(3, 4, 16)
    kpm = torch.zeros(3, 4, dtype=torch.bool)
    kpm[1] = True  # row 1 has nothing to attend to
    out = ours(x, mask=AttnMask.from_key_padding(kpm))
    assert torch.isfinite(out).all()
    assert torch.allclose(out[1], ours.out_proj.bias.expand(4, 16))  # zero context -> out_proj bias
    ref = torch.nn.MultiheadAttention(16, 2, batch_first=True)
    ref.load_state_dict(ours.state_dict())
    keep = torch.tensor([0, 2])
    assert (out[keep] - ref(x[keep], x[keep], x[keep], key_padding_mask=kpm[keep])[0]).abs().max() < TOL


@pytest.mark.parametrize("training", [False, True])
def test_lane_encoder_equals_conv1d_pointnet(training):
    g = torch.Generator().manual_seed(1)
    ours = LaneEncoder(3, 32)
    ref = RefLaneEncoder(3, 32)
    ref.load_state_dict({k: v.view(ref.state_dict()[k].shape) for k, v in ours.state_dict().items()})
    with torch.no_grad():  # non-trivial running statistics for eval mode
        for a, b in ((ours.first_conv[1], ref.first_conv[1]), (ours.second_conv[1], ref.second_conv[1])):
            a.running_mean.normal_(generator=g)
            a.running_var.uniform_(0.5, 2.0, generator=g)
            b.running_mean.copy_(a.running_mean)
            b.running_var.copy_(a.running_var)
    ours.train(training)
    ref.train(training)
    x = torch.randn(9, 20, 3, generator=g)
    out, ref_out = ours(x), ref(x)
    assert (out - ref_out).abs().max() < TOL
    if not training:  # the inference path folds BatchNorm into the layers before it
        with torch.inference_mode():
            assert (ours(x) - ref_out).abs().max() < TOL
    if training:  # same running statistics after the update
        assert torch.allclose(ours.second_conv[1].running_var, ref.second_conv[1].running_var, atol=TOL)


@pytest.mark.parametrize("decoder", ["mlp", "detr"])
@pytest.mark.parametrize("mode", ["inference", "eval_autograd", "train", "train_chunked_mlp"])
def test_model_equals_straightforward_reference(decoder, mode, monkeypatch):
    """Same weights -> same outputs (1e-5) and gradients as the published-style implementation,
    in inference (fused kernels), eval with autograd, and training (same drop-path draws);
    "train_chunked_mlp" makes the MLP chunks small so that every big MLP trains through
    emp_model/chunked_mlp.py (at the production size it only takes batches of > 4,096 tokens).

    The weights are seeded: the test used to take them from whatever the global RNG held, so its
    gradients depended on the tests run before it. Over 30 random initialisations the largest gradient
    difference was ~2e-7 of the largest gradient in the median but up to 7e-5 for one EMP-D init: where
    two max-pooled values nearly tie, rounding can move the argmax (the gradient's destination)."""
    import emp_model.chunked_mlp as chunked_module

    torch.manual_seed(0)
    training = mode.startswith("train")
    cfg = small_cfg(decoder, drop_path=0.5 if training else 0.2)
    model = EMP(cfg)
    ref = reference_from(model)
    model.train(training)
    ref.train(training)
    if mode == "train_chunked_mlp":
        monkeypatch.setattr(chunked_module, "MLP_CHUNK_ROWS", 16)
    # min_lanes=1: the published EMP-D gives NaN for a scene without lanes (all keys masked)
    b = random_batch(6, 7, 9, cfg.history_steps, cfg.future_steps, seed=3, min_lanes=1)
    if mode == "inference":
        with torch.inference_mode():
            out = model(b)
            with fused_kernels(False):
                plain = model(b)
            with use_kernels(None):
                no_kernels = model(b)
        with torch.no_grad():
            ref_out = ref(b)
        assert_outputs_close(out, ref_out)
        assert_outputs_close(plain, ref_out)
        assert_outputs_close(no_kernels, ref_out)
        return
    torch.manual_seed(11)
    out = model(b)
    torch.manual_seed(11)
    ref_out = ref(b)
    assert_outputs_close(out, ref_out)
    sum_outputs(out).backward()
    sum_outputs(ref_out).backward()
    ref_params = dict(ref.named_parameters())
    scale = max(p.grad.abs().max().item() for p in ref.parameters())
    for name, p in model.named_parameters():
        ref_grad = ref_params[name].grad.view_as(p)
        assert p.grad is not None, name
        err = (p.grad - ref_grad).abs().max().item()
        assert err <= TOL * scale, f"{name}: gradient differs by {err:.3g} (scale {scale:.3g})"


# --- padding: never attended, never NaN ------------------------------------------------------------


def _scene(batch: dict, i: int) -> dict:
    """Scene i of a batch on its own, cut to its real agents and lanes (no batch padding)."""
    n, m = int(batch["num_actors"][i]), int(batch["num_lanes"][i])
    out = {}
    for k, v in batch.items():
        if not torch.is_tensor(v):
            out[k] = v[i : i + 1]
        elif k.startswith("lane_"):
            out[k] = v[i : i + 1, :m]
        elif k.startswith("x") or k == "y":
            out[k] = v[i : i + 1, :n]
        else:
            out[k] = v[i : i + 1]
    return out


@pytest.mark.parametrize("decoder", ["mlp", "detr"])
def test_batch_padding_changes_nothing(decoder):
    """A scene gives the same prediction alone as inside a padded batch: padded agents and lanes
    are never attended to (eval mode, where BatchNorm uses running statistics)."""
    b = random_batch(5, 8, 10, 12, 9, seed=5)
    b["num_lanes"][2] = 0  # one scene without lanes
    b["lane_padding_mask"][2] = True
    b["lane_key_padding_mask"][2] = True
    b["lane_positions"][2] = 0
    model = EMP(small_cfg(decoder)).eval()
    with torch.inference_mode():
        full = model(b)
        for i in range(5):
            alone = model(_scene(b, i))
            n = int(b["num_actors"][i])
            assert (full["y_hat"][i] - alone["y_hat"][0]).abs().max() < TOL
            assert (full["pi"][i] - alone["pi"][0]).abs().max() < TOL
            assert (full["y_hat_others"][i, : n - 1] - alone["y_hat_others"][0]).abs().max() < TOL


@pytest.mark.parametrize("decoder", ["mlp", "detr"])
@pytest.mark.parametrize("training", [False, True])
def test_no_nan_for_empty_rows(decoder, training):
    """Agents with no observed history, single-agent scenes, scenes without lanes, a batch without any
    lane and a batch of single agents: finite outputs, loss and gradients."""
    model = EMP(small_cfg(decoder)).train(training)
    b = random_batch(4, 6, 5, 12, 9, seed=7)
    b["num_actors"][1] = 1  # scene 1: only the focal agent
    b["x_padding_mask"][1, 1:] = True
    b["x_key_padding_mask"][1, 1:] = True
    b["x_padding_mask"][0, 2, :12] = True  # a real agent (future seen) with its whole history masked
    b["x_key_padding_mask"] = b["x_padding_mask"].all(-1)
    b["lane_padding_mask"][3] = True  # scene 3: no lanes
    b["lane_key_padding_mask"][3] = True
    no_lanes = random_batch(3, 4, 0, 12, 9, seed=8)
    single = random_batch(3, 1, 4, 12, 9, seed=9)
    for batch in (b, no_lanes, single):
        model.zero_grad()
        out = model(batch)
        for k, v in out.items():
            assert torch.isfinite(v).all(), k
        losses = emp_loss(out, batch)
        assert all(torch.isfinite(v) for v in losses.values())
        losses["loss"].backward()
        for name, p in model.named_parameters():
            assert p.grad is None or torch.isfinite(p.grad).all(), name
    assert single["y"].shape[1] == 1 and out["y_hat_others"].shape == (3, 0, 9, 2)


# --- deviation options ----------------------------------------------------------------------------


def test_deviation_options_change_what_they_say():
    b = random_batch(4, 5, 6, 12, 9, seed=12, min_lanes=1)
    base = EMP(small_cfg("detr")).eval()
    for option in ("decoder_residual_from_input", "normalized_time"):
        other = EMP(small_cfg("detr", **{option: True})).eval()
        other.load_state_dict(base.state_dict())
        ref = reference_from(other).eval()
        with torch.no_grad():
            a, o, r = base(b), other(b), ref(b)
        assert (a["y_hat"] - o["y_hat"]).abs().max() > 1e-3, option  # it changes the model ...
        assert_outputs_close(o, r)  # ... and the straightforward version agrees
    # lane_bn_real_only: in training, lane tokens of real lanes no longer depend on batch-padding lanes
    m = EMP(small_cfg("mlp", lane_bn_real_only=True)).train()
    padded = dict(b)
    for k in ("lane_positions", "lane_centers", "lane_angles", "lane_padding_mask", "lane_key_padding_mask"):
        v = b[k]
        fill = torch.ones_like(v[:, :3]) if v.dtype == torch.bool else torch.zeros_like(v[:, :3])
        padded[k] = torch.cat([v, fill], dim=1)
    assert torch.allclose(m.encode_lanes(b), m.encode_lanes(padded)[:, :6], atol=TOL)
    published = EMP(small_cfg("mlp")).train()
    assert not torch.allclose(published.encode_lanes(b), published.encode_lanes(padded)[:, :6], atol=1e-3)


def test_bf16_autocast_option_stays_close_to_fp32():
    torch.manual_seed(0)  # weights independent of the tests run before
    b = random_batch(4, 6, 8, 12, 9, seed=13)
    fp32 = EMP(small_cfg("mlp", drop_path=0.5)).eval()
    bf16 = EMP(small_cfg("mlp", autocast_bf16=True, drop_path=0.5)).eval()
    bf16.load_state_dict(fp32.state_dict())
    with torch.inference_mode():
        a, o = fp32(b), bf16(b)
    assert o["y_hat"].dtype == torch.float32
    scale = a["y_hat"].abs().max().item()
    assert (a["y_hat"] - o["y_hat"]).abs().max().item() < 0.05 * scale + 1e-3
    bf16.train()  # and it trains: drop path, BatchNorm statistics and the loss under autocast
    loss = emp_loss(bf16(b), b)["loss"]
    loss.backward()
    assert torch.isfinite(loss)
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in bf16.parameters())


# --- loss -------------------------------------------------------------------------------------------


def _loss_batch(y_focal: torch.Tensor, y_other: torch.Tensor, other_mask: torch.Tensor) -> dict:
    f = y_focal.shape[0]
    pad = torch.zeros(1, 2, 2 + f, dtype=torch.bool)
    pad[0, 1, 2:] = other_mask
    return {"y": torch.stack([y_focal, y_other])[None], "x": torch.zeros(1, 2, 2, 2), "x_padding_mask": pad}


def test_loss_winner_takes_all_by_summed_l2_not_endpoint():
    f = 4
    y = torch.zeros(f, 2)
    y[:, 0] = torch.arange(1.0, f + 1)  # straight along x
    close_path = y.clone()
    close_path[:, 1] = 0.5  # 0.5 m off at every step: sum 2.0, endpoint 0.5
    good_end = y.clone()
    good_end[:3, 1] = 1.0  # 1 m off for 3 steps, exact endpoint: sum 3.0, endpoint 0.0
    y_hat = torch.stack([good_end, close_path])[None]  # [1,K=2,F,2]
    pi = torch.tensor([[0.3, -0.2]])
    y_other = torch.ones(f, 2)
    others = torch.zeros(1, 1, f, 2)
    mask = torch.tensor([False, True, False, False])  # step 1 of the other agent is missing
    batch = _loss_batch(y, y_other, mask)
    out = emp_loss({"y_hat": y_hat, "pi": pi, "y_hat_others": others}, batch)
    # mode 1 wins on summed L2 although mode 0 has the better endpoint
    assert torch.isclose(out["reg_loss"], F.smooth_l1_loss(close_path, y))
    assert torch.isclose(out["cls_loss"], F.cross_entropy(pi, torch.tensor([1])))
    assert torch.isclose(out["others_reg_loss"], F.smooth_l1_loss(torch.zeros(3, 2), torch.ones(3, 2)))
    assert torch.isclose(out["loss"], out["reg_loss"] + out["cls_loss"] + out["others_reg_loss"])
    # what a masked step holds does not matter
    batch["y"][0, 1, 1] = 1e6
    out2 = emp_loss({"y_hat": y_hat, "pi": pi, "y_hat_others": others}, batch)
    assert torch.isclose(out2["loss"], out["loss"])


def test_loss_without_supervised_others_is_finite_and_differentiable():
    b = random_batch(2, 3, 4, 12, 9, seed=2)
    b["x_padding_mask"][:, 1:, 12:] = True  # no other agent has a valid future step
    model = EMP(small_cfg())
    out = emp_loss(model(b), b)
    assert out["others_reg_loss"] == 0
    out["loss"].backward()
    assert torch.isfinite(model.decoder.loc[0].weight.grad).all()


def test_loss_mask_missing_focal_option():
    f = 3
    y = torch.tensor([[1.0, 0.0], [2.0, 0.0], [0.0, 0.0]])  # last focal step missing (stored as 0)
    y_hat = torch.tensor([[[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]])[None]
    batch = _loss_batch(y, torch.zeros(f, 2), torch.zeros(f, dtype=torch.bool))
    batch["x_padding_mask"][0, 0, 2 + 2] = True
    out = {"y_hat": y_hat, "pi": torch.zeros(1, 1), "y_hat_others": torch.zeros(1, 1, f, 2)}
    assert emp_loss(out, batch)["reg_loss"] > 0  # published: trains step 3 towards (0, 0)
    assert emp_loss(out, batch, mask_missing_focal=True)["reg_loss"] == 0


# --- optimiser and schedule -------------------------------------------------------------------------


def test_adamw_groups_decay_only_weights_of_linear_and_attention():
    model = EMP(EMPConfig(decoder="detr"))
    decay, no_decay = parameter_groups(model, 1e-4)
    assert decay["weight_decay"] == 1e-4 and no_decay["weight_decay"] == 0.0
    ids = [id(p) for g in (decay, no_decay) for p in g["params"]]
    assert len(ids) == len(set(ids)) == len(list(model.parameters()))
    names = {id(p): n for n, p in model.named_parameters()}
    decayed = {names[id(p)] for p in decay["params"]}
    assert "h_embed.0.attn.in_proj_weight" in decayed
    assert "h_embed.0.attn.out_proj.weight" in decayed
    assert "lane_embed.first_conv.0.weight" in decayed
    assert all(n.endswith("weight") for n in decayed)
    kept = {names[id(p)] for p in no_decay["params"]}
    for n in (
        "h_embed.0.norm1.weight",
        "lane_embed.first_conv.1.weight",
        "actor_type_embed",
        "lane_type_embed",
        "decoder.query_embed",
        "h_proj.bias",
        "h_embed.0.attn.in_proj_bias",
    ):
        assert n in kept, n
    opt = build_optimizer(EMP(EMPConfig()))
    assert isinstance(opt, torch.optim.AdamW) and opt.defaults["lr"] == 1e-3


def test_warmup_cosine_schedule_per_epoch():
    assert warmup_cosine_lr(0) == pytest.approx(1e-4)
    assert warmup_cosine_lr(9) == pytest.approx(1e-3)
    assert warmup_cosine_lr(10) == pytest.approx(1e-3)
    assert warmup_cosine_lr(35) == pytest.approx(1e-6 + 0.5 * (1e-3 - 1e-6))
    assert warmup_cosine_lr(59) == pytest.approx(1e-6 + 0.5 * (1e-3 - 1e-6) * (1 + math.cos(math.pi * 49 / 50)))
    assert warmup_cosine_lr(60) == pytest.approx(1e-6)
    lin = torch.nn.Linear(2, 2)
    opt = torch.optim.AdamW(lin.parameters(), lr=5.0)
    sched = warmup_cosine_scheduler(opt)
    seen = []
    for _ in range(60):
        seen.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert seen == pytest.approx([warmup_cosine_lr(e) for e in range(60)])


def test_a_few_training_steps_reduce_the_loss():
    """The whole thing learns: a small EMP overfits one fixed batch in a few AdamW steps."""
    torch.manual_seed(0)
    b = random_batch(4, 4, 5, 12, 9, seed=21)
    model = EMP(small_cfg("detr", drop_path=0.0))
    opt = build_optimizer(model, lr=3e-3)
    first = None
    for _ in range(25):
        loss = emp_loss(model(b), b)["loss"]
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 3.0)
        opt.step()
    assert loss.item() < 0.6 * first


@pytest.mark.parametrize("decoder", ["mlp", "detr"])
@pytest.mark.parametrize("bf16", [False, True])
def test_chunked_inference_equals_one_pass(decoder, bf16, monkeypatch):
    """fp32 CPU inference runs the temporal and lane encoders on agent / lane chunks of the production
    size (cache-sized blocks); the outputs must equal one pass over everything to float rounding, with
    batch padding, partly observed agents and a short last chunk (oneDNN may pick another kernel for few
    rows, so exact equality is not promised; on the real AV2 batch it is exact). Under bf16 autocast
    chunking is off: equal exactly."""
    import emp_model.cpu_kernels as kernels_module
    import emp_model.model as model_module

    batch = random_batch(8, 30, 70, 50, 12, seed=4)
    model = EMP(EMPConfig(decoder=decoder, history_steps=50, future_steps=12, autocast_bf16=bf16)).eval()
    agents = int((~batch["x_padding_mask"][:, :, :50].all(-1)).sum())
    lanes = int((~batch["lane_key_padding_mask"]).sum())
    assert agents * 50 > 2 * model_module.TEMPORAL_CHUNK_TOKENS  # several agent chunks
    assert lanes * 20 > 2 * kernels_module.LANE_CHUNK_POINTS  # several lane chunks
    with torch.inference_mode():
        chunked = model(batch)
        monkeypatch.setattr(model_module, "TEMPORAL_CHUNK_TOKENS", 10**9)
        monkeypatch.setattr(kernels_module, "LANE_CHUNK_POINTS", 10**9)
        whole = model(batch)
    for key in whole:
        if bf16:
            assert torch.equal(whole[key], chunked[key]), key
        else:
            torch.testing.assert_close(chunked[key], whole[key], rtol=0, atol=1e-5)
    assert all(torch.isfinite(v).all() for v in chunked.values())


def test_chunked_mlp_equals_linear_gelu_linear_forward_and_backward():
    """The training MLP's own chunked backward: outputs and input gradients as autograd's through
    nn.Linear -> GELU -> nn.Linear, weight and bias gradients to 1e-5 of their size (summed chunk by
    chunk), a short last chunk, and no input gradient when the input does not need one."""
    from emp_model.chunked_mlp import chunked_mlp

    torch.manual_seed(0)
    fc1, fc2 = torch.nn.Linear(24, 96), torch.nn.Linear(96, 24)
    x0 = torch.randn(5, 203, 24)
    grad_y = torch.randn(5, 203, 24)
    grads = []
    for chunked in (False, True):
        x = x0.clone().requires_grad_()
        for p in (*fc1.parameters(), *fc2.parameters()):
            p.grad = None
        if chunked:
            y = chunked_mlp(x, fc1.weight, fc1.bias, fc2.weight, fc2.bias, chunk=64)
        else:
            y = fc2(F.gelu(fc1(x)))
        y.backward(grad_y)
        grads.append((y.detach(), x.grad, [p.grad.clone() for p in (*fc1.parameters(), *fc2.parameters())]))
    (y_a, dx_a, dw_a), (y_b, dx_b, dw_b) = grads
    assert y_b.shape == (5, 203, 24)
    torch.testing.assert_close(y_b, y_a, rtol=0, atol=1e-6)
    torch.testing.assert_close(dx_b, dx_a, rtol=0, atol=1e-6)
    for a, b in zip(dw_a, dw_b, strict=True):
        assert (a - b).abs().max() <= 1e-5 * a.abs().max()
    frozen = chunked_mlp(x0, fc1.weight, fc1.bias, fc2.weight, fc2.bias, chunk=64)
    frozen.sum().backward()  # only the weights need gradients
    assert fc1.weight.grad is not None


@pytest.mark.parametrize("decoder", ["mlp", "detr"])
def test_residual_to_cv_decodes_offsets_from_constant_velocity(decoder):
    from emp_model.baseline import constant_velocity

    b = random_batch(4, 5, 6, 12, 9, seed=13, min_lanes=1)
    model = EMP(small_cfg(decoder, residual_to_cv=True)).eval()
    with torch.no_grad():
        for head in (model.decoder.loc, model.dense_predictor):  # zero offsets: the output is the prior
            head[-1].weight.zero_()
            head[-1].bias.zero_()
        out = model(b)
    cv = constant_velocity(b, num_modes=6, future_steps=9, speed_fallback=False)
    assert torch.allclose(out["y_hat"], cv["y_hat"], atol=1e-6)
    assert torch.allclose(out["y_hat_others"], cv["y_hat_others"], atol=1e-6)
    published = EMP(small_cfg(decoder)).eval()
    published.load_state_dict(model.state_dict())
    with torch.no_grad():
        assert published(b)["y_hat"].abs().max() < 1e-6  # the same weights without the prior: zeros
    # the prior needs no speed input (the exported graph has none): agents seen once stand still
    del b["x_velocity"]
    with torch.no_grad():
        assert torch.allclose(model(b)["y_hat_others"], cv["y_hat_others"], atol=1e-6)


@pytest.mark.parametrize("decoder", ["mlp", "detr"])
def test_scores_see_modes_scores_each_trajectory_without_steering_it(decoder):
    b = random_batch(4, 5, 6, 12, 9, seed=14, min_lanes=1)
    model = EMP(small_cfg(decoder, scores_see_modes=True)).eval()
    published = EMP(small_cfg(decoder)).eval()
    published.load_state_dict({k: v for k, v in model.state_dict().items() if "mode_shape" not in k})
    with torch.no_grad():
        before, before_published = model(b)["pi"], published(b)["pi"]
        for m in (model, published):  # move every mode's trajectory, nothing else
            m.decoder.loc[-1].bias.add_(torch.linspace(-3, 3, m.decoder.loc[-1].bias.numel()))
        after, after_published = model(b)["pi"], published(b)["pi"]
    assert (after - before).abs().max() > 1e-4  # the scores follow the trajectories they score ...
    assert torch.equal(after_published, before_published)  # ... which the published scores never see
    # the score's loss trains the scores only: no gradient reaches the trajectory head through them
    model.train()
    model(b)["pi"].sum().backward()
    assert all(p.grad is None or not p.grad.any() for p in model.decoder.loc.parameters())
    assert any(p.grad is not None and p.grad.any() for p in model.decoder.mode_shape.parameters())
