"""The one training loop of every learned backend, and its one learning-rate schedule.

:func:`lr` is the schedule: linear warm-up to the peak, then cosine decay to ``min_frac`` of it
(the gain operator: no warm-up, decay to 0; the operators: warm-up, decay to 2 %).

:func:`run_loop` is the loop: Adam-style steps ``batch -> loss -> backward -> step`` with the
schedule set before every step, running means of the loss parts, an evaluation every
``eval_every`` steps and after the last (the model with the lowest finite score is kept), a resume
file after every evaluation (:mod:`training.state_io`: tensors and JSON, no pickle), an optional
wall-time budget to which the number of steps is refitted from the measured speed, and a hard stop
after ``max_minutes``. What differs between models is an :class:`Objective` (how a batch is made,
the loss, the evaluation record) and a :class:`LoopConfig` (counts, schedule, where to stop).

A batch is a pure function of the step (the objective's ``batch(step)``), so a resumed run draws
the same batches as an uninterrupted one without any saved random state.
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

__all__ = ["lr", "StopPoint", "Objective", "LoopConfig", "LoopResult", "run_loop"]


def lr(step: int, peak: float, total: int, warmup: int = 0, min_frac: float = 0.0) -> float:
    """Learning rate of step ``step`` (0-based) of ``total``.

    Parameters
    ----------
    step : int
        The step about to be taken.
    peak : float
        Peak learning rate.
    total : int
        Planned number of steps (the decay ends there; later steps keep the floor).
    warmup : int
        Steps of linear warm-up, ``peak (step + 1) / warmup``.
    min_frac : float
        Floor of the cosine decay as a fraction of ``peak``.

    Returns
    -------
    float
        ``peak (min_frac + (1 - min_frac) (1 + cos(pi p)) / 2)`` with ``p`` the fraction of the
        decay done, ``min(1, (step - warmup) / max(1, total - warmup))``.
    """
    if step < warmup:
        return peak * (step + 1) / warmup
    p = min(1.0, (step - warmup) / max(1, total - warmup))
    return peak * (min_frac + (1 - min_frac) * 0.5 * (1 + math.cos(math.pi * p)))


class StopPoint(str, enum.Enum):
    """Where ``max_minutes`` may end a run: after any step, or only right after an evaluation (an epoch)."""

    STEP = "step"
    EVALUATION = "evaluation"


class Objective(Protocol):
    """What one model's training feeds the loop.

    Attributes
    ----------
    score_key : str
        Key of an evaluation record whose value selects the model kept (lower is better).
    """

    score_key: str

    def batch(self, step: int) -> Any:
        """The batch of step ``step`` (a pure function of the step)."""

    def loss(self, batch) -> tuple[Any, dict[str, float], float]:
        """``(loss tensor to minimise, {part: value x weight}, weight)`` of one batch; the loop averages the parts."""

    def record(self, step: int, means: dict[str, float], lr: float, seconds: float) -> dict:
        """The evaluation record after ``step`` steps (runs the validation; may leave the model in eval mode).

        ``means``: the loss parts averaged since the last record; ``lr``: that of the last step;
        ``seconds``: training wall time so far.
        """

    def describe(self, rec: dict) -> dict[str, str]:
        """Progress-bar fields of a record."""


@dataclass(frozen=True)
class LoopConfig:
    """Counts and rules of one run of :func:`run_loop`.

    Attributes
    ----------
    total : int
        Planned steps (refitted when ``budget_s`` is set; a resumed run continues its own).
    eval_every : int
        Steps between evaluations (and resume files); there is always one after the last step.
    schedule : callable
        ``schedule(step, total) -> learning rate``, e.g. a partial of :func:`lr`.
    state_path : Path
        The resume file.
    identity : dict
        What a resume file must have been saved with (configuration, data set hash), compared as JSON.
    resume : bool
        Continue from ``state_path`` if it exists.
    budget_s : float, optional
        Wall-time budget [s]: every ``refit_every`` steps ``total`` is refitted from the recent speed.
    refit_every : int
        Steps between refits.
    max_minutes : float, optional
        Hard stop after the step (or evaluation, see ``stop_at``) that passes this wall time [min].
    stop_at : StopPoint
        Where ``max_minutes`` may stop the run.
    prefetch : bool
        Make the next batch in a worker thread while the current step runs.
    desc, unit : str
        Progress-bar label and unit.
    steps_per_tick : int
        Steps per progress-bar unit (an epoch's steps for ``unit="epoch"``).
    progress : bool
        Show the progress bar.
    """

    total: int
    eval_every: int
    schedule: Callable[[int, int], float]
    state_path: Path
    identity: dict = field(default_factory=dict)
    resume: bool = False
    budget_s: float | None = None
    refit_every: int = 50
    max_minutes: float | None = None
    stop_at: StopPoint = StopPoint.STEP
    prefetch: bool = False
    desc: str = "train"
    unit: str = "step"
    steps_per_tick: int = 1
    progress: bool = True


@dataclass
class LoopResult:
    """What a run of :func:`run_loop` did; the model holds the best weights, in eval mode.

    Attributes
    ----------
    step : int
        Steps taken (including those of a resumed run).
    history : list of dict
        The evaluation records.
    best : float
        Best score (inf if no evaluation gave a finite one).
    stopped_early : bool
        ``max_minutes`` ended the run before ``total``.
    seconds : float
        Training wall time [s], resumed runs included.
    """

    step: int
    history: list
    best: float
    stopped_early: bool
    seconds: float


def run_loop(model, optimizer, objective: Objective, cfg: LoopConfig) -> LoopResult:
    """Train ``model`` with ``optimizer`` on ``objective`` (module docstring); load the best weights at the end.

    Raises
    ------
    ValueError
        A resume file saved with another configuration or data set.
    """
    from tqdm import tqdm

    from training.state_io import load_resume, save_resume

    step, total, history, best, best_state, spent = 0, int(cfg.total), [], math.inf, None, 0.0
    sums: dict[str, float] = {}
    weight = 0.0
    if cfg.resume and cfg.state_path.is_file():
        info, best_state = load_resume(cfg.state_path, model, optimizer)
        if any(info.get(k) != v for k, v in cfg.identity.items()):
            raise ValueError(f"{cfg.state_path}: saved with another configuration or data set; "
                             "delete it or drop --resume")
        step, total, history, best, spent = info["step"], info["total"], info["history"], info["best"], info["seconds"]
        sums, weight = dict(info["running"]["sums"]), float(info["running"]["weight"])

    def save(elapsed: float) -> None:
        save_resume(cfg.state_path, model, optimizer, best_state,
                    {"step": step, "total": total, "history": history, "best": best, "seconds": elapsed,
                     "running": {"sums": sums, "weight": weight}, **cfg.identity})

    spt = max(1, int(cfg.steps_per_tick))
    t_start = time.perf_counter() - spent
    bar = tqdm(total=math.ceil(total / spt), initial=step // spt, desc=cfg.desc, unit=cfg.unit,
               disable=not cfg.progress)
    pool = ThreadPoolExecutor(1) if cfg.prefetch else None
    nxt = pool.submit(objective.batch, step) if pool else None
    t_mark, step_mark, eval_cost = time.perf_counter(), step, 0.0
    stopped_early = False
    model.train()
    try:
        while step < total:
            if pool:
                bt = nxt.result()
                nxt = pool.submit(objective.batch, step + 1)
            else:
                bt = objective.batch(step)
            rate = cfg.schedule(step, total)
            for group in optimizer.param_groups:
                group["lr"] = rate
            loss, parts, w = objective.loss(bt)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            step += 1
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v
            weight += w
            if step % spt == 0:
                bar.update(1)
            elapsed = time.perf_counter() - t_start
            if cfg.budget_s and step >= cfg.refit_every and step % cfg.refit_every == 0:
                # refit the plan to the wall-time budget from the recent speed (a shared machine's load varies)
                now = time.perf_counter()
                per = (now - t_mark) / max(1, step - step_mark)
                t_mark, step_mark = now, step
                left = cfg.budget_s - elapsed - eval_cost
                total = max(step + 1, step + int(left / per)) if left > 0 else step
                bar.total = math.ceil(total / spt)
            evaluated = step % cfg.eval_every == 0 or step >= total
            if evaluated:
                t_eval = time.perf_counter()
                rec = objective.record(step, {k: v / weight for k, v in sums.items()}, rate, round(elapsed, 1))
                model.train()
                history.append(rec)
                sums, weight = {k: 0.0 for k in sums}, 0.0
                score = rec[objective.score_key]
                if math.isfinite(score) and score < best:
                    best = score
                    best_state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
                bar.set_postfix(**objective.describe(rec))
                eval_cost = time.perf_counter() - t_eval
                t_mark, step_mark = time.perf_counter(), step
                save(elapsed)
            if (cfg.max_minutes is not None and elapsed > 60 * cfg.max_minutes and step < total
                    and (evaluated or cfg.stop_at is StopPoint.STEP)):
                stopped_early = True
                save(elapsed)
                break
    finally:
        bar.close()
        if pool:
            pool.shutdown(wait=True)
    model.load_state_dict(best_state if best_state is not None else model.state_dict())
    model.eval()
    return LoopResult(step=step, history=history, best=best, stopped_early=stopped_early,
                      seconds=time.perf_counter() - t_start)
