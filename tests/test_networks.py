"""Tests of the observation encoders (networks/): STAR encoder, config, graph conv, plots."""

from __future__ import annotations

import functools
import math
import re

import pytest
import torch

from navistar.training import TrainConfig
from networks import (
    EncoderConfig,
    MlpEncoder,
    SrnnEncoder,
    StarEncoder,
    build_encoder,
    plot_attention_maps,
)
from networks.config import MlpConfig, SrnnConfig, StarConfig
from networks.star import ChebGraphConv, chebyshev_terms, gaussian_adjacency, scaled_laplacian
from runtime.config import ConfigError

T, M = 4, 6  # history length, agents (robot + 5 humans)


def make_batch(B: int = 5, T: int = T, M: int = M, p_visible: float = 0.6, seed: int = 0):
    """A random observation batch laid out like crowd_env.observation (masked entries zero)."""
    g = torch.Generator().manual_seed(seed)
    agents = torch.randn(B, T, M, 5, generator=g) * 2.0
    visible = torch.rand(B, T, M, generator=g) < p_visible
    visible[:, :, 0] = True
    visible[0, :, 2] = False  # a human never seen in sample 0
    visible[1, :-1] = False  # sample 1: right after reset, only the newest step observed
    agents = agents * visible[..., None]
    robot = torch.randn(B, 8, generator=g)
    return agents, visible.to(torch.int8), robot


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One intra-op thread: these tiny batches gain nothing from more, and the CI box is shared."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@functools.cache
def _cached_star(preset: str, changes: tuple) -> StarEncoder:
    torch.manual_seed(0)
    enc = build_encoder(EncoderConfig.preset(preset, **dict(changes)), T, M)
    assert isinstance(enc, StarEncoder)
    return enc


def star(preset: str = "small", **changes) -> StarEncoder:
    """A seeded encoder in eval mode with cleared gradients (built once per configuration)."""
    enc = _cached_star(preset, tuple(sorted(changes.items())))
    enc.zero_grad(set_to_none=True)
    return enc.eval()


def randomise_masked(agents: torch.Tensor, visible: torch.Tensor, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(agents.shape, generator=g) * 50.0
    return torch.where(visible[..., None].bool(), agents, noise)


# --------------------------------------------------------------------------- shapes
@pytest.mark.parametrize("preset", ["small", "paper"])
def test_star_output_shape(preset):
    enc = star(preset)
    agents, visible, robot = make_batch()
    out = enc(agents, visible, robot)
    assert out.shape == (5, enc.feature_dim)
    assert enc.feature_dim == EncoderConfig.preset(preset).star.d_model
    assert torch.isfinite(out).all()


def test_mlp_kind_and_shape():
    enc = build_encoder(EncoderConfig(kind="mlp", mlp=MlpConfig(width=48)), T, M)
    assert isinstance(enc, MlpEncoder)
    agents, visible, robot = make_batch()
    assert enc(agents, visible, robot).shape == (5, 48) and enc.feature_dim == 48


@pytest.mark.parametrize("B", [1, 3])
def test_any_batch_size_and_batch_independence(B):
    enc = star()
    agents, visible, robot = make_batch(B=6)
    full = enc(agents, visible, robot)
    part = enc(agents[:B], visible[:B], robot[:B])
    assert torch.allclose(full[:B], part, atol=1e-5)


def test_paper_preset_sizes():
    cfg = EncoderConfig.paper().star
    assert (cfg.d_model, cfg.ff_dim, cfg.num_heads, cfg.dropout) == (128, 1024, 8, 0.1)
    assert cfg.spatial_layers == cfg.temporal_layers == cfg.cross_layers == cfg.self_layers == 3
    assert EncoderConfig() == EncoderConfig.small()


# --------------------------------------------------------------------------- masking
@pytest.mark.parametrize(
    ("preset", "changes"),
    [("small", {}), ("small", {"cheb_lambda_max": "exact"}), ("paper", {})],
)
def test_masked_humans_do_not_change_output(preset, changes):
    enc = star(preset, **changes)
    agents, visible, robot = make_batch()
    ref = enc(agents, visible, robot)
    noisy = enc(randomise_masked(agents, visible), visible, robot)
    assert torch.allclose(ref, noisy, atol=1e-5)
    poisoned = agents.masked_fill(~visible.bool()[..., None], float("nan"))
    assert torch.allclose(ref, enc(poisoned, visible, robot), atol=1e-5)


def test_mlp_masked_humans_do_not_change_output():
    torch.manual_seed(0)
    enc = build_encoder(EncoderConfig(kind="mlp"), T, M)
    agents, visible, robot = make_batch()
    ref = enc(agents, visible, robot)
    assert torch.allclose(ref, enc(randomise_masked(agents, visible), visible, robot), atol=1e-5)


def test_never_seen_human_is_the_same_as_no_human():
    """Dropping a never-visible human slot altogether gives the same features."""
    enc = star()
    agents, visible, robot = make_batch()
    visible = visible.clone()
    visible[:, :, 2] = 0
    keep = [i for i in range(M) if i != 2]
    full = enc(randomise_masked(agents, visible), visible, robot)
    fewer = enc(agents[:, :, keep], visible[:, :, keep], robot)
    assert torch.allclose(full, fewer, atol=1e-5)


def test_permuting_humans_does_not_change_output():
    enc = star()
    agents, visible, robot = make_batch()
    perm = [0, 3, 5, 1, 4, 2]
    assert torch.allclose(
        enc(agents, visible, robot), enc(agents[:, :, perm], visible[:, :, perm], robot), atol=1e-5
    )


@pytest.mark.parametrize("robot_steps", ["all", "newest"])
@pytest.mark.parametrize("preset", ["small", "paper"])
def test_only_robot_visible_is_finite(preset, robot_steps):
    enc = star(preset).train()
    agents, _, robot = make_batch()
    visible = torch.zeros(5, T, M, dtype=torch.bool)
    if robot_steps == "all":
        visible[:, :, 0] = True
    else:
        visible[:, -1, 0] = True
    out, maps = enc(randomise_masked(agents, visible), visible, robot, return_attention=True)
    assert torch.isfinite(out).all()
    assert all(torch.isfinite(m).all() for m in maps.values())
    out.square().sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in enc.parameters() if p.grad is not None)


def test_attention_path_matches_fused_path():
    enc = star()
    agents, visible, robot = make_batch()
    plain = enc(agents, visible, robot)
    with_maps, _ = enc(agents, visible, robot, return_attention=True)
    assert torch.allclose(plain, with_maps, atol=1e-5)


# --------------------------------------------------------------------------- gradients
@pytest.mark.parametrize(("preset", "changes"), [("small", {}), ("paper", {"cheb_lambda_max": "exact"})])
def test_gradients_reach_every_parameter(preset, changes):
    enc = star(preset, **changes).train()
    agents, visible, robot = make_batch(B=8)
    out = enc(agents, visible, robot)
    (out * torch.randn_like(out)).sum().backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None, f"{name}: no gradient"
        assert p.grad.abs().sum() > 0, f"{name}: zero gradient"


# --------------------------------------------------------------------------- SRNN (DSRNN's encoder)
@functools.cache
def _cached_srnn(history: int) -> SrnnEncoder:
    torch.manual_seed(0)
    enc = build_encoder(EncoderConfig(kind="srnn"), history, M)
    assert isinstance(enc, SrnnEncoder)
    return enc


def srnn(history: int = T) -> SrnnEncoder:
    enc = _cached_srnn(history)
    enc.zero_grad(set_to_none=True)
    return enc.eval()


def test_srnn_has_dsrnn_sizes_and_any_window():
    cfg = EncoderConfig(kind="srnn").srnn
    assert (cfg.node_rnn, cfg.edge_rnn, cfg.embedding, cfg.attention, cfg.output) == (128, 256, 64, 64, 256)
    for history in (1, T):
        agents, visible, robot = make_batch(T=history)
        out = srnn(history)(agents, visible, robot)
        assert out.shape == (5, 256) and torch.isfinite(out).all()
    small = build_encoder(EncoderConfig(kind="srnn", srnn=SrnnConfig(edge_rnn=32, output=48)), T, M)
    assert small(*make_batch()).shape == (5, 48) and small.feature_dim == 48


def test_srnn_unseen_agents_do_not_change_output_and_humans_are_a_set():
    enc = srnn()
    agents, visible, robot = make_batch()
    ref = enc(agents, visible, robot)
    assert torch.allclose(ref, enc(randomise_masked(agents, visible), visible, robot), atol=1e-5)
    poisoned = agents.masked_fill(~visible.bool()[..., None], float("nan"))  # robot steps before the episode too
    assert torch.allclose(ref, enc(poisoned, visible, robot), atol=1e-5)
    perm = [0, 3, 5, 1, 4, 2]
    assert torch.allclose(ref, enc(agents[:, :, perm], visible[:, :, perm], robot), atol=1e-5)
    never = visible.clone()
    never[:, :, 2] = 0
    keep = [i for i in range(M) if i != 2]
    assert torch.allclose(enc(randomise_masked(agents, never), never, robot),
                          enc(agents[:, :, keep], never[:, :, keep], robot), atol=1e-5)
    # the attention is over the humans seen in the window; sample 0 never saw agent 2 (human 1)
    enc(agents, visible, robot)
    assert torch.allclose(enc.last_attention.sum(-1), torch.ones(5)) and enc.last_attention[0, 1] == 0


def test_srnn_with_nobody_seen_is_finite_and_every_parameter_learns():
    enc = srnn().train()
    agents, _, robot = make_batch()
    alone = torch.zeros(5, T, M, dtype=torch.bool)
    alone[:, -1, 0] = True  # right after reset: only the robot, only now
    out = enc(randomise_masked(agents, alone), alone, robot)
    assert torch.isfinite(out).all() and (enc.last_attention == 0).all()
    out.square().sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in enc.parameters() if p.grad is not None)
    enc.zero_grad(set_to_none=True)
    agents, visible, robot = make_batch(B=8)
    out = enc(agents, visible, robot)
    (out * torch.randn_like(out)).sum().backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, f"{name}: no gradient"


# --------------------------------------------------------------------------- attention maps
def test_attention_maps_shapes_and_normalisation():
    enc = star()
    B, H, L = 5, enc.cfg.num_heads, T * M  # enc.cfg: the encoder.star section
    agents, visible, robot = make_batch(B=B)
    _, maps = enc(agents, visible, robot, return_attention=True)
    assert set(maps) == {"spatial", "temporal", "cross_spatial", "cross_temporal", "self"}
    assert maps["spatial"].shape == (B, T, H, M, M)
    assert maps["temporal"].shape == (B, M, H, T, T)
    assert maps["cross_spatial"].shape == (B, H, L, 2 * L)
    assert maps["cross_temporal"].shape == (B, H, L, 2 * L)
    assert maps["self"].shape == (B, H, 2 * L, 2 * L)

    vis = visible.bool()
    tok = vis.reshape(B, L)
    fused = torch.cat([tok, tok], dim=1)
    cases = [
        # (weights, query mask (..., Lq), key mask (..., Lk)), heads at dim -3
        (maps["spatial"], vis[:, :, None, :], vis[:, :, None, :]),
        (maps["temporal"], vis.transpose(1, 2)[:, :, None, :], vis.transpose(1, 2)[:, :, None, :]),
        (maps["cross_spatial"], tok[:, None], fused[:, None]),
        (maps["cross_temporal"], tok[:, None], fused[:, None]),
        (maps["self"], fused[:, None], fused[:, None]),
    ]
    for w, qmask, kmask in cases:
        qmask = qmask.expand(w.shape[:-1])
        kmask = kmask[..., None, :].expand(w.shape)
        assert (w >= 0).all()
        assert torch.all(w[~kmask] == 0), "weight on a masked key"
        sums = w.sum(-1)
        assert torch.allclose(sums[qmask], torch.ones_like(sums[qmask]), atol=1e-5)
        assert torch.all(sums[~qmask] == 0), "invalid query rows must be zero"


def test_plot_attention_maps_writes_png(tmp_path):
    enc = star()
    agents, visible, robot = make_batch(B=2)
    _, maps = enc(agents, visible, robot, return_attention=True)
    path = plot_attention_maps(maps, sample=0, path=tmp_path / "sub" / "att.png")
    assert path.exists() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(IndexError):
        plot_attention_maps(maps, sample=5, path=tmp_path / "x.png")


# --------------------------------------------------------------------------- graph conv
def _triangle(side: float):
    h = side * math.sqrt(3) / 2
    return torch.tensor([[[0.0, 0.0], [side, 0.0], [side / 2, h]]])


def test_gaussian_adjacency_and_scaled_laplacian_by_hand():
    sigma = 1.0
    side = sigma * math.sqrt(2 * math.log(2))  # kernel value exp(-side²/(2σ²)) = 1/2
    pos, mask = _triangle(side), torch.ones(1, 3, dtype=torch.bool)
    A = gaussian_adjacency(pos, mask, sigma)[0]
    assert torch.allclose(A, torch.tensor([[1, 0.5, 0.5], [0.5, 1, 0.5], [0.5, 0.5, 1.0]]), atol=1e-6)
    # Degrees 2 -> L = I - A/2 = [[.5, -.25, -.25], ...]; λ_max(L) = 3a/(1+2a) = 0.75.
    fixed = scaled_laplacian(pos, mask, sigma, "fixed")[0]  # L - I
    expect_fixed = torch.tensor([[-0.5, -0.25, -0.25], [-0.25, -0.5, -0.25], [-0.25, -0.25, -0.5]])
    assert torch.allclose(fixed, expect_fixed, atol=1e-6)
    exact = scaled_laplacian(pos, mask, sigma, "exact")[0]  # 2L/0.75 - I
    third = 1.0 / 3.0
    expect_exact = torch.tensor(
        [[third, -2 * third, -2 * third], [-2 * third, third, -2 * third], [-2 * third, -2 * third, third]]
    )
    assert torch.allclose(exact, expect_exact, atol=1e-5)

    # Node 2 invisible: the graph is nodes 0-1 only (degree 1.5): L = [[1/3, -1/3], [-1/3, 1/3]].
    mask = torch.tensor([[True, True, False]])
    fixed = scaled_laplacian(pos, mask, sigma, "fixed")[0]
    expect = torch.tensor([[-2 * third, -third, 0.0], [-third, -2 * third, 0.0], [0.0, 0.0, 0.0]])
    assert torch.allclose(fixed, expect, atol=1e-6)

    # Only one valid node: L = 0 and L^ = -I on it, for both λ_max choices.
    mask = torch.tensor([[True, False, False]])
    for mode in ("fixed", "exact"):
        lap = scaled_laplacian(pos, mask, sigma, mode)[0]
        assert torch.allclose(lap, torch.diag(torch.tensor([-1.0, 0.0, 0.0])))


def test_chebyshev_graph_conv_by_hand():
    sigma = 1.0
    side = sigma * math.sqrt(2 * math.log(2))
    lap = scaled_laplacian(_triangle(side), torch.ones(1, 3, dtype=torch.bool), sigma, "fixed")
    x = torch.tensor([[[1.0], [0.0], [0.0]]])  # one feature, a unit signal on node 0
    terms = chebyshev_terms(x, lap, order=2)
    # T_1 x = L^ e_0 = [-.5, -.25, -.25]; L^² e_0 = [.375, .3125, .3125]; T_2 x = 2 L^² e_0 - e_0.
    assert torch.allclose(terms[1][0, :, 0], torch.tensor([-0.5, -0.25, -0.25]))
    assert torch.allclose(terms[2][0, :, 0], torch.tensor([-0.25, 0.625, 0.625]))

    conv = ChebGraphConv(1, 1, order=2)
    with torch.no_grad():
        conv.theta.weight.copy_(torch.tensor([[2.0, -1.0, 0.5]]))  # θ_0, θ_1, θ_2
        conv.theta.bias.fill_(0.1)
    out = conv(x, lap)[0, :, 0]
    expect = 2.0 * torch.tensor([1.0, 0, 0]) - torch.tensor([-0.5, -0.25, -0.25])
    expect = expect + 0.5 * torch.tensor([-0.25, 0.625, 0.625]) + 0.1
    assert torch.allclose(out, expect, atol=1e-6)
    assert torch.allclose(out, torch.tensor([2.475, 0.6625, 0.6625]), atol=1e-6)


# --------------------------------------------------------------------------- config
@pytest.mark.parametrize(
    ("changes", "field_name"),
    [
        ({"star": {"d_model": 30, "num_heads": 4}}, "star.num_heads"),
        ({"star": {"num_heads": 0}}, "star.num_heads"),
        ({"star": {"cheb_order": 0}}, "star.cheb_order"),
        ({"kind": "gru"}, "kind"),
        ({"kind": "srnn", "srnn": {"edge_rnn": 0}}, "srnn.edge_rnn"),
        ({"star": {"d_model": 0}}, "star.d_model"),
        ({"star": {"spatial_layers": 0}}, "star.spatial_layers"),
        ({"star": {"kernel_sigma": 0.0}}, "star.kernel_sigma"),
        ({"star": {"dropout": 1.0}}, "star.dropout"),
        ({"star": {"cheb_lambda_max": "power"}}, "star.cheb_lambda_max"),
        ({"mlp": {"width": 0}}, "mlp.width"),
        ({"value_network": {"epsilon_end": 2.0}}, "value_network.epsilon_end"),
        ({"srnn_edge_rnn": 0}, "srnn.edge_rnn"),  # an old flat name: the message names its place now
    ],
)
def test_invalid_config_names_the_field(changes, field_name):
    with pytest.raises(ConfigError, match=rf"^{re.escape(field_name)}:"):
        EncoderConfig.from_dict(changes)
    with pytest.raises(ConfigError, match=rf"^encoder\.{re.escape(field_name)}:"):
        TrainConfig.from_dict({"encoder": changes})


def test_config_round_trip_and_presets():
    cfg = EncoderConfig.paper(cheb_order=3)
    assert EncoderConfig.from_dict(cfg.to_dict()) == cfg
    assert EncoderConfig.preset("paper", cheb_order=3) == cfg
    with pytest.raises(ConfigError, match="preset"):
        EncoderConfig.preset("huge")
    assert cfg.with_overrides(["star.num_heads=4"]).star.num_heads == 4
    with pytest.raises(ConfigError, match=r"^star\.num_heads: must divide d_model \(128\)"):
        cfg.with_overrides(["star.num_heads=3"])
    with pytest.raises(ConfigError, match=r"^srnn\.d_model: unknown field"):  # a field of another kind's section
        cfg.with_overrides(["srnn.d_model=8"])


def test_encoder_fields_by_their_old_flat_names_land_in_their_sections():
    """Configs, checkpoints and --set lines from before the per-kind sections keep their meaning."""
    flat = {"kind": "srnn", "d_model": 32, "num_heads": 2, "srnn_output": 48, "mlp_width": 24, "epsilon_end": 0.2}
    cfg = EncoderConfig.from_dict(flat)
    assert (cfg.star.d_model, cfg.star.num_heads, cfg.srnn.output, cfg.mlp.width) == (32, 2, 48, 24)
    assert cfg.value_network.epsilon_end == 0.2 and cfg.epsilon(10**9) == 0.2
    assert EncoderConfig.paper(d_model=64).star == StarConfig(**{**EncoderConfig.paper().star.to_dict(), "d_model": 64})
    assert cfg.with_overrides(["cheb_order=3"]).star.cheb_order == 3
    with pytest.raises(ConfigError, match=r"^star\.num_heads: must divide d_model \(32\)"):
        EncoderConfig.from_dict({"d_model": 32, "num_heads": 3})


# --------------------------------------------------------------------------- fast path vs reference
def _features_and_grads(enc: StarEncoder, batch, weights: torch.Tensor):
    enc.zero_grad(set_to_none=True)
    out = enc(*batch)
    (out * weights).sum().backward()
    # A parameter the fast path never uses (q/k of a one-key attention) has exactly zero gradient
    # in the reference: compare it as zeros.
    grads = {n: torch.zeros_like(p) if p.grad is None else p.grad.clone() for n, p in enc.named_parameters()}
    return out.detach(), grads


@pytest.mark.parametrize(
    ("preset", "changes", "history", "agents"),
    [
        ("small", {}, 4, 6),  # every stage explicit (at most 24 keys)
        ("small", {"num_heads": 2, "d_model": 32, "ff_dim": 64}, 1, 6),  # T = 1: one-key temporal shortcut
        ("paper", {"dropout": 0.0}, 4, 11),  # 3 layers per stage; 88 fused keys take the fused kernel
        ("small", {"cheb_lambda_max": "exact"}, 2, 21),  # 20 humans: 42 / 84 keys, mixed paths
    ],
)
def test_fast_path_matches_reference(preset, changes, history, agents):
    """The optimised encoder computes today's maths: features and every gradient agree."""
    torch.manual_seed(0)
    cfg = EncoderConfig.preset(preset, **changes)
    reference = StarEncoder(cfg.star, history, agents, reference=True).train()
    fast = StarEncoder(cfg.star, history, agents).train()
    fast.load_state_dict(reference.state_dict())
    batch = make_batch(B=16, T=history, M=agents)
    weights = torch.randn(16, cfg.star.d_model, generator=torch.Generator().manual_seed(3))
    out_ref, grads_ref = _features_and_grads(reference, batch, weights)
    out_fast, grads_fast = _features_and_grads(fast, batch, weights)
    feature_diff = (out_ref - out_fast).abs().max().item()
    assert feature_diff < 1e-5, f"features differ by {feature_diff}"
    for name, grad in grads_ref.items():
        scale = max(1.0, grad.abs().max().item())
        diff = (grad - grads_fast[name]).abs().max().item()
        assert diff < 1e-4 * scale, f"{name}: gradient differs by {diff} (scale {scale})"
    # The attention maps (reference path for the last layer of each stack) leave the features unchanged.
    with torch.no_grad():
        with_maps, _ = fast.eval()(*batch, return_attention=True)
        assert (with_maps - fast(*batch)).abs().max().item() < 1e-5


def test_fast_path_invalid_rows_stay_finite():
    """Only the robot visible (no valid key for any human query): fast-path output and gradients finite."""
    enc = StarEncoder(EncoderConfig.small().star, 3, 6).train()
    agents, visible, robot = make_batch(B=4, T=3, M=6)
    visible[:] = 0
    visible[:, -1, 0] = 1
    agents = agents.masked_fill(~visible[..., None].bool(), float("nan"))
    out = enc(agents, visible, robot)
    out.sum().backward()
    assert torch.isfinite(out).all()
    assert all(torch.isfinite(p.grad).all() for p in enc.parameters() if p.grad is not None)
