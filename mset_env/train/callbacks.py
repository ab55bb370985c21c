"""What an SB3 training run does beside learning: its log of missions and costs, its progress bar,
its checkpoints and its held-out evaluation (stable-baselines3 callbacks).

- :func:`mission_logger`: per rollout, the missions that ended (mismatch, completion, risk ratio,
  contacts, return per drone) and the episode cost per drone; under a cost budget the Lagrange
  multiplier's dual-ascent step (:mod:`mset_env.train.constraint`).
- :func:`progress_bar`: timesteps with rate and time left (tqdm on a terminal, plain lines elsewhere).
- :func:`checkpoints`: every K timesteps the SB3 zip (to resume from), its ``config.json`` (so the
  zip flies) and a weights-only model (``.npz`` + ``.json``, flown, exported and judged like a
  final model).
- :func:`held_out_evaluation`: every K timesteps the greedy policy flies maps outside the training
  pool (drawn from :data:`EVAL_SEEDS`) at each trained drone count; ``eval/...`` in the log.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..files import atomic_output

__all__ = ["mission_logger", "progress_bar", "checkpoints", "held_out_evaluation", "latest_checkpoint",
           "EVAL_SEEDS", "JUDGED_SEEDS", "check_pool"]

JUDGED_SEEDS = range(1000, 2000)
"""Mission seeds kept for judging (``mset bench --maps 1000-1039``): never in a training pool."""
EVAL_SEEDS = range(2000, 2010)
"""The held-out maps of the evaluation during training: outside the training pool and the judged maps."""
MISSION_KEYS = ("mismatch_pct", "completed", "risk_ratio", "contacts")
_CHECKPOINT = re.compile(r"ppo_(\d+)_steps\.zip")


def check_pool(mission_seeds: tuple[int, int] | None, mission_seed: int | None = None) -> None:
    """Refuse training maps (``mission_seeds = (lo, hi)``, or the one ``mission_seed``) that include
    the judged mission seeds (:data:`JUDGED_SEEDS`) or the held-out evaluation's (:data:`EVAL_SEEDS`)."""
    if mission_seeds is not None:
        lo, hi = mission_seeds
        pool = range(lo, hi)
    else:
        pool = range(0) if mission_seed is None else range(mission_seed, mission_seed + 1)
    for kept, why in ((JUDGED_SEEDS, "judging (mset bench --maps 1000-1039)"),
                      (EVAL_SEEDS, "the held-out evaluation during training")):
        if pool and max(pool.start, kept.start) < min(pool.stop, kept.stop):
            raise ValueError(f"the training maps (mission seeds {pool.start}..{pool.stop - 1}) overlap the seeds "
                             f"{kept.start}..{kept.stop - 1} kept for {why}")


def _base():
    from stable_baselines3.common.callbacks import BaseCallback

    return BaseCallback


def mission_logger(costs):
    """Log the missions and costs of each rollout (module docstring); ``costs`` is the run's
    :class:`~mset_env.train.sb3.EpisodeCosts` wrapper. ``rollout/return`` is the mean return per
    drone of the episodes that ended in this rollout (SB3's ``ep_rew_mean`` averages the last 100,
    however old)."""

    class MissionLogger(_base()):
        def _on_rollout_start(self) -> None:
            self.ends: list[dict] = []
            self.returns: list[float] = []

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "mission" in info:
                    self.ends.append(info["mission"])
                if "episode" in info:
                    self.returns.append(info["episode"]["r"])
            return True

        def _on_rollout_end(self) -> None:
            if self.ends:
                for key in MISSION_KEYS:
                    self.logger.record(f"rollout/{key}", float(np.mean([e[key] for e in self.ends])))
                self.logger.record("rollout/missions", len(self.ends))
            if self.returns:
                self.logger.record("rollout/return", float(np.mean(self.returns)))
            if costs.ended_costs:
                self.logger.record("rollout/cost", float(np.mean(costs.ended_costs)))
                costs.ended_costs.clear()
            if costs.constraint is not None:
                costs.constraint.update()
                self.logger.record("train/lagrange_multiplier", costs.constraint.value)

    return MissionLogger()


def progress_bar(total: int, stream=None, every_s: float = 30.0):
    """Timesteps done of ``total`` with rate and time left, and the last rollout's mismatch and cost
    (:class:`mset_env.progress.Progress`: a tqdm bar on a terminal, else a plain line at most every
    ``every_s`` seconds and at the end)."""
    from ..progress import Progress

    class ProgressCallback(_base()):
        def _on_training_start(self) -> None:
            self.bar = Progress(total, min(self.num_timesteps, total), desc="training", unit="timesteps",
                                stream=stream, every_s=every_s)
            self.last = self.num_timesteps

        def _on_step(self) -> bool:
            at = min(self.num_timesteps, total)  # the last rollout ends past the total
            if at > self.last:
                self.bar.update(at - self.last)
                self.last = at
            return True

        def _on_rollout_end(self) -> None:
            values = self.logger.name_to_value
            shown = {}
            for key, label, fmt in (("rollout/mismatch_pct", "mismatch", "{:.1f}%"), ("rollout/cost", "cost", "{:.4f}"),
                                    ("train/lagrange_multiplier", "lambda", "{:.2f}")):
                if key in values:
                    shown[label] = fmt.format(values[key])
            self.bar.set_postfix(shown)

        def _on_training_end(self) -> None:
            self.bar.close()

    return ProgressCallback()


def checkpoints(every: int, folder: Path, save_weights: Callable[[Any, Path, dict], Path], state: Callable[[], dict]):
    """Every ``every`` calls save the model as ``ppo_<timesteps>_steps.zip`` in ``folder`` (SB3's
    ``CheckpointCallback`` names; written beside the name and renamed over it: SB3's own save
    would write through a link planted at the name) and, by ``save_weights(model, stem, extra)``,
    as the weights-only model ``ppo_<timesteps>_steps.npz`` + ``.json``, whose training record
    gets ``state()`` (the timesteps done, the Lagrange multiplier) for :func:`latest_checkpoint`."""

    class Checkpoints(_base()):
        def _on_step(self) -> bool:
            if self.n_calls % every == 0:
                stem = folder / f"ppo_{self.num_timesteps}_steps"
                save_weights(self.model, stem, {"timesteps_done": self.num_timesteps, **state()})
                with atomic_output(stem.with_suffix(".zip")) as tmp:
                    self.model.save(tmp)  # the temporary name keeps the .zip SB3 would add
            return True

    return Checkpoints()


def latest_checkpoint(folder: Path) -> tuple[Path, dict] | None:
    """The newest complete checkpoint in ``folder`` (its zip and the training record of its
    weights-only model), or None when there is none."""
    found = []
    for path in folder.glob("ppo_*_steps.zip") if folder.is_dir() else ():
        match = _CHECKPOINT.fullmatch(path.name)
        if match and path.with_suffix(".json").is_file():
            found.append((int(match.group(1)), path))
    if not found:
        return None
    _, path = max(found)
    from ..policies.models import load_model

    return path, dict(load_model(path.with_suffix(".npz")).meta.get("training", {}))


def held_out_evaluation(every: int, make_env: Callable[[], Any], seed: int = 0):
    """Every ``every`` calls fly one episode in each world of ``make_env()`` (a
    :class:`~mset_env.train.sb3.DroneSlotVecEnv` drawing its maps from :data:`EVAL_SEEDS`, made at the
    first evaluation and kept; seeded with ``seed`` each time, so every evaluation flies the same
    maps) with the greedy policy; log the means over the worlds' first missions as
    ``eval/mismatch_pct``, ``eval/completed``, ``eval/risk_ratio``, ``eval/contacts`` and
    ``eval/risk_events`` (the fraction of missions with a risk event)."""

    class Evaluation(_base()):
        env = None

        def _on_step(self) -> bool:
            if self.n_calls % every == 0:
                self.evaluate()
            return True

        def evaluate(self) -> None:
            if self.env is None:
                self.env = make_env()
            env = self.env
            worlds = sum(batch.num_envs for batch in env.batches)
            env.seed(seed)
            obs = env.reset()
            ends: dict[int, dict] = {}
            while len(ends) < worlds:
                actions, _ = self.model.predict(obs, deterministic=True)
                obs, _, _, infos = env.step(actions)
                for k, info in enumerate(infos):
                    if "mission" in info and k not in ends:
                        ends[k] = info["mission"]
            for key in (*MISSION_KEYS, "risk_events"):
                self.logger.record(f"eval/{key}", float(np.mean([e[key] > 0 if key == "risk_events" else e[key]
                                                                 for e in ends.values()])))

        def _on_training_end(self) -> None:
            if self.env is not None:
                self.env.close()

    return Evaluation()


def write_settings(folder: Path, config: dict) -> None:
    """``config.json`` beside checkpoints (``{"config": ...}``), which an SB3 zip flies in."""
    with atomic_output(folder / "config.json") as tmp:
        Path(tmp).write_text(json.dumps({"config": config}, indent=1, default=list), encoding="utf-8")
