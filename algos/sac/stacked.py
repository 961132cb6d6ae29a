"""Several seeds of one SAC config trained in one process, as stacked members of each network.

    agents = [SAC(sac_config("sb3", seed=s), env="KinPandaReach-v0") for s in (0, 1, 2)]
    StackedSAC(agents).learn(20_000)    # each agent then as SAC.learn leaves it (to rounding)

A SAC gradient step on the small networks here pays per torch op more than per number: one
seed's step is dozens of small ops, each a few microseconds of dispatch around the work.
Training K seeds of one config together runs each op once on K seeds' tensors: the actors as
one ``StackedMLP`` of K members, the twin critics as one of 2K, one Adam step over all seeds'
parameters, one gather from all replay buffers. Per seed, everything is its own: env, replay
buffer, generators, temperature, episode statistics, checkpoints.

What stacking keeps: every op acts on each member's slice alone (a batched product is one
product per member, Adam and Polyak averaging are elementwise, every loss is reduced per member
and only summed for the backward pass, where each member's gradient is its own term's), and
each seed draws its random numbers from its own generators in the order ``SAC._train`` does. So
a seed trains on the same transitions, minibatches and noise as alone, and its numbers agree
with the solo run's to float rounding, not bit for bit: a vectorised kernel (the fused Adam
step, ``tanh``, ``exp``) computes the last few elements of a buffer in a scalar loop that can
round an ulp apart from its vector lanes, and stacking moves a seed's elements between the two.
Training then carries such a difference on, as it does any perturbation. On this machine, at
SB3's defaults with a batch of 64, the first differing bit came at the third update (an Adam
second moment of the actor's last bias, in the scalar tail of its solo buffer) and reached the
weights some 85 updates later; a paper-best-like gSDE config stayed bitwise equal for 300 env
steps. ``tests/algos/test_stacked.py``
checks the agreement on short runs; whether long runs agree in what they learn is a statistical
question, answered by the parity runs in ``docs/performance.md``, and a stacked run's
``result.json`` names the seeds it trained with (``stacked_with``).

The gradient step's updates are SAC's own (:func:`algos.sac.sac_update`, which ``SAC._train``
calls too): only the batch (one gather from every member's buffer) and the per-member checks
and counters are the group's.

The members are ordinary :class:`algos.sac.SAC` agents: their critics' parameters become
views of the group's stacked ones, their actors are refreshed from the group after every
update (they act in their envs between updates), and :meth:`StackedSAC.sync` brings their
optimisers' moments before each callback. So ``predict``, ``save`` (a solo checkpoint,
loadable and resumable alone or in a group) and the evaluation work on them between updates,
and :meth:`StackedSAC.learn` calls ``callback(member, metrics)`` for each. A seed that
diverges (NaN) stops alone; its :class:`NonFiniteError` is in :attr:`StackedSAC.errors` and
the others train on.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from tqdm.auto import tqdm

from algos.core.agent import Callback, NonFiniteError
from algos.core.buffers import Batch
from algos.core.config import without_seed
from algos.core.distributions import LOG_STD_MAX, LOG_STD_MIN, squashed_gaussian_log_prob
from algos.core.networks import StackedMLP
from algos.core.off_policy import LOG_INTERVAL, Window
from algos.core.optim import Adam, Select, StackedParameters, polyak_update
from algos.sac.agent import SAC, sac_update


def stacking_refusal(config: Any) -> str | None:
    """Why ``config``'s seeds cannot train stacked (None: they can): checked by the commands
    before anything is written, and by :class:`StackedSAC` itself."""
    if config.engine != "torch":
        return f"engine={config.engine!r}: StackedSAC trains on autograd (engine='torch')"
    return None


class StackedSAC:
    """SAC agents of one config (their seeds apart) trained together; see the module's text."""

    def __init__(self, members: Sequence[SAC]) -> None:
        members = list(members)
        if not members:
            raise ValueError("StackedSAC needs at least one SAC agent")
        first = members[0]
        refusal = stacking_refusal(first.config)
        if refusal is not None:
            raise ValueError(refusal)
        base = without_seed(first.config)
        for m in members:
            if not isinstance(m, SAC):
                raise TypeError(f"StackedSAC stacks SAC agents, got {type(m).__name__}")
            if m.env is None:
                raise ValueError("every agent of a StackedSAC needs an env to train in")
            if m.group is not None:
                raise ValueError("an agent already trains in another StackedSAC")
            if without_seed(m.config) != base:
                raise ValueError("StackedSAC trains one config: the agents' configs differ")
            counters = (m.num_timesteps, m.num_gradient_steps, m.window_steps)
            if counters != (first.num_timesteps, first.num_gradient_steps, first.window_steps):
                raise ValueError(
                    "the agents of a StackedSAC must be at the same step: "
                    f"{[(a.seed, a.num_timesteps) for a in members]} (env steps per seed)"
                )
            steps = (m.actor_optimizer.steps, m.critic_optimizer.steps)
            if steps != (first.actor_optimizer.steps, first.critic_optimizer.steps):
                raise ValueError("the agents of a StackedSAC must have taken the same updates")
        if len({id(m) for m in members}) != len(members):
            raise ValueError("an agent appears twice in the StackedSAC")
        self.members = members
        self.config = first.config
        self.errors: dict[int, NonFiniteError] = {}
        """Member index -> the divergence that stopped it."""
        self._stopped: set[int] = set()  # members whose callback returned False
        self.n, self.action_dim = len(members), first.action_dim

        # Stacked networks built with their own init, then overwritten by the members' weights:
        # the global generator is left as it was.
        with torch.random.fork_rng(devices=[]):
            self._build(members)

    def _build(self, members: list[SAC]) -> None:
        K, first = self.n, members[0]
        cfg, obs_dim, action_dim = first.config, first.obs_dim, first.action_dim
        # The actors: trunk, head (kept as nn.Linear's (out, in) per member), gSDE's log std.
        self.trunk = StackedMLP(
            K, obs_dim, cfg.net_arch, cfg.activation, compute_dtype=cfg.compute_dtype
        )
        head = first.actor.head.weight
        self.head_weight = nn.Parameter(torch.empty(K, *head.shape))
        self.head_bias = nn.Parameter(torch.empty(K, 1, head.shape[0]))
        actor_params = [*self.trunk.weights, *self.trunk.biases, self.head_weight, self.head_bias]
        self.sde_log_std = None
        if first.actor.sde is not None:
            self.sde_log_std = nn.Parameter(torch.empty(K, *first.actor.sde.log_std.shape))
            actor_params.append(self.sde_log_std)

        def actor_pairs(k: int, m: SAC) -> list[tuple[nn.Parameter, Select]]:
            def row(t: torch.Tensor) -> torch.Tensor:
                return t[k : k + 1]

            trunk = m.actor.trunk
            pairs: list[tuple[nn.Parameter, Select]] = [(p, row) for p in trunk.weights]
            pairs += [(p, row) for p in trunk.biases]
            pairs += [(m.actor.head.weight, lambda t: t[k]), (m.actor.head.bias, lambda t: t[k, 0])]
            if m.actor.sde is not None:
                pairs.append((m.actor.sde.log_std, lambda t: t[k]))
            return pairs

        # The members' actors keep their own storage, refreshed after every update: they act in
        # the envs through NumPy views of it, and NumPy's products are not bitwise the same on
        # differently aligned memory (the critics are only used in the stacked update).
        self.actor = StackedParameters(
            actor_params,
            [actor_pairs(k, m) for k, m in enumerate(members)],
            [m.actor_flat for m in members],
            bind=False,
        )

        # The twin critics and their targets: members 2k and 2k + 1 are seed k's two.
        def critic_stack(net: str) -> tuple[StackedMLP, StackedParameters]:
            stacked = StackedMLP(
                2 * K, obs_dim + action_dim, cfg.net_arch, cfg.activation, 1, cfg.compute_dtype
            )
            pairs = []
            for k, m in enumerate(members):
                q = getattr(m, net).q

                def pair(t: torch.Tensor, k: int = k) -> torch.Tensor:
                    return t[2 * k : 2 * k + 2]

                pairs.append([(p, pair) for p in (*q.weights, *q.biases)])
            flats = [m.critic_flat if net == "critic" else m.target_flat for m in members]
            return stacked, StackedParameters([*stacked.weights, *stacked.biases], pairs, flats)

        self.critic_net, self.critic = critic_stack("critic")
        self.target_net, self.target = critic_stack("critic_target")
        self.target_net.requires_grad_(False)

        self.log_ent_coef = nn.Parameter(torch.empty(K, 1))
        self.ent = StackedParameters(
            [self.log_ent_coef],
            [[(m.log_ent_coef, lambda t, k=k: t[k])] for k, m in enumerate(members)],
            [m.ent_coef_flat for m in members],
        )

        lr = cfg.learning_rate
        self.actor_optimizer = Adam(self.actor.flat, lr=lr)
        self.critic_optimizer = Adam(self.critic.flat, lr=lr)
        self.ent_coef_optimizer = Adam(self.ent.flat, lr=lr)
        for k, m in enumerate(members):
            self.actor.load_moments(k, m.actor_optimizer, self.actor_optimizer)
            self.critic.load_moments(k, m.critic_optimizer, self.critic_optimizer)
            self.ent.load_moments(k, m.ent_coef_optimizer, self.ent_coef_optimizer)
        self.actor_optimizer.steps = first.actor_optimizer.steps
        self.critic_optimizer.steps = first.critic_optimizer.steps
        self.ent_coef_optimizer.steps = first.ent_coef_optimizer.steps

        # The replay buffers as rows of one (K, capacity, width) storage.
        buffer = first.buffer
        self.rows = torch.empty((K, buffer.capacity, buffer.width), dtype=torch.float32)
        for k, m in enumerate(members):
            self.rows[k, : m.buffer.size] = m.buffer.rows[: m.buffer.size]
            m.buffer.rows = self.rows[k]
        self.row_offsets = (torch.arange(K) * buffer.capacity)[:, None]  # (K, 1)
        for m in members:
            m.group = self
            m.stacked_with = tuple(x.seed for x in members)

    # --- training -----------------------------------------------------------------------------
    def active(self) -> list[int]:
        """The members still training (not diverged, not stopped by the callback)."""
        return [k for k in range(self.n) if k not in self.errors and k not in self._stopped]

    def learn(
        self,
        total_timesteps: int,
        callback: Callback | None = None,
        progress_bar: bool = False,
        log_interval: int = LOG_INTERVAL,
        after_callbacks: Callable[[], object] | None = None,
    ) -> StackedSAC:
        """:meth:`algos.sac.SAC.learn` for every member at once: ``callback(member, metrics)``
        runs for each member every ``log_interval`` env steps and at the end (returning
        ``False`` stops that member), then ``after_callbacks()`` once (the runner saves every
        member's files in the callbacks and evaluates them there, so that the members' saved
        states stay in step). A member that diverges stops and its error goes to
        :attr:`errors`; the others go on."""
        if log_interval < 1:
            raise ValueError(f"log_interval={log_interval}: must be >= 1")
        targets = [m.learning_target(total_timesteps) for m in self.members]
        obs = [m.reset_env() for m in self.members]
        layers = [m.actor.numpy_layers() for m in self.members]  # views of the stacked weights
        for m in self.members:
            m.reset_exploration()
        window = Window(self.members[0].num_timesteps)
        next_log = self.members[0].num_timesteps + log_interval
        bar = tqdm(total=total_timesteps, disable=not progress_bar, unit="step")
        with self.members[0].computing(), bar:
            while self.active():
                live = self.active()
                lead = self.members[live[0]]
                if lead.num_timesteps >= targets[live[0]]:
                    break
                for k in live:
                    try:
                        obs[k] = self.members[k].collect_step(obs[k], layers[k])
                    except NonFiniteError as error:  # a non-finite action
                        self._stop(k, error)
                # Every live member closes its collection window; they are in lockstep.
                steps = [self.members[k].due_gradient_steps() for k in live][0]  # noqa: RUF015
                bar.update(self.config.n_envs)
                if steps:
                    start = time.perf_counter()
                    self._train(steps)
                    window.trained(steps, time.perf_counter() - start)
                now_steps = lead.num_timesteps
                if now_steps >= next_log or now_steps >= targets[live[0]]:
                    next_log = now_steps + log_interval
                    self._report(window, callback)
                    if after_callbacks is not None:
                        after_callbacks()
        return self

    def _report(self, window: Window, callback: Callback | None) -> None:
        """Each active member's metrics row, then the callback on it (in a solo state)."""
        for k in self.active():
            member = self.members[k]
            try:
                metrics = member.metrics_row(copy.copy(window))  # it restarts its copy
            except NonFiniteError as error:
                self._stop(k, error)
                continue
            self.sync(k)
            if callback is not None and callback(member, metrics) is False:
                self._stop(k)
        window.restart(self.members[0].num_timesteps, time.perf_counter())

    def _stop(self, k: int, error: NonFiniteError | None = None) -> None:
        """Member k leaves the training (diverged, or its callback said stop) as it is now."""
        if error is not None:
            self.errors[k] = error
        else:
            self._stopped.add(k)
        self.release(k)

    def release(self, k: int | None = None) -> None:
        """Give member k (every member: None) its own storage again, with the group's current
        values: it is a solo agent from then on, which the group no longer updates. A member
        that stops training in :meth:`learn` is released there, in the state it stopped in."""
        for i in range(self.n) if k is None else [k]:
            m = self.members[i]
            if m.group is not self:
                continue
            self.sync(i)
            with torch.no_grad():
                for flat in (m.critic_flat, m.target_flat, m.ent_coef_flat):
                    values = torch.cat([p.detach().reshape(-1) for p in flat.params])
                    flat.param.data.copy_(values)
                    for param, view in zip(flat.params, flat.views(flat.param.data), strict=True):
                        param.data = view
            m.buffer.rows = m.buffer.rows.clone()
            m.group = None
            if i not in self.errors:
                self._stopped.add(i)

    def sync(self, k: int) -> None:
        """Member k's optimiser moments and step counts from the group's (its weights are
        views already), so that saving it writes what a solo run would."""
        m = self.members[k]
        self.actor.store_moments(k, m.actor_optimizer, self.actor_optimizer)
        self.critic.store_moments(k, m.critic_optimizer, self.critic_optimizer)
        self.ent.store_moments(k, m.ent_coef_optimizer, self.ent_coef_optimizer)

    def _gaussian(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(K, B, A) pre-tanh means and stds, (K, B, width) features: ``Actor.gaussian``."""
        latent = self.trunk(obs)
        # The head member by member, with Actor.gaussian's own op (an nn.Linear's F.linear).
        out = torch.stack(
            [F.linear(latent[k], self.head_weight[k], self.head_bias[k, 0]) for k in range(self.n)]
        )
        if self.sde_log_std is not None:
            clip = self.config.clip_mean
            variance = torch.bmm(latent.detach() ** 2, self.sde_log_std.exp() ** 2)
            return out.clamp(-clip, clip), torch.sqrt(variance + 1e-6), latent
        mean, log_std = out.split(self.action_dim, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp(), latent

    def _sample(
        self, obs: torch.Tensor, theta: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``Actor.sample`` for every member, each with its own generator's draws."""
        mean, std, latent = self._gaussian(obs)
        if theta is not None:
            pre_tanh = mean + torch.bmm(latent.detach(), theta)
        else:
            shape = mean.shape[1:]
            noise = torch.stack([torch.randn(shape, generator=m.generator) for m in self.members])
            pre_tanh = mean + std * noise
        return torch.tanh(pre_tanh), squashed_gaussian_log_prob(pre_tanh, mean, std)

    def _critics(
        self, net: StackedMLP, obs: torch.Tensor, actions: torch.Tensor, frozen: bool = False
    ) -> torch.Tensor:
        """(K, 2, B) q-values of each member's twin critics."""
        x = torch.cat([obs, actions], dim=-1)  # (K, B, in)
        K, B, width = x.shape
        x = x.unsqueeze(1).expand(K, 2, B, width).reshape(2 * K, B, width)
        return net(x, frozen=frozen).view(K, 2, B)

    def _train(self, gradient_steps: int) -> None:
        """``SAC._train`` for every member: temperature, critics, actor, targets."""
        cfg, members = self.config, self.members
        # The group's optimisers, at the members' common step (they step together).
        members[0].schedule_learning_rate(
            self.ent_coef_optimizer, self.critic_optimizer, self.actor_optimizer
        )
        optimizers = [(self.ent.flat, self.ent_coef_optimizer),
                      (self.critic.flat, self.critic_optimizer),
                      (self.actor.flat, self.actor_optimizer)]  # fmt: skip

        def critics(
            obs: torch.Tensor, actions: torch.Tensor, target: bool, frozen: bool
        ) -> torch.Tensor:
            net = self.target_net if target else self.critic_net
            return self._critics(net, obs, actions, frozen)

        for step in range(gradient_steps):
            index = []
            for m in members:
                if m.actor.sde is not None:
                    m.actor.sde.resample(1, m.generator)  # one Theta for the batch (SB3)
                size = (cfg.batch_size,)
                index.append(torch.randint(0, m.buffer.size, size, generator=m.generator))
            rows = self.rows.view(-1, self.rows.shape[-1])[torch.stack(index) + self.row_offsets]
            batch: Batch = members[0].buffer.split(rows)
            theta = None
            if self.sde_log_std is not None:
                draws = torch.cat([m.actor.sde.unit_draws for m in members])  # (K, latent, A)
                theta = draws * self.sde_log_std.exp()

            def sample(
                obs: torch.Tensor, for_target: bool, theta: torch.Tensor | None = theta
            ) -> tuple[torch.Tensor, torch.Tensor]:
                if for_target and theta is not None:
                    theta = theta.detach()
                return self._sample(obs, theta)

            losses = sac_update(cfg, batch, sample, critics, self.log_ent_coef,
                                members[0].target_entropy, optimizers)  # fmt: skip
            finite = torch.isfinite(losses).all(dim=1).tolist()
            for k in self.active():
                if not finite[k]:  # as SAC._train raises: after the optimisers, before Polyak
                    names = ("critic loss", "actor loss", "temperature loss")
                    bad = names[int(torch.nonzero(~torch.isfinite(losses[k]))[0, 0])]
                    self._stop(k, NonFiniteError(bad, members[k].num_gradient_steps))
            active = self.active()
            if not active:
                return
            count = members[active[0]].num_gradient_steps  # the same for every active member
            counter = step if cfg.target_update_per_call else count
            if counter % cfg.target_update_interval == 0:
                polyak_update(self.target.flat.param, self.critic.flat.param, cfg.tau)
            for k in active:
                members[k].record_losses(losses[k])
                members[k].num_gradient_steps += 1
        for k in self.active():
            members[k].num_updates += 1
            self.actor.store_params(k, members[k].actor_flat)
