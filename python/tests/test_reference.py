"""Tests of gctnet_tools.reference against independent truth: the committed key list,
brute-force numpy computations, torch's own multi-head attention, and the
geometry of a noise-free synthetic scene."""

import copy
import io
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from gctnet_tools import REPO, reference
from gctnet_tools.reference import GCTNet, GCTNetConfig

KEY_LIST = REPO / "testdata" / "gctnet-state-dict.txt"


def parse_key_list(path):
    out = {}
    for line in path.read_text().splitlines():
        name, rest = line.split(" ", 1)
        shape, dtype = rest.rsplit(" ", 1)
        dims = tuple(int(d) for d in shape.strip("()").split(",") if d.strip())
        out[name] = (dims, dtype)
    return out


def randomised_model(seed=0, dtype=torch.float64):
    """A GCTNet with every tensor random (BN stats and gamma included), eval mode."""
    torch.manual_seed(seed)
    model = GCTNet()
    with torch.no_grad():
        for name, t in model.state_dict().items():
            if t.dtype == torch.int64:
                continue
            if name.endswith("running_var"):
                t.uniform_(0.5, 1.5)
            elif name.endswith(("running_mean", "bias")):
                t.normal_(0, 0.1)
            elif t.dim() == 1:  # BN/LN gains, gamma
                t.uniform_(0.5, 1.5)
            else:
                t.normal_(0, 1 / math.sqrt(t[0].numel()))
    return model.to(dtype).eval()


def random_input(b, n, seed=1, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(b, 1, n, 4, generator=g, dtype=torch.float64) - 0.5).to(dtype)


@pytest.fixture(scope="module")
def model64():
    return randomised_model()


def test_state_dict_matches_committed_key_list():
    expected = parse_key_list(KEY_LIST)
    assert len(expected) == 1088
    got = {
        k: (tuple(v.shape), str(v.dtype).replace("torch.", ""))
        for k, v in GCTNet().state_dict().items()
    }
    assert sorted(set(expected) - set(got)) == []
    assert sorted(set(got) - set(expected)) == []
    assert {k: got[k] for k in expected} == expected


def test_authors_checkpoint_loads_strict_and_reproduces(model64):
    sd = {
        k: v.float() if v.is_floating_point() else v
        for k, v in model64.state_dict().items()
    }
    buf = io.BytesIO()
    torch.save({"epoch": 3, "state_dict": sd, "best_acc": 0.5, "optimizer": {}}, buf)
    buf.seek(0)
    ckpt = torch.load(buf, weights_only=True, map_location="cpu")
    fresh = GCTNet()
    fresh.load_state_dict(ckpt["state_dict"], strict=True)
    fresh = fresh.double().eval()
    x = random_input(1, 128)
    rounded = copy.deepcopy(model64).float().double()
    with torch.no_grad():
        a, b = fresh(x), rounded(x)
    assert torch.equal(a.e_hat, b.e_hat)
    assert all(torch.equal(p, q) for p, q in zip(a.logits, b.logits))


def test_forward_shapes_and_dtypes(model64):
    b, n = 2, 300
    n1, n2 = n // 2, n // 4
    with torch.no_grad():
        out = model64(random_input(b, n))
    assert [tuple(t.shape) for t in out.logits] == [(b, n), (b, n), (b, n1), (b, n1)]
    assert tuple(out.e_hat.shape) == (b, 9)
    assert torch.allclose(out.e_hat.norm(dim=1), torch.ones(b, dtype=torch.float64))
    assert tuple(out.ed.shape) == (b, n)
    assert tuple(out.w2.shape) == (b, 2, n2)
    assert [tuple(t.shape) for t in out.keep] == [(b, n1), (b, n2)]
    assert [tuple(t.shape) for t in out.sample] == [
        (b, int(n * 0.2)),
        (b, int(n1 * 0.2)),
    ]
    assert all(t.dtype == torch.int64 for t in out.keep + out.sample)


def test_keep_and_sample_are_descending_top_indices(model64):
    trace = {}
    with torch.no_grad():
        model64(random_input(2, 200), trace=trace)
    for s in ("ds_0", "ds_1"):
        for idx_name, logit_name in (("keep", "w1"), ("sample", "w0")):
            idx, w = trace[f"{s}.{idx_name}"], trace[f"{s}.{logit_name}"]
            vals = torch.gather(w, 1, idx)
            assert (vals[:, :-1] >= vals[:, 1:]).all()
            # Nothing left out is larger than the smallest picked value.
            mask = torch.ones_like(w, dtype=torch.bool).scatter_(1, idx, False)
            assert (w[mask].view(w.shape[0], -1).max(1)[0] <= vals[:, -1]).all()


def test_ds1_input_is_kept_coordinates_and_squashed_logits(model64):
    trace = {}
    with torch.no_grad():
        model64(random_input(1, 200), trace=trace)
    keep = trace["ds_0.keep"][0]
    x1 = trace["ds_1.input"][0, 0]
    assert torch.equal(x1[:, :4], trace["x"][0, 0, keep])
    assert torch.equal(x1[:, 4], torch.relu(torch.tanh(trace["ds_0.w0"][0, keep])))
    assert torch.equal(x1[:, 5], torch.relu(torch.tanh(trace["ds_0.w1"][0, keep])))


def test_batch_elements_do_not_mix(model64):
    x = random_input(2, 256)
    with torch.no_grad():
        both = model64(x)
        single = [model64(x[i : i + 1]) for i in range(2)]
    for i in range(2):
        for lb, ls in zip(both.logits, single[i].logits):
            torch.testing.assert_close(lb[i : i + 1], ls[0:1], rtol=1e-9, atol=1e-9)
        assert torch.equal(both.keep[1][i], single[i].keep[1][0])
        e_b, e_s = both.e_hat[i], single[i].e_hat[0]
        assert min((e_b - e_s).abs().max(), (e_b + e_s).abs().max()) < 1e-9


def test_float32_agrees_with_float64_given_the_same_choices(model64):
    x = random_input(1, 256)
    trace64 = {}
    with torch.no_grad():
        out64 = model64(x, trace=trace64)
        forced = {k: v for k, v in trace64.items() if v.dtype == torch.int64}
        m32 = randomised_model(dtype=torch.float32)
        out32 = m32(x.float(), forced=forced)
    for a, b in zip(out32.logits, out64.logits):
        assert float((a.double() - b).abs().max() / b.abs().max()) < 1e-3


def test_forced_choices_reproduce_and_matter(model64):
    x = random_input(1, 200)
    trace = {}
    with torch.no_grad():
        ref = model64(x, trace=trace)
        forced = {k: trace[k] for k in ("ds_0.gc.knn", "ds_0.sample", "ds_0.keep")}
        again = model64(x, forced=forced)
        assert torch.equal(again.logits[3], ref.logits[3])
        # The (1,3) convs weigh neighbour positions differently: order matters.
        flipped = {"ds_0.gc.knn": trace["ds_0.gc.knn"].flip(-1)}
        other = model64(x, forced=flipped)
        assert not torch.allclose(other.logits[0], ref.logits[0])
        with pytest.raises(ValueError, match="ds_0.gc.knn"):
            model64(x, forced={"ds_0.gc.knn": trace["ds_0.gc.knn"][:, :, :5]})
        with pytest.raises(ValueError, match="ds_0.sample"):
            model64(x, forced={"ds_0.sample": trace["ds_0.sample"] + 1000})


def test_knn_matches_brute_force():
    g = torch.Generator().manual_seed(3)
    feat = torch.randn(2, 16, 60, generator=g, dtype=torch.float64)
    idx = reference.knn(feat, 9)
    f = feat.numpy()
    for b in range(2):
        d = ((f[b].T[:, None, :] - f[b].T[None, :, :]) ** 2).sum(-1)
        want = np.argsort(d, axis=1, kind="stable")[:, :9]
        assert np.array_equal(idx[b].numpy(), want)
    assert torch.equal(idx[:, :, 0], torch.arange(60).expand(2, 60))


def test_graph_feature_definition():
    g = torch.Generator().manual_seed(4)
    feat = torch.randn(2, 5, 20, 1, generator=g, dtype=torch.float64)
    idx = torch.randint(0, 20, (2, 20, 9), generator=g)
    gf = reference.graph_feature(feat, idx)
    assert tuple(gf.shape) == (2, 10, 20, 9)
    for b, i, j in [(0, 0, 0), (1, 7, 4), (1, 19, 8)]:
        fi = feat[b, :, i, 0]
        fj = feat[b, :, idx[b, i, j], 0]
        assert torch.equal(gf[b, :5, i, j], fi)
        assert torch.equal(gf[b, 5:, i, j], fi - fj)


def test_gcet_conv_reads_neighbour_triples(model64):
    conv = model64.ds_0.gc.conv[0]
    g = torch.Generator().manual_seed(5)
    x = torch.randn(1, 256, 4, 9, generator=g, dtype=torch.float64)
    y = conv(x)
    w = conv.weight[:, :, 0, :]  # [out, in, 3]
    want = torch.stack(
        [
            torch.einsum("oit,int->on", w, x[0, :, :, 3 * c : 3 * c + 3])
            for c in range(3)
        ],
        dim=-1,
    ) + conv.bias.view(-1, 1, 1)
    torch.testing.assert_close(y[0], want, rtol=1e-12, atol=1e-12)


def test_transformer_attention_matches_torch_multi_head_attention(model64):
    tf = model64.ds_0.gsg.transformer.attention
    g = torch.Generator().manual_seed(6)
    x = torch.randn(2, 30, 128, generator=g, dtype=torch.float64)
    y = torch.randn(2, 12, 128, generator=g, dtype=torch.float64)
    ours = tf.linear(tf.attention(x, y))
    att = tf.attention
    want, _ = F.multi_head_attention_forward(
        x.transpose(0, 1),
        y.transpose(0, 1),
        y.transpose(0, 1),
        128,
        4,
        in_proj_weight=None,
        in_proj_bias=torch.cat([att.proj_q.bias, att.proj_k.bias, att.proj_v.bias]),
        bias_k=None,
        bias_v=None,
        add_zero_attn=False,
        dropout_p=0.0,
        out_proj_weight=tf.linear.weight,
        out_proj_bias=tf.linear.bias,
        training=False,
        use_separate_proj_weight=True,
        q_proj_weight=att.proj_q.weight,
        k_proj_weight=att.proj_k.weight,
        v_proj_weight=att.proj_v.weight,
    )
    torch.testing.assert_close(ours, want.transpose(0, 1), rtol=1e-10, atol=1e-10)


def test_interaction_residual_is_value_source_and_gamma_gates_it(model64):
    inter = model64.ds_0.gc.intra1
    g = torch.Generator().manual_seed(7)
    n1, n2, n3 = (
        torch.randn(1, 128, 16, 1, generator=g, dtype=torch.float64) for _ in range(3)
    )
    with torch.no_grad():
        full = inter(n1, n2, n3)
        saved = inter.gamma.clone()
        inter.gamma.zero_()
        off = inter(n1, n2, n3)
        inter.gamma.copy_(saved)
    assert torch.equal(off, n3)
    q = inter.attq(n1)[0, :, :, 0]
    k = inter.attk(n2)[0, :, :, 0]
    v = inter.attv(n3)[0, :, :, 0]
    a = torch.softmax(q.T @ k, dim=-1)
    want = n3 + saved * inter.conv((v @ a.T).view(1, 128, 16, 1))
    torch.testing.assert_close(full, want, rtol=1e-12, atol=1e-12)


def test_instance_norm_eps_per_spec(model64):
    gc = model64.ds_0.gc
    assert gc.mlp1.left[1].eps == 1e-5 and gc.conv_group1[0].eps == 1e-3
    gsg = model64.ds_0.gsg
    assert gsg.conv1[0].eps == 1e-3 and gsg.conv3[1].eps == 1e-3
    assert gsg.transformer.output.norm.eps == 1e-5


def clean_scene(n, seed):
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(-1, 1, (n, 2)) * 4, rng.uniform(4, 8, n)])
    ang = 0.2
    rot = np.array(
        [[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]]
    )
    t = np.array([1.0, 0.2, 0.1])
    cam2 = pts @ rot.T + t
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    e = tx @ rot
    x = np.column_stack([pts[:, :2] / pts[:, 2:], cam2[:, :2] / cam2[:, 2:]])
    return torch.from_numpy(x), torch.from_numpy((e / np.linalg.norm(e)).reshape(9))


def test_eight_point_recovers_true_essential_matrix():
    x, e_true = clean_scene(50, 8)
    w2 = torch.zeros(1, 2, 50, dtype=torch.float64)
    e = reference.weighted_eight_point(x.view(1, 1, 50, 4), w2)[0]
    assert min((e - e_true).abs().max(), (e + e_true).abs().max()) < 1e-8
    ed = reference.symmetric_epipolar_distance(x[None, :, :2], x[None, :, 2:], e[None])
    assert float(ed.max()) < 1e-15


def test_eight_point_weights_select_points():
    x, e_true = clean_scene(40, 9)
    noisy = x.clone()
    noisy[20:, 2:] = torch.rand(20, 2, dtype=torch.float64)  # 20 outliers
    w2 = torch.zeros(1, 2, 40, dtype=torch.float64)
    w2[0, 0, 20:] = -60.0  # sigmoid(-60) ~ 1e-26: outliers switched off
    e = reference.weighted_eight_point(noisy.view(1, 40, 4), w2)[0]
    assert min((e - e_true).abs().max(), (e + e_true).abs().max()) < 1e-6


def test_symmetric_epipolar_distance_formula():
    g = torch.Generator().manual_seed(10)
    e = torch.randn(1, 9, generator=g, dtype=torch.float64)
    x1 = torch.randn(1, 5, 2, generator=g, dtype=torch.float64)
    x2 = torch.randn(1, 5, 2, generator=g, dtype=torch.float64)
    ed = reference.symmetric_epipolar_distance(x1, x2, e)
    m = e.view(3, 3).numpy()
    for i in range(5):
        p1 = np.array([*x1[0, i].tolist(), 1.0])
        p2 = np.array([*x2[0, i].tolist(), 1.0])
        a, b = m @ p1, m.T @ p2
        want = (p2 @ m @ p1) ** 2 * (
            1 / (a[0] ** 2 + a[1] ** 2) + 1 / (b[0] ** 2 + b[1] ** 2)
        )
        assert abs(float(ed[0, i]) - want) <= 1e-12 * max(1.0, abs(want))


def test_differentiable_through_both_stages_and_eigh():
    model = randomised_model(dtype=torch.float32).train()
    x = random_input(2, 256, dtype=torch.float32)
    out = model(x)
    loss = (
        sum(l.square().mean() for l in out.logits)
        + out.e_hat[:, 0].sum()
        + out.ed.mean()
    )
    loss.backward()
    for name in ("ds_0.conv.0.weight", "ds_1.gsg.conv2.2.weight", "linear.weight"):
        grad = dict(model.named_parameters())[name].grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0


def test_config_round_trip_and_validation():
    cfg = GCTNetConfig()
    assert GCTNetConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.to_dict()["channels"] == 128 and cfg.to_dict()["gcgt_clusters"] == 512
    with pytest.raises(ValueError, match="k must be 9"):
        GCTNet(GCTNetConfig(k=8))
    with pytest.raises(ValueError, match="unknown"):
        GCTNetConfig.from_dict({"chanels": 3})


def test_bad_inputs_raise_clear_errors(model64):
    with pytest.raises(ValueError, match=r"\[B,1,N,4\]"):
        model64(torch.zeros(1, 200, 4, dtype=torch.float64))
    with pytest.raises(ValueError, match="fewer than k"):
        model64(random_input(1, 16))
