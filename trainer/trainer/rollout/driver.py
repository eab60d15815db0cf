"""The trainer's one episode driver: the simulator its episodes run in, and the loop.

The collector (:mod:`trainer.rollout.collector`), behaviour cloning
(:func:`trainer.learning.train.behaviour_clone`), the evaluation
(:mod:`trainer.reporting.episodes`, one episode at a time or several in lockstep) and the
feature-spread measurement (:mod:`trainer.reporting.feature_spread`) run their episodes with
:func:`drive`. Each says what it does around the loop in an :class:`EpisodeHooks`:

- ``start``: an episode was reset (its seed drawn only now, so a caller's seed stream is drawn
  exactly as often as episodes start);
- ``act``: the commands of one tick, for every slot at once (acting and attacking: one batch
  over every episode in flight; a slot with no episode is None);
- ``before_step`` / ``after_step``: around each episode's simulator step (recording and
  scoring: the state acted in, then the :class:`~sim_node.core.api.StepResult`);
- ``cut``: end an episode early (a sample budget), tested after the simulator's own end;
- ``end``: the episode is over (``cut`` says which way).

The end of an episode is tested in one place (:func:`episode_over`). A tick steps every slot's
simulator, then ends and refills the slots in slot order, so the episodes, seeds and random
draws are those of the loops this replaced (tests/trainer/test_episode_reference.py).

Pure (numpy, the in-process simulator; no ROS).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

from trainer.rollout.step import TickView, commands, observe

__all__ = ["Episode", "EpisodeHooks", "drive", "episode_over", "make_env", "sim_config"]


def sim_config(scenario: str = "S1", max_ticks: int | None = None,
               overrides: dict[str, Any] | None = None) -> Any:
    """The ``SimConfig`` of the trainer's in-process episodes: ``scenario``, camera images on,
    ``max_ticks`` where given (else the scenario's), then ``overrides`` (e.g.
    ``{"traffic_count": 0}``)."""
    from sim_node.core.config import SimConfig

    kwargs: dict[str, Any] = {"scenario": scenario, "render_images": True}
    if max_ticks is not None:
        kwargs["max_ticks"] = max_ticks
    kwargs.update(overrides or {})
    return SimConfig(**kwargs)


def make_env(scenario: str = "S1", max_ticks: int | None = None,
             overrides: dict[str, Any] | None = None) -> Any:
    """One in-process simulator (``sim_node.core.env.IntersectionEnv``) of :func:`sim_config`."""
    from sim_node.core.env import IntersectionEnv

    return IntersectionEnv(sim_config(scenario, max_ticks, overrides))


def episode_over(info: Any, obs: dict[int, Any], vids: Sequence[int]) -> bool:
    """The episode has ended: the simulator says so, or every vehicle is done."""
    return bool(getattr(info, "episode_done", False)) or all(obs[v].done for v in vids)


class Episode:
    """One episode in flight in one simulator: its seed, the observations and step info of
    the state at hand, the ticks so far, the last step's result, and ``data`` for the hooks'
    own per-episode state."""

    def __init__(self, env: Any, task: Any, slot: int) -> None:
        self.env = env
        #: what the driver was given for this episode: its seed, or an object with a ``seed``
        self.task = task
        self.seed = int(task if isinstance(task, int) else task.seed)
        self.slot = slot
        self.obs: dict[int, Any] = env.reset(seed=self.seed)
        self.vids = sorted(self.obs)
        #: the step info of the state at hand (after the reset: the reset's)
        self.info: Any = env.last_info
        self.ticks = 0
        self.last: Any = None  # the last StepResult
        #: the view the last step acted on (for ``after_step``: the state it stepped from)
        self.acted_view: TickView | None = None
        self.data: Any = None
        self._view: TickView | None = None

    @property
    def view(self) -> TickView:
        """The observations of the state at hand, stacked in vehicle-id order."""
        if self._view is None:
            self._view = observe(self.obs, self.vids)
        return self._view

    def over(self) -> bool:
        """The episode has ended (:func:`episode_over`)."""
        return episode_over(self.info, self.obs, self.vids)

    def step(self, steer: Any, throttle: Any) -> Any:
        """Drive every live vehicle with its row of ``steer``/``throttle``; the StepResult."""
        self.acted_view = self.view
        res = self.env.step(commands(self.acted_view, steer, throttle))
        self.last, self.obs, self.info = res, res.observations, res.info
        self.ticks += 1
        self._view = None
        return res


class EpisodeHooks:
    """What a caller does around :func:`drive`'s loop (the module docstring); ``act`` is
    required, the rest do nothing unless overridden."""

    def start(self, ep: Episode) -> None:
        """``ep`` was just reset."""

    def act(self, slots: list[Episode | None]) -> list[tuple[Any, Any] | None]:
        """``(steer, throttle)`` rows for each slot's episode (None for an empty slot)."""
        raise NotImplementedError

    def before_step(self, ep: Episode) -> None:
        """``ep`` is about to step from the state it acted in."""

    def after_step(self, ep: Episode, result: Any) -> None:
        """``ep`` stepped; ``result`` is the simulator's StepResult."""

    def cut(self, ep: Episode) -> bool:
        """End ``ep`` now although the simulator has not (tested after every tick)."""
        return False

    def end(self, ep: Episode, cut: bool) -> None:
        """``ep`` is over: the simulator ended it, or ``cut`` did."""


def drive(env_of: Callable[[int], Any], tasks: Iterable[Any], hooks: EpisodeHooks,
          slots: int = 1) -> None:
    """Run every task (a seed, or an object with a ``seed``) to its end, ``slots`` episodes in
    lockstep, slot ``i`` in simulator ``env_of(i)``. Tasks are taken one at a time as slots
    free up, so a lazy iterable may decide whether there is another."""
    pending: Iterator[Any] = iter(tasks)

    def start(i: int) -> Episode | None:
        task = next(pending, None)
        if task is None:
            return None
        ep = Episode(env_of(i), task, i)
        hooks.start(ep)
        return ep

    running: list[Episode | None] = []
    for i in range(slots):
        running.append(start(i))
    while any(ep is not None for ep in running):
        rows = hooks.act(running)
        for ep, row in zip(running, rows):
            if ep is None:
                continue
            assert row is not None, "act() gave no commands for a running episode"
            hooks.before_step(ep)
            hooks.after_step(ep, ep.step(*row))
        for i, ep in enumerate(running):
            if ep is None:
                continue
            over = ep.over()
            if over or hooks.cut(ep):
                hooks.end(ep, cut=not over)
                running[i] = start(i)
