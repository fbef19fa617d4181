"""Shapes and structure of every block of the model (spec §§1-5), and each policy's preset (spec §7)."""

import pytest
import torch

from stamp_ms.errors import StampError
from stamp_ms.models import make_config, make_policy
from stamp_ms.models.action_prior import ActionPrior
from stamp_ms.models.consistency_fm import FlowNoise
from stamp_ms.models.gated_fusion import GatedFusion
from stamp_ms.models.memory_pyramid import MemoryPyramid
from stamp_ms.models.obs_encoder import FrameEncoder
from stamp_ms.models.unet1d import ConditionalUnet1D


def tiny(policy, **kw):
    return make_config(policy, "tiny", **{"num_points": 32, **kw})


def fake_window(cfg, B=3):
    T = cfg.obs_horizon
    return {
        "point_cloud": torch.randn(B, T, cfg.num_points, 3),
        "agent_pos": torch.randn(B, T, cfg.state_dim),
        "timesteps": torch.arange(T).repeat(B, 1) + 5,
        "past_actions": torch.randn(B, cfg.past_actions, cfg.action_dim),
        "past_action_mask": torch.ones(B, cfg.past_actions, dtype=torch.bool),
        "actions": torch.rand(B, cfg.action_horizon, cfg.action_dim) * 2 - 1,
    }


def test_frame_encoder_shapes_and_absolute_time():
    cfg = make_config("stamp", "tiny")
    enc = FrameEncoder(cfg)
    pts, st = torch.randn(6, 50, 3), torch.randn(6, cfg.state_dim)
    out = enc(pts, st, torch.arange(6))
    assert out.shape == (6, cfg.token_dim)
    # the token depends on the absolute step, and only on it
    assert not torch.allclose(enc(pts, st, torch.arange(6) + 1), out)
    assert torch.allclose(enc(pts[2:3], st[2:3], torch.tensor([2])), out[2:3], atol=1e-6)
    # permutation of points does not change the token (max-pool)
    assert torch.allclose(enc(pts[:, torch.randperm(50)], st, torch.arange(6)), out, atol=1e-5)


@pytest.mark.parametrize("variant", ["algorithm1", "window3"])
def test_pyramid_lengths_and_readout_order(variant):
    cfg = make_config("stamp", "tiny", pyramid_variant=variant)
    pyr = MemoryPyramid(cfg)
    hist = torch.randn(2, 7, cfg.token_dim)
    banks = pyr(hist)
    assert [b.shape[1] for b in banks] == [7, 5, 3, 1]
    reads = MemoryPyramid.readout(banks)
    assert len(reads) == 4 and torch.equal(reads[0], hist[:, -1])  # r^(0) is o_{t-1}
    assert all(torch.equal(r, b[:, -1]) for r, b in zip(reads, banks, strict=True))
    # element i of level l+1 depends only on elements i..i+2 of level l
    hist2 = hist.clone()
    hist2[:, 0] += torch.randn_like(hist2[:, 0])  # not a constant: LayerNorm would remove that
    banks2 = pyr(hist2)
    assert torch.allclose(banks2[1][:, 1:], banks[1][:, 1:]) and not torch.allclose(banks2[1][:, 0], banks[1][:, 0])
    for L0, lengths in [(3, [3, 1]), (5, [5, 3, 1])]:
        c = make_config("stamp", "tiny", obs_horizon=L0 + 1, pyramid_variant=variant)
        assert [b.shape[1] for b in MemoryPyramid(c)(torch.randn(1, L0, c.token_dim))] == lengths


def test_gates_lie_in_unit_interval_and_gating_off_is_plain_readout():
    torch.manual_seed(0)
    fusion = GatedFusion(16, 3, 32, use_gating=True)
    o, reads = torch.randn(4, 16) * 5, [torch.randn(4, 16) * 5 for _ in range(3)]
    assert fusion(o, reads).shape == (4, 32)
    g = torch.stack(fusion.last_gates)
    assert g.min() > 0 and g.max() < 1
    off = GatedFusion(16, 3, 32, use_gating=False)
    expected = off.proj(torch.cat([o, *reads], dim=-1))
    assert torch.equal(off(o, reads), expected)


def test_action_prior_and_unet_shapes():
    prior = ActionPrior(4, 64)
    assert prior(torch.randn(5, 4, 4)).shape == (5, 64)
    unet = ConditionalUnet1D(4, 256, (32, 64, 128))
    assert unet(torch.randn(5, 4, 4), torch.rand(5) * 99, torch.randn(5, 256)).shape == (5, 4, 4)
    big = ConditionalUnet1D(4, 256, (512, 1024, 2048))
    assert 250e6 < sum(p.numel() for p in big.parameters()) < 260e6  # "about 255M", as DP3 / FlowPolicy


@pytest.mark.parametrize("policy", ["stamp", "flowpolicy", "dp3"])
def test_every_policy_has_one_interface(policy):
    cfg = tiny(policy)
    p = make_policy(cfg)
    b = fake_window(cfg)
    loss, logs = p.compute_loss(b, teacher=make_policy(cfg) if cfg.teacher in ("eval-ema", "ema") else None)
    loss.backward()
    assert torch.isfinite(loss) and "loss" in logs
    a = p.predict_action(b)
    assert a.shape == (3, cfg.action_horizon - cfg.horizon_past, cfg.action_dim)  # from a_t on
    assert p.nfe == (10 if policy == "dp3" else 1)
    assert cfg.obs_horizon == (8 if policy == "stamp" else 2)


def test_presets_are_each_policys_own_protocol():
    """Spec §7 / DP3's dp3.yaml and metaworld_*.yaml / FlowPolicy's flowpolicy.py (docs/baselines.md)."""
    stamp, fp, dp3 = (make_config(p) for p in ("stamp", "flowpolicy", "dp3"))
    assert (stamp.action_horizon, stamp.horizon_past, stamp.n_action_steps, stamp.num_points) == (4, 0, 3, 1024)
    # teacher, Δt and inpainting: the diagnosis study's rules (issue #23, docs/results/stamp-diagnosis.md)
    assert (stamp.teacher, stamp.cfm_delta_t, stamp.inpaint_prob, stamp.fuse_frame, stamp.time_index) == ("online", 0.1, 0.0, True, "absolute")
    assert (fp.cfm_delta_t, fp.cfm_segments) == (0.01, 2)  # FlowPolicy's own delta, whatever STAMP's default
    assert (stamp.condition, stamp.cfm_segment_weights) == ("memory", ())
    for base in (fp, dp3):  # horizon 4 = a_{t-1} .. a_{t+2}, n_obs_steps 2, executes action_pred[:, 1:4]
        assert (base.obs_horizon, base.action_horizon, base.horizon_past, base.n_action_steps) == (2, 4, 1, 3)
        assert (base.num_points, base.fuse_frame, base.past_actions, base.inpaint_prob, base.condition) == (512, False, 0, 0.0, "concat")
        assert not (base.time_embedding or base.use_pyramid or base.use_gating or base.use_action_prior)
    assert (fp.generator, fp.teacher, fp.inference_steps) == ("cfm", "online", 1)
    assert (dp3.generator, dp3.inference_steps, dp3.ddim_train_steps) == ("ddim", 10, 100)
    with pytest.raises(StampError, match="n_action_steps"):
        make_config("dp3", n_action_steps=4)  # only a_t .. a_{t+2} lie ahead


@pytest.mark.parametrize("policy", ["flowpolicy", "dp3"])
def test_baseline_condition_is_the_two_frames_features_concatenated(policy):
    """DP3Encoder / FlowPolicyEncoder: cat([pointnet 64-d, state MLP 64-d]) per frame, 2 frames -> 256-d, no fuse layer."""
    torch.manual_seed(0)
    cfg = tiny(policy)
    p = make_policy(cfg)
    b = fake_window(cfg)
    assert not any(k.startswith("encoder.fuse") for k in p.state_dict())
    points = p.point_norm.normalize(b["point_cloud"].flatten(0, 1))
    state = p.state_norm.normalize(b["agent_pos"].flatten(0, 1))
    want = torch.cat([p.encoder.points(points), p.encoder.state(state)], dim=-1).view(3, -1)
    assert want.shape == (3, 256)
    torch.testing.assert_close(p.condition(b), want)


def test_flowpolicy_loss_is_flowpolicys_compute_loss():
    """FlowPolicy's compute_loss, written out: both branches are the online network with gradient, nothing inpainted.
    Flow times avoid the segment ends, where FlowPolicy's boundary rule and spec §6's differ (docs/baselines.md)."""
    torch.manual_seed(0)
    cfg = tiny("flowpolicy")
    p = make_policy(cfg)
    b = fake_window(cfg, B=6)
    noise = p.draw_noise(6, torch.Generator().manual_seed(0))
    assert not noise.reveal.any()
    noise = FlowNoise(noise.a0, torch.tensor([0.05, 0.2, 0.4, 0.55, 0.7, 0.9]), noise.reveal)
    p.zero_grad()
    p.compute_loss(b, noise)[0].backward()
    ours = {n: q.grad.clone() for n, q in p.named_parameters()}

    p.zero_grad()
    a1, a0, cond = p.action_norm.normalize(b["actions"]), noise.a0, p.condition(b)
    t = noise.u * (1 - cfg.cfm_eps) + cfg.cfm_eps
    r = (t + cfg.cfm_delta_t).clamp(max=1.0)
    s = torch.where(t <= 0.5, 0.5, 1.0)[:, None, None]
    tt, rr = t[:, None, None], r[:, None, None]
    xt, xr = tt * a1 + (1 - tt) * a0, rr * a1 + (1 - rr) * a0
    vt, vr = p.unet(xt, t * 99, cond), p.unet(xr, r * 99, cond)
    ft, fr = xt + (s - tt) * vt, xr + (s - rr) * vr
    loss = ((ft - fr) ** 2).mean((1, 2)) + cfg.cfm_alpha * ((vt - vr) ** 2).mean((1, 2))
    loss.mean().backward()
    for n, q in p.named_parameters():
        torch.testing.assert_close(ours[n], q.grad, rtol=1e-4, atol=1e-8, msg=n)


def test_segment_weights_scale_each_samples_consistency_term_by_its_segment():
    """Eq. 15's lambda^i: the weight of the segment that t lies in multiplies that sample's consistency term; uniform
    weights are today's loss."""
    from dataclasses import replace

    from stamp_ms.models.consistency_fm import cfm_loss

    torch.manual_seed(0)
    cfg = tiny("stamp", inpaint_prob=0.0, teacher="stopgrad")
    p = make_policy(cfg)
    b = fake_window(cfg, B=4)
    cond = p.condition(b)
    a1 = p.action_norm.normalize(b["actions"])
    noise = p.draw_noise(4, torch.Generator().manual_seed(0))
    noise = FlowNoise(noise.a0, torch.tensor([0.1, 0.3, 0.6, 0.8]), noise.reveal)  # segments 1, 1, 2, 2
    loss_of = lambda c, sl=slice(None): cfm_loss(c, a1[sl], noise.slice(sl), p.velocity(cond[sl]), p.velocity(cond[sl].detach()))[1]
    uniform = loss_of(cfg)
    assert loss_of(replace(cfg, cfm_segment_weights=(1.0, 1.0))) == uniform
    weighted = loss_of(replace(cfg, cfm_segment_weights=(3.0, 0.0)))
    first = loss_of(cfg, slice(0, 2))  # the first segment's two samples alone
    assert weighted["loss_consistency"] == pytest.approx(3.0 * first["loss_consistency"] / 2, rel=1e-5)
    assert weighted["loss_velocity"] == uniform["loss_velocity"]  # eq. 15 weights the consistency term only


def test_inpainting_reveals_a_prefix_and_the_loss_ignores_it():
    """Spec §6: with probability p a sample reveals a prefix of 1..H-1 steps, set to the data in x_t and x_r, and
    the loss is the mean over the hidden steps only (off by default since issue #23; golden "stamp-spec" covers it
    through the Trainer)."""
    from stamp_ms.models.consistency_fm import cfm_loss, segment_end

    H = tiny("stamp").action_horizon
    share = FlowNoise.sample(tiny("stamp", inpaint_prob=0.25), 4000, torch.Generator().manual_seed(0)).reveal.any(1)
    assert abs(share.float().mean().item() - 0.25) < 0.03
    assert not FlowNoise.sample(tiny("stamp"), 64, torch.Generator().manual_seed(0)).reveal.any()  # the default: none
    cfg = tiny("stamp", inpaint_prob=1.0, teacher="stopgrad")
    noise = FlowNoise.sample(cfg, 64, torch.Generator().manual_seed(0))
    length = noise.reveal.sum(1)
    assert bool((length >= 1).all() and (length <= H - 1).all()) and len(set(length.tolist())) == H - 1
    assert torch.equal(noise.reveal, torch.arange(H)[None, :] < length[:, None])  # a prefix
    a1 = torch.rand(64, H, cfg.action_dim)
    seen = {}
    def student(x, t):  # its velocity is 0 on the hidden steps and wrong on the revealed ones
        seen["x_t"] = x
        return torch.where(noise.reveal[..., None], torch.full_like(x, 50.0), torch.zeros_like(x))
    def teacher(x, r):
        seen["x_r"] = x
        return torch.zeros_like(x)
    loss, _ = cfm_loss(cfg, a1, noise, student, teacher)
    for x in ("x_t", "x_r"):
        assert torch.equal(seen[x][noise.reveal], a1[noise.reveal]), x  # the revealed steps are the data
    # both velocities 0 on the hidden steps: f_t = x_t, f_r = x_r (or the true point at the segment end)
    t = cfg.cfm_eps + (1 - cfg.cfm_eps) * noise.u
    r, s_end = (t + cfg.cfm_delta_t).clamp(max=1.0), segment_end(t, cfg.cfm_segments)
    f_r = torch.where((r >= s_end)[:, None, None], s_end[:, None, None] * a1 + (1 - s_end[:, None, None]) * noise.a0, seen["x_r"])
    hidden = ~noise.reveal
    expected = torch.stack([((seen["x_t"][b] - f_r[b])[hidden[b]] ** 2).mean() for b in range(64)]).mean()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)


def test_window_relative_time_index_ignores_where_the_window_sits():
    torch.manual_seed(0)
    b = fake_window(tiny("stamp"))
    shifted = {**b, "timesteps": b["timesteps"] + 40}
    for index, same in (("absolute", False), ("window", True)):
        torch.manual_seed(0)
        p = make_policy(tiny("stamp", time_index=index))
        assert torch.allclose(p.condition(b), p.condition(shifted)) == same, index
    with pytest.raises(StampError, match="time_index"):
        tiny("stamp", time_index="episode")


def test_bf16_autocast_keeps_the_generator_output_and_the_loss_in_fp32():
    torch.manual_seed(0)
    cfg = tiny("stamp", teacher="stopgrad")
    p = make_policy(cfg)
    b = fake_window(cfg)
    noise = p.draw_noise(3, torch.Generator().manual_seed(0))
    full = p.compute_loss(b, noise)[0]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert p.unet(torch.randn(3, 4, 4), torch.rand(3), torch.randn(3, cfg.cond_dim)).dtype == torch.float32
        half = p.compute_loss(b, noise)[0]
    assert half.dtype == torch.float32
    torch.testing.assert_close(half, full, rtol=0.1, atol=0)


@pytest.mark.parametrize("switch", ["use_pyramid", "use_gating", "use_action_prior"])
def test_ablation_switches_build_and_run(switch):
    cfg = tiny("stamp", **{switch: False})
    p = make_policy(cfg)
    assert p.predict_action(fake_window(cfg)).shape == (3, 4, 4)
    if switch == "use_action_prior":
        assert p.prior is None


def test_causality_future_frames_do_not_change_the_prediction():
    """With frames shared across windows, the window at step t must ignore frames after t."""
    torch.manual_seed(0)
    cfg = tiny("stamp")
    p = make_policy(cfg).eval()
    F, N = 20, 32
    frames = {"frame_point_cloud": torch.randn(F, N, 3), "frame_agent_pos": torch.randn(F, cfg.state_dim),
              "frame_timesteps": torch.arange(F)}
    t = torch.arange(7, F)  # windows at steps 7..19
    index = t[:, None] - 7 + torch.arange(8)[None, :]
    batch = {**frames, "frame_index": index, "past_actions": torch.zeros(len(t), 4, 4),
             "past_action_mask": torch.zeros(len(t), 4, dtype=torch.bool)}
    cond = p.condition(batch)
    changed = dict(batch)
    changed["frame_point_cloud"] = batch["frame_point_cloud"].clone()
    changed["frame_point_cloud"][12:] += 3.0  # frames at steps >= 12 change
    cond2 = p.condition(changed)
    assert torch.equal(cond2[: 12 - 7], cond[: 12 - 7])  # windows ending before step 12: identical
    assert not torch.allclose(cond2[12 - 7:], cond[12 - 7:])


def test_bad_configs_fail_early_with_clear_messages():
    with pytest.raises(StampError, match="unknown policy"):
        make_config("diffuser9000")
    with pytest.raises(StampError, match="odd history"):
        make_config("stamp", "tiny", obs_horizon=5)  # L_0 = 4
    with pytest.raises(StampError, match="odd history"):
        make_config("stamp", "tiny", obs_horizon=2)  # L_0 = 1
    with pytest.raises(StampError, match="unknown preset"):
        make_config("stamp", "huge")
    with pytest.raises(StampError, match="teacher"):
        make_config("stamp", "tiny", teacher="oracle")


def test_single_key_block_equals_multihead_attention_with_its_value_and_output_maps():
    """Algorithm 1's blocks attend over one context token: the map is out(value(LN(context))) + residual."""
    from stamp_ms.models.memory_pyramid import CrossAttentionBlock

    torch.manual_seed(0)
    single, multi = CrossAttentionBlock(32, 4, context_len=1), CrossAttentionBlock(32, 4, context_len=3)
    with torch.no_grad():  # give the multi-head block the same value/output maps and the same norms/MLP
        multi.attn.in_proj_weight[64:] = single.value.weight
        multi.attn.in_proj_bias[64:] = single.value.bias
        multi.attn.out_proj.weight.copy_(single.out.weight)
        multi.attn.out_proj.bias.copy_(single.out.bias)
        multi.norm_kv.load_state_dict(single.norm_kv.state_dict())
        multi.norm_mlp.load_state_dict(single.norm_mlp.state_dict())
        multi.mlp.load_state_dict(single.mlp.state_dict())
    q, c = torch.randn(8, 1, 32), torch.randn(8, 1, 32)
    torch.testing.assert_close(single(q, c), multi(q, c), rtol=1e-5, atol=1e-6)
    # every parameter of the single-key block gets a gradient (DDP requires it)
    single(q, c).sum().backward()
    assert all(p.grad is not None for p in single.parameters())
