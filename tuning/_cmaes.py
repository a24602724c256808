"""The CMA-ES baseline: pycma on the same loss, box and budget as Adam (:func:`run_cmaes`)."""

from __future__ import annotations

import contextlib
import hashlib
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jaxhydro as jh

from ._checkpoint import check_resume, save_state
from ._config import TuningConfig
from ._io import ResumeError, load_checkpoint
from ._progress import RunProgress, elapsed
from ._setup import RunResult, Setup, cached
from ._steps import key_bound, make_pool_loss, minibatch, monitor_pool
from ._validate import evaluate, validate_into


def cmaes_generations(config: TuningConfig) -> int:
    """Generations that spend the Adam budget (``steps x batch`` trajectories)."""
    per_generation = config.cmaes_popsize * config.cmaes_batch
    return max(1, config.train_trajectories // per_generation)


def make_population_loss(setup: Setup):
    """Jitted ``(vectors [P, n], pool, generation) -> losses [P], failed [P]``."""
    config, param, objective = setup.config, setup.param, setup.objective
    key = jax.random.fold_in(jax.random.key(config.seed), 0x434D41)  # "CMA"

    def population_loss(vectors, pool, generation):
        return _population_loss(vectors, pool, generation, key)

    @jax.jit  # the key an argument: one program for every seed (see make_update)
    def _population_loss(vectors, pool, generation, key):
        batch = minibatch(pool, key, generation, config.cmaes_batch)

        def one(v):
            loss, info = objective.loss(param.theta_from_vector(v, setup.dtype), batch)
            return loss, info.failed

        return jax.vmap(one)(vectors)

    return key_bound(population_loss, _population_loss, key)


def run_cmaes(
    setup: Setup,
    out_dir: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
    on_checkpoint=None,
) -> RunResult | None:
    """CMA-ES (pycma) on the same loss, log-gains in the same box, the same budget."""
    import cma

    config, param = setup.config, setup.param
    out_dir = Path(out_dir)
    t_start = time.perf_counter()
    generations = cmaes_generations(config)
    lo, hi = param.vector_bounds()
    theta0 = param.init(setup.dtype)
    per_generation = config.cmaes_popsize * config.cmaes_batch
    history: dict[str, list] = {"train": [], "validation": [], "monitor": []}
    before = None
    gen = 0
    # pycma draws from NumPy's global generator: keep a private copy of its state, swapped in
    # around every call into pycma and saved in the checkpoint, so a resumed run draws the
    # same candidates as an uninterrupted one whatever else uses np.random meanwhile.
    caller_state = np.random.get_state()
    payload = None
    np.random.seed(config.seed + 1)
    es = cma.CMAEvolutionStrategy(
        np.zeros(len(param.trainable)),
        config.cmaes_sigma0,
        {
            "bounds": [lo.tolist(), hi.tolist()],
            "popsize": config.cmaes_popsize,
            "seed": config.seed + 1,  # pycma treats seed 0 as "random"
            "verbose": -9,
            "maxiter": generations,
            # A private generator for the samples, so that nothing else drawing from NumPy's
            # global generator changes the candidates.
            "randn": np.random.RandomState(config.seed + 1).randn,
        },
    )
    rng_state = np.random.get_state()
    np.random.set_state(caller_state)
    # Every generation's candidates (digest) and losses: the checkpoint of the strategy.
    tells: list[dict] = []
    if resume:
        payload, _ = load_checkpoint(out_dir, ())
        check_resume(payload, config, out_dir)
        gen, history, before = payload["step"], payload["history"], payload["before"]
        # Rebuild the strategy by replaying its ask/tell sequence with the saved losses (no
        # simulation): deterministic from the seed, checked candidate by candidate.
        for i, told in enumerate(payload["cmaes_tells"]):
            with _numpy_rng(rng_state) as state:
                candidates = np.asarray(es.ask())
                if _digest(candidates) != told["candidates"]:
                    raise ResumeError(
                        f"--resume: replaying CMA-ES generation {i} from the checkpoint in "
                        f"{out_dir} gave other candidates (another pycma or NumPy version?); "
                        "start afresh without --resume"
                    )
                es.tell(list(candidates), [float(v) for v in told["losses"]])
            rng_state = state[0]
            tells.append(told)
    population_loss = cached(setup, "cmaes_population", lambda: make_population_loss(setup))
    pool_loss = cached(setup, "pool_loss", lambda: make_pool_loss(setup))
    # The same pool monitor as Adam's, at the same budget points: the result is the
    # distribution mean with the best pool loss (early stopping on training data).
    monitor = (
        payload["monitor"]
        if resume
        else {"best_loss": None, "best_step": 0, "best": None, "trajectories": 0}
    )
    monitor_budget = max(config.monitor_every, 1) * config.batch
    watched = monitor_pool(setup)

    def check_pool(vector):
        if not config.monitor_every:
            monitor.update(best_step=gen, best=np.asarray(vector).tolist())
            return
        train, fixed = param.partition(param.theta_from_vector(vector, setup.dtype))
        value = float(pool_loss(train, fixed, watched)[0])
        monitor["trajectories"] += watched.size
        history.setdefault("monitor", []).append({"step": gen, "pool_loss": value})
        if monitor["best_loss"] is None or (np.isfinite(value) and value <= monitor["best_loss"]):
            monitor.update(best_loss=value, best_step=gen, best=np.asarray(vector).tolist())

    bar = RunProgress(generations, f"cmaes {config.axis}", gen, progress)
    before_result = None
    # Validate when the budget crosses a multiple of the Adam run's validation interval.
    val_budget = config.val_every * config.batch
    try:
        if before is None:
            before, before_result = validate_into(setup, theta0, 0, 0, history, bar, full=True)
            if config.monitor_every:
                check_pool(np.zeros(len(param.trainable)))
            _save_cma(out_dir, config, gen, history, before, tells, monitor, on_checkpoint)
        done_here = 0
        while gen < generations:
            with _numpy_rng(rng_state) as state:
                candidates = np.asarray(es.ask())
            rng_state = state[0]
            losses, failed = population_loss(
                jnp.asarray(candidates, setup.dtype), setup.pool, jnp.asarray(gen)
            )
            losses, failed = np.asarray(losses, np.float64), np.asarray(failed)
            # Invalid runs of exploratory candidates are scored (failure cost) and are part of
            # a black-box search; the run stops only when the generation's best candidate
            # fails more than the budget (the distribution has left the valid region).
            best_i = int(np.argmin(np.where(np.isfinite(losses), losses, np.inf)))
            fraction = failed[best_i] / config.cmaes_batch
            if fraction > setup.objective.loss_config.max_failure_fraction:
                raise jh.batch.TooManyFailuresError(
                    f"CMA-ES generation {gen}: the best candidate's {int(failed[best_i])} of "
                    f"{config.cmaes_batch} simulations failed, more than max_failure_fraction = "
                    f"{setup.objective.loss_config.max_failure_fraction:g}"
                )
            with _numpy_rng(rng_state) as state:
                es.tell(list(candidates), losses.tolist())
            rng_state = state[0]
            tells.append({"candidates": _digest(candidates), "losses": losses.tolist()})
            gen += 1
            done_here += 1
            # The distribution mean mapped into the box (pycma's es.mean is the unbounded
            # genotype and may lie outside the bounds; xfavorite is its bounded phenotype).
            mean = np.asarray(es.result.xfavorite)
            previous = gen * per_generation - per_generation
            if (gen * per_generation) // monitor_budget > previous // monitor_budget or (
                gen == generations
            ):
                check_pool(mean)
            trajectories = gen * per_generation + monitor["trajectories"]
            record = {
                "step": gen,
                "trajectories": trajectories,
                "loss": float(np.min(losses)),
                "loss_median": float(np.median(losses)),
                "sigma": float(es.sigma),
                **{
                    f"gain_{k}": v
                    for k, v in param.gains_dict(param.theta_from_vector(mean)).items()
                },
            }
            history["train"].append(record)
            bar.update(1)
            bar.set_postfix(loss=f"{record['loss']:.4g}", sigma=f"{es.sigma:.3g}")
            crossed = (gen * per_generation) // val_budget > previous // val_budget
            if crossed and gen < generations:
                validate_into(
                    setup,
                    param.theta_from_vector(mean, setup.dtype),
                    gen,
                    trajectories,
                    history,
                    bar,
                    elapsed(t_start),
                )
            if gen % config.checkpoint_every == 0 or gen == generations:
                _save_cma(out_dir, config, gen, history, before, tells, monitor, on_checkpoint)
            if stop_after is not None and done_here >= stop_after and gen < generations:
                return None
        # The distribution mean (pycma's estimate of the optimum under noise) with the best
        # pool loss.
        theta = param.theta_from_vector(np.asarray(monitor["best"]), setup.dtype)
        spent = gen * per_generation + monitor["trajectories"]
        after, after_result = validate_into(
            setup, theta, gen, spent, history, bar, elapsed(t_start), full=True
        )
        after["selected_step"] = monitor["best_step"]
        after["trajectories"] = {
            "train": gen * per_generation,
            "monitor": monitor["trajectories"],
            "adversarial": 0,
            "total": spent,
        }
    finally:
        bar.close()
    if before_result is None:
        before_result = evaluate(setup, theta0)[1]
    return RunResult(
        theta,
        history,
        before,
        after,
        before_result,
        after_result,
        0,
        time.perf_counter() - t_start,
    )


def _save_cma(out_dir, config, gen, history, before, tells, monitor, on_checkpoint):
    save_state(
        out_dir,
        config,
        gen,
        history,
        before,
        (),
        on_checkpoint,
        extra={"cmaes_tells": tells, "monitor": monitor},
    )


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
