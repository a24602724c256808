"""Uncertain arms: an uncertainty box over the whole hydraulic arm and seeded sampling of
batches of arms from it (:class:`ArmUncertainty`, :func:`sample_arms`).

An :class:`ArmUncertainty` says which quantities of the *true* arm vary and how:

- **per axis** (boom, stick, bucket): one :class:`~jaxhydro.UncertaintyModel` each, the
  single-axis boxes of the cylinder and valve quantities the arm uses
  (:data:`ARM_AXIS_QUANTITIES`); default :func:`~jaxhydro.default_uncertainty` of that axis:
  valve flow gain, bulk modulus, Coulomb and viscous friction, leakage and spool lag. The
  single axis's ``mass`` and ``external_load`` do not apply: on the arm the mass and the
  gravity load at each piston come from the linkage (vary ``link_mass`` and ``payload``
  instead). ``supply_pressure`` does not apply either (the supply node sets the valves'
  supply; vary ``pump_flow``), nor do the initial pressures (the arm starts at rest at its
  holding pressures, :func:`~jaxhydro.arm.holding_state`) or ``pressure_noise_std`` (the
  arm's loop has no sensor model). The default drops these entries (:data:`NOT_ON_ARM`); a
  model that lists one is refused;
- **link masses**: a factor on each link's mass and moment of inertia (a heavier or lighter
  build of the same shape: the centres of mass stay), drawn independently per link, uniform on
  ``link_mass = (lo, hi)`` [1], default 0.9-1.1;
- **payload**: a point mass at the bucket's cutting edge D2, uniform on ``payload = (lo,
  hi)`` [kg], default 0-20 kg (:data:`MINI_PAYLOAD_MAX`, sized for the mini arm: give
  another box for another arm), added to the bucket link after its factor
  (:func:`add_tip_payload`);
- **pump flow**: a factor on the pump's delivery ``Q_P`` (its flow limit), uniform on
  ``pump_flow = (lo, hi)`` [1], default 0.8-1.2.

Each quantity gets its own random stream: an axis's quantities are drawn as
:func:`~jaxhydro.sample_scenarios` draws them, from that axis's own key ``fold_in(key,
crc32("axes.<axis>"))``, the others from ``fold_in(key, crc32("link_mass" | "payload" |
"pump_flow"))``, so the same key always gives the same arms and adding or removing one
quantity leaves the draws of the others unchanged.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float, PRNGKeyArray

from .._util import stream_id as _stream_id
from ..batch._uncertainty import (
    INITIAL_PRESSURES,
    UNCERTAIN_QUANTITIES,
    UncertaintyModel,
    check_uncertainty_bounds,
    default_uncertainty,
)
from ..plant._params import PLANT_FIELDS, PlantParams
from ._hydraulics import ArmPlant, SupplyParams
from ._params import AXES, ArmParams

# Single-axis quantities that the arm does not use (module docstring).
NOT_ON_ARM = ("mass", "external_load", "supply_pressure", *INITIAL_PRESSURES, "pressure_noise_std")
ARM_AXIS_QUANTITIES = tuple(q for q in UNCERTAIN_QUANTITIES if q not in NOT_ON_ARM)

# Default upper payload bound of the mini arm [kg], about the bucket link's own 18.5 kg. A
# point mass this heavy at the tip raises the largest gravity load at the boom piston over the
# joint ranges (9^3 grid with the corners) from 54 % to 67 % of the boom cylinder's force at
# the 14 MPa supply (72 % with the links 1.1x heavier), leaving over a quarter of it for
# acceleration and soil; 60 kg would take it to 92 %.
MINI_PAYLOAD_MAX = 20.0


def _default_axes() -> tuple[UncertaintyModel, UncertaintyModel, UncertaintyModel]:
    out = []
    for axis in AXES:
        model = default_uncertainty(axis)
        out.append(model.without(*(q for q in NOT_ON_ARM if q in model.names)))
    return tuple(out)


def _check_box(name: str, box, positive: bool, unit: str) -> None:
    where = f"ArmUncertainty.{name}"
    if not isinstance(box, (tuple, list)) or len(box) != 2:
        raise ValueError(f"{where}: must be a pair (lo, hi), got {box!r}")
    for bound, v in zip(("lo", "hi"), box, strict=True):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{where}.{bound}: must be a finite number, got {v!r}")
    lo, hi = box
    if lo > hi:
        raise ValueError(f"{where}.lo: lo = {lo!r} exceeds hi = {hi!r}")
    if positive and not lo > 0:
        raise ValueError(f"{where}.lo: must be > 0 [{unit}], got {lo!r}")
    if not lo >= 0:
        raise ValueError(f"{where}.lo: can not be negative [{unit}], got {lo!r}")


class ArmUncertainty(eqx.Module):
    """Which quantities of the true arm vary and how (module docstring). Static
    configuration (no array leaves): hashable, safe to close over in ``jit``.

    ``ValueError`` naming the field for a box that is not a pair of finite numbers, has
    ``lo > hi``, a link-mass factor ``<= 0``, a negative payload or pump factor, not three
    axis models, or an axis model that lists a quantity the arm does not use
    (:data:`NOT_ON_ARM`).
    """

    axes: tuple[UncertaintyModel, UncertaintyModel, UncertaintyModel] = eqx.field(
        static=True, default_factory=_default_axes
    )  # boom, stick, bucket: the single-axis boxes without NOT_ON_ARM
    link_mass: tuple[float, float] = eqx.field(static=True, default=(0.9, 1.1))  # factor [1]
    payload: tuple[float, float] = eqx.field(
        static=True, default=(0.0, MINI_PAYLOAD_MAX)
    )  # point mass at the bucket tip [kg]
    pump_flow: tuple[float, float] = eqx.field(static=True, default=(0.8, 1.2))  # factor [1]

    def __check_init__(self):
        if not isinstance(self.axes, tuple) or len(self.axes) != 3:
            raise ValueError(
                f"ArmUncertainty.axes: need a tuple of 3 UncertaintyModels (boom, stick, "
                f"bucket), got {self.axes!r}"
            )
        for axis, model in zip(AXES, self.axes, strict=True):
            if not isinstance(model, UncertaintyModel):
                raise ValueError(
                    f"ArmUncertainty.axes[{axis}]: must be an UncertaintyModel, got {model!r}"
                )
            for name in model.names:
                if name in NOT_ON_ARM:
                    raise ValueError(
                        f"ArmUncertainty.axes[{axis}].{name}: does not apply to the arm (its "
                        "masses and gravity loads come from the linkage, its supply from the "
                        "supply node, it starts at its holding pressures and has no sensor "
                        f"noise); drop it with .without({name!r}); the arm samples "
                        f"{', '.join(ARM_AXIS_QUANTITIES)}"
                    )
        _check_box("link_mass", self.link_mass, True, "1")
        _check_box("payload", self.payload, False, "kg")
        _check_box("pump_flow", self.pump_flow, False, "1")


def add_tip_payload(arm: ArmParams, payload: Float[ArrayLike, "..."]) -> ArmParams:
    """``arm`` with a point mass ``payload`` [kg] at the bucket's cutting edge D2 merged into
    the bucket link (leading batch axes allowed, those of ``payload`` and of ``arm``'s leaves
    alike).

    With the bucket's mass ``m``, centre of mass ``c`` and inertia ``I`` (bucket frame) and the
    tip ``t``: ``m' = m + m_p``, ``c' = (m c + m_p t) / m'`` and, by the parallel-axis theorem,
    ``I' = I + m m_p / m' |t - c|^2`` about ``c'``. The link's mass matrix then gains exactly
    ``m_p J_tip^T J_tip`` and its gravity torques ``m_p g J_tip^T (0, 1)``.
    """
    mp = jnp.asarray(payload)
    m = arm.link_mass[..., 2]
    c = arm.link_com[..., 2, :]
    t = jnp.broadcast_to(arm.geometry.bucket_tip, jnp.shape(c))
    total = m + mp
    com = (m[..., None] * c + mp[..., None] * t) / total[..., None]
    d = t - c
    inertia = arm.link_inertia[..., 2] + m * mp / total * jnp.sum(d * d, axis=-1)
    return ArmParams(
        arm.geometry,
        arm.link_mass.at[..., 2].set(total),
        arm.link_com.at[..., 2, :].set(com),
        arm.link_inertia.at[..., 2].set(inertia),
        arm.gravity,
    )


def _uniform(key, name, box, shape, dtype):
    lo, hi = (jnp.asarray(v, dtype) for v in box)
    if box[0] == box[1]:
        return jnp.full(shape, lo)
    return jax.random.uniform(jax.random.fold_in(key, _stream_id(name)), shape, dtype, lo, hi)


def _broadcast(tree, n):
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), tree)


def sample_arms(
    key: PRNGKeyArray,
    plant: ArmPlant,
    n: int,
    uncertainty: ArmUncertainty | None = None,
) -> ArmPlant:
    """Draw ``n`` true arms around ``plant`` (default :class:`ArmUncertainty`).

    Returns one :class:`~jaxhydro.arm.ArmPlant` whose every array leaf carries a leading axis
    ``n`` (the quantities that do not vary broadcast from ``plant``), ready for
    :func:`~jaxhydro.arm.run_arm_sweep` or ``jax.vmap(simulate_arm)``. Seeded and
    reproducible: the same ``key`` gives identical arms (module docstring). Float dtype: that
    of ``plant``'s axes. The link-mass factor scales mass and inertia; the payload is merged
    into the bucket afterwards (:func:`add_tip_payload`).

    ``ValueError`` for ``n`` not an integer >= 1, a batched ``plant``, or an axis box that can
    sample an invalid axis (:func:`~jaxhydro.check_uncertainty_bounds`, naming
    ``ArmUncertainty.axes[<axis>].<quantity>.<bound>``).
    """
    if uncertainty is None:
        uncertainty = ArmUncertainty()
    if not isinstance(uncertainty, ArmUncertainty):
        raise ValueError(f"sample_arms: uncertainty must be an ArmUncertainty, got {uncertainty!r}")
    if isinstance(n, bool) or not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"sample_arms: n must be an integer >= 1, got {n!r}")
    n = int(n)
    if np.ndim(plant.arm.link_mass) != 1:
        raise ValueError(
            "sample_arms: plant must be one arm (link_mass of shape (3,)), got link_mass of "
            f"shape {np.shape(plant.arm.link_mass)}"
        )
    for i, axis in enumerate(AXES):
        check_uncertainty_bounds(plant.axis(i), uncertainty.axes[i], f"ArmUncertainty.axes[{axis}]")
    dtype = jnp.result_type(plant.axes.area_cap, float)
    plant = jax.tree.map(lambda x: jnp.asarray(x, dtype), plant)

    # The axes: each field [n, 3], each axis's column drawn from its own box.
    fields = {}
    for name in PLANT_FIELDS:
        columns = [jnp.full((n,), getattr(plant.axes, name)[i]) for i in range(3)]
        for i, axis in enumerate(AXES):
            model = uncertainty.axes[i]
            if name in model.names:
                spec = model[name]
                axis_key = jax.random.fold_in(key, _stream_id(f"axes.{axis}"))
                draw = spec.sample_draws(axis_key, n, dtype)
                columns[i] = columns[i] * draw if spec.mode == "relative" else draw
        fields[name] = jnp.stack(columns, axis=-1)
    axes = PlantParams(**fields)  # checks the concrete samples

    # The links: factor on mass and inertia, then the payload on the bucket.
    arm = _broadcast(plant.arm, n)
    factor = _uniform(key, "link_mass", uncertainty.link_mass, (n, 3), dtype)
    arm = ArmParams(
        arm.geometry, arm.link_mass * factor, arm.link_com, arm.link_inertia * factor, arm.gravity
    )
    arm = add_tip_payload(arm, _uniform(key, "payload", uncertainty.payload, (n,), dtype))

    # The supply: factor on the pump's delivery.
    s = _broadcast(plant.supply, n)
    pump = s.pump_flow * _uniform(key, "pump_flow", uncertainty.pump_flow, (n,), dtype)
    supply = SupplyParams(
        pump, s.relief_pressure, s.relief_override, s.volume, s.bulk_modulus, s.tank_pressure,
        constant_supply=plant.supply.constant_supply,
    )  # fmt: skip
    return ArmPlant(arm, axes, supply, plant.locked)


__all__ = [
    "ARM_AXIS_QUANTITIES",
    "ArmUncertainty",
    "MINI_PAYLOAD_MAX",
    "NOT_ON_ARM",
    "add_tip_payload",
    "sample_arms",
]
