"""SAC learner: update, reward swap, checkpoints, config validation (tiny networks, fast)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crowd_env import EnvConfig
from learner import (
    ConstantReward,
    EnvironmentReward,
    LearnerConfig,
    RewardFunction,
    SacAgent,
    batch_from_message,
    load_checkpoint,
)
from learner.agent import read_resumable
from learner.checkpoint import DIGEST_KEY, CheckpointError, digest
from learner.config import PpoConfig, SacConfig
from navistar.builders import load_policy
from navistar.training import TrainConfig
from networks.config import EncoderConfig, MlpConfig
from runtime.config import ConfigError
from tests.conftest import random_experience

ENV = EnvConfig(time_limit=5.0)
ENCODER = EncoderConfig(kind="mlp", mlp=MlpConfig(width=16))
LEARNER = LearnerConfig(actor_hidden=(32,), critic_hidden=(32,), batch_size=32, replay_capacity=256,
                        actor_lr=1e-3, critic_lr=1e-3)


def make_agent(**changes) -> SacAgent:
    torch.manual_seed(0)
    return SacAgent(ENV, ENCODER, LEARNER.replace(**changes))


@pytest.fixture(scope="module")
def batch():
    """A fixed batch of 64 transitions from random actions (sampled as the learner gets them)."""
    return batch_from_message(random_experience(ENV, 64, seed=1).sample(64))


def test_transition_layout(batch):
    assert batch.batch_size == torch.Size([64])
    assert batch["agents"].shape == (64, ENV.history_length, ENV.num_humans + 1, 5)
    assert batch["visible"].dtype == torch.bool
    for key in ("reward", "done", "terminated"):
        assert batch["next", key].shape == (64, 1)
    assert batch["next", "done"].dtype == torch.bool


def test_act_shapes_and_bounds(batch):
    agent = make_agent()
    obs = {k: batch[k].numpy() for k in ("agents", "visible", "robot")}
    stochastic = agent.act(obs)
    assert stochastic.shape == (64, 2) and stochastic.dtype == np.float32
    assert np.all(np.abs(stochastic) <= ENV.robot_v_pref)
    single = agent.act({k: v[0] for k, v in obs.items()}, deterministic=True)
    assert single.shape == (2,)
    np.testing.assert_allclose(single, agent.act(obs, deterministic=True)[0], atol=1e-6)


def test_update_lowers_critic_loss(batch):
    agent = make_agent()
    losses = [agent.update(batch)["loss_qvalue"] for _ in range(60)]
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:3])
    assert agent.num_updates == 60


def test_encoder_trained_by_critic_only(batch):
    """The actor loss sends no gradient into the shared encoder."""
    agent = make_agent()
    agent.update(batch)  # creates .grad on every trained parameter
    from learner.sac import ACTOR_FEATURES, FEATURES

    features = agent.encode(batch)
    td = batch.select("action").clone()
    td.set(FEATURES, features.detach())
    td.set(ACTOR_FEATURES, features.detach())
    for p in agent.encoder.parameters():
        p.grad = None
    loss_actor, _ = agent.loss.actor_loss(td)
    loss_actor.backward()
    assert all(p.grad is None for p in agent.encoder.parameters())


def test_reward_swap_changes_the_target(batch):
    """With gamma=0 the TD target is the reward: Q fits the constant the reward function returns."""
    agent = make_agent(gamma=0.0, critic_lr=3e-3)
    assert isinstance(agent.reward_fn, EnvironmentReward)
    agent.set_reward_function(ConstantReward(3.0, version=7))
    for _ in range(150):
        stats = agent.update(batch)
    assert stats["reward_mean"] == pytest.approx(3.0)
    assert stats["reward_version"] == 7
    q = agent.q_values(batch)
    assert q.shape == (2, 64)
    assert float((q - 3.0).abs().mean()) < 0.3
    # ... while the environment reward (mostly small shaping terms) gives a different fit.
    env_agent = make_agent(gamma=0.0, critic_lr=3e-3)
    for _ in range(150):
        env_agent.update(batch)
    assert float((env_agent.q_values(batch) - 3.0).abs().mean()) > 1.0


def test_reward_function_protocol_and_shape_check(batch):
    assert isinstance(EnvironmentReward(), RewardFunction)
    assert isinstance(ConstantReward(1.0), RewardFunction)

    class Bad:
        version = 1

        def __call__(self, b):
            return torch.zeros(len(b))  # (B,) instead of (B, 1)

    agent = make_agent()
    agent.set_reward_function(Bad())
    with pytest.raises(ValueError, match="shape"):
        agent.update(batch)
    with pytest.raises(TypeError):
        agent.set_reward_function(lambda b: b["next", "reward"])  # no .version


def test_checkpoint_roundtrip_gives_identical_actions(batch, tmp_path):
    agent = make_agent()
    for _ in range(5):
        agent.update(batch)
    obs = {k: batch[k].numpy() for k in ("agents", "visible", "robot")}
    path = agent.save_checkpoint(tmp_path / "ckpt.pt", extra={"note": "x"})
    assert not list(tmp_path.glob(".*tmp*"))  # atomic write leaves no temporary file
    torch.load(path, weights_only=True)  # loadable without unpickling objects
    loaded, extra = SacAgent.from_checkpoint(path)
    assert extra == {"note": "x"}
    np.testing.assert_array_equal(loaded.act(obs, deterministic=True), agent.act(obs, deterministic=True))
    policy, env_cfg = load_policy(path)
    assert env_cfg == ENV
    np.testing.assert_array_equal(policy(obs), agent.act(obs, deterministic=True))


def test_resume_restores_counters_and_continues_identically(batch, tmp_path):
    agent = make_agent()
    for _ in range(7):
        agent.update(batch)
    path = agent.save_checkpoint(tmp_path / "ckpt.pt")
    other = make_agent()
    other.load_checkpoint(path)
    assert other.num_updates == 7
    assert other.alpha == pytest.approx(agent.alpha)
    assert other.critic_optim.state_dict()["state"][0]["step"] == 7
    torch.manual_seed(123)
    a = agent.update(batch)
    torch.manual_seed(123)
    b = other.update(batch)
    assert a == pytest.approx(b)
    with pytest.raises(ValueError, match=r"learner\.gamma=0\.99 \(run: 0\.9\)"):
        make_agent(gamma=0.9).load_checkpoint(path)


def test_failed_write_keeps_previous_checkpoint(batch, tmp_path, monkeypatch):
    agent = make_agent()
    path = agent.save_checkpoint(tmp_path / "ckpt.pt")
    before = path.read_bytes()

    def broken_save(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError):
        agent.save_checkpoint(path)
    assert path.read_bytes() == before
    assert list(tmp_path.iterdir()) == [path]
    assert load_checkpoint(path)["agent"]["num_updates"] == 0


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"gamma": 1.5}, "gamma"),
        ({"tau": 0.0}, "tau"),
        ({"batch_size": 0}, "batch_size"),
        ({"actor_hidden": []}, "actor_hidden"),
        ({"critic_lr": -1.0}, "critic_lr"),
        ({"replay_capacity": 8, "batch_size": 16}, "replay_capacity"),
        ({"loss_function": "huber"}, "sac.loss_function"),  # an old name: the message names its place now
        ({"sac": {"alpha_init": 0.0}}, "sac.alpha_init"),
        ({"ppo": {"clip": 1.0}}, "ppo.clip"),
    ],
)
def test_invalid_learner_config_names_the_field(changes, field):
    with pytest.raises(ConfigError, match=rf"^{field}:"):
        LearnerConfig.from_dict(changes)


def test_learner_config_roundtrip():
    cfg = LearnerConfig(actor_hidden=(64, 64), sac=SacConfig(target_entropy=-1.0))
    assert LearnerConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.with_overrides(["gamma=0.9"]).gamma == 0.9


def test_a_learner_config_of_the_old_flat_names_loads_into_the_sections():
    """Configs, checkpoints and command lines from before the sac / ppo sections keep their meaning."""
    flat = {"algorithm": "ppo", "alpha_init": 0.2, "num_qvalue_nets": 3, "ppo_rollout": 4096, "gae_lambda": 0.9,
            "batch_size": 128}
    cfg = LearnerConfig.from_dict(flat)
    assert (cfg.sac.alpha_init, cfg.sac.num_qvalue_nets, cfg.ppo.rollout, cfg.ppo.gae_lambda) == (0.2, 3, 4096, 0.9)
    assert cfg.ppo.epochs == PpoConfig().epochs and flat["ppo_rollout"] == 4096  # the rest default; input untouched
    assert cfg.with_overrides(["ppo_epochs=2", "sac.alpha_lr=1e-3"]).ppo.epochs == 2
    train = TrainConfig.quick().with_overrides(["learner.target_entropy=-1.5", "learner.ppo_clip=0.1"])
    assert (train.learner.sac.target_entropy, train.learner.ppo.clip) == (-1.5, 0.1)
    # an old name beside its section: the old name's value (a preset or file of old names over the defaults)
    assert LearnerConfig.from_dict({"sac": {"alpha_init": 0.5}, "alpha_init": 0.25}).sac.alpha_init == 0.25
    with pytest.raises(ConfigError, match=r"^learner\.ppo\.clip: must be in \(0, 1\)"):
        TrainConfig.quick().with_overrides(["learner.ppo_clip=2"])
    with pytest.raises(ConfigError, match=r"^sac\.tau: unknown field"):  # tau stayed shared (value networks use it)
        cfg.with_overrides(["sac.tau=0.1"])


def test_a_checkpoint_of_the_old_flat_names_resumes_and_a_changed_section_field_is_named(tmp_path):
    agent = SacAgent(EnvConfig(num_humans=2), EncoderConfig(kind="mlp", mlp=MlpConfig(width=8)), LEARNER)
    path = agent.save_checkpoint(tmp_path / "old.pt")
    payload = torch.load(path, weights_only=True)
    flat = {key: value for key, value in payload["learner_config"].items() if key not in ("sac", "ppo")}
    flat.update({name: payload["learner_config"]["sac"][place.split(".")[1]]
                 for name, place in LearnerConfig.MOVED_FIELDS.items() if place.startswith("sac.")})
    flat.update({name: payload["learner_config"]["ppo"][place.split(".")[1]]
                 for name, place in LearnerConfig.MOVED_FIELDS.items() if place.startswith("ppo.")})
    payload["learner_config"] = flat  # as a checkpoint written before the sections held it
    payload[DIGEST_KEY] = digest(payload)
    torch.save(payload, path)
    read_resumable(path, agent.env_config, agent.encoder_config, LEARNER)  # continues
    assert SacAgent.from_checkpoint(path)[0].config == LEARNER
    other = LEARNER.replace(sac=SacConfig(alpha_init=0.3))
    with pytest.raises(CheckpointError, match=r"learner\.sac\.alpha_init=0\.1 \(run: 0\.3\)"):
        read_resumable(path, agent.env_config, agent.encoder_config, other)


# --------------------------------------------------------------------------- placement (device, precision)
def test_device_config_is_validated_and_resolved():
    with pytest.raises(ConfigError, match=r"^device: must be auto, cpu, cuda or cuda:N"):
        LearnerConfig(device="gpu")
    assert LearnerConfig(device="cpu").resolved_device() == torch.device("cpu")
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert LearnerConfig().resolved_device().type == expected
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match=r"^device: 'cuda:0' requested but torch sees no CUDA device"):
            make_agent(device="cuda:0")


def test_bf16_autocast_update_runs_and_a_placement_change_resumes(batch, tmp_path):
    """precision only changes the arithmetic: a bf16 agent resumes an fp32 checkpoint and updates finitely."""
    fp32 = make_agent(precision="fp32", device="cpu")
    fp32.update(batch)
    path = fp32.save_checkpoint(tmp_path / "ckpt.pt")
    bf16 = make_agent(precision="bf16", device="cpu")
    bf16.load_checkpoint(path)
    stats = bf16.update(batch)
    assert all(np.isfinite(v) for v in stats.values()), stats
    assert bf16.num_updates == 2
    features = bf16.encode(batch)
    assert features.dtype == torch.float32  # heads and losses read fp32 features under any precision


def test_the_compiled_update_equals_the_eager_one(batch):
    """learner.compile=default compiles the critic's and the actor's halves of the update whole (encoder, heads,
    TorchRL's losses, their backward): the same step as eager, to float rounding, stats and weights alike."""
    import torch._inductor.config as inductor_config

    eager, compiled = make_agent(), make_agent(compile="default")
    with inductor_config.patch(fallback_random=True):  # the graph samples SAC's actions with torch's generator
        for step in range(2):
            torch.manual_seed(step)
            expected = eager.update(batch)
            torch.manual_seed(step)
            got = compiled.update(batch)
    assert expected.keys() == got.keys()
    for key in expected:
        assert got[key] == pytest.approx(expected[key], rel=1e-5, abs=1e-6), key
    for mine, theirs in zip([*eager.critic_params, *eager.actor_params],
                            [*compiled.critic_params, *compiled.actor_params], strict=True):
        torch.testing.assert_close(theirs, mine, rtol=0, atol=1e-6)
    assert compiled.alpha == pytest.approx(eager.alpha, rel=1e-6)


def test_a_failed_compile_falls_back_to_the_eager_update(batch, caplog):
    """A machine where inductor cannot build its kernels (here: no C++ compiler) trains on, eagerly, with a
    warning that names the failure, and the update is the eager one."""
    import torch._inductor.config as inductor_config

    # Other sizes than the test above: kernels it compiled in this process would be reused without a compiler.
    sizes = {"actor_hidden": (24,), "critic_hidden": (24,)}
    eager, compiled = make_agent(**sizes), make_agent(compile="default", **sizes)
    torch._dynamo.reset()
    no_compiler = {"cpp.cxx": ("/nonexistent/c++",), "fx_graph_cache": False, "fallback_random": True}
    with inductor_config.patch(no_compiler), caplog.at_level("WARNING", logger="navistar.learner"):
        torch.manual_seed(0)
        got = compiled.update(batch)
    torch.manual_seed(0)
    expected = eager.update(batch)
    assert "running it eagerly instead" in caplog.text and "_critic_pass" in caplog.text, caplog.text
    assert [f.split(":")[0] for f in compiled.compile_failures] == ["_critic_pass", "_actor_pass"]
    assert got == pytest.approx(expected, rel=1e-6, abs=1e-7)


# --------------------------------------------------------------------------- damaged checkpoint files
@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("bitflip", "not a readable checkpoint|do not match its sha256 digest"),
        ("tensorflip", "do not match its sha256 digest"),
        ("truncate", "not a readable checkpoint"),
        ("empty", "the file is empty"),
        ("garbage", "not a readable checkpoint"),
        ("pickle", "never unpickled"),
    ],
)
def test_a_damaged_checkpoint_is_refused_in_one_line(damage, message, batch, tmp_path, capsys):
    import pickle

    from learner.checkpoint import CheckpointError

    agent = make_agent()
    agent.update(batch)
    path = agent.save_checkpoint(tmp_path / "last.pt")
    raw = bytearray(path.read_bytes())
    if damage == "bitflip":  # 4 KiB XOR'd in the middle of the file
        mid = len(raw) // 2
        raw[mid:mid + 4096] = bytes(b ^ 0x5A for b in raw[mid:mid + 4096])
    elif damage == "tensorflip":  # one byte inside a tensor's storage: still unpickles, values differ
        state = torch.load(path, weights_only=True)
        largest = max(state["agent"]["encoder"].values(), key=lambda t: t.numel())
        needle = largest.numpy().tobytes()[:64]
        at = bytes(raw).index(needle)
        raw[at + 3] ^= 0x01
    elif damage == "truncate":
        raw = raw[: len(raw) // 3]
    elif damage == "empty":
        raw = bytearray()
    elif damage == "garbage":
        raw = bytearray(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    elif damage == "pickle":  # a plain pickle with an object: must never be unpickled
        raw = bytearray(pickle.dumps({"format": "navistar.sac/1", "x": complex(1, 2)}))
    path.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(path)
    from navistar.cli import main

    assert main(["evaluate", str(path), "--episodes", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(path) in err, err
