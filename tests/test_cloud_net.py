"""The cloud's encoders and heads (services/learn/cloud_net.py): shapes, the exact Δℓ = 0 fallback at
init, σ and ρ in (0, 1), export/load, gradients into the residual head, seeded init, eq. 6 in torch."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cloud_server.context import channel_names
from cloud_server.events import balanced_bce as np_balanced_bce
from cloud_server.events import class_weights
from services.learn.cloud_net import (FORMAT, CloudNet, CloudNetConfig, balanced_bce, cloud_logits, count,
                                      export_npz, load_info, load_npz)
from services.learn.local_net import masked_logits
from services.mapf.controller import select_actions

torch.set_num_threads(1)


def _inputs(b=64, cfg=CloudNetConfig(), seed=0, scale=3.0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(b, cfg.in_channels, cfg.crop, cfg.crop, generator=g)
    logits = scale * torch.randn(b, 5, generator=g)
    return x, logits


def _masks(b, seed=0):
    rng = np.random.default_rng(seed)
    m = rng.random((b, 5)) < 0.7
    m[:, 0] = True  # stay is always legal
    return m


def test_config_follows_the_context_channels():
    names = channel_names(3)
    cfg = CloudNetConfig.for_channels(names)
    assert cfg == CloudNetConfig()  # the defaults are the ContextBuilder layout (C = 10, k = 7)
    assert cfg.in_channels == 10
    assert [names[i] for i in cfg.relief_channels] == [n for n in names if n.startswith(("others_", "self_"))]
    cfg5 = CloudNetConfig.for_channels(channel_names(5), crop=9)
    assert cfg5.in_channels == 14 and len(cfg5.relief_channels) == 11
    with pytest.raises(ValueError):
        CloudNetConfig(crop=4).validate()
    with pytest.raises(ValueError):
        CloudNetConfig(relief_channels=(3, 10)).validate()


@pytest.mark.parametrize("cfg", [CloudNetConfig(), CloudNetConfig.for_channels(channel_names(5), crop=9),
                                 CloudNetConfig(relief_channels=(0, 4, 7))])  # non-contiguous: gather
def test_shapes(cfg):
    net = CloudNet(cfg)
    x, logits = _inputs(17, cfg)
    out = net(x, logits)
    assert out.delta.shape == (17, 5) and out.value.shape == (17,)
    for t in (out.relief, out.risk, out.relief_logits, out.risk_logits):
        assert t.shape == (17, 4)
    with pytest.raises(ValueError):
        net(x[:, :-1], logits)
    with pytest.raises(ValueError):
        net(x, logits[:, :4])


def test_size_is_small():
    params, macs = count(CloudNet())
    assert params == sum(p.numel() for p in CloudNet().parameters()) < 300_000
    assert (params, macs) == (89_302, 493_160)  # the numbers docs/cloud_policy.md states


def test_residual_is_exactly_zero_at_init_and_actions_equal_local():
    torch.manual_seed(11)
    net = CloudNet()
    b = 256
    x, local = _inputs(b, seed=1, scale=5.0)
    with torch.no_grad():
        out = net(x, local)
    assert torch.count_nonzero(out.delta) == 0
    cloud = cloud_logits(local, out.delta)
    assert torch.equal(cloud, local)
    mask = _masks(b)
    mt = torch.from_numpy(mask)
    assert torch.equal(torch.softmax(masked_logits(cloud, mt), 1), torch.softmax(masked_logits(local, mt), 1))
    u = np.random.default_rng(5).random(b)
    ln, cn = local.numpy(), cloud.numpy()
    np.testing.assert_array_equal(select_actions(cn, mask, sample=True, uniforms=u),
                                  select_actions(ln, mask, sample=True, uniforms=u))
    np.testing.assert_array_equal(select_actions(cn, mask), select_actions(ln, mask))


def test_zero_residual_on_a_real_fused_context():
    """On ContextBuilder's own crops and mirrored logits: Δℓ = 0, so the edge's actions are local-gru's."""
    from tests.helpers import random_cloud_context

    grid, mirror, view, ctx, rng = random_cloud_context()
    net = CloudNet(CloudNetConfig.for_channels(ctx.channels, crop=ctx.x.shape[-1]))
    with torch.no_grad():
        out = net(ctx.tensor(), torch.from_numpy(ctx.logits))
    assert torch.count_nonzero(out.delta) == 0
    cloud = cloud_logits(torch.from_numpy(ctx.logits), out.delta).numpy()
    np.testing.assert_array_equal(cloud, ctx.logits)
    u = rng.random(len(ctx.agents))
    np.testing.assert_array_equal(select_actions(cloud, ctx.mask, sample=True, uniforms=u),
                                  select_actions(ctx.logits, ctx.mask, sample=True, uniforms=u))


def test_relief_and_risk_in_open_unit_interval():
    torch.manual_seed(2)
    net = CloudNet()
    x, logits = _inputs(128, seed=3)
    with torch.no_grad():
        out = net(x * 10.0, logits)
    for t in (out.relief, out.risk):
        assert torch.all(t > 0) and torch.all(t < 1)
    torch.testing.assert_close(out.risk, torch.sigmoid(out.risk_logits), rtol=0, atol=0)


def test_export_load_round_trip(tmp_path):
    torch.manual_seed(4)
    cfg = CloudNetConfig.for_channels(channel_names(4), crop=7)
    net = CloudNet(cfg)
    with torch.no_grad():  # a trained-looking residual head, so the round trip covers it too
        net.actor2.weight.normal_(0, 0.1)
        net.actor2.bias.normal_(0, 0.1)
    path = tmp_path / "cloud.npz"
    export_npz(net, str(path), meta={"seed": 4, "command": "test"})
    info = load_info(str(path))
    assert info["format"] == FORMAT == "cdc-cloud-net/1" and info["meta"]["seed"] == 4
    back = load_npz(str(path))
    assert back.cfg == cfg
    x, logits = _inputs(40, cfg, seed=9)
    with torch.no_grad():
        a, b = net(x, logits), back(x, logits)
    for ta, tb in zip(a, b):
        assert torch.equal(ta, tb)
    # a file of another format is refused
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k != "__info__"}
    bad = tmp_path / "bad.npz"
    np.savez(bad, __info__=np.array(json.dumps({**info, "format": "cdc-local-gru/1"})), **arrays)
    with pytest.raises(ValueError, match="format"):
        load_npz(str(bad))


def test_gradients_reach_the_residual_head():
    torch.manual_seed(6)
    net = CloudNet()
    x, local = _inputs(32, seed=2)
    target = torch.randint(0, 5, (32,))
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    out = net(x, local)
    loss = torch.nn.functional.cross_entropy(cloud_logits(local, out.delta), target)
    loss = loss + out.value.pow(2).mean() + out.risk.mean() + out.relief.mean()
    loss.backward()
    assert net.actor2.weight.grad.abs().sum() > 0 and net.actor2.bias.grad.abs().sum() > 0
    for name in ("enc2.fc.weight", "enc3.fc.weight", "relief_head.weight", "risk_head.weight", "value_head.weight"):
        assert dict(net.named_parameters())[name].grad.abs().sum() > 0, name
    opt.step()
    with torch.no_grad():
        assert torch.count_nonzero(net(x, local).delta) > 0


def test_separate_trunks_separate_gradients():
    """The risk loss moves Enc-3 only; the actor's loss never reaches Enc-2 or Enc-3."""
    net = CloudNet()
    x, local = _inputs(16, seed=4)
    out = net(x, local)
    out.risk_logits.sum().backward()
    assert all(p.grad is None for n, p in net.named_parameters() if not n.startswith(("enc3", "risk_head")))
    net.zero_grad(set_to_none=True)
    out = net(x, local)
    (out.delta.sum() + out.value.sum()).backward()
    assert all(p.grad is None for n, p in net.named_parameters() if n.startswith(("enc2", "enc3", "relief", "risk")))


def test_deterministic_init_for_a_seed():
    torch.manual_seed(123)
    a = CloudNet()
    torch.manual_seed(123)
    b = CloudNet()
    torch.manual_seed(124)
    c = CloudNet()
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_logits_enter_shift_invariantly():
    """Only logit differences enter (centred): adding a constant to ℓ_local changes no output."""
    net = CloudNet()
    with torch.no_grad():
        net.actor2.weight.normal_(0, 0.1)
    x, local = _inputs(8, seed=7)
    with torch.no_grad():
        a, b = net(x, local), net(x, local + 7.0)
    for ta, tb in zip(a, b):
        torch.testing.assert_close(ta, tb, rtol=1e-5, atol=1e-5)


def test_balanced_bce_equals_the_numpy_eq6():
    rng = np.random.default_rng(0)
    y = np.where(rng.random((200, 4)) < [0.05, 0.02, 0.3, 0.5], rng.random((200, 4)), 0.0)
    z = rng.normal(0, 2, (200, 4))
    pw, alpha = class_weights(y)
    got = balanced_bce(torch.from_numpy(z), torch.from_numpy(y), pw, alpha).item()
    assert got == pytest.approx(np_balanced_bce(z, y, pw, alpha), rel=1e-12)
