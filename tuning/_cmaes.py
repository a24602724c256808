"""The CMA-ES baseline: pycma on the same loss, box and budget as Adam (:func:`run_cmaes`)."""

from __future__ import annotations

import contextlib
import hashlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jaxhydro as jh

from ._config import TuningConfig
from ._io import ResumeError
from ._loop import run_loop
from ._setup import RunResult, Setup, cached
from ._steps import bind_constants, key_bound, minibatch, run_constants


def cmaes_generations(config: TuningConfig) -> int:
    """Generations that spend the Adam budget (``steps x batch`` trajectories)."""
    per_generation = config.cmaes.cmaes_popsize * config.cmaes.cmaes_batch
    return max(1, config.budget.train_trajectories // per_generation)


def make_population_loss(setup: Setup):
    """Jitted ``(vectors [P, n], pool, generation) -> losses [P], failed [P]``."""
    config, param = setup.config, setup.param
    key = jax.random.fold_in(jax.random.key(config.seed), 0x434D41)  # "CMA"
    bound = run_constants(setup.objective, key)

    def population_loss(vectors, pool, generation):
        return _population_loss(vectors, pool, generation, bound)

    @jax.jit  # the key and the limit arguments: one program for every seed (run_constants)
    def _population_loss(vectors, pool, generation, bound):
        key, objective = bind_constants(setup.objective, bound)
        batch = minibatch(pool, key, generation, config.cmaes.cmaes_batch)

        def one(v):
            loss, info = objective.loss(param.theta_from_vector(v, setup.dtype), batch)
            return loss, info.failed

        return jax.vmap(one)(vectors)

    return key_bound(population_loss, _population_loss, bound)


def run_cmaes(
    setup: Setup,
    out_dir: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
    on_checkpoint=None,
    background: bool = False,
) -> RunResult | None:
    """CMA-ES (pycma) on the same loss, log-gains in the same box, the same budget.

    The arguments and the result as for :func:`tuning.run_adam` (the skeleton is
    :func:`tuning._loop.run_loop`, the method :class:`CmaesStrategy`). The result is the
    last distribution mean (pycma's estimate of the optimum under noise), mapped into the box.
    """
    return run_loop(
        setup,
        CmaesStrategy(setup),
        out_dir,
        resume=resume,
        progress=progress,
        stop_after=stop_after,
        on_checkpoint=on_checkpoint,
        background=background,
    )


class CmaesStrategy:
    """pycma's CMA-ES as a :class:`tuning._loop.Strategy`: one step is one generation of
    ``cmaes_popsize`` candidates, each scored on ``cmaes_batch`` plants.

    pycma draws from NumPy's global generator: the strategy keeps a private copy of its
    state, swapped in around every call into pycma, so a resumed run draws the same
    candidates as an uninterrupted one whatever else uses ``np.random`` meanwhile. The
    checkpoint holds every generation's candidates (digest) and losses, from which
    :meth:`restore` rebuilds the strategy by replaying its ask/tell sequence.
    """

    name = "cmaes"
    history_keys = ("train", "validation")
    compiles = 0

    def __init__(self, setup: Setup):
        import cma

        config, param = setup.config, setup.param
        self.setup, self.config, self.param = setup, config, param
        self.total = cmaes_generations(config)
        self.per_generation = config.cmaes.cmaes_popsize * config.cmaes.cmaes_batch
        lo, hi = param.vector_bounds()
        caller_state = np.random.get_state()
        np.random.seed(config.seed + 1)
        self.es = cma.CMAEvolutionStrategy(
            np.zeros(len(param.trainable)),
            config.cmaes.cmaes_sigma0,
            {
                "bounds": [lo.tolist(), hi.tolist()],
                "popsize": config.cmaes.cmaes_popsize,
                "seed": config.seed + 1,  # pycma treats seed 0 as "random"
                "verbose": -9,
                "maxiter": self.total,
                # A private generator for the samples, so that nothing else drawing from
                # NumPy's global generator changes the candidates.
                "randn": np.random.RandomState(config.seed + 1).randn,
            },
        )
        self.rng_state = np.random.get_state()
        np.random.set_state(caller_state)
        self.tells: list[dict] = []  # every generation's candidates (digest) and losses
        self.step, self.history = 0, None
        self.mean = np.zeros(len(param.trainable))  # the distribution's mean, in the box

    def like(self):
        return ()

    def arrays(self):
        return ()

    def extra(self) -> dict:
        return {"cmaes_tells": self.tells}

    def restore(self, payload: dict, arrays) -> None:
        """Replay the checkpoint's ask/tell sequence with the saved losses (no simulation):
        deterministic from the seed, checked candidate by candidate (raises
        :class:`tuning._io.ResumeError` if a generation's candidates differ)."""
        self.step = payload["step"]
        for i, told in enumerate(payload["cmaes_tells"]):
            candidates = self._ask()
            if _digest(candidates) != told["candidates"]:
                raise ResumeError(
                    f"--resume: replaying CMA-ES generation {i} from the checkpoint gave "
                    "other candidates (another pycma or NumPy version?); start afresh "
                    "without --resume"
                )
            self._tell(candidates, [float(v) for v in told["losses"]])
            self.tells.append(told)

    def _ask(self):
        """pycma's candidates ``[P, n]``, drawn with NumPy's generator in the strategy's own
        state."""
        with _numpy_rng(self.rng_state) as state:
            candidates = np.asarray(self.es.ask())
        self.rng_state = state[0]
        return candidates

    def _tell(self, candidates, losses) -> None:
        """Tell pycma the candidates' losses (NumPy's generator in the strategy's state) and
        take its new distribution mean, mapped into the box (pycma's ``es.mean`` is the
        unbounded genotype and may lie outside the bounds; ``xfavorite`` is its bounded
        phenotype)."""
        with _numpy_rng(self.rng_state) as state:
            self.es.tell(list(candidates), losses)
        self.rng_state = state[0]
        self.mean = np.asarray(self.es.result.xfavorite)

    def prepare(self, history: dict) -> None:
        setup = self.setup
        self.history = history
        self.population_loss = cached(
            setup, "cmaes_population", lambda: make_population_loss(setup)
        )

    def advance(self, bar) -> None:
        dtype = self.setup.dtype
        candidates = self._ask()
        losses, failed = self.population_loss(
            jnp.asarray(candidates, dtype), self.setup.pool, jnp.asarray(self.step)
        )
        losses, failed = np.asarray(losses, np.float64), np.asarray(failed)
        self._check_failures(losses, failed)
        self._tell(candidates, losses.tolist())
        self.tells.append({"candidates": _digest(candidates), "losses": losses.tolist()})
        self.step += 1
        gains = self.param.gains_dict(self.param.theta_from_vector(self.mean))
        record = {
            "step": self.step,
            "trajectories": self.trajectories(),
            "loss": float(np.min(losses)),
            "loss_median": float(np.median(losses)),
            "sigma": float(self.es.sigma),
            **{f"gain_{k}": v for k, v in gains.items()},
        }
        self.history["train"].append(record)
        bar.update(1)
        bar.set_postfix(loss=f"{record['loss']:.4g}", sigma=f"{self.es.sigma:.3g}")

    def _check_failures(self, losses, failed) -> None:
        """Invalid runs of exploratory candidates are scored (failure cost) and are part of a
        black-box search; the run stops (:class:`jaxhydro.batch.TooManyFailuresError`) only
        when the generation's best candidate fails more than the budget (the distribution
        has left the valid region)."""
        config = self.config
        best_i = int(np.argmin(np.where(np.isfinite(losses), losses, np.inf)))
        fraction = failed[best_i] / config.cmaes.cmaes_batch
        limit = self.setup.objective.loss_config.max_failure_fraction
        if fraction > limit:
            raise jh.batch.TooManyFailuresError(
                f"CMA-ES generation {self.step}: the best candidate's {int(failed[best_i])} "
                f"of {config.cmaes.cmaes_batch} simulations failed, more than max_failure_fraction "
                f"= {limit:g}"
            )

    def _crossed(self, budget: int) -> bool:
        """Whether the training trajectories crossed a multiple of ``budget`` in the last
        generation."""
        now = self.step * self.per_generation
        return now // budget > (now - self.per_generation) // budget

    def validates(self) -> bool:
        # When the budget crosses a multiple of the Adam run's validation interval.
        crossed = self._crossed(self.config.validation.val_every * self.config.budget.batch)
        return crossed and self.step < self.total

    def point(self):
        return self.param.theta_from_vector(self.mean, self.setup.dtype)

    def trajectories(self) -> int:
        return self.step * self.per_generation

    def finish(self):
        theta = self.param.theta_from_vector(self.mean, self.setup.dtype)
        return theta, self.step, {"train": self.trajectories(), "total": self.trajectories()}


def _digest(candidates) -> str:
    """SHA-256 (hex, 16 digits) of a generation's candidates, exact float64 bytes."""
    return hashlib.sha256(np.ascontiguousarray(candidates, np.float64).tobytes()).hexdigest()[:16]


@contextlib.contextmanager
def _numpy_rng(state):
    """Run with NumPy's global generator in ``state``; yields a list holding the new state."""
    caller = np.random.get_state()
    np.random.set_state(state)
    out = [state]
    try:
        yield out
    finally:
        out[0] = np.random.get_state()
        np.random.set_state(caller)
