"""The DDPG agent and its replay buffer: real learning on toy tasks, exact target updates, exact resume."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from policy.augment import mirror_rows
from policy.ddpg import DDPGAgent, DDPGConfig
from policy.export import random_observation
from policy.replay import Batch, ReplayBuffer

# Small networks so each test takes a second or two; the shapes are the real code paths.
TINY = DDPGConfig(stack_k=2, depth_height_px=6, depth_width_px=8, lstm_hidden=16, head_hidden=64, batch_size=64,
                  learning_starts=0, policy_frequency=1, actor_lr=1e-3, critic_lr=1e-3, seed=7,
                  update_threads=1)


def toy_batch(cfg: DDPGConfig, n: int, rng: np.random.Generator) -> tuple[Batch, np.ndarray]:
    """One-step task: reward = -|a - a*(s)|^2 with a*(s) = 0.5 * target, every transition terminal.

    The best action depends on the observation, so the actor must read its input to score well.
    """
    obs = [random_observation(cfg, rng) for _ in range(n)]
    depth = np.stack([o["depth"] for o in obs])
    velocity = np.stack([o["velocity"] for o in obs])
    target = np.stack([o["target"] for o in obs])
    best = 0.5 * target
    action = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    reward = -((action - best) ** 2).sum(axis=1).astype(np.float32)
    batch = Batch(depth=depth, velocity=velocity, target=target, action=action, reward=reward, next_depth=depth,
                  next_velocity=velocity, next_target=target, terminated=np.ones(n, dtype=np.float32))
    return batch, best


def subset(batch: Batch, idx: np.ndarray) -> Batch:
    return Batch(**{name: getattr(batch, name)[idx] for name in batch.__dataclass_fields__})


def critic_loss(agent: DDPGAgent, batch: Batch) -> float:
    with torch.no_grad():
        q = agent.critic(torch.from_numpy(batch.depth), torch.from_numpy(batch.velocity),
                         torch.from_numpy(batch.target), torch.from_numpy(batch.action))
    return float(((q - torch.from_numpy(batch.reward)) ** 2).mean())


def actor_error(agent: DDPGAgent, batch: Batch, best: np.ndarray) -> float:
    with torch.no_grad():
        a = agent.actor(torch.from_numpy(batch.depth), torch.from_numpy(batch.velocity),
                        torch.from_numpy(batch.target)).numpy()
    return float(((a - best) ** 2).sum(axis=1).mean())


@pytest.mark.parametrize("shared_encoder", [True, False])
def test_agent_learns_a_one_step_task(shared_encoder: bool) -> None:
    cfg = replace(TINY, shared_encoder=shared_encoder)
    agent = DDPGAgent(cfg)
    rng = np.random.default_rng(0)
    train, _ = toy_batch(cfg, 2000, rng)
    held_out, best = toy_batch(cfg, 256, rng)
    loss_before = critic_loss(agent, held_out)
    error_before = actor_error(agent, held_out, best)
    for _ in range(400):
        agent.update(subset(train, rng.integers(0, 2000, cfg.batch_size)))
    loss_after = critic_loss(agent, held_out)
    error_after = actor_error(agent, held_out, best)
    # An untrained actor outputs about 0: error E|0.5 t|^2 = 0.25. Learning must cut it well down,
    # on observations it never trained on; the critic must fit Q = r on held-out transitions.
    assert error_before > 0.2
    assert error_after < 0.03, (error_before, error_after)
    assert loss_after < 0.05 * loss_before, (loss_before, loss_after)


@pytest.mark.parametrize("shared_encoder", [True, False])
def test_target_networks_move_by_tau(shared_encoder: bool) -> None:
    cfg = replace(TINY, tau=0.1, shared_encoder=shared_encoder)
    agent = DDPGAgent(cfg)
    rng = np.random.default_rng(1)
    batch, _ = toy_batch(cfg, cfg.batch_size, rng)
    agent.update(batch)  # move online away from target first, so the check below is not trivial
    target_before = [p.detach().clone() for p in agent.target.parameters()]
    agent.update(batch)
    online_after = [p.detach().clone() for p in agent.online.parameters()]
    moved = 0
    for before, online, target in zip(target_before, online_after, agent.target.parameters(), strict=True):
        expected = before + 0.1 * (online - before)
        torch.testing.assert_close(target.detach(), expected, rtol=0, atol=1e-6)
        moved += int(not torch.equal(before, target.detach()))
    assert moved == len(target_before)  # every target tensor moved
    if shared_encoder:
        assert agent.actor.encoder is agent.critic.encoder
        assert agent.target_actor.encoder is agent.target_critic.encoder
        encoder_ids = {id(p) for p in agent.critic.encoder.parameters()}
        actor_ids = {id(p) for g in agent.actor_optimizer.param_groups for p in g["params"]}
        assert not encoder_ids & actor_ids  # the actor's loss never steps the shared LSTM


def test_policy_frequency_delays_actor_and_targets() -> None:
    agent = DDPGAgent(replace(TINY, policy_frequency=2))
    batch, _ = toy_batch(agent.cfg, agent.cfg.batch_size, np.random.default_rng(2))
    assert "actor_loss" in agent.update(batch)  # update 0
    target = [p.detach().clone() for p in agent.target.parameters()]
    info = agent.update(batch)  # update 1: critic only
    assert "actor_loss" not in info
    assert all(torch.equal(a, b) for a, b in zip(target, agent.target.parameters(), strict=True))


def _td_inputs(cfg: DDPGConfig, rng: np.random.Generator) -> tuple[torch.Tensor, ...]:
    batch, _ = toy_batch(cfg, cfg.batch_size, rng)
    reward = torch.from_numpy(batch.reward)
    not_done = torch.ones_like(reward)  # not terminal: the target networks' Q' enters y
    return (reward, not_done, torch.from_numpy(batch.next_depth), torch.from_numpy(batch.next_velocity),
            torch.from_numpy(batch.next_target))


def test_td_target_takes_the_smaller_twin_q_and_smooths_reproducibly() -> None:
    cfg = replace(TINY, twin_critics=True, target_noise_sigma=0.0, gamma=0.9)
    agent = DDPGAgent(cfg)
    reward, not_done, next_depth, next_velocity, next_target = _td_inputs(cfg, np.random.default_rng(3))
    with torch.no_grad():
        feature = agent.target_critic.encoder(next_depth)
        mu = agent.target_actor.head(feature, next_velocity, next_target)
        q1 = agent.target_critic.head(feature, next_velocity, next_target, mu)
        q2 = agent.target_critic.twin_head(feature, next_velocity, next_target, mu)
    assert not torch.equal(q1, q2)  # two independently initialised heads, so the min is not trivial
    y = agent.td_target(reward, not_done, next_depth, next_velocity, next_target)
    torch.testing.assert_close(y, reward + 0.9 * torch.minimum(q1, q2))
    single = DDPGAgent(replace(cfg, twin_critics=False))
    assert single.critic.twin_head is None
    torch.testing.assert_close(single.td_target(reward, not_done, next_depth, next_velocity, next_target),
                               reward + 0.9 * q1)

    smoothed = replace(cfg, target_noise_sigma=0.3, target_noise_clip=0.2)
    a, b = DDPGAgent(smoothed), DDPGAgent(smoothed)
    inputs = (reward, not_done, next_depth, next_velocity, next_target)
    y_a, y_b = a.td_target(*inputs), b.td_target(*inputs)
    torch.testing.assert_close(y_a, y_b, rtol=0, atol=0)  # the same seed draws the same smoothing noise
    assert not torch.equal(y_a, y)  # the noise moved the target action, so Q' changed
    assert not torch.equal(a.td_target(*inputs), y_a)  # and each call draws anew


def test_exploration_noise_schedule_and_kinds() -> None:
    cfg = replace(TINY, learning_starts=100, noise_sigma_start=0.4, noise_sigma_end=0.1, noise_decay_steps=1000)
    agent = DDPGAgent(cfg)
    assert agent.noise.sigma(0) == pytest.approx(0.4)
    assert agent.noise.sigma(100) == pytest.approx(0.4)
    assert agent.noise.sigma(600) == pytest.approx(0.25)
    assert agent.noise.sigma(5000) == pytest.approx(0.1)
    white = np.array([agent.noise.sample(100) for _ in range(4000)])
    assert white.std() == pytest.approx(0.4, rel=0.05)
    assert abs(np.corrcoef(white[:-1, 0], white[1:, 0])[0, 1]) < 0.06
    ou = DDPGAgent(replace(cfg, noise_kind="ou", ou_theta=0.15))
    walk = np.array([ou.noise.sample(100) for _ in range(4000)])
    assert np.corrcoef(walk[:-1, 0], walk[1:, 0])[0, 1] > 0.8  # OU noise is correlated in time
    ou.reset_noise()
    assert np.all(ou.noise.ou_state == 0.0)

    obs = random_observation(cfg, np.random.default_rng(3))
    actions = np.array([agent.explore(obs) for _ in range(150)])
    assert agent.env_steps == 150
    assert actions.min() >= -1.0 and actions.max() <= 1.0
    assert actions[:100].std() > 0.5  # uniform random before learning_starts (std 0.577)


def test_updates_due_keeps_the_update_to_data_ratio() -> None:
    agent = DDPGAgent(replace(TINY, learning_starts=10, update_to_data=0.5))
    agent.env_steps = 10
    assert agent.updates_due() == 0
    agent.env_steps = 31
    assert agent.updates_due() == 10
    agent.update_steps = 10
    assert agent.updates_due() == 0


def test_averaged_actor_trails_the_online_actor_and_is_what_acts(tmp_path: Path) -> None:
    cfg = replace(TINY, actor_average_tau=0.25, learning_starts=0)
    agent = DDPGAgent(cfg)
    rng = np.random.default_rng(3)
    batch, _ = toy_batch(cfg, cfg.batch_size, rng)
    agent.update(batch)  # online moves away from the average first, so the check below is not trivial
    averaged_before = [p.detach().clone() for p in agent.averaged_actor.parameters()]
    agent.update(batch)
    moved = 0
    for before, online, averaged in zip(averaged_before, agent.actor.parameters(),
                                        agent.averaged_actor.parameters(), strict=True):
        torch.testing.assert_close(averaged, before + 0.25 * (online.detach() - before), rtol=0, atol=1e-6)
        moved += int(not torch.equal(before, averaged))
    assert moved == len(averaged_before)  # encoder and head both averaged
    assert agent.averaged_actor.encoder is not agent.critic.encoder  # its own averaged copy of the LSTM
    obs = random_observation(cfg, rng)
    with torch.no_grad():
        online_action = agent.actor(*(torch.from_numpy(obs[k])[None] for k in ("depth", "velocity", "target")))
        averaged_action = agent.averaged_actor(*(torch.from_numpy(obs[k])[None] for k in ("depth", "velocity",
                                                                                          "target")))
    assert not torch.allclose(online_action, averaged_action)
    np.testing.assert_allclose(agent.act(obs), averaged_action[0].numpy(), atol=1e-7)
    # Exploration follows the online actor (plus noise): sigma 0 leaves it bare.
    quiet = DDPGAgent(replace(cfg, noise_sigma_start=0.0, noise_sigma_end=0.0))
    quiet.online.load_state_dict(agent.online.state_dict())
    np.testing.assert_allclose(quiet.explore(obs), np.clip(online_action[0].numpy(), -1, 1), atol=1e-7)
    # The average survives a checkpoint; off (tau 0), act() is the online actor's.
    agent.save(tmp_path / "agent.pt")
    restored = DDPGAgent.load(tmp_path / "agent.pt")
    for a, b in zip(agent.averaged_actor.state_dict().values(), restored.averaged_actor.state_dict().values(),
                    strict=True):
        assert torch.equal(a, b)
    plain = DDPGAgent(replace(cfg, actor_average_tau=0.0))
    assert plain.averaged_actor is None and plain.deployed_actor is plain.actor


def test_mirror_probability_trains_on_the_reflected_batch() -> None:
    # Target smoothing off, so the only draw from the agent's generator is the mirror mask.
    cfg = replace(TINY, target_noise_sigma=0.0)
    batch, _ = toy_batch(cfg, cfg.batch_size, np.random.default_rng(5))
    always = DDPGAgent(replace(cfg, mirror_probability=1.0))
    by_hand = DDPGAgent(cfg)
    by_hand.online.load_state_dict(always.online.state_dict())
    by_hand.target.load_state_dict(always.target.state_dict())
    assert always.update(batch) == by_hand.update(mirror_rows(batch, np.ones(cfg.batch_size, dtype=bool)))
    for a, b in zip(always.online.state_dict().values(), by_hand.online.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    # At 0.5 the rows come from the agent's seeded generator: a fresh agent draws them first.
    half = DDPGAgent(replace(cfg, mirror_probability=0.5))
    by_hand = DDPGAgent(cfg)
    by_hand.online.load_state_dict(half.online.state_dict())
    by_hand.target.load_state_dict(half.target.state_dict())
    rows = np.random.default_rng(cfg.seed).random(cfg.batch_size) < 0.5
    assert 0 < rows.sum() < cfg.batch_size
    assert half.update(batch) == by_hand.update(mirror_rows(batch, rows))
    with pytest.raises(ValueError, match="mirror_probability"):
        DDPGConfig(mirror_probability=1.5)


def test_checkpoint_round_trip_resumes_exactly(tmp_path: Path) -> None:
    cfg = replace(TINY, noise_kind="ou", learning_starts=3)
    agent = DDPGAgent(cfg)
    rng = np.random.default_rng(4)
    train, _ = toy_batch(cfg, 256, rng)
    for _ in range(5):
        agent.update(subset(train, rng.integers(0, 256, cfg.batch_size)))
    obs = random_observation(cfg, rng)
    for _ in range(6):
        agent.explore(obs)
    path = tmp_path / "agent.pt"
    agent.save(path)
    restored = DDPGAgent.load(path)
    assert restored.cfg == cfg
    assert (restored.env_steps, restored.update_steps) == (agent.env_steps, agent.update_steps)
    for _ in range(50):
        o = random_observation(cfg, rng)
        np.testing.assert_array_equal(restored.act(o), agent.act(o))
    # Resume: the same batch and the same noise draws give bit-identical networks and actions.
    batch = subset(train, np.arange(cfg.batch_size))
    assert restored.update(batch) == agent.update(batch)
    for a, b in zip(agent.online.state_dict().values(), restored.online.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    for a, b in zip(agent.target.state_dict().values(), restored.target.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    np.testing.assert_array_equal(restored.explore(obs), agent.explore(obs))


def test_load_rejects_what_is_not_a_checkpoint(tmp_path: Path) -> None:
    bad = tmp_path / "notes.txt"
    bad.write_text("hello")
    with pytest.raises(ValueError, match=r"notes\.txt"):
        DDPGAgent.load(bad)
    with pytest.raises(FileNotFoundError, match=r"missing\.pt"):
        DDPGAgent.load(tmp_path / "missing.pt")
    other = tmp_path / "other.pt"
    torch.save({"format": "something-else"}, other)
    with pytest.raises(ValueError, match="not a snakefly DDPG checkpoint"):
        DDPGAgent.load(other)


def test_config_rejects_bad_values_by_name() -> None:
    with pytest.raises(ValueError, match="gamma"):
        DDPGConfig(gamma=1.0)
    with pytest.raises(ValueError, match="encoder"):
        DDPGConfig(encoder="resnet")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="batch_size"):
        DDPGConfig(batch_size=0)


# ---- replay buffer ---------------------------------------------------------------------------------

def tagged_obs(episode: int, step: int) -> dict[str, np.ndarray]:
    """An observation that says which episode and step it came from."""
    return {"depth": np.full((2, 3, 4), (episode * 16 + step) % 256, dtype=np.uint8),
            "velocity": np.array([episode, step], dtype=np.float32),
            "target": np.array([step], dtype=np.float32)}


def fill(buffer: ReplayBuffer, lengths: list[int], truncate_last: bool = True) -> None:
    for episode, length in enumerate(lengths):
        for step in range(length):
            last = step == length - 1
            terminated = last and not (truncate_last and episode % 2 == 1)
            truncated = last and not terminated
            buffer.add(tagged_obs(episode, step), np.array([episode, step], dtype=np.float32), float(step),
                       tagged_obs(episode, step + 1), terminated, truncated)


def check_batch(batch: Batch, lengths: list[int]) -> None:
    assert batch.depth.dtype == np.uint8 and batch.next_depth.dtype == np.uint8
    for i in range(len(batch.reward)):
        episode, step = batch.velocity[i]
        # s' is the step after s in the same episode, also at an episode's last step.
        np.testing.assert_array_equal(batch.next_velocity[i], [episode, step + 1])
        assert batch.next_depth[i, 0, 0, 0] == (int(episode) * 16 + int(step) + 1) % 256
        np.testing.assert_array_equal(batch.action[i], [episode, step])
        assert batch.reward[i] == step
        last = step == lengths[int(episode)] - 1
        assert batch.terminated[i] == float(last and int(episode) % 2 == 0)  # odd episodes were truncated


def test_replay_next_observations_across_episode_boundaries() -> None:
    lengths = [5, 3, 1, 4, 2]
    buffer = ReplayBuffer(100, (2, 3, 4), velocity_dim=2, target_dim=1, seed=0)
    fill(buffer, lengths)
    assert len(buffer) == sum(lengths)
    batch = buffer.sample(500)
    check_batch(batch, lengths)
    # Every transition is reachable.
    assert {tuple(v) for v in batch.velocity} == {(e, s) for e, n in enumerate(lengths) for s in range(n)}
    # Storage: one slot per step plus one per episode end, depth as uint8.
    assert buffer._depth.dtype == np.uint8
    assert buffer._pos == sum(lengths) + len(lengths)


def test_replay_wraps_around_without_pairing_stale_slots() -> None:
    lengths = [7, 4, 6, 3, 5, 8]
    buffer = ReplayBuffer(11, (2, 3, 4), velocity_dim=2, target_dim=1, seed=1)
    fill(buffer, lengths)
    batch = buffer.sample(400)
    check_batch(batch, lengths)
    episodes = {int(e) for e in batch.velocity[:, 0]}
    assert episodes <= {4, 5}  # only the newest 11 slots survive
    assert 5 in episodes
    assert len(buffer) <= 10


def test_replay_rejects_a_broken_sequence() -> None:
    buffer = ReplayBuffer(10, (2, 3, 4), velocity_dim=2, target_dim=1)
    buffer.add(tagged_obs(0, 0), np.zeros(2), 0.0, tagged_obs(0, 1), False, False)
    with pytest.raises(ValueError, match="next_obs"):
        buffer.add(tagged_obs(0, 5), np.zeros(2), 0.0, tagged_obs(0, 6), False, False)
    with pytest.raises(ValueError, match="uint8"):
        buffer.add(tagged_obs(0, 1), np.zeros(2), 0.0, {**tagged_obs(0, 2), "depth": np.zeros((2, 3, 4))},
                   False, False)
    with pytest.raises(ValueError, match="no transition"):
        ReplayBuffer(10, (2, 3, 4), 2, 1).sample(4)


def test_load_weights_starts_a_fine_tune_from_another_runs_networks(tmp_path: Path) -> None:
    source = DDPGAgent(TINY)
    rng = np.random.default_rng(5)
    train, _ = toy_batch(TINY, 256, rng)
    for _ in range(5):
        source.update(subset(train, rng.integers(0, 256, TINY.batch_size)))
    path = tmp_path / "source.pt"
    source.save(path)

    # Other learning rates and noise, same networks: the weights come over, the counters and optimizers do not.
    tuned = DDPGAgent(replace(TINY, actor_lr=1e-5, critic_lr=2e-5, noise_sigma_start=0.1, learning_starts=50,
                              seed=8))
    assert not tuned.warm_started
    tuned.load_weights(path)
    assert tuned.warm_started and (tuned.env_steps, tuned.update_steps) == (0, 0)
    assert tuned.actor_optimizer.param_groups[0]["lr"] == 1e-5
    for o in (random_observation(TINY, rng) for _ in range(20)):
        np.testing.assert_array_equal(tuned.act(o), source.act(o))
    for a, b in zip(source.target.state_dict().values(), tuned.target.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    # A warm start explores around its actor from the first step (no uniform-random warm-up) ...
    obs = random_observation(TINY, rng)
    steps = np.stack([tuned.explore(obs) for _ in range(30)])
    assert np.abs(steps - tuned.act(obs)).max() < 0.6  # sigma 0.1 noise, not uniform on [-1, 1]
    # ... and keeps doing so after a save and load (a resumed fine-tune).
    tuned.save(tmp_path / "tuned.pt")
    assert DDPGAgent.load(tmp_path / "tuned.pt").warm_started

    with pytest.raises(ValueError, match=r"lstm_hidden = 16.*32"):
        DDPGAgent(replace(TINY, lstm_hidden=32)).load_weights(path)


def _paired_batch(cfg: DDPGConfig, n: int, rng: np.random.Generator) -> Batch:
    """The one-step task, each transition's next observation another random one (what CAPS's L_T compares)."""
    batch, _ = toy_batch(cfg, n, rng)
    following, _ = toy_batch(cfg, n, rng)
    return replace(batch, next_depth=following.depth, next_velocity=following.velocity,
                   next_target=following.target)


def _actions(agent: DDPGAgent, depth: np.ndarray, velocity: np.ndarray, target: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return agent.actor(torch.from_numpy(depth), torch.from_numpy(velocity), torch.from_numpy(target)).numpy()


def test_caps_regularisers_make_the_actor_smoother() -> None:
    """CAPS's temporal term pulls mu(s_t) and mu(s_t+1) together, its spatial term flattens mu around s; both
    against the same seed's plain run, measured on held-out states."""
    rng = np.random.default_rng(3)
    train = _paired_batch(TINY, 1000, rng)
    held_out = _paired_batch(TINY, 256, rng)

    def trained(**caps: float) -> tuple[DDPGAgent, dict[str, float]]:
        agent = DDPGAgent(replace(TINY, **caps))
        draw = np.random.default_rng(4)
        info: dict[str, float] = {}
        for _ in range(300):
            info = agent.update(subset(train, draw.integers(0, 1000, TINY.batch_size)))
        return agent, info

    def temporal_gap(agent: DDPGAgent) -> float:
        now = _actions(agent, held_out.depth, held_out.velocity, held_out.target)
        following = _actions(agent, held_out.next_depth, held_out.next_velocity, held_out.next_target)
        return float(np.linalg.norm(now - following, axis=1).mean())

    def sensitivity(agent: DDPGAgent) -> float:
        nudged = held_out.target + np.float32(0.1) * np.random.default_rng(5).standard_normal(
            held_out.target.shape).astype(np.float32)
        return float(np.linalg.norm(_actions(agent, held_out.depth, held_out.velocity, nudged)
                                    - _actions(agent, held_out.depth, held_out.velocity, held_out.target),
                                    axis=1).mean())

    plain, plain_info = trained()
    temporal, temporal_info = trained(caps_temporal_weight=2.0)
    spatial, spatial_info = trained(caps_spatial_weight=2.0, caps_spatial_sigma=0.1)
    assert "caps_temporal" not in plain_info and "caps_spatial" not in plain_info
    assert temporal_info["caps_temporal"] >= 0 and spatial_info["caps_spatial"] >= 0
    assert temporal_gap(plain) > 0.2  # the task wants different actions for different states
    assert temporal_gap(temporal) < 0.6 * temporal_gap(plain), (temporal_gap(temporal), temporal_gap(plain))
    assert sensitivity(spatial) < 0.8 * sensitivity(plain), (sensitivity(spatial), sensitivity(plain))
    with pytest.raises(ValueError, match="caps_temporal_weight"):
        DDPGConfig(caps_temporal_weight=-1.0)
