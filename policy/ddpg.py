"""DDPG (Lillicrap et al., 2016) over the paper's LSTM actor-critic, CleanRL style, top to bottom.

With TD3's three fixes (Fujimoto et al., 2018) as switches, on by default: clipped double Q
(cfg.twin_critics), target policy smoothing (cfg.target_noise_sigma) and delayed actor updates
(cfg.policy_frequency). Plain DDPG (all three off: twin_critics False, target_noise_sigma 0,
policy_frequency 1) trained here with evaluation success swinging by 50 points between checkpoints
(docs/training.md); the fixes target exactly the critic's overestimation behind such swings.

One `DDPGAgent` holds the online and target networks, the two Adam optimizers, the exploration noise,
the step counters and, when cfg.actor_average_tau > 0, a slow Polyak average of the actor's weights that
`act` (evaluation) and export use while exploration keeps the online actor. The training loop (the CLI)
owns the env and the `ReplayBuffer` and calls:

    action = agent.explore(obs)                  # uniform random until learning_starts, then actor + noise
    buffer.add(obs, action, reward, next_obs, terminated, truncated)
    for _ in range(agent.updates_due()):         # keeps updates / env steps at cfg.update_to_data
        agent.update(buffer.sample(cfg.batch_size))
    agent.reset_noise()                          # at each episode start (OU noise)

Encoder sharing (cfg.shared_encoder, default on): the actor reads the critic's LSTM feature, and only
the critic's loss trains the LSTM; the actor's loss sees a detached feature (as in SAC-AE and DrQ).
The LSTM is nearly all of an update's cost, and sharing halves it: one online forward and backward and
one target forward per update, against two and two with separate encoders. Letting the actor's
gradient into a shared encoder too would let the actor move the critic's features to please the
critic, which destabilises DDPG; hence critic-only. With cfg.shared_encoder False each network has
its own LSTM (the DDPG paper's layout), for comparison.
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from policy.augment import mirror_rows
from policy.config import RewardConfig
from policy.networks import ENCODER_KINDS, Actor, ActorHead, Critic, CriticHead, DepthLSTMEncoder, EncoderKind
from policy.replay import Batch, Observation
from sim.validation import require_fields_positive, require_non_negative, require_whole_number

NoiseKind = Literal["gaussian", "ou"]
NOISE_KINDS: tuple[NoiseKind, ...] = ("gaussian", "ou")
ACTION_DIM = 2
CHECKPOINT_FORMAT = "snakefly-ddpg-checkpoint"
CHECKPOINT_VERSION = 1


NETWORK_SHAPE_FIELDS: tuple[str, ...] = ("stack_k", "depth_height_px", "depth_width_px", "velocity_dim", "target_dim",
                                         "velocity_scale_mps", "target_scale", "encoder", "lstm_hidden", "head_hidden",
                                         "shared_encoder", "twin_critics")
"""DDPGConfig fields that fix the networks' inputs and layers: two runs sharing them can share weights."""


@dataclass(frozen=True)
class DDPGConfig:
    """Every hyperparameter of the agent, with the observation sizes it is built for.

    Defaults chosen by measurement (`python benchmarks/train.py`, 2-core Xeon shared with other work,
    load ~2; best round of 5 x 20 updates at batch 128, k = 4, LSTM(128), shared encoder unless said):
    flattened 64x48 frames 64 ms per update, 64x48 through the one-conv encoder 26 ms, flattened 32x24
    15-19 ms, 32x24 conv 12-17 ms (the same within the noise), 32x24 with separate actor and critic
    LSTMs 26 ms, 32x24 on 1 thread 23-32 ms, 32x12 on 1 thread 18 ms, k = 6 at 32x12 on 1 thread 36 ms.
    The update sets the training time, and its cost follows the pixels the LSTM reads and its steps, so:
    - 32x12 flattened frames (the camera at 120 deg hfov): the scenes are flown at one altitude, so
      rows matter less than columns; at 3.75 deg per column a 2.55 m prism 5 m away is still ~8 px wide.
      Half of 32x24's cost on one thread.
    - k = 4: the LSTM's recurrence is paid per frame (k = 6 doubled the update); the wide field of
      view, not a longer history, keeps a passed obstacle in sight.
    - shared encoder: 45 % cheaper than separate LSTMs (see the module docstring).
    - twin critics: a second small head on the shared feature, ~15 % on top.
    - update_to_data 1: at ~20-30 ms per update plus ~2 ms per env step and ~1 ms per action, 2 hours
      hold ~250-350k env steps and as many updates, more than DDPG needs on tasks this size.
    """

    seed: int = 1
    """Seed of the network initialisation (torch.manual_seed) and of the agent's numpy generator (noise)."""
    stack_k: int = 4
    """Depth frames per observation (oldest first); the LSTM runs over them each step."""
    depth_height_px: int = 12
    """Depth image height, pixels (must equal the camera's height_px)."""
    depth_width_px: int = 32
    """Depth image width, pixels (must equal the camera's width_px)."""
    velocity_dim: int = 2
    """Length of the velocity observation (2: route-plane vx, vy; 3 with vz)."""
    target_dim: int = 2
    """Length of the target observation: 2 for the unit vector to the destination, 1 for the distance."""
    velocity_scale_mps: float = 2.0
    """Velocity is divided by this inside the networks (about the speed limit, so inputs stay near [-1, 1])."""
    target_scale: float = 1.0
    """Target is multiplied by this inside the networks (1 for the unit vector, 1 / 20 m for the distance)."""
    encoder: EncoderKind = "flat"
    """Per-frame encoder before the LSTM: 'flat' (pixels as a vector) or 'conv' (one stride-4 convolution)."""
    lstm_hidden: int = 128
    """LSTM hidden size: the width of the fused depth feature."""
    head_hidden: int = 256
    """Width of the two hidden layers of the actor and critic heads."""
    shared_encoder: bool = True
    """Actor reads the critic's LSTM feature (detached), halving the LSTM's cost; False: separate LSTMs."""
    gamma: float = 0.99
    """Discount factor per env step (a 10 s horizon at 10 Hz)."""
    tau: float = 0.005
    """Polyak rate of the target networks: target <- tau * online + (1 - tau) * target."""
    actor_average_tau: float = 0.0
    """Polyak rate per actor update of a slow average of the actor's weights, used to evaluate and export; 0: off."""
    mirror_probability: float = 0.0
    """Chance that each sampled transition is reflected across the route's axis (policy/augment.py); 0: off."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critic (and of the shared LSTM)."""
    batch_size: int = 128
    """Transitions per update."""
    buffer_size: int = 200_000
    """Replay capacity in observation slots (a 4x24x32 uint8 stack is 3 KB: 0.6 GB at 200k)."""
    learning_starts: int = 2_000
    """Env steps of uniform random actions before the actor (plus noise) acts and updates begin."""
    update_to_data: float = 1.0
    """Gradient updates per env step after learning_starts (may be fractional, e.g. 0.5)."""
    policy_frequency: int = 2
    """Actor and target updates happen on every policy_frequency-th critic update (CleanRL's delay)."""
    twin_critics: bool = True
    """TD3's clipped double Q: two critic heads on the shared feature, the TD target takes their minimum."""
    target_noise_sigma: float = 0.2
    """TD3's target policy smoothing: Gaussian noise (action units) on mu'(s') in the TD target; 0 turns it off."""
    target_noise_clip: float = 0.5
    """The target policy noise is clipped to +- this (action units)."""
    noise_kind: NoiseKind = "gaussian"
    """Exploration noise added to the actor's action: 'gaussian' (independent) or 'ou' (Ornstein-Uhlenbeck)."""
    noise_sigma_start: float = 0.3
    """Noise standard deviation (action units, [-1, 1]) at learning_starts."""
    noise_sigma_end: float = 0.05
    """Noise standard deviation after noise_decay_steps env steps (linear decay between)."""
    noise_decay_steps: int = 100_000
    """Env steps over which the noise decays, counted from learning_starts."""
    ou_theta: float = 0.15
    """OU noise mean reversion per env step (only for noise_kind 'ou')."""
    caps_temporal_weight: float = 0.0
    """lambda_T of CAPS (Mysore et al., 2021): actor loss + lambda_T * mean |mu(s_t) - mu(s_t+1)|; 0: off."""
    caps_spatial_weight: float = 0.0
    """lambda_S of CAPS: actor loss + lambda_S * mean |mu(s) - mu(s~)|, s~ = s + noise of caps_spatial_sigma; 0: off."""
    caps_spatial_sigma: float = 0.05
    """CAPS's perturbation: Gaussian std on the actor's inputs in the networks' units (feature, velocity / scale,
    target * scale)."""
    max_grad_norm: float = 10.0
    """Gradient norm clip for actor and critic (0 turns clipping off); guards the LSTM against spikes."""
    update_threads: int = 2
    """torch threads during an update (the machine's two cores)."""
    inference_threads: int = 1
    """torch threads for batch-1 acting (more threads only add overhead at batch 1)."""

    def __post_init__(self) -> None:
        positive_ints = ("stack_k", "depth_height_px", "depth_width_px", "velocity_dim", "target_dim",
                         "lstm_hidden", "head_hidden", "batch_size", "buffer_size", "policy_frequency",
                         "noise_decay_steps", "update_threads", "inference_threads")
        for name in positive_ints:
            require_whole_number("DDPGConfig", name, getattr(self, name), minimum=1)
        for name in ("seed", "learning_starts"):
            require_whole_number("DDPGConfig", name, getattr(self, name), minimum=0)
        require_fields_positive(self, ("velocity_scale_mps", "target_scale", "actor_lr", "critic_lr", "tau"))
        for name in ("update_to_data", "noise_sigma_start", "noise_sigma_end", "ou_theta", "max_grad_norm",
                     "target_noise_sigma", "target_noise_clip", "actor_average_tau", "caps_temporal_weight",
                     "caps_spatial_weight", "caps_spatial_sigma"):
            require_non_negative("DDPGConfig", name, getattr(self, name))
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"DDPGConfig.gamma = {self.gamma!r}: must be in [0, 1)")
        if self.tau > 1.0:
            raise ValueError(f"DDPGConfig.tau = {self.tau!r}: must be in (0, 1]")
        if not 0.0 <= self.mirror_probability <= 1.0:
            raise ValueError(f"DDPGConfig.mirror_probability = {self.mirror_probability!r}: must be in [0, 1] "
                             f"(0 turns mirror augmentation off)")
        if self.actor_average_tau > 1.0:
            raise ValueError(f"DDPGConfig.actor_average_tau = {self.actor_average_tau!r}: must be in [0, 1] "
                             f"(0 turns the averaged actor off)")
        if self.encoder not in ENCODER_KINDS:
            raise ValueError(f"DDPGConfig.encoder = {self.encoder!r}: use one of {', '.join(ENCODER_KINDS)}")
        if self.noise_kind not in NOISE_KINDS:
            raise ValueError(f"DDPGConfig.noise_kind = {self.noise_kind!r}: use one of {', '.join(NOISE_KINDS)}")

    @property
    def depth_shape(self) -> tuple[int, int, int]:
        """(k, H, W) of the depth observation."""
        return self.stack_k, self.depth_height_px, self.depth_width_px

    @classmethod
    def for_rewards(cls, rewards: RewardConfig, distance_scale_m: float = 20.0, **overrides: Any) -> DDPGConfig:
        """A config whose target input matches a reward variant (unit vector or distance), plus overrides."""
        target_scale = 1.0 if rewards.target_encoding == "unit_vector" else 1.0 / distance_scale_m
        return replace(cls(target_dim=rewards.target_dim, target_scale=target_scale), **overrides)


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run a block with n intra-op torch threads, then restore the previous count (torch's setting is global)."""
    previous = torch.get_num_threads()
    if previous != n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if previous != n:
            torch.set_num_threads(previous)


class ExplorationNoise:
    """Gaussian or Ornstein-Uhlenbeck action noise whose sigma decays linearly with the env step."""

    def __init__(self, cfg: DDPGConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng
        self.ou_state = np.zeros(ACTION_DIM)

    def sigma(self, env_step: int) -> float:
        """Standard deviation at an env step: sigma_start at learning_starts, sigma_end after the decay."""
        c = self.cfg
        progress = min(max(env_step - c.learning_starts, 0) / c.noise_decay_steps, 1.0)
        return c.noise_sigma_start + progress * (c.noise_sigma_end - c.noise_sigma_start)

    def sample(self, env_step: int) -> np.ndarray:
        """One noise vector (ACTION_DIM,)."""
        sigma = self.sigma(env_step)
        white = self.rng.standard_normal(ACTION_DIM)
        if self.cfg.noise_kind == "gaussian":
            return sigma * white
        # OU with unit time step; its stationary std is sigma / sqrt(theta (2 - theta)).
        self.ou_state = self.ou_state - self.cfg.ou_theta * self.ou_state + sigma * white
        return self.ou_state.copy()

    def reset(self) -> None:
        """Start a new episode's noise process (OU restarts from 0)."""
        self.ou_state = np.zeros(ACTION_DIM)


def _obs_tensors(obs: Observation) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One observation as a batch of one."""
    depth = torch.from_numpy(np.ascontiguousarray(obs["depth"], dtype=np.uint8))[None]
    velocity = torch.from_numpy(np.asarray(obs["velocity"], dtype=np.float32))[None]
    target = torch.from_numpy(np.asarray(obs["target"], dtype=np.float32))[None]
    return depth, velocity, target


class DDPGAgent:
    """Online and target actor-critic, optimizers, exploration noise and step counters."""

    def __init__(self, cfg: DDPGConfig) -> None:
        self.cfg = cfg
        torch.manual_seed(cfg.seed)  # the networks' initialisation; nothing else draws from torch's RNG

        def encoder() -> DepthLSTMEncoder:
            return DepthLSTMEncoder(cfg.stack_k, cfg.depth_height_px, cfg.depth_width_px, cfg.encoder,
                                    cfg.lstm_hidden)

        head_sizes = dict(feature_dim=cfg.lstm_hidden, velocity_dim=cfg.velocity_dim, target_dim=cfg.target_dim,
                          hidden=cfg.head_hidden, action_dim=ACTION_DIM, velocity_scale_mps=cfg.velocity_scale_mps,
                          target_scale=cfg.target_scale)
        critic_encoder = encoder()
        actor_encoder = critic_encoder if cfg.shared_encoder else encoder()
        self.actor = Actor(actor_encoder, ActorHead(**head_sizes))
        self.critic = Critic(critic_encoder, CriticHead(**head_sizes),
                             CriticHead(**head_sizes) if cfg.twin_critics else None)
        # One container for both, so that deepcopy keeps a shared encoder shared in the targets and
        # parameters() lists it once (the Polyak update walks both containers in step).
        self.online = nn.ModuleDict({"actor": self.actor, "critic": self.critic})
        self.target = copy.deepcopy(self.online).requires_grad_(False)
        self.target_actor: Actor = self.target["actor"]
        self.target_critic: Critic = self.target["critic"]
        # The averaged actor is the policy this agent deploys when cfg.actor_average_tau > 0: DDPG's online
        # actor swings between neighbouring checkpoints (ts3 17-97 % 10 000 steps apart, docs/training.md),
        # and a slow average of its weights (Polyak averaging, as in Nikishin et al. 2018's SWA for RL) is
        # steadier. Its own copy of the encoder, averaged too, so the average is one consistent network.
        self.averaged_actor: Actor | None = (copy.deepcopy(self.actor).requires_grad_(False)
                                             if cfg.actor_average_tau > 0 else None)

        actor_params = self.actor.head.parameters() if cfg.shared_encoder else self.actor.parameters()
        self.actor_optimizer = torch.optim.Adam(actor_params, lr=cfg.actor_lr)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)

        self.rng = np.random.default_rng(cfg.seed)
        self.noise = ExplorationNoise(cfg, self.rng)
        self.env_steps = 0
        """Actions taken through `explore` (the env steps of training)."""
        self.update_steps = 0
        """Critic updates done."""
        self.warm_started = False
        """True once `load_weights` gave the networks a trained start: exploration then never acts at random."""

    # ---- acting -------------------------------------------------------------------------------------

    @property
    def deployed_actor(self) -> Actor:
        """The actor that evaluation and export use: the averaged one when it is on, else the online one."""
        return self.averaged_actor if self.averaged_actor is not None else self.actor

    def act(self, obs: Observation) -> np.ndarray:
        """The deterministic action (ACTION_DIM,) in [-1, 1] of the deployed actor for one observation."""
        return self._act_with(self.deployed_actor, obs)

    def _act_with(self, actor: Actor, obs: Observation) -> np.ndarray:
        with torch_threads(self.cfg.inference_threads), torch.no_grad():
            return actor(*_obs_tensors(obs))[0].numpy().astype(np.float32)

    def explore(self, obs: Observation) -> np.ndarray:
        """A training action: uniform random before learning_starts, then online actor + decaying noise, clipped."""
        if self.env_steps < self.cfg.learning_starts and not self.warm_started:
            action = self.rng.uniform(-1.0, 1.0, ACTION_DIM)
        else:
            action = np.clip(self._act_with(self.actor, obs) + self.noise.sample(self.env_steps), -1.0, 1.0)
        self.env_steps += 1
        return action.astype(np.float32)

    def reset_noise(self) -> None:
        """Call at every episode start."""
        self.noise.reset()

    def updates_due(self) -> int:
        """Updates to run now so that update_steps keeps up with update_to_data * (env_steps - learning_starts)."""
        wanted = math.floor(max(self.env_steps - self.cfg.learning_starts, 0) * self.cfg.update_to_data)
        return max(wanted - self.update_steps, 0)

    # ---- learning -----------------------------------------------------------------------------------

    def update(self, batch: Batch) -> dict[str, float]:
        """One DDPG update: the critic's TD step, then (every policy_frequency) the actor and the targets."""
        cfg = self.cfg
        if cfg.mirror_probability > 0:  # no draw when off, so runs without it keep their noise sequence
            batch = mirror_rows(batch, self.rng.random(batch.reward.shape[0]) < cfg.mirror_probability)
        with torch_threads(cfg.update_threads):
            depth = torch.from_numpy(batch.depth)
            velocity = torch.from_numpy(batch.velocity)
            target = torch.from_numpy(batch.target)
            action = torch.from_numpy(batch.action)
            reward = torch.from_numpy(batch.reward)
            not_done = 1.0 - torch.from_numpy(batch.terminated)
            next_velocity = torch.from_numpy(batch.next_velocity)
            next_target = torch.from_numpy(batch.next_target)

            next_depth = torch.from_numpy(batch.next_depth)
            y = self.td_target(reward, not_done, next_depth, next_velocity, next_target)

            feature = self.critic.encoder(depth)
            q = self.critic.head(feature, velocity, target, action)
            critic_loss = nn.functional.mse_loss(q, y)
            if cfg.twin_critics:
                critic_loss = critic_loss + nn.functional.mse_loss(
                    self.critic.twin_head(feature, velocity, target, action), y)
            self.critic_optimizer.zero_grad()
            critic_loss.backward()
            if cfg.max_grad_norm > 0:
                nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.max_grad_norm)
            self.critic_optimizer.step()
            info = {"critic_loss": float(critic_loss.detach()), "q_mean": float(q.detach().mean())}

            if self.update_steps % cfg.policy_frequency == 0:
                # The critic's feature is detached: the actor's loss trains only the actor's own weights.
                critic_feature = feature.detach()
                actor_feature = critic_feature if cfg.shared_encoder else self.actor.encoder(depth)
                mu = self.actor.head(actor_feature, velocity, target)
                actor_loss = -self.critic.head(critic_feature, velocity, target, mu).mean()
                if cfg.caps_temporal_weight > 0 or cfg.caps_spatial_weight > 0:
                    smoothness = self._caps_losses(mu, actor_feature, velocity, target, next_depth, next_velocity,
                                                   next_target)
                    for name, (weight, loss) in smoothness.items():
                        actor_loss = actor_loss + weight * loss
                        info[name] = float(loss.detach())
                self.actor_optimizer.zero_grad()
                actor_loss.backward()
                if cfg.max_grad_norm > 0:
                    nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm)
                self.actor_optimizer.step()
                self._polyak_update()
                info["actor_loss"] = float(actor_loss.detach())
        self.update_steps += 1
        return info

    def _caps_losses(self, mu: torch.Tensor, feature: torch.Tensor, velocity: torch.Tensor, target: torch.Tensor,
                     next_depth: torch.Tensor, next_velocity: torch.Tensor, next_target: torch.Tensor) \
            -> dict[str, tuple[float, torch.Tensor]]:
        """CAPS's regularisers of the actor (Mysore et al., ICRA 2021), each (weight, mean Euclidean distance).

        Temporal L_T = |mu(s_t) - mu(s_t+1)|: consecutive states should get close actions (the depth feature of
        s_t+1 comes from the online encoder without gradient, as the actor's own feature does). Spatial
        L_S = |mu(s) - mu(s~)|: a state perturbed by Gaussian noise of caps_spatial_sigma in the networks'
        input units (feature, velocity / velocity scale, target * target scale) should get a close action.
        Noise is drawn from the agent's numpy generator, and only when the term is on.
        """
        cfg = self.cfg
        losses: dict[str, tuple[float, torch.Tensor]] = {}
        if cfg.caps_temporal_weight > 0:
            with torch.no_grad():
                encoder = self.critic.encoder if cfg.shared_encoder else self.actor.encoder
                next_feature = encoder(next_depth)
            mu_next = self.actor.head(next_feature, next_velocity, next_target)
            losses["caps_temporal"] = (cfg.caps_temporal_weight, torch.linalg.vector_norm(mu - mu_next, dim=1).mean())
        if cfg.caps_spatial_weight > 0:
            def noise(like: torch.Tensor, unit: float) -> torch.Tensor:
                draw = self.rng.normal(0.0, cfg.caps_spatial_sigma * unit, tuple(like.shape))
                return torch.from_numpy(draw.astype(np.float32))

            mu_near = self.actor.head(feature.detach() + noise(feature, 1.0),
                                      velocity + noise(velocity, cfg.velocity_scale_mps),
                                      target + noise(target, 1.0 / cfg.target_scale))
            losses["caps_spatial"] = (cfg.caps_spatial_weight, torch.linalg.vector_norm(mu - mu_near, dim=1).mean())
        return losses

    def td_target(self, reward: torch.Tensor, not_done: torch.Tensor, next_depth: torch.Tensor,
                  next_velocity: torch.Tensor, next_target: torch.Tensor) -> torch.Tensor:
        """y = r + gamma (1 - terminated) Q'(s', mu'(s') + eps), from the target networks, without gradient.

        With twin critics Q' is the smaller of the two target heads; eps is the clipped target policy
        noise (0 when target_noise_sigma is 0). Draws eps from the agent's generator when it is on.
        """
        cfg = self.cfg
        with torch.no_grad():
            next_feature = self.target_critic.encoder(next_depth)
            next_actor_feature = next_feature if cfg.shared_encoder else self.target_actor.encoder(next_depth)
            next_action = self.target_actor.head(next_actor_feature, next_velocity, next_target)
            if cfg.target_noise_sigma > 0:
                # TD3's target policy smoothing: Q' is read over a small neighbourhood of mu'(s'), so the
                # actor cannot exploit a narrow peak of the critic. Drawn from the agent's numpy generator
                # (torch's RNG is left to the initialisation), so a run stays repeatable.
                smoothing = self.rng.normal(0.0, cfg.target_noise_sigma, tuple(next_action.shape))
                smoothing = np.clip(smoothing, -cfg.target_noise_clip, cfg.target_noise_clip)
                next_action = (next_action + torch.from_numpy(smoothing.astype(np.float32))).clamp(-1.0, 1.0)
            next_q = self.target_critic.head(next_feature, next_velocity, next_target, next_action)
            if self.target_critic.twin_head is not None:
                next_q = torch.minimum(next_q, self.target_critic.twin_head(next_feature, next_velocity,
                                                                            next_target, next_action))
            return reward + cfg.gamma * not_done * next_q

    def _polyak_update(self) -> None:
        with torch.no_grad():
            for online, target in zip(self.online.parameters(), self.target.parameters(), strict=True):
                target.lerp_(online, self.cfg.tau)
            if self.averaged_actor is not None:
                for online, averaged in zip(self.actor.parameters(), self.averaged_actor.parameters(), strict=True):
                    averaged.lerp_(online, self.cfg.actor_average_tau)

    # ---- checkpoints --------------------------------------------------------------------------------

    def save(self, path: str | Path) -> None:
        """Write a resumable checkpoint: networks, targets, optimizers, config, counters, noise state."""
        state = {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "config": asdict(self.cfg),
            "online": self.online.state_dict(),
            "target": self.target.state_dict(),
            "averaged_actor": self.averaged_actor.state_dict() if self.averaged_actor is not None else None,
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "env_steps": self.env_steps,
            "update_steps": self.update_steps,
            "warm_started": self.warm_started,
            "rng_state": self.rng.bit_generator.state,
            "ou_state": self.noise.ou_state.tolist(),
        }
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(state, tmp)
        os.replace(tmp, path)  # a crash mid-write leaves the previous checkpoint intact

    def load_weights(self, path: str | Path) -> None:
        """Start from the networks (online and target) of another run's checkpoint, for fine-tuning.

        Only the weights come over: the optimizers start fresh at this config's learning rates, the counters
        at zero, and the exploration noise follows this config. The two configs must describe the same
        networks (inputs and layer sizes); ValueError names the first field that differs.
        """
        source = DDPGAgent.load(path)
        for name in NETWORK_SHAPE_FIELDS:
            if getattr(source.cfg, name) != getattr(self.cfg, name):
                raise ValueError(f"checkpoint {path}: its networks have {name} = {getattr(source.cfg, name)!r}, this "
                                 f"run's {getattr(self.cfg, name)!r}; fine-tune from a run with the same network "
                                 f"settings")
        self.online.load_state_dict(source.online.state_dict())
        self.target.load_state_dict(source.target.state_dict())
        if self.averaged_actor is not None:
            self.averaged_actor.load_state_dict(source.deployed_actor.state_dict())
        self.warm_started = True

    @classmethod
    def load(cls, path: str | Path) -> DDPGAgent:
        """An agent restored from `save`, ready to resume training or to act identically."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"checkpoint {path}: no such file")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises several types for a file that is not a checkpoint
            raise ValueError(f"checkpoint {path}: not a readable torch checkpoint ({exc})") from exc
        if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"checkpoint {path}: not a snakefly DDPG checkpoint (format "
                             f"{state.get('format') if isinstance(state, dict) else type(state).__name__!r})")
        if state.get("version") != CHECKPOINT_VERSION:
            raise ValueError(f"checkpoint {path}: version {state.get('version')!r} is not supported (this "
                             f"snakefly reads version {CHECKPOINT_VERSION})")
        agent = cls(DDPGConfig(**state["config"]))
        agent.online.load_state_dict(state["online"])
        agent.target.load_state_dict(state["target"])
        if agent.averaged_actor is not None:
            # Checkpoints written before the averaged actor existed carry none: it starts at the online actor.
            averaged = state.get("averaged_actor")
            agent.averaged_actor.load_state_dict(averaged if averaged is not None else agent.actor.state_dict())
        agent.actor_optimizer.load_state_dict(state["actor_optimizer"])
        agent.critic_optimizer.load_state_dict(state["critic_optimizer"])
        agent.env_steps = int(state["env_steps"])
        agent.update_steps = int(state["update_steps"])
        agent.warm_started = bool(state.get("warm_started", False))  # absent in checkpoints before fine-tuning
        agent.rng.bit_generator.state = state["rng_state"]
        agent.noise.ou_state = np.asarray(state["ou_state"], dtype=np.float64)
        return agent
