"""Flat parameter groups (learner.flat): the SAC update with one optimiser step, clip and Polyak operator per group
equals the update with one per parameter tensor (TorchRL's SoftUpdate, clip_grad_norm_, Adam per tensor), and
checkpoints written in the per-tensor layout resume."""

from __future__ import annotations

import pytest
import torch
from torchrl.objectives import SoftUpdate

from crowd_env import EnvConfig
from learner import LearnerConfig, SacAgent, batch_from_message
from learner.agent import flat_optimizer_state
from learner.flat import FlatParameters, clip_flat_grads
from networks.config import EncoderConfig, StarConfig
from tests.conftest import random_experience

ENV = EnvConfig(time_limit=5.0)
STAR = EncoderConfig(kind="star", star=StarConfig(d_model=16, num_heads=2, ff_dim=16, spatial_layers=1,
                                                 temporal_layers=1, cross_layers=1, self_layers=1))
LEARNER = LearnerConfig(actor_hidden=(32,), critic_hidden=(32,), batch_size=32, actor_lr=1e-3, critic_lr=1e-3,
                        max_grad_norm=0.5)  # small enough that the clip acts


@pytest.fixture(scope="module")
def batch():
    return batch_from_message(random_experience(ENV, 64, seed=1).sample(32))


class PerTensorUpdate:
    """The SAC update as it was before learner.flat, on an agent whose parameters are un-flattened: Adam over each
    parameter tensor, torch's clip_grad_norm_, TorchRL's SoftUpdate and a per-tensor lerp for the encoder."""

    def __init__(self, agent: SacAgent) -> None:
        for p in [*agent.critic_params, *agent.actor_params, *agent.target_encoder.parameters(),
                  *agent.loss.target_qvalue_network_params.values(True, True)]:
            p.data = p.data.clone()  # its own storage again
            p.grad = None
        cfg = agent.config
        self.agent = agent
        self.critic = torch.optim.Adam(agent.critic_params, lr=cfg.critic_lr)
        self.actor = torch.optim.Adam(agent.actor_params, lr=cfg.actor_lr)
        self.alpha = torch.optim.Adam([agent.loss.log_alpha], lr=cfg.sac.alpha_lr)
        self.soft = SoftUpdate(agent.loss, tau=cfg.tau)

    def __call__(self, batch) -> dict[str, float]:
        agent, cfg = self.agent, self.agent.config
        nxt = batch.get("next")
        keys = ("agents", "visible", "robot")
        loss_q, _, features = agent._critic_pass(tuple(batch.get(k) for k in keys), tuple(nxt.get(k) for k in keys),
                                                 batch.get("action"), nxt.get("reward"), nxt.get("done"),
                                                 nxt.get("terminated"))
        self.critic.zero_grad(set_to_none=True)
        loss_q.backward()
        critic_norm = torch.nn.utils.clip_grad_norm_(agent.critic_params, cfg.max_grad_norm)
        self.critic.step()
        loss_actor, log_prob = agent._actor_pass(features)
        self.actor.zero_grad(set_to_none=True)
        loss_actor.backward()
        actor_norm = torch.nn.utils.clip_grad_norm_(agent.actor_params, cfg.max_grad_norm)
        self.actor.step()
        loss_alpha = agent.loss.alpha_loss(log_prob.detach()).mean()
        self.alpha.zero_grad(set_to_none=True)
        loss_alpha.backward()
        self.alpha.step()
        self.soft.step()
        with torch.no_grad():
            torch._foreach_lerp_(list(agent.target_encoder.parameters()), list(agent.encoder.parameters()), cfg.tau)
        return {"loss_qvalue": float(loss_q.detach()), "grad_norm_critic": float(critic_norm),
                "grad_norm_actor": float(actor_norm), "loss_actor": float(loss_actor.detach())}


def weights(agent: SacAgent) -> list[torch.Tensor]:
    return [p.detach().clone() for p in [*agent.critic_params, *agent.actor_params,
                                         *agent.target_encoder.parameters(),
                                         *agent.loss.target_qvalue_network_params.values(True, True)]]


def test_the_flat_update_equals_the_per_tensor_one(batch):
    torch.manual_seed(0)
    flat = SacAgent(ENV, STAR, LEARNER)
    torch.manual_seed(0)
    reference = PerTensorUpdate(SacAgent(ENV, STAR, LEARNER))
    for step in range(3):
        torch.manual_seed(100 + step)  # the same sampled actions
        mine = flat.update(batch)
        torch.manual_seed(100 + step)
        theirs = reference(batch)
        for key, value in theirs.items():
            assert mine[key] == pytest.approx(value, rel=1e-5, abs=1e-6), key
        assert mine["grad_norm_critic"] > LEARNER.max_grad_norm  # the clip acted
    for a, b in zip(weights(flat), weights(reference.agent), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    # The untouched parameters (at T = 1 the temporal queries and keys get no gradient) did not move either way.


def test_a_checkpoint_in_the_per_tensor_layout_resumes_with_the_same_moments(batch, tmp_path):
    torch.manual_seed(0)
    old = PerTensorUpdate(SacAgent(ENV, STAR, LEARNER))
    for _ in range(2):
        old(batch)
    saved = old.agent.state_dict()
    saved.update(critic_optim=old.critic.state_dict(), actor_optim=old.actor.state_dict(),
                 alpha_optim=old.alpha.state_dict())
    fresh = SacAgent(ENV, STAR, LEARNER)
    fresh.load_state_dict(saved)
    heads, encoder = fresh.critic_optim.param_groups[0]["params"]
    moments = fresh.critic_optim.state[encoder]["exp_avg_sq"]
    per_tensor = [old.critic.state[p]["exp_avg_sq"].reshape(-1) if p in old.critic.state
                  else torch.zeros(p.numel()) for p in old.agent.encoder.parameters()]
    torch.testing.assert_close(moments, torch.cat(per_tensor))
    assert float(fresh.critic_optim.state[heads]["step"]) == 2
    assert next(p.data_ptr() for p in fresh.encoder.parameters()) == encoder.data_ptr()  # still views
    fresh.update(batch)  # and it trains on
    with pytest.raises(Exception, match="parameters saved"):
        flat_optimizer_state({"state": {}, "param_groups": [{"params": [0, 1, 2]}]},
                             [FlatParameters([torch.zeros(2)]), FlatParameters([torch.zeros(1)])])


def test_flat_parameters_keep_their_identity_and_a_cleared_grad_is_pointed_back():
    layer = torch.nn.Linear(3, 2)
    weight = layer.weight
    flat = FlatParameters(list(layer.parameters()))
    assert layer.weight is weight and flat.data.numel() == 8
    layer(torch.ones(4, 3)).sum().backward()
    torch.testing.assert_close(flat.grad[:6], layer.weight.grad.reshape(-1))
    norm = clip_flat_grads([flat], 1.0)
    assert float(norm) > 1.0 and float(flat.grad.norm()) == pytest.approx(1.0, rel=1e-5)
    layer.weight.grad = None  # as optimizer.zero_grad() does
    flat.zero_grad()
    layer(torch.ones(1, 3)).sum().backward()
    assert float(flat.grad[:6].sum()) == pytest.approx(6.0)
    layer.weight.data = torch.zeros(2, 3)  # replaced: it would no longer train
    with pytest.raises(RuntimeError, match="replaced"):
        flat.check()
